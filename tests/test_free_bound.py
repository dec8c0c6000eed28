"""The free-running bound ρ_free and its certificate (docs/theory.md §13; README: "Free-running agents").

Three parts: the bound's formulas; the Monte Carlo where the bound is tight (nobody moves, so the
disagreement only contracts), with two bounds known to be wrong as negative controls; and the
certificate in the cores: the local conditions, each of which a tick must meet to be certified,
and a swarm on a lossy network that certifies.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dpmtl_core import free_bound, freerun, metrics, scenario, swarm
from dpmtl_core.setup import Setup
from dpmtl_core.freerun import FreeCore
from dpmtl_core.freesim import _Network, simulate_free
from dpmtl_core.messages import FreeOutput

pytestmark = pytest.mark.core


@pytest.fixture(scope="module")
def case() -> scenario.Scenario:
    return scenario.load("case_study")


@pytest.fixture(scope="module")
def setup(case) -> Setup:
    return Setup.of(case)


def still(case: scenario.Scenario, setup: Setup, **values) -> scenario.Scenario:
    """The case study with nobody moving (a = 1, b = 0), the true-state input, nothing to plan
    ("true" formulas, horizon 1) and both coordinates of the initial states along V's λ2 eigenvector."""
    w, U = np.linalg.eigh(setup.design.V)
    v = U[:, -2]
    assert np.isclose(w[-2], setup.design.lambda2)
    changes = {"run.steps": 12, "agents.*.a": 1.0, "agents.*.b": 0.0, "agents.*.formula": "true",
               "system.formula": "true", "controller.horizon": 1, "estimator.consensus_input": "true-state",
               **{f"agents.{i + 1}.initial": [float(50 * v[i])] * 2 for i in range(case.n)}}
    return case.with_values({**changes, **values})


# -- the bound's formulas -------------------------------------------------------------------------

def test_the_quiet_block_contraction_has_its_closed_form(case, setup):
    lam = setup.design.lambda2
    b = free_bound.quiet_block(case, lam)               # T = 1, R = 1, no loss, no delay, τx = T/2
    assert b.quiet == 0.5 and b.copies == 1 and b.budget == 0.0
    x = (b.h - b.quiet) * 1.0                            # Λ⁻ = R/T = 1
    assert b.beta == pytest.approx(math.exp(-0.5) * (1 - math.exp(-x)))
    assert b.c == pytest.approx(1 - b.beta * (1 - lam)) and b.rate == pytest.approx(-math.log(b.c) / b.h)
    # the rate is the best over block lengths: a shorter or a longer block is no better
    for h in (b.quiet + 0.5 * x, b.quiet + 2 * x):
        beta = math.exp(-0.5) * (1 - math.exp(-(h - b.quiet)))
        assert -math.log(1 - beta * (1 - lam)) / h <= b.rate + 1e-9
    # losses, delays and a longer time-out slow it down; a reply that can miss the time-out stops it
    lossy = free_bound.quiet_block(case.with_values({"network.loss": 0.2}), lam)
    assert lossy.rate < b.rate and lossy.beta == pytest.approx(
        math.exp(-0.5) * (1 - math.exp(-(lossy.h - 0.5))) * 0.8**2)
    fast = free_bound.quiet_block(case.with_values({"network.exchange_timeout_s": 0.05, "graph.rounds": 4}), lam)
    assert fast.rate > 5 * b.rate
    late = case.with_values({"network.latency_s": 0.3, "network.exchange_timeout_s": 0.5})
    assert free_bound.quiet_block(late, lam).c == 1.0
    assert (free_bound.contraction(late, None, lam, np.array([1.0, 100.0])) == 1.0).all()


