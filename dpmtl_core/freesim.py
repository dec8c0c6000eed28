"""The discrete-event simulator of free-running agents, on virtual time (README: "Free-running agents").

It drives :class:`~dpmtl_core.freerun.FreeCore`, the core the Zenoh runtime drives with
``--clock wall``, through a virtual network drawn from the scenario's seed (``[network]``):

* **Clocks.** Agent i's clock reads (1 + r_i)(τ − o_i) at true time τ, with the rate error
  r_i ~ U(−drift, drift) and the start offset o_i ~ U(0, offset_s): its step k is due at true
  time o_i + kT/(1 + r_i).
* **Messages** take latency_s + jitter_s·U[0, 1) seconds, and each is lost with probability
  ``loss`` (an output to each neighbour separately). A declined request is answered by an error
  notice (as Zenoh's error reply), lost and delayed like a message.
* **Faults** (``[faults]``). A *stall* freezes the agent from its step ``at`` for ``periods``
  periods (SIGSTOP): what arrives meanwhile waits, and it catches up when it thaws. A *crash*
  kills it at step ``at`` (what arrives is lost) and starts a new core with the plant's state
  ``periods`` periods later (``--rejoin``). A *slow* agent's solves take a whole period for
  ``periods`` steps from ``at``, past the deadline. Neighbours count a frozen or dead agent as
  lost after ``lease_s`` of silence (its liveliness token expiring) and as back when it is.
* Solves take no virtual time (except *slow* ones), so a run is reproducible: the same scenario
  and seed give the same records, bit for bit.

Events happen in order of (time, then the order they were scheduled); ties are broken the same
way in every run.
"""

from __future__ import annotations

import heapq
import itertools
import time
from typing import Any, Callable

import numpy as np

from dpmtl_core import seeding
from dpmtl_core.setup import Setup
from dpmtl_core.free_bound import FreeBound, certificate_summary, free_rho
from dpmtl_core.freerun import FreeCore, Plant
from dpmtl_core.messages import Event, FreeMessage, FreeOutput, FreeRequest, StepRecord
from dpmtl_core.metrics import summarize
from dpmtl_core.scenario import Scenario
from dpmtl_core.sim import RunResult

# Priorities at equal times: faults first (a stall due at a tick freezes the agent before it),
# then deliveries, then deadlines.
_FAULT, _DELIVER, _DEADLINE = 0, 1, 2


