"""The in-process simulator: every agent's core in one process, messages delivered in memory.

It drives exactly the :class:`~dpmtl_core.agent_core.AgentCore` that the Zenoh runtime drives,
with the same messages, so for one scenario and seed both give identical step records
(docs/design.md D1). Delivery is a FIFO queue; the cores do not depend on the order of a step's events.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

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


def deliver(cores: dict[int, AgentCore], messages: Iterable[LockstepMessage],
            on_message: Callable[[LockstepMessage], None] | None = None) -> None:
    """Deliver ``messages`` and every message they cause, first in first out (the in-process
    transport): an output to the sender's neighbours, a gossip request or reply to its target."""
    queue: deque[LockstepMessage] = deque(messages)
    while queue:
        m = queue.popleft()
        if on_message is not None:
            on_message(m)
        for j in cores[m.sender].neighbours if isinstance(m, Output) else (m.target,):
            queue.extend(cores[j].receive(m).messages)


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
    cores = {a.id: AgentCore(scenario, a.id, setup, strategy=strategy) for a in scenario.agents}
    records: list[StepRecord] = []
    events: list[Event] = []
    for t in range(scenario.steps):
        deliver(cores, [m for core in cores.values() for m in core.start_step()])
        step = []
        for i, core in cores.items():
            if not core.ready:
                raise RuntimeError(f"step {t}: agent {i} is still waiting for {sorted(core.waiting_for)}")
            step.append(core.finish_step())
            events.extend(core.take_events())
            explained = feasibility.event(core.plan, i, t)   # why an infeasible step had no plan
            if explained is not None:
                events.append(explained)
            if on_core is not None:
                on_core(core)
        records.extend(step)
        if on_step is not None:
            on_step(t, step)
    counts = {k: sum(core.counts[k] for core in cores.values()) for k in MESSAGE_COUNTS}
    wall = time.perf_counter() - start
    summary = summarize(scenario, records, events, counts, wall_s=wall)
    return RunResult(scenario, records, events, summary, counts)