def test_a_lossy_network_sends_its_decisions_in_copies_and_charges_the_rest_to_gamma(case, setup):
    lossy = case.with_values({"network.loss": 0.2})
    copies, budget = free_bound.decision_copies(lossy)
    wakes = 1 * (lossy.steps + 2 * lossy.horizon)                       # R (steps + 2H), no drift
    assert copies == 7 and budget == pytest.approx(wakes * 0.2**7)     # the fewest with ≤ 0.1 (1 − γ)
    assert wakes * 0.2**6 > 0.1 * (1 - lossy.gamma_min) >= budget
    core = FreeCore(lossy, 1, setup)
    assert core.copies == 7 and core.budget == budget
    assert core.controller.sc.gamma_min == pytest.approx(lossy.gamma_min + budget)
    assert free_bound.decision_copies(case) == (1, 0.0)
    # a network so lossy that no number of copies keeps the budget: nothing is ever certified
    hopeless = case.with_values({"network.loss": 0.9})
    assert free_bound.free_rho(hopeless, setup.design.P, setup.design.lambda2).reason(0) == free_bound.DECISION_BUDGET


def test_the_skew_between_clocks_grows_with_offset_and_drift(case):
    k = np.arange(0, 101, 25)
    zero = free_bound.skew(case, k)
    assert not zero[0].any() and not zero[1].any()
    m_minus, m_plus = free_bound.skew(case.with_values({"network.offset_s": 0.3, "network.drift": 0.01}), k)
    assert m_plus[0] == 0 and m_minus[0] == 0           # step 0: the others are at step 0 at most
    assert (np.diff(m_plus) >= 0).all() and m_plus[-1] >= 2 and m_minus[-1] >= 2


def test_rho_free_is_the_lockstep_structure_with_the_free_contraction(case, setup):
    P, lam = setup.design.P, setup.design.lambda2
    b = free_bound.free_rho(case, P, lam)
    assert b.rho.shape == (case.n, case.steps + 2 * case.horizon + 1, case.dim)
    np.testing.assert_allclose(b.rho[:, 0], np.broadcast_to(setup.rho[0], b.rho[:, 0].shape))   # y0 + sqrt(δ(0)/n)
    assert b.fault_step is None and not b.spread and b.reason(10) is None
    # per period the free-running disagreement contracts more slowly than the lock-step one
    assert math.exp(-b.block.rate) > lam
    faulty = case.with_values({"faults.stalls": [{"agent": 2, "at": 30, "periods": 5}]})
    fb = free_bound.free_rho(faulty, P, lam)
    assert fb.fault_step == 30 and (fb.rho[:, 30:] == free_bound.UNBOUNDED).all() and (fb.rho[:, :30] < 1e3).all()
    assert fb.reason(30) == free_bound.DECLARED_FAULT and fb.reason(29) is None


# -- the Monte Carlo: nobody moves --------------------------------------------------------------

TIMES = (1.0, 3.0, 10.0)           # fixed before the runs; periods of T = 1 s
RUNS = {0.0: 2000, 0.1: 2000, 0.2: 3000}
ALPHA = 0.05                        # each interval is two-sided at 95 %


def mean_interval(x: np.ndarray) -> tuple[float, float, float]:
    """Mean and empirical Bernstein interval (Maurer & Pontil 2009) of samples in [0, 1]."""
    n = len(x)
    log = math.log(4 / ALPHA)
    half = math.sqrt(2 * np.var(x, ddof=1) * log / n) + 7 * log / (3 * (n - 1))
    m = float(np.mean(x))
    return m, m - half, m + half


def disagreement_ratios(sc: scenario.Scenario, setup: Setup, runs: int, times: tuple[float, ...] = TIMES) -> np.ndarray:
    """‖ζ − η1‖²/‖y0‖² at TIMES for ``runs`` seeds: the simulator's network and cores, read
    between events; ζ with the exchanges the askers committed applied (the serialised process)."""
    bound = free_bound.free_rho(sc, setup.design.P, setup.design.lambda2)
    s0 = np.array([a.initial for a in sc.agents])
    eta = s0.mean(axis=0)
    y0 = np.sum((s0 - eta) ** 2)
    out = np.empty((runs, len(times)))
    for r in range(runs):
        # another seed (with_run re-validates the scenario, which is most of a run's time)
        net = _Network(dataclasses.replace(sc, seed=1_000_000 + r), setup, "lp-first", bound)
        net.start()
        for j, t in enumerate(times):
            net.advance(t)
            out[r, j] = np.sum((net.virtual_zeta() - eta) ** 2) / y0
    return out


