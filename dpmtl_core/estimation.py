"""State estimation and consensus on the centroid: the Kalman filter and GMCA (docs/theory.md §3, §6).

What is here, and why:

- :class:`KalmanFilter` — one agent's estimate of all n agents' states. The correct
  time-varying Kalman filter (docs/theory.md §6) for the diagonal model
  s_l[t] = a_l s_l[t−1] + b_l u_l[t−1] + w_l, ỹ_l[t] = c_l s_l[t] + v_l[t], v_l ~ N(0, σ_l²),
  with the unknown inputs of the other agents modelled as zero-mean process noise w_l of
  variance q_l (see :func:`unknown_input_noise`).
- :class:`ConsensusInput` — agent i's own contribution z_i[t] to the consensus, in the two modes
  of docs/design.md D3 (``"public"``, the default, and ``"true-state"``).
- :func:`consensus_update` and :func:`gossip_round` — the generalized-moment consensus update of
  one agent and of the whole network (docs/theory.md §3, Seed Eqs. Est1/Est2/EstAll).
- :class:`ConsensusCopy` — agent i's local copy ζ̂^i of all agents' ζ, which its controller
  propagates over the horizon.
- :class:`AgentEstimator` — the above put together for one agent of a scenario: what the agent
  core calls once per step (docs/design.md §3 step 6).

Shapes: everything separates by coordinate (docs/theory.md §1), so states, outputs and ζ are arrays of
shape (n, d) — n agents (rows, indexed 0 … n−1), d coordinates — and since the model and the noise
are isotropic, a variance is one number per agent, shape (n,), shared by all d coordinates.
Units: states and ζ in state units, outputs ỹ in output units (c · state), σ² in output units².

Deviations from the paper's printed text, with reasons:

1. Kalman filter (Seed Eqs. Est, KalmanGain, ErrorCo). The seed prints the filter of a *static*
   state observed through C = I (K = Σ(Σ + 𝒦)⁻¹, Σ ← (I − K)Σ, no time update of Σ). With
   c = 0.1 that filter converges to ŝ ≈ ỹ ≈ 0.1 s, a factor-10 error. Here: the standard filter
   with the output gain c and the time update Σ⁻ = a²Σ + q (docs/theory.md §6).
2. Unknown inputs. Agent i does not know u_l for l ≠ i; the seed uses them anyway. Here they are
   û_l = 0 with process noise q_l = b_l² u_max²/3 (a uniform prior on [−u_max, u_max]).
3. Rows that were not heard at t are only predicted. The seed's Alg. 1 (lines 6–7) can be read
   as reusing the last ỹ_l as a fresh measurement; that would count one noise sample many times.
4. One-step-ahead output prediction (Seed Eq. Ypredit) is C(Aŝ + Bu), not
   C(ŝ + u) + (CBA/2)(u[t] − u[t−1]) (docs/theory.md §6); fed back, it gives zero innovation.
5. Consensus input (docs/design.md D3). The seed drives ζ with each agent's true state. By default here
   z_i is agent i's *public* estimate of its own state, computed from its own noisy outputs only,
   so that everything an agent sends is post-processing of its DP outputs.
6. The vector form of the consensus (Seed Eq. EstVector) writes V where the realised gossip
   matrix W(t) acts; V holds only in conditional mean (docs/theory.md §3). :func:`gossip_round` applies
   the real pairwise average; :class:`ConsensusCopy` uses V only for the rows it cannot observe.
7. Initial copy ζ̂^i[0] (Seed §V, text before Alg. 1): the seed sets the other agents' rows to 0.
   Here they start at agent i's own centroid estimate (the mean of its Kalman estimates at t = 0),
   so the copy's mean starts at the estimated centroid instead of being pulled towards 0
   (docs/theory.md §9).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dpmtl_core import privacy
from dpmtl_core.checks import finite_vector

FloatArray = NDArray[np.float64]

#: Modes of the consensus input z_i (docs/design.md D3).
ConsensusMode = Literal["public", "true-state"]
CONSENSUS_MODES: tuple[str, ...] = ("public", "true-state")


#: :class:`ConsensusCopy` multiplies by a sparse V above this many agents, when at most this
#: fraction of V's entries is nonzero.
_SPARSE_FROM, _SPARSE_DENSITY = 128, 0.25


# --------------------------------------------------------------------------------------------
# validation helpers


def _rows(name: str, value: ArrayLike, n: int, d: int | None = None, finite: bool = True) -> FloatArray:
    """``value`` as a float array of shape (n, d)."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[0] != n or (d is not None and arr.shape[1] != d):
        want = f"({n}, {d})" if d is not None else f"({n}, d)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr.copy()


