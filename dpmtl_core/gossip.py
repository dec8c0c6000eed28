"""Randomized gossip (Boyd, Ghosh, Prabhakar & Shah 2006): probabilities, moments and schedule.

THEORY §2. In the asynchronous model one agent i is active per tick, uniformly among the n
agents; it picks neighbour j with probability P_ij and both replace their values by the average,
x ← W_ij x with W_ij = I − (e_i − e_j)(e_i − e_j)ᵀ/2. Hence

    V = E[W] = (1/n) Σ_ij P_ij W_ij = I − D/(2n) + (P + Pᵀ)/(2n),   D_i = Σ_j (P_ij + P_ji),

and E[WᵀW] = V because every W_ij is a symmetric projection; the mean-square disagreement decays
like λ2(V)^k. P is chosen by Boyd's SDP (minimise λ2(V) over P supported on the graph, DESIGN D6),
or uniformly over neighbours for comparison.

Every agent computes P itself from the public graph, and every agent derives the same schedule
(the active agent of each step and the uniform draw behind the partner choice) from the scenario
seed, so no coordinator is needed (DESIGN §3 step 3, D2). Dead neighbours are skipped by
renormalising P_i· over the live ones (DESIGN D10); the draws themselves never depend on who is
alive, so all agents agree on the schedule.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from dpmtl_core.seeding import generator

#: SDP solvers :func:`optimal_gossip` can use, with the options it passes to each.
SDP_SOLVERS: dict[str, dict[str, float]] = {
    "SCS": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iters": 100_000},
    "CLARABEL": {},
}

#: The solver used when none is named. SCS at the tolerances above reaches Clarabel's λ2 to about
#: 1e-9 on the test graphs and is as fast on small ones, and 5-10 times faster on larger ones
#: (8×8 grid: about 1.2 s against 6-11 s on 2 cores; see benchmarks/bench_gossip.py).
DEFAULT_SOLVER = "SCS"

#: Tolerance on the row sums of a given P.
_ROW_SUM_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class GossipDesign:
    """A gossip design: P, V = E[W] and λ2(V) (THEORY §2). Arrays are read-only.

    ``method`` is ``"sdp"`` or ``"uniform"``; ``solver`` is the SDP solver (``"none"`` for the
    uniform design); ``solve_s`` is the wall-clock time in seconds it took to compute the design
    (machine-dependent).
    """

    P: np.ndarray
    V: np.ndarray
    lambda2: float
    method: str
    solver: str
    solve_s: float


def _node_name(k: int, labels: Sequence[object] | None) -> str:
    return str(k) if labels is None else str(labels[k])


def _components(adj: np.ndarray) -> list[list[int]]:
    n = adj.shape[0]
    seen = np.zeros(n, dtype=bool)
    components = []
    for root in range(n):
        if seen[root]:
            continue
        seen[root] = True
        stack, members = [root], []
        while stack:
            k = stack.pop()
            members.append(k)
            for j in np.flatnonzero(adj[k]):
                if not seen[j]:
                    seen[j] = True
                    stack.append(int(j))
        components.append(sorted(members))
    return components


def check_adjacency(adjacency: object, labels: Sequence[object] | None = None) -> np.ndarray:
    """The adjacency matrix as a float 0/1 array, after checking it describes a gossip graph.

    It must be square (n ≥ 2), finite, 0/1, symmetric, without self-loops, and connected.
    ``labels`` (length n, e.g. agent ids) name the nodes in error messages; by default they are the
    0-based indices.
    """
    adj = np.asarray(adjacency, dtype=float)
    if adj.ndim != 2 or adj.shape[0] != adj.shape[1]:
        raise ValueError(f"adjacency must be a square matrix, got shape {adj.shape}")
    n = adj.shape[0]
    if n < 2:
        raise ValueError(f"adjacency must have at least 2 nodes, got {n}")
    if labels is not None and len(labels) != n:
        raise ValueError(f"labels must name all {n} nodes, got {len(labels)} labels")
    bad = np.argwhere((adj != 0) & (adj != 1))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"adjacency entries must be 0 or 1, got {float(adj[i, j])!r} at [{i}, {j}]")
    loops = np.flatnonzero(np.diag(adj))
    if loops.size:
        names = ", ".join(_node_name(k, labels) for k in loops)
        raise ValueError(f"adjacency has self-loops at nodes {names} (the diagonal must be 0)")
    asym = np.argwhere(adj != adj.T)
    if asym.size:
        i, j = asym[0]
        raise ValueError(
            f"adjacency is not symmetric: edge {_node_name(i, labels)}-{_node_name(j, labels)} "
            f"is present one way only ([{i}, {j}] = {adj[i, j]:g}, [{j}, {i}] = {adj[j, i]:g})"
        )
    components = _components(adj)
    if len(components) > 1:
        parts = ", ".join("{" + ", ".join(_node_name(k, labels) for k in c) + "}" for c in components)
        raise ValueError(f"graph is not connected: components {parts}")
    return adj


def _check_P(P: object) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] < 2:
        raise ValueError(f"P must be a square matrix with n >= 2, got shape {P.shape}")
    if not np.all(np.isfinite(P)) or np.any(P < 0):
        raise ValueError("P must have finite, non-negative entries")
    if np.any(np.diag(P) != 0):
        raise ValueError("P must be zero on the diagonal (an agent does not gossip with itself)")
    sums = P.sum(axis=1)
    worst = int(np.argmax(np.abs(sums - 1)))
    if abs(sums[worst] - 1) > _ROW_SUM_TOL:
        raise ValueError(f"P rows must sum to 1; row {worst} sums to {float(sums[worst])!r}")
    return P


def expected_W(P: object) -> np.ndarray:
    """V = E[W] = I − D/(2n) + (P + Pᵀ)/(2n), D = diag(Σ_j (P_ij + P_ji)) (closed form)."""
    P = _check_P(P)
    n = P.shape[0]
    D = np.diag(P.sum(axis=1) + P.sum(axis=0))
    return np.eye(n) - D / (2 * n) + (P + P.T) / (2 * n)


def averaging_matrix(n: int, i: int, j: int) -> np.ndarray:
    """W_ij = I − (e_i − e_j)(e_i − e_j)ᵀ/2: agents i and j replace their values by their average."""
    e = np.zeros(n)
    e[i], e[j] = 1.0, -1.0
    return np.eye(n) - np.outer(e, e) / 2


def enumerate_moments(P: object) -> tuple[np.ndarray, np.ndarray]:
    """(E[W], E[WᵀW]) by summing over every pair (i, j) with weight P_ij/n: a brute-force check."""
    P = _check_P(P)
    n = P.shape[0]
    mean, second = np.zeros((n, n)), np.zeros((n, n))
    for i, j in zip(*np.nonzero(P)):
        W = averaging_matrix(n, i, j)
        mean += P[i, j] / n * W
        second += P[i, j] / n * W.T @ W
    return mean, second


def averaging_time_bounds(epsilon: float, lambda2: float) -> tuple[float, float]:
    """Boyd et al. Thm 3: 0.5 log(1/ε)/log(1/λ2) ≤ T_ave(ε) ≤ 3 log(1/ε)/log(1/λ2), in ticks."""
    if isinstance(epsilon, bool) or not isinstance(epsilon, Real) or not 0 < epsilon < 1:
        raise ValueError(f"epsilon must be in (0, 1), got {epsilon!r}")
    if isinstance(lambda2, bool) or not isinstance(lambda2, Real) or not 0 < lambda2 < 1:
        raise ValueError(f"lambda2 must be in (0, 1) (a connected graph), got {lambda2!r}")
    ratio = math.log(1 / epsilon) / math.log(1 / lambda2)
    return 0.5 * ratio, 3.0 * ratio


def _design(P: np.ndarray, method: str, solver: str, solve_s: float) -> GossipDesign:
    V = expected_W(P)
    lambda2 = float(np.linalg.eigvalsh(V)[-2])
    P, V = P.copy(), V.copy()
    P.setflags(write=False)
    V.setflags(write=False)
    return GossipDesign(P=P, V=V, lambda2=lambda2, method=method, solver=solver, solve_s=solve_s)


def uniform_gossip(adjacency: object, labels: Sequence[object] | None = None) -> GossipDesign:
    """The uniform design P_ij = 1/deg(i) on the neighbours of i."""
    start = time.perf_counter()
    adj = check_adjacency(adjacency, labels)
    P = adj / adj.sum(axis=1, keepdims=True)
    return _design(P, "uniform", "none", time.perf_counter() - start)


def _sdp_solver(solver: str | None) -> str:
    name = DEFAULT_SOLVER if solver is None else solver
    if name not in SDP_SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SDP_SOLVERS)} (or None), got {solver!r}")
    if name not in cp.installed_solvers():
        raise ValueError(f"solver {name!r} is not installed; installed: {', '.join(cp.installed_solvers())}")
    return name


def optimal_gossip(
    adjacency: object, solver: str | None = None, labels: Sequence[object] | None = None
) -> GossipDesign:
    """Boyd's fastest-gossip SDP: minimise s over P subject to

    P ≥ 0, P_ij = 0 off the graph and on the diagonal, Σ_j P_ij = 1, V(P) − 11ᵀ/n ⪯ s I.

    P has one variable per arc of the graph, so it is zero off the graph by construction. The
    solver's P is then cleaned (negatives clipped to 0, rows renormalised) and V and λ2 are
    recomputed exactly from the cleaned P, so the design is always valid and λ2 is the true value
    of the returned P. ``solver`` is a key of :data:`SDP_SOLVERS`; None means :data:`DEFAULT_SOLVER`.

    The optimal P need not be unique (V depends on P only through P + Pᵀ); the one returned is
    the solver's, the same on every call with the same solver and inputs.
    """
    name = _sdp_solver(solver)
    start = time.perf_counter()
    adj = check_adjacency(adjacency, labels)
    n = adj.shape[0]
    rows, cols = np.nonzero(adj)
    arcs = len(rows)
    scatter = sp.csc_matrix((np.ones(arcs), (rows * n + cols, np.arange(arcs))), shape=(n * n, arcs))
    p = cp.Variable(arcs, nonneg=True)
    s = cp.Variable()
    P = cp.reshape(scatter @ p, (n, n), order="C")
    D = cp.diag(cp.sum(P, axis=1) + cp.sum(P, axis=0))
    V = np.eye(n) - D / (2 * n) + (P + P.T) / (2 * n)
    J = np.full((n, n), 1.0 / n)
    problem = cp.Problem(
        cp.Minimize(s),
        [cp.sum(P, axis=1) == 1, (V + V.T) / 2 - J << s * np.eye(n)],
    )
    problem.solve(solver=name, **SDP_SOLVERS[name])
    if problem.status != cp.OPTIMAL:
        raise RuntimeError(f"gossip SDP: solver {name} returned status {problem.status!r}")
    P_opt = np.zeros((n, n))
    P_opt[rows, cols] = np.maximum(p.value, 0.0)
    P_opt /= P_opt.sum(axis=1, keepdims=True)
    return _design(P_opt, "sdp", name, time.perf_counter() - start)


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True, eq=False)
class GossipSchedule:
    """The asynchronous schedule of a run, steps t = 0 … n_steps − 1 (DESIGN §3 step 3).

    ``active_indices[t]`` is the index (0 … n−1, in the graph's node order) of the one active
    agent of step t, uniform over the n agents; ``draws[t]`` ∈ [0, 1) is the uniform draw the
    active agent turns into its partner by inverse CDF (:meth:`partner`). Build it with
    :meth:`from_seed`; both arrays are read-only.
    """

    n: int
    active_indices: np.ndarray
    draws: np.ndarray

    def __post_init__(self) -> None:
        _check_int("n", self.n, 2)
        active, draws = np.asarray(self.active_indices), np.asarray(self.draws, dtype=float)
        if active.ndim != 1 or draws.shape != active.shape:
            raise ValueError(
                "active_indices and draws must be 1-D arrays of the same length, "
                f"got shapes {active.shape} and {draws.shape}"
            )
        if not np.issubdtype(active.dtype, np.integer) or np.any((active < 0) | (active >= self.n)):
            raise ValueError(f"active_indices must hold agent indices in 0 … {self.n - 1}")
        if not np.all((draws >= 0) & (draws < 1)):
            raise ValueError("draws must lie in [0, 1)")
        active, draws = active.astype(np.int64), draws.copy()
        active.setflags(write=False)
        draws.setflags(write=False)
        object.__setattr__(self, "active_indices", active)
        object.__setattr__(self, "draws", draws)

    @classmethod
    def from_seed(cls, seed: int, n: int, n_steps: int) -> GossipSchedule:
        """The schedule of root ``seed`` for n agents: one (active, draw) pair per step.

        Step t uses the t-th pair of uniforms of the ``"gossip_schedule"`` stream, so the schedule
        for fewer steps is a prefix of the one for more, in every process.
        """
        n = _check_int("n", n, 2)
        n_steps = _check_int("n_steps", n_steps, 0)
        uniforms = generator(seed, "gossip_schedule").random((n_steps, 2))
        active = np.minimum(np.floor(uniforms[:, 0] * n), n - 1).astype(np.int64)
        return cls(n=n, active_indices=active, draws=uniforms[:, 1])

    @property
    def n_steps(self) -> int:
        """Number of steps covered."""
        return len(self.active_indices)

    def _step(self, t: object) -> int:
        if isinstance(t, bool) or not isinstance(t, Integral) or not 0 <= t < self.n_steps:
            raise ValueError(f"t must be an integer step in 0 … {self.n_steps - 1}, got {t!r}")
        return int(t)

    def active(self, t: int) -> int:
        """a_t: the index (0 … n−1) of the agent active at step t."""
        return int(self.active_indices[self._step(t)])

    def partner(self, t: int, P_row: object, live_mask: object) -> int | None:
        """The active agent's partner index at step t: l ~ P_i· over live neighbours, renormalised.

        ``P_row`` is row a_t of P; ``live_mask[j]`` says whether agent j is alive. The choice is the
        inverse CDF of the renormalised row at ``draws[t]``; None when no neighbour is alive.
        """
        u = self.draws[self._step(t)]
        row = np.asarray(P_row, dtype=float)
        live = np.asarray(live_mask)
        if row.shape != (self.n,) or not np.all(np.isfinite(row)) or np.any(row < 0):
            raise ValueError(f"P_row must be {self.n} finite non-negative probabilities, got {P_row!r}")
        if live.shape != (self.n,) or live.dtype != bool:
            raise ValueError(f"live_mask must be {self.n} booleans, got {live_mask!r}")
        candidates = np.flatnonzero((row > 0) & live)
        if candidates.size == 0:
            return None
        cdf = np.cumsum(row[candidates])
        k = int(np.searchsorted(cdf, u * cdf[-1], side="right"))
        return int(candidates[min(k, candidates.size - 1)])
