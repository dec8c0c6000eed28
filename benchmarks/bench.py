"""``python -m benchmarks [--quick] [--out FILE] [--strategy S]`` (``python launch.py bench``): how fast the controller and the runtime are.
(``--faults``: the fault matrix of :mod:`benchmarks.faults` instead.)

Prints a table on stdout (progress on stderr) and writes the figures as JSON to ``FILE``
(default ``runs/bench-<UTC time>.json``). ``--quick`` is a smoke run of every section with tiny
sizes (under two minutes on two cores); the full run takes much longer (the case study runs 500
steps twice, and the scale section runs up to 32 agent processes). Timings are wall clock on
whatever else the machine is doing: ``machine.load_avg`` records the load before and after.

Sections (the JSON keys):

``controller``
    The case study (``case_study``) in process: agent 1's per-step Diff-MILP solve time (median,
    p95, max; ``make_step``, lazy tangent cuts included) and every agent's, the MILP size
    (``rows`` before lazy cuts, ``rows_after_cuts`` at the end of the replay), and build once and
    update in place against rebuilding every step: agent 1's recorded step problems of the first
    ``replay_steps`` steps replayed both ways (``update_ms``, ``rebuild_ms`` = build + solve,
    their median ratio). ``strategies``: every recorded step problem of agent 1 solved by a fresh
    controller of each strategy (``lp-first``, the default, and ``baseline``, a MILP from scratch
    every round of cuts), one after the other on each step, so both meet the same steps and the
    same load: solve and step times, MILP solves, ``ratio_median`` and ``ratio_total``
    (baseline / lp-first), ``same_optimum_steps`` (same attempt, costs within N h²/4 plus both
    MIP gaps) and ``lp_first_replay_matches_run`` (the replay applied the run's inputs).
``baseline``
    Side by side with ``benchmarks.baseline_cvxpy`` (the textbook encoding built with cvxpy and
    solved by HiGHS through cvxpy) on the same per-step problem, at the steps in ``rows[*].t``
    (the problem of the controller's first attempt at that step, realised past included). Per
    row: our build (a fresh ``Controller``) and solve (``make_step`` in place) against cvxpy's
    build (expressions + compilation) and solve (HiGHS), sizes, the two objectives, the
    tangent-cut tolerance N h²/4 and ``same_optimum``; ``solve_ratio`` and ``build_ratio`` are
    cvxpy / ours. Where cvxpy finds no solution within ``time_limit_s`` (``cvxpy_has_solution``
    false: no ``cvxpy_objective``, and ``solve_ratio`` is a lower bound), our plan is pinned into
    the cvxpy model to check that both formulations accept it at the same cost
    (``ours_feasible_in_cvxpy``, ``ours_objective_in_cvxpy``).
``end_to_end``
    The case study, ``steps`` steps, in process and over Zenoh (embedded router, recorder in this
    process, one OS process per agent): total wall time (process start-up included), time to the
    first completed step and per step after it, their ratios, and whether both transports gave
    the same records (docs/design.md D1); ``launch_py_wall_s``: ``python launch.py --steps N`` timed as a
    user runs it (launcher start-up, router, agent processes, report and plots).
``startup``
    An agent process from start to ready for step 0 (:mod:`benchmarks.startup`), median of
    ``repeats``: handed the launcher's setup (``served_s``) and computing its own
    (``--setup compute``, ``compute_s``), and their ratio.
``gossip``
    Boyd's SDP for a grid (8×8: 64 agents) with the default solver and with SCS through cvxpy,
    wall and CPU seconds, their ratios and both λ2 (``same_lambda2``: within 1e-7).
    ``first_order``: the designs used above 100 agents, their gap against the SDP optimum on a
    ring of 16 and that grid, and their design CPU time on the 25 × 40 grid
    (:func:`benchmarks.bench_gossip.first_order`).
``scale_virtual``
    Generated grid swarms of 64, 256 and 1,000 agents in the virtual-time simulator, each in a
    fresh process: setup, CPU per agent of the approach and steady steps, solve medians, memory
    per agent (:mod:`benchmarks.bench_scale`).
``controller_vs_n``
    The controller alone against n (generated ``swarm`` on a ring, agent 1 at t = 0) with
    ``others = "cooperative"`` and ``"zero"``: rows, columns, binaries, build ms, first solve
    (cold: lazy cuts from scratch) and a re-solve with the cuts in place. Each point runs in a
    child process with a time limit; ``complete`` is false when it was cut off (the solve figure
    is then a lower bound).
``scale``
    ``swarm`` scenarios over Zenoh, one process per agent: per row n, graph and grid shape, the
    controller mode, wall per step (after the first step, and over the second half of the steps,
    once the agents have reached their goals) and start-up, per-agent solve ms,
    MILP size per agent, resident memory per agent process (peak VmHWM and last VmRSS from
    ``/proc/<pid>/status``, in MiB), messages per step, the gossip SDP time, and how many agent
    specs and whether the system spec were met (evaluated only when the run has ≥ H steps).
``tightness``
    How tight the certificate is, in process, per scenario (the case study, ``swarm(8, "ring")``,
    ``swarm(32, "grid", rows=4)``) and setting: ``paper`` lock-step (R = 1, pairwise, paper
    order), ``new`` lock-step (the swarm generator's rounds, exchange and order; for a scenario
    whose own are the paper's, :data:`NEW_SETTINGS`), and ``new`` free-running
    (:func:`dpmtl_core.freesim.simulate_free` of the same scenario: R gossip wakes per period,
    pairwise, the lock-step orders do not apply; the certified flags and ρ are the records').
    Per row, over ``seeds`` seeded runs of ``steps`` steps: ``certified_runs`` (runs with a step
    at which every agent is certified), ``first_certified_step`` (the median over those runs of
    the first such step; absent when none certifies) and, per coordinate d, ``rho`` (ρ_d, the
    largest over the agents, averaged over the second half of the steps), ``rms`` (the RMS over
    the seeds of the worst agent's error max_i |ζ_i,d − η_d|, averaged over the same steps) and
    ``ratio`` = rho / rms (≥ 1 where the bound holds: the lock-step ρ bounds exactly that RMS;
    0 where the error is exactly 0); ``coverage`` (the mean over the runs of
    :func:`dpmtl_core.metrics.rho_coverage`) and ``wall_s``.

``mesh``
    ``swarm(n)`` (one gossip round a step; 48 agents, 6 steps in the full run) over one embedded
    router and over a mesh of 3 routers on loopback ports, each connected to every other (what
    ``launch.py --hosts`` builds), agents dealt round-robin: wall per step after the first step and
    start-up of each, their ratios (mesh / one router) and ``records_identical``. Also
    ``python -m benchmarks.bench_mesh [--n N] [--routers K] [--steps S]``.

``pool``
    The 8×8 grid swarm, 20 steps in process, serial and on two worker processes (``--workers 2``)
    side by side: wall and CPU seconds, their ratio, supersteps per step, records, events and
    message counts checked equal (:mod:`benchmarks.bench_pool`).
``milp``
    The swarm's approach MILP by big-M source and encoding, side by side, and planning problems
    with many binaries under each encoding, with a time limit per solve (:mod:`benchmarks.bench_milp`).

Messages per step: ``outputs`` published (one per agent), ``deliveries`` of outputs to
subscribed neighbours (2|E|), ``gossip`` exchanges (a query and its reply), ``truth`` records
to the recorder (one per agent), and ``total`` = outputs + deliveries + 2·gossip + truth.

Every figure in the JSON is a finite number, a bool or a string.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import secrets
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from agents.launcher import agent_command
from agents.supervise import Children, Signals, StdoutToStderr
from benchmarks import baseline_cvxpy, bench_milp, bench_pool, bench_scale
from benchmarks.bench_scale import proc_status
from benchmarks.bench_gossip import first_order_lines
from dpmtl_core.controller import STRATEGIES
from dpmtl_core.metrics import spread
from dpmtl_core.swarm import swarm

SCHEMA = "dpmtl-bench/1"
#: The directory that holds this package (the working directory of the bench's child processes).
SOURCE_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Sizes:
    """What a bench run measures, by mode."""

    case_steps: int                       # case study in process and over Zenoh
    replay_steps: int                     # update in place against rebuild
    baseline_t: tuple[int, ...]           # steps compared with the cvxpy baseline
    sweep_n: tuple[int, ...]              # controller against n
    sweep_timeout_s: float
    scale: tuple[tuple[str, int, int | None], ...]   # (graph, n, grid rows)
    scale_steps: int
    run_timeout_s: float                  # one run over Zenoh
    launch_steps: int                     # ``python launch.py --steps N`` as a user runs it
    startup_repeats: int                  # agent start-ups timed (median)
    gossip_grid: tuple[int, int]          # the SDP's graph (rows, cols)
    gossip_repeats: int
    gossip_large: tuple[int, int] = (25, 40)   # the first-order designs' time at scale (rows, cols)
    # generated grids in the virtual-time simulator: (rows, cols) each, and the steps of a run
    scale_virtual: tuple[tuple[int, int], ...] = bench_scale.SIZES
    scale_virtual_steps: int = bench_scale.STEPS
    # certificate tightness: (scenario, steps, lock-step seeds, free-running seeds)
    tightness: tuple[tuple[str, int, int, int], ...] = ()
    # the cost of gossip rounds over Zenoh: the case study's steps at each R (matching rounds)
    rounds: tuple[int, ...] = (1, 4, 16)
    rounds_steps: int = 3
    # a swarm over a router mesh against one router: (agents, routers, steps)
    mesh: tuple[int, int, int] = (48, 3, 6)
    # the live view and the MCAP export: (steps over Zenoh, pairs without/with the view, steps exported)
    view: tuple[int, int, int] = (5, 1, 5)
    # the simulator serial and on worker processes: (agents of the grid swarm, rows, steps, workers)
    pool: tuple[int, int, int, int] = (8, 2, 8, 2)


#: Quick: every section on its smallest cases (the suite runs it; the full bench has the rest):
#: scale over Zenoh on the cooperative 4-ring and the own-row 2 × 4 grid, tightness on the case
#: study and the generated 8-ring, gossip rounds at R = 1 and 16.
QUICK = Sizes(case_steps=5, replay_steps=3, baseline_t=(0,), sweep_n=(4, 8), sweep_timeout_s=90.0,
              scale=(("ring", 4, None), ("grid", 8, 2)),
              scale_steps=3, run_timeout_s=180.0, launch_steps=3, startup_repeats=1, gossip_grid=(3, 3),
              gossip_repeats=1, gossip_large=(10, 11), scale_virtual=((3, 3),), scale_virtual_steps=10, tightness=(("case_study", 6, 2, 2), ("ring8", 4, 2, 1)),
              rounds=(1, 16), mesh=(4, 2, 2))
FULL = Sizes(case_steps=500, replay_steps=30, baseline_t=(0, 1, 2, 5, 10, 20), sweep_n=(4, 8, 16, 32),
             sweep_timeout_s=600.0,
             scale=(("ring", 4, None), ("ring", 8, None), ("ring", 16, None), ("ring", 32, None),
                    ("grid", 4, None), ("grid", 8, 2), ("grid", 16, None), ("grid", 32, 4)),
             scale_steps=50, run_timeout_s=3600.0, launch_steps=500, startup_repeats=5, gossip_grid=(8, 8),
             gossip_repeats=3, tightness=(("case_study", 60, 8, 8), ("ring8", 50, 4, 2), ("grid32", 50, 2, 1)),
             rounds_steps=100, view=(100, 3, 500), pool=(64, 8, 20, 2))

#: The agents' barrier time-out in the bench runs: 32 processes starting on two cores take longer
#: than the default 30 s to all be up.
BARRIER_TIMEOUT_S = 300.0


_T0 = time.perf_counter()


def _log(msg: str) -> None:
    print(f"bench [{time.perf_counter() - _T0:6.1f} s]: {msg}", file=sys.stderr, flush=True)


def stats(values: Sequence[float]) -> dict[str, float]:
    """Median, 95th percentile and maximum (ms or s, as given)."""
    a = [float(v) for v in values if math.isfinite(v)]
    return {**{k: v or 0.0 for k, v in spread(a).items()}, "count": len(a)}


# -------------------------------------------------------------------------- in process

def case_study_inproc(steps: int, strategy: str = "lp-first") -> dict[str, Any]:
    """The case study in process, with agent 1's plans (and their problems) and each step's end time."""
    from dpmtl_core import scenario, sim

    sc = scenario.load("case_study").with_run(steps=steps)
    ends: list[float] = []
    plans: list[Any] = []
    start = time.perf_counter()
    result = sim.simulate(sc, strategy=strategy, on_step=lambda t, recs: ends.append(time.perf_counter()),
                          on_core=lambda core: plans.append(core.plan) if core.id == 1 else None)
    wall = time.perf_counter() - start
    return {"scenario": sc, "result": result, "plans": plans, "wall_s": wall, "strategy": strategy,
            "first_step_s": ends[0] - start, "step_ends": ends}


def strategies_side_by_side(sc, plans: list[Any], steps: int) -> dict[str, Any]:
    """Agent 1's recorded step problems solved by a fresh controller of each strategy, one
    after the other on every step (same steps, same load): solve and step times, MILP solves,
    and whether both reached the same optimum (the same attempt, costs within N h²/4 plus both
    MIP gaps: both cut sets are lazy)."""
    from dpmtl_core.setup import Setup
    from dpmtl_core.controller import make_controller

    base = baseline_cvxpy
    setup = Setup.of(sc)
    tol = base.tolerance(sc, 1)
    ctrls = {name: make_controller(sc, 1, setup.step_V, setup.rho, name) for name in ("lp-first", "baseline")}
    times: dict[str, dict[str, list[float]]] = {name: {"solve": [], "step": [], "milp": []} for name in ctrls}
    same, worst, matches = 0, 0.0, True
    for run_plan in plans[:steps]:
        got = {}
        for name, c in ctrls.items():
            t0 = time.perf_counter()
            got[name] = c.solve(run_plan.problem)
            times[name]["step"].append((time.perf_counter() - t0) * 1e3)
            times[name]["solve"].append(got[name].solve_ms)
            times[name]["milp"].append(got[name].milp_solves)
        new, old = got["lp-first"], got["baseline"]
        matches = matches and np.array_equal(new.u, run_plan.u)
        gap = max(1e-6, 1e-4 * abs(old.objective)) + max(1e-6, 1e-4 * abs(new.objective))
        diff = abs(new.objective - old.objective) if math.isfinite(old.objective) else 0.0
        worst = max(worst, diff)
        same += int(new.attempt == old.attempt and new.certified == old.certified and diff <= tol + gap)
    out: dict[str, Any] = {"steps": len(times["lp-first"]["solve"]), "tolerance": tol,
                           "same_optimum_steps": same, "max_objective_diff": worst,
                           "lp_first_replay_matches_run": bool(matches)}
    for name, t in times.items():
        out[name] = {"solve_ms": stats(t["solve"]), "step_ms": stats(t["step"]),
                     "milp_solves": int(sum(t["milp"])), "total_s": float(sum(t["step"]) / 1e3)}
    out["ratio_median"] = out["baseline"]["solve_ms"]["median"] / out["lp-first"]["solve_ms"]["median"]
    out["ratio_total"] = out["baseline"]["total_s"] / out["lp-first"]["total_s"]
    return out


def controller_section(run: dict[str, Any], sizes: Sizes) -> tuple[dict[str, Any], dict[str, Any]]:
    """Sections ``controller`` and ``baseline`` from the in-process case-study run."""
    from dpmtl_core.setup import Setup
    from dpmtl_core.controller import make_controller

    base = baseline_cvxpy
    sc, result, plans = run["scenario"], run["result"], run["plans"]
    setup = Setup.of(sc)
    V, rho = setup.step_V, setup.rho
    builds = []
    for _ in range(3):
        t0 = time.perf_counter()
        fresh = make_controller(sc, 1, V, rho)
        builds.append((time.perf_counter() - t0) * 1e3)
    own = [r.solve_ms for r in result.records if r.agent == 1]

    _log(f"controller: both strategies on agent 1's {min(len(plans), sizes.case_steps)} steps")
    strategies = strategies_side_by_side(sc, plans, sizes.case_steps)
    _log("controller: update in place against rebuild, and the cvxpy baseline")
    kept = make_controller(sc, 1, V, rho)
    update, rebuild, diffs, compared = [], [], [], []
    for run_plan in plans[: max(sizes.replay_steps, max(sizes.baseline_t, default=-1) + 1)]:
        problem = run_plan.problem
        t0 = time.perf_counter()
        plan = kept.solve(problem)
        if problem.t < sizes.replay_steps:
            update.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        other = make_controller(sc, 1, V, rho)
        built = time.perf_counter()
        again = other.solve(problem)
        if problem.t < sizes.replay_steps:
            rebuild.append((time.perf_counter() - t0) * 1e3)
            diffs.append(abs(plan.objective - again.objective))
        if problem.t in sizes.baseline_t:
            compared.append(_compare(base, sc, problem, plan, fresh, (built - t0) * 1e3))
    controller = {
        "scenario": sc.name, "agent": 1, "steps": sc.steps, "strategy": run["strategy"],
        "rows": fresh.num_rows, "cols": fresh.num_cols, "binaries": fresh.num_binaries,
        "rows_after_cuts": kept.rows_now,
        "build_ms": float(np.median(builds)),
        "solve_ms": stats(own),
        "solve_ms_all_agents": stats([r.solve_ms for r in result.records]),
        "strategies": strategies,
        "replay_steps": len(update),
        "update_ms": stats(update), "rebuild_ms": stats(rebuild),
        "rebuild_over_update": float(np.median(rebuild) / np.median(update)),
        "replay_max_objective_diff": float(max((d for d in diffs if math.isfinite(d)), default=0.0)),
    }
    rows = [c for c in compared if c is not None]
    baseline = {
        "formulation": "cvxpy: Boolean encoding, a binary per predicate per time, tree per start, "
                       f"constant big-M {base.BIG_M:g}, all {sc.cost_grid} tangent cuts; solver=cp.HIGHS",
        "rows": rows,
        "solve_ratio": float(np.median([r["solve_ratio"] for r in rows])) if rows else 0.0,
        "build_ratio": float(np.median([r["build_ratio"] for r in rows])) if rows else 0.0,
        "all_same_optimum": bool(rows) and all(r["same_optimum"] for r in rows),
        "time_limit_s": base.TIME_LIMIT_S,
    }
    return controller, baseline


def _compare(base, sc, step, plan, controller, ours_build_ms: float) -> dict[str, Any] | None:
    """One baseline row; None when our first attempt did not stand (then the problems differ).

    When cvxpy ends without a solution (its time limit), our plan is put into the cvxpy model
    (``fix_inputs``): ``ours_feasible_in_cvxpy`` and ``ours_objective_in_cvxpy`` say whether the two
    formulations agree on it."""
    problem = base.problem_of(sc, 1, controller.V, step)
    if plan.status != "optimal":
        _log(f"baseline: t = {problem.t} skipped (controller status {plan.status!r})")
        return None
    _log(f"baseline: solving t = {problem.t} with cvxpy")
    ours_inputs = plan.all_inputs
    res = base.solve(problem)
    tol = base.tolerance(sc, problem.agent)
    have = math.isfinite(res.objective)
    row: dict[str, Any] = {
        "t": problem.t,
        "ours_build_ms": ours_build_ms, "ours_solve_ms": plan.solve_ms, "ours_objective": plan.objective,
        "ours_rows": controller.num_rows, "ours_cols": controller.num_cols, "ours_binaries": controller.num_binaries,
        "cvxpy_construct_ms": res.construct_ms, "cvxpy_compile_ms": res.compile_ms,
        "cvxpy_build_ms": res.construct_ms + res.compile_ms, "cvxpy_solve_ms": res.solve_ms,
        "cvxpy_total_ms": res.total_ms, "cvxpy_status": res.status, "cvxpy_has_solution": have,
        "cvxpy_variables": res.variables, "cvxpy_constraints": res.constraints, "cvxpy_binaries": res.binaries,
        "tolerance": tol,
        "solve_ratio": res.solve_ms / plan.solve_ms,
        "build_ratio": (res.construct_ms + res.compile_ms) / ours_build_ms,
    }
    if have:
        diff = abs(res.objective - plan.objective)
        row.update(cvxpy_objective=res.objective, objective_diff=diff,
                   same_optimum=bool(res.status == "optimal" and diff <= tol),
                   cvxpy_plan_meets_specs=bool(base.satisfied(problem, res)))
    else:
        _log(f"baseline: t = {problem.t}: no cvxpy solution ({res.status}); checking our plan in the cvxpy model")
        check = base.solve(problem, fix_inputs=ours_inputs)
        ok = check.status == "optimal" and math.isfinite(check.objective)
        row.update(same_optimum=False, cvxpy_plan_meets_specs=False, ours_feasible_in_cvxpy=bool(ok))
        if ok:
            row["ours_objective_in_cvxpy"] = check.objective
    return row


def t0_inputs(sc, agent: int = 1) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """(t, s, s_hat, zeta_hat) that agent ``agent``'s controller gets at step 0. The estimates
    before the first plan do not depend on the controller, so step 0 runs with the others
    unforced (``others = "zero"``: cheap at any n)."""
    from dpmtl_core import scenario, sim

    raw = sc.resolved()
    raw["controller"]["others"] = "zero"
    plans: list[Any] = []
    sim.simulate(scenario.from_mapping(raw, sc.source, short_run_ok=True), steps=1,
                 on_core=lambda core: plans.append(core.plan.problem) if core.id == agent else None)
    p = plans[0]
    return p.t, p.s, p.s_hat, p.zeta_hat


def sweep_point(n: int, others: str) -> None:
    """One point of ``controller_vs_n`` (run in a child process): JSON lines on stdout."""
    from dpmtl_core.setup import Setup
    from dpmtl_core.controller import make_controller

    with StdoutToStderr():
        sc = swarm(n, "ring", others=others).with_run(steps=2)
        setup = Setup.of(sc)
        t0 = time.perf_counter()
        c = make_controller(sc, 1, setup.step_V, setup.rho)
        build_ms = (time.perf_counter() - t0) * 1e3
    print(json.dumps({"n": n, "others": others, "rows": c.num_rows, "cols": c.num_cols,
                      "binaries": c.num_binaries, "build_ms": build_ms}), flush=True)
    with StdoutToStderr():
        problem = c.problem(*t0_inputs(sc))
        t0 = time.perf_counter()
        plan = c.solve(problem)
        cold_ms = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        warm = c.solve(problem)
        warm_ms = (time.perf_counter() - t0) * 1e3
    print(json.dumps({"solve_ms": cold_ms, "warm_solve_ms": warm_ms, "status": plan.status,
                      "warm_status": warm.status, "rows_after_cuts": c.rows_now,
                      "objective": plan.objective}), flush=True)


def controller_vs_n(sizes: Sizes) -> list[dict[str, Any]]:
    rows = []
    for n in sizes.sweep_n:
        for others in ("cooperative", "zero"):
            _log(f"controller vs n: n = {n}, others = {others}")
            cmd = [sys.executable, "-c", f"from benchmarks.bench import sweep_point; sweep_point({n}, {others!r})"]
            proc = subprocess.Popen(cmd, cwd=SOURCE_ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.DEVNULL, text=True, start_new_session=True)
            start = time.perf_counter()
            complete = True
            try:
                out, _ = proc.communicate(timeout=sizes.sweep_timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, _ = proc.communicate()
                complete = False
            elapsed_ms = (time.perf_counter() - start) * 1e3
            parts: dict[str, Any] = {}
            for line in out.splitlines():
                with contextlib.suppress(json.JSONDecodeError):
                    parts.update(json.loads(line))
            if "rows" not in parts:
                raise RuntimeError(f"controller vs n: n = {n}, {others}: the child process failed (status {proc.returncode})")
            complete = complete and "solve_ms" in parts
            row = {"n": n, "graph": "ring", "others": others, "rows": parts["rows"], "cols": parts["cols"],
                   "binaries": parts["binaries"], "build_ms": parts["build_ms"],
                   "solve_ms": parts.get("solve_ms", elapsed_ms), "warm_solve_ms": parts.get("warm_solve_ms", elapsed_ms),
                   "rows_after_cuts": parts.get("rows_after_cuts", parts["rows"]),
                   "status": parts.get("status", "cut off"), "complete": complete}
            rows.append(row)
    return rows


# ------------------------------------------------------------------------------- over Zenoh

class _MemorySampler(threading.Thread):
    """Samples VmHWM/VmRSS of the agent processes until stopped (the peak survives only while the
    process lives, so it is read often)."""

    def __init__(self, pids: dict[int, int], period_s: float = 0.25) -> None:
        super().__init__(daemon=True, name="dpmtl-bench-memory")
        self.pids, self.period = pids, period_s
        self.peak: dict[int, float] = {}
        self.rss: dict[int, float] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(self.period)

    def sample(self) -> None:
        for agent, pid in list(self.pids.items()):
            st = proc_status(pid)
            if "VmHWM" in st:
                self.peak[agent] = max(self.peak.get(agent, 0.0), st["VmHWM"])
            if "VmRSS" in st:
                self.rss[agent] = st["VmRSS"]

    def stop(self) -> None:
        self._halt.set()
        self.join()


def run_over_zenoh(sc, scenario_arg: str, workdir: Path, timeout_s: float,
                   strategy: str = "lp-first", routers: int = 1, view: Any = None) -> dict[str, Any]:
    """One run of ``sc`` over Zenoh: an embedded router, the recorder here (showing the run on
    ``view``, a live view, if given), one process per agent (the launcher's command line and
    :class:`agents.supervise.Children`). Returns timings, records, summary, memory and exit statuses. ``routers`` > 1: a mesh of that many routers on loopback ports, each
    connected to every other (as ``launch.py --hosts`` makes them), agent i a client of router
    (i − 1) mod ``routers``, the recorder of the first."""
    from agents import zenoh_io
    from agents.recorder import Recorder

    run_id = f"bench-{secrets.token_hex(4)}"
    ends: dict[int, float] = {}
    mesh = [f"tcp/127.0.0.1:{zenoh_io.free_port()}" for _ in range(routers)] if routers > 1 else [None]
    opened = [zenoh_io.open_router(at, config=(lambda e: zenoh_io.router_config(e, peers=[x for x in mesh if x != e]))
                                   if at else None) for at in mesh]
    endpoints = [endpoint for _, endpoint in opened]
    endpoint = endpoints[0]
    children = Children(Signals())
    rec = sampler = None
    finished = False
    try:
        rec = Recorder(sc, run_id, endpoint, workdir / run_id,
                       on_step=lambda t, records: ends.__setitem__(t, time.perf_counter()), view=view).start()
        start = time.perf_counter()
        for a in sc.agents:
            cmd = agent_command(a.id, scenario_arg, run_id, endpoints[(a.id - 1) % len(endpoints)], sc.steps,
                                sc.seed) + ["--strategy", strategy]
            cmd += ["--barrier-timeout", str(BARRIER_TIMEOUT_S), "--log-level", "WARNING"]
            children.start(a.id, cmd, workdir / f"{run_id}-agent{a.id}.log")
        sampler = _MemorySampler({i: p.pid for i, p in children.procs.items()})
        sampler.start()
        deadline = start + timeout_s
        while not finished and time.perf_counter() < deadline:
            finished = rec.wait(0.2)
            for i, status in children.exited().items():
                rec.agent_exited(i, status)
        done = time.perf_counter()
        children.wait(30.0)
        # as the launcher does: an agent that exited with status 0 had sent its last record and its
        # end, which under load may come after the recorder counted it gone (Recorder.wait_for_ends)
        rec.wait_for_ends([i for i, p in children.procs.items() if p.returncode == 0])
    finally:
        try:
            children.stop()
            if sampler is not None:
                sampler.stop()
        finally:
            try:
                summary = rec.close() if rec is not None else None
            finally:
                for router, _ in opened:
                    router.close()
    steps = sorted(ends)
    return {"finished": finished and len(steps) == sc.steps, "wall_s": done - start,
            "first_step_s": (ends[steps[0]] - start) if steps else done - start,
            "step_ends": [ends[t] for t in steps], "records": rec.records, "summary": summary,
            "codes": {i: p.returncode for i, p in children.procs.items()},
            "peak_mib": sampler.peak, "rss_mib": sampler.rss}


def _per_step_s(step_ends: list[float]) -> float:
    """Mean wall time per step after the first completed step."""
    if len(step_ends) < 2:
        return 0.0
    return (step_ends[-1] - step_ends[0]) / (len(step_ends) - 1)


def first_difference(got: Sequence[Any], want: Sequence[Any]) -> dict[str, Any] | None:
    """Where two runs' step records first differ (None: they are identical): the step, the
    agent and the fields that differ, or the two counts when one run has records the other has
    not. What a "not identical" is read from."""
    for a, b in zip(got, want):
        da, db = a.comparable(), b.comparable()
        if json.dumps(da, sort_keys=True) != json.dumps(db, sort_keys=True):
            return {"t": db["t"], "agent": db["agent"],
                    "fields": sorted(k for k in db if json.dumps(da.get(k)) != json.dumps(db[k]))}
    if len(got) != len(want):
        return {"records": len(got), "expected": len(want)}
    return None


def end_to_end_section(inproc: dict[str, Any], sizes: Sizes, workdir: Path) -> dict[str, Any]:
    """Section ``end_to_end``: the in-process run against the same run over Zenoh (the same
    strategy), wall times, per step, and whether the records are identical."""
    sc = inproc["scenario"]
    _log(f"end to end: the case study over Zenoh, {sc.steps} steps")
    net = run_over_zenoh(sc, "case_study", workdir, max(sizes.run_timeout_s, 120.0 + 5.0 * sc.steps),
                         inproc["strategy"])
    if not net["finished"]:
        raise RuntimeError(f"the case study over Zenoh did not finish: exit statuses {net['codes']}; "
                           f"logs in {workdir}")
    diff = first_difference(net["records"], inproc["result"].records)
    in_step, net_step = _per_step_s(inproc["step_ends"]), _per_step_s(net["step_ends"])
    out = {
        "scenario": sc.name, "steps": sc.steps, "agents": sc.n,
        "inproc_wall_s": inproc["wall_s"], "zenoh_wall_s": net["wall_s"],
        "wall_ratio": net["wall_s"] / inproc["wall_s"],
        "inproc_first_step_s": inproc["first_step_s"], "zenoh_first_step_s": net["first_step_s"],
        "inproc_ms_per_step": in_step * 1e3, "zenoh_ms_per_step": net_step * 1e3,
        "per_step_ratio": net_step / in_step if in_step > 0 else 0.0,
        "records_identical": diff is None,
        "zenoh_peak_rss_mib": stats(list(net["peak_mib"].values())),
    }
    if diff is not None:        # absent when identical (every figure of the result is a number)
        out["first_difference"] = diff
    return out


def rounds_section(sizes: Sizes, workdir: Path, strategy: str = "lp-first") -> list[dict[str, Any]]:
    """Section ``rounds``: the case study over Zenoh with R = 1, 4, 16 matching rounds per step
    (docs/theory.md §12): messages per step (outputs, and one request and one reply per exchange)
    and wall per step, with the records checked against the in-process run's."""
    from dpmtl_core import scenario, sim

    out = []
    for R in sizes.rounds:
        base = scenario.load("case_study").with_values({"graph.rounds": R, "graph.exchange": "matching"})
        path = workdir / f"rounds-{R}.json"     # the agents load the full scenario; --steps shortens it
        path.write_text(json.dumps(base.resolved()), encoding="utf-8")
        sc = base.with_run(steps=sizes.rounds_steps)
        _log(f"rounds: the case study over Zenoh, R = {R}, {sc.steps} steps")
        net = run_over_zenoh(sc, str(path), workdir, sizes.run_timeout_s, strategy)
        if not net["finished"]:
            raise RuntimeError(f"the R = {R} run over Zenoh did not finish: exit statuses {net['codes']}")
        inproc = sim.simulate(sc, strategy=strategy)
        m = inproc.summary["messages"]
        out.append({"rounds": R, "steps": sc.steps, "exchanges_per_step": m["gossip"] / sc.steps,
                    "messages_per_step": (m["published"] + 2 * m["gossip"]) / sc.steps,
                    "zenoh_ms_per_step": _per_step_s(net["step_ends"]) * 1e3,
                    "records_identical": [json.dumps(r.comparable(), sort_keys=True) for r in net["records"]]
                    == [json.dumps(r.comparable(), sort_keys=True) for r in inproc.records]})
        if inproc.summary["certified_from_step"] is not None:     # absent: not certified in the run
            out[-1]["certified_from_step"] = inproc.summary["certified_from_step"]
    return out


