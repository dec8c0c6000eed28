"""The wire protocol: Zenoh key expressions and msgpack schemas, encoded and validated here only.

Everything an agent receives comes from other processes, possibly buggy or hostile, so every
payload is checked before it reaches the pure core (docs/design.md D7): it must be a msgpack map of a
known schema version and kind, with exactly the expected fields, each of the right type (a bool
is not an int), vectors of the scenario's dimension, finite numbers of sane magnitude, steps in
the run's range, agent ids of the run, and the sender id matching the id in the key it came on.
Any failure raises :class:`ProtocolError`; nothing else escapes a decoder. Encoding runs the same
checks, so a sender fails loudly instead of emitting what every receiver would drop.

Keys (prefix ``dpmtl/<run>/``, docs/design.md §6)::

    agent/<i>/y        publication of an output (Output, or FreeOutput in a free-running run)
    agent/<i>/gossip   queryable: request payload GossipRequest (FreeRequest), reply GossipReply (FreeReply)
    agent/<i>/alive    liveliness token of agent i
    recorder/alive     liveliness token of the recorder
    truth/<i>          publication of agent i's StepRecords and Events (read by the recorder only)
    setup              queryable of the recorder: the reply is the run's Setup (no request payload)

Payloads are msgpack maps ``{"v": 1, "kind": <kind>, <fields>...}``, every field of the kind
present. Never pickle. The kinds are ``step`` (a StepRecord), ``event`` (an Event, whose own kind
travels as ``event``) and, per protocol (:mod:`dpmtl_core.messages`), three messages::

    message        lock-step kind: fields                          free-running kind: fields
    output         output: sender t y partner asked                free_output: sender t y exchanges
    gossip ask     gossip_request: sender target t zeta round      free_request: sender target t zeta xid fresh
    gossip answer  gossip_reply: sender target t zeta y round      free_reply: sender target t zeta y xid fresh

``partner`` is an agent id or nil, ``asked`` a list with an agent id or 0 per round, ``round``
an int ≥ 0, ``exchanges`` a list of ``[neighbour, decided xid, committed xid]`` (−1: none),
``xid`` an int ≥ 0 and ``fresh`` a bool. The kind is the protocol's tag: a driver decodes with
its own protocol's :class:`Codec` (:data:`LOCKSTEP` or :data:`FREE_RUNNING`), which takes only
its protocol's kinds and fields, so a message of the other protocol is malformed for it and is
rejected, with a reason naming the kind or the field, as any other malformed message is.

The id that the key vouches for is the output's ``sender``, the request's ``target`` (the
queryable's owner: a request goes to the target's key and the reply comes back on it), the
reply's ``sender``, ``StepRecord.agent`` and ``Event.agent``.

The setup (:class:`dpmtl_core.setup.Setup`: the gossip design and ρ, computed once by the
launcher) travels as ``{"kind": "setup", <Setup.to_wire() fields, "v" among them>}``; it is bigger than
the other payloads (ρ has a row per step), so its size limit follows from the scenario
(:func:`setup_payload_limit`), and :func:`decode_setup` checks it with ``Setup.from_wire``.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import msgpack
import numpy as np

from dpmtl_core.gossip import NO_AGENT
from dpmtl_core.scenario import MAX_ROUNDS
from dpmtl_core.messages import (EVENT_KINDS, Event, FreeOutput, FreeReply, FreeRequest, GossipReply, GossipRequest,
                                 Output, StepRecord)

if TYPE_CHECKING:  # the agent core is imported only where a setup is decoded
    from dpmtl_core.setup import Setup

#: Schema version carried by every payload as ``"v"``.
VERSION = 1
#: First chunk of every key.
ROOT = "dpmtl"
#: Largest payload accepted or produced. A step record in the plane is about 400 bytes; a
#: lock-step output of MAX_ROUNDS gossip rounds at most 21 KB.
MAX_PAYLOAD_BYTES = 32 * 1024
#: Largest coordinate dimension d.
MAX_DIM = 64
#: Largest agent id and step number: they are printed into keys and ACL rules; 31 bits is plenty.
MAX_INT = 2**31 - 1
#: Largest |x| of any number on the wire. Positions, outputs, ζ and ρ live in a workspace of size
#: 10–100; a value beyond 1e9 can only be a bug or an attack, and accepting it would wreck the
#: conditioning of the Kalman filter and the big-M MILP (HiGHS treats 1e20 as infinite) and, once
#: averaged into ζ, poison the consensus of every agent.
MAX_ABS = 1e9
#: Longest text field in characters (statuses, fallback reasons, event details).
MAX_TEXT = 1024
#: Most entries of an array or map (vectors have at most MAX_DIM), except an output's ``asked``:
#: one entry per gossip round, at most MAX_ROUNDS.
MAX_ITEMS = 64
#: Deepest nesting of an event's ``detail``.
MAX_DETAIL_DEPTH = 4

# Limits that make msgpack reject oversized containers before building them. Every limit is at
# least what validation allows (a character is at most 4 bytes of UTF-8), so whatever `encode`
# accepts decodes; bin and ext never appear in a valid payload.
_UNPACK_OPTIONS: dict[str, Any] = dict(
    raw=False,
    strict_map_key=True,
    max_str_len=4 * MAX_TEXT,
    max_bin_len=0,
    max_ext_len=0,
    max_array_len=MAX_ROUNDS,      # ``asked``; every other array is checked against MAX_ITEMS or MAX_DIM
    max_map_len=MAX_ITEMS,
)


class ProtocolError(ValueError):
    """A payload or key was rejected; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --------------------------------------------------------------------------------------- keys

