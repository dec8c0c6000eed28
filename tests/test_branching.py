"""Tests of dpmtl_core.branching: branch and bound on the LP relaxation against HiGHS' MILP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dpmtl_core import branching, encoding
from dpmtl_core.encoding import MILP

pytestmark = pytest.mark.core

EXACT = {"mip_rel_gap": 0.0, "mip_abs_gap": 0.0}


def _exact(objective: float, bound: float) -> bool:
    return objective - bound <= 1e-9 * max(1.0, abs(objective))


def _dense(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A dense matrix as (rows, cols, values) triplets of its nonzeros."""
    r, c = np.nonzero(a)
    return r, c, a[r, c]


def _model(rng: np.random.Generator, binaries: int = 14, continuous: int = 6, rows: int = 10) -> MILP:
    """A random mixed binary program: min c·x over a·x <= b, a few binaries forcing continuous
    columns (big-M rows, as in the controller's indicators), the rest of the cost negative so
    the optimum is not at 0."""
    m = MILP()
    z = m.add_vars(binaries, 0.0, 1.0, integer=True, cost=rng.uniform(-3.0, 1.0, binaries))
    y = m.add_vars(continuous, 0.0, 5.0, cost=rng.uniform(-2.0, 0.5, continuous))
    cols = np.concatenate([z, y])
    a = rng.uniform(-1.0, 3.0, (rows, cols.size)) * (rng.random((rows, cols.size)) < 0.6)
    m.add_rows(-math.inf, rng.uniform(2.0, 8.0, rows), _dense(a))
    for k in range(continuous):            # y_k <= 5 z_k: a continuous column needs its binary
        row = np.zeros(cols.size)
        row[binaries + k], row[k] = 1.0, -5.0
        m.add_rows(-math.inf, [0.0], _dense(row[None, :]))
    return m


def _branch(m: MILP, node_limit: int = branching.NODE_LIMIT):
    lp = m.build(options=EXACT, relaxed=True)
    root = encoding.solve(lp)
    binaries = np.flatnonzero(m.integer)
    before = encoding.column_bounds(lp, np.arange(m.num_cols))
    tree = branching.branch(lp, binaries, root, None, _exact, node_limit)
    after = encoding.column_bounds(lp, np.arange(m.num_cols))
    return root, tree, before, after


def test_branching_proves_highs_optimum_on_random_mixed_binary_programs():
    """40 random programs (seeded): the tree's optimum is HiGHS' gap-0 MILP optimum, integral,
    feasible, with a bound within the gap; at least some needed more than one node; the
    columns' bounds are as before."""
    rng = np.random.default_rng(20261221)
    deep = 0
    for k in range(40):
        m = _model(rng)
        ref = encoding.solve(m.build(options=EXACT))
        root, tree, before, after = _branch(m, node_limit=2 ** 15)   # a complete tree of 14 binaries
        assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]), k
        assert ref.status == "optimal" and tree.result is not None, k
        got = tree.result
        assert got.status == "optimal" and got.objective == pytest.approx(ref.objective, abs=1e-7), k
        assert root.objective - 1e-9 <= got.bound <= got.objective + 1e-12, k
        z = got.x[m.integer]
        assert np.all(np.abs(z - np.round(z)) <= branching.INTEGRALITY_TOL), k
        deep += tree.nodes > 2
    assert deep >= 10          # the trees are not all closed by the first dive


def test_an_infeasible_program_is_proven_infeasible_by_the_tree():
    """x1 + x2 = 1.5 with both binary has a feasible relaxation and no integral point."""
    m = MILP()
    x = m.add_vars(2, 0.0, 1.0, integer=True, cost=[1.0, 2.0])
    m.add_rows([1.5], [1.5], _dense(np.array([[1.0, 1.0]])))
    assert encoding.solve(m.build(options=EXACT)).status == "infeasible"
    root, tree, before, after = _branch(m)
    assert root.status == "optimal" and (0 < root.x[x[0]] < 1 or 0 < root.x[x[1]] < 1)
    assert tree.result.status == "infeasible" and not tree.result.has_solution
    assert np.array_equal(before[1], after[1])