def scale_row(graph: str, n: int, rows: int | None, sizes: Sizes, workdir: Path,
              strategy: str = "lp-first") -> dict[str, Any]:
    """One ``swarm`` run over Zenoh (see the module docstring)."""
    from dpmtl_core import gossip
    from dpmtl_core.setup import Setup
    from dpmtl_core.controller import make_controller

    full = swarm(n, graph, rows=rows)
    sc = full.with_run(steps=sizes.scale_steps)
    path = workdir / f"{full.name}.json"
    path.write_text(json.dumps(full.resolved()), encoding="utf-8")
    sdp = []
    for _ in range(3):
        t0 = time.perf_counter()
        gossip.optimal_gossip(sc.adjacency)
        sdp.append((time.perf_counter() - t0) * 1e3)
    with StdoutToStderr():
        setup = Setup.of(sc)
        ctrl = make_controller(sc, 1, setup.step_V, setup.rho)
    _log(f"scale: {sc.name} ({sc.n} processes, {sc.steps} steps, others = {sc.others})")
    net = run_over_zenoh(sc, str(path), workdir, sizes.run_timeout_s, strategy)
    recs = net["records"]
    steps_done = len(net["step_ends"])
    per_agent = {}
    for r in recs:
        per_agent.setdefault(r.agent, []).append(r.solve_ms)
    counts = (net["summary"] or {}).get("messages", {})
    done_steps = max(steps_done, 1)
    outputs = counts.get("published", 0) / done_steps
    gossip_n = counts.get("gossip", 0) / done_steps
    deliveries = 2 * len(sc.edges) * (outputs / sc.n)
    truth = len(recs) / done_steps
    peak = list(net["peak_mib"].values())
    shape = f"{rows or math.isqrt(n)}x{n // (rows or math.isqrt(n))}" if graph == "grid" else "ring"
    return {
        "n": n, "graph": graph, "shape": shape, "others": sc.others, "steps": sc.steps, "horizon": sc.horizon,
        "steps_done": steps_done, "complete": bool(net["finished"]),
        "exit_ok": all(c == 0 for c in net["codes"].values()),
        "wall_s": net["wall_s"], "startup_s": net["first_step_s"],
        "wall_per_step_ms": _per_step_s(net["step_ends"]) * 1e3,
        "wall_per_step_rest_ms": _per_step_s(net["step_ends"][len(net["step_ends"]) // 2:]) * 1e3,
        "solve_ms": stats([r.solve_ms for r in recs]),
        "agent_median_solve_ms_max": float(max(np.median(v) for v in per_agent.values())) if per_agent else 0.0,
        "fallbacks": int(sum(r.fallback is not None for r in recs)),
        "milp": {"rows": ctrl.num_rows, "cols": ctrl.num_cols, "binaries": ctrl.num_binaries},
        "rss_mib": {"peak_median": float(np.median(peak)) if peak else 0.0, "peak_max": float(max(peak)) if peak else 0.0,
                    "peak_total": float(sum(peak)),
                    "last_median": float(np.median(list(net["rss_mib"].values()))) if net["rss_mib"] else 0.0},
        "messages_per_step": {"outputs": outputs, "deliveries": deliveries, "gossip": gossip_n, "truth": truth,
                              "total": outputs + deliveries + 2 * gossip_n + truth},
        "gossip_sdp_ms": float(np.median(sdp)), "lambda2": float(setup.design.lambda2),
        "agent_specs_met": int(sum(bool(v.get("satisfied")) for v in (net["summary"] or {}).get("agent_spec", {}).values())),
        "system_spec_met": bool(((net["summary"] or {}).get("system_spec") or {}).get("satisfied")),
    }


def mesh_section(n: int, routers: int, steps: int, workdir: Path, timeout_s: float = 1800.0) -> dict[str, Any]:
    """Section ``mesh``: ``swarm(n)`` (one gossip round a step) over one router, then over
    ``routers`` meshed routers on loopback ports (agents dealt round-robin): wall per step after
    the first step, start-up, their ratios, and whether both runs gave the same records."""
    full = swarm(n, rounds=1)
    path = workdir / f"{full.name}-mesh.json"
    path.write_text(json.dumps(full.resolved()), encoding="utf-8")
    sc = full.with_run(steps=steps)
    out: dict[str, Any] = {"n": n, "routers": routers, "steps": steps}
    records = {}
    for label, k in (("one_router", 1), ("mesh", routers)):
        _log(f"mesh: {sc.name}, {steps} steps over {k} router{'s' if k > 1 else ''}")
        net = run_over_zenoh(sc, str(path), workdir, timeout_s, routers=k)
        if not net["finished"]:
            raise RuntimeError(f"{label}: the run over {k} routers did not finish: exit statuses {net['codes']}")
        records[label] = [json.dumps(r.comparable(), sort_keys=True) for r in net["records"]]
        out[label] = {"wall_per_step_ms": _per_step_s(net["step_ends"]) * 1e3, "startup_s": net["first_step_s"],
                      "wall_s": net["wall_s"]}
    one, mesh = out["one_router"], out["mesh"]
    out["per_step_ratio"] = mesh["wall_per_step_ms"] / one["wall_per_step_ms"] if one["wall_per_step_ms"] else 0.0
    out["startup_ratio"] = mesh["startup_s"] / one["startup_s"] if one["startup_s"] else 0.0
    out["records_identical"] = records["one_router"] == records["mesh"]
    return out


def mesh_lines(res: dict[str, Any]) -> list[str]:
    """The comparison as a small table."""
    rows = [f"swarm({res['n']}) ring, {res['steps']} steps: one router against {res['routers']} meshed routers",
            f"{'':12s} {'wall/step ms':>12s} {'start-up s':>10s}"]
    for label in ("one_router", "mesh"):
        r = res[label]
        rows.append(f"{label.replace('_', ' '):12s} {r['wall_per_step_ms']:12.1f} {r['startup_s']:10.1f}")
    rows.append(f"mesh / one router: wall per step {res['per_step_ratio']:.2f}, start-up {res['startup_ratio']:.2f}; "
                f"records identical: {res['records_identical']}")
    return rows


# ------------------------------------------------------------------------ certificate tightness

#: The paper's lock-step settings: one pairwise exchange per step, the increment after it.
PAPER_SETTINGS = {"graph.rounds": 1, "graph.exchange": "pairwise", "estimator.order": "paper"}
#: The new settings of a scenario whose own are the paper's (the case study).
NEW_SETTINGS = {"graph.rounds": 4, "graph.exchange": "matching", "estimator.order": "increment-first"}
#: The scenarios of the section.
TIGHTNESS_SCENARIOS = {"case_study": ("case study", None), "ring8": ("swarm(8, ring)", (8, "ring", None)),
                       "grid32": ("swarm(32, grid 4x8)", (32, "grid", 4))}


def _tightness_scenario(key: str):
    from dpmtl_core import scenario
    from dpmtl_core.swarm import swarm

    shape = TIGHTNESS_SCENARIOS[key][1]
    if shape is None:
        return scenario.load(key)
    n, graph, rows = shape
    return swarm(n, graph, rows=rows)


def tightness_settings(sc) -> list[tuple[str, str, Any]]:
    """(setting, clock, scenario) of the section's three settings for scenario ``sc``."""
    paper = sc.with_values(PAPER_SETTINGS)
    own = {"graph.rounds": sc.rounds, "graph.exchange": sc.exchange, "estimator.order": sc.order}
    new = sc if own != PAPER_SETTINGS else sc.with_values(NEW_SETTINGS)
    return [("paper", "lockstep", paper), ("new", "lockstep", new), ("new", "free", new)]


def tightness_row(key: str, setting: str, clock: str, sc, steps: int, seeds: int) -> dict[str, Any]:
    """One row of section ``tightness`` (see the module docstring): ``seeds`` runs of ``sc``,
    ``steps`` steps each, seeds ``sc.seed`` + 0, 1, …, lock-step in process or free-running."""
    from dpmtl_core import freesim, metrics, sim

    run = sim.simulate if clock == "lockstep" else freesim.simulate_free
    worst, rho, firsts, coverage = [], [], [], []
    start = time.perf_counter()
    for k in range(seeds):
        result = run(sc.with_run(steps=steps, seed=sc.seed + k))
        tr = metrics.trajectories(result.records, sc.n)
        worst.append(np.max(np.abs(tr["zeta"] - tr["eta"][:, None, :]), axis=1))   # (T, d)
        rho.append(np.max(tr["rho"], axis=1))                                        # (T, d)
        every = np.flatnonzero(tr["certified"].all(axis=1))
        if every.size:
            firsts.append(int(tr["t"][every[0]]))
        cov = metrics.rho_coverage(result.records, sc.n)
        if cov is not None:
            coverage.append(cov)
    wall = time.perf_counter() - start
    half = slice(steps // 2, steps)
    rms = np.sqrt(np.mean(np.array(worst) ** 2, axis=0))[half].mean(axis=0)          # (d,)
    bound = np.mean(np.array(rho), axis=0)[half].mean(axis=0)
    row: dict[str, Any] = {
        "scenario": key, "name": sc.name, "n": sc.n, "setting": setting, "clock": clock,
        "rounds": int(sc.rounds), "exchange": sc.exchange if clock == "lockstep" else "pairwise",
        "order": sc.order if clock == "lockstep" else "n/a", "steps": steps, "seeds": seeds,
        "certified_runs": len(firsts),
        "rho": [float(x) for x in bound], "rms": [float(x) for x in rms],
        "ratio": [float(b / r) if r > 0 else 0.0 for b, r in zip(bound, rms)],
        "coverage": float(np.mean(coverage)) if coverage else 0.0, "wall_s": wall,
    }
    if firsts:
        row["first_certified_step"] = float(np.median(firsts))
    return row


def tightness_section(sizes: Sizes) -> dict[str, Any]:
    """Section ``tightness``: the first certified step and ρ against the Monte Carlo RMS of the
    worst agent's error, per scenario and setting (module docstring)."""
    rows = []
    for key, steps, seeds, free_seeds in sizes.tightness:
        sc = _tightness_scenario(key)
        for setting, clock, variant in tightness_settings(sc):
            n_seeds = seeds if clock == "lockstep" else free_seeds
            _log(f"tightness: {key}, {setting} {clock}, {n_seeds} seeds of {steps} steps")
            rows.append(tightness_row(key, setting, clock, variant, steps, n_seeds))
    return {"metric": "per coordinate: rho_d (the largest over the agents) against the RMS over the seeds of "
                      "max_i |zeta_i,d - eta_d|, both averaged over the second half of the steps",
            "rows": rows}


# ------------------------------------------------------------------------------ the live view

def live_view_cost(steps: int, pairs: int, workdir: Path, timeout_s: float = 600.0) -> dict[str, Any]:
    """Per-step wall of the case study over Zenoh without and with the live view (and a client
    subscribed to every channel), ``pairs`` times one after the other; the ratio with / without."""
    from agents.live_view import LiveView
    from benchmarks.foxglove_client import FoxgloveClient
    from dpmtl_core import scenario

    sc = scenario.load("case_study", steps=steps)
    without, with_view, received = [], [], []
    for _ in range(pairs):
        plain = run_over_zenoh(sc, "case_study", workdir, timeout_s)
        view = LiveView(sc.resolved(), port=0)
        client = FoxgloveClient(view.url)
        client.subscribe()
        view.subscribed.wait(10.0)
        try:
            watched = run_over_zenoh(sc, "case_study", workdir, timeout_s, view=view)
            client.wait_for(lambda ms: sum(m.topic == "/certificate" for m in ms) >= steps, 30.0)
            received.append(len(client.messages))
        finally:
            client.close()
            view.close()
        for r in (plain, watched):
            if not r["finished"]:
                raise RuntimeError(f"the case study over Zenoh did not finish: {r['codes']}")
        without.append(_per_step_s(plain["step_ends"]) * 1e3)
        with_view.append(_per_step_s(watched["step_ends"]) * 1e3)
    ratios = [w / p for w, p in zip(with_view, without)]
    return {"steps": steps, "pairs": pairs, "ms_per_step_without": without, "ms_per_step_with": with_view,
            "ratio_median": statistics.median(ratios), "ratios": ratios, "messages_received": received}


def mcap_size(steps: int, workdir: Path) -> dict[str, Any]:
    """MCAP bytes per 1,000 steps of the case study, with and without ``--ros2``, and the run log's."""
    from agents.live_view import write_mcap
    from agents.runlog import LOG_FILE
    import agents

    with StdoutToStderr():
        result = agents.run("case_study", transport="inproc", steps=steps, out=workdir / "mcap-run")
    out: dict[str, Any] = {"steps": steps, "log_bytes_per_1000": (result.run_dir / LOG_FILE).stat().st_size * 1000 / steps}
    for ros2 in (False, True):
        path = workdir / f"run{'-ros2' if ros2 else ''}.mcap"
        start = time.perf_counter()
        write_mcap(result.run_dir, path, ros2=ros2)
        key = "mcap_ros2" if ros2 else "mcap"
        out[f"{key}_s"] = time.perf_counter() - start
        out[f"{key}_bytes_per_1000"] = path.stat().st_size * 1000 / steps
    return out


def live_view_section(view_steps: int, pairs: int, mcap_steps: int, workdir: Path) -> dict[str, Any]:
    """Section ``live_view``: what ``--foxglove`` costs per step over Zenoh (``view_steps`` steps,
    ``pairs`` runs without and with the view, one after the other), and the MCAP export's bytes
    per 1,000 steps of the case study (``mcap_steps`` steps, in process)."""
    return {"view": live_view_cost(view_steps, pairs, workdir), "mcap": mcap_size(mcap_steps, workdir)}


def live_view_lines(res: dict[str, Any]) -> list[str]:
    """The printed rows of :func:`live_view_section`'s result."""
    v, m = res["view"], res["mcap"]
    return [f"live view (--foxglove, a client subscribed to every channel), the case study over Zenoh, "
            f"{v['steps']} steps x {v['pairs']} pairs: "
            f"{statistics.median(v['ms_per_step_without']):.1f} ms/step without, "
            f"{statistics.median(v['ms_per_step_with']):.1f} ms/step with, ratio {v['ratio_median']:.3f}",
            f"MCAP export of the case study ({m['steps']} steps), bytes per 1,000 steps: "
            f"{m['mcap_bytes_per_1000'] / 1e6:.2f} MB, with --ros2 {m['mcap_ros2_bytes_per_1000'] / 1e6:.2f} MB "
            f"(run log {m['log_bytes_per_1000'] / 1e6:.2f} MB)"]


# ------------------------------------------------------------------------------------ table

def _fmt(x: Any) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.3g}" if abs(x) < 1000 else f"{x:.0f}"
    return str(x)


def _grid(header: list[str], rows: list[list[Any]]) -> list[str]:
    cells = [header] + [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(r[k]) for r in cells) for k in range(len(header))]
    out = ["  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))) for r in cells]
    out.insert(1, "  ".join("-" * w for w in widths))
    return out


def table(res: dict[str, Any]) -> list[str]:
    """The printed table of a bench result."""
    c, b, e = res["controller"], res["baseline"], res["end_to_end"]
    lines = [f"dpmtl bench ({res['mode']}), {res['machine']['cpus']} CPUs, load {res['machine']['load_avg_start'][0]:.1f}"
             f" → {res['machine']['load_avg_end'][0]:.1f}; {res['wall_s']:.0f} s", ""]
    lines.append(f"1. Diff-MILP, {c['scenario']} agent {c['agent']}, {c['steps']} steps in process "
                 f"({c['rows']} rows → {c['rows_after_cuts']} with lazy cuts, {c['cols']} columns, {c['binaries']} binaries)")
    lines += _grid(["ms", "median", "p95", "max"], [
        ["solve, agent 1", c["solve_ms"]["median"], c["solve_ms"]["p95"], c["solve_ms"]["max"]],
        ["solve, all agents", c["solve_ms_all_agents"]["median"], c["solve_ms_all_agents"]["p95"], c["solve_ms_all_agents"]["max"]],
        [f"update in place ({c['replay_steps']} steps)", c["update_ms"]["median"], c["update_ms"]["p95"], c["update_ms"]["max"]],
        [f"rebuild every step ({c['replay_steps']} steps)", c["rebuild_ms"]["median"], c["rebuild_ms"]["p95"], c["rebuild_ms"]["max"]],
    ])
    lines.append(f"rebuild / update (median) {c['rebuild_over_update']:.2f}; build once {c['build_ms']:.1f} ms")
    st = c["strategies"]
    lines += ["", f"1b. The solve strategies side by side: agent 1's {st['steps']} recorded steps, each solved by both, "
                  "one after the other"]
    lines += _grid(["ms", "solve median", "p95", "max", "step median", "p95", "max", "MILP solves", "total s"], [
        [name, st[name]["solve_ms"]["median"], st[name]["solve_ms"]["p95"], st[name]["solve_ms"]["max"],
         st[name]["step_ms"]["median"], st[name]["step_ms"]["p95"], st[name]["step_ms"]["max"],
         st[name]["milp_solves"], st[name]["total_s"]] for name in ("baseline", "lp-first")])
    lines.append(f"baseline / lp-first: median solve {st['ratio_median']:.1f}, total {st['ratio_total']:.1f}; "
                 f"same optimum on {st['same_optimum_steps']} of {st['steps']} steps (max |diff| "
                 f"{st['max_objective_diff']:.2g}, tolerance N h²/4 = {st['tolerance']:.3g}); "
                 f"the lp-first replay repeats the run: {_fmt(st['lp_first_replay_matches_run'])}")
    lines += ["", "2. Against the cvxpy baseline (same per-step problem)"]
    lines += _grid(["t", "ours build", "ours solve", "cvxpy build", "cvxpy solve", "ours bin", "cvxpy bin",
                    "ours obj", "cvxpy obj", "|diff|", "tol", "same"],
                   [[r["t"], r["ours_build_ms"], r["ours_solve_ms"], r["cvxpy_build_ms"], r["cvxpy_solve_ms"],
                     r["ours_binaries"], r["cvxpy_binaries"], round(r["ours_objective"], 6),
                     round(r["cvxpy_objective"], 6) if r["cvxpy_has_solution"] else r["cvxpy_status"],
                     r["objective_diff"] if r["cvxpy_has_solution"] else "-", r["tolerance"], r["same_optimum"]]
                    for r in b["rows"]])
    unsolved = [r for r in b["rows"] if not r["cvxpy_has_solution"]]
    if unsolved:
        lines.append("no cvxpy solution within its time limit at t = " + ", ".join(str(r["t"]) for r in unsolved)
                     + "; our plan put into the cvxpy model: "
                     + ", ".join(f"t = {r['t']} " + (f"feasible, objective {r['ours_objective_in_cvxpy']:.6f}"
                                                     if r.get("ours_feasible_in_cvxpy") else "INFEASIBLE")
                                 for r in unsolved))
    lines.append(f"cvxpy / ours (median): solve {b['solve_ratio']:.2f}, build {b['build_ratio']:.1f}")
    lines += ["", f"3. {e['scenario']} end to end, {e['steps']} steps"]
    lines += _grid(["", "wall s", "first step s", "ms per step"], [
        ["in process", e["inproc_wall_s"], e["inproc_first_step_s"], e["inproc_ms_per_step"]],
        ["over Zenoh", e["zenoh_wall_s"], e["zenoh_first_step_s"], e["zenoh_ms_per_step"]],
    ])
    lines.append(f"Zenoh / in process: wall {e['wall_ratio']:.2f}, per step {e['per_step_ratio']:.2f}; "
                 f"same records: {_fmt(e['records_identical'])}"
                 + (f" (first difference: {e['first_difference']})" if "first_difference" in e else ""))
    lines.append(f"python launch.py --steps {e['launch_py_steps']} (as a user runs it: start-up, router, "
                 f"four agent processes, report and plots): {e['launch_py_wall_s']:.1f} s")
    st, g = res["startup"], res["gossip"]
    lines += ["", "3b. Agent start-up and the gossip design"]
    lines += _grid(["", "new", "old", "old / new"], [
        [f"agent process start to ready for step 0, s (median of {st['repeats']}; old: --setup compute)",
         st["served_s"], st["compute_s"], st["ratio"]],
        [f"gossip SDP, {g['graph']} ({g['n']} agents), s (median of {g['repeats']}; new {g['new_solver']}, "
         f"old {g['old_solver']} through cvxpy)", g["new_s"], g["old_s"], g["ratio"]],
        ["  the same, CPU s", g["new_cpu_s"], g["old_cpu_s"], g["cpu_ratio"]],
    ])
    lines.append(f"lambda2 new {g['lambda2_new']:.10f}, old {g['lambda2_old']:.10f}: same {_fmt(g['same_lambda2'])}")
    lines += ["", "3c. The gossip designs above 100 agents: their gap against the SDP optimum (n <= 64), "
              "their design time at scale"]
    lines += first_order_lines(g["first_order"])
    lines += ["", "4a. The controller against n (swarm ring, agent 1, t = 0)"]
    lines += _grid(["n", "others", "rows", "cols", "binaries", "build ms", "first solve ms", "re-solve ms", "complete"],
                   [[r["n"], r["others"], r["rows"], r["cols"], r["binaries"], r["build_ms"], r["solve_ms"],
                     r["warm_solve_ms"], r["complete"]] for r in res["controller_vs_n"]])
    lines += ["", "4b. Scale over Zenoh, one process per agent"]
    lines += _grid(["n", "graph", "others", "steps", "ms/step", "2nd half", "start s", "solve med", "solve p95", "rows", "cols",
                    "bin", "MiB/agent", "msg/step", "SDP ms", "fallbacks", "specs", "done"],
                   [[r["n"], r["shape"], r["others"], r["steps_done"], r["wall_per_step_ms"],
                     r["wall_per_step_rest_ms"], r["startup_s"],
                     r["solve_ms"]["median"], r["solve_ms"]["p95"], r["milp"]["rows"], r["milp"]["cols"],
                     r["milp"]["binaries"], r["rss_mib"]["peak_median"], r["messages_per_step"]["total"],
                     r["gossip_sdp_ms"], r["fallbacks"],
                     (f"{r['agent_specs_met']}/{r['n']}" + ("+sys" if r["system_spec_met"] else ""))
                     if r["steps_done"] >= r["horizon"] else "-",
                     r["complete"]] for r in res["scale"]])
    lines += ["", "4c. Generated grids in the virtual-time simulator (benchmarks/bench_scale.py)"]
    lines += bench_scale.lines(res["scale_virtual"])
    tight = res.get("tightness")
    if tight is not None and tight["rows"]:
        lines += ["", "5. Certificate tightness, in process: the first step at which every agent certifies (median "
                      "over the runs that do), and rho_d against the RMS over the seeds of max_i |zeta_i,d - eta_d|, "
                      "per coordinate d, both averaged over the second half of the steps"]
        dims = range(len(tight["rows"][0]["rho"]))
        per_d = [f"{name} d{d + 1}" for d in dims for name in ("rho", "RMS", "rho/RMS")]
        lines += _grid(["scenario", "setting", "clock", "R", "exchange", "order", "steps", "seeds", "certified",
                        "first step", *per_d, "coverage", "s"],
                       [[TIGHTNESS_SCENARIOS[r["scenario"]][0], r["setting"], r["clock"], r["rounds"], r["exchange"],
                         r["order"], r["steps"], r["seeds"], f"{r['certified_runs']}/{r['seeds']}",
                         r.get("first_certified_step", "never"),
                         *[v for d in dims for v in (r["rho"][d], r["rms"][d], r["ratio"][d])],
                         r["coverage"], r["wall_s"]] for r in tight["rows"]])
    if res.get("rounds"):
        lines += ["", "6. Gossip rounds over Zenoh: the case study with R matching rounds a step (one request and "
                      "one reply per exchange), records against the in-process run's"]
        lines += _grid(["R", "steps", "exchanges/step", "messages/step", "ms/step", "records identical",
                        "certified from"],
                       [[r["rounds"], r["steps"], r["exchanges_per_step"], r["messages_per_step"],
                         r["zenoh_ms_per_step"], r["records_identical"], r.get("certified_from_step", "never")]
                        for r in res["rounds"]])
    if res.get("mesh"):
        lines += ["", "7. A router mesh: " + mesh_lines(res["mesh"])[0]] + mesh_lines(res["mesh"])[1:]
    if res.get("live_view"):
        lines += ["", "8. The live view and the MCAP export"] + live_view_lines(res["live_view"])
    if res.get("milp"):
        lines += [""] + bench_milp.table(res["milp"], _grid)
    if res.get("pool"):
        lines += ["", "10. The simulator on worker processes"] + bench_pool.lines(res["pool"])
    return lines


# ------------------------------------------------------------------------------------- main

def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("highspy", "cvxpy", "eclipse-zenoh", "numpy", "scipy"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[pkg] = metadata.version(pkg)
    return out


def startup_section(sizes: Sizes) -> dict[str, Any]:
    """Section ``startup``: how long an agent process takes from start to ready for step 0,
    handed the launcher's setup (the default) against computing its own (``--setup compute``,
    as every agent did before the launcher served it)."""
    from benchmarks.startup import agent_startup_s

    served = agent_startup_s("case_study", 1, repeats=sizes.startup_repeats)
    computed = agent_startup_s("case_study", 1, repeats=sizes.startup_repeats, extra=("--setup", "compute"))
    return {"repeats": sizes.startup_repeats, "served_s": served, "compute_s": computed,
            "ratio": computed / served}


def gossip_section(sizes: Sizes) -> dict[str, Any]:
    """Section ``gossip``: Boyd's SDP for the 8×8 grid (64 agents), the structured interior-point
    method (the default) against the cvxpy path (SCS) it replaces, λ2 of both."""
    from benchmarks.bench_gossip import AGREE, first_order, grid, ring, timed
    from dpmtl_core.gossip import DEFAULT_SOLVER

    rows, cols = sizes.gossip_grid
    adj = grid(rows, cols)
    new_s, new_cpu, new_l2 = timed(adj, DEFAULT_SOLVER, sizes.gossip_repeats)
    old_s, old_cpu, old_l2 = timed(adj, "SCS", sizes.gossip_repeats)
    return {"graph": f"{rows}x{cols} grid", "n": rows * cols, "repeats": sizes.gossip_repeats,
            "new_solver": DEFAULT_SOLVER, "old_solver": "SCS",
            "new_s": new_s, "old_s": old_s, "ratio": old_s / new_s,
            "new_cpu_s": new_cpu, "old_cpu_s": old_cpu, "cpu_ratio": old_cpu / new_cpu,
            "lambda2_new": new_l2, "lambda2_old": old_l2, "same_lambda2": bool(abs(new_l2 - old_l2) <= AGREE),
            "first_order": first_order({"ring of 16": ring(16), f"{rows}x{cols} grid": adj}, sizes.gossip_large)}


def launch_py_s(steps: int, workdir: Path) -> float:
    """Wall seconds of ``python launch.py`` (the case study over Zenoh, start-up and plots
    included) as a user runs it, for ``steps`` steps."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "launch.py", "--steps", str(steps), "--out", str(workdir / "launch")],
                          cwd=SOURCE_ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"python launch.py failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall


def run(sizes: Sizes, mode: str, workdir: Path, strategy: str = "lp-first") -> dict[str, Any]:
    """Every section; returns the JSON-able result."""
    start = time.perf_counter()
    load0 = list(os.getloadavg())
    _log(f"case study in process, {sizes.case_steps} steps")
    with StdoutToStderr():
        inproc = case_study_inproc(sizes.case_steps, strategy)
        _log("controller: update in place against rebuild, and the cvxpy baseline")
        controller, baseline = controller_section(inproc, sizes)
    e2e = end_to_end_section(inproc, sizes, workdir)
    _log(f"end to end: python launch.py --steps {sizes.launch_steps}")
    e2e["launch_py_steps"] = sizes.launch_steps
    e2e["launch_py_wall_s"] = launch_py_s(sizes.launch_steps, workdir)
    _log("agent start-up")
    startup = startup_section(sizes)
    _log("gossip SDP")
    gossip = gossip_section(sizes)
    sweep = controller_vs_n(sizes)
    scale = [scale_row(g, n, r, sizes, workdir, strategy) for g, n, r in sizes.scale]
    scale_virtual = bench_scale.section(sizes.scale_virtual, sizes.scale_virtual_steps)
    with StdoutToStderr():
        tightness = tightness_section(sizes)
    rounds = rounds_section(sizes, workdir, strategy)
    mesh = mesh_section(*sizes.mesh, workdir)
    _log("live view and MCAP export")
    live = live_view_section(*sizes.view, workdir)
    _log("the approach MILP and planning problems, by encoding")
    with StdoutToStderr():
        milp = bench_milp.section(quick=sizes is QUICK)
    _log("the simulator serial and on worker processes")
    pool = bench_pool.section(*sizes.pool)
    return {
        "schema": SCHEMA, "mode": mode, "strategy": strategy,
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count() or 0, "load_avg_start": load0, "load_avg_end": list(os.getloadavg()),
                    "platform": platform.platform(), "versions": _versions()},
        "controller": controller, "baseline": baseline, "end_to_end": e2e,
        "startup": startup, "gossip": gossip,
        "controller_vs_n": sweep, "scale": scale, "scale_virtual": scale_virtual, "tightness": tightness,
        "rounds": rounds, "mesh": mesh, "live_view": live, "milp": milp, "pool": pool,
        "wall_s": time.perf_counter() - start,
    }


def check_finite(obj: Any, where: str = "") -> list[str]:
    """Paths of figures that are not finite numbers (NaN, inf, None)."""
    bad = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            bad += check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list):
        for k, v in enumerate(obj):
            bad += check_finite(v, f"{where}[{k}]")
    elif obj is None or (isinstance(obj, float) and not math.isfinite(obj)):
        bad.append(where)
    return bad


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="dpmtl bench",
        description="Measure the controller (its two solve strategies side by side), the cvxpy baseline, "
                    "the runtime over Zenoh, agent start-up, the gossip SDP and swarms of up to 32 agents: a "
                    "table on stdout, every figure as JSON. --quick runs every section at tiny sizes.")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run of every section")
    parser.add_argument("--out", type=Path, metavar="FILE",
                        help="where to write the JSON (default: runs/bench-<UTC time>.json)")
    parser.add_argument("--strategy", choices=STRATEGIES, default="lp-first",
                        help="the controller's strategy in the end-to-end and scale runs (default lp-first; "
                             "section 1b always runs both on the same steps)")
    parser.add_argument("--faults", action="store_true",
                        help="run the fault matrix instead (benchmarks/faults.py): each fault injected into a short "
                             "run, what was lost, the exit status and whether the invariant held")
    args = parser.parse_args(argv)
    if args.faults:
        from benchmarks import faults

        return faults.main(["--out", str(args.out)] if args.out else [])
    out = args.out or Path("runs") / f"bench-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')}.json"
    mode = "quick" if args.quick else "full"
    workdir = Path(tempfile.mkdtemp(prefix="dpmtl-bench-"))
    try:
        res = run(QUICK if args.quick else FULL, mode, workdir, args.strategy)
    except Exception as e:
        print(f"dpmtl bench: failed: {type(e).__name__}: {e} (working files kept in {workdir})", file=sys.stderr)
        return 1
    res["command"] = ("python launch.py bench" + (" --quick" if args.quick else "")
                      + (f" --strategy {args.strategy}" if args.strategy != "lp-first" else "") + f" --out {out}")
    bad = check_finite(res)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    print("\n".join(table(res)))
    print(f"\nwritten: {out}")
    shutil.rmtree(workdir, ignore_errors=True)
    if bad:
        print(f"dpmtl bench: figures that are not finite: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
