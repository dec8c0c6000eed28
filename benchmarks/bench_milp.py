"""The approach MILP and planning problems with thousands of binaries, under each encoding.

    python -m benchmarks.bench_milp [--quick] [--only approach|planning|steady] [--problem NAME]...
                                    [--time-limit S]                      (figures as JSON)

1. ``approach``: a generated grid swarm (``swarm(64, "grid", rows=8)``; ``--quick`` the 3 × 3
   grid; ``--grid RxC``) in process for its first steps (5, ``--steps``; ``--quick`` 3: the
   approach, the agents have not reached their goals, and the old model needs a MILP every
   step; the fifth, where most agents' plans first meet the system task's certificate, is the
   hardest), every agent's recorded step problems solved by fresh controllers, one per path,
   one after the other on each step (same steps, same load): the old model (big-M from the
   environment bound, ``bounds = "environment"``, fractional steps to HiGHS' MILP solver), and
   the new one (big-M and the indicators from this step's reachable set, and the cost bounds;
   ``bounds = "reach"``) with fractional steps branched on the relaxation
   (:mod:`dpmtl_core.branching`) with tangent cuts at its nodes, or with cuts at integral
   points only (the path before), or given to HiGHS' MILP solver (the path before that), with
   the logarithmic disjunction, with the MILP updated at every change (the path before the
   twin held them), and with the guesses in the relaxation itself (the path before its copy).
   Per path: step ms (``Controller.solve``, the in-place updates included; wall and CPU)
   median / p95 / max over every agent and step, the CPU of all of them, MILP solves, and the
   largest objective difference to the old path, against HiGHS' MIP gap plus
   the lazy tangent cuts' tolerance N h²/4 (both paths add cuts lazily, so tied plans may
   differ by it).
2. ``planning``: three open-loop planning problems with thousands of binaries in the standard
   encoding (a 2-D single integrator, |u_d| <= 1, Σ|u|, the formula at every start of a few,
   as the receding horizon imposes it): a door-and-key puzzle (two nested untils over 30 and 25
   samples, a goal and a wall; horizon 54, 12 starts), many targets (one of two targets of each
   of three pairs within 40 samples around ten obstacles; horizon 40, 6 starts) and a patrol
   (four corners, each reached along one of two corridors, an until over a disjunction, around
   three posts; horizon 30, 12 starts). Each is solved with the standard and the logarithmic
   disjunction on each of :data:`PLANNING_PATHS` (big-M from the environment bound, the old
   model; from the reachable set of the start, |s[k] − s[0]|_∞ <= k u_max,
   :meth:`FormulaEncoding.set_bounds`; that with the cost bounds of :func:`encoding.cost_bounds`;
   and that with HiGHS' presolve off), under a time limit per solve: binaries, rows (and the
   rows of the O(b²) until, :func:`encoding.encode`'s ``until = "pairs"``), status, seconds to
   the proven optimum (or the limit), the objective and the proven bound. ``--quick`` solves
   the last path only, 0.5 s per solve.

3. ``steady``: the generated swarm ``swarm(64, "grid", rows=8)`` free-running on virtual time
   (:func:`dpmtl_core.freesim.simulate_free`) for ``steady_steps`` steps, three times in one
   process: the path before the last two changes (every step re-runs the estimator's whole
   fixed-lag window, and the MILP twin gets every change as it comes), the path before the
   last (the guesses fix binaries in the relaxation itself, and the shifted plan's point is an
   LP) and the current one (the window's filters kept, the MILP's changes held until it is
   read, the guesses in a copy of the relaxation, the shifted plan's point from the plant's
   responses). Per path: CPU per agent per step (process time, the core's whole step:
   estimator, messages, model updates and solves) on the steps from 8 on, where the agents are
   at their goals (and, for comparison, on steps 0..4, the approach, set-up included), the LP
   runs and simplex pivots per agent per step on those steps, and whether the records are the
   current path's (the guesses' LPs may end at another tied plan, D2).

This is section ``milp`` of ``python launch.py bench`` (:mod:`benchmarks.bench`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import time
from typing import Any

import numpy as np

from dpmtl_core import controller, encoding, freerun, mtl, sim
from dpmtl_core.controller import make_controller
from dpmtl_core.freesim import simulate_free
from dpmtl_core.setup import Setup
from dpmtl_core.swarm import swarm

#: The approach paths: (name, big-M bounds, encoding, the parts of the path before it uses:
#: "highs", a fractional step goes to HiGHS' MILP solver instead of the branching on the
#: relaxation; "eager", the MILP twin gets every change as it comes; "integral cuts", tangent
#: cuts only at integral points, not at fractional ones and in the tree; "one lp", the guesses
#: fix binaries in the relaxation itself and the shifted plan's point is an LP).
PATHS = (("old: environment M, standard, HiGHS' MILP", "environment", "standard", ("highs", "integral cuts")),
         ("reach M + cost bounds, standard", "reach", "standard", ()),
         ("the same, cuts at integral points only", "reach", "standard", ("integral cuts",)),
         ("reach M + cost bounds, standard, HiGHS' MILP", "reach", "standard", ("highs", "integral cuts")),
         ("reach M + cost bounds, log", "reach", "log", ()),
         ("reach M, standard, MILP updated eagerly", "reach", "standard", ("eager",)),
         ("reach M, standard, guesses in the relaxation", "reach", "standard", ("one lp",)))


@contextlib.contextmanager
def _old_paths(parts: tuple[str, ...]):
    """The parts named as before, the rest as now, for the block: those of :data:`PATHS`, and
    "estimator", the free-running estimator re-runs its whole window every step."""
    C, T = controller.Controller, controller._Twin
    saved = freerun.FreeEstimator.reuse_filters, T.lazy, T.copy_for_fixing, C.branch, C.node_cuts, C.shift_by_lp
    freerun.FreeEstimator.reuse_filters = "estimator" not in parts
    T.lazy = "eager" not in parts
    T.copy_for_fixing = "one lp" not in parts
    C.branch = "highs" not in parts
    C.node_cuts = "integral cuts" not in parts
    C.shift_by_lp = "one lp" in parts
    try:
        yield
    finally:
        freerun.FreeEstimator.reuse_filters, T.lazy, T.copy_for_fixing, C.branch, C.node_cuts, C.shift_by_lp = saved


def _with_encoding(sc, kind: str):
    from dpmtl_core.scenario import from_mapping

    raw = sc.resolved()
    raw["controller"]["encoding"] = kind
    return from_mapping(raw, sc.source, short_run_ok=True)


def approach(steps: int, rows: int = 2, cols: int = 4) -> dict[str, Any]:
    """Section ``approach`` (module docstring) on a ``rows`` × ``cols`` grid swarm."""
    sc = swarm(rows * cols, "grid", rows=rows)
    problems: dict[int, list[Any]] = {}
    sim.simulate(sc, steps=steps, on_core=lambda core: problems.setdefault(core.id, []).append(core.plan.problem))
    setup = Setup.of(sc)
    times = {name: [] for name, *_ in PATHS}
    cpu = {name: [] for name, *_ in PATHS}
    milp = {name: 0 for name, *_ in PATHS}
    worst = {name: 0.0 for name, *_ in PATHS}
    same = {name: 0 for name, *_ in PATHS}
    h = 2 * sc.agents[0].u_max / (sc.cost_grid - 1)
    tol = 2 * sc.horizon * sc.dim * h * h / 4
    count = 0
    for agent, probs in sorted(problems.items()):
        ctrls = {name: make_controller(_with_encoding(sc, kind), agent, setup.step_V, setup.rho, bounds=bounds)
                 for name, bounds, kind, _ in PATHS}
        parts = {name: old for name, _, _, old in PATHS}
        for problem in probs:
            got = {}
            for name, c in ctrls.items():
                with _old_paths(parts[name]):
                    t0, c0 = time.perf_counter(), time.process_time()
                    got[name] = c.solve(problem)
                    times[name].append((time.perf_counter() - t0) * 1e3)
                    cpu[name].append((time.process_time() - c0) * 1e3)
                milp[name] += got[name].milp_solves
            ref = got[PATHS[0][0]].objective
            count += 1
            for name, plan in got.items():
                diff = abs(plan.objective - ref)
                worst[name] = max(worst[name], diff)
                same[name] += int(diff <= tol + 2e-4 * abs(ref) + 2e-6)
    old = float(np.median(times[PATHS[0][0]]))
    paths = [{"path": name, "bounds": bounds, "encoding": kind,
              "step_ms": {"median": float(np.median(times[name])), "p95": float(np.percentile(times[name], 95)),
                          "max": float(np.max(times[name]))},
              "cpu_ms_median": float(np.median(cpu[name])), "cpu_ms_total": float(np.sum(cpu[name])),
              "milp_solves": milp[name], "max_objective_diff": worst[name], "same_optimum": same[name],
              "speedup_median": old / float(np.median(times[name])),
              "cpu_speedup_median": float(np.median(cpu[PATHS[0][0]])) / float(np.median(cpu[name]))}
             for name, bounds, kind, _ in PATHS]
    return {"scenario": f"swarm({sc.n}, grid {rows}x{cols})", "steps": steps, "agents": sc.n, "problems": count,
            "tolerance": tol, "paths": paths}


def steady(steps: int, rows: int = 8, first: int = 8) -> dict[str, Any]:
    """Section ``steady`` (module docstring): CPU per agent per step from step ``first`` on."""
    sc = swarm(rows * rows, "grid", rows=rows, steps=steps)
    out, records = [], {}
    runs = {"lp": 0, "pivots": 0}
    real_solve = encoding.solve

    def counted(highs):
        result = real_solve(highs)
        runs["lp"] += 1
        runs["pivots"] += int(highs.getInfoValue("simplex_iteration_count")[1])
        return result

    paths = (("before: window re-run, MILP updated eagerly, one LP", ("estimator", "eager", "one lp")),
             ("before: guesses in the relaxation, shifted plan by an LP", ("one lp",)), ("now", ()))
    for name, old in paths:
        marks: dict[int, tuple[float, int, int]] = {}

        def mark(t: int, _recs) -> None:
            marks[t] = (time.process_time(), runs["lp"], runs["pivots"])

        encoding.solve = counted
        try:
            with _old_paths(old):
                mark(-1, None)
                run = simulate_free(sc, on_step=mark)
        finally:
            encoding.solve = real_solve
        per = sc.n * (steps - first)
        cpu, lp, pivots = (b - a for a, b in zip(marks[first - 1], marks[steps - 1]))
        records[name] = [repr(r.comparable()) for r in run.records]
        solve = [r.solve_ms for r in run.records if r.t >= first]
        out.append({"path": name, "cpu_ms_per_agent_step": cpu / per * 1e3, "solve_ms_median": float(np.median(solve)),
                    "lp_runs_per_agent_step": lp / per, "pivots_per_agent_step": pivots / per,
                    "approach_cpu_ms_per_agent_step": (marks[4][0] - marks[-1][0]) / (sc.n * 5) * 1e3})
    for row in out:
        row["old / this"] = out[0]["cpu_ms_per_agent_step"] / row["cpu_ms_per_agent_step"]
        row["same_records_as_now"] = records[row["path"]] == records["now"]
    return {"scenario": f"swarm({sc.n}, grid {rows}x{rows}), free-running", "steps": steps, "from_step": first,
            "paths": out}


# ---------------------------------------------------------------------------- planning problems

def _box(lo, hi) -> mtl.Box:
    return mtl.Box(lo, hi)


#: Ten unit obstacles of the many-targets problem.
_OBSTACLES = {f"O{i}": _box([x, y], [x + 1, y + 1]) for i, (x, y) in enumerate(
    [(2, -1), (-3, -3), (-1, 2), (3, 3), (-4, 2), (1, -4), (-2, -6), (4, -3), (-6, -1), (6, 1)])}
_CORRIDOR = "(in(H) | in(V))"

#: name: (formula, regions, starts, state at start 0, environment bound): the formula is imposed
#: at every start 0..starts − 1, as the receding horizon imposes a task at every start of a plan.
PLANNING = {
    # a door that may be crossed only after its key, then a second door and key inside the first
    "door-and-key": (
        "(notin(D1) U[0,30) (in(K1) & (notin(D2) U[0,25) in(K2)))) & F[0,30) in(Goal) & G[0,30) notin(W)",
        {"D1": _box([4, -3], [6, 3]), "K1": _box([-3, 3], [-1, 5]), "D2": _box([-6, -2], [-4, 2]),
         "K2": _box([1, 6], [3, 8]), "Goal": _box([8, -1], [10, 1]), "W": _box([-2, -6], [2, -2])},
        12, (0.0, 0.0), 20.0),
    # several disjunctions: one of two targets of each of three pairs, around ten obstacles
    "many-targets": (
        "F[0,40) (in(T1) | in(T2)) & F[0,40) (in(T3) | in(T4)) & F[0,40) (in(T5) | in(T6)) & G[0,40) ("
        + " & ".join(f"notin({k})" for k in _OBSTACLES) + ")",
        {"T1": _box([5, 5], [6, 6]), "T2": _box([-6, 5], [-5, 6]), "T3": _box([5, -6], [6, -5]),
         "T4": _box([-6, -6], [-5, -5]), "T5": _box([0, 8], [1, 9]), "T6": _box([8, 0], [9, 1]), **_OBSTACLES},
        6, (0.0, 0.0), 15.0),
    # four corners, each reached along one of two corridors (an until over a disjunction), around three posts
    "patrol": (
        " & ".join(f"({_CORRIDOR} U[0,30) in({t}))" for t in "ABCE")
        + " & G[0,30) (notin(P1) & notin(P2) & notin(P3))",
        {"A": _box([4, -1], [6, 1]), "B": _box([-1, 4], [1, 6]), "C": _box([-6, -1], [-4, 1]),
         "E": _box([-1, -6], [1, -4]), "H": _box([-10, -1.5], [10, 1.5]), "V": _box([-1.5, -10], [1.5, 10]),
         "P1": _box([2, -0.5], [3, 0.5]), "P2": _box([-0.5, 2], [0.5, 3]), "P3": _box([-3, -0.5], [-2, 0.5])},
        12, (0.0, 0.0), 15.0),
}

#: The planning paths: (name, big-M source, cost bounds, HiGHS options). Big-M from the
#: environment bound (the old model) or from the start's reachable set; the cost bounds of
#: :func:`encoding.cost_bounds` (walks between the boxes); HiGHS' presolve off (chosen by
#: measurement: on these models presolve took the whole minute).
PLANNING_PATHS = (("environment M", "environment", False, {}),
                  ("reach M", "reach", False, {}),
                  ("reach M + cost bounds", "reach", True, {}),
                  ("reach M + cost bounds, presolve off", "reach", True, {"presolve": "off"}))


def _walk_cost(leaves, start: np.ndarray):
    """The walk bound of :func:`encoding.cost_bounds`: a plan at p_1 in box B_1, then p_2 in B_2,
    … costs Σ|u| >= |p_1 − s[0]|_1 + Σ |p_(i+1) − p_i|_1 >= the L1 distance from s[0] to B_1 plus
    those between consecutive boxes; ``None`` for a leaf that is not a box to be in."""
    def cost(order: tuple[int, ...]) -> float | None:
        boxes = [leaves[leaf].region for leaf in order]
        if not all(isinstance(leaves[leaf], mtl.InRegion) and not leaves[leaf].negated
                   and isinstance(box, mtl.Box) for leaf, box in zip(order, boxes)):
            return None
        lo, hi = np.array([box.lo for box in boxes]), np.array([box.hi for box in boxes])
        lo, hi = np.vstack([start, lo]), np.vstack([start, hi])
        gap = np.maximum(np.maximum(lo[1:] - hi[:-1], lo[:-1] - hi[1:]), 0.0)
        return float(gap.sum())
    return cost


def _leaf_cost(leaves, start: np.ndarray):
    """The cost bound of :func:`encoding.cost_bounds` for this section's plans: Σ_m |u[m]|_1 >=
    |s[k] − s[0]|_1, so a plan with s[k] in a box (shrunk by the margin) costs at least the box's
    L1 distance from s[0]; nothing is known for the other leaves."""
    def cost(leaf: int, k: int, r: float) -> float:
        node = leaves[leaf]
        if not (isinstance(node, mtl.InRegion) and not node.negated and isinstance(node.region, mtl.Box)):
            return 0.0
        lo, hi = np.array(node.region.lo) + r, np.array(node.region.hi) - r
        return float(np.sum(np.maximum(lo - start, 0.0) + np.maximum(start - hi, 0.0)))
    return cost


def planning_model(name: str, kind: str, bounds: str, costed: bool = False, until: str = "chain",
                   ) -> tuple[encoding.MILP, encoding.FormulaEncoding, Any]:
    """The MILP of a planning problem (s[k+1] = s[k] + u[k], |u_d| <= 1, min Σ|u|); with
    ``bounds = "reach"`` the states are bounded by the start's reachable box, with ``costed`` the
    cost is bounded below per disjunction; ``until`` as :func:`encoding.encode`'s."""
    text, regions, starts, start, env = PLANNING[name]
    f = mtl.parse(text, regions, dim=2)
    m = encoding.MILP()
    n = f.horizon + starts - 1
    s = m.add_vars(n * 2, -env, env).reshape(n, 2)
    u = m.add_vars((n - 1) * 2, -1.0, 1.0).reshape(n - 1, 2)
    m.set_bounds(s[0], start, start)
    rows = (n - 1) * 2
    cols = np.column_stack([s[1:].ravel(), s[:-1].ravel(), u.ravel()]).ravel()
    m.add_rows(0.0, 0.0, (np.repeat(np.arange(rows), 3), cols, np.tile([1.0, -1.0, -1.0], rows)))
    if bounds == "reach":
        k = np.arange(n, dtype=float)[:, None]
        m.set_bounds(s.ravel(), np.maximum(np.array(start) - k, -env).ravel(),
                     np.minimum(np.array(start) + k, env).ravel())
    enc = encoding.encode(m, f, s, range(starts), 0.05, kind, until)
    t = encoding.l1_cost(m, u.ravel())
    if costed:
        encoding.cost_bounds(m, enc, t, _leaf_cost(enc.leaves, np.array(start)), _walk_cost(enc.leaves, np.array(start)))
    return m, enc, s


