"""The agent process: one :class:`~dpmtl_core.agent_core.AgentCore` driven over Zenoh (docs/design.md §3, D8, D10).

``python -m agents ...`` (see ``agents/__main__.py``) calls :func:`run_agent`. The process is a
Zenoh *client* of the run's router. :class:`LockstepDriver` drives the core; the Zenoh part
(declarations, decoding, publishing, the setup) is :class:`agents.transport.Transport`'s, shared
with the free-running driver (:mod:`agents.free_agent`). It declares, under ``dpmtl/<run>/``
(``agents/protocol.py``):

* a publisher on its own ``agent/<i>/y`` (its noisy outputs) and on ``truth/<i>`` (its step
  records and events, for the recorder);
* a subscriber on every graph neighbour's ``agent/<j>/y``;
* a queryable on its own ``agent/<i>/gossip`` (gossip requests come in as queries, the reply goes
  back on the same query, on the concrete key ``agent/<i>/gossip``);
* a liveliness subscriber (with history) on the agents' and the recorder's ``alive`` keys;
* last, its own liveliness token ``agent/<i>/alive``: once a neighbour sees the token, everything
  above is declared.

**One loop does everything.** Zenoh callbacks only put what they got on one ``queue.Queue``; the
loop, on the calling thread, takes one item at a time, decodes and validates it (a
:class:`~agents.protocol.ProtocolError` becomes ``core.reject(reason, ...)``, a logged line and a
count, never an exception), feeds it to the core, and sends what the core returns:

=================  ===========================================================================
core returns        transport does
=================  ===========================================================================
``Output``          put on the own ``y`` key
``GossipRequest``   ``session.get`` on the target's gossip key with the request as payload and a
                    timeout; each reply and the end of the get come back through the queue; a
                    get that ends without an accepted reply (no queryable, time-out, error
                    reply) is ``core.gossip_failed(now)`` (the exchange is applied by neither
                    side; the core records a ``gossip_failed`` event)
``GossipReply``     ``query.reply`` on the held query of that (t, round, requester), then ``drop``
=================  ===========================================================================

A query is held from its arrival until the core answers it (at once if it is for the current
step, at ``start_step`` if it is for the next one); a query the core rejected, or one for a step
that is over, is answered with an error reply and dropped, so the requester's get ends at once.
When ``core.ready`` the loop calls ``finish_step()``, publishes the record and the core's events
on the truth key, and starts the next step, until ``core.done``.

**Setup.** Before it declares anything the agent needs the run's
:class:`~dpmtl_core.setup.Setup` (the gossip design P, V, λ2 and the error bound ρ). The
launcher computes it once, and its recorder serves it on the queryable ``setup``
(:mod:`agents.recorder`). The agent waits for the recorder's liveliness token (at most
``barrier_timeout``), gets the setup once, checks it (``Setup.from_wire``) and builds its core
from it: every host then runs with the launcher's V and ρ bit for bit, whatever its own solver
and BLAS, and the agent never imports cvxpy or solves the SDP. ``setup_mode``:

* ``"served"`` (default): use the served setup. If none is served within ``barrier_timeout``,
  or the reply is malformed (rejected with its reason, a ``bad_message`` event of kind
  ``setup``), the agent computes its own (``Setup.of``) and goes on.
* ``"compute"``: compute its own, and compare it with the served one when there is one: if V or
  ρ differ by more than :data:`~dpmtl_core.setup.AGREEMENT_TOL` (relative), the agent
  stops with exit status 1 and says where they differ.

The ``start`` event records where the setup came from (``setup``), its digest
(``setup_digest``: equal to the run log header's when it is the launcher's, bit for bit) and
which of :data:`HEAVY_MODULES` the process had imported when it was ready (``heavy_imports``).
If two different setups are served for the run, the agent stops (exit 1): it cannot tell which
is the launcher's.

**Start.** With its core built the agent declares its keys and, last, its token, then starts
step 0 only when every neighbour and the recorder are alive (liveliness tokens). Messages that
arrive meanwhile (a neighbour that started first) are fed to the core, which keeps them for
their step.

**Faults (D10).**

* A neighbour whose liveliness token goes away is lost: ``core.neighbour_lost(j)`` drops it from
  the barrier and from partner choice. The loss is acted on after a short grace
  (:data:`LOSS_GRACE_S`), because Zenoh may deliver a token's deletion before messages its owner
  sent just before closing; if the token comes back within the grace, nothing happens. If the
  neighbour's output for the current step has already arrived, the loss takes effect after this
  step is finished (the output it published is used; an exchange still waiting for its reply is
  abandoned at once).
* **Barrier time-out.** A live neighbour j whose output of step t is still missing is timed out
  ``barrier_timeout + slack`` seconds after the later of (a) this agent's own output of step t
  and (b) the last sign of life from j (a valid message, or its token appearing), where
  ``slack`` = the controller's solve time limit + the gossip time-out: j may legitimately be one
  solve and one exchange behind, or itself waiting out a barrier time-out of its own for one of
  its neighbours. While it waits, an agent repeats its output every ``barrier_timeout / 2`` (a
  heartbeat, the same message), and a neighbour done with that step takes it as a sign of
  life: so one missing agent is timed out by its neighbours only, never by the agents waiting
  for them (no cascade through the graph). The agent then publishes a ``barrier_timeout`` event naming the timed-out
  neighbours (``detail = {"missing": [...], "waited_s": ..., "phase": "step"}``) and treats them
  as lost for the rest of the run, exactly as if their tokens had gone: the run goes on without
  them, even if they come back later. This deadline is the core's (``core.next_deadline()``,
  ``core.on_deadline(now)``, docs/design.md D11): the loop only waits on its queue until then and hands
  the core the monotonic clock's ``now`` with every event. At the start the rule is simpler:
  neighbours that are not alive ``barrier_timeout`` seconds after this agent declared its token
  are lost from step 0 on (a ``barrier_timeout`` event with ``"phase": "start"``).
* A gossip exchange that gets no accepted reply within ``gossip_timeout`` (default: half the
  barrier time-out) is abandoned: the agent publishes its output without a partner and records a
  ``gossip_failed`` event (also when the partner is lost, or the get never ends: the core's
  guard, ``gossip_timeout + barrier_timeout`` after the request).
* The recorder must be alive to start (otherwise the agent gives up after ``barrier_timeout``
  with exit status 1). If the recorder's token goes away during the run and does not come back
  within ``barrier_timeout``, nobody records the run any more and the agent stops (exit 1); an
  agent that reaches its last step first, with the recorder still gone, exits 1 as well.

**A robot (``ros2_pose``).** With a ROS 2 bridge (:mod:`agents.ros2`) and a pose topic, the
agent waits up to ``barrier_timeout`` for the robot's first valid pose before it declares its
keys (exit status 1 if none comes), and at the start of every step the latest valid pose replaces
the simulated state (``core.measure``), so that it is what the step privatizes, publishes and
plans from; refused pose samples are ``bad_message`` events of kind ``ros2_pose``. The robot is
not commanded: the plan stays private.

**Exit.** After the last step the agent publishes an ``end`` event whose detail holds its message
counts (``core.counts``: ``published`` outputs, ``gossip`` requests sent, ``rejected`` incoming
messages), waits until the recorder has confirmed that it has them (``Transport.sync``, at most
10 s; not once the recorder's token is gone), and returns 0. The session is closed in
``finally`` on every path; held queries are dropped first.

**Determinism.** The core's result for a step does not depend on the order of that step's
messages, and the noise and the gossip schedule come from the scenario seed, so the records are
those of :func:`dpmtl_core.sim.simulate` for the same scenario and seed.

**Logging.** Python ``logging`` on stderr: one line per rejected message, with its reason, and
one warning per infeasible step saying which predicate of which formula cannot hold, when and by
how much (:mod:`dpmtl_core.feasibility`; the same text goes to the recorder as an ``infeasible``
event).
"""

