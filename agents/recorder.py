"""The recorder: a Zenoh client that writes a run's truth stream to its run directory (docs/design.md §7, D10).

It serves the run's setup (:class:`dpmtl_core.setup.Setup`: the gossip design P, V, λ2 and the
error bound ρ, computed once in this process) on the queryable ``setup``: every agent asks for
it once the recorder's token is there, so every host runs with the same numbers bit for bit and
no agent solves the SDP. The same queryable answers a get with the parameter ``sync`` with an
empty reply once everything that arrived before it is handled: what a finished agent asks before
it closes (``agents.transport.Transport.sync``, docs/design.md D10). It holds the
``recorder/alive`` liveliness token (agents start only when it is present), subscribes to
``truth/*`` of the run, checks every payload with the wire protocol (a bad one is logged,
counted and dropped), and appends each step record and event to the run log as it arrives (one
flushed frame each, so a crash leaves a readable log). It watches the agents' liveliness tokens
to know who is gone. At the end it writes ``summary.json`` from the records with
:func:`dpmtl_core.metrics.summarize`, with the message counts the agents reported in their
``end`` events.

It is meant to live in the launcher's process (beside the embedded router) or in a test::

    rec = Recorder(scenario, run_id, endpoint, out_dir, on_step=progress, setup=setup).start()
    ...spawn the agent processes...
    rec.wait(timeout)            # True once every agent finished or is gone
    summary = rec.close()        # summary.json written; the dict returned

Threads: Zenoh callbacks only enqueue; one worker thread of the recorder does all the work and
calls ``on_step(t, records)`` (once per completed step, in step order, records sorted by agent)
and ``on_event(event)``; keep them short. ``wait``, ``close`` and the read-only properties may be
called from any thread.

When is an agent done? When its ``end`` event arrived (it is published after its last record), or
when it is *gone*: its liveliness token went away (or :meth:`Recorder.agent_exited` said its
process ended) and nothing brought it back within ``grace_s``. The grace is there because Zenoh
may deliver a token's deletion before the last messages its owner sent just before closing. It is
counted in arrival times: an agent is gone once something arrived ``grace_s`` after its token's
deletion (or the queue is empty by then), so a backlog in the recorder's queue, such as a flood of
malformed messages, cannot make it miss records that came in time.
A step is complete when every agent that is not gone (or finished before that step) sent its
record for it. Under load the grace can still be too short: a token's deletion can arrive ahead
of the data queued before it, and an agent that rejected a flood has queued hundreds of events.
So the launcher, once the recorder is done, waits for the ``end`` event of every agent whose
process exited with status 0, and of every agent on another host (whose exit it cannot see), until
each has sent it or has been silent (no token, no message) for a lease
(:meth:`Recorder.wait_for_ends`): records that come late are recorded all the same.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.protocol import KeyKind, ProtocolContext, ProtocolError
from agents.runlog import RunLogWriter, setup_header, write_summary
from dpmtl_core.setup import Setup
from dpmtl_core.messages import Event, StepRecord
from dpmtl_core.metrics import summarize
from dpmtl_core.scenario import Scenario

log = logging.getLogger("dpmtl.recorder")

#: Seconds between an agent's token going away and the recorder counting it as gone.
DEFAULT_GRACE_S = 1.0
#: The longest a waiting caller's thread sleeps between looks (s): signals run in between.
_WAKE_S = 0.2
_COUNTS = ("published", "gossip", "rejected")


class Recorder:
    """Records run ``run_id`` of ``scenario`` into ``out_dir`` (see the module docstring).

    ``connect``: the router's endpoint. ``out_dir``: the run directory (``runs/<run-id>/``); it
    must not hold a run log yet. ``on_step(t, records)``: called once per completed step;
    ``on_event(event)``: once per event received. ``config``: a Zenoh client config file instead
    of ``broker_config/agent.json5``. ``credentials``: the recorder's credential file in the secure
    profile (:mod:`agents.security`). ``fsync``: force every frame to disk. ``setup``: the
    run's setup to serve (and to describe in the run log's header); :meth:`Setup.of` the
    scenario when not given. ``clock``: the run's (``"wall"``: free-running agents, whose summary
    has the ``async`` section; an agent that is gone and comes back, restarted with ``--rejoin``,
    is recorded again). ``connect_timeout``: how long (s) :meth:`start` retries a router that does
    not answer yet (0: one attempt); ``connect_stop()`` True ends the retries (a signal came). ``view``: a live view (:class:`agents.live_view.LiveView`, ``--foxglove``)
    shown every completed step and every event; its methods only enqueue, so the worker stays cheap.
    """

    #: Run the truth subscriber's and the setup queryable's callbacks on the Zenoh thread that
    #: received them, so the worker sees them in arrival order and a sync answer means what it
    #: says (False: zenoh-python's default, each callback on a Python thread of its own, where a
    #: sync query can overtake the records before it: the path before, for the bench's
    #: side-by-side figures, ``benchmarks/bench_recorder.py``).
    in_order = True

    def __init__(self, scenario: Scenario, run_id: str, connect: str, out_dir: str | os.PathLike[str],
                 on_step: Callable[[int, list[StepRecord]], None] | None = None, *,
                 on_event: Callable[[Event], None] | None = None,
                 lease_ms: int = zenoh_io.DEFAULT_LEASE_MS, config: str | os.PathLike[str] | None = None,
                 credentials: str | os.PathLike[str] | None = None,
                 grace_s: float = DEFAULT_GRACE_S, fsync: bool = False, setup: Setup | None = None,
                 clock: str = "lockstep", connect_timeout: float = 0.0,
                 connect_stop: Callable[[], bool] | None = None, view: Any = None) -> None:
        self.scenario = scenario
        self.view = view
        self.clock = clock
        self.setup = setup
        self.run_id = P.validate_run_id(run_id)
        self.out_dir = Path(out_dir)
        self.on_step, self.on_event = on_step, on_event
        self.ctx = ProtocolContext.for_scenario(scenario)
        self.agents = tuple(range(1, scenario.n + 1))
        self._zconfig = zenoh_io.client_config(connect, lease_ms, config=config, credentials=credentials)
        self._connect, self._connect_timeout, self._connect_stop = connect, float(connect_timeout), connect_stop
        self._grace = float(grace_s)
        self._lease_s = lease_ms / 1000.0
        self._arrived = 0.0   # the arrival time of the item the worker handles (see _put)
        self._fsync = fsync
        self._inbox: queue.Queue[tuple[float, tuple[Any, ...]]] = queue.Queue()
        self._lock = threading.Lock()
        self._ended = threading.Condition(self._lock)   # notified on every truth message and token change
        self._heard: dict[int, float] = {}                # agent -> arrival time of its last truth message
        self._done = threading.Event()
        self._records: dict[tuple[int, int], StepRecord] = {}
        self._events: list[Event] = []
        self._ends: dict[int, dict[str, Any]] = {}
        self._alive: set[int] = set()
        self._seen: set[int] = set()
        self._gone: set[int] = set()
        self._gone_due: dict[int, float] = {}
        self._steps_done = 0
        self._bad_truth = 0
        self._write_error: OSError | None = None
        self._session: zenoh.Session | None = None
        self._writer: RunLogWriter | None = None
        self._thread: threading.Thread | None = None
        self._started_at: float | None = None
        self._done_at: float | None = None
        self._summary: dict[str, Any] | None = None

    # -- life cycle -----------------------------------------------------------------------------

    def start(self) -> "Recorder":
        """Write the run log's header, connect, subscribe, and show the recorder alive."""
        if self._started_at is not None:
            raise RuntimeError("the recorder was already started")
        sc = self.scenario
        if self.setup is None:
            self.setup = Setup.of(sc)
        reply = P.encode_setup(self.setup)
        self._writer = RunLogWriter(self.out_dir, ctx=self.ctx, seed=sc.seed, scenario=sc.resolved(),
                                    noise=sc.noise, transport="zenoh", fsync=self._fsync,
                                    setup=setup_header(self.setup, "served by the recorder"))
        self._started_at = time.perf_counter()
        try:
            self._session = session = zenoh_io.open_client(
                self._zconfig, self._connect, time.monotonic() + self._connect_timeout,
                f"recorder of run {self.run_id}", self._connect_stop)
        except BaseException:
            self._writer.close()
            raise
        put = self._put
        # The truth stream and the setup queryable in arrival order (:attr:`in_order`).
        ordered = lambda f: zenoh.handlers.Callback(f, indirect=not self.in_order)
        session.declare_subscriber(P.agent_wildcard(self.run_id, KeyKind.TRUTH),
                                   ordered(lambda s: put(("truth", str(s.key_expr), s.payload.to_bytes()))))
        session.liveliness().declare_subscriber(P.agent_wildcard(self.run_id, KeyKind.ALIVE),
                                                lambda s: put(("alive", str(s.key_expr), s.kind)), history=True)
        self._setup_reply = reply
        session.declare_queryable(P.setup_key(self.run_id), ordered(lambda q: put(("setup", q))))
        # Last: agents start when they see it, and by then the subscriptions above are declared.
        self._token = session.liveliness().declare_token(P.recorder_alive_key(self.run_id))
        self._thread = threading.Thread(target=self._work, name=f"dpmtl-recorder-{self.run_id}", daemon=True)
        self._thread.start()
        log.info("recorder of run %s: recording into %s", self.run_id, self.out_dir)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every agent finished or is gone (True), or ``timeout`` seconds (False)."""
        return self._done.wait(timeout)

    def wait_for_ends(self, agents: Iterable[int], timeout: float | None = None) -> bool:
        """Block until the ``end`` event of every agent in ``agents`` is recorded (True), or until
        each of them still without one is *silent* (False): its token is absent and nothing of it
        has arrived for one lease (the longest a link may hold what was handed to it before it
        counts as broken), counted from this call or its last message, whichever is later.
        ``timeout`` (s): return False then at the latest.

        For agents whose process exited with status 0: each published its records and then its end
        event before closing, on one key and so in order, and the grace may have counted it gone
        while they were still on the way (a backlog in the router under load). Its end arriving
        means every record it sent has arrived. For agents on other hosts, whose exit this process
        cannot see: one that still sends its records is running, even if its token was lost on the
        way here (a router of the mesh going away), so it is waited for as long as it is heard."""
        wanted = set(agents)
        start = time.monotonic()
        cap = math.inf if timeout is None else start + timeout
        with self._ended:
            while True:
                waiting = wanted - self._ends.keys()
                if not waiting:
                    return True
                now = time.monotonic()
                due = max((math.inf if a in self._alive else max(start, self._heard.get(a, start)) + self._lease_s)
                          for a in waiting)
                if min(due, cap) <= now:
                    return False
                # woken by every message and token change; at least every _WAKE_S, so that a
                # signal that reached another thread is handled (Ctrl-C) without waiting for one
                self._ended.wait(min(min(due, cap) - now, _WAKE_S))

    def agent_exited(self, agent: int, status: int | None = None) -> None:
        """Tell the recorder that agent ``agent``'s process ended (e.g. from the launcher): unless its
        ``end`` event arrives within the grace, it is gone. ``status`` 0: the agent published its
        ``end`` event before it exited, so it is on the way; the recorder waits for it up to one
        lease (its link's longest silence) instead of the grace."""
        self._put(("exited", int(agent), status))

    def close(self) -> dict[str, Any]:
        """Stop, close the session and the log, write ``summary.json``; return the summary.

        Whatever arrived before the session closed is recorded. Closing twice returns the same
        summary.
        """
        if self._summary is not None:
            return self._summary
        if self._thread is not None:
            self._put(("stop",))
            self._thread.join()
        if self._session is not None:
            self._session.close()
        while True:  # what came in between the worker's stop and the session's close
            try:
                self._arrived, item = self._inbox.get_nowait()
            except queue.Empty:
                break
            if item[0] != "stop":
                self._handle(item)
        self._advance()
        if self._writer is not None:
            self._writer.close()
        end = self._done_at if self._done_at is not None else time.perf_counter()
        wall = end - self._started_at if self._started_at is not None else None
        self._summary = self.summary(wall)
        if self._writer is not None:  # started: the run directory exists
            write_summary(self.out_dir, self._summary)
        return self._summary

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what it knows ----------------------------------------------------------------------------

    @property
    def records(self) -> list[StepRecord]:
        """The step records received so far, sorted by (t, agent)."""
        with self._lock:
            return [self._records[k] for k in sorted(self._records)]

    @property
    def events(self) -> list[Event]:
        """The events received so far, in arrival order."""
        with self._lock:
            return list(self._events)

    @property
    def alive(self) -> set[int]:
        """Agents whose liveliness token is present now."""
        with self._lock:
            return set(self._alive)

    def message_counts(self) -> dict[str, int]:
        """Messages of the run: outputs ``published`` and ``gossip`` requests sent, as the agents
        reported them in their ``end`` events, and ``rejected`` incoming messages (the agents'
        ``bad_message`` events)."""
        with self._lock:
            counts = {k: 0 for k in _COUNTS}
            for detail in self._ends.values():
                for k in ("published", "gossip"):
                    v = detail.get(k)
                    counts[k] += v if type(v) is int and v >= 0 else 0
            counts["rejected"] = sum(e.kind == "bad_message" for e in self._events)
            return counts

    def summary(self, wall_s: float | None = None) -> dict[str, Any]:
        """The run summary from what was recorded so far (:func:`dpmtl_core.metrics.summarize`)."""
        records, events, counts = self.records, self.events, self.message_counts()
        with self._lock:
            extra = {"agents_finished": sorted(self._ends), "agents_gone": sorted(self._gone - set(self._ends)),
                     "agents_missing": sorted(set(self.agents) - set(self._ends) - self._gone),
                     "bad_truth_messages": self._bad_truth}
        out = summarize(self.scenario, records, events, counts, wall_s=wall_s, clock=self.clock)
        out["recorder"] = extra
        return out

    # -- the worker ---------------------------------------------------------------------------------

    def _put(self, item: tuple[Any, ...]) -> None:
        """Enqueue ``item`` for the worker with its arrival time (the clock of the grace)."""
        self._inbox.put((time.monotonic(), item))

    def _work(self) -> None:
        while True:
            with self._lock:
                due = min(self._gone_due.values(), default=None)
            timeout = None if due is None else max(due - time.monotonic(), 0.0)
            try:
                self._arrived, item = self._inbox.get(timeout=timeout)
            except queue.Empty:
                self._arrived, item = time.monotonic(), None
            if item is not None and item[0] == "stop":
                return
            try:
                if item is not None:
                    self._handle(item)
                # what has arrived up to now: the item's arrival time while a backlog remains
                self._expire(self._arrived if self._inbox.qsize() else time.monotonic())
                self._advance()
            except OSError as e:  # the run log cannot be written (a full disk): said once, not per frame
                if self._write_error is None:
                    self._write_error = e
                    log.error("recorder of run %s: cannot write the run log in %s: %s; it holds what came "
                              "before", self.run_id, self.out_dir, e.strerror or e)
            except Exception:  # never let one bad item stop the recording
                log.exception("recorder of run %s: error while recording", self.run_id)

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == "truth":
            self._on_truth(item[1], item[2])
        elif kind == "alive":
            self._on_alive(item[1], item[2])
        elif kind == "setup":
            self._serve_setup(item[1])
        elif kind == "exited":
            agent, status = item[1], item[2]
            with self._lock:
                if agent in self.agents and agent not in self._ends:
                    due = self._arrived + (self._lease_s if status == 0 else self._grace)
                    self._gone_due[agent] = max(self._gone_due.get(agent, due), due)

    def _serve_setup(self, query: zenoh.Query) -> None:
        """The setup; or, for the sync parameter, an empty reply: this worker handles what
        arrived in order (the truth stream and this queryable enqueue from Zenoh's receiving
        thread), so everything the asking agent put before its get is recorded by now."""
        sync = P.SYNC_PARAMETER in query.parameters
        try:
            query.reply(P.setup_key(self.run_id), b"" if sync else self._setup_reply)
        except zenoh.ZError as e:  # the asking agent is already gone
            log.info("recorder of run %s: could not serve the setup: %s", self.run_id, e)
        finally:
            try:
                query.drop()
            except Exception:  # pragma: no cover - already finalized
                pass

    def _on_truth(self, key: str, payload: bytes) -> None:
        try:
            kind, agent = P.parse_key(self.run_id, key)
            if kind is not KeyKind.TRUTH:
                raise ProtocolError(f"{key!r} is not a truth key")
            item = P.decode_truth(agent, payload, self.ctx)
        except ProtocolError as e:
            with self._lock:
                self._bad_truth += 1
            log.warning("recorder of run %s: rejected a message on %s: %s", self.run_id, key, e.reason)
            return
        assert self._writer is not None
        with self._lock:
            self._heard[agent] = self._arrived
            self._ended.notify_all()
        if isinstance(item, StepRecord):
            slot = (item.t, item.agent)
            with self._lock:
                duplicate = slot in self._records
                if not duplicate:
                    self._records[slot] = item
            if duplicate:
                with self._lock:
                    self._bad_truth += 1
                log.warning("recorder of run %s: a second record of agent %d for step %d: dropped",
                            self.run_id, item.agent, item.t)
                return
            self._writer.append_step(item)
            return
        with self._lock:
            self._events.append(item)
            if item.kind == "end":
                self._ends[item.agent] = dict(item.detail)
                self._gone_due.pop(item.agent, None)
                self._ended.notify_all()
        self._writer.append_event(item)
        if item.kind in ("neighbour_lost", "barrier_timeout", "gossip_failed", "fallback"):
            log.info("recorder of run %s: %s of agent %d at step %d: %s", self.run_id, item.kind,
                     item.agent, item.t, item.detail)
        elif item.kind == "infeasible":   # why that fallback: the predicates that cannot hold
            log.info("recorder of run %s: %s", self.run_id, item.detail.get("message"))
        if self.view is not None:
            self.view.event(item)
        if self.on_event is not None:
            try:
                self.on_event(item)
            except Exception:
                log.exception("recorder of run %s: on_event failed", self.run_id)

    def _on_alive(self, key: str, kind: zenoh.SampleKind) -> None:
        try:
            what, agent = P.parse_key(self.run_id, key)
        except ProtocolError:
            return
        if what is not KeyKind.ALIVE or agent not in self.agents:
            return
        with self._lock:
            if kind == zenoh.SampleKind.PUT:
                self._alive.add(agent)
                self._seen.add(agent)
                self._gone_due.pop(agent, None)
                if agent in self._gone:
                    log.info("recorder of run %s: agent %d is back", self.run_id, agent)
                    if self.clock == "wall":   # restarted (--rejoin): its records come again
                        self._gone.discard(agent)
            else:
                self._alive.discard(agent)
                if agent not in self._ends:
                    self._gone_due.setdefault(agent, self._arrived + self._grace)
            self._ended.notify_all()

    def _expire(self, now: float) -> None:
        """Agents whose grace has passed by ``now`` (an arrival time, see the module docstring) are gone."""
        with self._lock:
            for agent, due in list(self._gone_due.items()):
                if now >= due:
                    del self._gone_due[agent]
                    if agent not in self._ends and agent not in self._gone:
                        self._gone.add(agent)
                        log.warning("recorder of run %s: agent %d is gone (after %d records)", self.run_id, agent,
                                    sum(1 for (_, a) in self._records if a == agent))

    def _advance(self) -> None:
        """Report completed steps in order; notice when every agent is done."""
        steps = self.scenario.steps
        while True:
            with self._lock:
                t = self._steps_done
                if t >= steps:
                    break
                present = [self._records.get((t, a)) for a in self.agents]
                over = all(r is not None or a in self._gone or a in self._ends
                           for a, r in zip(self.agents, present))
                if not over or all(r is None for r in present):
                    break
                self._steps_done = t + 1
            if self.view is not None:
                self.view.step(t, [r for r in present if r is not None])
            if self.on_step is not None:
                try:
                    self.on_step(t, [r for r in present if r is not None])
                except Exception:
                    log.exception("recorder of run %s: on_step failed", self.run_id)
        with self._lock:
            done = all(a in self._ends or a in self._gone for a in self.agents)
        if done and not self._done.is_set():
            self._done_at = time.perf_counter()
            self._done.set()
