"""The Zenoh edge of an agent process, shared by the lock-step and the free-running driver (docs/design.md D1, D8).

An agent process is a sans-IO core (:class:`~dpmtl_core.agent_base.AgentContract`) and a driver
around it: :mod:`agents.agent` drives the lock-step :class:`~dpmtl_core.agent_core.AgentCore`,
:mod:`agents.free_agent` the free-running :class:`~dpmtl_core.freerun.FreeCore`. Neither driver
inherits the other; both hold a :class:`Transport`, which does the Zenoh part:

* **declare**: the publishers on the agent's own ``agent/<i>/y`` and ``truth/<i>`` (BLOCK: a full
  transmit queue delays a put instead of dropping it), a subscriber on every graph neighbour's
  output key, a queryable on the agent's gossip key, liveliness subscribers (with history) on the
  agents' and the recorder's ``alive`` keys and, last, the agent's own liveliness token;
* **decode**: what arrives is checked by :mod:`agents.protocol`, with the driver's protocol's
  :class:`~agents.protocol.Codec` (a message of the other protocol is malformed here); a
  :class:`~agents.protocol.ProtocolError` becomes ``core.reject(reason, ...)`` (a ``bad_message``
  event, a logged line, a count), never an exception, and a malformed query is refused;
* **publish**: outputs (with a ROS 2 bridge, :mod:`agents.ros2`, also as a ROS 2 topic), the
  truth stream (step records and events, logged as they go), a gossip
  request as a ``get``, a reply on its query; **refuse** a query with an error reply;
* :func:`obtain_setup` and :func:`serve`: the run's setup from the recorder, and the life of the
  session around a driver.

Zenoh callbacks only put an event on the transport's ``inbox``, one small frozen dataclass per
kind (in the manner of h11's events): :class:`OutputArrived`, :class:`QueryArrived`,
:class:`ReplyArrived`, :class:`GetDone`, :class:`LivelinessChanged`. The driver's loop, on the
calling thread, takes them one at a time and dispatches them with ``match``. A gossip request's
reply and end carry the driver's ``slot`` for the exchange: ``(t, round)`` in the lock-step
driver, the exchange id ``xid`` in the free-running one.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Hashable, Iterable
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import zenoh

from agents.exits import EXIT_FAILED
from agents import protocol as P
from agents import zenoh_io
from agents.protocol import Codec, KeyKind, ProtocolContext, ProtocolError
from agents.ros2 import Bridge
from dpmtl_core import feasibility
from dpmtl_core.agent_base import AgentContract
from dpmtl_core.messages import Event, FreeOutput, FreeReply, FreeRequest, GossipReply, GossipRequest, Output, StepRecord
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

#: How long a finished agent waits for the recorder to confirm its last records (:meth:`Transport.sync`).
SYNC_TIMEOUT_S = 10.0
#: Beyond ``timeout``, for the get's end to come back from Zenoh.
SYNC_SLACK_S = 1.0

log = logging.getLogger("dpmtl.agent")

#: How long (s) after a liveliness token's deletion the loss is acted on: Zenoh may deliver a
#: token's deletion before messages its owner sent just before closing.
LOSS_GRACE_S = 0.25
#: Longest reason text put into a ``bad_message`` event or an error reply (reasons may quote received data).
MAX_REASON = 300
#: Modules a step does not need; the ``start`` event lists those the process had imported.
#: (scipy: half a second of every agent's start; only a swarm whose consensus product is sparse
#: needs scipy.sparse, and imports it when its core is built.)
HEAVY_MODULES = ("cvxpy", "scipy", "matplotlib")


# -- the inbox's events ------------------------------------------------------------------------

@dataclass(frozen=True)
class OutputArrived:
    """A sample on a neighbour's output key (not decoded yet)."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class QueryArrived:
    """A query on this agent's gossip key: a gossip request, to be decoded, answered or refused."""

    query: zenoh.Query


@dataclass(frozen=True)
class ReplyArrived:
    """A reply to the gossip request of exchange ``slot`` sent to agent ``target``."""

    slot: Hashable
    target: int
    reply: zenoh.Reply


@dataclass(frozen=True)
class GetDone:
    """The get of the gossip request of exchange ``slot`` to agent ``target`` has ended."""

    slot: Hashable
    target: int


