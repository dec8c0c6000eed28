"""The run's setup (docs/design.md §3, D8): what every agent needs besides the public scenario.

:class:`Setup` holds the gossip design P, V, λ2 (and, with matching rounds, the matching design),
the seeded gossip schedule and the error bound ρ. It is computed once per run by the launcher
(:meth:`Setup.of`) and handed to the agents as plain data (:meth:`Setup.to_wire`,
:meth:`Setup.from_wire`), so that every host uses the same V and ρ bit for bit, whatever its SDP
solver and BLAS, and no agent pays for cvxpy or the SDP at start. ``from_wire`` trusts nothing:
shapes, finiteness, P row-stochastic on the graph, V = E[W] of P (docs/theory.md §2) and λ2(V) are
checked, and a bad setup is a :class:`SetupError` naming the field. Both agent cores (the
lock-step :mod:`dpmtl_core.agent_core` and the free-running :mod:`dpmtl_core.freerun`), the
simulators, the wire codec and the recorder take it from here.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from dpmtl_core import error_bound, gossip
from dpmtl_core.scenario import Scenario

#: Schema version of :meth:`Setup.to_wire`.
SETUP_VERSION = 1
#: The fields of :meth:`Setup.to_wire`.
SETUP_FIELDS = ("v", "method", "solver", "solve_s", "P", "V", "lambda2", "rho")
#: How far a setup an agent computed may be from the served one (V and ρ, entrywise, relative to
#: max(1, |x|)) before the agent refuses to run.
AGREEMENT_TOL = 1e-12
_ROW_SUM_TOL = 1e-9     # Σ_j P_ij = 1 within this (as for a P given to the gossip module)
_V_TOL = 1e-12          # V = I − D/(2n) + (P + Pᵀ)/(2n) within this, entrywise
_LAMBDA2_TOL = 1e-9     # λ2 = the second largest eigenvalue of V within this (LAPACKs differ)
_MAX_TEXT = 64


class SetupError(ValueError):
    """A setup that cannot be used; ``field`` names the part of it, ``reason`` says why."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"setup: {field}: {reason}")
        self.field, self.reason = field, reason


