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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dpmtl_core import error_bound, gossip, privacy, seeding
from dpmtl_core.controller import Plan, make_controller
from dpmtl_core.estimation import AgentEstimator
from dpmtl_core.messages import Event, GossipReply, GossipRequest, Message, Output, StepRecord
from dpmtl_core.scenario import Scenario

NO_AGENT = 0  # the "active" field of step 0, when nobody gossips


@dataclass(frozen=True)
class Setup:
    """What every agent derives alone from the public scenario: P, V, the schedule and ρ.

    The simulator computes it once for all its cores; an agent process computes its own, and
    gets the same numbers (DESIGN D6).
    """

    design: gossip.GossipDesign
    schedule: gossip.GossipSchedule
    rho: np.ndarray          # (steps + 2H + 1, d): ρ_d[t] for every absolute step the plans reach

    @classmethod
    def of(cls, scenario: Scenario) -> "Setup":
        make = gossip.optimal_gossip if scenario.gossip == "optimal" else gossip.uniform_gossip
        design = make(scenario.adjacency, labels=[a.id for a in scenario.agents])
        schedule = gossip.GossipSchedule.from_seed(scenario.seed, scenario.n, scenario.steps)
        return cls(design, schedule, error_bound.scenario_rho(scenario, design.lambda2))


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