# --------------------------------------------------------------------------------------------
# Kalman filter (docs/theory.md §6)


def unknown_input_noise(b: ArrayLike, u_max: float) -> FloatArray:
    """Process-noise variance q_l = b_l² u_max²/3 per coordinate for an agent whose input is unknown.

    The input u_l ∈ [−u_max, u_max] is modelled as uniform, whose variance is u_max²/3
    (docs/theory.md §6; 0.013333 for b = 0.1, u_max = 2). Units: state².
    """
    if not np.isfinite(u_max) or u_max < 0:
        raise ValueError(f"u_max must be a finite number >= 0, got {u_max}")
    b_arr = np.asarray(b, dtype=float)
    return b_arr**2 * float(u_max) ** 2 / 3.0


def kalman_gain(prior_var: ArrayLike, c: ArrayLike, sigma2: ArrayLike) -> FloatArray:
    """Kalman gain K = Σ⁻c/(c²Σ⁻ + σ²) per agent (output units → state units)."""
    p = np.asarray(prior_var, dtype=float)
    c_arr = np.asarray(c, dtype=float)
    return p * c_arr / (c_arr**2 * p + np.asarray(sigma2, dtype=float))


class KalmanFilter:
    """One agent's Kalman filter over all n agents' states (docs/theory.md §6), per coordinate.

    State: ``mean`` ŝ, shape (n, d), and ``var`` Σ, shape (n,) (the error variance per
    coordinate; the same for every coordinate). The prior (``prior_mean``, ``prior_var``)
    describes s[0] before any output is heard; docs/theory.md §6 uses mean 0 and Σ0 = 10⁴ when |s| ≤ 100.

    One step t: :meth:`predict` with the inputs of t − 1 (skipped at t = 0), then :meth:`update`
    with the outputs heard at t.

    Parameters, all shape (n,) (scalars broadcast): ``a``, ``b``, ``c`` the diagonal model;
    ``sigma2`` > 0 the output-noise variances σ_l²; ``q`` ≥ 0 the process-noise variances:
    :func:`unknown_input_noise` for rows whose inputs are unknown, 0 for a row whose input is
    known.
    """

    def __init__(
        self,
        a: ArrayLike,
        b: ArrayLike,
        c: ArrayLike,
        sigma2: ArrayLike,
        q: ArrayLike,
        prior_mean: ArrayLike,
        prior_var: ArrayLike,
    ) -> None:
        mean = np.asarray(prior_mean, dtype=float)
        if mean.ndim != 2:
            raise ValueError(f"prior_mean must have shape (n, d), got {mean.shape}")
        n, d = mean.shape
        self._a = finite_vector("a", a, n, broadcast=True)
        self._b = finite_vector("b", b, n, broadcast=True)
        self._c = finite_vector("c", c, n, broadcast=True)
        self._sigma2 = finite_vector("sigma2", sigma2, n, broadcast=True)
        if np.any(self._sigma2 <= 0):
            raise ValueError(f"sigma2 must be > 0 (DP output noise), got {self._sigma2}")
        self._q = finite_vector("q", q, n, broadcast=True)
        if np.any(self._q < 0):
            raise ValueError(f"q must be >= 0, got {self._q}")
        self._mean = _rows("prior_mean", mean, n, d)
        self._var = finite_vector("prior_var", prior_var, n, broadcast=True)
        if np.any(self._var < 0):
            raise ValueError(f"prior_var must be >= 0, got {self._var}")

    @property
    def n(self) -> int:
        """Number of agents (rows)."""
        return self._mean.shape[0]

    @property
    def d(self) -> int:
        """Number of coordinates."""
        return self._mean.shape[1]

    @property
    def mean(self) -> FloatArray:
        """ŝ, shape (n, d) (a copy)."""
        return self._mean.copy()

    @property
    def var(self) -> FloatArray:
        """Σ per coordinate, shape (n,) (a copy)."""
        return self._var.copy()

    def copy(self) -> "KalmanFilter":
        """An independent copy (the model's parameters, which no method changes, are shared)."""
        twin = object.__new__(KalmanFilter)
        twin.__dict__.update(self.__dict__)
        twin._mean, twin._var = self._mean.copy(), self._var.copy()
        return twin

    def _inputs(self, u_known: ArrayLike | None) -> FloatArray:
        if u_known is None:
            return np.zeros_like(self._mean)
        return _rows("u_known", u_known, self.n, self.d)

    def predict(self, u_known: ArrayLike | None = None) -> None:
        """Time update with the inputs of the previous step: s⁻ = aŝ + bû, Σ⁻ = a²Σ + q.

        ``u_known``: shape (n, d), û_l (the known inputs; 0 in the rows of agents whose inputs
        are unknown); None means all zero.
        """
        if u_known is None:
            self._mean = self._a[:, None] * self._mean + 0.0
        else:
            self._mean = self._a[:, None] * self._mean + self._b[:, None] * _rows("u_known", u_known, self.n, self.d)
        self._var = self._a**2 * self._var + self._q

    def update(self, y: ArrayLike, heard: ArrayLike) -> None:
        """Measurement update of the rows heard at this step.

        ``y``: shape (n, d), the noisy outputs ỹ_l[t] (output units); rows not heard are ignored
        and may hold anything, NaN included. ``heard``: shape (n,), bool, True where a fresh
        ỹ_l[t] was received at this step. For heard rows K = Σ⁻c/(c²Σ⁻ + σ²),
        ŝ = s⁻ + K(ỹ − cs⁻) and Σ = (1 − Kc)Σ⁻, computed as σ²Σ⁻/(c²Σ⁻ + σ²), which is the same
        number without the cancellation in 1 − Kc when Σ⁻ ≫ σ²/c². Rows not heard keep s⁻, Σ⁻.
        """
        mask = np.asarray(heard)
        if mask.shape != (self.n,) or mask.dtype != bool:
            raise ValueError(f"heard must be a bool array of shape ({self.n},), got {mask.dtype} {mask.shape}")
        y_arr = _rows("y", y, self.n, self.d, finite=False)
        if not np.all(np.isfinite(y_arr[mask])):
            raise ValueError("y must be finite in the rows marked heard")
        gain = kalman_gain(self._var, self._c, self._sigma2)
        innovation = np.where(mask[:, None], y_arr - self._c[:, None] * self._mean, 0.0)
        post_var = self._sigma2 * self._var / (self._c**2 * self._var + self._sigma2)
        self._mean = np.where(mask[:, None], self._mean + gain[:, None] * innovation, self._mean)
        self._var = np.where(mask, post_var, self._var)

    def set_exact(self, row: int, state: ArrayLike) -> None:
        """Row ``row`` is known exactly (the agent's own state): ŝ_row = s, Σ_row = 0."""
        if not 0 <= row < self.n:
            raise ValueError(f"row must be in 0..{self.n - 1}, got {row}")
        self._mean[row] = finite_vector("state", state, self.d)
        self._var[row] = 0.0

    def predicted_output(self, u: ArrayLike | None = None) -> FloatArray:
        """One-step-ahead output prediction ŷ[t+1|t] = c(aŝ[t] + bu[t]), shape (n, d).

        ``u``: shape (n, d), the inputs assumed for step t (None: zero). Fed back to
        :meth:`update` after :meth:`predict` with the same ``u``, the innovation is exactly zero
        (docs/theory.md §6), which is why the MILP can use ŝ[k+1] = aŝ[k] + bu[k].
        """
        u_arr = self._inputs(u)
        return self._c[:, None] * (self._a[:, None] * self._mean + self._b[:, None] * u_arr)