@dataclass(frozen=True)
class Setup:
    """What every agent needs besides the public scenario: P, V, the schedule and ρ.

    :meth:`of` computes it from the scenario (the SDP of docs/design.md D6, then ρ). The simulator and
    the launcher compute it once per run; the launcher hands it to the agent processes as
    :meth:`to_wire` data, and an agent rebuilds it with :meth:`from_wire`. The schedule is not
    handed out: it comes from the seed alone, and every agent derives it.
    """

    design: gossip.GossipDesign
    schedule: gossip.GossipSchedule
    rho: np.ndarray          # (steps + 2H + 1, d): ρ_d[t] for every absolute step the plans reach
    matching: gossip.MatchingDesign | None = None   # graph.exchange = "matching": the rounds' design
    rounds: int = 1

    @classmethod
    def of(cls, scenario: Scenario) -> "Setup":
        """Compute the setup of ``scenario``: its gossip design, schedule and ρ (with matching
        rounds, also the matching design, whose λ2 then enters ρ)."""
        labels = [a.id for a in scenario.agents]
        make = gossip.optimal_gossip if scenario.gossip == "optimal" else gossip.uniform_gossip
        design = make(scenario.adjacency, labels=labels)
        matching = gossip.optimal_matching(scenario.adjacency, labels) if scenario.exchange == "matching" else None
        return cls._assemble(scenario, design, matching, None)

    @classmethod
    def _assemble(cls, scenario: Scenario, design: gossip.GossipDesign, matching: gossip.MatchingDesign | None,
                  rho: np.ndarray | None) -> "Setup":
        rounds = int(scenario.rounds)
        schedule = gossip.GossipSchedule.from_seed(scenario.seed, scenario.n, scenario.steps,
                                                   rounds if matching is None else 1)
        if rho is None:
            lam = design.lambda2 if matching is None else matching.lambda2
            rho = error_bound.scenario_rho(scenario, lam)
        return cls(design, schedule, rho, matching, rounds)

    @property
    def round_V(self) -> np.ndarray:
        """The mean matrix of one gossip round: V = E[W] (pairwise) or E[W_M] (matching)."""
        return self.design.V if self.matching is None else self.matching.W

    @functools.cached_property
    def step_V(self) -> np.ndarray:
        """The mean matrix of one control step, round_V^R (round_V itself when R = 1), read-only.
        Computed once per setup: every agent of an in-process run shares this one array."""
        if self.rounds == 1:
            return self.round_V
        V = np.linalg.matrix_power(self.round_V, self.rounds)
        V.setflags(write=False)
        return V

    @property
    def round_lambda2(self) -> float:
        """λ2 of :attr:`round_V`: the bound ρ contracts by its square root R times a step."""
        return self.design.lambda2 if self.matching is None else self.matching.lambda2

    def to_wire(self) -> dict[str, Any]:
        """The setup as plain data (a map of ints, floats, strings and nested lists) for msgpack.

        Fields: ``v`` (:data:`SETUP_VERSION`), ``method`` and ``solver`` of the design,
        ``solve_s`` (seconds the design took, informative only), ``P`` and ``V`` (n × n),
        ``lambda2`` and ``rho`` ((steps + 2H + 1) × d). A float64 survives msgpack bit for bit.
        """
        d = self.design
        out = {"v": SETUP_VERSION, "method": d.method, "solver": d.solver, "solve_s": float(d.solve_s),
               "P": d.P.tolist(), "V": d.V.tolist(), "lambda2": float(d.lambda2), "rho": self.rho.tolist()}
        if self.matching is not None:
            out["matching"] = {"classes": [[list(p) for p in m] for m in self.matching.classes],
                               "pi": self.matching.pi.tolist()}
        return out

    @classmethod
    def from_wire(cls, data: object, scenario: Scenario) -> "Setup":
        """The setup of ``scenario`` that :meth:`to_wire` made, after checking everything in it.

        SetupError (naming the field) unless: the fields are exactly those of :meth:`to_wire`;
        ``method`` is the scenario's (``"sdp"`` for optimal gossip, ``"uniform"``); P is n × n,
        finite, non-negative, zero on the diagonal and off the graph, its rows summing to 1;
        V is n × n and equals I − D/(2n) + (P + Pᵀ)/(2n) (docs/theory.md §2) within 1e-12; λ2 is V's
        second largest eigenvalue within 1e-9; ρ is (steps + 2H + 1) × d, ≥ 0 and not NaN.
        The arrays are used as given, so the setup is the sender's bit for bit.
        """
        if type(data) is not dict:
            raise SetupError("payload", f"expected a map, got {type(data).__name__}")
        expected = set(SETUP_FIELDS) | ({"matching"} if scenario.exchange == "matching" else set())
        if set(data) != expected:
            missing, unknown = expected - set(data), set(data) - expected
            raise SetupError("payload", "; ".join(
                ([f"missing field(s) {', '.join(sorted(missing))}"] if missing else [])
                + ([f"unknown field(s) {', '.join(sorted(map(str, unknown)))}"] if unknown else [])))
        if type(data["v"]) is not int or data["v"] != SETUP_VERSION:
            raise SetupError("v", f"unsupported version {data['v']!r} (expected {SETUP_VERSION})")
        method = "sdp" if scenario.gossip == "optimal" else "uniform"
        if data["method"] != method:
            raise SetupError("method", f"{data['method']!r}, but the scenario's gossip is "
                                       f"{scenario.gossip!r} (method {method!r})")
        solver = data["solver"]
        if type(solver) is not str or not 1 <= len(solver) <= _MAX_TEXT:
            raise SetupError("solver", f"expected a name of 1-{_MAX_TEXT} characters, got {solver!r}")
        solve_s = _wire_number("solve_s", data["solve_s"])
        if not (np.isfinite(solve_s) and solve_s >= 0):
            raise SetupError("solve_s", f"must be a finite number >= 0, got {solve_s!r}")
        n, ids = scenario.n, [a.id for a in scenario.agents]
        P = _wire_matrix("P", data["P"], (n, n))
        if not np.all(np.isfinite(P)) or np.any(P < 0):
            raise SetupError("P", "entries must be finite and >= 0")
        off = np.argwhere((P != 0) & (scenario.adjacency == 0))
        if off.size:
            i, j = off[0]
            why = "the diagonal must be 0" if i == j else f"agents {ids[i]} and {ids[j]} are not neighbours"
            raise SetupError("P", f"P[{i}, {j}] = {float(P[i, j])!r}, but {why}")
        sums = P.sum(axis=1)
        worst = int(np.argmax(np.abs(sums - 1)))
        if abs(sums[worst] - 1) > _ROW_SUM_TOL:
            raise SetupError("P", f"row {worst} (agent {ids[worst]}) sums to {float(sums[worst])!r}, not 1")
        V = _wire_matrix("V", data["V"], (n, n))
        if not np.all(np.isfinite(V)):
            raise SetupError("V", "entries must be finite")
        gap = np.abs(V - gossip.expected_W(P))
        i, j = np.unravel_index(int(np.argmax(gap)), gap.shape)
        if gap[i, j] > _V_TOL:
            raise SetupError("V", f"is not E[W] of P: V[{i}, {j}] is off by {float(gap[i, j]):.3g} "
                                  f"(allowed {_V_TOL:g})")
        lambda2 = _wire_number("lambda2", data["lambda2"])
        exact = float(np.linalg.eigvalsh(V)[-2])
        if not abs(lambda2 - exact) <= _LAMBDA2_TOL:
            raise SetupError("lambda2", f"{lambda2!r} is not the second eigenvalue of V ({exact!r})")
        rows = scenario.steps + 2 * scenario.horizon + 1
        rho = _wire_matrix("rho", data["rho"], (rows, scenario.dim))
        if np.any(np.isnan(rho)) or np.any(rho < 0):
            raise SetupError("rho", "entries must be >= 0 (inf allowed, NaN not)")
        P.setflags(write=False)
        V.setflags(write=False)
        design = gossip.GossipDesign(P=P, V=V, lambda2=lambda2, method=method, solver=solver, solve_s=solve_s)
        matching = _wire_matching(data["matching"], scenario) if "matching" in data else None
        return cls._assemble(scenario, design, matching, rho)

    def digest(self) -> str:
        """SHA-256 (hex) of method, solver, P, V, λ2 and ρ as float64 bytes: equal digests mean
        the same setup bit for bit (``solve_s`` and the schedule, which the seed fixes, aside)."""
        h = hashlib.sha256()
        h.update(f"{self.design.method}\0{self.design.solver}\0".encode())
        extra = () if self.matching is None else (self.matching.pi,)
        for a in (self.design.P, self.design.V, np.array([self.design.lambda2]), self.rho) + extra:
            h.update(np.ascontiguousarray(a, dtype="<f8").tobytes())
        return h.hexdigest()

    def disagreement(self, other: "Setup", tol: float = AGREEMENT_TOL) -> str | None:
        """Where V or ρ of ``other`` differ from this setup's by more than ``tol`` (entrywise,
        relative to max(1, |x|)), in words; None when they agree."""
        for name, mine, theirs in (("V", self.design.V, other.design.V), ("rho", self.rho, other.rho)):
            if mine.shape != theirs.shape:
                return f"{name} has shape {theirs.shape}, not {mine.shape}"
            with np.errstate(invalid="ignore"):
                gap = np.where(mine == theirs, 0.0, np.abs(mine - theirs) / np.maximum(
                    1.0, np.maximum(np.abs(mine), np.abs(theirs))))
            gap = np.nan_to_num(gap, nan=np.inf)
            at = np.unravel_index(int(np.argmax(gap)), gap.shape)
            if gap[at] > tol:
                where = ", ".join(map(str, at))
                return (f"{name}[{where}] = {float(mine[at])!r} here, {float(theirs[at])!r} there "
                        f"(relative difference {float(gap[at]):.3g} > {tol:g})")
        return None