@dataclass(frozen=True)
class LivelinessChanged:
    """A liveliness token (an agent's or the recorder's) appeared (PUT) or went away (DELETE)."""

    key: str
    kind: zenoh.SampleKind


InboxEvent = OutputArrived | QueryArrived | ReplyArrived | GetDone | LivelinessChanged


class SetupConflict(Exception):
    """The served setup and this agent's own (or two served ones) differ: the run cannot go on."""


class Transport:
    """Agent ``core.id``'s declarations on ``session`` for run ``run_id``, and what goes through
    them; incoming messages are decoded with ``codec``, the core's protocol's."""

    def __init__(self, session: zenoh.Session, core: AgentContract, run_id: str, scenario: Scenario,
                 codec: Codec, bridge: Bridge | None = None) -> None:
        self.session, self.core, self.run_id, self.codec = session, core, run_id, codec
        self.bridge = bridge   # agents.ros2.Bridge with --ros2-bridge: outputs also go out as a ROS 2 topic
        self.me = core.id
        self.ctx = ProtocolContext.for_scenario(scenario)
        self.neighbours = set(core.neighbours)
        self.inbox: queue.Queue[InboxEvent] = queue.Queue()
        self.entities: list[Any] = []
        self.token: Any = None

    # -- set-up and tear-down ---------------------------------------------------------------

    def declare(self) -> None:
        s, run, put = self.session, self.run_id, self.inbox.put
        # BLOCK: a full transmit queue delays a put instead of dropping it (Zenoh's default for
        # publications is DROP); every output and record matters to the lock-step run.
        block = zenoh.CongestionControl.BLOCK
        self.y_pub = s.declare_publisher(P.output_key(run, self.me), congestion_control=block)
        self.truth_pub = s.declare_publisher(P.truth_key(run, self.me), congestion_control=block)
        self.entities += [self.y_pub, self.truth_pub]
        for j in sorted(self.neighbours):
            self.entities.append(s.declare_subscriber(
                P.output_key(run, j), lambda sample: put(OutputArrived(str(sample.key_expr), sample.payload.to_bytes()))))
        self.entities.append(s.declare_queryable(P.gossip_key(run, self.me), lambda query: put(QueryArrived(query))))
        live = s.liveliness()

        def on_alive(sample: zenoh.Sample) -> None:
            put(LivelinessChanged(str(sample.key_expr), sample.kind))

        self.entities.append(live.declare_subscriber(P.agent_wildcard(run, KeyKind.ALIVE), on_alive, history=True))
        self.entities.append(live.declare_subscriber(P.recorder_alive_key(run), on_alive, history=True))
        self.token = live.declare_token(P.alive_key(run, self.me))

    def sync(self, timeout: float = SYNC_TIMEOUT_S) -> bool:
        """Wait until the recorder has everything this agent put before this call: a get on the
        setup key with the parameter ``sync``, which the recorder answers (empty) once it has
        handled what arrived before the query. The puts and the get leave on one session, at
        one priority, through the same routers, so they arrive in order. True when it answered
        within ``timeout`` s (False: no recorder, or none in time).

        Why: a session closed right after its last puts can lose what it still held queued (the
        last record and ``end`` event of an agent, seen under load on one router and on a mesh);
        so a finished agent asks this before it closes."""
        done, answered = threading.Event(), []
        handler = zenoh.handlers.Callback(lambda reply: answered.append(reply.ok is not None), done.set)
        try:
            self.session.get(f"{P.setup_key(self.run_id)}?{P.SYNC_PARAMETER}", handler, timeout=timeout,
                             congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as e:   # pragma: no cover - a broken session: nothing to wait for
            log.info("agent %d: cannot ask the recorder to confirm the last records: %s", self.me, e)
            return False
        done.wait(timeout + SYNC_SLACK_S)
        confirmed = any(answered)
        if not confirmed:
            log.info("agent %d: the recorder did not confirm the last records within %.1f s", self.me, timeout)
        return confirmed

    def close(self, pending: Iterable[zenoh.Query] = ()) -> None:
        """Drop the ``pending`` queries, then close the session (which undeclares everything)."""
        for query in pending:
            drop(query)
        try:
            self.session.close()  # undeclares everything (callbacks only enqueue: nothing to wait for)
        except zenoh.ZError as e:  # pragma: no cover - closing a broken session
            log.warning("agent %d: closing the session failed: %s", self.me, e)

    # -- incoming ---------------------------------------------------------------------------

    def decoded_output(self, key: str, payload: bytes) -> Output | FreeOutput | None:
        """The neighbour's output on ``key``, or None after rejecting it (logged and counted)."""
        try:
            kind, sender = P.parse_key(self.run_id, key)
            if kind is not KeyKind.OUTPUT or sender not in self.neighbours:
                raise ProtocolError(f"output on {key!r}, which is not a neighbour's output key")
            return self.codec.decode_output(sender, payload, self.ctx)
        except ProtocolError as e:
            self.reject(e.reason, "output", key)
            return None

    def decoded_request(self, query: zenoh.Query) -> GossipRequest | FreeRequest | None:
        """The gossip request a query carries, or None after rejecting it and refusing the query."""
        key = str(query.key_expr)
        try:
            kind, target = P.parse_key(self.run_id, key)
            if kind is not KeyKind.GOSSIP or target != self.me:
                raise ProtocolError(f"query on {key!r}, which is not this agent's gossip key")
            payload = query.payload.to_bytes() if query.payload is not None else b""
            return self.codec.decode_request(self.me, payload, self.ctx)
        except ProtocolError as e:
            self.reject(e.reason, "gossip_request", key)
            self.refuse(query, e.reason)
            return None

    def decoded_reply(self, target: int, sample: zenoh.Sample) -> GossipReply | FreeReply | None:
        """The gossip reply of ``target`` in ``sample``, or None after rejecting it."""
        key = str(sample.key_expr)
        try:
            kind, sender = P.parse_key(self.run_id, key)
            if kind is not KeyKind.GOSSIP or sender != target:
                raise ProtocolError(f"reply on {key!r} to a request sent to agent {target}")
            msg = self.codec.decode_reply(target, sample.payload.to_bytes(), self.ctx)
            if msg.target != self.me:
                raise ProtocolError(f"gossip_reply addressed to agent {msg.target}")
            return msg
        except ProtocolError as e:
            self.reject(e.reason, "gossip_reply", key)
            return None

    def liveliness(self, key: str) -> tuple[KeyKind, int | None] | None:
        """What a liveliness key names (the recorder's token, or agent j's); None (logged) if nothing."""
        try:
            return P.parse_key(self.run_id, key)
        except ProtocolError as e:
            log.info("agent %d: ignoring liveliness of %r: %s", self.me, key, e.reason)
            return None

    def reject(self, reason: str, kind: str, key: str) -> None:
        """A malformed message was dropped: a ``bad_message`` event (logged when published)."""
        self.core.reject(reason[:MAX_REASON], {"kind": kind, "key": key[:MAX_REASON]})

    # -- outgoing ---------------------------------------------------------------------------

    def put_output(self, msg: Output | FreeOutput) -> None:
        self.y_pub.put(P.encode(msg, self.ctx))
        if self.bridge is not None:
            self.bridge.publish(msg.t, msg.y)

    def answer(self, query: zenoh.Query, msg: GossipReply | FreeReply) -> None:
        """Reply to ``query`` with ``msg`` on this agent's gossip key, and finalize the query."""
        try:
            query.reply(P.gossip_key(self.run_id, self.me), P.encode(msg, self.ctx))
        finally:
            drop(query)

    def refuse(self, query: zenoh.Query, reason: str) -> None:
        """Answer ``query`` with an error and finalize it, so that its requester stops waiting."""
        try:
            query.reply_err(reason[:MAX_REASON].encode("utf-8"))
        except zenoh.ZError as e:  # pragma: no cover - the requester is already gone
            log.debug("agent %d: error reply failed: %s", self.me, e)
        drop(query)

    def get(self, msg: GossipRequest | FreeRequest, slot: Hashable, timeout: float, *, block: bool) -> None:
        """Send gossip request ``msg`` as a get on the target's gossip key: each reply comes back
        as :class:`ReplyArrived` and the get's end as :class:`GetDone`, both with ``slot``.
        ``block``: congestion control BLOCK (else Zenoh's default)."""
        put = self.inbox.put
        handler = zenoh.handlers.Callback(lambda reply: put(ReplyArrived(slot, msg.target, reply)),
                                          lambda: put(GetDone(slot, msg.target)))
        # No consolidation: the partner's reply is handled as soon as it arrives, not when every
        # matching queryable (in the default profile any client may declare one) has finished.
        extra = {"congestion_control": zenoh.CongestionControl.BLOCK} if block else {}
        self.session.get(P.gossip_key(self.run_id, msg.target), handler, payload=P.encode(msg, self.ctx),
                         timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE, **extra)

    def publish(self, item: StepRecord | Event) -> None:
        """Put a step record or an event on the truth key (never crash over one: log it)."""
        try:
            payload = P.encode(item, self.ctx)
        except ProtocolError as e:  # never crash over a record: log what could not go out
            log.error("agent %d: cannot publish %s: %s", self.me, type(item).__name__, e.reason)
            return
        self.truth_pub.put(payload)

    def publish_event(self, event: Event) -> None:
        """Publish ``event`` on the truth key, with a log line for those worth one."""
        if event.t < 0:  # events before step 0 (e.g. a bad message while waiting to start)
            event = dataclasses.replace(event, t=0)
        d = event.detail
        if event.kind == "barrier_timeout" and d.get("phase") == "step":
            log.warning("agent %d: step %d: no output from %s after %s s: treating them as lost",
                        self.me, event.t, d.get("missing"), d.get("waited_s"))
        elif event.kind == "gossip_failed":
            log.info("agent %d: step %d: gossip with %s given up (%s): publishing without an exchange",
                     self.me, event.t, d.get("partner"), d.get("reason"))
        elif event.kind == feasibility.EVENT:
            log.warning("%s", d.get("message"))
        elif event.kind == "bad_message":
            log.warning("agent %d: rejected %s%s at step %d: %s", self.me, d.get("kind", "message"),
                        f" on {d['key']}" if "key" in d else f" from {d['sender']}" if "sender" in d else "",
                        event.t, d.get("reason"))
        self.publish(event)

    def flush_events(self) -> None:
        """Publish the core's events since the last call."""
        for event in self.core.take_events():
            self.publish_event(event)


def drop(query: zenoh.Query) -> None:
    """Finalize ``query`` (its requester's get ends), whatever state it is in."""
    try:
        query.drop()
    except Exception:  # pragma: no cover - dropped twice
        pass


# -- the session around a driver ---------------------------------------------------------------

class Driver(Protocol):
    """What :func:`serve` runs: a driver with its core, its loop and its tear-down."""

    core: AgentContract

    def run(self) -> int: ...

    def shutdown(self) -> None: ...


def serve(zconfig: zenoh.Config, connect: str, scenario: Scenario, agent_id: int, run_id: str,
          setup_timeout: float, make_driver: Callable[[zenoh.Session, Setup, dict[str, Any]], Driver],
          own: Setup | None = None) -> int:
    """Open the session to the router at ``connect`` (retried until ``setup_timeout`` s after the
    process started: :func:`agents.zenoh_io.open_client`), obtain the run's setup (:func:`obtain_setup`),
    build the driver with ``make_driver(session, setup, info)``, run it and close the session on
    every path; the exit status. Shared by the lock-step and the free-running agent."""
    # A router started a moment after its agents is retried until the barrier time-out, counted
    # from the process's start (zenoh_io.open_client).
    until = time.monotonic() + setup_timeout - zenoh_io.process_age()
    try:
        session = zenoh_io.open_client(zconfig, connect, until, f"agent {agent_id}")
    except zenoh.ZError as e:
        log.error("agent %d: cannot connect to the router at %s: %s (retried for %g s from the process's "
                  "start: --barrier-timeout)", agent_id, connect, zenoh_io.error_reason(e), setup_timeout)
        return EXIT_FAILED
    driver = None
    try:
        try:
            got = obtain_setup(session, scenario, agent_id, run_id, setup_timeout, own)
        except SetupConflict as e:
            log.error("agent %d: %s", agent_id, e)
            return EXIT_FAILED
        if got is None:
            log.error("agent %d: the recorder of run %s is not alive after %.1f s; giving up",
                      agent_id, run_id, setup_timeout)
            return EXIT_FAILED
        setup, source, rejected = got
        driver = make_driver(session, setup, {"setup": source, "setup_digest": setup.digest()})
        for reason in rejected:
            driver.core.reject(reason[:MAX_REASON], {"kind": "setup", "key": P.setup_key(run_id)})
        return driver.run()
    finally:
        if driver is not None:
            driver.shutdown()
        else:
            session.close()


def obtain_setup(session: zenoh.Session, scenario: Scenario, agent_id: int, run_id: str, timeout: float,
                 own: Setup | None = None) -> tuple[Setup, str, list[str]] | None:
    """The setup agent ``agent_id`` runs with, where it came from (in words) and the reasons for
    which served setups were rejected; None if the recorder is not alive within ``timeout`` s.

    Waits for the recorder's token, then gets the setup it serves (within ``timeout``). ``own``:
    the agent's own setup (``setup_mode="compute"``), checked against the served one and used.
    Without ``own``, the served setup is used, or, if none valid is served, one computed here.
    SetupConflict if the served setup and ``own`` (or two served ones) differ.
    """
    alive: queue.Queue[zenoh.SampleKind] = queue.Queue()
    watch = session.liveliness().declare_subscriber(P.recorder_alive_key(run_id), lambda s: alive.put(s.kind),
                                                    history=True)
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if alive.get(timeout=max(deadline - time.monotonic(), 0.0)) == zenoh.SampleKind.PUT:
                    break
            except queue.Empty:
                return None
    finally:
        watch.undeclare()
    replies: queue.Queue[zenoh.Reply | None] = queue.Queue()
    key = P.setup_key(run_id)
    session.get(key, zenoh.handlers.Callback(replies.put, lambda: replies.put(None)), timeout=timeout,
                consolidation=zenoh.ConsolidationMode.NONE)
    served: dict[str, Setup] = {}
    rejected: list[str] = []
    end = time.monotonic() + timeout + LOSS_GRACE_S  # the get ends by itself; this only guards that
    while True:
        try:
            reply = replies.get(timeout=max(end - time.monotonic(), 0.0))
        except queue.Empty:
            break
        if reply is None:
            break
        if reply.ok is None:
            err = reply.err
            rejected.append("setup: error reply: " + (err.payload.to_bytes().decode("utf-8", "replace")[:MAX_REASON]
                                                        if err is not None else "?"))
            continue
        try:
            if str(reply.ok.key_expr) != key:
                raise ProtocolError(f"setup reply on {str(reply.ok.key_expr)!r}, not {key!r}")
            setup = P.decode_setup(reply.ok.payload.to_bytes(), scenario)
        except ProtocolError as e:
            rejected.append(e.reason)
            continue
        served.setdefault(setup.digest(), setup)
    for reason in rejected:
        log.warning("agent %d: rejected a served setup: %s", agent_id, reason)
    if len(served) > 1:
        raise SetupConflict(f"{len(served)} different setups are served for run {run_id}: "
                            f"is another recorder serving this run id?")
    theirs = next(iter(served.values()), None)
    if theirs is None:
        why = "the served setup was rejected" if rejected else "none served"
        if own is None:
            log.warning("agent %d: %s: computing the setup here", agent_id, why)
            own = Setup.of(scenario)
        return own, f"computed ({why})", rejected
    if own is None:
        return theirs, "served", rejected
    why = own.disagreement(theirs)
    if why is not None:
        raise SetupConflict(f"the setup computed here disagrees with the served one: {why}. "
                            f"Run without --setup compute to use the served setup.")
    return own, "computed, agrees with the served one", rejected


def dispatch(driver: Any, event: InboxEvent) -> None:
    """Hand an inbox event to the driver's handler of its kind (``on_output``, ``on_query``,
    ``on_reply``, ``on_get_done``, ``on_alive``): the one dispatch both agent drivers use."""
    match event:
        case OutputArrived(key, payload):
            driver.on_output(key, payload)
        case QueryArrived(query):
            driver.on_query(query)
        case ReplyArrived(slot, target, reply):
            driver.on_reply(slot, target, reply)
        case GetDone(slot, target):
            driver.on_get_done(slot, target)
        case LivelinessChanged(key, kind):
            driver.on_alive(key, kind)
        case _:  # pragma: no cover - only the transport puts events
            raise AssertionError(f"unknown inbox event {event!r}")