# --------------------------------------------------------------------------------------------
# the consensus input z_i (docs/design.md D3)


class ConsensusInput:
    """Agent i's own contribution z_i[t] to the consensus, in one of two modes (docs/design.md D3).

    ``"public"`` (default): z_i[t] is agent i's Kalman estimate of its own state computed from
    its own noisy outputs ỹ_i[0..t] alone, with the public model: û_i = 0 and process noise
    ``q`` (normally :func:`unknown_input_noise`). It uses nothing private, so any neighbour that
    hears ỹ_i can compute the same numbers, bit for bit; ζ_i, which is built from z_i and received
    ζ's, is post-processing of DP outputs and the (ε, δ) guarantee covers the whole protocol.

    ``"true-state"``: z_i[t] = s_i[t], the paper's idealisation (Seed §IV). It makes
    mean(ζ[t]) = η[t] exactly, but ζ_i[t] − ζ_i[t−1] then reveals the true increment
    s_i[t] − s_i[t−1] to a partner, so colluding neighbours can reconstruct agent i's trajectory
    from its ζ messages: no DP guarantee covers it.

    The public filter runs in both modes (it is the agent's recorded "own estimate").
    Parameters are agent i's scalars: ``a``, ``b``, ``c``, ``sigma2`` (σ_i², output units²),
    ``q`` (state units²), ``prior_mean`` shape (d,), ``prior_var`` (per coordinate).
    A ``prior_mean`` of shape (m, d) runs m independent copies at once (the privacy audit's
    trials, :mod:`dpmtl_core.audit`): then every ``y``, ``true_state`` and result is (m, d), and
    each row is the number one copy computes, bit for bit.
    """

    def __init__(
        self,
        mode: ConsensusMode,
        a: float,
        b: float,
        c: float,
        sigma2: float,
        q: float,
        prior_mean: ArrayLike,
        prior_var: float,
    ) -> None:
        if mode not in CONSENSUS_MODES:
            raise ValueError(f"mode must be one of {', '.join(CONSENSUS_MODES)}, got {mode!r}")
        self._mode: str = mode
        prior = np.asarray(prior_mean, dtype=float)
        if prior.ndim not in (1, 2):
            raise ValueError(f"prior_mean must have shape (d,) or (m, d), got {prior.shape}")
        self._batch = prior.ndim == 2
        self._filter = KalmanFilter(a, b, c, sigma2, q, prior if self._batch else prior[None, :], prior_var)
        self._steps = 0

    @property
    def mode(self) -> str:
        """``"public"`` or ``"true-state"``."""
        return self._mode

    @property
    def public_estimate(self) -> FloatArray:
        """Agent i's public estimate of its own state, shape (d,) (or (m, d))."""
        return self._filter.mean if self._batch else self._filter.mean[0]

    @property
    def public_var(self) -> float:
        """The public filter's error variance per coordinate (valid under the random-input model)."""
        return float(self._filter.var[0])

    def step(self, y: ArrayLike, true_state: ArrayLike | None = None) -> FloatArray:
        """Feed ỹ_i[t] (shape (d,)) for the next t = 0, 1, …; return z_i[t], shape (d,).

        At t = 0 the prior is updated with ỹ_i[0]; afterwards each step predicts with û_i = 0 and
        then updates. ``true_state`` s_i[t] is required in ``"true-state"`` mode and ignored in
        ``"public"`` mode.
        """
        m, d = self._filter.n, self._filter.d
        y_rows = _rows("y", y, m, d) if self._batch else finite_vector("y", y, d)[None, :]
        if self._steps > 0:
            self._filter.predict(None)
        self._filter.update(y_rows, np.ones(m, dtype=bool))
        self._steps += 1
        if self._mode == "public":
            return self.public_estimate
        if true_state is None:
            raise ValueError("true_state is required in consensus mode 'true-state'")
        if self._batch:
            return _rows("true_state", np.broadcast_to(true_state, (m, d)), m, d)
        return finite_vector("true_state", true_state, d)


