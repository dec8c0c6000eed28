"""The Diff-MILP controller: known answers, build-once-and-update equals rebuild, fallbacks, certificate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dpmtl_core import controller, encoding, scenario, sim, swarm
from dpmtl_core.setup import Setup
from dpmtl_core.controller import Controller, make_controller, reach_bounds
from tests.test_encoding import lp_arrays

pytestmark = pytest.mark.core


def _one_agent(formula: str, initial=(-1.0, -1.0), u_max=2.0, regions=None, steps=40, **controller):
    """A scenario of two agents (the smallest connected graph) where agent 1 carries the test formula."""
    regions = regions or {"Q3": {"lo": [-math.inf, -math.inf], "hi": [0.0, 0.0]}}
    data = {
        "scenario": {"name": "controller-test"},
        "run": {"steps": steps, "seed": 3},
        "environment": {"dim": 2, "bound": 100.0},
        "regions": regions,
        "graph": {"edges": [[1, 2]], "gossip": "uniform"},
        "system": {"formula": "true"},
        "defaults": {"a": 0.1, "b": 0.1, "c": 0.1, "u_max": u_max, "epsilon": 1.0, "delta": 0.1},
        "agents": [{"id": 1, "initial": list(initial), "formula": formula},
                   {"id": 2, "initial": [1.0, 1.0], "formula": "true"}],
        "controller": {"horizon": 15, "others": "zero", **controller},
    }
    return scenario.from_mapping(data, "controller-test")


def _steps(c: Controller, sc, n_steps: int):
    s = np.array(sc.agents[0].initial)
    s_hat = np.array([a.initial for a in sc.agents])
    plans = []
    for t in range(n_steps):
        plan = c.make_step(t, s, s_hat, s_hat)
        plans.append(plan)
        s = sc.agents[0].a * s + sc.agents[0].b * plan.u
        s_hat[0] = s
    return plans


def test_quadrant_minimum_energy_steady_state():
    """docs/theory.md §10: staying in Q̃3 with r_min = 0.1 costs u = (−0.9, −0.9) at s = (−0.1, −0.1);
    the tangent-cut cost of one stage is 2 · 0.809375 with 33 cut points on [−2, 2]."""
    sc = _one_agent("G[0,15) in(Q3)")
    setup = Setup.of(sc)
    c = make_controller(sc, 1, setup.step_V, setup.rho)
    plans = _steps(c, sc, 6)
    last = plans[-1]
    np.testing.assert_allclose(last.u, [-0.9, -0.9], atol=0.07)     # within one cut spacing
    np.testing.assert_allclose(last.states[5], [-0.1, -0.1], atol=1e-6)
    # samples s[1..28] are constrained (starts j <= 14, windows of 15); u[28], u[29] are free, so 0
    assert last.objective == pytest.approx(28 * 2 * 0.809375, abs=1e-9)
    assert all(p.status == "optimal" and p.fallback is None for p in plans)
    assert last.robustness == pytest.approx(0.1, abs=1e-6)


@pytest.mark.parametrize("strategy", ["baseline", "lp-first"])
def test_update_in_place_equals_rebuild(strategy):
    """A model updated in place solves the problem a fresh model solves, to the same cost. The
    plans may differ where the optimum is tied (the kept model holds more lazy cuts, and
    ``lp-first`` starts from the basis the previous step left)."""
    sc = scenario.load("case_study")
    setup = Setup.of(sc)
    kept = make_controller(sc, 3, setup.step_V, setup.rho, strategy)
    s = np.array(sc.agents[2].initial)
    s_hat = np.array([a.initial for a in sc.agents])
    zeta = s_hat + np.array([[1.0, -2.0], [0.5, 0.5], [0.0, 0.0], [-3.0, 1.0]])
    for t in range(2):
        problem = kept.problem(t, s, s_hat, zeta)
        fresh = make_controller(sc, 3, setup.step_V, setup.rho, strategy)
        a, b = kept.make_step(t, s, s_hat, zeta), fresh.solve(problem)
        assert a.status == b.status == "optimal"
        assert a.objective == pytest.approx(b.objective, rel=1e-9)
        assert a.certified == b.certified
        s = 0.1 * s + 0.1 * a.u
        s_hat[2] = s


def test_infeasible_task_falls_back_to_default_then_shifted_plan():
    # x >= 50 within the horizon is out of reach from x = 0 with |u| <= 2 and a = b = 0.1
    sc = _one_agent("F[0,15) x >= 50", initial=(0.0, 0.0), regions={})
    setup = Setup.of(sc)
    c = make_controller(sc, 1, setup.step_V, setup.rho)
    first = c.make_step(0, np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)))
    assert first.fallback is not None and "safe default" in first.fallback
    assert first.status == "infeasible"
    np.testing.assert_array_equal(first.u, [0.0, 0.0])


def test_shifted_previous_plan_after_a_feasible_step():
    sc = _one_agent("G[0,15) in(Q3)")
    setup = Setup.of(sc)
    c = make_controller(sc, 1, setup.step_V, setup.rho)
    good = c.make_step(0, np.array([-1.0, -1.0]), np.array([[-1.0, -1.0], [1.0, 1.0]]), np.zeros((2, 2)))
    assert good.fallback is None
    # a state outside Q3 makes G[0,15) in(Q3) infeasible at once: the shifted plan is applied
    bad = c.make_step(1, np.array([5.0, 5.0]), np.array([[5.0, 5.0], [1.0, 1.0]]), np.zeros((2, 2)))
    assert bad.fallback is not None and "shifted previous plan" in bad.fallback
    np.testing.assert_array_equal(bad.u, good.inputs[1])


def test_reach_bounds_contain_every_trajectory():
    rng = np.random.default_rng(0)
    bounds = reach_bounds(100.0, 0.1, 0.1, 2.0, 30)
    for _ in range(200):
        s = rng.uniform(-100, 100)
        for k in range(30):
            s = 0.1 * s + 0.1 * rng.uniform(-2, 2)
            assert abs(s) <= bounds[k + 1] + 1e-12
    np.testing.assert_allclose(bounds[:3], [100.0, 10.2, 1.22])


def test_certificate_is_recorded_only_once_reachable():
    """Case study, sound bound: uncertified at t = 0, certified once the margin fits in R2."""
    sc = scenario.load("case_study")
    setup = Setup.of(sc)
    c = make_controller(sc, 1, setup.step_V, setup.rho)
    s_hat = np.array([a.initial for a in sc.agents]) * 0.0
    early = c.make_step(0, np.array([-0.1, -0.1]), s_hat, s_hat)
    assert not early.certified and early.confidence < sc.gamma_min
    late = make_controller(sc, 1, setup.step_V, setup.rho).make_step(40, np.array([-0.1, -0.1]), s_hat, s_hat)
    assert late.certified and late.confidence >= sc.gamma_min


def _run_problems(name: str, steps: int, agent: int, kind: str = "standard"):
    """The plans (with their problems) of ``agent`` over ``steps`` steps of a shipped scenario
    (or ``swarm8``: the generated 2×4 grid, whose approach steps needed MILP solves in the model
    with big-M from the environment bound and whose agents at rest plan free moves that only the
    shifted previous plan closes by LPs), with the disjunctions' encoding ``kind``."""
    plans = []
    sc = swarm.swarm(8, "grid", rows=2) if name == "swarm8" else scenario.load(name)
    if kind != sc.encoding:
        raw = sc.resolved()
        raw["controller"]["encoding"] = kind
        sc = scenario.from_mapping(raw, sc.source, short_run_ok=True)
    result = sim.simulate(sc, steps=steps,
                          on_core=lambda core: plans.append(core.plan) if core.id == agent else None)
    return result, plans


