"""One agent contract for both protocols (docs/design.md D1, D11): what every sans-IO agent core is and shares.

Two cores implement it: the lock-step :class:`~dpmtl_core.agent_core.AgentCore` and the
free-running :class:`~dpmtl_core.freerun.FreeCore`. A transport drives either the same way:

    due = core.next_deadline()          # None: nothing to wait for
    msgs = core.on_deadline(now)        # a deadline passed
    got = core.receive(msg, now)        # got.messages to send; got.refusal: why it was refused
    msgs = core.neighbour_lost(j, now)  # j's token is gone (or it timed out)
    core.reject(reason, detail)         # the transport dropped a malformed message
    events = core.take_events()         # what happened besides steps
    core.counts                         # the message counts, a read-only mapping

Every event method returns the messages the event causes (a list, maybe empty; ``receive`` a
:class:`Received`), and the transport sends them. Each core speaks its own protocol's messages
(:data:`~dpmtl_core.messages.LockstepMessage` or :data:`~dpmtl_core.messages.FreeMessage`):
``Message`` below is either, and a transport hands a core only its own. :class:`AgentContract` states this as a
``typing.Protocol``; :class:`AgentBase` holds what the two cores share: the privacy noise (the
seeded ``privacy_noise`` stream of the agent, or OS entropy), the neighbour sets, the event list
and the counts, ``reject`` / ``take_events`` / ``_refuse``, and the end of every step: the
:class:`~dpmtl_core.messages.StepRecord` and the plant update s ← a s + b u.
"""

from __future__ import annotations

import types
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dpmtl_core import privacy, seeding
from dpmtl_core.messages import Event, Message, StepRecord
from dpmtl_core.scenario import Scenario


@dataclass(frozen=True)
class Received:
    """What ``receive`` made of a message: the ``messages`` to send in answer, and ``refusal``,
    the reason the message was refused (None if it was taken). A refused message is also recorded
    as a ``bad_message`` event and counted as ``rejected``. An output the core no longer needs (of
    a past step) is not refused: it is dropped silently. ``declined`` (free-running cores only): a
    valid gossip request this agent cannot take now (it is in an exchange)."""

    messages: list[Message]
    refusal: str | None = None
    declined: bool = False


@runtime_checkable
class AgentContract(Protocol):
    """The events a transport gives an agent core, and what it gets back (see the module docstring)."""

    id: int
    t: int
    done: bool
    neighbours: Any
    live: set[int]

    @property
    def counts(self) -> Mapping[str, int]: ...

    def next_deadline(self) -> float | None: ...

    def on_deadline(self, now: float) -> list[Message]: ...

    def receive(self, msg: Message, now: float) -> Received: ...

    def neighbour_lost(self, agent: int, now: float) -> list[Message]: ...

    def reject(self, reason: str, detail: dict | None = None) -> None: ...

    def take_events(self) -> list[Event]: ...


class AgentBase:
    """What the lock-step and the free-running core share (see the module docstring)."""

    sc: Scenario
    id: int
    t: int
    done: bool
    s: np.ndarray
    y: np.ndarray | None
    estimator: Any

    def _init_agent(self, scenario: Scenario, agent: int, noise_rng: np.random.Generator | None,
                    counts: tuple[str, ...], stream: int | None = None) -> None:
        """Set up agent ``agent`` of ``scenario``: its spec, neighbours, events and ``counts``
        (all 0), and its privacy noise from ``noise_rng`` or, if None, the scenario's choice: the
        seeded ``privacy_noise`` stream of this agent (``stream``: a further stream of it, a
        rejoined agent's, by the step it rejoined at), or OS entropy."""
        self.sc, self.id = scenario, agent
        self.spec = spec = scenario.agents[agent - 1]
        if noise_rng is None:
            noise_rng = (seeding.generator(scenario.seed, "privacy_noise", agent, stream) if scenario.noise == "seeded"
                         else seeding.os_entropy_generator())
        self.noise = privacy.GaussianNoise(privacy.agent_sigma(spec, scenario.mechanism), scenario.dim, noise_rng)
        self.neighbours = scenario.neighbours(agent)
        self.live = set(self.neighbours)
        self._events: list[Event] = []
        self._counts: dict[str, int] = dict.fromkeys(counts, 0)

    @property
    def counts(self) -> Mapping[str, int]:
        """The message counts so far, read-only (``dict(core.counts)`` for a snapshot)."""
        return types.MappingProxyType(self._counts)

    @property
    def _event_t(self) -> int:
        """The step an event is recorded at."""
        return self.t

    def reject(self, reason: str, detail: dict | None = None) -> None:
        """The transport dropped a malformed message: log it as an event (and count it)."""
        self._counts["rejected"] += 1
        self._events.append(Event("bad_message", self.id, self._event_t, {"reason": reason, **(detail or {})}))

    def take_events(self) -> list[Event]:
        """Events since the last call (lost neighbours, rejected messages, time-outs, ...)."""
        events, self._events = self._events, []
        return events

    def _refuse(self, msg: Message, reason: str) -> Received:
        self.reject(reason, {"sender": msg.sender, "t": msg.t, "kind": type(msg).__name__})
        return Received([], reason)

    def _apply_step(self, plan: Any, *, zeta: np.ndarray, estimate: np.ndarray, active: int, partner: int | None,
                    rho: np.ndarray, certified: bool, confidence: float) -> StepRecord:
        """The record of step t with ``plan`` applied, then the plant's move: the estimator learns
        u_i[t], s_i[t+1] = a_i s_i[t] + b_i u_i[t], and the run is ``done`` after its last step."""
        t = self.t
        record = StepRecord(
            t=t, agent=self.id, s=_tup(self.s), u=_tup(plan.u), y=_tup(self.y), zeta=_tup(zeta),
            estimate=_tup(estimate), active=active, partner=partner, rho=_tup(rho), certified=certified,
            confidence=confidence, robustness=plan.robustness, milp_status=plan.status, fallback=plan.fallback,
            objective=plan.objective, solve_ms=plan.solve_ms)
        self.estimator.applied(plan.u)
        self.s = self.spec.a * self.s + self.spec.b * plan.u
        if t + 1 >= self.sc.steps:
            self.done = True
        return record


def _tup(v: np.ndarray) -> tuple[float, ...]:
    """A vector as a tuple of Python floats (what messages and records hold)."""
    return tuple(np.asarray(v, dtype=float).ravel().tolist())