# --------------------------------------------------------------------------------------------
# the consensus update (docs/theory.md §3)


def consensus_update(
    zeta_prev: ArrayLike,
    partner_zeta_prev: ArrayLike | None,
    z_now: ArrayLike,
    z_prev: ArrayLike,
) -> FloatArray:
    """What one agent k computes at tick t (Seed Eqs. Est1/Est2/EstAll), shape (d,).

    ζ_k[t] = ½(ζ_k[t−1] + ζ_l[t−1]) + z_k[t] − z_k[t−1] if k exchanged with l at t
    (``partner_zeta_prev`` = ζ_l[t−1]), else ζ_k[t] = ζ_k[t−1] + z_k[t] − z_k[t−1]
    (``partner_zeta_prev`` None). Start with ζ_k[0] = z_k[0]. Both sides of an exchange compute
    the same average bit for bit (floating-point addition commutes). Arguments of shape (m, d)
    (broadcast against each other) update m copies at once, each row as one copy would.
    """
    prev = np.asarray(zeta_prev, dtype=float)
    if prev.ndim not in (1, 2):
        raise ValueError(f"zeta_prev must have shape (d,) or (m, d), got {prev.shape}")

    def check(name: str, value: ArrayLike) -> FloatArray:
        arr = np.asarray(value, dtype=float)
        if arr.shape[-1:] != prev.shape[-1:] or arr.ndim > 2:
            raise ValueError(f"{name} must have shape {prev.shape}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite, got {arr}")
        return arr

    base = check("zeta_prev", prev)
    if partner_zeta_prev is not None:
        base = 0.5 * (base + check("partner_zeta_prev", partner_zeta_prev))
    return base + (check("z_now", z_now) - check("z_prev", z_prev))