def _meets_constraints(sc, agent: int, plan) -> list[str]:
    """What a plan violates of its problem's attempt (own dynamics, input bounds, φ_i at r_min and
    φ_s with the attempt's margins at every enforced start), checked apart from the MILP."""
    me, p = sc.agents[agent - 1], plan.problem
    attempt = p.attempts[plan.attempt]
    bad = []
    if np.max(np.abs(plan.inputs)) > me.u_max + 1e-7:
        bad.append("input bound")
    rollout = [p.s]
    for u in plan.inputs:
        rollout.append(me.a * rollout[-1] + me.b * u)
    if not np.allclose(rollout, plan.states, atol=1e-6):
        bad.append("dynamics")
    own = np.vstack([p.past_s, plan.states])
    cen = np.vstack([p.past_z, plan.centroid])
    for j in attempt.starts:
        if me.formula.robustness(own, j) < sc.r_min - 1e-6:
            bad.append(f"phi_i at start {j}")
    relaxed = lambda leaf, k, m=attempt.margin: m(leaf, k) - 1e-6 if np.isfinite(m(leaf, k)) else m(leaf, k)
    if not encoding.check_feasible(sc.system, cen, relaxed, attempt.starts):
        bad.append(f"phi_s at the starts {list(attempt.starts)}")
    return bad