@pytest.mark.slow
@pytest.mark.parametrize("loss", sorted(RUNS))
def test_the_bound_holds_where_it_is_tight_and_two_wrong_bounds_are_refuted(case, setup, loss):
    """Mean of ‖ζ − η1‖²/‖y0‖² (in [0, 1]: gossip never increases the disagreement when nobody
    moves) against c^⌊t/h⌋, the bound's prediction (:func:`free_bound.contraction`). The bound holds: the interval's lower end
    is at most the bound. The lock-step rate λ2^t and the rate that takes (1 − ℓ)² as a success
    probability independent of the history, exp(−t (1 − ℓ)²(1 − λ2)), are refuted where they
    are wrong: the interval's lower end is above them."""
    sc = still(case, setup, **{"network.loss": loss})
    lam = setup.design.lambda2
    x = disagreement_ratios(sc, setup, RUNS[loss])
    assert (x >= 0).all() and (x <= 1 + 1e-12).all()
    bound = free_bound.contraction(sc, setup.design.P, lam, TIMES)
    lockstep = lam ** np.array(TIMES)
    independent = np.exp(-np.array(TIMES) * (1 - loss) ** 2 * (1 - lam))
    rows = []
    for j, t in enumerate(TIMES):
        m, lo, hi = mean_interval(x[:, j])
        rows.append((t, m, lo, hi, bound[j], lockstep[j], independent[j]))
        assert lo <= bound[j], f"loss {loss}, t = {t}: mean {m:.4f} [{lo:.4f}, {hi:.4f}] above the bound {bound[j]:.4f}"
        if loss > 0:
            assert lo > lockstep[j], f"loss {loss}, t = {t}: the lock-step rate {lockstep[j]:.4f} is not refuted"
    if loss == 0.2:
        # a success chance (1 − ℓ)² independent of the history is wrong for the protocol that
        # sends each decision once: a partner whose decision was lost is blocked until the
        # asker's next tick (with enough copies, which the bound asks for, it comes close)
        once = disagreement_ratios(still(case, setup, **{"network.loss": loss, "network.decision_copies": 1}),
                                   setup, RUNS[loss], times=TIMES[:2])
        m, lo, _ = mean_interval(once[:, 1])
        assert lo > independent[1], f"t = 3: the independent-success rate {independent[1]:.4f} is not refuted"
    print("\n".join(f"loss {loss} t {t:g}: mean {m:.4f} [{lo:.4f}, {hi:.4f}]  bound {b:.4f}  lock-step {ls:.4f}  "
                    f"independent {ind:.4f}" for t, m, lo, hi, b, ls, ind in rows))


# -- the certificate in the cores ------------------------------------------------------------------

@pytest.fixture(scope="module")
def trivial(case, setup):
    """Nothing to plan: a tick is certified exactly when the local conditions hold."""
    return still(case, setup, **{"run.steps": 20})


def cores(sc, setup, ids=(1, 2)):
    out = {i: FreeCore(sc, i, setup) for i in ids}
    for c in out.values():
        c.live = {j for j in c.neighbours if j in ids}
    return out


def tick(core, now):
    msgs = core.on_deadline(now)
    if core.solving:
        core.solve()
        return msgs, core.finish_tick(now)
    return msgs, []


def test_a_trivial_agent_certifies_its_ticks_and_applies_no_input(trivial, setup):
    (c,) = cores(trivial, setup, (1,)).values()
    _, (rec,) = tick(c, 0.0)
    assert rec.certified and rec.confidence == 1.0 and rec.u == (0.0, 0.0) and rec.milp_status == "trivial"
    assert c.controller is None and c.stats()["certified"] == 1 and c.stats()["uncertified"] == {}