def planning_row(name: str, kind: str, path: tuple, time_limit: float) -> dict[str, Any]:
    """One solve of one problem on one path: sizes, status, seconds (from building the model to
    HiGHS' return), objective and proven bound, and whether the plan meets the formula."""
    label, bounds, costed, options = path
    m, enc, s = planning_model(name, kind, bounds, costed)
    pairs = planning_model(name, kind, bounds, costed, until="pairs")[0]
    t0 = time.perf_counter()
    highs = m.build(time_limit=time_limit, options=options)
    if bounds == "reach":
        enc.set_bounds(highs, m.lb, m.ub)
    result = encoding.solve(highs)
    wall = time.perf_counter() - t0
    row = {"problem": name, "encoding": kind, "bounds": label, "binaries": int(m.integer.sum()),
           "rows": m.num_rows, "rows_until_pairs": pairs.num_rows, "cols": m.num_cols,
           "horizon": enc.formula.horizon, "starts": len(enc.starts), "status": result.status, "seconds": wall,
           "proven": result.status == "optimal", "time_limit_s": time_limit,
           "objective": result.objective if result.has_solution else -1.0,
           "bound": result.bound if result.bound is not None else float(highs.getInfo().mip_dual_bound)}
    if not math.isfinite(row["bound"]):
        row["bound"] = -1.0
    if result.has_solution:
        f = enc.formula
        row["meets_formula"] = bool(all(f.robustness(result.x[s], j) >= -1e-5 for j in range(PLANNING[name][2])))
    return row