def _sample(plans, onset: int | None) -> set[int]:
    """The steps the independent reference solves: the first two, the certificate's onset and
    the step before, every step of a later attempt, and every 30th."""
    steps = {0, 1} | set(range(0, len(plans), 30))
    if onset is not None:
        steps |= {onset - 1, onset}
    return steps | {k for k, pl in enumerate(plans) if pl.attempt}


@pytest.mark.slow
@pytest.mark.parametrize("name, agent", [("case_study", 1), ("case_study", 4), ("centroid_goal", 2), ("swarm8", 2)])
def test_plans_are_optimal_for_the_exact_milp(name, agent):
    """Replayed steps (the shipped scenarios' first 60: the approach, the certificate's onset,
    the steady state; agent 4's first 25, where a certified attempt is infeasible; the 2×4 grid's
    first 25, whose approach needs the MILP and whose rest needs none): the plan's cost equals the
    exact MILP's (every tangent cut of the grid, MIP gap 0) within the tangent-cut bound N h²/4
    plus HiGHS' MIP gap, the same attempt stands, and every plan meets its constraints.

    The exact optimum is proven at every step by the exact model solved ``"lp-first"`` (an
    integral point at its relaxation's cost is a proof of optimality, else a gap-0 MILP), and
    independently of that code by a gap-0 branch and bound from scratch (``"baseline"``) on a
    sample of steps (:func:`_sample`); the two agree there."""
    steps = 25 if name == "swarm8" or agent == 4 else 60   # the extras run shorter
    result, plans = _run_problems(name, steps, agent)
    sc = result.scenario
    setup = Setup.of(sc)
    exact = make_controller(sc, agent, setup.step_V, setup.rho, exact=True)
    # the old model (big-M from the environment bound, no cost bounds), branch and bound from scratch
    independent = make_controller(sc, agent, setup.step_V, setup.rho, strategy="baseline", exact=True,
                                  bounds="environment")
    me = sc.agents[agent - 1]
    h = 2 * me.u_max / (sc.cost_grid - 1)
    planned = sc.n if sc.others == "cooperative" else 1
    cut_bound = planned * 2 * sc.horizon * sc.dim * h * h / 4
    assert len(plans) == steps
    # the case study certifies from its onset on; the generated swarm (matching rounds) from step 0
    assert plans[0].certified == (name == "swarm8")
    onset = result.summary["certified_from_step"]
    if name == "case_study":   # the certificate's onset is among the replayed steps
        assert 0 < onset < steps
    if agent == 4:             # a certified attempt that is infeasible, so the next one stands
        assert any(pl.attempt == 1 for pl in plans)
    if name == "swarm8":       # the approach is closed by LPs too: the cost bounds meet its optimum
        assert not any(pl.milp_solves for pl in plans)
    sample = _sample(plans, onset)
    for k, plan in enumerate(plans):
        ref = exact.solve(plan.problem)
        t = plan.problem.t
        assert plan.fallback is None and ref.fallback is None, t
        assert plan.attempt == ref.attempt and plan.certified == ref.certified, t
        gap = max(1e-6, 1e-4 * abs(ref.objective))
        if k in sample:
            other = independent.solve(plan.problem)
            assert other.attempt == ref.attempt and abs(other.objective - ref.objective) <= gap, (t, other.objective, ref.objective)
        assert ref.objective - cut_bound - gap <= plan.objective <= ref.objective + gap, (t, plan.objective, ref.objective)
        assert not _meets_constraints(sc, agent, plan), (t, _meets_constraints(sc, agent, plan))


