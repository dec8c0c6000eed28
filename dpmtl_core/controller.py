"""The Diff-MILP controller of one agent (THEORY §8, DESIGN D5), with one ``make_step``.

At step t agent i plans the inputs u_l[t..t+2H−1] of every agent l (cooperatively, as the
paper's notation has it; ``others = "zero"`` plans only its own and predicts the others as
unforced) and applies only its own first input. Per coordinate d and plan step k:

    s[k+1]  = a_i s[k] + b_i u_i[k]                      own true state, s[0] = s_i[t] (measured)
    ŝ_l[k+1] = a_l ŝ_l[k] + b_l u_l[k]                   the others' states as agent i predicts them
                                                         (zero innovation, THEORY §6); ŝ_i = s
    ζ̂[k+1]  = V ζ̂[k] + ŝ[k+1] − ŝ[k]                   its copy of every agent's consensus state
    φ_i  holds on s at every start j ∈ [0, H−1] with robustness ≥ r_min
    φ_s  holds on ζ̂_i at every start j with robustness ≥ r_min, and where a certificate is
         possible with the confidence offsets m[t+k] of ``certificate`` / ``error_bound``
    |u_l[k]_d| ≤ u_max,l;  cost Σ u² by tangent cuts, added lazily (or Σ|u|)

Memory of the past. A receding horizon that enforces F[0,N) only from now on can put the visit
off forever (every plan meets it at its last sample, and every next plan again). So each spec is
also enforced at the H − 1 starts before t whose windows reach into the plan, over the realised
past (own states; own ζ_i), as BluSTL keeps its history: an obligation taken on stays due. If
the past can no longer be honoured (the realised ζ_i missed a deadline), those starts are dropped
for this step and the status says so.

Size. Cooperatively the model holds every agent's ŝ_l and ζ̂_l over the plan, so it grows with n
(and its first solves with it). With ``others = "zero"`` the others are unforced, so every ŝ_l
and ζ̂_l but the own are fixed by the data: they are eliminated and ζ̂_i becomes an affine map of
the own planned states, one row per (k, d) whose constants are set every step
(:meth:`Controller._build_own`). Same feasible set in (u_i, s, ζ̂_i), same optimum, and a size
that does not depend on n; the cooperative model is left as it is.

The model is built once (HiGHS, threads = 1) and updated in place every step: the initial
values are column bounds, the offsets are row bounds and big-M coefficients. Column bounds of
the later states are the reachable sets from the environment bound, so every big-M is valid
for every step. On infeasibility or a time-out without an incumbent the shifted previous plan
is applied (then the safe default u = 0) and the reason is returned.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import highspy
import numpy as np
import scipy.sparse as sp

from dpmtl_core import certificate, encoding, error_bound, mtl
from dpmtl_core.scenario import Scenario


@dataclass(frozen=True)
class Plan:
    """The result of one :meth:`Controller.make_step` (units: the paper's)."""

    u: np.ndarray            # (d,) the input applied now, u_i[t]
    inputs: np.ndarray       # (2H, d) agent i's own planned inputs
    states: np.ndarray       # (2H+1, d) its planned true states
    centroid: np.ndarray     # (2H+1, d) its predicted centroid estimate ζ̂_i
    status: str              # HiGHS model status ("optimal", "time_limit", "infeasible", ...)
    fallback: str | None     # why a fallback was applied, or None
    certified: bool          # the confidence offsets were imposed and met
    confidence: float        # lower bound on P(η ⊨ φ_s at t) from the plan (THEORY §4)
    robustness: float        # robustness of φ_i on the planned states at j = 0
    objective: float
    solve_ms: float


def reach_bounds(start: float, a: float, b: float, u_max: float, steps: int) -> np.ndarray:
    """Bounds B[k] ≥ |s[k]| for k = 0..steps when |s[0]| ≤ start and |u| ≤ u_max."""
    out = np.empty(steps + 1)
    out[0] = start
    for k in range(steps):
        out[k + 1] = abs(a) * out[k] + abs(b) * u_max
    return out


class Controller:
    """Diff-MILP for agent ``agent`` of ``scenario``; call :meth:`make_step` once per step."""

    def __init__(self, scenario: Scenario, agent: int, V: np.ndarray, rho: np.ndarray) -> None:
        """``V`` = E[W] (n×n); ``rho`` (T, d): the error bound ρ_d[t] for every absolute step t."""
        self.sc, self.i, self.V = scenario, agent - 1, np.asarray(V, dtype=float)
        self.rho = np.asarray(rho, dtype=float)
        self.H = scenario.horizon
        self.K = 2 * self.H
        self.me = scenario.agents[self.i]
        self.phi = self.me.formula.nnf()
        self.phi_s = scenario.system.nnf()
        self.rule = error_bound.RULE_FOR_VARIANT[scenario.bound_variant]
        self.gammas = certificate.leaf_gammas(self.phi_s, scenario.gamma_min)
        self.depths = [certificate.max_depth(leaf.region, leaf.negated) if isinstance(leaf, mtl.InRegion)
                       else math.inf for leaf in self.phi_s.leaves()]
        self.previous: np.ndarray | None = None
        self.highs = self._build()

    # -- model ------------------------------------------------------------------------------

    def _build(self) -> "highspy.Highs":
        sc, n, K, d = self.sc, self.sc.n, self.K, self.sc.dim
        m = encoding.MILP()
        a = np.array([ag.a for ag in sc.agents])
        b = np.array([ag.b for ag in sc.agents])
        umax = np.array([ag.u_max for ag in sc.agents])
        planned = np.ones(n, bool) if sc.others == "cooperative" else np.arange(n) == self.i

        # Column bounds: the reachable sets bs[l, k] ≥ |ŝ_l[k]| (the own state from |s| ≤ S0, the
        # others' estimates from 2·S0) and bz[k] ≥ |ζ̂[k]|, since V is row-stochastic:
        # |ζ̂[k+1]| ≤ |ζ̂[k]| + max_l |ŝ_l[k+1] − ŝ_l[k]|.
        S0 = sc.bound
        starts = np.where(np.arange(n) == self.i, S0, 2 * S0)
        bs = np.array([reach_bounds(starts[l], a[l], b[l], umax[l], K) for l in range(n)])
        step = np.max(error_bound.displacement_bound(a, b, umax, starts, K), axis=0)
        bz = 2 * S0 + np.concatenate([[0.0], np.cumsum(step)])
        if sc.others == "zero":
            own_u, own_s, own_z = self._build_own(m, a, b, umax, bs, bz)
            U = SH = Z = None
            planned_cols = own_u.ravel()
        else:
            # inputs U[l, k, d]
            ub_u = np.repeat((umax * planned)[:, None, None], K, axis=1).repeat(d, axis=2)
            U = m.add_vars(n * K * d, -ub_u.ravel(), ub_u.ravel()).reshape(n, K, d)

            # predicted states SH[l, k, d] (own row = the true planned state), consensus copy Z[l, k, d]
            SH = np.empty((n, K + 1, d), dtype=int)
            for l in range(n):
                lim = np.repeat(bs[l][:, None], d, axis=1).ravel()
                SH[l] = m.add_vars((K + 1) * d, -lim, lim).reshape(K + 1, d)
            Z = m.add_vars(n * (K + 1) * d, -np.tile(np.repeat(bz, d), n), np.tile(np.repeat(bz, d), n)).reshape(n, K + 1, d)

            rows, cols, vals = [], [], []
            r = 0
            for l in range(n):
                for k in range(K):
                    for c in range(d):   # ŝ_l[k+1] − a_l ŝ_l[k] − b_l u_l[k] = 0
                        rows += [r, r, r]; cols += [SH[l, k + 1, c], SH[l, k, c], U[l, k, c]]
                        vals += [1.0, -a[l], -b[l]]; r += 1
            nz = np.nonzero(self.V)
            for k in range(K):
                for l in range(n):
                    sel = nz[1][nz[0] == l]
                    for c in range(d):   # ζ̂_l[k+1] − Σ_m V_lm ζ̂_m[k] − ŝ_l[k+1] + ŝ_l[k] = 0
                        rows += [r] * (3 + len(sel)); cols += [Z[l, k + 1, c], SH[l, k + 1, c], SH[l, k, c]]
                        cols += list(Z[sel, k, c]); vals += [1.0, -1.0, 1.0] + list(-self.V[l, sel]); r += 1
            A = sp.csr_matrix((vals, (rows, cols)), shape=(r, m.num_cols))
            m.add_rows(np.zeros(r), np.zeros(r), A)
            planned_cols = U[planned].ravel()
            own_u, own_s, own_z = U[self.i], SH[self.i], Z[self.i]

        self._cuts = None
        if sc.cost == "quadratic":
            self._cuts = encoding.TangentCuts(m, planned_cols, float(umax[planned].max()), grid=sc.cost_grid)
        else:
            encoding.l1_cost(m, planned_cols)

        # the realised past: P = H − 1 samples before t, fixed each step by their bounds
        P = self.H - 1
        self.past_s = m.add_vars(P * d, -S0, S0).reshape(P, d)
        self.past_z = m.add_vars(P * d, -bz[0], bz[0]).reshape(P, d)
        starts = range(P + self.H)   # signal index j ↔ absolute start t − P + j
        own_signal = np.vstack([self.past_s, own_s])
        sys_signal = np.vstack([self.past_z, own_z])
        self._own = encoding.encode(m, self.phi, own_signal, starts, sc.r_min)
        self._sys = encoding.encode(m, self.phi_s, sys_signal, starts, self._margins(0)[0])
        self.U, self.SH, self.Z = U, SH, Z                 # cooperative: every agent's columns
        self._own_u, self._own_s, self._own_z = own_u, own_s, own_z
        self.history: list[tuple[np.ndarray, np.ndarray]] = []   # (s, ζ_i) of the last P steps
        self.bs, self.bz = bs, bz
        self.num_rows, self.num_cols = m.num_rows, m.num_cols
        self.num_binaries = int(np.count_nonzero(m.integer))
        return m.build(time_limit=sc.time_limit_s)

    def _build_own(self, m: encoding.MILP, a: np.ndarray, b: np.ndarray, umax: np.ndarray,
                   bs: np.ndarray, bz: np.ndarray):
        """``others = "zero"``: only the own inputs, states and centroid estimate are columns.

        With the others unforced, ŝ_l[k] = a_l^k ŝ_l[0] for l ≠ i, and unrolling the consensus
        propagation gives agent i's own row as an affine map of its own planned states:

            ζ̂_i[k] = (V^k ζ̂[0])_i + Σ_{l≠i} Σ_{m=1..k} (V^{k−m})_il (a_l^m − a_l^{m−1}) ŝ_l[0]
                     + Σ_{m=1..k} (V^{k−m})_ii (s[m] − s[m−1]).

        So the model holds one row per (k, d) for ζ̂_i (its last sum as coefficients, the rest as
        the row's right-hand side, set every step) instead of the n(2H)d rows of every ŝ_l and ζ̂_l:
        its size does not grow with n. The eliminated columns were fixed by the equations, and their
        bounds (the reachable sets below) are implied, so the feasible set in (u_i, s, ζ̂_i) and
        the optimum are those of the full model. Column bounds and big-M are as in the full model.
        """
        n, K, d, i = self.sc.n, self.K, self.sc.dim, self.i
        U = m.add_vars(K * d, -umax[i], umax[i]).reshape(K, d)
        S = m.add_vars((K + 1) * d, -np.repeat(bs[i], d), np.repeat(bs[i], d)).reshape(K + 1, d)
        Z = m.add_vars((K + 1) * d, -np.repeat(bz, d), np.repeat(bz, d)).reshape(K + 1, d)
        rows, cols, vals = [], [], []
        r = 0
        for k in range(K):
            for c in range(d):   # s[k+1] − a_i s[k] − b_i u[k] = 0
                rows += [r, r, r]; cols += [S[k + 1, c], S[k, c], U[k, c]]
                vals += [1.0, -a[i], -b[i]]; r += 1
        m.add_rows(np.zeros(r), np.zeros(r), sp.csr_matrix((vals, (rows, cols)), shape=(r, m.num_cols)))
        # V^j for j = 0..K; p[j] = (V^j)_ii
        Vp = np.empty((K + 1, n, n))
        Vp[0] = np.eye(n)
        for j in range(1, K + 1):
            Vp[j] = Vp[j - 1] @ self.V
        p = Vp[:, i, i]
        rows, cols, vals = [], [], []
        r = 0
        for k in range(1, K + 1):
            for c in range(d):   # ζ̂_i[k] − Σ_m p[k−m] (s[m] − s[m−1]) = constant
                coef = np.zeros(k + 1)
                for mm in range(1, k + 1):
                    coef[mm] -= p[k - mm]
                    coef[mm - 1] += p[k - mm]
                rows += [r] * (k + 2); cols += [Z[k, c]] + list(S[: k + 1, c]); vals += [1.0] + list(coef); r += 1
        self._zero_rows = m.add_rows(np.zeros(r), np.zeros(r), sp.csr_matrix((vals, (rows, cols)), shape=(r, m.num_cols)))
        # The rows' constants are linear in the data: (V^k ζ̂[0])_i + G[k] ŝ[0], where
        # G[k, l] = Σ_{m=1..k} (V^{k−m})_il (a_l^m − a_l^{m−1}) for l ≠ i (0 for the own column).
        powers = a[None, :] ** np.arange(K + 1)[:, None]                       # (K+1, n)
        gain = (powers[1:] - powers[:-1]) * (np.arange(n) != i)                # (K, n), m = 1..K
        G = np.array([sum(Vp[k - mm, i] * gain[mm - 1] for mm in range(1, k + 1)) for k in range(1, K + 1)])
        self._zero_maps = (Vp[1:, i], G)                                       # two (K, n) matrices
        return U, S, Z

    def _set_own_initial(self, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> None:
        """``others = "zero"``: fix s[0] and ζ̂_i[0], and set the affine map's constants."""
        h, i = self.highs, self.i
        shat0 = np.clip(s_hat, -self.bs[:, :1], self.bs[:, :1])
        zeta0 = np.clip(zeta_hat, -self.bz[0], self.bz[0])
        cols = np.concatenate([self._own_s[0], self._own_z[0]]).astype(np.int32)
        vals = np.concatenate([s, zeta0[i]])
        h.changeColsBounds(len(cols), cols, vals, vals)
        Vz, G = self._zero_maps
        rhs = (Vz @ zeta0 + G @ shat0).ravel()                                 # (K, d), k-major like the rows
        rows = self._zero_rows.astype(np.int32)
        if h.changeRowsBounds(len(rows), rows, rhs, rhs) != highspy.HighsStatus.kOk:
            raise RuntimeError("HiGHS rejected the consensus map's constants")

    def _margins(self, t: int, certify: bool = True):
        """(margin(leaf, j), certifiable) for the system spec at absolute step t.

        ``j`` indexes the signal [past | plan], so plan step k = j − (H − 1). The past is not
        certified (it happened) and needs only to have held (margin 0); the plan's samples need
        r_min, and the confidence offsets when the certificate is possible for every start in
        [t, t + H − 1].
        """
        P, rho, r_min = self.H - 1, self.rho, self.sc.system_r_min
        offset = {}
        for leaf, g in self.gammas.items():
            for k in range(self.K + 1):
                rk = rho[min(t + k, len(rho) - 1)]
                offset[leaf, k] = max(r_min, float(error_bound.predicate_margin(rk, g, self.rule)))

        def ok(leaf: int, k: int) -> bool:
            return offset[leaf, k] <= self.depths[leaf]

        certifiable = certify and all(certificate.possible(self.phi_s, ok, j) for j in range(self.H))

        def margin(leaf: int, j: int) -> float:
            k = j - P
            if k < 0:
                return 0.0   # the past: what the realised ζ_i did, not a depth it can still reach
            if not certifiable:
                return r_min
            return offset[leaf, k] if ok(leaf, k) else math.inf
        return margin, certifiable

    # -- step -------------------------------------------------------------------------------

    def make_step(self, t: int, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> Plan:
        """Plan at absolute step ``t`` from the own state ``s`` (d,), the KF means ``s_hat`` (n, d)
        and the consensus copy ``zeta_hat`` (n, d); return the :class:`Plan`."""
        h, n, d = self.highs, self.sc.n, self.sc.dim
        if self.SH is None:   # others = "zero": the own columns and the map's constants
            self._set_own_initial(np.asarray(s, float), np.asarray(s_hat, float), np.asarray(zeta_hat, float))
        else:
            init_cols, init_vals = [self.SH[self.i, 0]], [np.asarray(s, float)]
            for l in range(n):
                if l != self.i:
                    init_cols.append(self.SH[l, 0])
                    init_vals.append(np.clip(s_hat[l], -self.bs[l, 0], self.bs[l, 0]))
            init_cols.append(self.Z[:, 0].reshape(-1))
            init_vals.append(np.clip(np.asarray(zeta_hat, float), -self.bz[0], self.bz[0]).reshape(-1))
            cols = np.concatenate([np.ravel(c) for c in init_cols]).astype(np.int32)
            vals = np.concatenate([np.ravel(v) for v in init_vals])
            h.changeColsBounds(len(cols), cols, vals, vals)

        P = self.H - 1
        past = self.history[-P:] if P else []
        pad = [(np.clip(np.asarray(s, float), -self.sc.bound, self.sc.bound), np.asarray(zeta_hat[self.i], float))] \
            * (P - len(past))      # before t = 0: any value in bounds; no enforced start reads it
        fixed = pad + past
        if P:
            ps = np.clip(np.array([f[0] for f in fixed]), -self.sc.bound, self.sc.bound).ravel()
            pz = np.clip(np.array([f[1] for f in fixed]), -self.bz[0], self.bz[0]).ravel()
            cols = np.concatenate([self.past_s.ravel(), self.past_z.ravel()]).astype(np.int32)
            vals = np.concatenate([ps, pz])
            h.changeColsBounds(len(cols), cols, vals, vals)
        from_now = range(P, P + self.H)
        with_past = range(max(0, P - t), P + self.H)   # starts at absolute times >= 0

        margin, certifiable = self._margins(t)
        t0 = time.perf_counter()
        attempts = [(margin, certifiable, with_past, None)]
        if certifiable:
            attempts.append((self._margins(t, certify=False)[0], False, with_past, "certificate not reachable"))
        attempts.append((attempts[-1][0], False, from_now, "past obligations dropped"))
        note = None
        for margin, certifiable, starts, note in attempts:
            self._sys.set_margin(h, margin)
            self._own.set_starts(h, starts)
            self._sys.set_starts(h, starts)
            result = self._solve()
            if result.has_solution:
                break
        solve_ms = (time.perf_counter() - t0) * 1e3
        self.history = (self.history + [(np.asarray(s, float), np.asarray(zeta_hat[self.i], float))])[-max(P, 1):]

        K = self.K
        if result.has_solution:
            x = result.x
            inputs = x[self._own_u]
            states = x[self._own_s]
            centroid = x[self._own_z]
            fallback = None if result.status == "optimal" else f"HiGHS {result.status}: incumbent used"
            status = result.status if note is None else f"{result.status} ({note})"
            self.previous = inputs
            objective = float(result.objective)
        else:
            if self.previous is not None:
                inputs = np.vstack([self.previous[1:], np.zeros((1, d))])
                fallback = f"HiGHS {result.status}: shifted previous plan"
            else:
                inputs = np.zeros((K, d))
                fallback = f"HiGHS {result.status}: safe default u = 0"
            self.previous = inputs
            states = self._rollout(np.asarray(s, float), inputs)
            centroid = np.full((K + 1, d), np.nan)
            objective = math.nan
            certifiable = False
            status = result.status
        robustness = float(self.me.formula.robustness(states, 0))
        confidence = self._confidence(t, centroid) if result.has_solution else 0.0
        return Plan(u=inputs[0].copy(), inputs=inputs, states=states, centroid=centroid,
                    status=status, fallback=fallback, certified=bool(certifiable and result.has_solution),
                    confidence=confidence, robustness=robustness, objective=objective, solve_ms=solve_ms)

    def _solve(self) -> encoding.SolveResult:
        """Solve, adding violated tangent cuts until the cost is within h²/4 per scalar."""
        while True:
            result = encoding.solve(self.highs)
            if self._cuts is None or not result.has_solution or not self._cuts.separate(self.highs, result.x):
                return result

    def _rollout(self, s: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        out = [s]
        for u in inputs:
            out.append(self.me.a * out[-1] + self.me.b * u)
        return np.array(out)

    def _confidence(self, t: int, centroid: np.ndarray) -> float:
        """Lower bound on P(η ⊨ φ_s at t) if ζ̂_i follows the plan (THEORY §4 caveat: only j = 0 is realised)."""
        leaves = self.phi_s.leaves()

        def p(leaf: int, k: int) -> float:
            depth = float(leaves[leaf].robustness(centroid, k)) if k < len(centroid) else -math.inf
            return error_bound.confidence_from_margin(depth, self.rho[min(t + k, len(self.rho) - 1)], self.rule)

        return float(certificate.lower_bound(self.phi_s, p, 0))