class KeyKind(StrEnum):
    """What a key is for."""

    OUTPUT = "y"
    GOSSIP = "gossip"
    ALIVE = "alive"
    TRUTH = "truth"
    RECORDER_ALIVE = "recorder_alive"
    SETUP = "setup"


_RUN_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_AGENT_CHUNK = re.compile(r"[1-9][0-9]{0,9}")
_AGENT_KINDS = (KeyKind.OUTPUT, KeyKind.GOSSIP, KeyKind.ALIVE)
_AGENT_SUFFIXES = {k.value for k in _AGENT_KINDS}


def validate_run_id(run: str) -> str:
    """``run`` if it is a valid run id (1–64 of ``A-Z a-z 0-9 _ -``), else ValueError.

    The run id is a chunk of every key, so it must not contain Zenoh's separators or wildcards
    (``/ * $ # ?``).
    """
    if not isinstance(run, str) or not _RUN_ID.fullmatch(run):
        raise ValueError(f"invalid run id {run!r}: use 1-64 characters from A-Z a-z 0-9 _ -")
    return run


def _agent_chunk(agent: int) -> str:
    if isinstance(agent, bool) or not isinstance(agent, int) or not 1 <= agent <= MAX_INT:
        raise ValueError(f"invalid agent id {agent!r}: must be an int in 1..{MAX_INT}")
    return str(agent)


def output_key(run: str, agent: int) -> str:
    """Key on which ``agent`` publishes its :class:`Output`."""
    return f"{ROOT}/{validate_run_id(run)}/agent/{_agent_chunk(agent)}/y"


def gossip_key(run: str, agent: int) -> str:
    """Key of ``agent``'s gossip queryable; it replies on this same key."""
    return f"{ROOT}/{validate_run_id(run)}/agent/{_agent_chunk(agent)}/gossip"


def alive_key(run: str, agent: int) -> str:
    """Key of ``agent``'s liveliness token."""
    return f"{ROOT}/{validate_run_id(run)}/agent/{_agent_chunk(agent)}/alive"


def truth_key(run: str, agent: int) -> str:
    """Key on which ``agent`` publishes its step records and events for the recorder."""
    return f"{ROOT}/{validate_run_id(run)}/truth/{_agent_chunk(agent)}"


