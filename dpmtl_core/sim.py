"""The in-process simulator: every agent's core in one process, messages delivered in memory.

It drives exactly the :class:`~dpmtl_core.agent_core.AgentCore` that the Zenoh runtime drives,
with the same messages, so for one scenario and seed both give identical step records
(docs/design.md D1). Delivery is a FIFO queue; the cores do not depend on the order of a step's events.

A step runs in phases over :class:`Shard` s, each holding some of the cores: ``start`` (every
core starts the step, and what stays inside the shard is delivered), ``deliver`` (messages from
other shards, and everything they cause inside this one) until no message crosses a shard, then
``finish`` (estimate and MILP, every core on its own). Because a step's result does not depend on
the order of its events, the phases give the records of one FIFO queue. :func:`lockstep` runs
them through a ``phase`` function: :func:`simulate` calls one shard of every core in this
process; :mod:`agents.pool` calls shards in worker processes, in parallel.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from dpmtl_core import feasibility
from dpmtl_core.agent_core import MESSAGE_COUNTS, AgentCore
from dpmtl_core.messages import Event, LockstepMessage, Output, StepRecord
from dpmtl_core.metrics import summarize
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup


@dataclass
class RunResult:
    """What a run produced: the step records (t-major, agent-minor), events and the summary."""

    scenario: Scenario
    records: list[StepRecord]
    events: list[Event]
    summary: dict[str, Any]
    messages: dict[str, int] = field(default_factory=dict)


def recipients(m: LockstepMessage, neighbours: Mapping[int, Iterable[int]]) -> Iterable[int]:
    """Who receives ``m``: an output the sender's neighbours, a gossip request or reply its target."""
    return neighbours[m.sender] if isinstance(m, Output) else (m.target,)


def deliver(cores: Mapping[int, AgentCore], messages: Iterable[LockstepMessage],
            on_message: Callable[[LockstepMessage], None] | None = None,
            neighbours: Mapping[int, Iterable[int]] | None = None) -> list[LockstepMessage]:
    """Deliver ``messages`` and every message they cause to ``cores``, first in first out (the
    in-process transport); returns the messages of these cores that also go to agents not among
    them (none when ``cores`` holds every agent). ``neighbours``: every agent's, by id (default:
    the cores' own, enough when every sender is among them)."""
    if neighbours is None:
        neighbours = {i: core.neighbours for i, core in cores.items()}
    queue: deque[LockstepMessage] = deque(messages)
    away: list[LockstepMessage] = []
    while queue:
        m = queue.popleft()
        if on_message is not None:
            on_message(m)
        crosses = False
        for j in recipients(m, neighbours):
            if j in cores:
                queue.extend(cores[j].receive(m).messages)
            else:
                crosses = True
        if crosses and m.sender in cores:
            away.append(m)
    return away


class Shard:
    """Some of a run's cores (``agents``: their ids), stepped in the phases of the module
    docstring. ``on_core(core)`` is called after each agent's step (in this process only)."""

    def __init__(self, scenario: Scenario, agents: Iterable[int], setup: Setup, strategy: str = "lp-first",
                 on_core: Callable[[AgentCore], None] | None = None) -> None:
        self.cores = {i: AgentCore(scenario, i, setup, strategy=strategy) for i in sorted(agents)}
        self._neighbours = {a.id: scenario.neighbours(a.id) for a in scenario.agents}
        self._on_core = on_core

    def start(self) -> list[LockstepMessage]:
        """Start the next step on every core and deliver what stays here; the rest, for other shards."""
        return deliver(self.cores, [m for core in self.cores.values() for m in core.start_step()],
                       neighbours=self._neighbours)

    def deliver(self, messages: Sequence[LockstepMessage]) -> list[LockstepMessage]:
        """Deliver other shards' ``messages`` to the cores here, and what they cause; what goes on."""
        return deliver(self.cores, messages, neighbours=self._neighbours)

    def finish(self) -> tuple[list[StepRecord], list[Event]]:
        """Finish the step on every core, in id order: its records and events."""
        records: list[StepRecord] = []
        events: list[Event] = []
        for i, core in self.cores.items():
            if not core.ready:
                raise RuntimeError(f"step {core.t}: agent {i} is still waiting for {sorted(core.waiting_for)}")
            records.append(core.finish_step())
            events.extend(core.take_events())
            explained = feasibility.event(core.plan, i, core.t)   # why an infeasible step had no plan
            if explained is not None:
                events.append(explained)
            if self._on_core is not None:
                self._on_core(core)
        return records, events

    def counts(self) -> dict[str, int]:
        """The message counts of the cores here, summed (:data:`MESSAGE_COUNTS`)."""
        return {k: sum(core.counts[k] for core in self.cores.values()) for k in MESSAGE_COUNTS}