def gossip_round(
    zeta: ArrayLike,
    z_now: ArrayLike,
    z_prev: ArrayLike,
    pair: tuple[int, int] | None,
) -> FloatArray:
    """One tick of the whole network: ζ[t] = W(t)ζ[t−1] + z[t] − z[t−1], shape (n, d).

    ``zeta`` ζ[t−1], ``z_now`` z[t], ``z_prev`` z[t−1], all (n, d); ``pair`` (i, l) the agents
    that exchanged at t (W(t) = W_il), or None if no exchange completed. Row by row this equals
    :func:`consensus_update`, bit for bit.
    """
    prev = np.asarray(zeta, dtype=float)
    if prev.ndim != 2:
        raise ValueError(f"zeta must have shape (n, d), got {prev.shape}")
    n, d = prev.shape
    base = _rows("zeta", prev, n, d)
    if pair is not None:
        i, l = pair
        if not (0 <= i < n and 0 <= l < n and i != l):
            raise ValueError(f"pair must be two distinct agents in 0..{n - 1}, got {pair}")
        avg = 0.5 * (base[i] + base[l])
        base[i] = avg
        base[l] = avg
    return base + (_rows("z_now", z_now, n, d) - _rows("z_prev", z_prev, n, d))


class ConsensusCopy:
    """Agent i's local copy ζ̂^i of all agents' ζ, shape (n, d) (docs/theory.md §3, §8; docs/design.md §3 step 6).

    Row i is exact (ζ_i[t], which agent i computes). A partner's row is overwritten on contact
    with the partner's post-exchange value, ½(ζ_i[t−1] + ζ_l[t−1]) + ŝ^i_l[t] − ŝ^i_l[t−1]: the
    pairwise average plus l's increment as agent i estimates it. In ``"public"`` mode, if agent i
    runs l's row of its filter with l's public model and hears ỹ_l every step, ŝ^i_l equals z_l
    and the row is exactly ζ_l[t]. All other rows follow the mean dynamics
    ζ̂[t] = Vζ̂[t−1] + ŝ[t] − ŝ[t−1].

    Start: row i = z_i[0]; every other row = agent i's centroid estimate mean_l ŝ^i_l[0]
    (deviation 7 of the module docstring: the seed starts them at 0).

    ``agent``: i, a row index 0 … n−1. ``V``: the n×n expected gossip matrix E[W]. ``own_z0``:
    z_i[0], shape (d,). ``s_hat0``: agent i's Kalman means at t = 0, shape (n, d).
    """

    def __init__(self, agent: int, V: ArrayLike, own_z0: ArrayLike, s_hat0: ArrayLike) -> None:
        s0 = np.asarray(s_hat0, dtype=float)
        if s0.ndim != 2:
            raise ValueError(f"s_hat0 must have shape (n, d), got {s0.shape}")
        n, d = s0.shape
        if not 0 <= agent < n:
            raise ValueError(f"agent must be in 0..{n - 1}, got {agent}")
        v = np.asarray(V, dtype=float)
        if v.shape != (n, n) or not np.all(np.isfinite(v)):
            raise ValueError(f"V must be a finite {n}x{n} matrix, got shape {v.shape}")
        if not np.allclose(v.sum(axis=1), 1.0, rtol=0.0, atol=1e-9):
            raise ValueError(f"V must be row-stochastic (rows sum to 1), got row sums {v.sum(axis=1)}")
        self._agent = agent
        self._V = v if not v.flags.writeable else v.copy()   # a read-only V (the run's) is shared, not copied
        # V ζ̂ is the one O(n²) product of an agent's step: for a large swarm whose V is sparse (one
        # gossip round: neighbours only), it is taken over the nonzeros (the same sum but for the
        # order of its terms, so below that size the numbers stay those of the dense product)
        sparse = n > _SPARSE_FROM and np.count_nonzero(v) <= _SPARSE_DENSITY * n * n
        if sparse:
            import scipy.sparse as sp   # here: an agent of a small swarm never imports scipy

            self._product = sp.csr_array(self._V).__matmul__
        else:
            self._product = self._V.__matmul__
        self._s_hat = _rows("s_hat0", s0, n, d)
        self._zeta = np.broadcast_to(self._s_hat.mean(axis=0), (n, d)).copy()
        self._zeta[agent] = finite_vector("own_z0", own_z0, d)

    @property
    def agent(self) -> int:
        """Row index of the owning agent."""
        return self._agent

    @property
    def zeta(self) -> FloatArray:
        """ζ̂^i[t], shape (n, d) (a copy)."""
        return self._zeta.copy()

    @property
    def V(self) -> FloatArray:
        """The expected gossip matrix used for the unobserved rows, n×n (a copy)."""
        return self._V.copy()

    def advance(
        self,
        own_zeta: ArrayLike,
        s_hat: ArrayLike,
        partner: int | None = None,
        partner_zeta_prev: ArrayLike | None = None,
    ) -> None:
        """Move the copy from t − 1 to t.

        ``own_zeta``: ζ_i[t], shape (d,), from :func:`consensus_update`. ``s_hat``: agent i's
        Kalman means ŝ^i[t], shape (n, d). ``partner``/``partner_zeta_prev``: if agent i
        exchanged with l at t, l's row index and ζ_l[t−1] as received; both None otherwise.
        """
        n, d = self._zeta.shape
        s_now = _rows("s_hat", s_hat, n, d)
        increment = s_now - self._s_hat
        new = self._product(self._zeta) + increment
        if (partner is None) != (partner_zeta_prev is None):
            raise ValueError("partner and partner_zeta_prev must be given together")
        if partner is not None:
            if not 0 <= partner < n or partner == self._agent:
                raise ValueError(f"partner must be an agent in 0..{n - 1} other than {self._agent}, got {partner}")
            avg = 0.5 * (self._zeta[self._agent] + finite_vector("partner_zeta_prev", partner_zeta_prev, d))
            new[partner] = avg + increment[partner]
        new[self._agent] = finite_vector("own_zeta", own_zeta, d)
        self._zeta = new
        self._s_hat = s_now

    def advance_rounds(self, own_zeta: ArrayLike, s_hat: ArrayLike, contacts: Mapping[int, ArrayLike],
                       increment_first: bool) -> None:
        """Move the copy from t − 1 to t after a step of several gossip rounds (docs/theory.md §12).

        The rows follow the step's mean dynamics with this copy's V (the step's mean matrix):
        ζ̂[t] = Vζ̂[t−1] + Δŝ (paper order) or V(ζ̂[t−1] + Δŝ) (increment first). ``contacts``:
        row → the value agent i and that agent shared right after their last exchange of the step
        (plus the row's increment in paper order); ``own_zeta``: ζ_i[t], exact.
        """
        n, d = self._zeta.shape
        s_now = _rows("s_hat", s_hat, n, d)
        increment = s_now - self._s_hat
        new = self._product(self._zeta + increment) if increment_first else self._product(self._zeta) + increment
        for row, value in contacts.items():
            if not 0 <= row < n or row == self._agent:
                raise ValueError(f"contact rows must be agents in 0..{n - 1} other than {self._agent}, got {row}")
            shared = finite_vector("contacts value", value, d)
            new[row] = shared if increment_first else shared + increment[row]
        new[self._agent] = finite_vector("own_zeta", own_zeta, d)
        self._zeta = new
        self._s_hat = s_now

    def set_row(self, row: int, value: ArrayLike) -> None:
        """Row ``row`` is known to be ``value`` now (a free-running exchange, decided between
        steps: the own row, and the partner's post-exchange ζ)."""
        n, d = self._zeta.shape
        if not 0 <= row < n:
            raise ValueError(f"row must be in 0..{n - 1}, got {row}")
        self._zeta[row] = finite_vector("value", value, d)


