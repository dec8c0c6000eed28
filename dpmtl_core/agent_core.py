"""The agent as a sans-IO state machine (docs/design.md D1, §3): events in, messages and records out.

In the spirit of h11: the core never touches a socket, a clock or a thread. A transport (the
in-process simulator, or the Zenoh runtime in ``agents/``) feeds it events and sends what it
returns:

    msgs = core.start_step(now)       # step t begins: publish ỹ_i[t], or first ask the partner
    got = core.receive(msg, now)      # a neighbour's Output, a GossipRequest, a GossipReply
    send(got.messages)                # what to send in answer; got.refusal: why it was refused
    msgs = core.gossip_failed(now)    # the transport knows the partner's reply will not come
    msgs = core.neighbour_lost(j)     # liveliness lost: drop j from barrier and partner choice
    core.heard(j, now)                # a sign of life from j without a message (its token)
    if core.ready: record = core.finish_step()   # estimate, bound, control, advance

**Time is data** (docs/design.md D11, aioquic's timer pattern). ``now`` is a time in seconds on a clock
the transport chooses (the runtime's monotonic clock, a test's fake clock); the core never reads
one. With :class:`Timeouts` given, the core keeps its deadlines itself: the transport asks
``core.next_deadline()`` (None: nothing to wait for), waits for input at most until then, and
calls ``core.on_deadline(now)`` when it has passed, sending what it returns. The deadlines:

* **gossip reply**: ``gossip_s`` after the request went out (``start_step``) the exchange is
  given up: the output is published without a partner (applied by neither side) and a
  ``gossip_failed`` event is recorded (as it is for every abandoned exchange).
* **barrier**: a live neighbour j whose output of step t is missing is timed out at
  ``max(own output of step t, last message heard from j) + barrier_s + slack_s``
  (:meth:`barrier_due`): a ``barrier_timeout`` event (phase ``"step"``) names the neighbours
  timed out together, and each is dropped as if lost (a ``neighbour_lost`` event).
* **heartbeat**: while it waits, the agent repeats its output of step t every ``barrier_s / 2``
  (the same message: nothing new is disclosed). A neighbour that already finished step t only
  takes it as a sign of life, so an agent waiting out a hung neighbour is never timed out by
  the agents waiting for it: one hung agent costs its neighbours one time-out, and nobody
  further away (no barrier cascade). Repeats are not counted as ``published``.

Without time-outs (the lock-step simulator, which delivers everything) there are no deadlines
and ``now`` may be left at 0.

Its result for a step does not depend on the order in which that step's events arrive: outputs
and requests are kept by (step, sender) and used only in ``finish_step``, sorted by agent id.
The true state, the inputs and the plan stay inside the core; only ỹ_i and ζ_i leave it, in
messages. ``take_events()`` hands out what happened besides steps (lost neighbours, rejected
messages, time-outs, abandoned exchanges); ``counts`` are the agent's message counts (outputs
``published``, ``gossip`` requests sent, ``rejected`` incoming messages), the only ones kept.

What every agent needs besides the scenario, the :class:`~dpmtl_core.setup.Setup` (the gossip
design P, V, λ2 and the error bound ρ), is computed once per run by the launcher and handed to the
agents as plain data; its wire format and checks live in :mod:`dpmtl_core.setup`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from dpmtl_core import gossip
from dpmtl_core.agent_base import AgentBase, Received, _tup
from dpmtl_core.controller import Plan, make_controller
from dpmtl_core.estimation import AgentEstimator
from dpmtl_core.messages import Event, GossipReply, GossipRequest, LockstepMessage, Output, StepRecord
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

#: The message counts an agent keeps (:attr:`AgentCore.counts`).
MESSAGE_COUNTS = ("published", "gossip", "rejected")


@dataclass(frozen=True)
class Timeouts:
    """The time-outs (s) of a transport with a clock; see the module docstring.

    ``barrier_s``: how long a neighbour's missing output is waited for; ``gossip_s``: how long the
    partner's reply is; ``slack_s``: added to the barrier, because a neighbour may legitimately be
    one solve and one exchange behind (the agent process makes it the solve time limit + the
    gossip time-out: :func:`agents.agent.runtime_timeouts`).
    """

    barrier_s: float
    gossip_s: float
    slack_s: float

    def __post_init__(self) -> None:
        for name in ("barrier_s", "gossip_s", "slack_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0) or (name != "slack_s" and v == 0):
                raise ValueError(f"{name} must be a finite number > 0 (slack_s >= 0), got {v!r}")


class AgentCore(AgentBase):
    """Agent ``agent`` (id 1..n) of ``scenario``. See the module docstring for the event contract."""

    def __init__(self, scenario: Scenario, agent: int, setup: Setup | None = None,
                 noise_rng: np.random.Generator | None = None, strategy: str = "lp-first",
                 timeouts: Timeouts | None = None) -> None:
        """``setup`` defaults to :meth:`Setup.of` the scenario; ``noise_rng`` to the scenario's
        choice: the seeded ``privacy_noise`` stream of this agent, or OS entropy; ``strategy``
        is the controller's (:data:`dpmtl_core.controller.STRATEGIES`); ``timeouts`` the
        deadlines the core keeps (None: none, as in the lock-step simulator)."""
        self._init_agent(scenario, agent, noise_rng, MESSAGE_COUNTS)
        setup = setup or Setup.of(scenario)
        self.design, self.schedule, self.rho = setup.design, setup.schedule, setup.rho
        self.setup = setup
        # Gossip rounds (docs/theory.md §12): anything but the paper's one pairwise exchange per
        # step, with the increment after it, runs the round machine (:meth:`_advance`).
        self.rounds_mode = not (scenario.rounds == 1 and scenario.exchange == "pairwise" and scenario.order == "paper")
        self._increment_first = scenario.order == "increment-first"
        if setup.matching is not None:
            self._classes = gossip.matching_classes(scenario.seed, setup.matching.pi, scenario.steps, scenario.rounds)
            self._peer_in = [next((b + 1 if a == agent - 1 else a + 1 for a, b in m if agent - 1 in (a, b)), None)
                             for m in setup.matching.classes]
        self.estimator = AgentEstimator(scenario, agent, setup.step_V)
        self.controller = make_controller(scenario, agent, setup.step_V, self.rho, strategy)
        self.plan: Plan | None = None                   # private: the plan of the last step

        self.t = -1
        self.s = np.array(self.spec.initial, dtype=float)   # private: s_i[t]
        self.y: np.ndarray | None = None                # ỹ_i[t]
        self.partner: int | None = None                 # whom this agent asked at t
        self.committed: int | None = None               # partner named in the published Output
        self._published = False
        self._outputs: dict[int, dict[int, Output]] = {}          # t -> sender -> Output
        self._requests: dict[int, GossipRequest] = {}              # t -> the active agent's request
        self._reply: GossipReply | None = None
        self._finished = True
        self.done = False
        self.timeouts = timeouts
        self._published_at: float | None = None    # when this step's own output went out
        self._output: Output | None = None          # this step's own output (repeated while waiting)
        self._sent_at: float | None = None          # when it last went out
        self._requested_at: float | None = None    # when this step's gossip request went out
        self._last_heard: dict[int, float] = {}    # neighbour -> its last message or sign of life
        # the round machine's state for step t (rounds mode only)
        self._round = 0                             # the round being worked on
        self._roles: list[tuple[str, int] | None] = []   # per round: ("ask" | "answer", peer) or None
        # ζ_i during the rounds, as the wire's tuple of floats (an exchange is two float operations
        # per coordinate, the same IEEE ones as numpy's; a round costs no array)
        self._work: tuple[float, ...] = (0.0,) * scenario.dim
        self._y_wire: tuple[float, ...] = ()        # ỹ_i[t] as sent in replies
        self._dz = np.zeros(scenario.dim)           # Δz_i[t]
        self._asked: list[int] = []                 # per round: the peer committed as asker (0: none)
        # round -> (asker, ζ_i after, ζ_i before the exchange): what it added, should it be taken back
        self._answered: dict[int, tuple[int, tuple[float, ...], tuple[float, ...]]] = {}
        self._contacts: dict[int, tuple[float, ...]] = {}  # peer -> the value shared at the last exchange
        self._round_requests: dict[tuple[int, int], GossipRequest] = {}   # (t, round) -> request
        self._asking = False
        self._round_since: float | None = None      # when the wait of this round began

    # -- events -----------------------------------------------------------------------------

    def start_step(self, now: float = 0.0) -> list[LockstepMessage]:
        """Begin step t+1 at time ``now``: draw the noise, then ask the partner (if active) or
        publish."""
        if self.done:
            raise RuntimeError(f"agent {self.id}: the run is over ({self.sc.steps} steps)")
        if self.t >= 0 and not self._finished:
            raise RuntimeError(f"agent {self.id}: step {self.t} is not finished")
        self.t += 1
        t = self.t
        self.y = self.spec.c * self.s + self.noise.draw()
        self.partner = self.committed = self._reply = None
        self._published = self._finished = False
        self._published_at = self._requested_at = None
        if self.rounds_mode:
            return self._begin_rounds(now)
        out: list[LockstepMessage] = []
        if t >= 1 and self.schedule.active(t) + 1 == self.id:
            self.partner = self._draw_partner(t)
        if self.partner is not None:
            self._requested_at = now
            self._counts["gossip"] += 1
            out.append(GossipRequest(self.id, self.partner, t, self.estimator.zeta_tuple()))
        else:
            out.append(self._publish(now))
        request = self._requests.get(t)
        if request is not None:
            out.append(self._answer(request))
        return out

    def measure(self, s: Any) -> None:
        """A measured plant state (a robot's pose) for the next step: it replaces the simulated
        s_i[t+1] = a s + b u, so ``start_step`` privatizes it (ỹ = c s + v) and the step plans
        from it. Only between steps; ValueError for a state of the wrong shape or not finite."""
        if self.t >= 0 and not self._finished:
            raise RuntimeError(f"agent {self.id}: a measured state replaces the plant's between steps only")
        s = np.array(s, dtype=float)
        if s.shape != (self.sc.dim,) or not np.all(np.isfinite(s)):
            raise ValueError(f"agent {self.id}: a measured state has {self.sc.dim} finite coordinates, got {s!r}")
        self.s = s

    def receive(self, msg: LockstepMessage, now: float = 0.0) -> Received:
        """Take a message from a neighbour at time ``now``: what to send in answer (maybe
        nothing), and why it was refused, if it was."""
        if not isinstance(msg, (Output, GossipRequest, GossipReply)):
            raise TypeError(f"not a message: {msg!r}")
        self.heard(msg.sender, now)
        if isinstance(msg, Output):
            if msg.sender in self.neighbours and msg.t >= max(self.t, 0):
                self._outputs.setdefault(msg.t, {}).setdefault(msg.sender, msg)
            return Received([])
        if self.rounds_mode:
            return self._receive_round(msg, now)
        if isinstance(msg, GossipRequest):
            if msg.target != self.id or msg.sender not in self.neighbours or not 1 <= msg.t < self.sc.steps \
                    or self.schedule.active(msg.t) + 1 != msg.sender or msg.t < self.t:
                return self._refuse(msg, "gossip request from an agent that is not this step's active neighbour")
            self._requests.setdefault(msg.t, msg)
            return Received([self._answer(msg)] if msg.t == self.t and not self._finished else [])
        if msg.t != self.t or msg.sender != self.partner or self._published:
            return self._refuse(msg, "unexpected gossip reply")
        self._reply = msg
        return Received([self._publish(now, committed=msg.sender)])

    def heard(self, agent: int, now: float) -> list[LockstepMessage]:
        """A sign of life from neighbour ``agent`` at ``now`` (a message, or its token appearing):
        its barrier deadline counts from the latest one. It causes no message (an empty list)."""
        if agent in self.neighbours:
            self._last_heard[agent] = max(now, self._last_heard.get(agent, now))
        return []

    def gossip_failed(self, now: float = 0.0, reason: str = "no reply") -> list[LockstepMessage]:
        """The partner's reply will not come (``reason``): publish without committing (neither
        side averages) and record a ``gossip_failed`` event. Nothing if no exchange is open."""
        if self.rounds_mode:
            return self._round_failed(now, reason)
        if self.partner is None or self._published:
            return []
        waited = now - self._requested_at if self._requested_at is not None else 0.0
        self._events.append(Event("gossip_failed", self.id, self.t,
                                  {"partner": self.partner, "reason": reason, "waited_s": round(waited, 3)}))
        return [self._publish(now)]

    def neighbour_lost(self, agent: int, now: float = 0.0) -> list[LockstepMessage]:
        """Neighbour ``agent`` is gone: the barrier and the partner choice no longer count it."""
        if agent not in self.live:
            return []
        self.live.discard(agent)
        self._events.append(Event("neighbour_lost", self.id, self.t, {"neighbour": agent}))
        if self.rounds_mode:
            waiting = self._waiting_peer()
            return self._round_failed(now, "partner lost") if waiting == agent else []
        if self.partner == agent:
            return self.gossip_failed(now, "partner lost")
        return []

    # -- time -------------------------------------------------------------------------------

    def barrier_due(self, agent: int) -> float | None:
        """When neighbour ``agent``'s missing output of this step times out: ``barrier_s +
        slack_s`` after the later of this agent's own output of the step and the last sign of
        life from ``agent``; None if nothing is waited for from it (or there are no time-outs)."""
        if self.timeouts is None or self._published_at is None or self._finished or agent not in self.waiting_for:
            return None
        since = max(self._published_at, self._last_heard.get(agent, self._published_at))
        return since + self.timeouts.barrier_s + self.timeouts.slack_s

    def next_deadline(self) -> float | None:
        """The earliest time at which :meth:`on_deadline` has something to do; None: none."""
        if self.timeouts is None or self.t < 0 or self._finished:
            return None
        if not self._published:
            if self.rounds_mode:
                return None if self._round_since is None else self._round_since + self.timeouts.gossip_s
            return None if self._requested_at is None else self._requested_at + self.timeouts.gossip_s
        due = [d for d in map(self.barrier_due, sorted(self.waiting_for)) if d is not None]
        if due:
            due.append(self._sent_at + self.timeouts.barrier_s / 2)
        return min(due) if due else None

    def on_deadline(self, now: float) -> list[LockstepMessage]:
        """Act on the deadlines that have passed at ``now``; return what to send. Before its
        deadline nothing happens, so calling it early is harmless."""
        if self.timeouts is None or self.t < 0 or self._finished:
            return []
        out: list[LockstepMessage] = []
        if self.rounds_mode:
            while not self._published and self._round_since is not None \
                    and now >= self._round_since + self.timeouts.gossip_s:
                out += self._round_failed(now, "time-out")
        elif not self._published and self._requested_at is not None \
                and now >= self._requested_at + self.timeouts.gossip_s:
            out += self.gossip_failed(now, "time-out")
        if self._published_at is not None:
            if self.waiting_for and now >= self._sent_at + self.timeouts.barrier_s / 2:
                self._sent_at = now
                out.append(self._output)
            missing = sorted(j for j in self.waiting_for if now >= self.barrier_due(j))  # type: ignore[operator]
            if missing:
                self._events.append(Event("barrier_timeout", self.id, self.t, {
                    "missing": missing, "waited_s": round(now - self._published_at, 3), "phase": "step"}))
                for j in missing:
                    out += self.neighbour_lost(j, now)
        return out

    @property
    def published(self) -> bool:
        """True once this step's own output has gone out."""
        return self._published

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
        """Estimate, bound, control, record and advance (docs/design.md §3 steps 6–10)."""
        if not self.ready:
            raise RuntimeError(f"agent {self.id}: step {self.t} is not ready (waiting for {sorted(self.waiting_for)})")
        t = self.t
        outputs = self._outputs.pop(t, {})
        heard = {j: np.array(o.y) for j, o in sorted(outputs.items()) if j in self.live}
        if self.rounds_mode:
            return self._finish_rounds(t, outputs, heard)
        partner, partner_zeta = None, None
        request = self._requests.pop(t, None)
        if self.committed is not None and self._reply is not None:
            partner, partner_zeta = self.committed, np.array(self._reply.zeta)
        elif request is not None and request.sender in heard and outputs[request.sender].partner == self.id:
            partner, partner_zeta = request.sender, np.array(request.zeta)

        est = self.estimator.make_step(t, self.s, self.y, heard, partner, partner_zeta)
        return self._control(t, est, self.schedule.active(t) + 1 if t >= 1 else gossip.NO_AGENT, partner)

    def _control(self, t: int, est: Any, active: int, partner: int | None) -> StepRecord:
        """Bound, control, record and advance (docs/design.md §3 steps 7–10), after the estimate."""
        plan = self.plan = self.controller.make_step(t, self.s, est.s_hat, est.zeta_hat)
        if plan.fallback is not None:
            self._events.append(Event("fallback", self.id, t, {"reason": plan.fallback}))
        record = self._apply_step(plan, zeta=est.zeta, estimate=est.z, active=active, partner=partner,
                                  rho=self.rho[t], certified=plan.certified, confidence=plan.confidence)
        self._finished = True
        return record

    # -- gossip rounds (docs/theory.md §12) ----------------------------------------------------
    #
    # Step t runs rounds r = 0 … R−1 in order. In each round the agent asks (it is the round's
    # active agent, or the lower id of its pair in the round's matching), answers (its peer asks
    # it), or sits out. It asks with its current value, or answers with it as soon as the round's
    # request is in, and both replace their values by the average; an answer is kept only if the
    # asker's output names it in ``asked`` (else it is taken back at the end of the step), so an
    # exchange is applied by both sides or by neither. Round r waits only on rounds before r of
    # the two agents, so in a run without faults every round completes. With "increment-first"
    # the rounds start from ζ_i[t−1] + Δz_i[t], otherwise Δz_i[t] is added after them.

    def _roles_of(self, t: int) -> list[tuple[str, int] | None]:
        roles: list[tuple[str, int] | None] = []
        for r in range(self.sc.rounds):
            if self.setup.matching is not None:
                peer = self._peer_in[int(self._classes[t, r])]
                roles.append(None if peer is None or peer not in self.live
                             else ("ask" if self.id < peer else "answer", peer))
                continue
            active = self.schedule.active(t, r) + 1
            if active == self.id:
                peer = self._draw_partner(t, r)
                roles.append(None if peer is None else ("ask", peer))
            elif active in self.live:
                # the partner the active neighbour draws, as this agent sees who is alive
                live = np.array([(j + 1) in self.live or (j + 1) not in self.neighbours for j in range(self.sc.n)])
                live[self.id - 1] = True
                index = self.schedule.partner(t, self.design.P[active - 1], live, r)
                roles.append(("answer", active) if index is not None and index + 1 == self.id else None)
            else:
                roles.append(None)
        return roles

    def _begin_rounds(self, now: float) -> list[LockstepMessage]:
        t = self.t
        z, self._dz = self.estimator.begin_rounds(t, self.s, self.y)
        self._answered, self._contacts, self._asking, self._round_since = {}, {}, False, None
        self._y_wire = _tup(self.y)
        if t == 0:        # no exchange at t = 0: ζ_i[0] = z_i[0]
            self._roles, self._work = [], _tup(z)
        else:
            self._roles = self._roles_of(t)
            zeta = self.estimator.zeta_tuple()
            self._work = _tup(np.array(zeta) + self._dz) if self._increment_first else zeta
        self._round, self._asked = 0, [0] * len(self._roles)
        for key in [k for k in self._round_requests if k[0] < t]:
            del self._round_requests[key]
        return self._advance(now)

    def _advance(self, now: float) -> list[LockstepMessage]:
        """Work through the rounds until one must wait; publish after the last."""
        out: list[LockstepMessage] = []
        t = self.t
        while self._round < len(self._roles):
            r = self._round
            role, request = self._roles[r], self._round_requests.get((t, r))
            if role is not None and role[1] not in self.live:     # lost since the roles were drawn
                role = self._roles[r] = None
            if role is not None and role[0] == "ask":
                if not self._asking:
                    self._asking, self._round_since = True, now
                    self._counts["gossip"] += 1
                    out.append(GossipRequest(self.id, role[1], t, self._work, round=r))
                return out
            if request is None:
                if role is None:
                    self._round += 1
                    continue
                if self._round_since is None:
                    self._round_since = now
                return out
            out.append(GossipReply(self.id, request.sender, t, self._work, self._y_wire, round=r))
            shared = _average(self._work, request.zeta)
            self._answered[r] = (request.sender, shared, self._work)
            self._contacts.pop(request.sender, None)
            self._contacts[request.sender] = shared
            self._work, self._round, self._round_since = shared, r + 1, None
        if not self._published:
            self.committed = None
            out.append(self._publish(now, asked=tuple(self._asked)))
        return out

    def asking_in(self, r: int, peer: int) -> bool:
        """True while this agent waits for ``peer``'s reply in round ``r`` of the current step."""
        return self.rounds_mode and self._asking and self._round == r and self._waiting_peer() == peer

    def _waiting_peer(self) -> int | None:
        if self._published or self._round >= len(self._roles) or self._roles[self._round] is None:
            return None
        return self._roles[self._round][1]

    def _round_failed(self, now: float, reason: str) -> list[LockstepMessage]:
        """The current round's exchange will not happen (no reply, no request, partner lost):
        nothing is applied, a ``gossip_failed`` event is recorded, and the next round starts."""
        peer = self._waiting_peer()
        if peer is None:
            return []
        waited = now - self._round_since if self._round_since is not None else 0.0
        self._events.append(Event("gossip_failed", self.id, self.t, {
            "partner": peer, "reason": reason, "waited_s": round(waited, 3), "round": self._round}))
        self._asking, self._round_since = False, None
        self._round += 1
        return self._advance(now)

    def _receive_round(self, msg: LockstepMessage, now: float) -> Received:
        t, r = msg.t, msg.round
        if isinstance(msg, GossipRequest):
            if msg.target != self.id or msg.sender not in self.neighbours or not 1 <= t < self.sc.steps \
                    or not 0 <= r < self.sc.rounds or t < self.t or not self._may_ask(msg.sender, t, r):
                return self._refuse(msg, "gossip request from an agent that is not this round's asker")
            if t == self.t and (r < self._round or self._finished or self._published):
                return self._refuse(msg, "gossip request for a round already over")
            self._round_requests.setdefault((t, r), msg)
            return Received(self._advance(now) if t == self.t and r == self._round else [])
        if t != self.t or self._published or not self._asking or r != self._round \
                or msg.sender != self._roles[r][1]:
            return self._refuse(msg, "unexpected gossip reply")
        shared = _average(self._work, msg.zeta)
        self._contacts.pop(msg.sender, None)
        self._contacts[msg.sender] = shared
        self._work, self._asked[r] = shared, msg.sender
        self._asking, self._round_since, self._round = False, None, r + 1
        return Received(self._advance(now))

    def _may_ask(self, sender: int, t: int, r: int) -> bool:
        """Whether ``sender`` may ask this agent in round r of step t (by the public schedule)."""
        if self.setup.matching is not None:
            return self._peer_in[int(self._classes[t, r])] == sender and sender < self.id
        return self.schedule.active(t, r) + 1 == sender

    def _finish_rounds(self, t: int, outputs: dict[int, Output], heard: dict[int, np.ndarray]) -> StepRecord:
        zeta = np.array(self._work) + self._dz if not self._increment_first else np.array(self._work)
        for r, (asker, after, before) in sorted(self._answered.items()):
            out = outputs.get(asker)
            if out is None or len(out.asked) <= r or out.asked[r] != self.id:
                zeta = zeta - (np.array(after) - np.array(before))
                self._contacts.pop(asker, None)
                self._events.append(Event("exchange_undone", self.id, t, {"partner": asker, "round": r}))
        est = self.estimator.end_rounds(t, self.s, heard, zeta, self._contacts, self._increment_first)
        partner = next(reversed(self._contacts), None)
        active = gossip.NO_AGENT if t == 0 or self.setup.matching is not None else self.schedule.active(t) + 1
        return self._control(t, est, active, partner)

    # -- helpers ----------------------------------------------------------------------------

    def _draw_partner(self, t: int, r: int = 0) -> int | None:
        row = self.design.P[self.id - 1]
        live = np.array([(j + 1) in self.live for j in range(self.sc.n)])
        index = self.schedule.partner(t, row, live, r)
        return None if index is None else index + 1

    def _publish(self, now: float, committed: int | None = None, asked: tuple[int, ...] = ()) -> Output:
        self._published = True
        self._published_at = self._sent_at = now
        self._counts["published"] += 1
        self.committed = committed
        self._output = Output(self.id, self.t, _tup(self.y), committed, asked=asked)
        return self._output

    def _answer(self, request: GossipRequest) -> GossipReply:
        return GossipReply(self.id, request.sender, request.t, self.estimator.zeta_tuple(), _tup(self.y))


def _average(a: tuple[float, ...], b: Sequence[float]) -> tuple[float, ...]:
    """An exchange's pairwise average of ζ values, 0.5 · (a + b) coordinate by coordinate in
    Python floats: the same IEEE operations as numpy's on arrays, so the same bits, without
    the arrays (a round is two messages and this)."""
    return tuple([0.5 * (x + y) for x, y in zip(a, b, strict=True)])