@pytest.mark.parametrize("kind", ["standard", "log"])
def test_approach_plans_are_optimal_for_the_old_exact_milp(kind):
    """The swarm's approach (the 2×4 grid's first five steps, agent 2, where the agents
    are still far from their goals): with either encoding, the plans of the model with big-M and
    the indicators from the reachable set and the cost bounds cost what the old model (big-M from
    the environment bound, no cost bounds, every tangent cut, MIP gap 0, branch and bound from
    scratch) proves optimal, within N h²/4 plus the MIP gap, with the same attempt; and with the
    standard encoding the new model closes them without a MILP solve (the logarithmic one has no
    indicator binaries for the LP guesses to fix)."""
    for agent in (2,):
        result, plans = _run_problems("swarm8", 5, agent, kind)
        sc = result.scenario
        assert sc.encoding == kind
        setup = Setup.of(sc)
        old = make_controller(sc, agent, setup.step_V, setup.rho, strategy="baseline", exact=True,
                              bounds="environment")
        h = 2 * sc.agents[agent - 1].u_max / (sc.cost_grid - 1)
        cut_bound = 2 * sc.horizon * sc.dim * h * h / 4
        for plan in plans:
            ref = old.solve(plan.problem)
            gap = max(1e-6, 1e-4 * abs(ref.objective))
            assert ref.status == plan.status == "optimal", plan.problem.t
            assert plan.attempt == ref.attempt and plan.certified == ref.certified
            assert ref.objective - cut_bound - gap <= plan.objective <= ref.objective + gap, (agent, plan.problem.t)
            assert not _meets_constraints(sc, agent, plan)
        assert plans[0].objective > 10.0                    # the approach: a long way to go
        assert any(pl.milp_solves for pl in plans) == (kind == "log")


def test_approach_steps_branched_on_the_relaxation_are_optimal_for_the_old_exact_milp():
    """The 3×3 grid's first four steps, every agent: the relaxation is fractional and no LP guess
    closes many of them, so the controller branches on the relaxation (dpmtl_core.branching)
    and HiGHS' MILP solver never runs. Every plan costs what the old model (big-M from the
    environment bound, no cost bounds, every tangent cut, MIP gap 0, HiGHS' branch and bound
    from scratch) proves optimal, within N h²/4 plus the MIP gap, with the same attempt, and
    meets its constraints."""
    sc = swarm.swarm(9, "grid", rows=3)
    plans: dict[int, list] = {}
    cores = {}

    def keep(core) -> None:
        plans.setdefault(core.id, []).append(core.plan)
        cores[core.id] = core

    sim.simulate(sc, steps=4, on_core=keep)
    setup = Setup.of(sc)
    h = 2 * sc.agents[0].u_max / (sc.cost_grid - 1)
    cut_bound = 2 * sc.horizon * sc.dim * h * h / 4
    branched = 0
    for agent, own in sorted(plans.items()):
        old = make_controller(sc, agent, setup.step_V, setup.rho, strategy="baseline", exact=True,
                              bounds="environment")
        for plan in own:
            ref = old.solve(plan.problem)
            gap = max(1e-6, 1e-4 * abs(ref.objective))
            assert ref.status == plan.status == "optimal", (agent, plan.problem.t)
            assert plan.attempt == ref.attempt and plan.certified == ref.certified, (agent, plan.problem.t)
            assert ref.objective - cut_bound - gap <= plan.objective <= ref.objective + gap, (agent, plan.problem.t)
            assert not _meets_constraints(sc, agent, plan), (agent, plan.problem.t)
            branched += plan.milp_solves
        assert cores[agent].controller.highs_milp_runs == 0, agent
    assert branched >= 12