def _wire_matching(data: object, scenario: Scenario) -> gossip.MatchingDesign:
    """The served matching design: its classes must be the graph's greedy edge colouring (every
    agent derives them itself) and π a probability vector over them."""
    if type(data) is not dict or set(data) != {"classes", "pi"}:
        raise SetupError("matching", "expected a map with exactly classes and pi")
    classes = gossip.edge_colouring(scenario.adjacency)
    if data["classes"] != [[list(p) for p in m] for m in classes]:
        raise SetupError("matching", "classes are not the graph's edge colouring")
    pi = data["pi"]
    if type(pi) is not list or len(pi) != len(classes) or not all(type(x) in (int, float) for x in pi):
        raise SetupError("matching", f"pi must be {len(classes)} numbers")
    arr = np.array(pi, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0) or abs(arr.sum() - 1) > _ROW_SUM_TOL:
        raise SetupError("matching", "pi must be finite, >= 0 and sum to 1")
    return gossip.matching_design(scenario.n, classes, arr)


def _wire_number(name: str, v: object) -> float:
    if type(v) not in (int, float):  # a bool is not a number here
        raise SetupError(name, f"expected a number, got {type(v).__name__}")
    return float(v)


def _wire_matrix(name: str, v: object, shape: tuple[int, int]) -> np.ndarray:
    """A float array of ``shape`` from nested lists of numbers, or SetupError."""
    rows, cols = shape
    if type(v) is not list or len(v) != rows:
        got = f"{len(v)} rows" if type(v) is list else type(v).__name__
        raise SetupError(name, f"expected {rows} rows of {cols} numbers, got {got}")
    for k, row in enumerate(v):
        if type(row) is not list or len(row) != cols:
            got = f"{len(row)} entries" if type(row) is list else type(row).__name__
            raise SetupError(name, f"row {k}: expected {cols} numbers, got {got}")
        if not all(type(x) in (int, float) for x in row):
            bad = next(x for x in row if type(x) not in (int, float))
            raise SetupError(name, f"row {k}: expected numbers, got {type(bad).__name__}")
    return np.array(v, dtype=float).reshape(shape)