def test_past_the_node_limit_the_tree_hands_over_its_incumbent():
    """With a limit of 2 nodes a tree that needs more returns no result, the best integral
    point it found (if any, feasible and no better than the optimum), and the bounds as before."""
    rng = np.random.default_rng(7)
    handed = 0
    for _ in range(30):
        m = _model(rng)
        root, full, *_ = _branch(m)
        if full.nodes <= 2:
            continue
        _, tree, before, after = _branch(m, node_limit=2)
        assert tree.result is None and tree.nodes == 2
        assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1])
        if tree.incumbent is not None:
            assert tree.incumbent.objective >= full.result.objective - 1e-7
        handed += 1
    assert handed >= 5


def _quadratic(seed: int, initial: int) -> tuple[MILP, encoding.TangentCuts]:
    """A random mixed binary program with a cost Σ u² by tangent cuts (the controller's
    encoding.TangentCuts, ``initial`` cuts per scalar to start with): each input |u_k| <= 2
    only with its binary on, random rows over binaries and inputs, random linear costs."""
    rng = np.random.default_rng(seed)
    m = MILP()
    m.add_vars(8, 0.0, 1.0, integer=True, cost=rng.uniform(-3.0, 1.0, 8))     # the binaries z, columns 0..7
    u = m.add_vars(6, -2.0, 2.0, cost=rng.uniform(-3.0, 3.0, 6))
    a = rng.uniform(-1.0, 2.0, (6, 14)) * (rng.random((6, 14)) < 0.6)
    m.add_rows(-math.inf, rng.uniform(1.0, 4.0, 6), _dense(a))
    for k in range(6):                     # −2 z_k <= u_k <= 2 z_k
        row = np.zeros((2, 14))
        row[0, 8 + k], row[0, k], row[1, 8 + k], row[1, k] = 1.0, -2.0, -1.0, -2.0
        m.add_rows(-math.inf, [0.0, 0.0], _dense(row))
    return m, encoding.TangentCuts(m, u, 2.0, grid=33, initial=initial)


def test_cuts_separated_at_every_node_keep_the_trees_point_within_the_cuts_guarantee():
    """30 random programs with a lazily cut quadratic cost: with ``separate`` the tree ends at
    a point that wants no more cuts (within h²/4 of u² at every scalar, the full grid's
    guarantee) and costs what HiGHS proves optimal with every cut of the grid, within N h²/4;
    without it (cuts at the root only) some trees end at points that still want cuts."""
    short = 0
    for seed in range(30):
        full, _ = _quadratic(seed, initial=33)
        ref = encoding.solve(full.build(options=EXACT))
        assert ref.status == "optimal", seed
        ends = {}
        for with_cuts in (True, False):
            m, cuts = _quadratic(seed, initial=3)
            lp = m.build(options=EXACT, relaxed=True)
            root = encoding.solve(lp)
            while cuts.separate(lp, root.x):
                root = encoding.solve(lp)
            if branching.fractional(root.x[m.integer]) is None:
                break                      # the root closed it: no tree to compare
            separate = (lambda x: cuts.separate(lp, x)) if with_cuts else None
            tree = branching.branch(lp, np.flatnonzero(m.integer), root, None, _exact, 2 ** 12, separate=separate)
            assert tree.result is not None and tree.result.status == "optimal", seed
            ends[with_cuts] = (tree.result, cuts.wanted(tree.result.x)[0].size)
        if not ends:
            continue
        got, wanted = ends[True]
        assert wanted == 0, seed
        assert abs(got.objective - ref.objective) <= 6 * cuts.h ** 2 / 4 + 1e-7, (seed, got.objective, ref.objective)
        short += ends[False][1] > 0
    assert short >= 3, short
