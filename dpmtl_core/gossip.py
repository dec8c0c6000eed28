"""Randomized gossip (Boyd, Ghosh, Prabhakar & Shah 2006): probabilities, moments and schedule.

docs/theory.md §2. In the asynchronous model one agent i is active per tick, uniformly among the n
agents; it picks neighbour j with probability P_ij and both replace their values by the average,
x ← W_ij x with W_ij = I − (e_i − e_j)(e_i − e_j)ᵀ/2. Hence

    V = E[W] = (1/n) Σ_ij P_ij W_ij = I − D/(2n) + (P + Pᵀ)/(2n),   D_i = Σ_j (P_ij + P_ji),

and E[WᵀW] = V because every W_ij is a symmetric projection; the mean-square disagreement decays
like λ2(V)^k. P is chosen by Boyd's SDP (minimise λ2(V) over P supported on the graph, docs/design.md D6),
or uniformly over neighbours for comparison.

The SDP has structure: with w_ij = P_ij + P_ji, V = I − L(w)/(2n), so it maximises the algebraic
connectivity of a weighted Laplacian whose weights split into a row-stochastic P. Off the known
eigenvector 1 the LMI is a sum of rank-one terms, one per edge, so an interior-point method needs
only (n−1)×(n−1) dense matrices and a sparse Newton system of the size of the arcs (:func:`_ipm`),
where a generic conic solver carries an n²×n² block: on the 8×8 grid 0.29 s of CPU against 3 s
for SCS through cvxpy (see :data:`DEFAULT_SOLVER`). Every answer comes with a dual bound that proves its
λ2 optimal to 1e-8. The cvxpy path stays selectable by solver name; cvxpy is imported only then.

Every agent computes P itself from the public graph, and every agent derives the same schedule
(the active agent of each step and the uniform draw behind the partner choice) from the scenario
seed, so no coordinator is needed (docs/design.md §3 step 3, D2). Dead neighbours are skipped by
renormalising P_i· over the live ones (docs/design.md D10); the draws themselves never depend on who is
alive, so all agents agree on the schedule.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np

from dpmtl_core.seeding import generator

#: SDP solvers :func:`optimal_gossip` can use, with the options it passes to each. ``"IPM"`` is
#: the structured interior-point method of this module (no cvxpy); the others go through cvxpy.
SDP_SOLVERS: dict[str, dict[str, float]] = {
    "IPM": {"tol": 1e-10, "max_iters": 100},
    "SUBGRADIENT": {"iters": 300, "step": 2.0},
    "SCS": {"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iters": 100_000},
    "CLARABEL": {},
}

#: The solver used when none is named. IPM stops once a dual bound proves λ2 within 1e-10 of the
#: optimum where rounding allows (it raises if the proof is worse than 1e-8); its λ2 is never
#: above SCS's or Clarabel's on the test graphs, and within 3e-8 of them. 8×8 grid, median of 5
#: runs on 2 cores shared with 3-7 other jobs (benchmarks/bench_gossip.py): IPM 0.29 s of CPU in
#: about 14 Newton steps (0.4-1.0 s wall), SCS through cvxpy 2.5-3.0 s of CPU (4-6 s wall; about
#: 0.15 s of it is cvxpy's canonicalisation, the rest the solve, so calling SCS without cvxpy
#: would not help), Clarabel 6-11 s.
DEFAULT_SOLVER = "IPM"

#: Above this many agents the default is ``"SUBGRADIENT"`` (:func:`_subgradient`): IPM's dense
#: (n−1)² matrices and its arcs × arcs Newton system make it cubic in n (28 s of CPU at n = 256,
#: beyond half an hour at n = 1,000), where a first-order step costs one sparse eigenvector.
FIRST_ORDER_ABOVE = 100

#: The largest proven λ2 − λ2* IPM may return (the proof is :func:`_lambda2_lower_bound`).
_GAP_TOL = 1e-8

#: Tolerance on the row sums of a given P.
_ROW_SUM_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class GossipDesign:
    """A gossip design: P, V = E[W] and λ2(V) (docs/theory.md §2). Arrays are read-only.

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


def _sdp_solver(solver: str | None, n: int = 0) -> str:
    name = (DEFAULT_SOLVER if n <= FIRST_ORDER_ABOVE else "SUBGRADIENT") if solver is None else solver
    if name not in SDP_SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(SDP_SOLVERS)} (or None), got {solver!r}")
    if name not in ("IPM", "SUBGRADIENT"):
        import cvxpy as cp

        if name not in cp.installed_solvers():
            raise ValueError(f"solver {name!r} is not installed; installed: {', '.join(cp.installed_solvers())}")
    return name