# --------------------------------------------------------------------------------------------
# one agent's estimator, put together


@dataclass(frozen=True, eq=False)
class PublicModel:
    """Every agent's public model, per coordinate, shapes (n,): what any agent can compute.

    ``a``, ``b``, ``c`` the dynamics and output gains; ``u_max`` the input bounds; ``sigma2``
    σ_l² from agent l's (ε, δ, ν) and the scenario's mechanism (output units²); ``q`` the
    unknown-input noise b_l² u_max,l²/3 (state units²).
    """

    a: FloatArray
    b: FloatArray
    c: FloatArray
    u_max: FloatArray
    sigma2: FloatArray
    q: FloatArray

    @classmethod
    def from_scenario(cls, scenario: Any) -> PublicModel:
        """Read ``mechanism`` and ``agents[k].{a, b, c, u_max, nu, epsilon, delta}``; once per
        scenario object and process (every agent of a simulator asks), read-only."""
        hit = _PUBLIC.get(id(scenario))
        if hit is not None and hit[0] is scenario:
            return hit[1]
        specs = scenario.agents
        sigma = np.array([privacy.agent_sigma(sp, scenario.mechanism) for sp in specs])
        model = cls(
            a=np.array([sp.a for sp in specs], dtype=float),
            b=np.array([sp.b for sp in specs], dtype=float),
            c=np.array([sp.c for sp in specs], dtype=float),
            u_max=np.array([sp.u_max for sp in specs], dtype=float),
            sigma2=sigma**2,
            q=np.array([float(unknown_input_noise(sp.b, sp.u_max)) for sp in specs]),
        )
        for v in vars(model).values():
            v.setflags(write=False)
        if len(_PUBLIC) >= 8:
            _PUBLIC.pop(next(iter(_PUBLIC)))
        _PUBLIC[id(scenario)] = (scenario, model)   # the entry holds the scenario, so the id stays its
        return model