from __future__ import annotations

import logging
import os
import queue
import sys
import time
from typing import Any

import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.exits import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from agents.transport import (HEAVY_MODULES, LOSS_GRACE_S, MAX_REASON, InboxEvent,
                              Transport, dispatch, serve)
from agents.protocol import KeyKind
from agents.ros2 import Bridge
from dpmtl_core import feasibility
from dpmtl_core.agent_core import AgentCore, Timeouts
from dpmtl_core.messages import Event, GossipReply, GossipRequest, LockstepMessage, Output
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

log = logging.getLogger("dpmtl.agent")

__all__ = ["DEFAULT_BARRIER_TIMEOUT_S", "EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "HEAVY_MODULES", "LOSS_GRACE_S",
           "SETUP_MODES", "LockstepDriver", "run_agent", "runtime_timeouts"]

#: Default barrier time-out (s): how long to wait for the neighbours' outputs of a step.
DEFAULT_BARRIER_TIMEOUT_S = 30.0
#: Where an agent's setup may come from (see the module docstring); the first is the default.
SETUP_MODES = ("served", "compute")


def run_agent(scenario: Scenario, agent_id: int, run_id: str, connect: str, *,
              config: str | os.PathLike[str] | None = None,
              credentials: str | os.PathLike[str] | None = None,
              lease_ms: int = zenoh_io.DEFAULT_LEASE_MS,
              barrier_timeout: float = DEFAULT_BARRIER_TIMEOUT_S,
              gossip_timeout: float | None = None,
              setup_mode: str = "served", strategy: str = "lp-first",
              ros2_domain: int | None = None, ros2_pose: str | None = None) -> int:
    """Run agent ``agent_id`` of ``scenario`` (its ``steps`` and ``seed`` already applied) in run
    ``run_id`` as a client of the router at ``connect``; return the exit status (0: all steps done).

    ``config``: a Zenoh client config file to use instead of ``broker_config/agent.json5``
    (``connect`` and ``lease_ms`` still override its endpoint and lease). ``credentials``: the
    agent's credential file in the secure profile (:mod:`agents.security`). ``barrier_timeout``
    (s): see the module docstring; ``gossip_timeout`` (s) defaults to half of it.
    ``setup_mode``: ``"served"`` or ``"compute"`` (see the module docstring). ``strategy``: the
    controller's (:data:`dpmtl_core.controller.STRATEGIES`). ``ros2_domain``: also publish the
    outputs as a ROS 2 topic in that ROS domain (:mod:`agents.ros2`); ``ros2_pose``: a ROS 2 topic
    whose latest pose replaces the simulated state at the start of every step (see the module
    docstring).
    """
    if not 1 <= agent_id <= scenario.n:
        raise ValueError(f"agent id {agent_id} is not in 1..{scenario.n}")
    P.validate_run_id(run_id)
    if not barrier_timeout > 0:
        raise ValueError(f"barrier_timeout must be > 0, got {barrier_timeout!r}")
    gossip_timeout = barrier_timeout / 2 if gossip_timeout is None else gossip_timeout
    if not gossip_timeout > 0:
        raise ValueError(f"gossip_timeout must be > 0, got {gossip_timeout!r}")
    if setup_mode not in SETUP_MODES:
        raise ValueError(f"setup_mode must be one of {', '.join(SETUP_MODES)}, got {setup_mode!r}")
    zconfig = zenoh_io.client_config(connect, lease_ms, config=config, credentials=credentials)
    own = Setup.of(scenario) if setup_mode == "compute" else None

    def make_driver(session: zenoh.Session, setup: Setup, info: dict[str, Any]) -> LockstepDriver:
        # The core before the token (the controller takes a moment): the agent shows up alive
        # only when it can compute.
        timeouts = runtime_timeouts(scenario, barrier_timeout, gossip_timeout)
        core = AgentCore(scenario, agent_id, setup, timeouts=timeouts, strategy=strategy)
        bridge = None
        if ros2_domain is not None:
            bridge = Bridge(session, agent_id, ros2_domain, scenario.dim, scenario.bound, ros2_pose)
        return LockstepDriver(session, core, run_id, barrier_timeout, gossip_timeout, info, bridge)

    return serve(zconfig, connect, scenario, agent_id, run_id, barrier_timeout, make_driver, own)


