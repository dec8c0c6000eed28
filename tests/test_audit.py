"""The empirical privacy audit (dpmtl_core.audit): its wire is the agents' wire, its bounds are
sound where the claim holds, near the claim where the mechanism is tight, and above it where the
estimator leaks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dpmtl_core import audit, privacy, scenario
from dpmtl_core.seeding import generator

pytestmark = pytest.mark.core


def _case_study(consensus_input: str = "public", mechanism: str = "classic") -> scenario.Scenario:
    return scenario.load("case_study").with_values({"estimator.consensus_input": consensus_input,
                                                    "privacy.mechanism": mechanism})


@pytest.fixture(scope="module", params=["public", "true-state"])
def run(request):
    sc = _case_study(request.param)
    return audit.run_for_audit(sc, [1, 2, 3, 4])


def test_the_audit_wire_is_the_agents_wire_bit_for_bit(run):
    """On the run's own noise (the seeded stream) the audit's wire equals what each agent
    published and gossiped in the run: the outputs ỹ_i and the ζ_i[t − 1] it sent."""
    sc = run.scenario
    for a in sc.agents:
        pair = audit.adjacent_pair(run, a.id)
        L, d = pair.s0.shape
        assert pair.t_star == L - 2 and np.linalg.norm(pair.s1 - pair.s0) == pytest.approx(a.nu, rel=1e-12)
        rng = generator(sc.seed, "privacy_noise", a.id)
        sigma = privacy.agent_sigma(a, sc.mechanism)
        noise = np.array([rng.normal(0.0, sigma, size=d) for _ in range(L)])
        got = audit.wire(sc, pair, pair.s0, (a.c * pair.s0 + noise)[None])[0]
        mine = sorted((r for r in run.records if r.agent == a.id), key=lambda r: r.t)
        sent = [mine[t - 1].zeta for t in sorted(pair.partner_zeta)]
        assert np.array_equal(got, np.concatenate([np.ravel([r.y for r in mine[:L]])] + [np.array(z) for z in sent]))


def test_clopper_pearson_and_the_epsilon_of_rates_known_answers():
    assert audit.clopper_pearson_upper(0, 1000, 0.975) == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-12)
    assert audit.clopper_pearson_upper(1000, 1000) == 1.0
    assert audit.clopper_pearson_upper(500, 1000, 0.975) == pytest.approx(0.5 + 1.96 * math.sqrt(0.25 / 1000), abs=2e-3)
    # (α, β) = (0.05, 0.5) at δ = 0: ln(0.5/0.05) = ln 10; rates on the trade-off of ε = 0 give 0
    assert audit.epsilon_from_rates(0.05, 0.5, 0.0) == pytest.approx(math.log(10))
    assert audit.epsilon_from_rates(0.3, 0.7, 0.0) == pytest.approx(0.0, abs=1e-15)
    assert audit.epsilon_from_rates(0.05, 0.5, 0.1) == pytest.approx(math.log(0.4 / 0.05))


def test_the_gaussian_tradeoff_known_answers():
    alpha = np.linspace(0, 1, 11)
    np.testing.assert_allclose(audit.gaussian_tradeoff(0.0, alpha), 1 - alpha, atol=1e-15)
    assert audit.gaussian_tradeoff(1.0, 0.5) == pytest.approx(0.15865525393145707)


@pytest.mark.parametrize("mechanism", ["classic", "analytic"])
def test_with_the_public_input_no_attack_refutes_the_claim(mechanism):
    sc = _case_study("public", mechanism)
    run = audit.run_for_audit(sc, [1, 2, 3, 4])
    for a in sc.agents:
        result = audit.audit_agent(run, a.id, 4000, seed=1)
        assert [x.name for x in result.attacks] == list(audit.ATTACKS)
        assert 0 < result.epsilon_lower_bound <= a.epsilon, (a.id, result.to_dict())


def test_the_analytic_mechanism_is_tight_so_the_audit_comes_close():
    """20,000 trials: the likelihood-ratio attack's ε_lb is at least 85 % of ε for every agent
    (measured: 90–93 %), and the generic attack, which does not know the mechanism, is within
    5 % of it."""
    sc = _case_study("public", "analytic")
    run = audit.run_for_audit(sc, [1, 2, 3, 4])
    for a in sc.agents:
        lr, logistic = audit.audit_agent(run, a.id, 20000, seed=0).attacks
        assert 0.85 * a.epsilon <= lr.epsilon_lower_bound <= a.epsilon, a.id
        assert logistic.epsilon_lower_bound >= 0.95 * lr.epsilon_lower_bound, a.id


def test_with_the_true_state_input_the_audit_shows_the_leak():
    """ζ_i carries the true state: both attacks separate the pair perfectly, and ε_lb exceeds ε
    (bounded only by the number of trials)."""
    sc = _case_study("true-state")
    run = audit.run_for_audit(sc, [1, 2, 3, 4])
    for a in sc.agents:
        result = audit.audit_agent(run, a.id, 4000, seed=0)
        for attack in result.attacks:
            assert attack.epsilon_lower_bound > a.epsilon, (a.id, attack)
        assert result.to_dict()["claim_refuted"] is True


def test_the_likelihood_ratio_is_infinite_only_where_zeta_gives_the_state_away():
    for mode, finite in (("public", True), ("true-state", False)):
        sc = _case_study(mode)
        run = audit.run_for_audit(sc, [1])
        pair = audit.adjacent_pair(run, 1)
        rng = generator(0, "audit", 1)
        x0 = audit.wire(sc, pair, pair.s0, audit.trial_outputs(sc, pair, pair.s0, rng, 200))
        x1 = audit.wire(sc, pair, pair.s1, audit.trial_outputs(sc, pair, pair.s1, rng, 200))
        l0, l1 = audit.likelihood_ratio(sc, pair, x0), audit.likelihood_ratio(sc, pair, x1)
        if finite:
            assert np.isfinite(l0).all() and np.isfinite(l1).all()
            assert np.mean(l1) > 0 > np.mean(l0)    # E log P1/P0 = ±μ²/2 under each hypothesis
        else:
            assert (l0 == -np.inf).all() and (l1 == np.inf).all()


def test_bad_audit_arguments_are_refused():
    run = audit.run_for_audit(scenario.load("case_study"), [1])
    with pytest.raises(ValueError, match="trials must be >= 100, got 10"):
        audit.audit_agent(run, 1, 10, seed=0)