#: :meth:`PublicModel.from_scenario`'s models of the last few scenarios, by the scenario's id.
_PUBLIC: dict[int, tuple[Any, PublicModel]] = {}


@dataclass(frozen=True, eq=False)
class EstimateStep:
    """What agent i knows after the estimation of step t (arrays are fresh copies).

    ``z``: z_i[t], its consensus input, (d,); ``zeta``: ζ_i[t], (d,); ``s_hat``: its Kalman means
    of all agents, (n, d), own row exact; ``var``: their variances per coordinate, (n,);
    ``zeta_hat``: its copy ζ̂^i[t], (n, d), row i = ζ_i[t].
    """

    t: int
    z: FloatArray
    zeta: FloatArray
    s_hat: FloatArray
    var: FloatArray
    zeta_hat: FloatArray


def own_filters(scenario: Any, agent: int) -> tuple[KalmanFilter, ConsensusInput]:
    """Agent ``agent``'s (id 1 … n) Kalman filter of all n agents, at the public prior (mean 0,
    Σ0 = ``prior_variance``; unknown inputs as noise, its own input known), and its consensus
    input z_i at the same prior: where an estimator starts (at step 0, or at a rejoin)."""
    n, d = int(scenario.n), int(scenario.dim)
    model = PublicModel.from_scenario(scenario)
    i = agent - 1
    q = model.q.copy()
    q[i] = 0.0  # agent i knows its own input
    prior_var = float(scenario.prior_variance)
    kalman = KalmanFilter(model.a, model.b, model.c, model.sigma2, q, np.zeros((n, d)), prior_var)
    own = ConsensusInput(scenario.consensus_input, model.a[i], model.b[i], model.c[i], model.sigma2[i],
                         model.q[i], np.zeros(d), prior_var)
    return kalman, own


