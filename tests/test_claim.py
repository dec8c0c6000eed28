"""The certificate's claims measured on the shipped protocol, where the bound is tight and end to end.

1. **Contraction, lock-step.** The case study with a = 1, b = 0 (nobody moves) and the consensus on
   the true states (z = s constant, so Δz = 0 and ρ[t] = λ_eff^t y0 exactly, G = δ = 0), started in
   the λ2 eigenspace of one round's mean matrix W̄ (pairwise: V = E[W]; matching: Σ_c π_c W_{M_c}).
   Then y[t] = (I − J)ζ_d[t] = Π W y0, and since every round's W is a symmetric projection with
   E[WᵀW] = W̄, E‖y[t]‖²/‖y0‖² ≤ λ2(W̄)^{Rt} = (ρ_d[t]/ρ_d[0])², with equality at the first round
   (y0ᵀW̄y0 = λ2‖y0‖²). The ratio X = Σ_d ‖ζ_d[t] − η_d[t]1‖² / Σ_d ‖y0_d‖² lies in [0, 1], so its
   mean over seeded runs gets a distribution-free interval (Hoeffding and the empirical Bernstein
   bound of Maurer & Pontil 2009, union-bounded). The shipped bound must not be refuted (interval's
   lower end ≤ bound); at R = 1 it must be attained (upper end ≥ bound); and bounds known to be
   wrong must be refuted by the same data (lower end > wrong bound): the λ2-per-step contraction of
   the RMS (the ``"paper"`` variant's λ2^{2Rt} for the second moment) and R + 1 rounds in place of R.

   The runs use the protocol's own draws and updates: the schedule of each seed is
   :meth:`GossipSchedule.from_seed` (pairwise rounds; the partner is the inverse CDF of
   :meth:`GossipSchedule.partner`, vectorised and checked call by call against the method on the
   first 500 seeds) or :func:`gossip.matching_classes` (matching rounds), the calls the agent core
   makes, and the averaging is the agents' 0.5 (ζ_i + ζ_j) of every exchanged pair, vectorised over
   the runs. The first seeds are replayed by the in-process simulator
   (:func:`dpmtl_core.sim.simulate`), whose records must hold the same ζ bit for bit: the
   vectorised runs are the protocol. (The simulator itself takes about 0.2 s for a 6-step run of
   this scenario, 0.18 s of it building and solving MILPs with nothing to plan; 4 × 20,000 runs of
   it would take over four hours.)

2. **End to end** (slow). A two-agent scenario whose system task F[0,3) in(Goal) starts outside
   the goal and whose certificate is reached at step 2 in most runs (:func:`two_agents`); over
   1,000 seeded runs of the simulator, P(agent i certified at t* ∧ the task violated at start t*
   on the true centroid η, by the task's own robustness) ≤ 1 − γ_min with a Clopper–Pearson
   interval, for t* and i fixed here.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from scipy import stats

from dpmtl_core import gossip, metrics, scenario, sim
from dpmtl_core.setup import Setup

pytestmark = pytest.mark.core      # no processes, no network (the end-to-end test is also slow)

# ------------------------------------------------------------------------------------- intervals


def mean_interval(x: np.ndarray, alpha: float) -> tuple[float, float]:
    """A two-sided (1 − α) interval for the mean of i.i.d. samples in [0, 1]: the narrower of
    Hoeffding's and the empirical Bernstein bound (Maurer & Pontil 2009, Thm 4), each at level α/2
    (so both hold together with probability ≥ 1 − α), clipped to [0, 1]."""
    x = np.asarray(x, dtype=float)
    n = x.size
    # each bound two-sided at level α/2, so δ = α/4 a side: Hoeffding's one-sided deviation is
    # sqrt(ln(1/δ)/(2n)), Maurer-Pontil's sqrt(2 V ln(2/δ)/n) + 7 ln(2/δ)/(3(n − 1))
    hoeffding = math.sqrt(math.log(4.0 / alpha) / (2.0 * n))
    log = math.log(8.0 / alpha)
    bernstein = math.sqrt(2.0 * x.var(ddof=1) * log / n) + 7.0 * log / (3.0 * (n - 1))
    half = min(hoeffding, bernstein)
    mean = float(x.mean())
    return max(0.0, mean - half), min(1.0, mean + half)


def test_mean_interval_covers_and_narrows() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(size=4000)
    lo, hi = mean_interval(x, 1e-3)
    assert lo < 0.5 < hi and hi - lo < 0.1
    constant = np.full(4000, 0.25)                 # no variance: the Bernstein term is 7 log/(3(n−1))
    lo, hi = mean_interval(constant, 1e-3)
    assert lo < 0.25 < hi and hi - lo < 0.02


# ------------------------------------------------------------------ 1. contraction, lock-step

#: Steps of each run (t = 0 … 5) and the times at which the ratio is compared, fixed before the run.
STEPS = 6
TIMES = (1, 2, 5)
#: Seeded runs per configuration, and how many of them the simulator replays.
RUNS = 20_000
REPLAYED = 3
#: Level of each interval (12 intervals: family-wise ≤ 1.2 %; the seeds are fixed, so the test is
#: deterministic, and a failure is a 1-in-1000 event only if the bound were exactly at its edge).
ALPHA = 1e-3

CONFIGS = {
    "R=1 pairwise (paper)": {},
    "R=4 pairwise": {"graph.rounds": 4},
    "R=1 matching": {"graph.exchange": "matching"},
    "R=4 matching increment-first": {"graph.rounds": 4, "graph.exchange": "matching",
                                     "estimator.order": "increment-first"},
}

#: Where each negative control must be refuted, by R (fixed before the runs): ``"paper"`` is the
#: shipped ``estimator.bound = "paper"`` ρ (λ2 per round, so λ2^{2Rt} for the second moment),
#: ``"rounds+1"`` is λ2^{(R+1)t}.
CONTROL_TIMES = {1: {"paper": (1, 2, 5), "rounds+1": (1, 2, 5)},
                 4: {"paper": (1, 2), "rounds+1": (1,)}}

STILL = {"agents.*.a": 1.0, "agents.*.b": 0.0, "estimator.consensus_input": "true-state",
         "agents.*.formula": "true", "system.formula": "true"}


def eigen_start(values: dict) -> tuple[scenario.Scenario, Setup]:
    """The still case study with ``values``, its agents started in the λ2 eigenspace of one round's
    mean matrix (one eigenvector per coordinate where the eigenspace has two dimensions), scaled
    to the environment bound; and its setup."""
    sc = scenario.load("case_study", steps=STEPS).with_values({**STILL, **values})
    W = Setup.of(sc).round_V
    w, v = np.linalg.eigh(W)
    lam2 = w[-2]
    basis = v[:, np.abs(w - lam2) < 1e-9]
    cols = [basis[:, k % basis.shape[1]] for k in range(sc.dim)]
    init = np.column_stack([c / np.abs(c).max() * sc.bound for c in cols])
    sc = sc.with_values({f"agents.{a.id}.initial": [float(x) for x in init[a.id - 1]] for a in sc.agents})
    return sc, Setup.of(sc)


def partners(setup: Setup, schedules: list[gossip.GossipSchedule]) -> np.ndarray:
    """The pairs (active, partner) of every schedule's (step, round), shape (runs, steps, R, 2):
    :meth:`GossipSchedule.partner`'s inverse CDF of P's row at the schedule's draw, every agent
    alive, vectorised over the runs (the same float operations, hence the same partners; checked
    against the method itself on the first seeds)."""
    P = setup.design.P
    n = P.shape[0]
    active = np.stack([np.asarray(s.active_indices).reshape(s.n_steps, -1) for s in schedules])
    draws = np.stack([np.asarray(s.draws).reshape(s.n_steps, -1) for s in schedules])
    partner = np.empty_like(active)
    for a in range(n):
        candidates = np.flatnonzero(P[a] > 0)
        cdf = np.cumsum(P[a][candidates])
        here = active == a
        k = np.searchsorted(cdf, draws[here] * cdf[-1], side="right")
        partner[here] = candidates[np.minimum(k, candidates.size - 1)]
    return np.stack([active, partner], axis=-1)


#: Seeds whose vectorised partners are checked against GossipSchedule.partner, call by call.
CHECKED = 500


def protocol_runs(sc: scenario.Scenario, setup: Setup, seeds: range) -> np.ndarray:
    """ζ[t] for t = 0 … steps − 1 of every seed, shape (runs, steps, n, d), by the agents' draws and
    updates (module docstring), vectorised over the runs."""
    n, d, R, T = sc.n, sc.dim, sc.rounds, sc.steps
    runs = len(seeds)
    if setup.matching is not None:
        classes = np.array([gossip.matching_classes(seed, setup.matching.pi, T, R) for seed in seeds])
        pairs = None
    else:
        schedules = [gossip.GossipSchedule.from_seed(seed, n, T, R) for seed in seeds]
        pairs = partners(setup, schedules)
        live = np.ones(n, dtype=bool)
        for k, schedule in enumerate(schedules[:CHECKED]):
            for t in range(1, T):
                for r in range(R):
                    a = schedule.active(t, r)
                    assert tuple(pairs[k, t, r]) == (a, schedule.partner(t, setup.design.P[a], live, r))
    s0 = np.array([a.initial for a in sc.agents], dtype=float)
    zeta = np.broadcast_to(s0, (runs, n, d)).copy()
    dz = np.zeros((runs, n, d))                     # z = s is constant: Δz = 0 (the agents' z − z_prev)
    out = np.empty((runs, T, n, d))
    out[:, 0] = zeta
    rows = np.arange(runs)
    first = sc.order == "increment-first"
    for t in range(1, T):
        work = zeta + dz if first else zeta.copy()
        for r in range(R):
            if pairs is not None:
                i, j = pairs[:, t, r, 0], pairs[:, t, r, 1]
                avg = 0.5 * (work[rows, i] + work[rows, j])
                work[rows, i] = avg
                work[rows, j] = avg
            else:
                for c, matching in enumerate(setup.matching.classes):
                    sel = np.flatnonzero(classes[:, t, r] == c)
                    for i, j in matching:
                        avg = 0.5 * (work[sel, i] + work[sel, j])
                        work[sel, i] = avg
                        work[sel, j] = avg
        zeta = work if first else work + dz
        out[:, t] = zeta
    return out


@pytest.fixture(scope="module")
def contraction() -> dict[str, dict]:
    """Per configuration: the Monte Carlo ratio at TIMES, its intervals, the bound from the shipped
    ρ and the controls (computed once for the module's tests)."""
    results = {}
    for name, values in CONFIGS.items():
        start = time.perf_counter()
        sc, setup = eigen_start(values)
        zeta = protocol_runs(sc, setup, range(RUNS))
        # the protocol: the simulator's records of the first seeds hold the same ζ, bit for bit
        for seed in range(REPLAYED):
            run = sim.simulate(sc.with_run(seed=seed))
            got = np.array([[r.zeta for r in run.records if r.t == t] for t in range(sc.steps)])
            np.testing.assert_array_equal(got, zeta[seed], err_msg=f"{name}, seed {seed}")
        y = zeta - zeta.mean(axis=2, keepdims=True)          # (I − J)ζ_d: η = mean(s) = mean(ζ)
        y0 = np.sum(y[0, 0] ** 2)
        ratio = np.sum(y**2, axis=(2, 3)) / y0                # (runs, steps), in [0, 1]
        rho2 = np.sum(setup.rho[: sc.steps] ** 2, axis=1) / np.sum(setup.rho[0] ** 2)
        # the "paper" variant's ρ (λ2 per round instead of sqrt(λ2)) of the same scenario
        paper = Setup.of(sc.with_values({"estimator.bound": "paper"})).rho
        paper2 = np.sum(paper[: sc.steps] ** 2, axis=1) / np.sum(paper[0] ** 2)
        lam2, R = setup.round_lambda2, sc.rounds
        rows = {}
        for t in TIMES:
            lo, hi = mean_interval(ratio[:, t], ALPHA)
            rows[t] = {"mean": float(ratio[:, t].mean()), "lo": lo, "hi": hi, "bound": float(rho2[t]),
                       "paper": float(paper2[t]), "rounds+1": lam2 ** ((R + 1) * t)}
        results[name] = {"lambda2": lam2, "R": R, "rows": rows, "rho2": rho2, "paper2": paper2,
                         "ratio_max": float(ratio.max()),
                         "seconds": time.perf_counter() - start}
        print(f"{name}: λ2(W̄) = {lam2:.4f}, R = {R}, {RUNS} runs, {results[name]['seconds']:.1f} s")
        for t, row in rows.items():
            print(f"  t = {t}: mean {row['mean']:.5f} [{row['lo']:.5f}, {row['hi']:.5f}]  bound λ2^(Rt) "
                  f"{row['bound']:.5f}  paper λ2^(2Rt) {row['paper']:.5f}  λ2^((R+1)t) {row['rounds+1']:.5f}")
    return results


@pytest.mark.parametrize("name", list(CONFIGS))
def test_shipped_rho_is_the_contraction_here(contraction, name) -> None:
    """With G = δ = 0, the shipped ρ is λ_eff^t y0: (ρ[t]/ρ[0])² = λ2(W̄)^{Rt}; the "paper"
    variant's is λ2^{2Rt} (the negative control)."""
    c = contraction[name]
    t = np.arange(len(c["rho2"]))
    np.testing.assert_allclose(c["rho2"], c["lambda2"] ** (c["R"] * t), rtol=1e-12)
    np.testing.assert_allclose(c["paper2"], c["lambda2"] ** (2 * c["R"] * t), rtol=1e-12, atol=1e-300)
    assert c["ratio_max"] <= 1.0 + 1e-12


@pytest.mark.parametrize("name", list(CONFIGS))
def test_bound_holds_and_is_attained_at_the_first_round(contraction, name) -> None:
    c = contraction[name]
    for t, row in c["rows"].items():
        assert row["lo"] <= row["bound"], f"{name}, t = {t}: the bound is refuted: {row}"
    if c["R"] == 1:                                   # equality at the first round
        row = c["rows"][1]
        assert row["lo"] <= row["bound"] <= row["hi"], f"{name}: the bound is not attained at t = 1: {row}"


@pytest.mark.parametrize("name", list(CONFIGS))
def test_wrong_bounds_are_refuted(contraction, name) -> None:
    """The λ2-per-step contraction of the RMS (second moment λ2^{2Rt}) and R + 1 rounds in place
    of R, refuted at the times of :data:`CONTROL_TIMES` (fixed before the runs: where the wrong
    bound is far enough below the truth for 20,000 runs to see it; at R = 4, t = 5 both bounds and
    the truth are below the interval's resolution, about 1e-3)."""
    c = contraction[name]
    for control, times in CONTROL_TIMES[c["R"]].items():
        for t in times:
            row = c["rows"][t]
            assert row["lo"] > row[control], f"{name}, t = {t}: the {control} bound is not refuted: {row}"


# ------------------------------------------------------------------------------- 2. end to end

#: The claim's start t* and agents i (each its own claim), fixed before the runs; runs, and γ_min.
T_STAR, AGENTS = 2, (1, 2)
E2E_RUNS = 1000
CONTRAST_RUNS = 50     # the paper's order, uncertified: how often the task fails on η without it
GAMMA = 0.9


def two_agents(order: str = "increment-first") -> scenario.Scenario:
    """Two single integrators on a line (a = b = c = 1, |u| ≤ 4, public consensus input, ε = 2,
    δ = 0.1) whose centroid starts at −1, outside Goal = [0, 20]; the only task is the system's,
    F[0,3) in(Goal) at every start, γ_min = 0.9, each agent planning its own input (others =
    "zero", H = 3, cost Σ|u|; a run of 5 steps takes about 50 ms).

    With ``order = "increment-first"`` both agents average ζ + Δz every step, so ζ_i is the mean
    of the public estimates, and ρ falls from 3.6 to about 1 at t = 1: the certificate (depth
    ≥ 3.2 at one sample of the window) is reached at step 2 in three runs of four or more, and the
    agents carry the centroid into Goal to earn it. With the paper's order the floor of ρ (≈ 7.3:
    margin 23 > Goal's depth 10) is never certifiable, the estimate is only held inside Goal by
    r_min, and the task on η fails at t* in about half of the runs: the event the certificate
    guards against is not an impossible one here.
    """
    data = {
        "scenario": {"name": "claim_two_agents", "description": "two agents bring their centroid into Goal"},
        "run": {"steps": T_STAR + 3, "seed": 0},
        "environment": {"dim": 1, "bound": 10.0},
        "regions": {"Goal": {"lo": [0.0], "hi": [20.0]}},
        "graph": {"edges": [[1, 2]], "gossip": "optimal"},
        "system": {"formula": "F[0,3) in(Goal)", "gamma_min": GAMMA},
        "defaults": {"a": 1.0, "b": 1.0, "c": 1.0, "u_max": 4.0, "nu": 1.0, "epsilon": 2.0, "delta": 0.1},
        "agents": [{"id": 1, "initial": [-2.0], "formula": "true"}, {"id": 2, "initial": [0.0], "formula": "true"}],
        "estimator": {"consensus_input": "public", "order": order},
        "controller": {"others": "zero", "horizon": 3, "cost": "l1"},
    }
    return scenario.from_mapping(data, "tests/test_claim.py")


def claim_runs(sc: scenario.Scenario, seeds: range) -> dict[str, np.ndarray]:
    """Per seed: whether each agent is certified at t* (shape (runs, n)), whether the system task
    is violated at start t* on the true centroid η (robustness ≤ 0; (runs,)), and the run's wall
    time. The setup (the gossip design and ρ do not depend on the seed) is computed once and given
    each seed's schedule, as :meth:`Setup.of` would (checked below)."""
    base = Setup.of(sc)
    certified, violated, walls = [], [], []
    for seed in seeds:
        run_sc = sc.with_run(seed=seed)
        setup = dataclasses.replace(base, schedule=gossip.GossipSchedule.from_seed(
            seed, sc.n, sc.steps, sc.rounds if base.matching is None else 1))
        start = time.perf_counter()
        result = sim.simulate(run_sc, setup=setup)
        walls.append(time.perf_counter() - start)
        tr = metrics.trajectories(result.records, sc.n)
        certified.append(tr["certified"][T_STAR])
        violated.append(sc.system.robustness(tr["eta"], T_STAR) <= 0)
    return {"certified": np.array(certified), "violated": np.array(violated), "wall_s": np.array(walls)}


def test_two_agent_scenario_setup_is_the_seeds() -> None:
    """The shared setup given a seed's schedule is what Setup.of computes for that seed."""
    sc = two_agents()
    base = Setup.of(sc)
    mine = dataclasses.replace(base, schedule=gossip.GossipSchedule.from_seed(7, sc.n, sc.steps, sc.rounds))
    theirs = Setup.of(sc.with_run(seed=7))
    assert mine.digest() == theirs.digest()
    np.testing.assert_array_equal(mine.schedule.active_indices, theirs.schedule.active_indices)
    np.testing.assert_array_equal(mine.schedule.draws, theirs.schedule.draws)


@pytest.mark.slow
def test_certified_and_violated_is_rarer_than_one_minus_gamma() -> None:
    """P(agent i certified at t* ∧ F[0,3) in(Goal) violated at start t* on η) ≤ 1 − γ_min, for
    each agent: the upper end of the 99 % Clopper–Pearson interval must be below 1 − γ (the claim
    confirmed, not only not refuted), in runs most of which certify. The paper's order, which never
    certifies here, shows what the certificate prevents: the task then fails on η at t* often."""
    sc = two_agents()
    out = claim_runs(sc, range(E2E_RUNS))
    contrast = claim_runs(two_agents("paper"), range(CONTRAST_RUNS))
    violated = out["violated"]
    print(f"{E2E_RUNS} runs ({np.median(out['wall_s']) * 1e3:.0f} ms median, {out['wall_s'].sum():.0f} s): "
          f"the task violated on η at t* = {T_STAR} in {int(violated.sum())}; paper order ({CONTRAST_RUNS} runs): "
          f"certified {int(contrast['certified'].any(axis=1).sum())}, violated {int(contrast['violated'].sum())}")
    for agent in AGENTS:
        certified = out["certified"][:, agent - 1]
        both = int(np.sum(certified & violated))
        ci = stats.binomtest(both, E2E_RUNS).proportion_ci(confidence_level=0.99, method="exact")
        print(f"  agent {agent}: certified at t* in {int(certified.sum())}, certified and violated in {both}; "
              f"Clopper-Pearson 99 % [{ci.low:.4f}, {ci.high:.4f}] against 1 − γ = {1 - GAMMA:.2f}")
        # Which of the tied Σ|u| optima the LPs end at decides how far in the centroid is by
        # step 2, so the rate moves with the solver's path (82 % and 76 % of 300 seeds for agent
        # 1, before and after the relaxation kept its own basis): "most" is what it must stay.
        assert certified.mean() >= 0.6, f"agent {agent}: the certificate is not reached in most runs (vacuous)"
        assert ci.low <= 1 - GAMMA, f"agent {agent}: the claim is refuted"
        assert ci.high <= 1 - GAMMA, f"agent {agent}: the data do not confirm the claim at 99 %"
    assert contrast["violated"].sum() > 0 and not contrast["certified"].any()