#: ``phase(name, args)``: call :class:`Shard` method ``name`` on shard k with ``args[k]`` for
#: every k in ``args``, and return the results by k.
Phase = Callable[[str, Mapping[int, tuple]], Mapping[int, Any]]


def blocks(ids: Sequence[int], k: int) -> list[list[int]]:
    """``ids`` cut into ``min(k, len(ids))`` contiguous blocks of nearly equal size (the first
    ones one longer), so that neighbouring ids (a grid's rows) stay together."""
    k = max(1, min(k, len(ids)))
    size, extra = divmod(len(ids), k)
    out, at = [], 0
    for b in range(k):
        n = size + (b < extra)
        out.append(list(ids[at:at + n]))
        at += n
    return out


def lockstep(scenario: Scenario, shards: Sequence[Sequence[int]], phase: Phase,
             on_step: Callable[[int, list[StepRecord]], None] | None = None
             ) -> tuple[list[StepRecord], list[Event], dict[str, int]]:
    """Run every step of ``scenario`` over the shards (shard k holds the agents ``shards[k]``,
    in ascending blocks) through ``phase``: start, then deliver the messages that cross shards
    (each to the shards of its recipients) until none does, then finish. Returns the records
    (t-major, agent-minor), the events and the message counts, as one shard of every core gives."""
    owner = {i: k for k, ids in enumerate(shards) for i in ids}
    neighbours = {a.id: scenario.neighbours(a.id) for a in scenario.agents}
    every = {k: () for k in range(len(shards))}

    def route(out: Mapping[int, Sequence[LockstepMessage]]) -> dict[int, tuple]:
        inbox: dict[int, list[LockstepMessage]] = {}
        for k in sorted(out):
            for m in out[k]:
                for s in sorted({owner[j] for j in recipients(m, neighbours)} - {k}):
                    inbox.setdefault(s, []).append(m)
        return {s: (msgs,) for s, msgs in sorted(inbox.items())}

    records: list[StepRecord] = []
    events: list[Event] = []
    for t in range(scenario.steps):
        pending = route(phase("start", every))
        while pending:
            pending = route(phase("deliver", pending))
        done = phase("finish", every)
        step = [r for k in range(len(shards)) for r in done[k][0]]
        events += [e for k in range(len(shards)) for e in done[k][1]]
        records += step
        if on_step is not None:
            on_step(t, step)
    totals = phase("counts", every)
    counts = {key: sum(totals[k][key] for k in range(len(shards))) for key in MESSAGE_COUNTS}
    return records, events, counts


def simulate(scenario: Scenario, steps: int | None = None, seed: int | None = None,
             on_step: Callable[[int, list[StepRecord]], None] | None = None,
             strategy: str = "lp-first",
             on_core: Callable[[AgentCore], None] | None = None,
             setup: Setup | None = None) -> RunResult:
    """Run ``scenario`` (optionally with another length or seed) in this process.

    ``on_step(t, records)`` is called after every step, and ``on_core(core)`` after each agent's
    step with its core, for tools that look inside (``core.plan`` is the plan, and
    ``core.plan.problem`` the controller's problem, of that step); ``strategy`` is the
    controllers' solve strategy (:data:`dpmtl_core.controller.STRATEGIES`); ``setup`` the run's
    :class:`Setup` if already computed (for this scenario, length and seed), else
    :meth:`Setup.of` the scenario.
    """
    if steps is not None or seed is not None:
        scenario = scenario.with_run(steps=steps, seed=seed)
    start = time.perf_counter()
    setup = Setup.of(scenario) if setup is None else setup
    ids = [a.id for a in scenario.agents]
    shard = Shard(scenario, ids, setup, strategy, on_core)
    records, events, counts = lockstep(scenario, [ids], lambda name, args: {
        k: getattr(shard, name)(*a) for k, a in args.items()}, on_step)
    wall = time.perf_counter() - start
    return finish_run(scenario, records, events, counts, wall)


def finish_run(scenario: Scenario, records: list[StepRecord], events: list[Event], counts: dict[str, int],
               wall_s: float) -> RunResult:
    """The :class:`RunResult` of a lock-step run, its summary computed from the records."""
    return RunResult(scenario, records, events, summarize(scenario, records, events, counts, wall_s=wall_s), counts)