class AgentEstimator:
    """Agent ``agent``'s (id 1 … n) Kalman filter, consensus input, ζ_i and copy ζ̂^i, step by step.

    Built from a scenario (read: ``n``, ``dim``, ``consensus_input``, ``prior_variance`` and what
    :meth:`PublicModel.from_scenario` reads) and V = E[W]. Every agent's σ is computed from its
    public (ε, δ, ν) as the agent itself does. The filter starts at 0 with
    Σ0 = ``prior_variance``; the other agents' inputs are unknown (q = b²u_max²/3), agent i's own
    row is exact, and its own applied input (:meth:`applied`) drives that row's prediction.
    Each step: :meth:`make_step`, then :meth:`applied` with the input actually applied.
    """

    def __init__(self, scenario: Any, agent: int, V: ArrayLike) -> None:
        n, d = int(scenario.n), int(scenario.dim)
        if not 1 <= agent <= n:
            raise ValueError(f"agent must be an id in 1..{n}, got {agent}")
        self._row, self._n, self._d = agent - 1, n, d
        self._filter, self._input = own_filters(scenario, agent)
        self._V = np.asarray(V, dtype=float)
        self._t = -1
        self._u = np.zeros(d)
        self._z = np.zeros(d)
        self._zeta = np.zeros(d)
        self._copy: ConsensusCopy | None = None

    def zeta_tuple(self) -> tuple[float, ...]:
        """ζ_i of the last finished step (ζ_i[t−1] while step t is running), for the wire."""
        if self._t < 0:
            raise RuntimeError("no step has been estimated yet")
        return tuple(float(x) for x in self._zeta)

    def applied(self, u: ArrayLike) -> None:
        """The input u_i[t] agent i applied at the step just estimated (drives its own prediction)."""
        self._u = finite_vector("u", u, self._d)

    def begin_rounds(self, t: int, s: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Step t of a run with gossip rounds (docs/theory.md §12), first half: the consensus input
        z_i[t] from the agent's own output ``y`` (and ``s`` in ``"true-state"`` mode), before
        any exchange. Returns (z_i[t], Δz_i[t]); Δz_i[0] = 0, and ζ_i[t−1] is :meth:`zeta_tuple`.
        Then :meth:`end_rounds`."""
        if t != self._t + 1:
            raise ValueError(f"t must be {self._t + 1} (steps are estimated in order), got {t}")
        z = self._input.step(y, true_state=s)
        self._z_next = z
        return z.copy(), (z - self._z if t > 0 else np.zeros(self._d))

    def end_rounds(self, t: int, s: ArrayLike, heard: Mapping[int, ArrayLike], zeta: ArrayLike,
                   contacts: Mapping[int, ArrayLike], increment_first: bool) -> EstimateStep:
        """Second half of :meth:`begin_rounds`: the Kalman update with the outputs ``heard`` at t,
        ζ_i[t] = ``zeta`` (the rounds' result), and the copy moved by
        :meth:`ConsensusCopy.advance_rounds` (``contacts``: agent id → the shared value of the
        agent's last exchange with it)."""
        s_hat = self._kalman(t, s, heard)
        z, zeta = self._z_next, finite_vector("zeta", zeta, self._d)
        if self._copy is None:
            self._copy = ConsensusCopy(self._row, self._V, z, s_hat)
        else:
            self._copy.advance_rounds(zeta, s_hat, {j - 1: v for j, v in contacts.items()}, increment_first)
        self._t, self._z, self._zeta = t, z, zeta
        return EstimateStep(t, z.copy(), zeta.copy(), s_hat, self._filter.var, self._copy.zeta)

    def _kalman(self, t: int, s: ArrayLike, heard: Mapping[int, ArrayLike]) -> FloatArray:
        """The filter's step t: predict (t > 0, with the own applied input), update with the
        outputs ``heard``, the own row exact; its means ŝ^i[t]."""
        mask, y_rows = self._heard_rows(heard)
        if t > 0:
            u_known = np.zeros((self._n, self._d))
            u_known[self._row] = self._u
            self._filter.predict(u_known)
        self._filter.update(y_rows, mask)
        self._filter.set_exact(self._row, s)
        return self._filter.mean

    def _heard_rows(self, heard: Mapping[int, ArrayLike]) -> tuple[np.ndarray, FloatArray]:
        y_rows = np.full((self._n, self._d), np.nan)
        mask = np.zeros(self._n, dtype=bool)
        for j, y_j in heard.items():
            if not 1 <= j <= self._n or j - 1 == self._row:
                raise ValueError(f"heard must map other agents' ids in 1..{self._n} to outputs, got id {j}")
            y_rows[j - 1] = finite_vector(f"heard[{j}]", y_j, self._d)
            mask[j - 1] = True
        return mask, y_rows

    def make_step(
        self,
        t: int,
        s: ArrayLike,
        y: ArrayLike,
        heard: Mapping[int, ArrayLike],
        partner: int | None,
        partner_zeta: ArrayLike | None,
    ) -> EstimateStep:
        """Estimate step t (t = 0, 1, … in order).

        ``s``: s_i[t], the agent's true state (own filter row; z_i in ``"true-state"`` mode only);
        ``y``: its own ỹ_i[t]; ``heard``: {id: ỹ_j[t]} for the agents heard at t (its live
        neighbours); ``partner``, ``partner_zeta``: the id it exchanged with at t and that agent's
        ζ[t−1], or None, None.
        """
        if t != self._t + 1:
            raise ValueError(f"t must be {self._t + 1} (steps are estimated in order), got {t}")
        if (partner is None) != (partner_zeta is None):
            raise ValueError("partner and partner_zeta must be given together")
        if t == 0 and partner is not None:
            raise ValueError("there is no exchange at t = 0")
        s_hat = self._kalman(t, s, heard)
        z = self._input.step(y, true_state=s)
        if self._copy is None:
            zeta = z
            self._copy = ConsensusCopy(self._row, self._V, z, s_hat)
        else:
            zeta = consensus_update(self._zeta, partner_zeta, z, self._z)
            self._copy.advance(zeta, s_hat, None if partner is None else partner - 1, partner_zeta)
        self._t, self._z, self._zeta = t, z, zeta
        return EstimateStep(t, z.copy(), zeta.copy(), s_hat, self._filter.var, self._copy.zeta)