def test_an_agent_holding_an_undecided_exchange_does_not_certify_the_tick(trivial, setup):
    cs = cores(trivial.with_values({"network.latency_s": 0.1}), setup)   # round trips up to 0.2 s
    for c in cs.values():
        tick(c, 0.0)
    (req,) = cs[1]._wake(0.9, 0.0)
    (reply,) = cs[2].receive(req, 0.95).messages
    _, (asker_rec,) = tick(cs[1], 1.0)                  # the asker's exchange is open at its tick
    _, (partner_rec,) = tick(cs[2], 1.0)                # the partner waits for the decision
    for i, rec in ((1, asker_rec), (2, partner_rec)):
        assert not rec.certified and rec.confidence == 0.0 and cs[i].uncertified == {freerun.UNDECIDED: 1}
    (out,) = cs[1].receive(reply, 1.05).messages        # committed; the decision goes out at once
    cs[2].receive(out, 1.1)
    assert not cs[2]._waiting and cs[1].voided is None and cs[2].voided is None
    for i in (1, 2):
        _, (rec,) = tick(cs[i], 2.0)
        assert rec.certified, i                           # nothing undecided: certified again


def test_a_rejoined_agent_and_its_partner_never_certify_again(trivial, setup):
    cs = cores(trivial, setup)
    tick(cs[1], 0.0)
    plant = freerun.Plant(1, tuple(float(x) for x in cs[2].s), None)
    fresh = FreeCore(trivial, 2, setup, rejoin=plant)
    fresh.live = {1}
    _, recs = tick(fresh, 1.0)
    assert [r.certified for r in recs] == [False] and fresh.uncertified == {freerun.REJOINED: 1}
    tick(cs[1], 1.0)
    (req,) = fresh._wake(1.1, 0.0)
    assert req.fresh
    (reply,) = cs[1].receive(req, 1.15).messages
    (out,) = fresh.receive(reply, 1.2).messages
    cs[1].receive(out, 1.25)                            # agent 1 kept its ζ, agent 2 took it: Σ ζ broken
    assert cs[1].voided == freerun.FRESH_PARTNER
    for now in (2.0, 3.0):
        _, (rec,) = tick(cs[1], now)
        assert not rec.certified
    assert cs[1].uncertified[freerun.FRESH_PARTNER] == 2


def test_a_lost_neighbour_a_late_start_and_a_missed_deadline(trivial, setup):
    cs = cores(trivial, setup)
    tick(cs[1], 0.0)
    cs[1].neighbour_lost(2, 0.5)
    _, (rec,) = tick(cs[1], 1.0)
    assert not rec.certified and cs[1].uncertified == {freerun.NEIGHBOUR_LOST: 1}
    cs[1].neighbour_back(2, 1.5)
    _, (rec,) = tick(cs[1], 2.0)
    assert not rec.certified                                       # it lasts: the bound's premise broke
    late = FreeCore(trivial, 3, setup)
    _, recs = tick(late, 2.0)                                      # steps 0 and 1 not run
    assert [r.certified for r in recs] == [False] * 3 and late.voided == freerun.STEPS_NOT_RUN
    slow = FreeCore(trivial, 4, setup)
    slow.on_deadline(0.0)
    slow.solve()
    (rec,) = slow.finish_tick(0.9)                                 # past the deadline (0.8 T)
    assert rec.milp_status == "missed" and not rec.certified and slow.uncertified == {freerun.DEADLINE_MISSED: 1}
    _, (rec,) = tick(slow, 1.0)
    assert rec.certified                                           # a missed deadline is that tick only