def test_a_fractional_relaxation_is_cut_before_its_tree_and_at_every_node(monkeypatch):
    """The 4×4 grid's first five steps, every agent's step problems solved again: every tree the
    controller starts (dpmtl_core.branching.branch, observed and called through) starts from a
    relaxation that wants no more tangent cuts and ends at a point that wants none; with
    ``Controller.node_cuts`` off (cuts at integral points only, the path before) trees start
    from points that want cuts, and the optima are the same within N h²/4 plus the MIP gap."""
    sc = swarm.swarm(16, "grid", rows=4)
    plans: dict[int, list] = {}
    sim.simulate(sc, steps=5, on_core=lambda core: plans.setdefault(core.id, []).append(core.plan))
    setup = Setup.of(sc)
    h = 2 * sc.agents[0].u_max / (sc.cost_grid - 1)
    tol = 2 * sc.horizon * sc.dim * h * h / 4
    real_branch = controller.branching.branch
    current: list = []
    seen: dict[bool, list] = {True: [], False: []}

    def observed(lp, binaries, root, incumbent, within_gap, node_limit=controller.branching.NODE_LIMIT, separate=None):
        cuts = current[0]._cuts
        tree = real_branch(lp, binaries, root, incumbent, within_gap, node_limit, separate=separate)
        end = None if tree.result is None or not tree.result.has_solution else cuts.wanted(tree.result.x)[0].size
        seen[Controller.node_cuts].append((cuts.wanted(root.x)[0].size, end, separate is not None))
        return tree

    monkeypatch.setattr(controller.branching, "branch", observed)
    objectives: dict[bool, list] = {True: [], False: []}
    for flag in (True, False):
        monkeypatch.setattr(Controller, "node_cuts", flag)
        for agent, own in sorted(plans.items()):
            c = make_controller(sc, agent, setup.step_V, setup.rho)
            current[:] = [c]
            objectives[flag] += [c.solve(plan.problem).objective for plan in own]
    assert len(seen[True]) >= 20
    assert all(root == 0 and end == 0 and separate for root, end, separate in seen[True]), seen[True]
    assert not any(separate for *_, separate in seen[False])
    assert sum(root > 0 for root, *_ in seen[False]) >= 5
    np.testing.assert_allclose(objectives[True], objectives[False], rtol=1e-4, atol=tol)


def test_reach_box_holds_every_trajectory_and_is_attained():
    """The per-step column bounds contain ŝ and ζ̂ under any admissible inputs (random bang-bang
    inputs), and for ŝ the box is attained (all inputs at +u_max)."""
    for name in ("case_study", "centroid_goal"):
        sc = scenario.load(name)
        setup = Setup.of(sc)
        c = make_controller(sc, 2, setup.step_V, setup.rho)
        rng = np.random.default_rng(1)
        n, K, d = sc.n, c.K, sc.dim
        s, s_hat, zeta = rng.uniform(-5, 5, d), rng.uniform(-5, 5, (n, d)), rng.uniform(-5, 5, (n, d))
        lo_s, hi_s, lo_z, hi_z = c._reach_box(s, s_hat, zeta)
        rows = np.arange(n)[c._kept]             # the agents whose rows the model holds
        assert len(rows) == (n if sc.others == "cooperative" else 1) and c.i in rows
        assert lo_s.shape == hi_s.shape == lo_z.shape == (len(rows), K + 1, d)
        a, b, umax = c.a[:, None], c.b[:, None], c.umax[:, None] * c.planned[:, None]
        for trial in range(101):
            sign = np.ones((n, K, d)) if trial == 0 else rng.choice([-1.0, 1.0], size=(n, K, d))
            x, z = s_hat.copy(), zeta.copy()
            x[c.i] = s
            for k in range(K + 1):
                assert np.all(lo_s[:, k] - 1e-9 <= x[rows]) and np.all(x[rows] <= hi_s[:, k] + 1e-9), (name, k)
                assert np.all(lo_z[:, k] - 1e-9 <= z[rows]) and np.all(z[rows] <= hi_z[:, k] + 1e-9), (name, k)
                if trial == 0:
                    planned = c.planned[rows]
                    np.testing.assert_allclose(x[rows][planned], hi_s[planned, k], atol=1e-9)
                if k < K:
                    nxt = a * x + b * sign[:, k] * umax
                    z, x = c.V @ z + nxt - x, nxt