def planning(time_limit: float, names=None, quick: bool = False) -> list[dict[str, Any]]:
    """Every problem on every path under each encoding; ``quick``: the last path only."""
    paths = PLANNING_PATHS[-1:] if quick else PLANNING_PATHS
    return [planning_row(name, kind, path, time_limit) for name in (names or PLANNING)
            for path in paths for kind in encoding.ENCODINGS]


def section(quick: bool) -> dict[str, Any]:
    """Section ``milp`` of the bench."""
    return {"approach": approach(3, 3, 3) if quick else approach(5, 8, 8), "planning": planning(0.5 if quick else 60.0, quick=quick),
            "steady": steady(10, rows=3) if quick else steady(20)}


def table(res: dict[str, Any], _grid) -> list[str]:
    """The printed lines of section ``milp``, laid out by the bench's ``_grid``."""
    a = res["approach"]
    lines = [f"9a. The approach MILP: {a['scenario']}, steps 0..{a['steps'] - 1}, every agent's step problem "
             f"({a['problems']}) solved by each path, one after the other"]
    lines += _grid(["path", "step ms median", "p95", "max", "CPU ms median", "CPU s, all", "MILP solves",
                    "old / this (median)", "old / this (CPU)", "max |obj - old|", "same optimum"],
                   [[p["path"], p["step_ms"]["median"], p["step_ms"]["p95"], p["step_ms"]["max"], p["cpu_ms_median"],
                     p["cpu_ms_total"] / 1e3, p["milp_solves"], p["speedup_median"], p["cpu_speedup_median"], p["max_objective_diff"],
                     f"{p['same_optimum']}/{a['problems']}"] for p in a["paths"]])
    lines.append(f"same optimum: within HiGHS' MIP gap plus the lazy cuts' N h²/4 = {a['tolerance']:.3g}")
    lines += ["", "9b. Planning problems (formula at every start of a few, Σ|u|), each encoding and path, "
                  "time limit per solve; s: to the proven optimum (status optimal) or the limit"]
    lines += _grid(["problem", "path", "encoding", "binaries", "rows", "rows, O(b²) until", "status", "s",
                    "objective", "bound"],
                   [[r["problem"], r["bounds"], r["encoding"], r["binaries"], r["rows"], r["rows_until_pairs"],
                     r["status"], r["seconds"], round(r["objective"], 4), round(r["bound"], 4)]
                    for r in res["planning"]])
    st = res["steady"]
    lines += ["", f"9c. The steady step: {st['scenario']}, steps {st['from_step']}..{st['steps'] - 1} "
                  f"(agents at their goals), per agent per step, the paths before and now in one run"]
    lines += _grid(["path", "CPU ms", "solve ms median", "LP runs", "simplex pivots", "first / this",
                    "steps 0..4: CPU ms", "records as now"],
                   [[p["path"], p["cpu_ms_per_agent_step"], p["solve_ms_median"], p["lp_runs_per_agent_step"],
                     p["pivots_per_agent_step"], p["old / this"], p["approach_cpu_ms_per_agent_step"],
                     "yes" if p["same_records_as_now"] else "no (tied plans)"] for p in st["paths"]])
    return lines