class _Network:
    """The run's virtual time: the event queue, the clocks and the agents' states."""

    def __init__(self, scenario: Scenario, setup: Setup, strategy: str, bound: FreeBound | None = None) -> None:
        self.sc, self.setup, self.strategy = scenario, setup, strategy
        self.bound = free_rho(scenario, setup.design.P, setup.design.lambda2) if bound is None else bound
        n = scenario.n
        self.rng = seeding.generator(scenario.seed, "network")
        self.rate = 1.0 + self.rng.uniform(-scenario.drift, scenario.drift, n) if scenario.drift else np.ones(n)
        self.offset = self.rng.uniform(0.0, scenario.offset_s, n) if scenario.offset_s else np.zeros(n)
        self.cores: dict[int, FreeCore | None] = {
            a.id: FreeCore(scenario, a.id, setup, strategy=strategy, bound=self.bound) for a in scenario.agents}
        self.frozen: dict[int, list[tuple]] = {}         # agent -> what arrived while frozen
        self.plants: dict[int, Plant] = {}               # a crashed agent's robot, until it rejoins
        self.version = dict.fromkeys(self.cores, 0)       # invalidates a scheduled deadline
        self.queue: list[tuple] = []
        self.now = 0.0                                   # the true time of the event being handled
        self.seq = itertools.count()
        self.records: list[StepRecord] = []
        self.events: list[Event] = []
        self.stats: dict[int, list[dict[str, Any]]] = {a: [] for a in self.cores}
        self.sent = self.lost = 0
        self.slow: set[tuple[int, int]] = {(a, k) for a, at, p in scenario.slow for k in range(at, at + p)}

    # -- clocks -------------------------------------------------------------------------------

    def local(self, i: int, tau: float) -> float:
        return (tau - self.offset[i - 1]) * self.rate[i - 1]

    def true(self, i: int, local: float) -> float:
        return self.offset[i - 1] + local / self.rate[i - 1]

    def step_time(self, i: int, k: int) -> float:
        """True time at which agent i's step k is due."""
        return self.true(i, k * self.sc.period_s)

    # -- the queue ----------------------------------------------------------------------------

    def push(self, tau: float, prio: int, kind: str, *data: Any) -> None:
        heapq.heappush(self.queue, (tau, prio, next(self.seq), kind, data))

    def schedule(self, i: int) -> None:
        core = self.cores[i]
        if core is None or i in self.frozen:
            return
        self.version[i] += 1
        due = core.next_deadline()
        if due is not None:   # a deadline passed while frozen or dead is due now
            self.push(max(self.true(i, due), self.now), _DEADLINE, "deadline", i, self.version[i], due)

    def send(self, i: int, tau: float, msgs: list[FreeMessage]) -> None:
        for m in msgs:
            for j in self.sc.neighbours(i) if isinstance(m, FreeOutput) else (m.target,):
                self.transmit(tau, ("message", j, m))

    def transmit(self, tau: float, item: tuple) -> None:
        self.sent += 1
        if self.sc.loss and self.rng.random() < self.sc.loss:
            self.lost += 1
            return
        delay = self.sc.latency_s + (self.sc.jitter_s * self.rng.random() if self.sc.jitter_s else 0.0)
        self.push(tau + delay, _DELIVER, *item)

    # -- what happens ---------------------------------------------------------------------------

    def run(self) -> None:
        self.start()
        self.advance()
        self.finish()

    def start(self) -> None:
        for i in self.cores:
            self.schedule(i)
        for a, at, periods in self.sc.stalls:
            self.push(self.step_time(a, at), _FAULT, "freeze", a)
            self.push(self.step_time(a, at + periods), _FAULT, "thaw", a)
        for a, at, periods in self.sc.crashes:
            self.push(self.step_time(a, at), _FAULT, "crash", a)
            self.push(self.step_time(a, at + periods), _FAULT, "rejoin", a)

    def advance(self, until: float | None = None) -> None:
        """Handle the events in time order until the run is over, or those due by true time ``until``."""
        while self.queue and self._running():
            if until is not None and self.queue[0][0] > until:
                break
            tau, _, _, kind, data = heapq.heappop(self.queue)
            self.now = tau
            getattr(self, "on_" + kind)(tau, *data)

    def finish(self) -> None:
        for i, core in self.cores.items():
            if core is not None:
                self.stats[i].append(core.stats())
                self.events.append(Event("end", i, core.t, core.stats()))

    def _running(self) -> bool:
        """Some agent is not done (a dead one counts as not done: it will rejoin)."""
        for c in self.cores.values():
            if c is None or not c.done:
                return True
        return False

    def on_deadline(self, tau: float, i: int, version: int, due: float) -> None:
        core = self.cores[i]
        if core is None or version != self.version[i] or i in self.frozen:
            return
        now = max(self.local(i, tau), due)    # the clock's round trip may fall short of it by an ulp
        self.send(i, tau, core.on_deadline(now))
        if core.solving:
            k = core.t
            core.solve()
            took = self.sc.period_s if (i, k) in self.slow else 0.0
            done = tau + took / self.rate[i - 1]
            self.records.extend(core.finish_tick(now + took))
            if took:   # busy until the solve ends: the rest of its deadlines wait
                self.version[i] += 1
                self.push(done, _DEADLINE, "deadline", i, self.version[i], now + took)
                self.collect(i)
                return
            self.send(i, tau, core.on_deadline(now))
        self.collect(i)
        self.schedule(i)

    def on_message(self, tau: float, j: int, m: FreeMessage) -> None:
        core = self.cores[j]
        if core is None:
            return                      # dead: lost
        if j in self.frozen:
            self.frozen[j].append(("message", j, m))
            return
        got = core.receive(m, self.local(j, tau))
        self.send(j, tau, got.messages)
        if got.declined and isinstance(m, FreeRequest):
            self.transmit(tau, ("declined", m.sender, j, m.xid))
        self.collect(j)
        self.schedule(j)

    def on_declined(self, tau: float, i: int, partner: int, xid: int) -> None:
        core = self.cores[i]
        if core is None or i in self.frozen:
            return
        self.send(i, tau, core.exchange_failed(partner, xid, self.local(i, tau), "declined"))
        self.collect(i)
        self.schedule(i)

    def on_freeze(self, tau: float, a: int) -> None:
        self.frozen[a] = []
        self.version[a] += 1      # its scheduled deadline waits for the thaw
        self.push(tau + self.sc.lease_s, _FAULT, "expire", a, self.version[a])

    def on_thaw(self, tau: float, a: int) -> None:
        waiting = self.frozen.pop(a)
        self.back(tau, a)
        for item in waiting:            # what arrived, in the order it arrived
            self.push(tau, _DELIVER, *item)
        self.schedule(a)

    def on_crash(self, tau: float, a: int) -> None:
        core = self.cores[a]
        self.plants[a] = core.plant()
        self.stats[a].append(core.stats())
        self.events.append(Event("end", a, core.t, {**core.stats(), "crashed": True}))
        self.events.extend(core.take_events())
        self.cores[a] = None
        self.version[a] += 1
        self.push(tau + self.sc.lease_s, _FAULT, "expire", a, self.version[a])

    def on_rejoin(self, tau: float, a: int) -> None:
        plant: Plant = self.plants.pop(a)   # the host's clock went on: step k is still due at kT
        self.cores[a] = FreeCore(self.sc, a, self.setup, strategy=self.strategy, rejoin=plant, bound=self.bound)
        self.back(tau, a)
        self.schedule(a)

    def on_expire(self, tau: float, a: int, version: int) -> None:
        if version != self.version[a] or (self.cores[a] is not None and a not in self.frozen):
            return
        for j in self.sc.neighbours(a):
            core = self.cores[j]
            if core is not None and j not in self.frozen:
                self.send(j, tau, core.neighbour_lost(a, self.local(j, tau)))
                self.collect(j)
                self.schedule(j)

    def back(self, tau: float, a: int) -> None:
        for j in self.sc.neighbours(a):
            self.push(tau + self.sc.latency_s, _DELIVER, "token", j, a)

    def on_token(self, tau: float, j: int, a: int) -> None:
        core = self.cores[j]
        if core is None:
            return
        if j in self.frozen:
            self.frozen[j].append(("token", j, a))
            return
        core.neighbour_back(a, self.local(j, tau))
        self.collect(j)
        self.schedule(j)

    def virtual_zeta(self) -> np.ndarray:
        """ζ of every agent with the exchanges its asker committed applied although the partner
        has not heard yet (n, d): the serialised process of docs/theory.md §13, step 1, whose
        Σ ζ is Σ z. Read between events, e.g. after :meth:`run` with ``until``."""
        out = []
        for i, core in self.cores.items():
            zeta = core.estimator.zeta.copy()
            for asker, w in core._waiting.items():
                other = self.cores[asker]
                if other is not None and other._decided.get(i, [-1, -1])[1] == w.xid:
                    zeta = zeta + w.weight * (w.theirs - w.own)
            out.append(zeta)
        return np.array(out)

    def collect(self, i: int) -> None:
        core = self.cores[i]
        if core is not None:
            self.events.extend(core.take_events())