def runtime_timeouts(scenario: Scenario, barrier_timeout: float, gossip_timeout: float) -> Timeouts:
    """The core's time-outs in an agent process. The gossip get ends by itself after
    ``gossip_timeout`` (its end is forwarded as ``core.gossip_failed``), so the core's reply
    deadline only guards against a get whose end never comes back: ``gossip_timeout +
    barrier_timeout``. The barrier's slack counts the real gossip time-out."""
    return Timeouts(barrier_s=float(barrier_timeout), gossip_s=float(gossip_timeout + barrier_timeout),
                    slack_s=float(scenario.time_limit_s) + float(gossip_timeout))


class LockstepDriver:
    """The loop of one lock-step agent process (see the module docstring), over a :class:`Transport`."""

    def __init__(self, session: zenoh.Session, core: AgentCore, run: str, barrier_timeout: float,
                 gossip_timeout: float, setup_info: dict[str, Any], bridge: Bridge | None = None) -> None:
        self.core, self.run_id = core, run
        self.io = Transport(session, core, run, core.sc, P.LOCKSTEP, bridge)
        self.setup_info = setup_info
        self.me = core.id
        self.sc = core.sc
        self.neighbours = set(core.neighbours)
        # The barrier and gossip deadlines are the core's (runtime_timeouts); these are for the
        # start barrier, the recorder's absence and the gossip get.
        self.barrier_timeout, self.gossip_timeout = barrier_timeout, gossip_timeout
        self.alive: set[int] = set()           # neighbours whose token is present
        self.recorder_alive = False
        self.recorder_gone_at: float | None = None
        self.started = False
        self.loss_due: dict[int, float] = {}    # neighbour -> when its token's deletion takes effect
        self.loss_after_step: set[int] = set()  # lost, but heard this step: apply after finish_step
        self.held: dict[tuple[int, int, int], zenoh.Query] = {}   # (t, round, requester) -> query to answer
        self.gets: dict[tuple[int, int, int], bool] = {}     # (t, round, target) -> reply accepted

    def shutdown(self) -> None:
        held, self.held = list(self.held.values()), {}
        self.io.close(held)

    # -- the run ----------------------------------------------------------------------------

    def run(self) -> int:
        if not self.first_pose():
            return EXIT_FAILED
        self.io.declare()
        heavy = [m for m in HEAVY_MODULES if m in sys.modules]
        log.info("agent %d: declared on run %s (setup %s, digest %s; heavy imports: %s); waiting for "
                 "neighbours %s and the recorder", self.me, self.run_id, self.setup_info["setup"],
                 self.setup_info["setup_digest"][:12], ", ".join(heavy) or "none", sorted(self.neighbours))
        if not self.start_barrier():
            return EXIT_FAILED
        self.started = True
        self.io.publish_event(Event("start", self.me, 0, {
            "neighbours": sorted(self.neighbours), "live": sorted(self.core.live),
            "pid": os.getpid(), "noise": self.sc.noise, **self.setup_info, "heavy_imports": heavy}))
        self.begin_step()
        while True:
            if self.core.ready:
                # An agent left without live neighbours is ready at once every step and never
                # waits on the inbox: check the recorder's deadline here too, or an orphan (router
                # and recorder gone) would compute the rest of the run alone, unrecorded.
                if self.recorder_gone_at is not None and not self.on_deadline():
                    return EXIT_FAILED
                self.finish_step()
                if self.core.done:
                    break
                self.begin_step()
                continue
            timeout = self.next_deadline() - time.monotonic()
            if timeout <= 0:  # checked before taking more input: a flood cannot hold a deadline off
                if not self.on_deadline():
                    return EXIT_FAILED
                continue
            try:
                event = self.io.inbox.get(timeout=timeout)
            except queue.Empty:
                continue
            self.handle(event)
            self.io.flush_events()
        counts = dict(self.core.counts)
        self.io.publish_event(Event("end", self.me, self.core.t, counts))
        if self.recorder_gone_at is None:
            self.io.sync()       # the last record and the end are recorded before the session closes
        log.info("agent %d: finished %d steps (%s)", self.me, self.sc.steps,
                 ", ".join(f"{k} {v}" for k, v in counts.items()))
        if self.recorder_gone_at is not None:   # the last steps went unrecorded: not a success
            log.error("agent %d: the recorder went away before the end; its last steps were not recorded", self.me)
            return EXIT_FAILED
        return EXIT_OK

    def start_barrier(self) -> bool:
        """Wait until the recorder and every neighbour are alive, at most ``barrier_timeout``."""
        deadline = time.monotonic() + self.barrier_timeout
        while not (self.recorder_alive and self.neighbours <= self.alive):
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                break
            try:
                event = self.io.inbox.get(timeout=timeout)
            except queue.Empty:
                break
            self.handle(event)
        if not self.recorder_alive:
            log.error("agent %d: the recorder of run %s is not alive after %.1f s; giving up",
                      self.me, self.run_id, self.barrier_timeout)
            return False
        missing = sorted(self.neighbours - self.alive)
        if missing:
            log.warning("agent %d: neighbours %s not alive after %.1f s: starting without them",
                        self.me, missing, self.barrier_timeout)
            self.io.publish_event(Event("barrier_timeout", self.me, 0,
                                        {"missing": missing, "waited_s": self.barrier_timeout, "phase": "start"}))
            for j in missing:
                self.lose(j)
        self.loss_due.clear()  # tokens that went before the start: handled above
        self.io.flush_events()
        return True

    def begin_step(self) -> None:
        for j in sorted(self.loss_after_step):
            self.lose(j)
        self.loss_after_step.clear()
        self.measure()
        self.send(self.core.start_step(time.monotonic()))
        t = self.core.t
        # over, or rejected: the core will not answer (with rounds, step t's later rounds are still to come)
        for key in [k for k in self.held if k[0] < t or (k[0] == t and not self.core.rounds_mode)]:
            self.io.refuse(self.held.pop(key), "no answer for this step")
        for key in [k for k in self.gets if k[0] < t]:
            del self.gets[key]
        self.io.flush_events()

    def finish_step(self) -> None:
        record = self.core.finish_step()
        self.io.publish(record)
        self.io.flush_events()
        explained = feasibility.event(self.core.plan, self.me, record.t)   # why an infeasible step had no plan
        if explained is not None:
            self.io.publish_event(explained)

    # -- a robot's pose (--ros2-pose) ---------------------------------------------------------

    def first_pose(self) -> bool:
        """With a pose topic: wait (at most ``barrier_timeout``) for the robot's first valid pose,
        before this agent shows up alive; False (logged): none came."""
        bridge = self.io.bridge
        if bridge is None or bridge.pose_topic is None:
            return True
        log.info("agent %d: waiting for the robot's pose on %s (ROS domain %d)", self.me, bridge.pose_topic,
                 bridge.domain)
        if bridge.wait_for_pose(self.barrier_timeout):
            return True
        for reason, key in bridge.take_rejected():
            log.error("agent %d: rejected a pose on %s: %s", self.me, key, reason)
        log.error("agent %d: no valid pose on %s (ROS domain %d) within %.1f s; giving up", self.me,
                  bridge.pose_topic, bridge.domain, self.barrier_timeout)
        return False

    def measure(self) -> None:
        """With a pose topic: the latest valid pose replaces the simulated state s_i[t] of the step
        about to start; refused pose samples become ``bad_message`` events (kind ``ros2_pose``)."""
        bridge = self.io.bridge
        if bridge is None or bridge.pose_topic is None:
            return
        for reason, key in bridge.take_rejected():
            self.io.reject(reason, "ros2_pose", key)
        self.core.measure(bridge.pose())

    # -- deadlines ----------------------------------------------------------------------------

    def next_deadline(self) -> float:
        """The earliest deadline: the core's (barrier, gossip reply), a token's loss grace, the
        recorder's absence; an hour from now if none."""
        due = [time.monotonic() + 3600.0, *self.loss_due.values()]
        core_due = self.core.next_deadline()
        if core_due is not None:
            due.append(core_due)
        if self.recorder_gone_at is not None:
            due.append(self.recorder_gone_at + self.barrier_timeout)
        return min(due)

    def on_deadline(self) -> bool:
        """Act on whatever deadline passed; False: give up the run."""
        now = time.monotonic()
        if self.recorder_gone_at is not None and now >= self.recorder_gone_at + self.barrier_timeout:
            log.error("agent %d: the recorder has been gone for %.1f s; stopping at step %d",
                      self.me, self.barrier_timeout, self.core.t)
            return False
        for j, due in sorted(self.loss_due.items()):
            if now >= due:
                del self.loss_due[j]
                self.token_lost(j)
        self.send(self.core.on_deadline(now))
        self.io.flush_events()
        return True

    # -- incoming -------------------------------------------------------------------------------

    def handle(self, event: InboxEvent) -> None:
        dispatch(self, event)

    def on_output(self, key: str, payload: bytes) -> None:
        msg = self.io.decoded_output(key, payload)
        if msg is not None:
            self.send(self.core.receive(msg, time.monotonic()).messages)

    def on_query(self, query: zenoh.Query) -> None:
        msg = self.io.decoded_request(query)
        if msg is None:
            return
        slot = (msg.t, msg.round, msg.sender)
        if slot in self.held:
            log.info("agent %d: a second gossip request of agent %d for step %d: ignored", self.me, msg.sender, msg.t)
            self.core.heard(msg.sender, time.monotonic())
            self.io.refuse(query, "duplicate request")
            return
        self.held[slot] = query
        got = self.core.receive(msg, time.monotonic())
        self.send(got.messages)
        self.io.flush_events()
        # not answered now, and never will be
        later = self.core.rounds_mode and msg.t == self.core.t     # a later round of this step: answered then
        if slot in self.held and (got.refusal is not None or (msg.t <= self.core.t and not later)):
            self.io.refuse(self.held.pop(slot), got.refusal or "request not accepted")

    def on_reply(self, slot: tuple[int, int], target: int, reply: zenoh.Reply) -> None:
        t = slot[0]
        if reply.ok is None:
            err = reply.err
            why = err.payload.to_bytes().decode("utf-8", "replace")[:MAX_REASON] if err is not None else "?"
            log.info("agent %d: step %d: gossip with %d failed: %s", self.me, t, target, why)
            return
        msg = self.io.decoded_reply(target, reply.ok)
        if msg is None:
            return
        got = self.core.receive(msg, time.monotonic())
        if got.refusal is None and got.messages and (*slot, target) in self.gets:
            self.gets[(*slot, target)] = True
        self.send(got.messages)

    def on_get_done(self, slot: tuple[int, int], target: int) -> None:
        t, r = slot
        accepted = self.gets.pop((t, r, target), False)
        if accepted or t != self.core.t:
            return
        if self.core.rounds_mode:
            if self.core.asking_in(r, target):
                self.send(self.core.gossip_failed(time.monotonic(), "no reply"))
        elif self.core.partner == target:
            self.send(self.core.gossip_failed(time.monotonic(), "no reply"))

    def on_alive(self, key: str, kind: zenoh.SampleKind) -> None:
        named = self.io.liveliness(key)
        if named is None:
            return
        what, agent = named
        put = kind == zenoh.SampleKind.PUT
        if what is KeyKind.RECORDER_ALIVE:
            self.recorder_alive = put
            if put:
                if self.recorder_gone_at is not None:
                    log.info("agent %d: the recorder is back", self.me)
                self.recorder_gone_at = None
            elif self.started and self.recorder_gone_at is None:
                log.warning("agent %d: the recorder's token went away", self.me)
                self.recorder_gone_at = time.monotonic()
            return
        if agent not in self.neighbours:
            return
        if put:
            self.alive.add(agent)
            self.core.heard(agent, time.monotonic())
            self.loss_due.pop(agent, None)
            if agent not in self.core.live:
                log.info("agent %d: neighbour %d is back, but stays out of this run", self.me, agent)
        else:
            self.alive.discard(agent)
            if self.started and agent in self.core.live:
                self.loss_due.setdefault(agent, time.monotonic() + LOSS_GRACE_S)

    # -- faults ---------------------------------------------------------------------------------

    def token_lost(self, j: int) -> None:
        """Neighbour ``j``'s token has been gone for the grace period."""
        if j not in self.core.live or j in self.alive:
            return
        if j not in self.core.waiting_for and j in self.core.live and self.core.t >= 0 and not self.core.done:
            log.info("agent %d: neighbour %d is gone after its output of step %d: dropped from the next step",
                     self.me, j, self.core.t)
            self.loss_after_step.add(j)
            if self.core.partner == j:  # its reply will not come
                self.send(self.core.gossip_failed(time.monotonic(), "partner lost"))
            return
        log.warning("agent %d: neighbour %d is gone (liveliness lost) at step %d", self.me, j, self.core.t)
        self.lose(j)

    def lose(self, j: int) -> None:
        self.loss_due.pop(j, None)
        self.loss_after_step.discard(j)
        self.send(self.core.neighbour_lost(j, time.monotonic()))

    # -- outgoing -------------------------------------------------------------------------------

    def send(self, msgs: list[LockstepMessage]) -> None:
        for m in msgs:
            if isinstance(m, Output):
                self.io.put_output(m)
            elif isinstance(m, GossipRequest):
                slot = (m.t, m.round)
                self.gets[(*slot, m.target)] = False
                self.io.get(m, slot, self.gossip_timeout, block=True)
            elif isinstance(m, GossipReply):
                query = self.held.pop((m.t, m.round, m.target), None)
                if query is None:  # pragma: no cover - the core answers only requests it was given
                    log.warning("agent %d: no held query for the reply to %d at step %d", self.me, m.target, m.t)
                    continue
                self.io.answer(query, m)
            else:  # pragma: no cover
                raise TypeError(f"not a message: {m!r}")