def recorder_alive_key(run: str) -> str:
    """Key of the recorder's liveliness token."""
    return f"{ROOT}/{validate_run_id(run)}/recorder/alive"


def setup_key(run: str) -> str:
    """Key of the recorder's setup queryable: a get on it returns the run's setup; with the
    parameter :data:`SYNC_PARAMETER`, an empty reply once the recorder has handled everything
    that arrived before the get (an agent's last records: ``agents.transport.Transport.sync``)."""
    return f"{ROOT}/{validate_run_id(run)}/setup"


#: The parameter of a get on :func:`setup_key` that asks for the sync reply instead of the setup.
SYNC_PARAMETER = "sync"


def agent_wildcard(run: str, kind: KeyKind) -> str:
    """Key expression matching ``kind`` for every agent, e.g. ``dpmtl/<run>/agent/*/y``."""
    run = validate_run_id(run)
    if kind is KeyKind.TRUTH:
        return f"{ROOT}/{run}/truth/*"
    if kind in _AGENT_KINDS:
        return f"{ROOT}/{run}/agent/*/{kind.value}"
    raise ValueError(f"{kind!r} is not a per-agent key kind")


def parse_key(run: str, key: str) -> tuple[KeyKind, int | None]:
    """The kind and agent id (None for the recorder) of a concrete key of ``run``."""
    chunks = str(key).split("/")
    if chunks[:2] != [ROOT, validate_run_id(run)]:
        raise ProtocolError(f"key {key!r} is not under {ROOT}/{run}/")
    rest = chunks[2:]
    if rest == ["recorder", "alive"]:
        return KeyKind.RECORDER_ALIVE, None
    if rest == ["setup"]:
        return KeyKind.SETUP, None
    if len(rest) == 2 and rest[0] == "truth":
        kind, chunk = KeyKind.TRUTH, rest[1]
    elif len(rest) == 3 and rest[0] == "agent" and rest[2] in _AGENT_SUFFIXES:
        kind, chunk = KeyKind(rest[2]), rest[1]
    else:
        raise ProtocolError(f"key {key!r} is not a dpmtl key")
    if not _AGENT_CHUNK.fullmatch(chunk) or int(chunk) > MAX_INT:
        raise ProtocolError(f"key {key!r}: {chunk!r} is not an agent id")
    return kind, int(chunk)


# ------------------------------------------------------------------------------------ context

@dataclass(frozen=True)
class ProtocolContext:
    """What validation needs to know about the run: agent ids, dimension d, steps 0..max_t."""

    agents: frozenset[int]
    d: int
    max_t: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "agents", frozenset(self.agents))
        if not self.agents or not all(
            type(a) is int and 1 <= a <= MAX_INT for a in self.agents
        ):
            raise ValueError(f"agents must be a non-empty set of ints in 1..{MAX_INT}")
        if type(self.d) is not int or not 1 <= self.d <= MAX_DIM:
            raise ValueError(f"d must be an int in 1..{MAX_DIM}, got {self.d!r}")
        if type(self.max_t) is not int or not 0 <= self.max_t <= MAX_INT:
            raise ValueError(f"max_t must be an int in 0..{MAX_INT}, got {self.max_t!r}")

    @classmethod
    def of(cls, n_agents: int, d: int, max_t: int) -> "ProtocolContext":
        """Context of a run with agents 1..n_agents."""
        return cls(frozenset(range(1, n_agents + 1)), d, max_t)

    @classmethod
    def for_scenario(cls, scenario: Any) -> "ProtocolContext":
        """Context of a run of a :class:`dpmtl_core.scenario.Scenario`: its agents, d, steps 0..T−1."""
        return cls.of(scenario.n, scenario.dim, scenario.steps - 1)


Ctx = ProtocolContext | None  # None: checks that need no run context only (encoding without ctx)


