"""Randomized gossip: V = E[W], Boyd's SDP, and the seeded schedule (docs/theory.md §2, §10 gossip checklist)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from dpmtl_core import gossip
from dpmtl_core.gossip import (
    DEFAULT_SOLVER,
    SDP_SOLVERS,
    GossipSchedule,
    averaging_matrix,
    averaging_time_bounds,
    check_adjacency,
    enumerate_moments,
    expected_W,
    optimal_gossip,
    uniform_gossip,
)
from dpmtl_core.seeding import generator


def from_edges(n: int, edges, one_based: bool = True) -> np.ndarray:
    adj = np.zeros((n, n))
    for i, j in edges:
        i, j = (i - 1, j - 1) if one_based else (i, j)
        adj[i, j] = adj[j, i] = 1
    return adj


def cycle(n: int) -> np.ndarray:
    return from_edges(n, [(k, (k + 1) % n) for k in range(n)], one_based=False)


def grid(rows: int, cols: int) -> np.ndarray:
    edges = [(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
    edges += [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)]
    return from_edges(rows * cols, edges, one_based=False)


C4 = from_edges(4, [(1, 2), (1, 4), (2, 3), (3, 4)])  # the seed's case-study graph
K4 = 1 - np.eye(4)
STAR = from_edges(4, [(1, 2), (1, 3), (1, 4)])
PATH4 = from_edges(4, [(1, 2), (2, 3), (3, 4)])
V_C4 = np.array(
    [[0.75, 0.125, 0, 0.125], [0.125, 0.75, 0.125, 0], [0, 0.125, 0.75, 0.125], [0.125, 0, 0.125, 0.75]]
)

# --- V = E[W] ------------------------------------------------------------------------------------


@pytest.mark.core
def test_c4_uniform_design_is_the_checklist_matrix():
    design = uniform_gossip(C4)
    np.testing.assert_array_equal(design.P, C4 / 2)
    np.testing.assert_allclose(design.V, V_C4, atol=1e-15)
    np.testing.assert_allclose(np.linalg.eigvalsh(design.V), [0.5, 0.75, 0.75, 1.0], atol=1e-12)
    assert design.lambda2 == pytest.approx(0.75, abs=1e-12)
    assert (design.method, design.solver) == ("uniform", "none")


@pytest.mark.core
def test_c4_closed_form_with_D_equal_2I():
    P = C4 / 2
    D = np.diag(P.sum(axis=1) + P.sum(axis=0))
    np.testing.assert_array_equal(D, 2 * np.eye(4))
    np.testing.assert_allclose(expected_W(P), np.eye(4) - D / 8 + (P + P.T) / 8, atol=1e-15)


@pytest.mark.core
def test_c4_brute_force_moments():
    mean, second = enumerate_moments(C4 / 2)
    np.testing.assert_allclose(mean, V_C4, atol=1e-12)
    np.testing.assert_allclose(second, V_C4, atol=1e-12)


@pytest.mark.core
def test_alternating_vector_is_eigenvector_with_one_half():
    x = np.array([1.0, -1.0, 1.0, -1.0])
    np.testing.assert_allclose(uniform_gossip(C4).V @ x, 0.5 * x, atol=1e-15)


@pytest.mark.core
def test_averaging_matrix_is_a_symmetric_projection():
    W = averaging_matrix(5, 1, 3)
    np.testing.assert_allclose(W, W.T)
    np.testing.assert_allclose(W @ W, W, atol=1e-15)
    x = np.arange(5.0)
    np.testing.assert_allclose(W @ x, [0, 2, 2, 2, 4])


@st.composite
def graph_and_P(draw):
    """A random connected graph (spanning tree plus extra edges) with a random P on it."""
    n = draw(st.integers(min_value=2, max_value=7))
    rng = generator(draw(st.integers(min_value=0, max_value=2**32 - 1)), "monte_carlo")
    order = rng.permutation(n)
    adj = np.zeros((n, n))
    for k in range(1, n):
        i, j = order[k], order[rng.integers(k)]
        adj[i, j] = adj[j, i] = 1
    extra = np.triu(rng.random((n, n)) < 0.3, 1)
    adj = np.maximum(adj, extra + extra.T)
    weights = (rng.random((n, n)) + 1e-3) * adj
    return adj, weights / weights.sum(axis=1, keepdims=True)


@pytest.mark.core
@settings(max_examples=60, deadline=None)
@given(graph_and_P())
def test_closed_form_equals_brute_force_on_random_designs(case):
    adj, P = case
    V = expected_W(P)
    mean, second = enumerate_moments(P)
    np.testing.assert_allclose(V, mean, atol=1e-9)
    np.testing.assert_allclose(V, second, atol=1e-9)
    np.testing.assert_allclose(V, V.T, atol=1e-15)
    np.testing.assert_allclose(V.sum(axis=1), 1.0, atol=1e-12)
    eig = np.linalg.eigvalsh(V)
    assert eig[0] >= -1e-12 and eig[-1] == pytest.approx(1.0, abs=1e-12) and eig[-2] < 1 - 1e-12


@pytest.mark.core
@pytest.mark.parametrize(("n", "value"), [(5, 0.8618034), (6, 0.9166667), (8, 0.9633883)])
def test_cycle_closed_form(n, value):
    closed = 1 - (1 - math.cos(2 * math.pi / n)) / n
    assert closed == pytest.approx(value, abs=5e-8)
    assert uniform_gossip(cycle(n)).lambda2 == pytest.approx(closed, abs=1e-12)
    assert optimal_gossip(cycle(n)).lambda2 == pytest.approx(closed, abs=1e-7)


@pytest.mark.core
def test_averaging_time_bounds():
    lo, hi = averaging_time_bounds(0.01, 0.75)
    assert lo == pytest.approx(8.00, abs=5e-3)
    assert hi == pytest.approx(48.02, abs=5e-3)


# --- Boyd's SDP ----------------------------------------------------------------------------------


@pytest.mark.core
def test_c4_sdp_gives_exactly_the_uniform_design():
    design = optimal_gossip(C4)
    np.testing.assert_allclose(design.P, C4 / 2, atol=1e-6)
    np.testing.assert_allclose(design.V, V_C4, atol=1e-6)
    assert design.lambda2 == pytest.approx(0.75, abs=1e-7)
    assert (design.method, design.solver) == ("sdp", DEFAULT_SOLVER)
    assert design.solve_s > 0


@pytest.mark.core
@pytest.mark.parametrize("solver", list(SDP_SOLVERS))
@pytest.mark.parametrize(
    ("adj", "optimum", "uniform"),
    [(C4, 0.75, 0.75), (K4, 2 / 3, 2 / 3), (STAR, 5 / 6, 5 / 6), (PATH4, 0.9, 0.912847)],
    ids=["C4", "K4", "star", "P4"],
)
def test_sdp_optima(solver, adj, optimum, uniform):
    design = optimal_gossip(adj, solver=solver)
    assert design.solver == solver
    assert design.lambda2 == pytest.approx(optimum, abs=1e-7)
    assert uniform_gossip(adj).lambda2 == pytest.approx(uniform, abs=5e-7)
    assert design.lambda2 <= uniform_gossip(adj).lambda2 + 1e-9


@pytest.mark.core
@pytest.mark.parametrize(("solver", "tol"), [("IPM", 1e-6), ("SCS", 1e-6), ("CLARABEL", 1e-4)])
def test_path_sdp_probabilities(solver, tol):
    expected = np.array([[0, 1, 0, 0], [0.2, 0, 0.8, 0], [0, 0.8, 0, 0.2], [0, 0, 1, 0]])
    np.testing.assert_allclose(optimal_gossip(PATH4, solver=solver).P, expected, atol=tol)


def random_connected(seed: int, n: int, extra: float) -> np.ndarray:
    """A seeded random connected graph: a random spanning tree plus each other edge w.p. extra."""
    rng = generator(seed, "monte_carlo")
    order = rng.permutation(n)
    adj = np.zeros((n, n))
    for k in range(1, n):
        i, j = order[k], order[rng.integers(k)]
        adj[i, j] = adj[j, i] = 1
    more = np.triu(rng.random((n, n)) < extra, 1)
    return np.maximum(adj, more + more.T)


PATH6 = from_edges(6, [(k, k + 1) for k in range(1, 6)])
STAR6 = from_edges(6, [(1, k) for k in range(2, 7)])
AGREEMENT = [C4, cycle(5), cycle(16), PATH6, STAR6, grid(3, 3), random_connected(1, 12, 0.2), random_connected(2, 16, 0.15)]
AGREEMENT_IDS = ["C4", "C5", "ring16", "P6", "star6", "3x3", "random12", "random16"]


@pytest.mark.core
@pytest.mark.parametrize("adj", AGREEMENT, ids=AGREEMENT_IDS)
def test_ipm_agrees_with_the_cvxpy_path(adj):
    new, old = optimal_gossip(adj, solver="IPM"), optimal_gossip(adj, solver="SCS")
    assert new.lambda2 == pytest.approx(old.lambda2, abs=1e-7)
    assert new.lambda2 <= old.lambda2 + gossip._GAP_TOL  # IPM's answer is proven; SCS's is not better
    assert new.lambda2 <= uniform_gossip(adj).lambda2 + 1e-12


@pytest.mark.core
@pytest.mark.parametrize("adj", AGREEMENT, ids=AGREEMENT_IDS)
def test_ipm_answer_is_proven_by_a_dual_bound(adj):
    p, X = gossip._ipm(check_adjacency(adj), **SDP_SOLVERS["IPM"])
    bound = gossip._lambda2_lower_bound(adj, X)
    design = optimal_gossip(adj)
    assert bound <= design.lambda2 <= bound + gossip._GAP_TOL
    # any X gives a valid bound: never above the optimum
    n = len(adj)
    for seed in range(3):
        Y = generator(seed, "monte_carlo").standard_normal((n - 1, n - 1))
        assert gossip._lambda2_lower_bound(adj, Y) <= design.lambda2 + 1e-12
    assert gossip._lambda2_lower_bound(adj, np.eye(n - 1)) <= design.lambda2 + 1e-12


@pytest.mark.core
def test_ipm_refuses_an_unproven_answer(monkeypatch):
    monkeypatch.setitem(SDP_SOLVERS, "IPM", {"tol": 1e-10, "max_iters": 2})
    with pytest.raises(RuntimeError, match=r"IPM certifies λ2 = .* only within"):
        optimal_gossip(grid(3, 3))


@pytest.mark.core
def test_known_optima_of_the_benchmark_graphs():
    assert optimal_gossip(C4).lambda2 == pytest.approx(0.75, abs=1e-9)
    assert optimal_gossip(cycle(16)).lambda2 == pytest.approx(1 - (1 - math.cos(math.pi / 8)) / 16, abs=1e-9)
    assert optimal_gossip(cycle(16)).lambda2 == pytest.approx(0.995242, abs=5e-7)


_IMPORT_CHILD = """
import sys
import dpmtl_core.gossip as g
before = "cvxpy" in sys.modules
d = g.optimal_gossip([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])
print(before, "cvxpy" in sys.modules, d.lambda2)
"""


@pytest.mark.zenoh
def test_the_default_path_never_imports_cvxpy():
    out = subprocess.run([sys.executable, "-c", _IMPORT_CHILD], capture_output=True, text=True, check=True).stdout
    assert out.split()[:2] == ["False", "False"]


_BITS_CHILD = """
import sys
sys.path.insert(0, sys.argv[1])
from test_gossip import grid
from dpmtl_core.gossip import optimal_gossip
print(optimal_gossip(grid(3, 4)).P.tobytes().hex())
"""


@pytest.mark.zenoh
def test_ipm_gives_the_same_bits_in_another_process():
    here = str(Path(__file__).resolve().parent)
    out = subprocess.run([sys.executable, "-c", _BITS_CHILD, here], capture_output=True, text=True, check=True).stdout
    assert out.strip() == optimal_gossip(grid(3, 4)).P.tobytes().hex()


@pytest.mark.core
@pytest.mark.parametrize(
    "adj",
    [C4, K4, STAR, PATH4, cycle(6), grid(3, 3), random_connected(3, 10, 0.3), np.array([[0, 1], [1, 0]])],
    ids=["C4", "K4", "star", "P4", "C6", "3x3", "random10", "K2"],
)
def test_sdp_design_is_valid_and_consistent(adj):
    design = optimal_gossip(adj)
    P = design.P
    assert np.all(P >= 0)
    assert np.all(P[adj == 0] == 0)
    np.testing.assert_allclose(P.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(design.V, expected_W(P))
    assert design.lambda2 == np.linalg.eigvalsh(design.V)[-2]
    assert not P.flags.writeable and not design.V.flags.writeable


@pytest.mark.core
def test_sdp_is_deterministic():
    first, second = optimal_gossip(grid(3, 3)), optimal_gossip(grid(3, 3))
    np.testing.assert_array_equal(first.P, second.P)
    assert first.lambda2 == second.lambda2


@pytest.mark.core
def test_grid_8x8_beats_uniform():
    adj = grid(8, 8)
    design = optimal_gossip(adj)
    uniform = uniform_gossip(adj).lambda2
    assert uniform == pytest.approx(0.999350, abs=5e-7)
    assert design.lambda2 == pytest.approx(0.999261, abs=5e-7)
    assert design.lambda2 < uniform - 5e-5


@pytest.mark.core
@pytest.mark.slow
def test_grid_8x8_solvers_agree():
    """The 8×8 grid against SCS (CLARABEL agrees with both on the smaller graphs above and
    takes 10 s here)."""
    adj = grid(8, 8)
    ipm, scs = optimal_gossip(adj, solver="IPM"), optimal_gossip(adj, solver="SCS")
    assert ipm.lambda2 == pytest.approx(scs.lambda2, abs=1e-7)
    assert ipm.lambda2 <= scs.lambda2 + gossip._GAP_TOL


# --- schedule ------------------------------------------------------------------------------------


@pytest.mark.core
def test_schedule_reproducible_and_prefix_stable():
    a = GossipSchedule.from_seed(42, 4, 500)
    b = GossipSchedule.from_seed(42, 4, 500)
    longer = GossipSchedule.from_seed(42, 4, 800)
    other = GossipSchedule.from_seed(43, 4, 500)
    np.testing.assert_array_equal(a.active_indices, b.active_indices)
    np.testing.assert_array_equal(a.draws, b.draws)
    np.testing.assert_array_equal(longer.active_indices[:500], a.active_indices)
    np.testing.assert_array_equal(longer.draws[:500], a.draws)
    assert not np.array_equal(other.active_indices, a.active_indices)
    assert [a.active(t) for t in range(500)] == a.active_indices.tolist()
    assert a.n_steps == 500


_CHILD = """
import json, sys
from dpmtl_core.gossip import GossipSchedule
s = GossipSchedule.from_seed(42, 4, 200)
print(json.dumps([s.active_indices.tolist(), s.draws.tolist(), [s.partner(t, [0, .5, 0, .5], [True] * 4) for t in range(200)]]))
"""


@pytest.mark.zenoh
def test_schedule_identical_in_another_process():
    s = GossipSchedule.from_seed(42, 4, 200)
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, check=True).stdout
    active, draws, partners = json.loads(out)
    assert active == s.active_indices.tolist()
    assert draws == s.draws.tolist()
    assert partners == [s.partner(t, [0, 0.5, 0, 0.5], [True] * 4) for t in range(200)]


@pytest.mark.core
def test_active_agent_is_uniform():
    n, steps = 5, 50_000
    counts = np.bincount(GossipSchedule.from_seed(7, n, steps).active_indices, minlength=n)
    statistic = float(((counts - steps / n) ** 2 / (steps / n)).sum())
    assert statistic < chi2.ppf(0.999, n - 1)


@pytest.mark.core
def test_draws_do_not_depend_on_liveness():
    s = GossipSchedule.from_seed(3, 4, 300)
    before = s.draws.copy()
    for t in range(300):
        s.partner(t, [0, 0.5, 0, 0.5], [True, False, True, True])
    np.testing.assert_array_equal(s.draws, before)


@pytest.mark.core
def test_partner_is_a_live_neighbour_with_the_right_frequencies():
    steps = 20_000
    s = GossipSchedule.from_seed(11, 4, steps)
    row = np.array([0.0, 0.2, 0.3, 0.5])
    live = np.array([True, True, False, True])
    partners = [s.partner(t, row, live) for t in range(steps)]
    assert set(partners) <= {1, 3}
    freq = np.bincount(partners, minlength=4)[[1, 3]] / steps
    expected = np.array([0.2, 0.5]) / 0.7
    np.testing.assert_allclose(freq, expected, atol=5 * math.sqrt(0.25 / steps))


@pytest.mark.core
def test_partner_inverse_cdf_is_renormalised_over_live_neighbours():
    row = [0.0, 0.2, 0.3, 0.5]
    s = GossipSchedule(n=4, active_indices=np.zeros(4, dtype=int), draws=np.array([0.0, 0.28, 0.29, 0.999]))
    live = [True, True, False, True]
    assert [s.partner(t, row, live) for t in range(4)] == [1, 1, 3, 3]  # boundary at 0.2 / 0.7 ≈ 0.2857
    everyone = [True] * 4
    assert [s.partner(t, row, everyone) for t in range(4)] == [1, 2, 2, 3]  # boundaries at 0.2 and 0.5


@pytest.mark.core
def test_partner_none_when_no_live_neighbour():
    s = GossipSchedule.from_seed(0, 4, 10)
    assert s.partner(5, [0, 0.5, 0, 0.5], [True, False, True, False]) is None
    assert s.partner(5, [0, 0.5, 0, 0.5], [False] * 4) is None


# --- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("adjacency", "labels", "message"),
    [
        (np.ones(4), None, r"adjacency must be a square matrix, got shape \(4,\)"),
        (np.zeros((2, 3)), None, r"adjacency must be a square matrix, got shape \(2, 3\)"),
        (np.zeros((1, 1)), None, r"adjacency must have at least 2 nodes, got 1"),
        (C4 * 0.5, None, r"adjacency entries must be 0 or 1, got 0\.5 at \[0, 1\]"),
        (np.where(C4 == 1, np.nan, 0), None, r"adjacency entries must be 0 or 1, got nan"),
        (C4 + np.diag([0, 1, 0, 1]), None, r"self-loops at nodes 1, 3 \(the diagonal must be 0\)"),
        (C4 + np.diag([0, 1, 0, 1]), [1, 2, 3, 4], r"self-loops at nodes 2, 4"),
        (np.triu(C4), None, r"adjacency is not symmetric: edge 0-1 is present one way only"),
        (np.triu(C4), ["a", "b", "c", "d"], r"not symmetric: edge a-b is present one way only"),
        (from_edges(4, [(1, 2), (3, 4)]), None, r"graph is not connected: components \{0, 1\}, \{2, 3\}"),
        (from_edges(4, [(1, 2), (3, 4)]), [1, 2, 3, 4], r"graph is not connected: components \{1, 2\}, \{3, 4\}"),
        (np.zeros((3, 3)), None, r"components \{0\}, \{1\}, \{2\}"),
        (C4, [1, 2, 3], r"labels must name all 4 nodes, got 3 labels"),
    ],
)
@pytest.mark.core
def test_bad_adjacency(adjacency, labels, message):
    with pytest.raises(ValueError, match=message):
        check_adjacency(adjacency, labels)
    with pytest.raises(ValueError, match=message):
        uniform_gossip(adjacency, labels=labels)
    with pytest.raises(ValueError, match=message):
        optimal_gossip(adjacency, labels=labels)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: optimal_gossip(C4, solver="MOSEK"), r"solver must be one of IPM, SUBGRADIENT, SCS, CLARABEL \(or None\), got 'MOSEK'"),
        (lambda: expected_W(np.ones(3)), r"P must be a square matrix with n >= 2, got shape \(3,\)"),
        (lambda: expected_W(-C4 / 2), r"P must have finite, non-negative entries"),
        (lambda: expected_W(C4 / 2 + np.eye(4) / 2), r"P must be zero on the diagonal"),
        (lambda: expected_W(C4), r"P rows must sum to 1; row 0 sums to 2\.0"),
        (lambda: enumerate_moments(C4 / 3), r"P rows must sum to 1"),
        (lambda: averaging_time_bounds(0.0, 0.75), r"epsilon must be in \(0, 1\), got 0\.0"),
        (lambda: averaging_time_bounds(0.01, 1.0), r"lambda2 must be in \(0, 1\) \(a connected graph\), got 1\.0"),
        (lambda: GossipSchedule.from_seed(0, 1, 10), r"n must be an integer >= 2, got 1"),
        (lambda: GossipSchedule.from_seed(0, 4, -1), r"n_steps must be an integer >= 0, got -1"),
        (lambda: GossipSchedule.from_seed(0, 4, 2.5), r"n_steps must be an integer >= 0, got 2\.5"),
        (lambda: GossipSchedule.from_seed(-1, 4, 10), r"seed must be a non-negative integer"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).active(10), r"t must be an integer step in 0 … 9, got 10"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).active(-1), r"t must be an integer step in 0 … 9, got -1"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).partner(10, [0, 1, 0, 0], [True] * 4), r"t must be an integer step"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).partner(0, [0, 1, 0], [True] * 4), r"P_row must be 4 finite non-negative"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).partner(0, [0, -1, 2, 0], [True] * 4), r"P_row must be 4 finite non-negative"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).partner(0, [0, 1, 0, 0], [1, 1, 1, 1]), r"live_mask must be 4 booleans"),
        (lambda: GossipSchedule.from_seed(0, 4, 10).partner(0, [0, 1, 0, 0], [True] * 3), r"live_mask must be 4 booleans"),
        (lambda: GossipSchedule(n=3, active_indices=np.array([0, 3]), draws=np.array([0.1, 0.2])), r"active_indices must hold agent indices in 0 … 2"),
        (lambda: GossipSchedule(n=3, active_indices=np.array([0, 1]), draws=np.array([0.1, 1.0])), r"draws must lie in \[0, 1\)"),
        (lambda: GossipSchedule(n=3, active_indices=np.array([0, 1]), draws=np.array([0.1])), r"same length"),
    ],
)
@pytest.mark.core
def test_other_bad_input(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@pytest.mark.core
@pytest.mark.parametrize("adj", [grid(4, 4), cycle(10), grid(3, 5)], ids=["grid4x4", "ring10", "grid3x5"])
def test_first_order_design_is_within_its_gap_of_the_sdp_optimum(adj: np.ndarray) -> None:
    """The first-order design (the default above FIRST_ORDER_ABOVE agents) is a valid P whose
    spectral gap 1 − λ2 is at least 95 % of the SDP optimum's, and no worse than the uniform P's."""
    fo, sdp, uni = optimal_gossip(adj, solver="SUBGRADIENT"), optimal_gossip(adj, solver="IPM"), uniform_gossip(adj)
    np.testing.assert_allclose(fo.P.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(fo.P[adj == 0] == 0) and fo.solver == "SUBGRADIENT"
    assert sdp.lambda2 - 1e-12 <= fo.lambda2 <= uni.lambda2   # on a ring the uniform P is optimal
    assert (1 - fo.lambda2) / (1 - sdp.lambda2) >= 0.95


@pytest.mark.core
@pytest.mark.parametrize("adj", [cycle(9), grid(3, 4)], ids=["ring9", "grid3x4"])
def test_matching_cutting_planes_reach_the_sdp_optimum(adj: np.ndarray) -> None:
    """The cutting-plane π of the matching design (the default above FIRST_ORDER_ABOVE agents)
    has the λ2 of the SCS SDP's within 1e-6, and is a probability vector over the classes."""
    from dpmtl_core.gossip import optimal_matching

    cuts, sdp = optimal_matching(adj, solver="CUTS"), optimal_matching(adj, solver="SCS")
    assert np.all(cuts.pi >= 0) and cuts.pi.sum() == pytest.approx(1.0, abs=1e-12)
    assert abs(cuts.lambda2 - sdp.lambda2) <= 1e-6
    with pytest.raises(ValueError, match="solver must be one of CUTS, SCS"):
        optimal_matching(adj, solver="IPM")
