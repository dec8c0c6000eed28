"""Output privacy: the Gaussian mechanism and its calibration (docs/theory.md §5, docs/design.md §3 step 2).

Each step agent i publishes ỹ_i[t] = c_i s_i[t] + v_i[t] with v_i[t] ~ N(0, σ_i² I) drawn fresh
every step. σ_i is calibrated from (ε_i, δ_i) and the output sensitivity Δ_i = |c_i| ν_i, where ν_i
bounds the ℓ2 distance of two adjacent state trajectories *over the whole run*; so σ_i does not
grow with the number of steps τ.

Two calibrations:

- ``"classic"`` (default), Le Ny & Pappas 2014: σ = κ(ε, δ) Δ with
  κ(ε, δ) = (K + sqrt(K² + 2ε)) / (2ε), K = Q⁻¹(δ), for ε > 0 and δ ∈ (0, ½). The seed paper
  prints sqrt((ι)2ε); that is a typo for sqrt(K² + 2ε) (docs/theory.md §5).
- ``"analytic"``, Balle & Wang 2018, Thm 8: the least σ with
  Φ(Δ/(2σ) − εσ/Δ) − e^ε Φ(−Δ/(2σ) − εσ/Δ) ≤ δ. The condition is exact ("if and only if"), so
  this σ is never larger than the classic one, whose condition is the first term alone.

Noise draws come from the ``"privacy_noise"`` stream of the run's seed tree (docs/design.md D2), or from a
generator the caller supplies (OS entropy for deployments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any
from numbers import Integral, Real
from statistics import NormalDist

import numpy as np

from dpmtl_core.seeding import generator

#: The calibrations :func:`gaussian_sigma` knows, with the range of δ each one accepts.
MECHANISMS = {"classic": "(0, 0.5)", "analytic": "(0, 1)"}

_SQRT2 = math.sqrt(2.0)


def _finite_positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def _delta(value: object, mechanism: str) -> float:
    upper = 0.5 if mechanism == "classic" else 1.0
    if isinstance(value, bool) or not isinstance(value, Real) or not 0 < value < upper:
        raise ValueError(
            f"delta must be in {MECHANISMS[mechanism]} for the {mechanism} mechanism, got {value!r}"
        )
    return float(value)


def _log_bw_delta(x: float, epsilon: float) -> float:
    """log δ_BW at x = σ/Δ, i.e. log[Φ(a) − e^ε Φ(b)] with a = 1/(2x) − εx, b = a − 1/x.

    When a < 0 both terms are Gaussian tails and nearly cancel. Writing Φ(−z) = ½ e^{−z²/2} erfcx(z/√2)
    and using b² − a² = 2ε exactly, the factors e^ε and e^{−b²/2} combine into e^{−a²/2}, so
    δ = ½ e^{−a²/2} [erfcx(−a/√2) − erfcx(−b/√2)]: no overflow, and the cancellation is confined
    to two O(1/|a|) numbers.
    """
    from scipy.special import erfcx, log_ndtr  # here: only the analytic mechanism needs them

    a = 1.0 / (2.0 * x) - epsilon * x
    b = a - 1.0 / x
    if a < 0:
        return float(-0.5 * a * a + np.log(0.5 * (erfcx(-a / _SQRT2) - erfcx(-b / _SQRT2))))
    log_first = log_ndtr(a)
    return float(log_first + np.log(-np.expm1(epsilon + log_ndtr(b) - log_first)))


def balle_wang_delta(sigma: float, epsilon: float, sensitivity: float) -> float:
    """The exact δ(ε) of the Gaussian mechanism N(0, σ²) with ℓ2 sensitivity Δ (Balle & Wang, Thm 8).

    δ = Φ(Δ/(2σ) − εσ/Δ) − e^ε Φ(−Δ/(2σ) − εσ/Δ): the mechanism is (ε, δ')-DP iff δ' ≥ δ.
    """
    sigma = _finite_positive("sigma", sigma)
    epsilon = _finite_positive("epsilon", epsilon)
    sensitivity = _finite_positive("sensitivity", sensitivity)
    return math.exp(_log_bw_delta(sigma / sensitivity, epsilon))


def _classic_kappa(epsilon: float, delta: float) -> float:
    """κ(ε, δ) = (K + sqrt(K² + 2ε)) / (2ε), K = Q⁻¹(δ) (Le Ny–Pappas)."""
    k = -NormalDist().inv_cdf(delta)   # Q⁻¹(δ) within 1e-15 relative (tested), and no scipy import
    return (k + math.sqrt(k * k + 2.0 * epsilon)) / (2.0 * epsilon)


def _analytic_kappa(epsilon: float, delta: float) -> float:
    """The least x = σ/Δ with δ_BW(x) ≤ δ, by brentq on log x (δ_BW decreases in x).

    Upper end of the bracket: twice the classic κ at min(δ, ¼), where δ_BW < min(δ, ¼) ≤ δ because
    the classic condition is sufficient. The lower end steps down from there.
    """
    from scipy.optimize import brentq  # here: only the analytic mechanism needs scipy.optimize

    log_delta = math.log(delta)

    def excess(log_x: float) -> float:
        return _log_bw_delta(math.exp(log_x), epsilon) - log_delta

    hi = math.log(2.0 * _classic_kappa(epsilon, min(delta, 0.25)))
    lo, step = hi - 1.0, 1.0
    while excess(lo) < 0:
        step *= 2.0
        lo -= step
    return math.exp(brentq(excess, lo, hi, xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=500))


def gaussian_sigma(epsilon: float, delta: float, sensitivity: float, mechanism: str = "classic") -> float:
    """Noise level σ that makes y + N(0, σ² I) (ε, δ)-DP for ℓ2 sensitivity Δ.

    ``mechanism="classic"``: σ = Δ (K + sqrt(K² + 2ε)) / (2ε), K = Q⁻¹(δ), δ ∈ (0, ½) (Le Ny–Pappas).
    ``mechanism="analytic"``: the least σ meeting the Balle–Wang condition, δ ∈ (0, 1), solved to
    better than 1e-12 relative.
    """
    if mechanism not in MECHANISMS:
        raise ValueError(f"mechanism must be one of {', '.join(map(repr, MECHANISMS))}, got {mechanism!r}")
    epsilon = _finite_positive("epsilon", epsilon)
    delta = _delta(delta, mechanism)
    sensitivity = _finite_positive("sensitivity", sensitivity)
    if mechanism == "classic":
        return sensitivity * _classic_kappa(epsilon, delta)
    return sensitivity * _analytic_kappa(epsilon, delta)


def output_sensitivity(c: float, nu: float) -> float:
    """Δ = |c| ν: ℓ2 sensitivity of y = c s when adjacent trajectories differ by at most ν (docs/theory.md §5).

    Adjacency is over the whole trajectory, so Δ (and σ) does not depend on the run length τ.
    """
    if isinstance(c, bool) or not isinstance(c, Real) or not math.isfinite(c) or c == 0:
        raise ValueError(f"c must be a finite non-zero number (an output with c = 0 reveals nothing), got {c!r}")
    nu = _finite_positive("nu", nu)
    return abs(float(c)) * nu


def agent_sigma(spec: object, mechanism: str = "classic") -> float:
    """σ of an agent's output noise from its ``epsilon``, ``delta``, ``c`` and ``nu`` (a scenario's
    agent entry): :func:`gaussian_sigma` at the sensitivity :func:`output_sensitivity`."""
    return gaussian_sigma(spec.epsilon, spec.delta, output_sensitivity(spec.c, spec.nu), mechanism)


@dataclass(frozen=True)
class GaussianNoise:
    """Noise source v ~ N(0, σ² I_dim), a fresh draw per call of :meth:`draw`."""

    sigma: float
    dim: int
    rng: np.random.Generator

    def __post_init__(self) -> None:
        _finite_positive("sigma", self.sigma)
        if isinstance(self.dim, bool) or not isinstance(self.dim, Integral) or self.dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {self.dim!r}")
        if not isinstance(self.rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(self.rng).__name__}")

    @classmethod
    def seeded(cls, sigma: float, dim: int, seed: int, agent: int) -> GaussianNoise:
        """The noise of ``agent`` from the ``"privacy_noise"`` stream of root ``seed`` (simulation only)."""
        return cls(sigma, dim, generator(seed, "privacy_noise", agent))

    def draw(self) -> np.ndarray:
        """One sample v ∈ R^dim, independent of every earlier draw."""
        return self.rng.normal(0.0, self.sigma, size=self.dim)


# -- the privacy report of a run ------------------------------------------------------------------

_MECHANISM_NAMES = {"classic": "Gaussian, classic calibration (Le Ny & Pappas 2014)",
                    "analytic": "Gaussian, analytic calibration (Balle & Wang 2018)"}


def report(scenario: Any) -> dict[str, Any]:
    """What a run of ``scenario`` guarantees about each agent's privacy, in plain JSON types: the
    ``privacy`` section of the run summary (README, "Privacy").

    Per agent: the mechanism, Δ = |c| ν, σ, (ε, δ), the adjacency relation in words, the
    consensus input and the noise source; ``run``: one line for the whole run; ``warnings``: one
    line for each way the guarantee is void or weak (``true-state`` consensus input, ``seeded``
    noise, δ ≥ 1/T).
    """
    T = scenario.steps
    agents, warnings = {}, []
    public = scenario.consensus_input == "public"
    for a in scenario.agents:
        sensitivity = output_sensitivity(a.c, a.nu)
        sigma = gaussian_sigma(a.epsilon, a.delta, sensitivity, scenario.mechanism)
        agents[str(a.id)] = {
            "mechanism": scenario.mechanism,
            "mechanism_name": _MECHANISM_NAMES[scenario.mechanism],
            "c": float(a.c), "nu": float(a.nu), "sensitivity": sensitivity, "sigma": sigma,
            "epsilon": float(a.epsilon), "delta": float(a.delta),
            "adjacency": (f"two state trajectories of agent {a.id} at l2 distance <= nu = {a.nu:g} "
                          f"over the whole run ({T} steps, all coordinates)"),
            "protects": ("everything agent {0} sends: its noisy outputs, and the zeta_{0} it gossips "
                         "(computed from noisy outputs only)" if public else
                         "its noisy outputs only: the zeta_{0} it gossips carries its true state").format(a.id),
            "consensus_input": scenario.consensus_input,
            "noise": scenario.noise,
            "holds": public,
        }
    if not public:
        warnings.append("consensus input 'true-state': each zeta_i on the wire is computed from the "
                        "agent's true state, so what an agent gossips is not covered by (epsilon, delta)")
    if scenario.noise == "seeded":
        warnings.append("noise 'seeded': anyone with the seed and the log can subtract the noise; "
                        "for simulation only (use privacy.noise = \"os-entropy\" to deploy)")
    weak = [a.id for a in scenario.agents if a.delta >= 1.0 / T]
    if weak:
        deltas = ", ".join(f"{a.delta:g}" for a in scenario.agents if a.id in weak)
        warnings.append(f"delta >= 1/T = {1.0 / T:.3g} for agent{'s' if len(weak) > 1 else ''} "
                        f"{', '.join(map(str, weak))} ({deltas}): such a delta allows the output to "
                        "reveal the whole trajectory with that probability")
    def span(values: list[float]) -> str:
        lo, hi = min(values), max(values)
        return f"{lo:.3g}" if lo == hi else f"{lo:.3g}..{hi:.3g}"

    rounds = int(getattr(scenario, "rounds", 1))
    gossip_words = ("" if rounds == 1 else
                    f", including the zeta values exchanged between the {rounds} gossip rounds of each step"
                    " (each a function of noisy outputs and of zeta values received)")
    eps = span([a.epsilon for a in scenario.agents])
    dels = span([a.delta for a in scenario.agents])
    run = (f"each agent's outputs are ({eps}, {dels})-DP "
           f"for its whole {T}-step trajectory ({scenario.mechanism} Gaussian mechanism); "
           + ("everything on the wire is post-processing of them" + gossip_words if public else
              "the gossiped zeta_i are not (true-state consensus input)")
           + (f"; {len(warnings)} warning{'s' if len(warnings) > 1 else ''}" if warnings else ""))
    return {"agents": agents, "run": run, "warnings": warnings}