def _own_bytes(c: Controller) -> int:
    """Bytes of the arrays a controller holds (after a step) that are its own: not the run's
    shared public data (V, its powers, the unforced gains) nor views of it, nor the scenario."""
    shared = {id(v) for _, v in controller._SHARED.values()} | {id(c.V)}
    roots, seen = {}, set()

    def walk(o, depth: int) -> None:
        if id(o) in seen or depth > 5 or isinstance(o, (str, bytes, int, float)) or type(o).__module__.startswith("highspy"):
            return
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            while isinstance(o.base, np.ndarray):
                o = o.base
            if id(o) not in shared:
                roots[id(o)] = o.nbytes
            return
        items = (o.values() if isinstance(o, dict) else o if isinstance(o, (list, tuple))
                 else vars(o).values() if hasattr(o, "__dict__") else ())
        for v in items:
            walk(v, depth + 1)

    walk({k: v for k, v in vars(c).items() if k not in ("sc", "me", "phi", "phi_s")}, 0)
    return sum(roots.values())


def test_an_own_row_controller_keeps_only_the_others_parameters():
    """An own-row ("zero") controller keeps, of each other agent, its public parameters a, b,
    u_max and whether it is planned (25 bytes); its reachable-set bounds and radii, the affine
    map's rows and its plans' inputs are the own row or views of the run's shared data. Measured
    as the growth of its own arrays from a 16- to a 64-agent ring (each after one step); the
    (n, 2H+1) bounds and radii and (n, 2H, d) plan inputs kept before were about 970 bytes."""
    held = {}
    for n in (16, 64):
        sc = swarm.swarm(n, "ring", steps=10)
        setup = Setup.of(sc)
        c = make_controller(sc, 1, setup.step_V, setup.rho)
        s = np.array([a.initial for a in sc.agents])
        plan = c.make_step(0, s[0], s, s)
        assert plan.planned_inputs.shape == (1, c.K, sc.dim) and plan.all_inputs.shape == (n, c.K, sc.dim)
        np.testing.assert_array_equal(plan.all_inputs[0], plan.inputs)
        assert not plan.all_inputs[1:].any()
        held[n] = _own_bytes(c)
    assert (held[64] - held[16]) / 48 <= 32, held


@pytest.mark.parametrize("strategy", ["lp-first", "baseline"])
def test_rows_now_counts_the_lazy_cuts(strategy):
    sc = scenario.load("case_study")
    setup = Setup.of(sc)
    c = make_controller(sc, 1, setup.step_V, setup.rho, strategy)
    assert c.rows_now == c.num_rows
    s_hat = np.array([a.initial for a in sc.agents])
    c.make_step(0, s_hat[0], s_hat, s_hat)
    assert c.rows_now > c.num_rows          # step 0 needs cuts beyond the initial nine per scalar


def _iterations(h) -> int:
    return int(h.getInfoValue("simplex_iteration_count")[1])


def _same_model(a, b) -> None:
    got, want = lp_arrays(a), lp_arrays(b)
    for field in want:
        np.testing.assert_array_equal(got[field], want[field], err_msg=field)


