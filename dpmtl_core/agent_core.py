"""The agent as a sans-IO state machine (DESIGN D1, §3): events in, messages and records out.

In the spirit of h11: the core never touches a socket, a clock or a thread. A transport (the
in-process simulator, or the Zenoh runtime in ``agents/``) feeds it events and sends what it
returns:

    msgs = core.start_step()          # step t begins: publish ỹ_i[t], or first ask the partner
    msgs = core.receive(msg)          # a neighbour's Output, a GossipRequest, a GossipReply
    msgs = core.gossip_failed()       # the transport gave up on the partner's reply
    core.neighbour_lost(j)            # liveliness lost: drop j from barrier and partner choice
    if core.ready: record = core.finish_step()   # estimate, bound, control, advance

Its result for a step does not depend on the order in which that step's events arrive: outputs
and requests are kept by (step, sender) and used only in ``finish_step``, sorted by agent id.
The true state, the inputs and the plan stay inside the core; only ỹ_i and ζ_i leave it, in
messages. ``take_events()`` hands out what happened besides steps (lost neighbours, rejected
messages).

What every agent needs besides the scenario, the :class:`Setup` (the gossip design P, V, λ2 and
the error bound ρ), is computed once per run by the launcher and handed to the agents as plain
data (:meth:`Setup.to_wire`, :meth:`Setup.from_wire`), so that every host uses the same V and ρ
bit for bit, whatever its SDP solver and BLAS, and no agent pays for cvxpy or the SDP at start.
``from_wire`` trusts nothing: shapes, finiteness, P row-stochastic on the graph, V = E[W] of P
(THEORY §2) and λ2(V) are checked, and a bad setup is a :class:`SetupError` naming the field.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from dpmtl_core import error_bound, gossip, privacy, seeding
from dpmtl_core.controller import Plan, make_controller
from dpmtl_core.estimation import AgentEstimator
from dpmtl_core.messages import Event, GossipReply, GossipRequest, Message, Output, StepRecord
from dpmtl_core.scenario import Scenario

NO_AGENT = 0  # the "active" field of step 0, when nobody gossips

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

    :meth:`of` computes it from the scenario (the SDP of DESIGN D6, then ρ). The simulator and
    the launcher compute it once per run; the launcher hands it to the agent processes as
    :meth:`to_wire` data, and an agent rebuilds it with :meth:`from_wire`. The schedule is not
    handed out: it comes from the seed alone, and every agent derives it.
    """

    design: gossip.GossipDesign
    schedule: gossip.GossipSchedule
    rho: np.ndarray          # (steps + 2H + 1, d): ρ_d[t] for every absolute step the plans reach

    @classmethod
    def of(cls, scenario: Scenario) -> "Setup":
        """Compute the setup of ``scenario``: its gossip design, schedule and ρ."""
        make = gossip.optimal_gossip if scenario.gossip == "optimal" else gossip.uniform_gossip
        design = make(scenario.adjacency, labels=[a.id for a in scenario.agents])
        schedule = gossip.GossipSchedule.from_seed(scenario.seed, scenario.n, scenario.steps)
        return cls(design, schedule, error_bound.scenario_rho(scenario, design.lambda2))

    def to_wire(self) -> dict[str, Any]:
        """The setup as plain data (a map of ints, floats, strings and nested lists) for msgpack.

        Fields: ``v`` (:data:`SETUP_VERSION`), ``method`` and ``solver`` of the design,
        ``solve_s`` (seconds the design took, informative only), ``P`` and ``V`` (n × n),
        ``lambda2`` and ``rho`` ((steps + 2H + 1) × d). A float64 survives msgpack bit for bit.
        """
        d = self.design
        return {"v": SETUP_VERSION, "method": d.method, "solver": d.solver, "solve_s": float(d.solve_s),
                "P": d.P.tolist(), "V": d.V.tolist(), "lambda2": float(d.lambda2), "rho": self.rho.tolist()}

    @classmethod
    def from_wire(cls, data: object, scenario: Scenario) -> "Setup":
        """The setup of ``scenario`` that :meth:`to_wire` made, after checking everything in it.

        SetupError (naming the field) unless: the fields are exactly those of :meth:`to_wire`;
        ``method`` is the scenario's (``"sdp"`` for optimal gossip, ``"uniform"``); P is n × n,
        finite, non-negative, zero on the diagonal and off the graph, its rows summing to 1;
        V is n × n and equals I − D/(2n) + (P + Pᵀ)/(2n) (THEORY §2) within 1e-12; λ2 is V's
        second largest eigenvalue within 1e-9; ρ is (steps + 2H + 1) × d, ≥ 0 and not NaN.
        The arrays are used as given, so the setup is the sender's bit for bit.
        """
        if type(data) is not dict:
            raise SetupError("payload", f"expected a map, got {type(data).__name__}")
        if set(data) != set(SETUP_FIELDS):
            missing, unknown = set(SETUP_FIELDS) - set(data), set(data) - set(SETUP_FIELDS)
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
        return cls(design, gossip.GossipSchedule.from_seed(scenario.seed, n, scenario.steps), rho)

    def digest(self) -> str:
        """SHA-256 (hex) of method, solver, P, V, λ2 and ρ as float64 bytes: equal digests mean
        the same setup bit for bit (``solve_s`` and the schedule, which the seed fixes, aside)."""
        h = hashlib.sha256()
        h.update(f"{self.design.method}\0{self.design.solver}\0".encode())
        for a in (self.design.P, self.design.V, np.array([self.design.lambda2]), self.rho):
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