def simulate_free(scenario: Scenario, steps: int | None = None, seed: int | None = None,
                  strategy: str = "lp-first", setup: Setup | None = None,
                  on_step: Callable[[int, list[StepRecord]], None] | None = None,
                  bound: FreeBound | None = None, on_ready: Callable[[], None] | None = None) -> RunResult:
    """Run ``scenario`` free-running on virtual time (optionally with another length or seed);
    the summary has the ``async`` section (:func:`dpmtl_core.metrics.async_summary`), with the
    certificate's figures of :func:`dpmtl_core.free_bound.certificate_summary`. ``bound``: ρ_free
    if already computed for this scenario (:func:`dpmtl_core.free_bound.free_rho`); ``on_ready()``
    is called once the agents' cores are built, before the first event (for a bench that
    measures the setup apart from the steps)."""
    if steps is not None or seed is not None:
        scenario = scenario.with_run(steps=steps, seed=seed)
    start = time.perf_counter()
    setup = Setup.of(scenario) if setup is None else setup
    net = _Network(scenario, setup, strategy, bound)
    if on_ready is not None:
        on_ready()
    if on_step is None:
        net.run()
    else:
        _run_reporting(net, on_step)
    records = sorted(net.records, key=lambda r: (r.t, r.agent))
    counts = {k: sum(s.get(k, 0) for st in net.stats.values() for s in st) for k in ("published", "gossip", "rejected")}
    summary = summarize(scenario, records, net.events, counts, wall_s=time.perf_counter() - start, clock="virtual")
    summary["async"]["messages_sent"], summary["async"]["messages_lost"] = net.sent, net.lost
    summary["async"].update(certificate_summary(records, net.events))
    summary["async"]["certificate"] = certificate_text(net.bound)
    return RunResult(scenario, records, net.events, summary, counts)


def _run_reporting(net: _Network, on_step: Callable[[int, list[StepRecord]], None]) -> None:
    """:meth:`_Network.run`, calling ``on_step(t, records)`` as the run goes (step order, records
    sorted by agent), as soon as no agent can add a record of step t any more: every agent has
    begun a later step (a crashed one counts at the step it crashed in: when it rejoins it
    records the steps it missed). The events are handled in the same order as by ``run``, so
    the records are the same; an exception of ``on_step`` (Ctrl-C) stops the run there, after
    the steps reported."""
    steps = net.sc.steps
    last = {i: -1 for i in net.cores}     # the last step each agent began
    pending: dict[int, list[StepRecord]] = {}
    seen = reported = 0

    def report(upto: int) -> None:
        nonlocal seen, reported
        for r in net.records[seen:]:
            pending.setdefault(r.t, []).append(r)
        seen = len(net.records)
        while reported < min(upto, steps):
            on_step(reported, sorted(pending.pop(reported, []), key=lambda r: r.agent))
            reported += 1

    net.start()
    while net.queue and net._running():
        net.advance(until=net.queue[0][0])   # every event due at the head's time
        for i, core in net.cores.items():
            if core is not None:
                last[i] = steps if core.done else core.t
        report(min(last.values()))
    net.finish()
    report(steps)


def certificate_text(bound: FreeBound) -> str:
    """What ``summary["async"]["certificate"]`` says for a run with ``bound``."""
    b = bound.block
    return (f"free-running bound rho_free (docs/theory.md section 13): E|y|^2 contracts by {b.c:.4g} every "
            f"{b.h:.3g} s (quiet window {b.quiet:.3g} s), decisions sent {b.copies}x, chance of a lost decision "
            f"{b.budget:.2g} charged to 1 - gamma_min; a tick is certified only where the bound's local conditions "
            "hold (uncertified: counts by reason)")


__all__ = ["certificate_text", "simulate_free"]
