"""The free-running agent process: a :class:`~dpmtl_core.freerun.FreeCore` over Zenoh on the wall clock.

``python -m agents ... --clock wall --start-at T0`` calls :func:`run_free_agent` (``launch.py
--clock wall`` passes the flags). Keys, declarations and the setup are the lock-step agent's
(:mod:`agents.agent`): both drivers hold an :class:`agents.transport.Transport` (declarations,
decoding, publishing, the setup), and neither inherits the other. What differs:

* **Messages.** The free-running protocol's (:class:`~dpmtl_core.messages.FreeOutput`,
  :class:`~dpmtl_core.messages.FreeRequest`, :class:`~dpmtl_core.messages.FreeReply`), decoded
  with :data:`agents.protocol.FREE_RUNNING`: a lock-step message is malformed here.

* **Clock.** The core's clock is ``time.time()``, the host's wall clock (NTP keeps hosts
  together; network namespaces share one). Step k is due at ``T0 + k·T``, ``T0`` chosen by the
  launcher, so every agent, and a restarted one, agrees on when a step is. No start barrier: the
  agent waits for the recorder (the setup, and someone to record), then ticks whether its
  neighbours are there or not.
* **A tick.** The output goes out first; then the solve, timed on the same clock, and
  ``finish_tick`` decides whether it met its deadline. The step's records (with those of steps
  the agent did not run) go on the truth key, and the plant (:class:`~dpmtl_core.freerun.Plant`)
  is written to ``plant_file``: the robot's state, which outlives the process.
* **Gossip.** A request is a ``get`` on the partner's gossip key with the exchange time-out; a
  get that ends without a reply the core took is ``core.exchange_failed`` (the core ignores it
  when the exchange is already decided). An incoming query is answered at once: the reply, or an
  error reply ``declined`` (in an exchange) or with the reason it was refused.
* **Liveliness.** A neighbour's token gone for :data:`~agents.transport.LOSS_GRACE_S` is
  ``core.neighbour_lost``; its token back is ``core.neighbour_back``: a lost neighbour is used
  again when it is back, nobody is dropped for being slow.
* **No recorder, no run.** The recorder's token gone for :data:`~agents.transport.LOSS_GRACE_S`
  (at once when its process dies, about one lease when it hangs) ends the agent: nobody records
  its steps any more. It logs why and exits with status 1 (:data:`~agents.exits.EXIT_FAILED`), as
  a lock-step agent does.
* **Rejoin.** With ``rejoin`` (the plant read from ``plant_file`` by ``python -m agents
  --rejoin``) the agent builds its core from it (fresh filter, the missed steps caught up with
  the plant's shifted plan).

* **Certificate.** The core is the simulator's, so it builds its controller with ρ_free and
  certifies a tick only where the bound's local conditions hold (docs/theory.md §13). It measures
  round trips and output stamps on this clock. Over Zenoh the real network must stay within the
  scenario's declared ``network.latency_s``, ``jitter_s``, ``offset_s`` and ``drift``, and a reply
  held up behind the partner's solve counts as a slow one. With the defaults (0), the first
  exchange that takes any time ends the certificate for the process.

The ``end`` event's detail is the core's :meth:`~dpmtl_core.freerun.FreeCore.stats` (with its
``certified`` and ``uncertified`` counts). After it, as the lock-step driver, the agent waits
until the recorder has confirmed its last records (``Transport.sync``) before it closes.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import sys
import time
from pathlib import Path
from typing import Any, Callable

import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.agent import DEFAULT_BARRIER_TIMEOUT_S
from agents.protocol import KeyKind
from agents.runlog import atomic
from agents.exits import EXIT_FAILED, EXIT_OK
from agents.transport import (HEAVY_MODULES, LOSS_GRACE_S, InboxEvent, Transport, dispatch,
                              serve)
from dpmtl_core.freerun import FreeCore, Plant
from dpmtl_core.messages import Event, FreeMessage, FreeOutput, FreeRequest
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

log = logging.getLogger("dpmtl.agent")


def run_free_agent(scenario: Scenario, agent_id: int, run_id: str, connect: str, *, start_at: float,
                   plant_file: str | os.PathLike[str], rejoin: Plant | None = None,
                   config: str | os.PathLike[str] | None = None,
                   credentials: str | os.PathLike[str] | None = None,
                   lease_ms: int = zenoh_io.DEFAULT_LEASE_MS, setup_timeout: float = DEFAULT_BARRIER_TIMEOUT_S,
                   strategy: str = "lp-first", clock: Callable[[], float] = time.time) -> int:
    """Run agent ``agent_id`` free-running, step 0 due at ``start_at`` (``time.time()``), until
    its last step (``rejoin``: the plant of the killed process, to restart from); return the exit
    status (0: done). ``clock``: the wall clock the agent reads (:func:`jumped_clock` for a
    simulated jump). See the module docstring."""
    if not 1 <= agent_id <= scenario.n:
        raise ValueError(f"agent id {agent_id} is not in 1..{scenario.n}")
    P.validate_run_id(run_id)
    zconfig = zenoh_io.client_config(connect, lease_ms, config=config, credentials=credentials)

    def make_driver(session: zenoh.Session, setup: Setup, info: dict[str, Any]) -> FreeDriver:
        core = FreeCore(scenario, agent_id, setup, start=start_at, strategy=strategy, rejoin=rejoin)
        info = {**info, "clock": "wall", "start_at": start_at, "rejoin": rejoin is not None}
        return FreeDriver(session, core, run_id, Path(plant_file), info, clock)

    return serve(zconfig, connect, scenario, agent_id, run_id, setup_timeout, make_driver)


def jumped_clock(at: float, by: float) -> Callable[[], float]:
    """``time.time()``, but from ``at`` (seconds since the epoch) on it reads ``by`` seconds later
    (earlier if negative): a wall-clock jump on one host, for the fault bench and the tests
    (``python -m agents --test-clock-jump``), without changing the system clock."""
    def now() -> float:
        t = time.time()
        return t + by if t >= at else t
    return now


class FreeDriver:
    """The loop of one free-running agent process (see the module docstring), over a :class:`Transport`."""

    def __init__(self, session: zenoh.Session, core: FreeCore, run: str, plant_file: Path,
                 setup_info: dict[str, Any], clock: Callable[[], float] = time.time) -> None:
        self.core, self.run_id = core, run
        self.now = clock
        self.io = Transport(session, core, run, core.sc, P.FREE_RUNNING)
        self.setup_info = setup_info
        self.me = core.id
        self.sc = core.sc
        self.neighbours = set(core.neighbours)
        self.plant_file = plant_file
        self.alive: set[int] = set()           # neighbours whose token is present
        self.recorder_alive = False
        self.recorder_due: float | None = None  # when the recorder's token's deletion takes effect
        self.loss_due: dict[int, float] = {}    # neighbour -> when its token's deletion takes effect

    def shutdown(self) -> None:
        self.io.close()     # queries are answered as they come: none is held

    def run(self) -> int:
        self.io.declare()
        heavy = [m for m in HEAVY_MODULES if m in sys.modules]
        self.io.publish_event(Event("start", self.me, max(self.core.t, 0), {
            "neighbours": sorted(self.neighbours), "pid": os.getpid(), "noise": self.sc.noise,
            **self.setup_info, "heavy_imports": heavy}))
        log.info("agent %d: free-running on run %s, period %.3g s, step 0 at %.3f (in %.2f s)", self.me,
                 self.run_id, self.core.period, self.core.start, self.core.start - self.now())
        core = self.core
        while not core.done:
            self.take_queued()
            now = self.now()
            due = min([core.next_deadline(), *self.loss_due.values(),
                       *([self.recorder_due] if self.recorder_due is not None else [])])
            if due <= now:
                if self.recorder_due is not None and now >= self.recorder_due:
                    log.error("agent %d: the recorder of run %s is gone (its liveliness token went away): "
                              "nobody records this run; stopping at step %d", self.me, self.run_id, core.t)
                    return EXIT_FAILED
                self.expire_losses(now)
                self.send(core.on_deadline(now))
                if core.solving:
                    core.solve()
                    for record in core.finish_tick(self.now()):
                        self.io.publish(record)
                    with atomic(self.plant_file) as tmp:
                        tmp.write_text(json.dumps(core.plant().to_wire()), encoding="utf-8")
                self.io.flush_events()
                continue
            try:
                event = self.io.inbox.get(timeout=due - now)
            except queue.Empty:
                continue
            self.handle(event)
            self.io.flush_events()
        self.io.publish_event(Event("end", self.me, core.t, core.stats()))
        if self.recorder_alive:
            self.io.sync()       # the last record and the end are recorded before the session closes
        log.info("agent %d: finished %d steps (%s)", self.me, self.sc.steps,
                 ", ".join(f"{k} {v}" for k, v in core.stats().items() if k not in ("ages", "uncertified")))
        return EXIT_OK

    def take_queued(self) -> None:
        """Handle the events already in the inbox, before any deadline that is due: an agent behind
        its deadlines (solves longer than the period) still hears, once per tick, what happened
        meanwhile, such as the recorder's token going away. Only what is queued now, so a flood
        cannot hold its deadlines up."""
        for _ in range(self.io.inbox.qsize()):
            try:
                event = self.io.inbox.get_nowait()
            except queue.Empty:
                break
            self.handle(event)
        self.io.flush_events()

    def expire_losses(self, now: float) -> None:
        for j, due in sorted(self.loss_due.items()):
            if now >= due:
                del self.loss_due[j]
                if j not in self.alive:
                    log.warning("agent %d: neighbour %d is gone (liveliness lost) at step %d", self.me, j, self.core.t)
                    self.send(self.core.neighbour_lost(j, now))

    # -- incoming -------------------------------------------------------------------------------

    def handle(self, event: InboxEvent) -> None:
        dispatch(self, event)

    def on_output(self, key: str, payload: bytes) -> None:
        msg = self.io.decoded_output(key, payload)
        if msg is not None:
            self.send(self.core.receive(msg, self.now()).messages)

    def on_query(self, query: zenoh.Query) -> None:
        msg = self.io.decoded_request(query)
        if msg is None:
            return
        got = self.core.receive(msg, self.now())
        if got.messages:
            self.io.answer(query, got.messages[0])
        else:
            self.io.refuse(query, "declined: in an exchange" if got.declined else got.refusal or "not taken")

    def on_reply(self, xid: int, target: int, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return      # declined or refused: the get's end aborts the exchange
        msg = self.io.decoded_reply(target, reply.ok)
        if msg is not None:
            self.send(self.core.receive(msg, self.now()).messages)   # the decision, repeated at once

    def on_get_done(self, xid: int, target: int) -> None:
        self.send(self.core.exchange_failed(target, xid, self.now(), "no reply"))

    def on_alive(self, key: str, kind: zenoh.SampleKind) -> None:
        named = self.io.liveliness(key)
        if named is None:
            return
        what, agent = named
        if what is KeyKind.RECORDER_ALIVE:
            self.recorder_alive = kind == zenoh.SampleKind.PUT
            if self.recorder_alive:
                self.recorder_due = None
            elif self.recorder_due is None:
                log.warning("agent %d: the recorder's token went away", self.me)
                self.recorder_due = time.time() + LOSS_GRACE_S
            return
        if agent not in self.neighbours:
            return
        if kind == zenoh.SampleKind.PUT:
            self.alive.add(agent)
            self.loss_due.pop(agent, None)
            if agent not in self.core.live:
                log.info("agent %d: neighbour %d is back", self.me, agent)
                self.send(self.core.neighbour_back(agent, self.now()))
        else:
            self.alive.discard(agent)
            self.loss_due.setdefault(agent, self.now() + LOSS_GRACE_S)

    # -- outgoing -------------------------------------------------------------------------------

    def send(self, msgs: list[FreeMessage]) -> None:
        for m in msgs:
            if isinstance(m, FreeOutput):
                self.io.put_output(m)
            elif isinstance(m, FreeRequest):
                self.io.get(m, m.xid, self.sc.exchange_timeout, block=False)
            else:  # pragma: no cover - replies are sent in on_query
                raise TypeError(f"not a message to send here: {m!r}")