def test_a_clock_or_a_round_trip_beyond_the_declared_bounds_voids_the_certificate(trivial, setup):
    cs = cores(trivial, setup)
    for c in cs.values():
        tick(c, 0.0)
    cs[1].receive(FreeOutput(2, 1, (0.0, 0.0)), 1.0)                   # step 1 at 1.0: on time
    assert cs[1].voided is None
    cs[1].receive(FreeOutput(2, 3, (0.0, 0.0)), 1.5)                   # step 3 seen at 1.5: a clock ahead
    assert cs[1].voided == freerun.CLOCK_SKEW
    _, (rec,) = tick(cs[1], 1.0)
    assert not rec.certified and cs[1].uncertified == {freerun.CLOCK_SKEW: 1}
    # the declared latency is 0: any reply that takes time breaks the delay bound
    (req,) = cs[2]._wake(0.2, 0.0)
    (reply,) = cs[1].receive(req, 0.25).messages
    cs[2].receive(reply, 0.3)
    assert cs[2].voided == freerun.SLOW_EXCHANGE
    timely = cores(trivial.with_values({"network.latency_s": 0.05}), setup)
    for c in timely.values():
        tick(c, 0.0)
    (req,) = timely[2]._wake(0.2, 0.0)
    (reply,) = timely[1].receive(req, 0.25).messages
    timely[2].receive(reply, 0.3)
    assert timely[2].voided is None


def test_rounds_multiply_the_wake_rate_and_both_orders_are_one_protocol(trivial, setup):
    one = simulate_free(trivial.with_values({"run.steps": 40}), setup=setup)
    four = simulate_free(trivial.with_values({"run.steps": 40, "graph.rounds": 4}), setup=setup)
    requests = [sum(r.summary["async"]["requests"].values()) for r in (one, four)]
    assert 3 * requests[0] < requests[1] < 5 * requests[0]
    assert FreeCore(trivial.with_values({"graph.rounds": 4}), 1, setup).rate == 4 / (4 * 1.0)
    other = simulate_free(trivial.with_values({"run.steps": 40, "estimator.order": "increment-first"}), setup=setup)
    assert [r.comparable() for r in other.records] == [r.comparable() for r in one.records]
    a = one.summary["async"]
    assert a["certified"] and a["certified_ticks"] == sum(r.certified for r in one.records)
    assert set(a["uncertified"]) <= set(freerun.UNCERTIFIED_REASONS)


def test_a_declared_fault_voids_the_certificate_from_its_step(case, setup):
    sc = case.with_values({"run.steps": 40, "faults.stalls": [{"agent": 2, "at": 20, "periods": 3}]})
    run = simulate_free(sc, setup=setup)
    assert not any(r.certified for r in run.records if r.t >= 20)
    assert run.summary["async"]["uncertified"][free_bound.DECLARED_FAULT] >= 4 * 20


# -- a swarm on a lossy network certifies ------------------------------------------------------------

SWARM_R = 1500


@pytest.mark.slow
def test_a_free_running_swarm_on_a_lossy_network_certifies(capsys):
    """swarm(8, "ring") free-running with 5 % loss, 0.1 ms latency, a 0.3 ms exchange time-out and
    R = 1500 wakes per period (free-running agents wake one pair at a time): with the true-state
    input (the public input's estimation terms keep ρ_free above what Centre's depth allows)
    ρ_free certifies, every task is met, and the realised errors stay within ρ_free."""
    sc = swarm.swarm(8, "ring", steps=12).with_values({
        "graph.rounds": SWARM_R, "estimator.consensus_input": "true-state", "network.loss": 0.05,
        "network.latency_s": 0.0001, "network.exchange_timeout_s": 0.0003})
    run = simulate_free(sc)
    s, a = run.summary, run.summary["async"]
    first = min(r.t for r in run.records if r.certified)
    with capsys.disabled():
        print(f"\nswarm(8) R = {SWARM_R}: first certified step {first}, {a['certified_ticks']} of "
              f"{len(run.records)} ticks certified, uncertified {a['uncertified']}")
    assert a["certified"] and first <= 2
    assert all(v["satisfied"] for v in s["agent_spec"].values()) and s["system_spec"]["satisfied"]
    assert metrics.rho_coverage(run.records, sc.n) == 1.0 and a["messages_lost"] > 0