class AgentCore:
    """Agent ``agent`` (id 1..n) of ``scenario``. See the module docstring for the event contract."""

    def __init__(self, scenario: Scenario, agent: int, setup: Setup | None = None,
                 noise_rng: np.random.Generator | None = None, strategy: str = "lp-first") -> None:
        """``setup`` defaults to :meth:`Setup.of` the scenario; ``noise_rng`` to the scenario's
        choice: the seeded ``privacy_noise`` stream of this agent, or OS entropy; ``strategy``
        is the controller's (:data:`dpmtl_core.controller.STRATEGIES`)."""
        self.sc, self.id = scenario, agent
        spec = scenario.agents[agent - 1]
        self.spec = spec
        setup = setup or Setup.of(scenario)
        self.design, self.schedule, self.rho = setup.design, setup.schedule, setup.rho
        if noise_rng is None:
            noise_rng = (seeding.generator(scenario.seed, "privacy_noise", agent) if scenario.noise == "seeded"
                         else seeding.os_entropy_generator())
        self.neighbours = scenario.neighbours(agent)
        self.live = set(self.neighbours)
        self.noise = privacy.GaussianNoise(privacy.agent_sigma(spec, scenario.mechanism), scenario.dim, noise_rng)
        self.estimator = AgentEstimator(scenario, agent, self.design.V)
        self.controller = make_controller(scenario, agent, self.design.V, self.rho, strategy)
        self.plan: Plan | None = None                   # private: the plan of the last step

        self.t = -1
        self.s = np.array(spec.initial, dtype=float)   # private: s_i[t]
        self.y: np.ndarray | None = None                # ỹ_i[t]
        self.partner: int | None = None                 # whom this agent asked at t
        self.committed: int | None = None               # partner named in the published Output
        self._published = False
        self._outputs: dict[int, dict[int, Output]] = {}          # t -> sender -> Output
        self._requests: dict[int, GossipRequest] = {}              # t -> the active agent's request
        self._reply: GossipReply | None = None
        self._events: list[Event] = []
        self._finished = True
        self.done = False

    # -- events -----------------------------------------------------------------------------

    def start_step(self) -> list[Message]:
        """Begin step t+1: draw the noise, then ask the partner (if active) or publish."""
        if self.done:
            raise RuntimeError(f"agent {self.id}: the run is over ({self.sc.steps} steps)")
        if self.t >= 0 and not self._finished:
            raise RuntimeError(f"agent {self.id}: step {self.t} is not finished")
        self.t += 1
        t = self.t
        self.y = self.spec.c * self.s + self.noise.draw()
        self.partner = self.committed = self._reply = None
        self._published = self._finished = False
        out: list[Message] = []
        if t >= 1 and self.schedule.active(t) + 1 == self.id:
            self.partner = self._draw_partner(t)
        if self.partner is not None:
            out.append(GossipRequest(self.id, self.partner, t, self.estimator.zeta_tuple()))
        else:
            out.append(self._publish())
        request = self._requests.get(t)
        if request is not None:
            out.append(self._answer(request))
        return out

    def receive(self, msg: Message) -> list[Message]:
        """Take a message from a neighbour; return what to send in answer (maybe nothing)."""
        if isinstance(msg, Output):
            if msg.sender in self.neighbours and msg.t >= max(self.t, 0):
                self._outputs.setdefault(msg.t, {}).setdefault(msg.sender, msg)
            return []
        if isinstance(msg, GossipRequest):
            if msg.target != self.id or msg.sender not in self.neighbours or not 1 <= msg.t < self.sc.steps \
                    or self.schedule.active(msg.t) + 1 != msg.sender or msg.t < self.t:
                self._reject(msg, "gossip request from an agent that is not this step's active neighbour")
                return []
            self._requests.setdefault(msg.t, msg)
            return [self._answer(msg)] if msg.t == self.t and not self._finished else []
        if isinstance(msg, GossipReply):
            if msg.t != self.t or msg.sender != self.partner or self._published:
                self._reject(msg, "unexpected gossip reply")
                return []
            self._reply = msg
            return [self._publish(committed=msg.sender)]
        raise TypeError(f"not a message: {msg!r}")

    def gossip_failed(self) -> list[Message]:
        """The partner did not answer: publish without committing (neither side averages)."""
        if self.partner is None or self._published:
            return []
        return [self._publish()]

    def neighbour_lost(self, agent: int) -> list[Message]:
        """Neighbour ``agent`` is gone: the barrier and the partner choice no longer count it."""
        if agent not in self.live:
            return []
        self.live.discard(agent)
        self._events.append(Event("neighbour_lost", self.id, self.t, {"neighbour": agent}))
        if self.partner == agent and not self._published:
            return [self._publish()]
        return []

    def reject(self, reason: str, detail: dict | None = None) -> None:
        """The transport dropped a malformed message: log it as an event."""
        self._events.append(Event("bad_message", self.id, self.t, {"reason": reason, **(detail or {})}))

    def take_events(self) -> list[Event]:
        """Events since the last call (lost neighbours, rejected messages)."""
        events, self._events = self._events, []
        return events

    @property
    def waiting_for(self) -> set[int]:
        """Live neighbours whose step-t output has not arrived yet."""
        have = self._outputs.get(self.t, {})
        return {j for j in self.live if j not in have}

    @property
    def ready(self) -> bool:
        """True when step t can be finished: own output published, every live neighbour heard."""
        return self.t >= 0 and self._published and not self._finished and not self.waiting_for

    # -- the step ---------------------------------------------------------------------------

    def finish_step(self) -> StepRecord:
        """Estimate, bound, control, record and advance (DESIGN §3 steps 6–10)."""
        if not self.ready:
            raise RuntimeError(f"agent {self.id}: step {self.t} is not ready (waiting for {sorted(self.waiting_for)})")
        t = self.t
        outputs = self._outputs.pop(t, {})
        heard = {j: np.array(o.y) for j, o in sorted(outputs.items()) if j in self.live}
        partner, partner_zeta = None, None
        request = self._requests.pop(t, None)
        if self.committed is not None and self._reply is not None:
            partner, partner_zeta = self.committed, np.array(self._reply.zeta)
        elif request is not None and request.sender in heard and outputs[request.sender].partner == self.id:
            partner, partner_zeta = request.sender, np.array(request.zeta)

        est = self.estimator.make_step(t, self.s, self.y, heard, partner, partner_zeta)
        plan = self.plan = self.controller.make_step(t, self.s, est.s_hat, est.zeta_hat)
        if plan.fallback is not None:
            self._events.append(Event("fallback", self.id, t, {"reason": plan.fallback}))
        record = StepRecord(
            t=t, agent=self.id, s=_tup(self.s), u=_tup(plan.u), y=_tup(self.y), zeta=_tup(est.zeta),
            estimate=_tup(est.z), active=self.schedule.active(t) + 1 if t >= 1 else NO_AGENT, partner=partner,
            rho=_tup(self.rho[t]), certified=plan.certified, confidence=plan.confidence,
            robustness=plan.robustness, milp_status=plan.status, fallback=plan.fallback,
            objective=plan.objective, solve_ms=plan.solve_ms)
        self.estimator.applied(plan.u)
        self.s = self.spec.a * self.s + self.spec.b * plan.u
        self._finished = True
        if t + 1 >= self.sc.steps:
            self.done = True
        return record

    # -- helpers ----------------------------------------------------------------------------

    def _draw_partner(self, t: int) -> int | None:
        row = self.design.P[self.id - 1]
        live = np.array([(j + 1) in self.live for j in range(self.sc.n)])
        index = self.schedule.partner(t, row, live)
        return None if index is None else index + 1

    def _publish(self, committed: int | None = None) -> Output:
        self._published = True
        self.committed = committed
        return Output(self.id, self.t, _tup(self.y), committed)

    def _answer(self, request: GossipRequest) -> GossipReply:
        return GossipReply(self.id, request.sender, request.t, self.estimator.zeta_tuple(), _tup(self.y))

    def _reject(self, msg: Message, reason: str) -> None:
        self.reject(reason, {"sender": msg.sender, "t": msg.t, "kind": type(msg).__name__})


def _tup(v: np.ndarray) -> tuple[float, ...]:
    return tuple(float(x) for x in np.ravel(v))