def _edges(adj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(tails, edge, lo, hi, Q): the arcs (i, j) in np.nonzero order (tails i), the edge of each,
    the edges as node pairs lo < hi, and Q, an orthonormal basis of 1⊥ (n × (n−1)).

    Q is a Householder reflection without its first column, so with q_e = Qᵀ(e_i − e_j),
    Qᵀ L(w) Q = Σ_e w_e q_e q_eᵀ is the Laplacian of w_ij = P_ij + P_ji off its known eigenvector 1.
    """
    n = adj.shape[0]
    tails, heads = np.nonzero(adj)
    lo, hi = np.nonzero(np.triu(adj))
    index = np.zeros((n, n), dtype=np.int64)
    index[lo, hi] = index[hi, lo] = np.arange(len(lo))
    v = np.full(n, 1 / math.sqrt(n))
    v[0] -= 1.0
    Q = (np.eye(n) - 2 * np.outer(v, v) / (v @ v))[:, 1:]
    return tails, index[tails, heads], lo, hi, Q


def _quad(Y: np.ndarray, lo: np.ndarray, hi: np.ndarray, Q: np.ndarray, diagonal: bool) -> np.ndarray:
    """q_eᵀ Y q_f for all edges e, f (or only e = f): entries of QYQᵀ, as q_e = Qᵀ(e_i − e_j)."""
    Yt = Q @ Y @ Q.T
    if diagonal:
        return Yt[lo, lo] - Yt[lo, hi] - Yt[hi, lo] + Yt[hi, hi]
    a, b = np.ix_(lo, lo), np.ix_(hi, hi)
    return Yt[a] - Yt[lo[:, None], hi[None, :]] - Yt[hi[:, None], lo[None, :]] + Yt[b]


def _psd_step(L_inv: np.ndarray, dM: np.ndarray) -> float:
    """The largest α with M + α dM ⪰ 0, for M = LLᵀ ≻ 0 given by L⁻¹."""
    T = L_inv @ dM @ L_inv.T
    lowest = np.linalg.eigvalsh((T + T.T) / 2)[0]
    return math.inf if lowest >= 0 else -1.0 / lowest


def _lp_step(v: np.ndarray, dv: np.ndarray) -> float:
    """The largest α with v + α dv ≥ 0, for v > 0."""
    neg = dv < 0
    return float(np.min(-v[neg] / dv[neg])) if neg.any() else math.inf


def _ipm(adj: np.ndarray, tol: float, max_iters: float) -> tuple[np.ndarray, np.ndarray]:
    """Primal–dual interior-point method for the gossip SDP in its structured form; (p, X).

    With p the arc probabilities and w_e = P_ij + P_ji on edge e = {i, j}:

    primal: max μ s.t. S = Σ_e w_e q_e q_eᵀ − μ I ⪰ 0, Σ_j P_ij = 1, p ≥ 0 (λ2 = 1 − μ/(2n));
    dual:   min Σ_i ν_i s.t. ν_i ≥ q_eᵀ X q_e for every arc (i, j) of edge e, X ⪰ 0, tr X = 1.

    Both start strictly feasible (p uniform, X = I/(n−1)) and Newton steps keep the linear
    constraints, so the gap Σ_i ν_i − μ = ⟨X, S⟩ + zᵀp (z the slacks) bounds the error in μ. The
    LMI's terms are rank one, so the HKM Schur matrix is (BᵀXB) ∘ (BᵀS⁻¹B) with B = [q_e], edges ×
    edges, read off QXQᵀ and QS⁻¹Qᵀ; the rest of the Newton system (arcs, row sums, w = Eᵀp) is
    sparse, so it is factorised sparse: no (n²)×(n²) block (what makes a generic conic solver slow
    here) and no dense factorisation larger than n. Mehrotra predictor–corrector; stops once
    :func:`_lambda2_lower_bound` proves the λ2 of the current p within tol of the optimum, or when
    the proof has not improved for three steps, and returns the best-proven (p, X).
    """
    import scipy.sparse as sp  # here, like cvxpy: an agent handed its design imports neither
    import scipy.sparse.linalg as spla

    n = adj.shape[0]
    tails, edge, lo, hi, Q = _edges(adj)
    N, m, A = n - 1, len(lo), len(tails)
    eye = np.eye(N)

    def lmi(w: np.ndarray, mu: float) -> np.ndarray:  # Qᵀ L(w) Q − μ I
        L = np.zeros((n, n))
        L[lo, hi] = L[hi, lo] = -w
        L[np.diag_indices(n)] = np.bincount(lo, w, n) + np.bincount(hi, w, n)
        return Q.T @ L @ Q - mu * eye

    # the Newton system's sparsity: unknowns (Δp, Δw, Δμ, Δν, Δu), u = M Δw − h Δμ
    W0, U0, V0, L0 = A, A + m, A + m + 1, A + m + 1 + n
    arcs, edges = np.arange(A), np.arange(m)
    dense_r, dense_c = (W0 + a.ravel() for a in np.meshgrid(edges, edges, indexing="ij"))
    rows = np.concatenate([arcs, arcs, V0 + tails, arcs, L0 + edge, W0 + edges, L0 + edges,
                           dense_r, W0 + edges, np.full(m, U0), [U0]])
    cols = np.concatenate([arcs, V0 + tails, arcs, L0 + edge, arcs, L0 + edges, W0 + edges,
                           dense_c, np.full(m, U0), W0 + edges, [U0]])
    fixed = np.concatenate([np.ones(4 * A), -np.ones(2 * m)])

    p = 1.0 / adj.sum(axis=1)[tails]
    mu = float(np.linalg.eigvalsh(lmi(np.bincount(edge, p, m), 0.0))[0]) - 1.0
    X, nu, z = eye / N, np.full(n, 1.0 + 2.0 / N), np.ones(A)  # q_eᵀ X q_e = |q_e|²/N = 2/N
    best, since = (math.inf, p, X), 0
    for _ in range(int(max_iters)):
        S = lmi(np.bincount(edge, p, m), mu)
        gap = float(np.sum(X * S) + z @ p)
        if gap <= 2e3 * n * tol:  # the proof, not the gap, decides: at the end the dual drifts
            lambda2 = 1.0 - float(np.linalg.eigvalsh(S)[0] + mu) / (2 * n)
            proof = lambda2 - _lambda2_lower_bound(adj, X)
            best, since = ((proof, p, X), 0) if proof < best[0] else (best, since + 1)
            if proof <= tol or since >= 3:
                break
        S_inv = np.linalg.inv(S)
        M = _quad(X, lo, hi, Q, False) * _quad(S_inv, lo, hi, Q, False)
        h = _quad((X @ S_inv + S_inv @ X) / 2, lo, hi, Q, True)
        r_a = _quad(X, lo, hi, Q, True)[edge] - nu[tails] + z  # dual residuals: rounding only
        r_t, r_p = float(np.trace(X)) - 1.0, 1.0 - np.bincount(tails, p, n)
        values = np.concatenate([z / p, fixed, M.ravel(), -h, -h, [np.sum(X * S_inv)]])
        K = sp.csc_matrix((values, (rows, cols)), shape=(L0 + m, L0 + m))
        try:
            lu = spla.splu(K)
        except RuntimeError:  # singular in floating point: the end of the path
            break

        def newton(R: np.ndarray, r_lp: np.ndarray) -> tuple[np.ndarray, ...]:
            # Newton step for XS = R + XS, z∘p = r_lp + z∘p, keeping the linear constraints
            Km = R @ S_inv
            Km = (Km + Km.T) / 2
            k_lp = r_lp / p
            g = r_a + _quad(Km, lo, hi, Q, True)[edge] + k_lp
            zeros = np.zeros(m)
            rhs = np.concatenate([g, zeros, [-r_t - np.trace(Km)], r_p, zeros])
            sol = lu.solve(rhs)
            sol += lu.solve(rhs - K @ sol)  # one step of iterative refinement
            dp, dw, dmu, dnu = sol[:A], sol[W0:U0], sol[U0], sol[V0:L0]
            dS = lmi(dw, dmu)
            dX = Km - X @ dS @ S_inv
            return dp, dmu, dnu, dS, (dX + dX.T) / 2, k_lp - z / p * dp

        try:
            S_L, X_L = np.linalg.inv(np.linalg.cholesky(S)), np.linalg.inv(np.linalg.cholesky(X))
            dp, _, _, dS, dX, dz = newton(-X @ S, -z * p)
            ap = min(1.0, _psd_step(S_L, dS), _lp_step(p, dp))
            ad = min(1.0, _psd_step(X_L, dX), _lp_step(z, dz))
            affine = float(np.sum((X + ad * dX) * (S + ap * dS)) + (z + ad * dz) @ (p + ap * dp))
            target = (affine / gap) ** 3 * gap / (N + A)
            dp, dmu, dnu, dS, dX, dz = newton(target * eye - X @ S - dX @ dS, target - z * p - dz * dp)
            ap = min(1.0, 0.95 * _psd_step(S_L, dS), 0.95 * _lp_step(p, dp))
            ad = min(1.0, 0.95 * _psd_step(X_L, dX), 0.95 * _lp_step(z, dz))
        except np.linalg.LinAlgError:  # rounding at the end of the path
            break
        p, mu = p + ap * dp, mu + ap * dmu
        X, nu, z = X + ad * dX, nu + ad * dnu, z + ad * dz
    return (best[1], best[2]) if best[0] < math.inf else (p, X)


def _lambda2_lower_bound(adj: np.ndarray, X: np.ndarray) -> float:
    """A lower bound on the optimal λ2 from any symmetric X (weak duality, see :func:`_ipm`).

    X is shifted by a multiple of I until X ⪰ 0 and scaled to tr X = 1, and ν_i set to the max over
    the edges e at i of q_eᵀ X q_e,
    which makes (X, ν) dual feasible, so μ* ≤ Σ_i ν_i and λ2* ≥ 1 − Σ_i ν_i/(2n).
    """
    n = adj.shape[0]
    tails, edge, lo, hi, Q = _edges(adj)
    N = n - 1
    X = (X + X.T) / 2
    shift = max(0.0, -float(np.linalg.eigvalsh(X)[0]))
    X = (X + shift * np.eye(N)) / (np.trace(X) + shift * N)
    nu = np.zeros(n)
    np.maximum.at(nu, tails, _quad(X, lo, hi, Q, True)[edge])
    return 1.0 - float(nu.sum()) / (2 * n)


def _fiedler(L: object, k: int = 1, v0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` smallest eigenvalues of the Laplacian ``L`` (dense or sparse, n × n) off its
    eigenvector 1, and unit eigenvectors ⊥ 1 (columns): dense ``eigh`` up to 64 nodes, else
    shift-invert Lanczos (a sparse LU of L + 10⁻⁶ I) started from ``v0`` (a guess of the
    eigenvector, e.g. the last iterate's: Lanczos then converges in a few steps)."""
    import scipy.sparse as sps

    n = L.shape[0]
    if n <= 64 or k + 1 >= n - 1:
        w, v = np.linalg.eigh(L.toarray() if sps.issparse(L) else np.asarray(L))
        w, v = w[1:k + 1], v[:, 1:k + 1]
    else:
        from scipy.sparse.linalg import eigsh

        start = np.linspace(1.0, 2.0, n) if v0 is None else v0 + 1.0 / math.sqrt(n)   # not ⊥ 1: 1 is wanted too
        w, v = eigsh(sps.csc_matrix(L), k=k + 1, sigma=-1e-6, which="LM", v0=start)
        order = np.argsort(w)[1:]
        w, v = w[order], v[:, order]
    v = v - v.mean(axis=0)
    return w, v / np.linalg.norm(v, axis=0)


def _row_simplex(p: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """The Euclidean projection of the arc values ``p`` onto Π_i {P_i· ≥ 0, Σ_j P_ij = 1}: each
    tail's arcs onto a simplex (sort, then the threshold of Duchi et al.), all rows at once;
    ``slots`` (n, Δ) holds the arc indices of each tail, −1 where a row has fewer."""
    x = np.where(slots >= 0, p[slots], -np.inf)
    u = -np.sort(-x, axis=1)
    css = np.cumsum(np.where(np.isfinite(u), u, 0.0), axis=1) - 1.0
    ks = np.arange(1, slots.shape[1] + 1)
    r = np.sum((u - css / ks > 0) & np.isfinite(u), axis=1) - 1
    theta = css[np.arange(len(r)), r] / (r + 1)
    out = np.empty_like(p)
    ok = slots >= 0
    out[slots[ok]] = np.maximum(x - theta[:, None], 0.0)[ok]
    return out


#: The supergradient ascent stops after this many iterations without a gain of λ2(L) by a
#: factor 1 + _SUBGRADIENT_GAIN over its best.
_SUBGRADIENT_PATIENCE = 30
_SUBGRADIENT_GAIN = 1e-4


def _subgradient(adj: np.ndarray, iters: int, step: float) -> np.ndarray:
    """p (one entry per arc, np.nonzero order) by projected supergradient ascent on λ2(L(w)),
    w_ij = P_ij + P_ji, from the uniform design (Boyd et al., "Randomized gossip algorithms",
    §V: the subgradient of λ2 is (v_i − v_j)² with v the unit Fiedler vector). The step is
    ``step`` · λ2 / ‖g‖ / √k at iteration k; the best iterate is returned, after ``iters``
    iterations or once :data:`_SUBGRADIENT_PATIENCE` in a row have not raised λ2(L) by a factor
    1 + :data:`_SUBGRADIENT_GAIN`. Each iteration costs one sparse eigenvector, started from the
    last (so the design is O(iters · |E|) besides the eigen-solves). On the 25 × 40 grid the stop
    comes after about 40 iterations, with a gap 0.4 % above the uniform design's where 300 give
    1.1 %, in a third of the time (``python launch.py bench``, section 3c)."""
    import scipy.sparse as sps

    n = adj.shape[0]
    tails, heads = np.nonzero(adj)
    deg = adj.sum(axis=1).astype(np.int64)
    p = 1.0 / deg[tails]
    slots = np.full((n, int(deg.max())), -1, dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(deg)[:-1]])
    slots[tails, np.arange(len(tails)) - first[tails]] = np.arange(len(tails))
    both = np.concatenate([tails, heads])

    best, best_p, best_k, v = -math.inf, p, 0, None
    for k in range(1, iters + 1):
        w = sps.csr_matrix((np.concatenate([p, p]), (both, np.concatenate([heads, tails]))), shape=(n, n))
        L = sps.diags(np.asarray(w.sum(axis=1)).ravel()) - w
        (lam,), v = _fiedler(L, v0=None if v is None else v[:, 0])
        if lam > best * (1 + _SUBGRADIENT_GAIN):
            best_k = k
        if lam > best:
            best, best_p = lam, p
        if k - best_k >= _SUBGRADIENT_PATIENCE:
            break
        g = (v[tails, 0] - v[heads, 0]) ** 2
        p = _row_simplex(p + step * best / (np.linalg.norm(g) * math.sqrt(k)) * g, slots)

    return best_p


def _cvxpy_sdp(adj: np.ndarray, name: str) -> np.ndarray:
    """p (one entry per arc, in np.nonzero order) from the SDP in P, built and solved by cvxpy."""
    import cvxpy as cp
    import scipy.sparse as sp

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
    return p.value


def optimal_gossip(
    adjacency: object, solver: str | None = None, labels: Sequence[object] | None = None
) -> GossipDesign:
    """Boyd's fastest-gossip SDP: minimise s over P subject to

    P ≥ 0, P_ij = 0 off the graph and on the diagonal, Σ_j P_ij = 1, V(P) − 11ᵀ/n ⪯ s I.

    With w_ij = P_ij + P_ji, V = I − L(w)/(2n), so this maximises the algebraic connectivity of
    L(w). ``solver`` is a key of :data:`SDP_SOLVERS`; None means :data:`DEFAULT_SOLVER`.
    ``"IPM"`` solves the structured form (:func:`_ipm`) and checks a dual certificate: it raises
    RuntimeError unless the returned λ2 is provably within 1e-8 of the optimum. ``"SCS"`` and
    ``"CLARABEL"`` build the SDP in P with cvxpy (imported only then). P has one variable per arc
    of the graph, so it is zero off the graph by construction. The solver's P is then cleaned
    (negatives clipped to 0, rows renormalised) and V and λ2 are recomputed exactly from the
    cleaned P, so the design is always valid and λ2 is the true value of the returned P.

    The optimal P need not be unique (V depends on P only through P + Pᵀ); the one returned is
    the solver's, the same on every call with the same solver and inputs.
    """
    name = _sdp_solver(solver, np.shape(adjacency)[0] if np.ndim(adjacency) == 2 else 0)
    start = time.perf_counter()
    adj = check_adjacency(adjacency, labels)
    n = adj.shape[0]
    rows, cols = np.nonzero(adj)
    if name == "IPM":
        p, X = _ipm(adj, **SDP_SOLVERS[name])
    elif name == "SUBGRADIENT":
        p = _subgradient(adj, **SDP_SOLVERS[name])
    else:
        p = _cvxpy_sdp(adj, name)
    P_opt = np.zeros((n, n))
    P_opt[rows, cols] = np.maximum(p, 0.0)
    P_opt /= P_opt.sum(axis=1, keepdims=True)
    bound = _lambda2_lower_bound(adj, X) if name == "IPM" else None
    design = _design(P_opt, "sdp", name, time.perf_counter() - start)
    if bound is not None and design.lambda2 - bound > _GAP_TOL:
        raise RuntimeError(
            f"gossip SDP: IPM certifies λ2 = {design.lambda2!r} only within "
            f"{design.lambda2 - bound:.3g} of the optimum"
        )
    return design


def _check_int(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


#: The active agent recorded for a step where nobody gossips (step 0, which only publishes the
#: initial outputs); agent ids are 1 … n, so it is no agent's id.
NO_AGENT = 0


@dataclass(frozen=True, eq=False)
class GossipSchedule:
    """The asynchronous schedule of a run, steps t = 0 … n_steps − 1 (docs/design.md §3 step 3).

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
        if active.ndim not in (1, 2) or draws.shape != active.shape:
            raise ValueError(
                "active_indices and draws must be arrays of the same length and shape, (steps,) or (steps, rounds), "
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
    def from_seed(cls, seed: int, n: int, n_steps: int, rounds: int = 1) -> GossipSchedule:
        """The schedule of root ``seed`` for n agents: one (active, draw) pair per step and round.

        Step t, round r uses the (t·R + r)-th pair of uniforms of the ``"gossip_schedule"``
        stream, so the schedule for fewer steps is a prefix of the one for more, in every process,
        and R = 1 is the paper's schedule (one pair per step). With R > 1 the arrays have shape
        (n_steps, R).
        """
        n = _check_int("n", n, 2)
        n_steps = _check_int("n_steps", n_steps, 0)
        rounds = _check_int("rounds", rounds, 1)
        uniforms = generator(seed, "gossip_schedule").random((n_steps, rounds, 2))
        active = np.minimum(np.floor(uniforms[..., 0] * n), n - 1).astype(np.int64)
        if rounds == 1:
            return cls(n=n, active_indices=active[:, 0], draws=uniforms[:, 0, 1])
        return cls(n=n, active_indices=active, draws=uniforms[..., 1])

    @property
    def n_steps(self) -> int:
        """Number of steps covered."""
        return len(self.active_indices)

    @property
    def rounds(self) -> int:
        """Rounds per step (1: the paper's schedule)."""
        return 1 if self.active_indices.ndim == 1 else int(self.active_indices.shape[1])

    def _step(self, t: object) -> int:
        if isinstance(t, bool) or not isinstance(t, Integral) or not 0 <= t < self.n_steps:
            raise ValueError(f"t must be an integer step in 0 … {self.n_steps - 1}, got {t!r}")
        return int(t)

    def _at(self, array: np.ndarray, t: int, r: int) -> object:
        t = self._step(t)
        if not 0 <= r < self.rounds:
            raise ValueError(f"round must be in 0 … {self.rounds - 1}, got {r!r}")
        return array[t] if array.ndim == 1 else array[t, r]

    def active(self, t: int, r: int = 0) -> int:
        """a_t: the index (0 … n−1) of the agent active at step t (round ``r``)."""
        return int(self._at(self.active_indices, t, r))

    def partner(self, t: int, P_row: object, live_mask: object, r: int = 0) -> int | None:
        """The active agent's partner index at step t (round ``r``): l ~ P_i· over live
        neighbours, renormalised.

        ``P_row`` is row a_t of P; ``live_mask[j]`` says whether agent j is alive. The choice is the
        inverse CDF of the renormalised row at ``draws[t]``; None when no neighbour is alive.
        """
        u = float(self._at(self.draws, t, r))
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


# --------------------------------------------------------------------------------------------
# matching rounds (docs/theory.md §12)


def edge_colouring(adjacency: object) -> tuple[tuple[tuple[int, int], ...], ...]:
    """A proper edge colouring of the graph: its classes, each a matching of (i, j) index pairs.

    Greedy over the edges in lexicographic order, each taking the smallest colour free at both
    ends (at most 2Δ − 1 colours; Δ on the rings of even length and the grids of the swarms).
    Deterministic, so every agent derives the same classes from the public graph.
    """
    adj = check_adjacency(adjacency)
    used: list[set[int]] = [set() for _ in range(adj.shape[0])]
    classes: list[list[tuple[int, int]]] = []
    for i, j in zip(*np.nonzero(np.triu(adj))):
        c = 0
        while c in used[i] or c in used[j]:
            c += 1
        if c == len(classes):
            classes.append([])
        classes[c].append((int(i), int(j)))
        used[i].add(c)
        used[j].add(c)
    return tuple(tuple(m) for m in classes)


def matching_matrix(n: int, matching: Sequence[tuple[int, int]]) -> np.ndarray:
    """W_M = Π_{(i,j)∈M} W_ij = I − ½ Σ_{(i,j)∈M} (e_i − e_j)(e_i − e_j)ᵀ: the pairs of a matching
    average at once. Disjoint pairs commute, so W_M is a symmetric projection (W_M² = W_M)."""
    W = np.eye(n)
    for i, j in matching:
        W[i, i] = W[j, j] = W[i, j] = W[j, i] = 0.5
    return W


@dataclass(frozen=True, eq=False)
class MatchingDesign:
    """Matching rounds: ``classes`` (matchings of index pairs), class c drawn with probability
    ``pi[c]``; ``W`` = E[W_M] = Σ_c π_c W_{M_c} = I − ½ L(w) with w_e = π_{c(e)}, and
    ``lambda2`` = λ2(W). E[W_MᵀW_M] = W because every W_M is a symmetric projection, so one round
    contracts the mean square disagreement by λ2 (docs/theory.md §12). Arrays are read-only."""

    classes: tuple[tuple[tuple[int, int], ...], ...]
    pi: np.ndarray
    W: np.ndarray
    lambda2: float
    solve_s: float


def matching_mean(n: int, classes: Sequence[Sequence[tuple[int, int]]], pi: object) -> np.ndarray:
    """E[W_M] = Σ_c π_c W_{M_c}, computed in this order (the same bits in every process)."""
    W = np.zeros((n, n))
    for c, m in enumerate(classes):
        W += float(np.asarray(pi)[c]) * matching_matrix(n, m)
    return W


#: Solvers of :func:`optimal_matching`'s class probabilities: ``"CUTS"`` (cutting planes) and
#: the SDP through cvxpy and SCS (an n × n LMI: cubic in n per SCS iteration).
MATCHING_SOLVERS = ("CUTS", "SCS")


def optimal_matching(adjacency: object, labels: Sequence[object] | None = None,
                     solver: str | None = None) -> MatchingDesign:
    """The matching rounds of the greedy edge colouring with the π that minimises λ2(E[W_M]).

    λ2(I − ½L(w)) = 1 − ½ λ2(L(w)), and λ2(L(w)) is concave in w, so the optimum maximises the
    concave λ2(Σ_c π_c L_c) over π in the simplex: C ≤ 2Δ − 1 variables, one per colour class.
    ``"CUTS"`` (the default above :data:`FIRST_ORDER_ABOVE` agents) solves it by Kelley's cutting
    planes: every unit v ⊥ 1 gives
    λ2(L(π)) ≤ Σ_c π_c vᵀL_c v for every π, so the bottom eigenvectors at each iterate are cuts
    of a small LP (HiGHS) whose optimum bounds λ2* from above; it stops when the best iterate is
    within 1e-7 (relative) of that bound, or after 60 iterations. Each iteration costs a few sparse eigenvectors (:func:`_fiedler`),
    so the design stays cheap at n = 1,000. ``"SCS"`` (the default up to :data:`FIRST_ORDER_ABOVE`
    agents, where it is faster) solves the n × n SDP through cvxpy (one class needs no solve). π is cleaned (clipped at 0 and renormalised), kept only if it beats
    the uniform π, and W, λ2 are recomputed exactly from it.
    """
    if solver is None:
        solver = "SCS" if np.shape(adjacency)[0] <= FIRST_ORDER_ABOVE else "CUTS"
    if solver not in MATCHING_SOLVERS:
        raise ValueError(f"solver must be one of {', '.join(MATCHING_SOLVERS)}, got {solver!r}")
    start = time.perf_counter()
    adj = check_adjacency(adjacency, labels)
    n = adj.shape[0]
    classes = edge_colouring(adj)
    uniform = np.full(len(classes), 1.0 / len(classes))
    if len(classes) == 1:
        pi = np.ones(1)
    else:
        solved = _matching_cuts(n, classes) if solver == "CUTS" else _matching_scs(n, classes)
        pi = uniform
        if solved is not None:
            solved = np.maximum(np.asarray(solved, dtype=float), 0.0)
            solved = solved / solved.sum()
            if _lambda2_of(n, classes, solved) < _lambda2_of(n, classes, uniform):
                pi = solved
    return matching_design(n, classes, pi, time.perf_counter() - start)


def _matching_scs(n: int, classes: Sequence[Sequence[tuple[int, int]]]) -> np.ndarray | None:
    """π from the SDP over the classes with cvxpy and SCS (None if it did not solve)."""
    import cvxpy as cp

    laplacians = [2.0 * (np.eye(n) - matching_matrix(n, m)) for m in classes]
    p = cp.Variable(len(classes), nonneg=True)
    s = cp.Variable()
    L = sum(p[c] * laplacians[c] for c in range(len(classes)))
    proj = np.eye(n) - np.full((n, n), 1.0 / n)
    problem = cp.Problem(cp.Maximize(s), [cp.sum(p) == 1, (L + L.T) / 2 - s * proj >> 0])
    problem.solve(solver="SCS", eps_abs=1e-9, eps_rel=1e-9, max_iters=200_000)
    if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and p.value is not None:
        return np.asarray(p.value, dtype=float)
    return None


def _matching_cuts(n: int, classes: Sequence[Sequence[tuple[int, int]]], tol: float = 1e-7,
                   max_iters: int = 60, vectors: int = 4) -> np.ndarray:
    """π maximising λ2(Σ_c π_c L_c) over the simplex by Kelley's cutting planes (see
    :func:`optimal_matching`): the best iterate once the LP's bound is within ``tol`` of it."""
    import scipy.sparse as sps
    from scipy.optimize import linprog

    C = len(classes)
    lap = []
    for m in classes:
        i, j = np.array(m, dtype=np.int64).T
        rows = np.arange(len(i))
        B = sps.csr_matrix((np.r_[np.ones(len(i)), -np.ones(len(i))], (np.r_[rows, rows], np.r_[i, j])), shape=(len(i), n))
        lap.append((B.T @ B).tocsr())
    pi = np.full(C, 1.0 / C)
    best, best_pi, cuts = -math.inf, pi, []
    k = min(vectors, n - 2)
    for _ in range(max_iters):
        L = sum(pi[c] * lap[c] for c in range(C))
        lam, v = _fiedler(L, k)
        if lam[0] > best:
            best, best_pi = float(lam[0]), pi
        cuts += [[float(v[:, q] @ (lap[c] @ v[:, q])) for c in range(C)] for q in range(v.shape[1])]
        # max s  s.t.  s ≤ g·π for every cut, Σ π = 1, π ≥ 0   (variables π, s)
        res = linprog(np.r_[np.zeros(C), -1.0], A_ub=np.c_[-np.array(cuts), np.ones(len(cuts))],
                      b_ub=np.zeros(len(cuts)), A_eq=np.r_[np.ones(C), 0.0][None, :], b_eq=[1.0],
                      bounds=[(0, None)] * C + [(None, None)], method="highs")
        if res.status != 0:
            break
        pi, bound = np.maximum(res.x[:C], 0.0), -res.fun
        pi = pi / pi.sum()
        if bound - best <= tol * max(1.0, abs(bound)):
            break
    return best_pi


def _lambda2_of(n: int, classes: Sequence[Sequence[tuple[int, int]]], pi: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(matching_mean(n, classes, pi))[-2])


def matching_design(n: int, classes: Sequence[Sequence[tuple[int, int]]], pi: object,
                    solve_s: float = 0.0) -> MatchingDesign:
    """The :class:`MatchingDesign` of given classes and probabilities (W and λ2 computed here)."""
    pi = np.array(pi, dtype=float)
    W = matching_mean(n, classes, pi)
    lambda2 = float(np.linalg.eigvalsh(W)[-2])
    pi.setflags(write=False)
    W.setflags(write=False)
    classes = tuple(tuple((int(i), int(j)) for i, j in m) for m in classes)
    return MatchingDesign(classes, pi, W, lambda2, solve_s)


def matching_classes(seed: int, pi: object, n_steps: int, rounds: int) -> np.ndarray:
    """The class drawn for each (step, round), shape (n_steps, rounds): the inverse CDF of π at
    the uniforms of the ``"gossip_matching"`` stream (a prefix for fewer steps)."""
    n_steps = _check_int("n_steps", n_steps, 0)
    rounds = _check_int("rounds", rounds, 1)
    cdf = np.cumsum(np.asarray(pi, dtype=float))
    u = generator(seed, "gossip_matching").random((n_steps, rounds))
    out = np.minimum(np.searchsorted(cdf, u * cdf[-1], side="right"), len(cdf) - 1).astype(np.int64)
    out.setflags(write=False)
    return out
