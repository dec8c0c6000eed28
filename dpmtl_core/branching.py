"""Branch and bound on a MILP's LP relaxation, each node hot-started from the last.

A step's MILP has a few dozen binaries, and its relaxation is already solved (its basis warm)
when the controller finds it fractional. HiGHS' MILP solver would start again from presolve, a
root LP and cut rounds: 30–60 ms a solve on the 8 × 8 grid's approach. Here a node is the
relaxation with some binaries fixed by their bounds, solved by dual simplex from the node
before it, about 1.5 ms (docs/design.md D14).

The search is depth first, the nearer child first, and branches on the first fractional binary
in the caller's order. The controller orders its binaries by the time of the predicate each
indicates, so a tree fixes the plan's near future first and the dynamics decide the later
indicators: on the 8 × 8 grid's first four steps that takes about 3–11 nodes a tree, where the
most fractional binary took 30–40. A node is pruned when its parent's LP cost, or its own, is
within the caller's gap of the incumbent (HiGHS' own criterion, so "optimal" means what HiGHS
means); the tree's bound is the least LP cost of its leaves. Past ``node_limit`` nodes the
search returns its best point for HiGHS' MILP solver to start from: the limit is a count, not
a time, so a run stays deterministic.

With ``separate`` (the controller's lazy tangent cuts of the quadratic cost) a node is solved
again until it wants no more cuts. Cuts hold for every point of the MILP, so the costs of the
nodes before stay lower bounds; without them a node's cost could undercut its subtree's by what
the missing cuts leave out, and the tree ended at a point that wanted cuts, which cost the
controller a second round of cuts and another tree (docs/design.md D14).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import highspy
import numpy as np

from dpmtl_core import encoding

#: Nodes (LP solves) before the search hands over to HiGHS' MILP solver; the 8 × 8 grid's
#: hardest approach step needs about 60 a tree (docs/design.md D14).
NODE_LIMIT = 400

#: A binary counts as integral within this distance of 0 or 1 (simplex vertices are exactly
#: 0 or 1; this only absorbs round-off).
INTEGRALITY_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class Tree:
    """The outcome of :func:`branch`: ``result`` the MILP's optimum (status "optimal", with the
    tree's bound) or infeasibility, or None when the node limit was reached; ``incumbent`` the
    best integral point found (a MIP start); ``nodes`` the LP solves."""

    result: encoding.SolveResult | None
    incumbent: encoding.SolveResult | None
    nodes: int


def branch(lp: highspy.Highs, binaries: np.ndarray, root: encoding.SolveResult,
           incumbent: encoding.SolveResult | None, within_gap: Callable[[float, float], bool],
           node_limit: int = NODE_LIMIT, separate: Callable[[np.ndarray], int] | None = None) -> Tree:
    """Solve the MILP whose relaxation is ``lp`` (its optimum ``root``, fractional) with
    ``binaries`` integer, in the order to branch on them, from ``incumbent`` (an integral
    feasible point, or None). ``within_gap(objective, bound)``: whether a point of that cost is
    optimal given that lower bound. ``separate(x)``: add to ``lp`` rows that every MILP point
    meets and ``x`` violates, and return how many (the controller's tangent cuts): each node is
    re-solved until it adds none, so its cost bounds its subtree as tightly as the rows allow
    (each re-solve counts as a node). The binaries' bounds are restored after."""
    cols = np.asarray(binaries, dtype=np.int32)
    lower, upper = encoding.column_bounds(lp, cols)
    best = incumbent
    leaves = math.inf        # the least LP cost of the leaves closed so far (the tree's bound)
    fixed: dict[int, float] = {}       # position in ``cols`` -> the value it is fixed at
    stack: list[tuple[dict[int, float], float]] = []     # (fixings, the parent's LP cost)
    node, nodes = root, 0
    try:
        while True:
            if node is not None:
                at = fractional(node.x[cols])
                if (best is not None and within_gap(best.objective, node.objective)) or at is None:
                    leaves = min(leaves, node.objective)    # pruned by its bound, or integral
                    if at is None and (best is None or node.objective < best.objective):
                        best = node
                else:
                    v = node.x[cols[at]]
                    near, far = (1.0, 0.0) if v >= 0.5 else (0.0, 1.0)
                    stack.append(({**fixed, at: far}, node.objective))
                    stack.append(({**fixed, at: near}, node.objective))
            node = None
            while stack and best is not None and within_gap(best.objective, stack[-1][1]):
                leaves = min(leaves, stack.pop()[1])         # its parent's cost bounds it
            if not stack:
                break
            if nodes >= node_limit:
                return Tree(None, best, nodes)
            target, _ = stack.pop()
            _move(lp, cols, lower, upper, fixed, target)
            fixed = target
            node = encoding.solve(lp)
            nodes += 1
            if node.status != "infeasible" and not node.has_solution:
                lp.clearSolver()                   # HiGHS lost its way from the last basis:
                node = encoding.solve(lp)          # once more from a fresh one
                nodes += 1
            while (separate is not None and node.status == "optimal" and node.has_solution
                   and nodes < node_limit and separate(node.x)):
                node = encoding.solve(lp)
                nodes += 1
            if node.status == "infeasible":
                node = None
            elif node.status != "optimal" or not node.has_solution:
                return Tree(None, best, nodes)
    finally:
        _move(lp, cols, lower, upper, fixed, {})
    if best is None:
        return Tree(dataclasses.replace(root, status="infeasible", primal_status="none", objective=None,
                                        x=None, bound=None), None, nodes)
    return Tree(dataclasses.replace(best, status="optimal", bound=min(leaves, best.objective)), best, nodes)


def fractional(z: np.ndarray) -> int | None:
    """The position of the first fractional entry of ``z``, or None if all are integral."""
    at = np.flatnonzero(np.abs(z - np.round(z)) > INTEGRALITY_TOL)
    return int(at[0]) if at.size else None


def _move(lp: highspy.Highs, cols: np.ndarray, lower: np.ndarray, upper: np.ndarray,
          fixed: dict[int, float], target: dict[int, float]) -> None:
    """Change the LP's binary bounds from the fixings ``fixed`` to ``target`` (only those that
    differ, so a child costs one bound change)."""
    changed = [k for k in fixed.keys() | target.keys() if fixed.get(k) != target.get(k)]
    if not changed:
        return
    at = np.array(changed, dtype=np.int64)
    lo = np.array([target.get(k, lower[k]) for k in changed])
    hi = np.array([target.get(k, upper[k]) for k in changed])
    lp.changeColsBounds(at.size, cols[at], lo, hi)