def main() -> None:
    """Print the section's figures as JSON (``python launch.py bench`` prints them as a table)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 approach steps; 0.5 s per planning solve, cost-bounded model only; "
                                                         "the steady step of a 3 x 3 grid")
    ap.add_argument("--grid", help="the approach's grid swarm, ROWSxCOLS (default 8x8; 3x3 with --quick)")
    ap.add_argument("--steps", type=int, help="the approach's steps (default 5, the fifth the hardest; 3 with --quick)")
    ap.add_argument("--only", choices=("approach", "planning", "steady"), help="one part only")
    ap.add_argument("--problem", action="append", choices=tuple(PLANNING), help="this planning problem only (repeatable)")
    ap.add_argument("--time-limit", type=float, help="seconds per planning solve (default 60, 0.5 with --quick)")
    args = ap.parse_args()
    if args.time_limit is not None and not args.time_limit > 0:
        ap.error(f"--time-limit must be positive, got {args.time_limit}")
    res = {}
    if args.only in (None, "approach"):
        grid = args.grid or ("3x3" if args.quick else "8x8")
        rows, _, cols = grid.partition("x")
        if not (rows.isdigit() and cols.isdigit() and int(rows) * int(cols) >= 2):
            ap.error(f"--grid must be ROWSxCOLS with at least two agents, got {grid!r}")
        if args.steps is not None and args.steps < 1:
            ap.error(f"--steps must be at least 1, got {args.steps}")
        res["approach"] = approach(args.steps or (3 if args.quick else 5), int(rows), int(cols))
    if args.only in (None, "planning"):
        limit = args.time_limit or (0.5 if args.quick else 60.0)
        res["planning"] = planning(limit, args.problem, args.quick)
    if args.only in (None, "steady"):
        res["steady"] = steady(10, rows=3) if args.quick else steady(20)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
