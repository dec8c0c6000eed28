"""What agents say to each other and what they record: plain frozen dataclasses.

These are the events the sans-IO agent cores consume and emit. Transports (the in-process
simulators, the Zenoh drivers in ``agents/``) only move them; the wire encoding and its
validation live in ``agents/protocol.py``. Nothing private (true state, inputs, plan) is in a
message; it is only in :class:`StepRecord`, which goes to the recorder.

There are two protocols, each with its own three messages, and a core takes only its own:

=============  ==========================  ==========================
message        lock-step (``agent_core``)  free-running (``freerun``)
=============  ==========================  ==========================
output         :class:`Output`             :class:`FreeOutput`
gossip ask     :class:`GossipRequest`      :class:`FreeRequest`
gossip answer  :class:`GossipReply`        :class:`FreeReply`
=============  ==========================  ==========================

The fields both protocols share mean the same in every message:

* ``sender``: the id i (1..n) of the agent that sent the message; ``target``: the agent a gossip
  request is for, or the agent whose request a reply answers.
* ``y``: the sender's noisy output ỹ_i = c_i s_i + v_i (state units, one entry per coordinate of
  the plane: |D| = 2 in the paper), differentially private.
* ``zeta``: the sender's consensus estimate ζ_i of the centroid η (state units), the value it
  gossips; in a request the asker's, in a reply the partner's.
* ``t``: a step number, but the protocols count differently: see each class.

Vectors are tuples of floats.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

Vector = tuple[float, ...]


# -- the lock-step protocol -----------------------------------------------------------------------

@dataclass(frozen=True)
class Output:
    """Lock-step: agent ``sender``'s output ỹ[t] of step ``t``, published every step.

    ``partner`` commits a gossip exchange: it is set only by the step's active agent, and only
    when the exchange with that partner completed; the partner applies the pairwise average only
    when it sees its own id here, so an exchange is applied by both sides or by neither.

    ``asked`` (with gossip rounds, docs/theory.md §12): one entry per round, the agent the sender
    asked and committed with in that round (0: none). It commits those exchanges as ``partner``
    does for one round: a partner that answered in round r keeps the average only if it sees its
    id at entry r; otherwise it takes it back. Empty in the paper's one-round steps.
    """

    sender: int
    t: int
    y: Vector
    partner: int | None = None
    asked: tuple[int, ...] = ()


@dataclass(frozen=True)
class GossipRequest:
    """Lock-step: the active agent ``sender`` asks ``target`` to exchange in round ``round`` of
    step ``t``; ``zeta`` is ζ_sender[t−1] (with rounds, the sender's value after its rounds
    before ``round``; with ``estimator.order = "increment-first"`` the increment Δz[t] is in it).

    ``round``: r = 0 … R−1 (R = ``graph.rounds``; 0 in the paper's one-round steps)."""

    sender: int
    target: int
    t: int
    zeta: Vector
    round: int = 0


@dataclass(frozen=True)
class GossipReply:
    """Lock-step: ``sender`` answers the :class:`GossipRequest` of ``target`` for step ``t`` and
    round ``round`` (the request's): ``zeta`` is ζ_sender[t−1] (with rounds, its value after its
    earlier rounds), ``y`` its ỹ_sender[t]."""

    sender: int
    target: int
    t: int
    zeta: Vector
    y: Vector
    round: int = 0


LockstepMessage = Output | GossipRequest | GossipReply


# -- the free-running protocol --------------------------------------------------------------------

@dataclass(frozen=True)
class FreeOutput:
    """Free-running: agent ``sender``'s output ỹ[t] of its step ``t`` (the step it had begun when
    it sent this: outputs keep their step stamps, and may arrive late), published at every tick
    and repeated with each decision.

    ``exchanges``: for each neighbour the sender has asked, ``(neighbour, decided, committed)``:
    the ``xid`` of the last exchange with it the sender has decided, and of the last one it
    committed (−1: none). It is repeated in every output, so a partner waiting for the decision
    learns it from any output that arrives.
    """

    sender: int
    t: int
    y: Vector
    exchanges: tuple[tuple[int, int, int], ...] = ()


@dataclass(frozen=True)
class FreeRequest:
    """Free-running: ``sender``, woken by its Poisson clock at its step ``t``, asks ``target`` to
    exchange; ``zeta`` is its ζ now (a snapshot).

    ``xid``: the exchange's id, ≥ 0 and increasing per sender (also across a rejoin);
    ``fresh``: True while the sender has rejoined and not yet exchanged (it takes the partner's
    ζ instead of averaging)."""

    sender: int
    target: int
    t: int
    zeta: Vector
    xid: int
    fresh: bool = False


@dataclass(frozen=True)
class FreeReply:
    """Free-running: ``sender`` answers the :class:`FreeRequest` ``xid`` of ``target``, whose
    ``t`` it repeats: ``zeta`` is its ζ now (a snapshot), ``y`` its last ỹ, ``fresh`` its own
    (as in the request)."""

    sender: int
    target: int
    t: int
    zeta: Vector
    y: Vector
    xid: int
    fresh: bool = False


FreeMessage = FreeOutput | FreeRequest | FreeReply

#: A message of either protocol (what :class:`~dpmtl_core.agent_base.AgentContract` speaks of).
Message = LockstepMessage | FreeMessage


@dataclass(frozen=True)
class StepRecord:
    """One agent's record of one step (docs/design.md §7). Private: it goes to the recorder only.

    Units are the paper's: states and ζ in state units, ρ per coordinate, solve time in ms.
    ``solve_ms`` is the only field that depends on the machine; :meth:`comparable` drops it.
    """

    t: int
    agent: int
    s: Vector                 # true state s_i[t]
    u: Vector                 # applied input u_i[t]
    y: Vector                 # published noisy output ỹ_i[t]
    zeta: Vector              # consensus estimate ζ_i[t] of the centroid η[t]
    estimate: Vector          # z_i[t]: the agent's own contribution to the consensus
    active: int               # the step's active agent a_t
    partner: int | None       # the agent this one averaged with at t, if any
    rho: Vector               # error bound ρ_d[t] per coordinate
    certified: bool           # the system-level confidence γ_min is certified at t
    confidence: float         # certified lower bound on P(η satisfies φ_s at t) (0 if none)
    robustness: float         # robustness of the agent-level spec on the planned trajectory at j=0
    milp_status: str          # "optimal", "time_limit", "infeasible", ...
    fallback: str | None      # None, or why the shifted previous plan / safe default was applied
    objective: float          # MILP objective (nan if no solution)
    solve_ms: float = field(default=0.0, compare=False)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StepRecord":
        kw = {}
        for f in fields(cls):
            v = d[f.name] if f.name in d else f.default
            kw[f.name] = tuple(float(x) for x in v) if isinstance(v, list) else v
        return cls(**kw)

    def comparable(self) -> dict[str, Any]:
        """The record without machine-dependent fields: what determinism tests compare."""
        d = self.to_dict()
        d.pop("solve_ms")
        return d


#: Why a free-running step's plan was not its own solve (``StepRecord.fallback``): the solve
#: came after the deadline, or the agent did not run the step (frozen, or its process dead).
DEADLINE, NOT_RUN = "deadline: shifted previous plan", "not running: shifted previous plan"

#: Kinds of :class:`Event`. ``gossip_failed``: an exchange was given up (no reply in time, the
#: partner lost) and the output went out without a partner; its detail names the ``partner``
#: and the ``reason``. Free-running runs add ``neighbour_back`` (a lost neighbour's token or
#: outputs are back) and ``rejoin`` (an agent restarted with ``--rejoin``; detail: the steps it
#: missed). ``infeasible``: the step's MILP had no solution, and why (the detail of
#: :meth:`dpmtl_core.feasibility.Infeasibility.to_detail`: the predicates that cannot hold, with
#: times and amounts, and a ``message``); it follows that step's ``fallback`` event.
EVENT_KINDS = ("start", "neighbour_lost", "bad_message", "fallback", "barrier_timeout", "gossip_failed", "end",
               "neighbour_back", "rejoin", "exchange_undone", "infeasible")


@dataclass(frozen=True)
class Event:
    """Something that happened besides a step: see :data:`EVENT_KINDS`."""

    kind: str
    agent: int
    t: int
    detail: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValueError(f"unknown event kind {self.kind!r}; known: {', '.join(EVENT_KINDS)}")

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "agent": self.agent, "t": self.t, "detail": dict(self.detail)}
