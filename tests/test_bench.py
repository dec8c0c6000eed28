"""Benchmarks and scale: ``python launch.py bench``, the cvxpy baseline, the swarm generator, and the
controller's ``others = "zero"`` model whose size does not grow with n."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks import baseline_cvxpy, bench
from dpmtl_core import scenario, sim, swarm
from dpmtl_core.setup import Setup
from dpmtl_core.controller import make_controller

REPO = Path(__file__).resolve().parent.parent
QUICK_TIMEOUT_S = 900.0   # the quick bench takes under two minutes on two idle cores


# ---------------------------------------------------------------------------- the quick bench

@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "quick.json"
    proc = subprocess.run([sys.executable, "launch.py", "bench", "--quick", "--out", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=QUICK_TIMEOUT_S)
    assert proc.returncode == 0, f"bench failed:\n{proc.stderr[-4000:]}"
    return json.loads(out.read_text()), proc.stdout


SCALE_KEYS = {"n", "graph", "shape", "others", "steps", "horizon", "steps_done", "complete", "exit_ok", "wall_s",
              "startup_s", "wall_per_step_ms", "wall_per_step_rest_ms", "solve_ms", "agent_median_solve_ms_max", "fallbacks", "milp",
              "rss_mib", "messages_per_step", "gossip_sdp_ms", "lambda2", "agent_specs_met", "system_spec_met"}
BASELINE_KEYS = {"t", "ours_build_ms", "ours_solve_ms", "ours_objective", "ours_rows", "ours_cols", "ours_binaries",
                 "cvxpy_construct_ms", "cvxpy_compile_ms", "cvxpy_build_ms", "cvxpy_solve_ms", "cvxpy_total_ms",
                 "cvxpy_status", "cvxpy_has_solution", "cvxpy_objective", "cvxpy_variables", "cvxpy_constraints", "cvxpy_binaries",
                 "objective_diff", "tolerance", "same_optimum", "cvxpy_plan_meets_specs", "solve_ratio", "build_ratio"}
STATS = {"median", "p95", "max", "count"}
TIGHTNESS_KEYS = {"scenario", "name", "n", "setting", "clock", "rounds", "exchange", "order", "steps", "seeds",
                  "certified_runs", "rho", "rms", "ratio", "coverage", "wall_s"}


@pytest.mark.zenoh
@pytest.mark.slow
def test_quick_bench_writes_a_table_of_finite_figures(quick):
    res, stdout = quick
    assert res["schema"] == bench.SCHEMA and res["mode"] == "quick"
    assert set(res) >= {"machine", "controller", "baseline", "end_to_end", "startup", "gossip", "controller_vs_n",
                        "scale", "tightness", "rounds", "milp", "wall_s", "command"}
    assert res["strategy"] == "lp-first"
    assert 0 < res["startup"]["served_s"] and 0 < res["startup"]["compute_s"]
    assert res["gossip"]["same_lambda2"] and res["gossip"]["n"] == 9
    assert bench.check_finite(res) == []

    c = res["controller"]
    assert c["scenario"] == "case_study" and c["steps"] == bench.QUICK.case_steps
    for key in ("solve_ms", "solve_ms_all_agents", "update_ms", "rebuild_ms"):
        assert set(c[key]) == STATS and c[key]["count"] > 0
    assert c["rows"] > 0 and c["cols"] > 0 and c["binaries"] > 0 and c["rows_after_cuts"] >= c["rows"]
    assert c["replay_steps"] == bench.QUICK.replay_steps and c["rebuild_over_update"] > 0
    st = c["strategies"]        # the old strategy beside the new one, on the same steps
    assert st["steps"] == bench.QUICK.case_steps and st["same_optimum_steps"] == st["steps"]
    assert st["lp_first_replay_matches_run"] and st["ratio_median"] > 0
    for name in ("lp-first", "baseline"):
        assert set(st[name]["solve_ms"]) == STATS and st[name]["solve_ms"]["count"] == st["steps"]
    assert st["baseline"]["milp_solves"] >= st["steps"] > 0     # the old path solves a MILP every step

    rows = res["baseline"]["rows"]
    assert [r["t"] for r in rows] == [0] and set(rows[0]) == BASELINE_KEYS
    assert rows[0]["same_optimum"] and rows[0]["cvxpy_plan_meets_specs"] and res["baseline"]["all_same_optimum"]
    assert rows[0]["cvxpy_binaries"] > rows[0]["ours_binaries"]  # no sharing, a binary per face and time

    e = res["end_to_end"]
    assert e["steps"] == bench.QUICK.case_steps and e["records_identical"], e.get("first_difference")
    assert e["inproc_wall_s"] > 0 and e["zenoh_wall_s"] > 0 and e["launch_py_wall_s"] > 0

    sweep = res["controller_vs_n"]
    assert [(r["n"], r["others"]) for r in sweep] == [(n, o) for n in bench.QUICK.sweep_n for o in ("cooperative", "zero")]
    zero = [r for r in sweep if r["others"] == "zero"]
    coop = [r for r in sweep if r["others"] == "cooperative"]
    assert len({(r["rows"], r["cols"]) for r in zero}) == 1          # the zero model does not grow with n
    assert coop[-1]["rows"] > coop[0]["rows"]                        # the cooperative one does

    scale = res["scale"]
    assert [(r["graph"], r["n"]) for r in scale] == [(g, n) for g, n, _ in bench.QUICK.scale]
    for r in scale:
        assert set(r) == SCALE_KEYS, set(r) ^ SCALE_KEYS
        assert r["complete"] and r["exit_ok"] and r["steps_done"] == bench.QUICK.scale_steps
        assert r["rss_mib"]["peak_median"] > 10          # read from /proc while the processes ran
        assert r["messages_per_step"]["outputs"] == r["n"]
        assert r["wall_per_step_ms"] > 0 and r["wall_per_step_rest_ms"] > 0   # 3 steps: the rest is steps 1..2

    tight = res["tightness"]["rows"]
    assert [(r["scenario"], r["setting"], r["clock"]) for r in tight] == [
        (key, setting, clock) for key, *_ in bench.QUICK.tightness
        for setting, clock in (("paper", "lockstep"), ("new", "lockstep"), ("new", "free"))]
    for r in tight:
        assert set(r) - {"first_certified_step"} == TIGHTNESS_KEYS, set(r) ^ TIGHTNESS_KEYS
        assert len(r["rho"]) == len(r["rms"]) == len(r["ratio"]) == 2 and min(r["ratio"]) > 0
        assert ("first_certified_step" in r) == (r["certified_runs"] > 0)
    assert all(r["certified_runs"] > 0 for r in tight if r["setting"] == "new" and r["clock"] == "lockstep")
    rounds = res["rounds"]
    assert [r["rounds"] for r in rounds] == list(bench.QUICK.rounds)
    for r in rounds:   # C4's matchings have 2 pairs: 2R exchanges a step after step 0
        assert r["records_identical"]
        assert r["exchanges_per_step"] == pytest.approx(2 * r["rounds"] * (r["steps"] - 1) / r["steps"])
        assert r["messages_per_step"] == pytest.approx(4 + 2 * r["exchanges_per_step"]) and r["zenoh_ms_per_step"] > 0
    approach = {p["path"]: p for p in res["milp"]["approach"]["paths"]}   # the old model beside the new
    old, new = approach["old: environment M, standard, HiGHS' MILP"], approach["reach M + cost bounds, standard"]
    highs = approach["reach M + cost bounds, standard, HiGHS' MILP"]
    problems = res["milp"]["approach"]["problems"]
    assert problems == 9 * 3 and old["milp_solves"] >= problems
    assert new["milp_solves"] > 0 and highs["milp_solves"] > 0    # the 3 x 3 grid needs MILP steps
    assert new["same_optimum"] == highs["same_optimum"] == problems
    planning = res["milp"]["planning"]
    assert len(planning) == 3 * 2 and all(r["time_limit_s"] == 0.5 for r in planning)
    assert all(r["binaries"] >= 2000 and r["horizon"] >= 25 for r in planning if r["encoding"] == "standard")
    for r in planning:   # the logarithmic disjunction has fewer binaries than the standard one
        other = next(o for o in planning if o["problem"] == r["problem"] and o["encoding"] != r["encoding"])
        assert (r["binaries"] < other["binaries"]) == (r["encoding"] == "log")
    for heading in ("1. Diff-MILP", "1b. The solve strategies", "2. Against the cvxpy baseline",
                    "3. case_study end to end", "3b. Agent start-up",
                    "4a. The controller against n", "4b. Scale over Zenoh", "5. Certificate tightness",
                    "6. Gossip rounds over Zenoh", "7. A router mesh", "8. The live view and the MCAP export",
                    "9a. The approach MILP", "9b. Planning problems", "3c. The gossip designs above 100 agents",
                    "4c. Generated grids in the virtual-time simulator", "10. The simulator on worker processes"):
        assert heading in stdout
    virtual = res["scale_virtual"]   # each size in its own process: an error there is a row without figures
    assert [r["grid"] for r in virtual] == [f"{r}x{c}" for r, c in bench.QUICK.scale_virtual]
    for r in virtual:
        assert "error" not in r, r
        assert r["records"] == r["n"] * bench.QUICK.scale_virtual_steps and r["rounds"] > 1
        assert r["memory_mib"]["per_agent_end"] > 0 and r["cpu_ms_per_agent"]["steady_median"] > 0
    first = res["gossip"]["first_order"]   # the designs above 100 agents against the SDP optimum
    assert all(0 < g["pairwise_gap_fraction"] <= 1 + 1e-9 and abs(g["matching_gap_fraction"] - 1) < 1e-5
               for g in first["gaps"])
    assert first["large"]["n"] == bench.QUICK.gossip_large[0] * bench.QUICK.gossip_large[1] > 100
    pool = res["pool"]
    assert pool["records_identical"] and pool["events_identical"] and pool["messages_identical"]
    mesh = res["mesh"]   # the same swarm over one router and over meshed routers
    assert (mesh["n"], mesh["routers"], mesh["steps"]) == bench.QUICK.mesh and mesh["records_identical"]
    assert mesh["one_router"]["wall_per_step_ms"] > 0 and mesh["mesh"]["wall_per_step_ms"] > 0
    view, mcap = res["live_view"]["view"], res["live_view"]["mcap"]
    assert view["steps"] == bench.QUICK.view[0] and len(view["ratios"]) == bench.QUICK.view[1]
    assert min(view["messages_received"]) >= view["steps"] * (3 * 4 + 4)   # every step's channels reached the client
    assert mcap["steps"] == bench.QUICK.view[2] and mcap["mcap_ros2_bytes_per_1000"] > mcap["mcap_bytes_per_1000"] > 0


@pytest.mark.core
def test_tightness_rows_of_the_case_study():
    """Section ``tightness`` on 2 seeds of 4 steps: ρ is the setup's (the largest over the agents,
    the second half of the steps), the RMS is over the seeds of the worst agent's error, and the
    settings are the paper's, then the new ones (R = 4 matching increment-first) for lock-step and
    free-running."""
    sc = scenario.load("case_study")
    settings = bench.tightness_settings(sc)
    assert [(s, c, v.rounds, v.exchange, v.order) for s, c, v in settings] == [
        ("paper", "lockstep", 1, "pairwise", "paper"), ("new", "lockstep", 4, "matching", "increment-first"),
        ("new", "free", 4, "matching", "increment-first")]
    paper = settings[0][2]
    row = bench.tightness_row("case_study", "paper", "lockstep", paper, 4, 2)
    assert set(row) == TIGHTNESS_KEYS and row["certified_runs"] == 0 and bench.check_finite(row) == []
    rho = Setup.of(paper.with_run(steps=4)).rho
    np.testing.assert_allclose(row["rho"], rho[2:4].mean(axis=0), rtol=1e-12)
    worst = []
    for k in range(2):
        run = sim.simulate(paper.with_run(steps=4, seed=paper.seed + k))
        zeta = np.array([[r.zeta for r in run.records if r.t == t] for t in range(4)])
        s = np.array([[r.s for r in run.records if r.t == t] for t in range(4)])
        worst.append(np.abs(zeta - s.mean(axis=1, keepdims=True)).max(axis=1))
    rms = np.sqrt(np.mean(np.array(worst) ** 2, axis=0))[2:4].mean(axis=0)
    np.testing.assert_allclose(row["rms"], rms, rtol=1e-12)
    np.testing.assert_allclose(row["ratio"], np.array(row["rho"]) / rms, rtol=1e-12)
    free = bench.tightness_row("case_study", "new", "free", settings[2][2], 4, 1)
    assert free["clock"] == "free" and free["exchange"] == "pairwise" and free["order"] == "n/a"


# ------------------------------------------------------------------------------ the baseline

@pytest.mark.core
@pytest.mark.slow
def test_cvxpy_baseline_reaches_the_controllers_optimum_at_t0():
    """Case study, agent 1, t = 0, on the inputs the simulator gives its controller: the textbook
    formulation and ours reach the same optimum within the tangent-cut tolerance N h²/4."""
    base = baseline_cvxpy
    run = bench.case_study_inproc(1)
    sc = run["scenario"]
    step = run["plans"][0].problem
    setup = Setup.of(sc)
    ctrl = make_controller(sc, 1, setup.step_V, setup.rho)
    problem = base.problem_of(sc, 1, setup.step_V, step)
    plan = ctrl.solve(step)
    assert plan.status == "optimal"
    assert tuple(plan.u) == run["result"].records[0].u      # the same step the run took
    res = base.solve(problem)
    assert res.status == "optimal"
    assert abs(res.objective - plan.objective) <= base.tolerance(sc, 1)
    assert base.tolerance(sc, 1) == pytest.approx(4 * 30 * 2 * (4 / 32) ** 2 / 4)
    assert base.satisfied(problem, res)
    assert res.binaries > ctrl.num_binaries


@pytest.mark.core
def test_baseline_tolerance_and_planned_agents():
    base = baseline_cvxpy
    sc = scenario.load("case_study")
    assert base.planned_mask(sc, 2).all()
    zero = swarm.swarm(8, "ring")
    assert base.planned_mask(zero, 3).tolist() == [False, False, True] + [False] * 5
    h = 2 * 3.0 / (zero.cost_grid - 1)
    assert base.tolerance(zero, 3) == pytest.approx(2 * zero.horizon * 2 * h * h / 4)


# --------------------------------------------------------------- others = "zero" at any size

def _t0(sc):
    return Setup.of(sc), bench.t0_inputs(sc)


@pytest.mark.core
def test_zero_model_size_does_not_grow_with_n():
    sizes = set()
    for n, graph, rows in [(5, "ring", None), (8, "grid", 2), (16, "ring", None), (32, "grid", 4)]:
        sc = swarm.swarm(n, graph, rows=rows)
        assert sc.others == "zero"
        setup = Setup.of(sc)
        c = make_controller(sc, 1, setup.step_V, setup.rho)
        sizes.add((c.num_rows, c.num_cols, c.num_binaries))
    assert len(sizes) == 1


@pytest.mark.core
@pytest.mark.slow
def test_zero_model_has_the_full_models_optimum():
    """The eliminated model against the full one written out with cvxpy (every ŝ_l and ζ̂_l, the
    others' inputs fixed at 0): the same optimum, on a grid where agent 2 has three neighbours."""
    base = baseline_cvxpy
    sc = swarm.swarm(6, "grid", rows=2)
    setup = Setup.of(sc)
    step_inputs = bench.t0_inputs(sc, agent=2)
    ctrl = make_controller(sc, 2, setup.step_V, setup.rho)
    step = ctrl.problem(*step_inputs)
    problem = base.problem_of(sc, 2, setup.step_V, step)
    plan = ctrl.solve(step)
    res = base.solve(problem)
    assert plan.status == res.status == "optimal"
    assert abs(res.objective - plan.objective) <= base.tolerance(sc, 2)
    assert abs(res.objective - plan.objective) < 1e-3   # in practice the very same optimum


def _case_study_zero():
    raw = scenario.load("case_study").resolved()
    raw["controller"]["others"] = "zero"
    return scenario.from_mapping(raw, "case_study, others = zero")


@pytest.mark.core
@pytest.mark.parametrize("make", [lambda: swarm.swarm(8, "ring"), lambda: swarm.swarm(8, "ring", order="paper"),
                                  _case_study_zero],
                         ids=["swarm-8 (a = 1, increment first)", "swarm-8 (paper order)", "case study (a = 0.1)"])
def test_zero_model_predicts_the_consensus_copy_like_the_full_recursion(make):
    """ζ̂_i of the plan equals the recursion ζ̂[k+1] = V ζ̂[k] + ŝ[k+1] − ŝ[k] (increment first:
    V(ζ̂[k] + ŝ[k+1] − ŝ[k])) with the step's mean matrix V and the others unforced (with a ≠ 1
    the others' unforced states move, so the map's constants carry their increments)."""
    sc = make()
    setup, (t, s, s_hat, zeta) = _t0(sc)
    ctrl = make_controller(sc, 1, setup.step_V, setup.rho)
    plan = ctrl.make_step(t, s, s_hat, zeta)
    V, a = setup.step_V, np.array([ag.a for ag in sc.agents])
    shat = np.array(s_hat, float)
    shat[0] = s
    z = np.array(zeta, float)
    out = [z[0].copy()]
    for k in range(ctrl.K):
        nxt = a[:, None] * shat
        nxt[0] = plan.states[k + 1]
        z = V @ (z + nxt - shat) if sc.order == "increment-first" else V @ z + nxt - shat
        shat = nxt
        out.append(z[0].copy())
    np.testing.assert_allclose(plan.centroid, np.array(out), atol=1e-6)


# ------------------------------------------------------------------------------ the generator

@pytest.mark.core
@pytest.mark.parametrize("n, graph, rows, shape", [(8, "grid", 2, (2, 4)), (32, "grid", 4, (4, 8)),
                                                  (16, "grid", None, (4, 4)), (6, "grid", 1, (1, 6))])
def test_swarm_grids_of_any_shape(n, graph, rows, shape):
    sc = swarm.swarm(n, graph, rows=rows)
    r, c = shape
    assert len(sc.edges) == r * (c - 1) + (r - 1) * c
    assert sc.neighbours(1) == tuple(x for x in (2, c + 1) if x <= n and x != 1)
    assert str(shape[0]) + "x" + str(shape[1]) in sc.description


@pytest.mark.core
def test_swarm_rejects_bad_shapes():
    with pytest.raises(ValueError, match="square number of agents, got 8"):
        swarm.swarm(8, "grid")
    with pytest.raises(ValueError, match="rows must be a positive divisor"):
        swarm.swarm(8, "grid", rows=3)
    with pytest.raises(ValueError, match="rows applies to a grid only"):
        swarm.swarm(8, "ring", rows=2)


@pytest.mark.core
def test_swarm_controller_mode_by_size():
    assert swarm.swarm(4).others == "cooperative"
    assert swarm.swarm(5).others == "zero"
    assert swarm.SWARM_COOPERATIVE_MAX == 4
    assert swarm.swarm(32, others="cooperative").others == "cooperative"


@pytest.mark.core
@pytest.mark.parametrize("n", [2, 5, 8, 32])
def test_swarm_tasks_are_reachable_and_compatible(n):
    """Every agent can reach its goal box (with r_min) within the window at full speed, and every
    goal lies inside the system task's box."""
    sc = swarm.swarm(n)
    centre = sc.regions["Centre"]
    for a in sc.agents:
        goal = sc.regions[f"Goal{a.id}"]
        window = a.formula.horizon
        x = np.array(a.initial)
        lo, hi = np.array(goal.lo) + sc.r_min, np.array(goal.hi) - sc.r_min
        gap = np.maximum(lo - x, 0) + np.maximum(x - hi, 0)
        assert np.all(gap <= a.u_max * abs(a.b) * (window - 1)), (a.id, gap)
        assert np.all(np.array(goal.lo) >= np.array(centre.lo)) and np.all(np.array(goal.hi) <= np.array(centre.hi))
    assert sc.system.horizon == window and sc.horizon == window
    assert sc.system_text == f"F[0,{window}) in(Centre)"


@pytest.mark.core
@pytest.mark.slow
def test_swarm_of_six_meets_every_task_in_process():
    sc = swarm.swarm(6, "ring", steps=12)
    result = sim.simulate(sc)
    s = result.summary
    assert s["fallbacks"] == 0
    assert all(v["satisfied"] for v in s["agent_spec"].values()), s["agent_spec"]
    assert s["system_spec"]["satisfied"]


# ------------------------------------------------------------------------------ helpers

@pytest.mark.core
def test_check_finite_and_stats():
    assert bench.check_finite({"a": [1, 2.0, {"b": True, "c": "x"}]}) == []
    assert bench.check_finite({"a": [1, math.nan], "b": None, "c": {"d": math.inf}}) == ["a[1]", "b", "c.d"]
    st = bench.stats([1.0, 2.0, 3.0, math.nan])
    assert st == {"median": 2.0, "p95": pytest.approx(2.9), "max": 3.0, "count": 3}
    assert bench.stats([])["count"] == 0


@pytest.mark.core
def test_proc_status_reads_this_process():
    st = bench.proc_status(os.getpid())
    assert st["VmHWM"] >= st["VmRSS"] * 0.5 > 1.0
    assert bench.proc_status(2 ** 22 + 12345) == {}
