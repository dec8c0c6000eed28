"""Gaussian mechanism calibration and noise (docs/theory.md §5 and the §10 differential-privacy checklist)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq
from scipy.stats import norm

from dpmtl_core.privacy import (
    GaussianNoise,
    balle_wang_delta,
    gaussian_sigma,
    output_sensitivity,
)
from dpmtl_core import privacy, scenario, sim
from dpmtl_core.seeding import generator

pytestmark = pytest.mark.core

LOG = math.log


def test_le_ny_constant_matches_le_nys_unit_test():
    assert gaussian_sigma(LOG(3), 0.05, 1.0) == pytest.approx(1.756339873114760, rel=1e-12)


def test_worked_example_eps_log8_delta_quarter():
    sigma_lnp = gaussian_sigma(LOG(8), 0.25, 0.1)
    sigma_agm = gaussian_sigma(LOG(8), 0.25, 0.1, "analytic")
    assert norm.isf(0.25) == pytest.approx(0.674490, abs=5e-7)
    assert sigma_lnp == pytest.approx(0.0678661, abs=5e-8)
    assert sigma_agm == pytest.approx(0.0547585, abs=5e-8)
    delta_bw = balle_wang_delta(sigma_lnp, LOG(8), 0.1)
    assert delta_bw == pytest.approx(0.123139, abs=5e-7)
    assert delta_bw < 0.25


@pytest.mark.parametrize(
    ("epsilon", "delta", "classic", "analytic"),
    [
        # docs/theory.md §10 endpoints table (Δ = 0.1)
        (LOG(6), 0.1, 0.099555, 0.078039),
        (LOG(6), 0.4, 0.060366, 0.048025),
        (LOG(10), 0.1, 0.082105, 0.067388),
        (LOG(10), 0.4, 0.052424, 0.043567),
        # the four case-study agents (docs/theory.md §9, item 6)
        (LOG(22 / 3), 0.2, 0.075486, 0.060278),
        (LOG(26 / 3), 0.3, 0.061768, 0.050349),
    ],
)
def test_tabulated_sigmas(epsilon, delta, classic, analytic):
    assert gaussian_sigma(epsilon, delta, 0.1) == pytest.approx(classic, abs=5e-7)
    assert gaussian_sigma(epsilon, delta, 0.1, "analytic") == pytest.approx(analytic, abs=5e-7)


def test_case_study_sigmas_in_agent_order():
    levels = [(LOG(6), 0.1), (LOG(22 / 3), 0.2), (LOG(26 / 3), 0.3), (LOG(10), 0.4)]
    delta_out = output_sensitivity(0.1, 1.0)
    classic = [gaussian_sigma(e, d, delta_out) for e, d in levels]
    analytic = [gaussian_sigma(e, d, delta_out, "analytic") for e, d in levels]
    np.testing.assert_allclose(classic, [0.099555, 0.075486, 0.061768, 0.052424], atol=5e-7)
    np.testing.assert_allclose(analytic, [0.078039, 0.060278, 0.050349, 0.043567], atol=5e-7)


def test_agm_reference_value():
    assert gaussian_sigma(1.0, 1e-5, 1.0, "analytic") == pytest.approx(3.730632, abs=5e-7)


def _balle_wang_algorithm_1(epsilon: float, delta: float, sensitivity: float) -> float:
    """Balle & Wang Alg. 1 written independently with plain norm.cdf (docs/theory.md §5)."""
    phi = norm.cdf
    delta0 = phi(0.0) - math.exp(epsilon) * phi(-math.sqrt(2 * epsilon))
    if delta >= delta0:
        def b_plus(v):
            return phi(math.sqrt(epsilon * v)) - math.exp(epsilon) * phi(-math.sqrt(epsilon * (v + 2))) - delta
        v = brentq(b_plus, 0.0, 1e3, xtol=1e-15)
        alpha = math.sqrt(1 + v / 2) - math.sqrt(v / 2)
    else:
        def b_minus(u):
            return phi(-math.sqrt(epsilon * u)) - math.exp(epsilon) * phi(-math.sqrt(epsilon * (u + 2))) - delta
        u = brentq(b_minus, 0.0, 1e3, xtol=1e-15)
        alpha = math.sqrt(1 + u / 2) + math.sqrt(u / 2)
    return alpha * sensitivity / math.sqrt(2 * epsilon)


@pytest.mark.parametrize(
    ("epsilon", "delta"), [(1.0, 1e-5), (LOG(8), 0.25), (0.1, 0.01), (3.0, 0.45), (0.5, 0.7)]
)
def test_analytic_agrees_with_balle_wang_algorithm_1(epsilon, delta):
    assert gaussian_sigma(epsilon, delta, 1.0, "analytic") == pytest.approx(
        _balle_wang_algorithm_1(epsilon, delta, 1.0), rel=1e-8
    )


def test_analytic_accepts_delta_above_one_half():
    sigma = gaussian_sigma(1.0, 0.75, 1.0, "analytic")
    assert balle_wang_delta(sigma, 1.0, 1.0) == pytest.approx(0.75, rel=1e-12)


def test_sigma_scales_linearly_with_sensitivity():
    for mechanism in ("classic", "analytic"):
        unit = gaussian_sigma(LOG(6), 0.1, 1.0, mechanism)
        assert gaussian_sigma(LOG(6), 0.1, 0.1, mechanism) == pytest.approx(0.1 * unit, rel=1e-12)


def test_output_sensitivity():
    assert output_sensitivity(0.1, 1.0) == pytest.approx(0.1)
    assert output_sensitivity(-2.0, 0.5) == 1.0


epsilons = st.floats(min_value=1e-3, max_value=50.0)
classic_deltas = st.floats(min_value=1e-12, max_value=0.49)
analytic_deltas = st.floats(min_value=1e-12, max_value=0.99)
sensitivities = st.floats(min_value=1e-3, max_value=1e3)


@settings(max_examples=200, deadline=None)
@given(epsilons, classic_deltas, sensitivities)
def test_analytic_never_exceeds_classic(epsilon, delta, sensitivity):
    classic = gaussian_sigma(epsilon, delta, sensitivity)
    analytic = gaussian_sigma(epsilon, delta, sensitivity, "analytic")
    assert analytic <= classic * (1 + 1e-12)
    assert balle_wang_delta(classic, epsilon, sensitivity) <= delta * (1 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(epsilons, analytic_deltas, sensitivities)
def test_analytic_meets_balle_wang_condition_with_equality(epsilon, delta, sensitivity):
    sigma = gaussian_sigma(epsilon, delta, sensitivity, "analytic")
    assert balle_wang_delta(sigma, epsilon, sensitivity) == pytest.approx(delta, rel=1e-9)


def increasing(values: st.SearchStrategy[float]) -> st.SearchStrategy[tuple[float, float]]:
    """Two of ``values``, the first smaller (drawn in order: an assume() on two free draws
    discards three in four and can fail Hypothesis's filtering health check)."""
    return st.tuples(values, values).map(sorted).filter(lambda p: p[0] < p[1] * (1 - 1e-9)).map(tuple)


@settings(max_examples=100, deadline=None)
@given(increasing(epsilons), increasing(classic_deltas), st.sampled_from(["classic", "analytic"]))
def test_sigma_decreases_in_epsilon_and_delta(eps, deltas, mechanism):
    (e1, e2), (d1, d2) = eps, deltas
    assert gaussian_sigma(e1, d1, 1.0, mechanism) > gaussian_sigma(e2, d1, 1.0, mechanism)
    assert gaussian_sigma(e1, d1, 1.0, mechanism) > gaussian_sigma(e1, d2, 1.0, mechanism)


def test_noise_reproducible_from_seed_and_distinct_per_agent():
    a = GaussianNoise.seeded(0.1, 2, seed=7, agent=1)
    b = GaussianNoise.seeded(0.1, 2, seed=7, agent=1)
    c = GaussianNoise.seeded(0.1, 2, seed=7, agent=2)
    draws_a = [a.draw() for _ in range(5)]
    draws_b = [b.draw() for _ in range(5)]
    draws_c = [c.draw() for _ in range(5)]
    np.testing.assert_array_equal(draws_a, draws_b)
    assert not np.allclose(draws_a, draws_c)
    assert all(d.shape == (2,) for d in draws_a)
    assert not np.array_equal(draws_a[0], draws_a[1]), "every draw must be fresh"


def test_noise_same_stream_as_seeding_tree():
    noise = GaussianNoise.seeded(0.25, 3, seed=11, agent=4)
    expected = generator(11, "privacy_noise", 4).normal(0.0, 0.25, size=(2, 3))
    np.testing.assert_array_equal([noise.draw(), noise.draw()], expected)


def test_noise_empirical_moments():
    sigma, dim, n = 0.0754856, 2, 100_000
    noise = GaussianNoise.seeded(sigma, dim, seed=2024, agent=3)
    samples = np.array([noise.draw() for _ in range(n)])
    # standard errors: mean σ/√n, variance σ²√(2/n); allow 5 of them
    np.testing.assert_allclose(samples.mean(axis=0), 0.0, atol=5 * sigma / math.sqrt(n))
    np.testing.assert_allclose(samples.var(axis=0), sigma**2, atol=5 * sigma**2 * math.sqrt(2 / n))
    corr = np.corrcoef(samples.T)[0, 1]
    assert abs(corr) < 5 / math.sqrt(n)


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0.0, 0.1, 0.1), r"epsilon must be a finite number > 0, got 0\.0"),
        ((-1.0, 0.1, 0.1), r"epsilon must be a finite number > 0"),
        ((INF, 0.1, 0.1), r"epsilon must be a finite number > 0, got inf"),
        ((NAN, 0.1, 0.1), r"epsilon must be a finite number > 0, got nan"),
        (("1", 0.1, 0.1), r"epsilon must be a finite number > 0, got '1'"),
        ((1.0, 0.0, 0.1), r"delta must be in \(0, 0\.5\) for the classic mechanism, got 0\.0"),
        ((1.0, 0.5, 0.1), r"delta must be in \(0, 0\.5\) for the classic mechanism, got 0\.5"),
        ((1.0, 0.7, 0.1), r"delta must be in \(0, 0\.5\) for the classic mechanism"),
        ((1.0, NAN, 0.1), r"delta must be in \(0, 0\.5\) for the classic mechanism, got nan"),
        ((1.0, 0.0, 0.1, "analytic"), r"delta must be in \(0, 1\) for the analytic mechanism, got 0\.0"),
        ((1.0, 1.0, 0.1, "analytic"), r"delta must be in \(0, 1\) for the analytic mechanism, got 1\.0"),
        ((1.0, -0.1, 0.1, "analytic"), r"delta must be in \(0, 1\) for the analytic mechanism"),
        ((1.0, 0.1, 0.0), r"sensitivity must be a finite number > 0, got 0\.0"),
        ((1.0, 0.1, -0.1), r"sensitivity must be a finite number > 0"),
        ((1.0, 0.1, INF), r"sensitivity must be a finite number > 0, got inf"),
        ((1.0, 0.1, 0.1, "laplace"), r"mechanism must be one of 'classic', 'analytic', got 'laplace'"),
    ],
)
def test_gaussian_sigma_rejects_bad_input(args, message):
    with pytest.raises(ValueError, match=message):
        gaussian_sigma(*args)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: output_sensitivity(0.0, 1.0), r"c must be a finite non-zero number"),
        (lambda: output_sensitivity(NAN, 1.0), r"c must be a finite non-zero number"),
        (lambda: output_sensitivity(0.1, 0.0), r"nu must be a finite number > 0, got 0\.0"),
        (lambda: output_sensitivity(0.1, INF), r"nu must be a finite number > 0, got inf"),
        (lambda: balle_wang_delta(0.0, 1.0, 1.0), r"sigma must be a finite number > 0"),
        (lambda: balle_wang_delta(1.0, -1.0, 1.0), r"epsilon must be a finite number > 0"),
        (lambda: GaussianNoise(0.0, 2, generator(0, "privacy_noise", 1)), r"sigma must be a finite number > 0"),
        (lambda: GaussianNoise(0.1, 0, generator(0, "privacy_noise", 1)), r"dim must be an integer >= 1, got 0"),
        (lambda: GaussianNoise(0.1, 2.0, generator(0, "privacy_noise", 1)), r"dim must be an integer >= 1"),
        (lambda: GaussianNoise(0.1, 2, np.random.RandomState(0)), r"rng must be a numpy\.random\.Generator"),
    ],
)
def test_other_bad_input(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_the_classic_constant_takes_the_normal_quantile_of_scipy_to_1e_15():
    """K = Q⁻¹(δ) comes from the standard library (an agent imports no scipy): over δ from 1e-300
    to just below ½ it is scipy's norm.isf(δ) within 1e-15 relative, and so is κ."""
    deltas = np.concatenate([np.logspace(-300, -1, 600), np.linspace(0.1, 0.4999, 400)])
    for delta in deltas:
        k = norm.isf(delta)
        kappa = (k + math.sqrt(k * k + 2.0)) / 2.0
        assert privacy._classic_kappa(1.0, float(delta)) == pytest.approx(kappa, rel=1e-15, abs=0), delta


# --- the privacy report of a run -----------------------------------------------------------------


def test_the_report_states_each_agents_mechanism_and_guarantee():
    sc = scenario.load("case_study")
    rep = privacy.report(sc)
    assert sorted(rep["agents"]) == ["1", "2", "3", "4"]
    for a in sc.agents:
        entry = rep["agents"][str(a.id)]
        assert entry["sensitivity"] == pytest.approx(abs(a.c) * a.nu, rel=1e-15)
        assert entry["sigma"] == privacy.agent_sigma(a, "classic")
        assert (entry["epsilon"], entry["delta"]) == (a.epsilon, a.delta)
        assert entry["mechanism"] == "classic" and entry["holds"] is True
        assert f"at l2 distance <= nu = {a.nu:g} over the whole run ({sc.steps} steps" in entry["adjacency"]
        assert (entry["consensus_input"], entry["noise"]) == ("public", "seeded")
    assert "post-processing" in rep["run"]
    # the paper's δ = 0.1–0.4 are far above 1/T, and the noise is seeded: two warnings
    assert len(rep["warnings"]) == 2
    assert any("seeded" in w for w in rep["warnings"])
    assert any("delta >= 1/T = 0.002 for agents 1, 2, 3, 4" in w for w in rep["warnings"])


def test_the_report_warns_only_where_the_guarantee_is_void_or_weak():
    raw = scenario.load("case_study").resolved()
    raw["estimator"]["consensus_input"] = "true-state"
    leaky = privacy.report(scenario.from_mapping(raw, "leaky"))
    assert any("true-state" in w and "not covered" in w for w in leaky["warnings"])
    assert not any(a["holds"] for a in leaky["agents"].values())
    assert "not" in leaky["run"]
    raw = scenario.load("case_study").resolved()
    raw["privacy"]["noise"] = "os-entropy"
    for entry in raw["agents"]:
        entry["delta"] = 1e-5
    quiet = privacy.report(scenario.from_mapping(raw, "deployable"))
    assert quiet["warnings"] == [] and "warning" not in quiet["run"]
    assert all(a["holds"] and a["noise"] == "os-entropy" for a in quiet["agents"].values())


def test_every_run_summary_carries_the_report():
    sc = scenario.load("case_study", steps=8)
    summary = sim.simulate(sc).summary
    assert summary["privacy"] == privacy.report(sc)


@pytest.mark.parametrize("mechanism", ["analytic", "classic"])
def test_sigma_agrees_with_an_independent_accountant(mechanism):
    """Google's dp-accounting PLD accountant (discretisation 1e-3), given each case-study agent's
    σ/Δ: its ε at the agent's δ equals the agent's ε to 1e-6 for the analytic mechanism (the calibration is
    exact) and is at most ε for the classic one (a sufficient condition, so σ is larger)."""
    import dp_accounting
    from dp_accounting.pld import pld_privacy_accountant

    for a in scenario.load("case_study").agents:
        sensitivity = output_sensitivity(a.c, a.nu)
        sigma = privacy.gaussian_sigma(a.epsilon, a.delta, sensitivity, mechanism)
        accountant = pld_privacy_accountant.PLDAccountant(value_discretization_interval=1e-3)
        accountant.compose(dp_accounting.GaussianDpEvent(noise_multiplier=sigma / sensitivity))
        eps = accountant.get_epsilon(a.delta)
        if mechanism == "analytic":
            assert eps == pytest.approx(a.epsilon, abs=1e-6), a.id
        else:
            assert eps <= a.epsilon + 1e-9, a.id