# ------------------------------------------------------------------------------- field checks

def _int(v: Any, lo: int, hi: int) -> int:
    if type(v) is not int:
        raise ProtocolError(f"expected an int, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise ProtocolError(f"{v} is out of range {lo}..{hi}")
    return v


def _step(v: Any, ctx: Ctx) -> int:
    return _int(v, 0, MAX_INT if ctx is None else ctx.max_t)


def _agent(v: Any, ctx: Ctx) -> int:
    a = _int(v, 1, MAX_INT)
    if ctx is not None and a not in ctx.agents:
        raise ProtocolError(f"{a} is not an agent of this run")
    return a


def _opt_agent(v: Any, ctx: Ctx) -> int | None:
    return None if v is None else _agent(v, ctx)


def _active(v: Any, ctx: Ctx) -> int:
    return NO_AGENT if type(v) is int and v == NO_AGENT else _agent(v, ctx)


def _number(v: Any, *, lo: float = -MAX_ABS, hi: float = MAX_ABS, nan: bool = False,
            infinities: tuple[float, ...] = ()) -> float:
    """A float in [lo, hi]; NaN and the given infinities only where a field gives them a meaning."""
    if type(v) not in (int, float):  # type(True) is bool: bools are not numbers here
        raise ProtocolError(f"expected a number, got {type(v).__name__}")
    x = float(v)
    if math.isnan(x):
        if nan:
            return x
        raise ProtocolError("NaN is not allowed")
    if x in infinities:
        return x
    if not lo <= x <= hi:
        raise ProtocolError(f"{x!r} is out of range [{lo:g}, {hi:g}]")
    return x


def _vector_of(element: Callable[[Any], float]) -> Callable[[Any, Ctx], tuple[float, ...]]:
    def check(v: Any, ctx: Ctx) -> tuple[float, ...]:
        if type(v) is not list:
            raise ProtocolError(f"expected an array, got {type(v).__name__}")
        lengths = range(1, MAX_DIM + 1) if ctx is None else range(ctx.d, ctx.d + 1)
        if len(v) not in lengths:
            want = f"1..{MAX_DIM}" if ctx is None else str(ctx.d)
            raise ProtocolError(f"vector of length {len(v)}, expected {want}")
        return tuple(element(x) for x in v)
    return check


_vector = _vector_of(_number)
# ρ may be +inf while no bound can be certified yet (the step is then recorded as uncertified).
_bound_vector = _vector_of(lambda x: _number(x, lo=0.0, infinities=(math.inf,)))


def _text(v: Any, ctx: Ctx = None) -> str:
    if type(v) is not str:
        raise ProtocolError(f"expected a string, got {type(v).__name__}")
    if not 1 <= len(v) <= MAX_TEXT:
        raise ProtocolError(f"string of length {len(v)}, expected 1..{MAX_TEXT}")
    return v


def _opt_text(v: Any, ctx: Ctx) -> str | None:
    return None if v is None else _text(v)


def _bool(v: Any, ctx: Ctx) -> bool:
    if type(v) is not bool:
        raise ProtocolError(f"expected a bool, got {type(v).__name__}")
    return v


def _xid(v: Any, ctx: Ctx) -> int:
    return _int(v, 0, MAX_INT)


def _exchanges(v: Any, ctx: Ctx) -> tuple[tuple[int, int, int], ...]:
    """A free-running output's decisions: [[neighbour, decided xid, committed xid], ...] (−1: none)."""
    if type(v) is not list:
        raise ProtocolError(f"expected an array, got {type(v).__name__}")
    if len(v) > MAX_ITEMS:
        raise ProtocolError(f"{len(v)} entries exceed {MAX_ITEMS}")
    out = []
    for entry in v:
        if type(entry) is not list or len(entry) != 3:
            raise ProtocolError("expected [agent, decided, committed] triples")
        out.append((_agent(entry[0], ctx), _int(entry[1], -1, MAX_INT), _int(entry[2], -1, MAX_INT)))
    return tuple(out)


def _asked(v: Any, ctx: Ctx) -> tuple[int, ...]:
    """A lock-step output's committed exchanges per gossip round: [agent or 0, ...]."""
    if type(v) is not list:
        raise ProtocolError(f"expected an array, got {type(v).__name__}")
    if len(v) > MAX_ROUNDS:
        raise ProtocolError(f"{len(v)} rounds exceed {MAX_ROUNDS}")
    return tuple(0 if type(a) is int and a == 0 else _agent(a, ctx) for a in v)


def _round(v: Any, ctx: Ctx) -> int:
    return _int(v, 0, MAX_INT)


def _event_kind(v: Any, ctx: Ctx) -> str:
    if _text(v) not in EVENT_KINDS:
        raise ProtocolError(f"unknown event {v!r}; known: {', '.join(EVENT_KINDS)}")
    return v


def _detail_value(v: Any, depth: int) -> Any:
    if v is None or type(v) is bool:
        return v
    if type(v) is str:
        if len(v) > MAX_TEXT:
            raise ProtocolError(f"string of length {len(v)} exceeds {MAX_TEXT}")
        return v
    if type(v) is int:
        return _int(v, -(2**53), 2**53)  # exact in JSON and in float64
    if type(v) is float:
        return _number(v, lo=-sys.float_info.max, hi=sys.float_info.max)  # finite
    if type(v) not in (list, dict):
        raise ProtocolError(f"{type(v).__name__} is not allowed in an event detail")
    if depth >= MAX_DETAIL_DEPTH:
        raise ProtocolError(f"nested deeper than {MAX_DETAIL_DEPTH}")
    if len(v) > MAX_ITEMS:
        raise ProtocolError(f"{len(v)} entries exceed {MAX_ITEMS}")
    if type(v) is list:
        return [_detail_value(x, depth + 1) for x in v]
    return {_text(k): _detail_value(x, depth + 1) for k, x in v.items()}


def _detail(v: Any, ctx: Ctx) -> dict[str, Any]:
    if type(v) is not dict:
        raise ProtocolError(f"expected a map, got {type(v).__name__}")
    return _detail_value(v, 0)


# ------------------------------------------------------------------------------------ schemas

@dataclass(frozen=True)
class _Schema:
    """Wire form of one message class: its fields and which ids must differ or match the key."""

    kind: str
    cls: type
    fields: dict[str, Callable[[Any, Ctx], Any]]
    key_field: str                           # the id that must equal the key's agent id
    other: str | None = None                 # an id that must differ from key_field
    renamed: tuple[tuple[str, str], ...] = ()  # (wire name, attribute name)
    protocol: str | None = None              # the agent protocol of a message (None: a record)

    def attribute(self, wire_name: str) -> str:
        return dict(self.renamed).get(wire_name, wire_name)


#: The two agent protocols (:mod:`dpmtl_core.messages`), by the name a reason gives them.
LOCKSTEP_PROTOCOL, FREE_PROTOCOL = "lock-step", "free-running"

_SCHEMAS = {s.cls: s for s in (
    _Schema("output", Output, {
        "sender": _agent, "t": _step, "y": _vector, "partner": _opt_agent, "asked": _asked,
    }, key_field="sender", other="partner", protocol=LOCKSTEP_PROTOCOL),
    _Schema("gossip_request", GossipRequest, {
        "sender": _agent, "target": _agent, "t": _step, "zeta": _vector, "round": _round,
    }, key_field="target", other="sender", protocol=LOCKSTEP_PROTOCOL),
    _Schema("gossip_reply", GossipReply, {
        "sender": _agent, "target": _agent, "t": _step, "zeta": _vector, "y": _vector, "round": _round,
    }, key_field="sender", other="target", protocol=LOCKSTEP_PROTOCOL),
    _Schema("free_output", FreeOutput, {
        "sender": _agent, "t": _step, "y": _vector, "exchanges": _exchanges,
    }, key_field="sender", protocol=FREE_PROTOCOL),
    _Schema("free_request", FreeRequest, {
        "sender": _agent, "target": _agent, "t": _step, "zeta": _vector, "xid": _xid, "fresh": _bool,
    }, key_field="target", other="sender", protocol=FREE_PROTOCOL),
    _Schema("free_reply", FreeReply, {
        "sender": _agent, "target": _agent, "t": _step, "zeta": _vector, "y": _vector, "xid": _xid, "fresh": _bool,
    }, key_field="sender", other="target", protocol=FREE_PROTOCOL),
    _Schema("step", StepRecord, {
        "t": _step,
        "agent": _agent,
        "s": _vector,
        "u": _vector,
        "y": _vector,
        "zeta": _vector,
        "estimate": _vector,
        "active": _active,
        "partner": _opt_agent,
        "rho": _bound_vector,
        "certified": _bool,
        "confidence": lambda v, ctx: _number(v, lo=0.0, hi=1.0),
        # nan: no plan; ±inf: the spec holds or fails whatever the trajectory (true/false).
        "robustness": lambda v, ctx: _number(v, nan=True, infinities=(math.inf, -math.inf)),
        "milp_status": _text,
        "fallback": _opt_text,
        "objective": lambda v, ctx: _number(v, nan=True),  # nan: no solution
        "solve_ms": lambda v, ctx: _number(v, lo=0.0),
    }, key_field="agent", other="partner"),
    _Schema("event", Event, {
        "event": _event_kind, "agent": _agent, "t": _step, "detail": _detail,
    }, key_field="agent", renamed=(("event", "kind"),)),
)}
_BY_KIND = {s.kind: s for s in _SCHEMAS.values()}


def _fields_of(protocol: str) -> set[str]:
    return {name for s in _SCHEMAS.values() if s.protocol == protocol for name in s.fields}


#: Per protocol, the fields only its messages have: found in a message of the other, they name the mix-up.
_OWN_FIELDS = {LOCKSTEP_PROTOCOL: _fields_of(LOCKSTEP_PROTOCOL) - _fields_of(FREE_PROTOCOL),
               FREE_PROTOCOL: _fields_of(FREE_PROTOCOL) - _fields_of(LOCKSTEP_PROTOCOL)}


def _validate(m: dict[str, Any], kinds: tuple[str, ...], ctx: Ctx,
              key_agent: int | None) -> tuple[_Schema, dict[str, Any]]:
    """The schema of map ``m`` and its checked field values (by wire name), or ProtocolError."""
    v = m.get("v")
    if type(v) is not int or v != VERSION:
        raise ProtocolError(f"unsupported schema version {v!r} (expected {VERSION})")
    kind = m.get("kind")
    if kind not in kinds:
        expected = " or ".join(kinds)
        theirs = _BY_KIND[kind].protocol if type(kind) is str and kind in _BY_KIND else None
        ours = _BY_KIND[kinds[0]].protocol
        if theirs is not None and ours is not None and theirs != ours:
            raise ProtocolError(f"kind {kind!r} is a message of the {theirs} protocol, where the {ours} "
                                f"{expected} was expected")
        raise ProtocolError(f"kind {kind!r} where {expected} was expected")
    schema = _BY_KIND[kind]
    names = set(m) - {"v", "kind"}
    for p, own in _OWN_FIELDS.items():
        if schema.protocol not in (None, p) and (found := sorted(names & own)):
            raise ProtocolError(f"{kind}: field(s) {', '.join(found)} of the {p} protocol in a "
                                f"{schema.protocol} message")
    if missing := set(schema.fields) - names:
        raise ProtocolError(f"{kind}: missing field(s) {', '.join(sorted(missing))}")
    if unknown := names - set(schema.fields):
        raise ProtocolError(f"{kind}: unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    values = {}
    for name, check in schema.fields.items():
        try:
            values[name] = check(m[name], ctx)
        except ProtocolError as e:
            raise ProtocolError(f"{kind}: field {name!r}: {e.reason}") from None
    own = values[schema.key_field]
    if key_agent is not None and own != key_agent:
        raise ProtocolError(
            f"{kind}: {schema.key_field} {own} does not match key agent {key_agent}")
    if schema.other is not None and values[schema.other] == own:
        raise ProtocolError(f"{kind}: {schema.other} equals {schema.key_field} ({own})")
    return schema, values


def _plain(v: Any) -> Any:
    """Python scalars and lists from numpy scalars and tuples, so that msgpack can pack them."""
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, (tuple, list, np.ndarray)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


def encode(msg: Output | GossipRequest | GossipReply | FreeOutput | FreeRequest | FreeReply | StepRecord | Event,
           ctx: ProtocolContext | None = None) -> bytes:
    """The payload of ``msg``. Checked as a receiver would (fully if ``ctx`` is given).

    What is packed is the checked values, so the encoding is canonical (vector entries are floats).
    """
    schema = _SCHEMAS.get(type(msg))
    if schema is None:
        raise TypeError(f"cannot encode {type(msg).__name__}")
    m = {"v": VERSION, "kind": schema.kind}
    m.update((name, _plain(getattr(msg, schema.attribute(name)))) for name in schema.fields)
    _, values = _validate(m, (schema.kind,), ctx, None)
    data = msgpack.packb({"v": VERSION, "kind": schema.kind, **values}, use_bin_type=True)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"{schema.kind}: {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return data


def _decode(payload: bytes, kinds: tuple[str, ...], ctx: ProtocolContext,
            key_agent: int | None) -> Any:
    if not isinstance(payload, (bytes, bytearray)):
        raise ProtocolError(f"payload is {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        m = msgpack.unpackb(payload, **_UNPACK_OPTIONS)
    except Exception as e:  # msgpack raises several types (and "others", per its docs)
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise ProtocolError(f"not a valid msgpack payload ({why})") from None
    if type(m) is not dict:
        raise ProtocolError(f"payload is a msgpack {type(m).__name__}, not a map")
    schema, values = _validate(m, kinds, ctx, key_agent)
    return schema.cls(**{schema.attribute(name): v for name, v in values.items()})


_O, _Q, _R = TypeVar("_O"), TypeVar("_Q"), TypeVar("_R")


@dataclass(frozen=True)
class Codec(Generic[_O, _Q, _R]):
    """The decoders of one agent protocol's messages (:data:`LOCKSTEP`, :data:`FREE_RUNNING`): a
    driver decodes with its own protocol's, so a message of the other protocol, or with a field
    of the other protocol, is malformed for it (a :class:`ProtocolError` naming the kind or the
    field). Encoding needs no codec: :func:`encode` knows a message's protocol by its type."""

    output: type[_O]
    request: type[_Q]
    reply: type[_R]

    @property
    def protocol(self) -> str:
        """The protocol's name, as reasons give it: ``lock-step`` or ``free-running``."""
        return _SCHEMAS[self.output].protocol

    def decode_output(self, key_agent_id: int, payload: bytes, ctx: ProtocolContext) -> _O:
        """The protocol's output received on ``agent/<key_agent_id>/y``; its sender must be that id."""
        return _decode(payload, (_SCHEMAS[self.output].kind,), ctx, key_agent_id)

    def decode_request(self, key_agent_id: int, payload: bytes, ctx: ProtocolContext) -> _Q:
        """The protocol's gossip request sent to ``agent/<key_agent_id>/gossip``: its target must
        be that id. The requester's id is in the payload only; the key cannot vouch for it."""
        return _decode(payload, (_SCHEMAS[self.request].kind,), ctx, key_agent_id)

    def decode_reply(self, key_agent_id: int, payload: bytes, ctx: ProtocolContext) -> _R:
        """The protocol's gossip reply on ``agent/<key_agent_id>/gossip``; its sender must be that id."""
        return _decode(payload, (_SCHEMAS[self.reply].kind,), ctx, key_agent_id)


#: The lock-step protocol's codec (:mod:`dpmtl_core.agent_core`).
LOCKSTEP = Codec(Output, GossipRequest, GossipReply)
#: The free-running protocol's codec (:mod:`dpmtl_core.freerun`).
FREE_RUNNING = Codec(FreeOutput, FreeRequest, FreeReply)


def decode_step_record(key_agent_id: int | None, payload: bytes,
                       ctx: ProtocolContext) -> StepRecord:
    """A :class:`StepRecord` of agent ``key_agent_id`` (None: not from a key, e.g. the run log)."""
    return _decode(payload, ("step",), ctx, key_agent_id)


def decode_event(key_agent_id: int | None, payload: bytes, ctx: ProtocolContext) -> Event:
    """An :class:`Event` of agent ``key_agent_id`` (None: not from a key, e.g. the run log)."""
    return _decode(payload, ("event",), ctx, key_agent_id)


def decode_truth(key_agent_id: int | None, payload: bytes,
                 ctx: ProtocolContext) -> StepRecord | Event:
    """Whatever travels on ``truth/<key_agent_id>``: a :class:`StepRecord` or an :class:`Event`."""
    return _decode(payload, ("step", "event"), ctx, key_agent_id)


# -------------------------------------------------------------------------------------- setup

def setup_payload_limit(scenario: Any) -> int:
    """The largest setup payload of ``scenario`` accepted: room for P, V (n × n) and ρ
    ((steps + 2H + 1) × d) at 9 bytes per float plus list headers, and 4 KiB for the rest."""
    n, rows = int(scenario.n), int(scenario.steps) + 2 * int(scenario.horizon) + 1
    matching = 10 * (3 * len(scenario.edges) + 2 * n) if scenario.exchange == "matching" else 0
    return 4096 + 10 * (2 * n * (n + 1) + rows * (int(scenario.dim) + 1)) + matching


def encode_setup(setup: "Setup") -> bytes:
    """The payload of the setup queryable's reply: ``Setup.to_wire()`` (whose ``v`` is the
    setup's schema version) with ``kind`` ``setup``."""
    return msgpack.packb({"kind": "setup", **setup.to_wire()}, use_bin_type=True)


def decode_setup(payload: bytes, scenario: Any) -> "Setup":
    """The :class:`~dpmtl_core.setup.Setup` of ``scenario`` in a setup reply, checked by
    ``Setup.from_wire``; ProtocolError naming the field and the reason otherwise."""
    from dpmtl_core.setup import Setup, SetupError

    if not isinstance(payload, (bytes, bytearray)):
        raise ProtocolError(f"payload is {type(payload).__name__}, not bytes")
    limit = setup_payload_limit(scenario)
    if len(payload) > limit:
        raise ProtocolError(f"setup: payload of {len(payload)} bytes exceeds {limit} for this scenario")
    n, rows = int(scenario.n), int(scenario.steps) + 2 * int(scenario.horizon) + 1
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_str_len=4 * MAX_TEXT, max_bin_len=0,
                            max_ext_len=0, max_map_len=MAX_ITEMS, max_array_len=max(n, rows, MAX_ITEMS))
    except Exception as e:  # msgpack raises several types
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise ProtocolError(f"setup: not a valid msgpack payload ({why})") from None
    if type(m) is not dict:
        raise ProtocolError(f"setup: payload is a msgpack {type(m).__name__}, not a map")
    kind = m.pop("kind", None)
    if kind != "setup":
        raise ProtocolError(f"kind {kind!r} where setup was expected")
    try:
        return Setup.from_wire(m, scenario)
    except SetupError as e:
        raise ProtocolError(str(e)) from None