@pytest.mark.parametrize("copy", [True, False])
def test_binaries_are_fixed_in_a_copy_of_the_relaxation_that_gets_every_change(monkeypatch, copy):
    """``_Twin.fixing``: a copy of the relaxation, made from it when first asked for, that gets
    every change the relaxation gets (column and row bounds, coefficients, added rows). Binaries
    fixed and solved there leave the relaxation at its own optimum: solving it again takes no
    simplex pivot. With the copy off (the path before) the fixings are made in the relaxation
    itself, and solving it again after them takes pivots."""
    monkeypatch.setattr(controller._Twin, "copy_for_fixing", copy)
    m = encoding.MILP()
    z = m.add_vars(3, 0.0, 1.0, integer=True, cost=[-1.0, -1.1, -1.2])
    y = m.add_vars(1, 0.0, 4.0, cost=[-0.5])
    m.add_rows(-math.inf, [3.0], ([0, 0, 0], z, [2.0, 2.0, 2.0]))            # 2(z1 + z2 + z3) <= 3
    m.add_rows(-math.inf, [0.0], ([0, 0], [y[0], z[0]], [1.0, -4.0]))         # y <= 4 z1
    twin = controller._Twin(m.build(), m.build(relaxed=True))
    relaxed = encoding.solve(twin.lp)
    assert relaxed.status == "optimal" and np.any(np.abs(relaxed.x[z] - np.round(relaxed.x[z])) > 1e-6)
    fixing = twin.fixing
    assert (fixing is not twin.lp) == copy
    cols = z.astype(np.int32)
    lower, upper = encoding.column_bounds(fixing, cols)
    fixing.changeColsBounds(3, cols, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    guess = encoding.solve(fixing)
    fixing.changeColsBounds(3, cols, lower, upper)
    assert guess.status == "optimal" and guess.objective > relaxed.objective + 0.1
    again = encoding.solve(twin.lp)
    assert again.objective == pytest.approx(relaxed.objective)
    assert (_iterations(twin.lp) == 0) == copy, _iterations(twin.lp)
    # every kind of change reaches both relaxations (and the MILP, when it is read)
    twin.changeColsBounds(1, np.array([y[0]], np.int32), np.array([0.5]), np.array([3.0]))
    twin.changeRowsBounds(1, np.array([0], np.int32), np.array([-math.inf]), np.array([2.5]))
    twin.changeCoeff(1, int(z[0]), -3.0)
    twin.addRows(1, np.array([-math.inf]), np.array([1.5]), 2, np.array([0], np.int32),
                 np.array([z[1], z[2]], np.int32), np.array([1.0, 1.0]))
    _same_model(twin.lp, twin.fixing)
    assert twin.milp.getNumRow() == twin.lp.getNumRow() == 3


def test_a_swarms_copy_of_the_relaxation_holds_its_model_after_every_step():
    """Over the 3×3 grid's first ten steps (reach bounds, margins, cost bounds and tangent cuts
    change the model every step), after each step every agent's copy for fixings holds the
    relaxation's model exactly; most agents made one (their relaxations were fractional)."""
    sc = swarm.swarm(9, "grid", rows=3, steps=12)
    checked = set()

    def same(core) -> None:
        twin = core.controller.highs
        if twin._copy is not None:
            _same_model(twin.lp, twin._copy)
            checked.add(core.id)

    sim.simulate(sc, steps=10, on_core=same)
    assert len(checked) >= 5, checked


@pytest.mark.parametrize("name, others", [("own row", None), ("cooperative", "cooperative")])
def test_the_shifted_plan_moved_through_the_plants_responses_is_the_fixed_input_lps(name, others):
    """The second guess's point (``Controller._shifted_plan``) without an LP: the relaxation's
    point with the planned inputs set to the previous plan's shifted by one step, and the own
    states and ζ̂_i moved by the plant's impulse responses, is what the LP with those inputs
    fixed finds (``shift_by_lp``, the path before): the same signal within 1e-7 and the same
    indicator truth values, for the own-row model (a 3×3 grid swarm) and the cooperative one
    (2×4, every agent's inputs planned, ζ̂ propagated increment first)."""
    sc = (swarm.swarm(9, "grid", rows=3, steps=12) if others is None
          else swarm.swarm(8, "grid", rows=2, others=others, steps=12))
    compared = []

    def check(core) -> None:
        c = core.controller
        relaxed = encoding.solve(c.highs.lp)          # the step's last model, at its optimum
        if c._previous_x is None or not relaxed.has_solution:
            return
        moved = c._shifted_plan(relaxed.x)
        c.shift_by_lp = True
        try:
            solved = c._shifted_plan(relaxed.x)
        finally:
            del c.shift_by_lp
        if solved is None:                             # that LP is infeasible: nothing to compare
            return
        signal = np.concatenate([c._own_s.ravel(), c._own_z.ravel()])
        np.testing.assert_allclose(moved[signal], solved[signal], rtol=0, atol=1e-7)
        np.testing.assert_array_equal(c._truth_values(moved)[1], c._truth_values(solved)[1])
        compared.append(float(np.max(np.abs(moved[signal] - relaxed.x[signal]))))

    sim.simulate(sc, steps=8, on_core=check)
    assert len(compared) >= 4 * sc.n
    assert max(compared) > 0.5        # the shift moved the signal: the maps were exercised
