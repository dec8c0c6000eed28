"""Wire protocol: keys, schemas, and that decoders reject everything invalid with ProtocolError."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents import protocol as P
from agents.protocol import KeyKind, ProtocolContext, ProtocolError
from dpmtl_core.messages import (EVENT_KINDS, Event, FreeOutput, FreeReply, FreeRequest, GossipReply, GossipRequest,
                                 Output, StepRecord)

pytestmark = pytest.mark.core

CTX = ProtocolContext.of(4, 2, 100)
RUN = "case-study_1"


def record(**changes) -> StepRecord:
    base = dict(t=3, agent=2, s=(1.0, 2.0), u=(0.5, -0.5), y=(1.1, 2.2), zeta=(3.0, 4.0),
                estimate=(1.0, 2.0), active=1, partner=1, rho=(0.25, math.inf), certified=False,
                confidence=0.0, robustness=-0.5, milp_status="optimal", fallback=None,
                objective=math.nan, solve_ms=12.5)
    return StepRecord(**{**base, **changes})


LOCK, FREE = P.LOCKSTEP, P.FREE_RUNNING

EXAMPLES = [
    (1, Output(sender=1, t=0, y=(0.5, -1.0), partner=None), LOCK.decode_output),
    (1, Output(sender=1, t=100, y=(0.0, 1e9), partner=4), LOCK.decode_output),
    (1, Output(sender=1, t=9, y=(0.0, 1.0), asked=(2, 0, 4)), LOCK.decode_output),
    (3, GossipRequest(sender=1, target=3, t=7, zeta=(1.0, 2.0)), LOCK.decode_request),
    (3, GossipRequest(sender=1, target=3, t=7, zeta=(1.0, 2.0), round=2), LOCK.decode_request),
    (3, GossipReply(sender=3, target=1, t=7, zeta=(1.0, 2.0), y=(-1e9, 0.0)), LOCK.decode_reply),
    (3, GossipReply(sender=3, target=1, t=7, zeta=(1.0, 2.0), y=(0.0, 0.0), round=1), LOCK.decode_reply),
    (1, FreeOutput(sender=1, t=3, y=(1.0, 2.0)), FREE.decode_output),
    (1, FreeOutput(sender=1, t=3, y=(1.0, 2.0), exchanges=((2, 5, -1), (4, 7, 7))), FREE.decode_output),
    (2, FreeRequest(sender=1, target=2, t=3, zeta=(0.0, 1.0), xid=25, fresh=True), FREE.decode_request),
    (2, FreeReply(sender=2, target=1, t=3, zeta=(0.0, 1.0), y=(1.0, 1.0), xid=0), FREE.decode_reply),
    (2, record(), P.decode_step_record),
    (2, record(partner=None, fallback="shifted plan", robustness=math.inf, objective=3.5),
     P.decode_truth),
    (2, record(t=0, active=P.NO_AGENT, partner=None), P.decode_step_record),
    (4, Event("neighbour_lost", 4, 9, {"neighbour": 2, "after_ms": 2000.5,
                                       "seen": [1, None, True, "x"], "more": {"a": {}}}),
     P.decode_event),
    (4, Event("start", 4, 0), P.decode_truth),
]


def wire_map(msg) -> dict:
    return msgpack.unpackb(P.encode(msg))


def pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


# ---------------------------------------------------------------------------------------- keys

def test_keys_are_built_and_parsed_back():
    assert P.output_key(RUN, 3) == "dpmtl/case-study_1/agent/3/y"
    assert P.gossip_key(RUN, 3) == "dpmtl/case-study_1/agent/3/gossip"
    assert P.alive_key(RUN, 3) == "dpmtl/case-study_1/agent/3/alive"
    assert P.truth_key(RUN, 3) == "dpmtl/case-study_1/truth/3"
    assert P.recorder_alive_key(RUN) == "dpmtl/case-study_1/recorder/alive"
    for build, kind in [(P.output_key, KeyKind.OUTPUT), (P.gossip_key, KeyKind.GOSSIP),
                        (P.alive_key, KeyKind.ALIVE), (P.truth_key, KeyKind.TRUTH)]:
        assert P.parse_key(RUN, build(RUN, 12)) == (kind, 12)
    assert P.parse_key(RUN, P.recorder_alive_key(RUN)) == (KeyKind.RECORDER_ALIVE, None)
    assert P.setup_key(RUN) == "dpmtl/case-study_1/setup"
    assert P.parse_key(RUN, P.setup_key(RUN)) == (KeyKind.SETUP, None)


def test_wildcards():
    assert P.agent_wildcard(RUN, KeyKind.OUTPUT) == "dpmtl/case-study_1/agent/*/y"
    assert P.agent_wildcard(RUN, KeyKind.ALIVE) == "dpmtl/case-study_1/agent/*/alive"
    assert P.agent_wildcard(RUN, KeyKind.TRUTH) == "dpmtl/case-study_1/truth/*"
    with pytest.raises(ValueError):
        P.agent_wildcard(RUN, KeyKind.RECORDER_ALIVE)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "$x", "x#", "q?", "sp ace", "é", "x" * 65,
                                 None, 3])
def test_bad_run_ids_are_refused(run):
    with pytest.raises(ValueError):
        P.validate_run_id(run)
    with pytest.raises(ValueError):
        P.output_key(run, 1)


@pytest.mark.parametrize("agent", [0, -1, True, "1", 1.0, 2**31])
def test_bad_agent_ids_are_refused(agent):
    with pytest.raises(ValueError):
        P.output_key(RUN, agent)


@pytest.mark.parametrize("key", [
    "dpmtl/other/agent/1/y", "dpmtl/case-study_1/agent/01/y", "dpmtl/case-study_1/agent/0/y",
    "dpmtl/case-study_1/agent/-1/y", "dpmtl/case-study_1/agent/*/y", "dpmtl/case-study_1/agent/1/z",
    "dpmtl/case-study_1/agent/1/y/extra", "dpmtl/case-study_1/truth", "dpmtl/case-study_1/truth/x",
    "dpmtl/case-study_1/recorder/y", "dpmtl/case-study_1/agent/99999999999/y",
    "other/case-study_1/agent/1/y",
    "dpmtl/case-study_1", "", "dpmtl/case-study_1/setup/x",
])
def test_foreign_keys_are_rejected(key):
    with pytest.raises(ProtocolError):
        P.parse_key(RUN, key)


# ------------------------------------------------------------------------------------- context

def test_context():
    assert ProtocolContext.of(3, 2, 10).agents == frozenset({1, 2, 3})
    assert ProtocolContext([5, 7], 1, 0).agents == frozenset({5, 7})
    for bad in [dict(agents=[], d=2, max_t=1), dict(agents=[0], d=2, max_t=1),
                dict(agents=[True], d=2, max_t=1), dict(agents=[1], d=0, max_t=1),
                dict(agents=[1], d=P.MAX_DIM + 1, max_t=1), dict(agents=[1], d=2, max_t=-1),
                dict(agents=[1], d=True, max_t=1)]:
        with pytest.raises(ValueError):
            ProtocolContext(**bad)


# ---------------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("key_agent, msg, decode", EXAMPLES)
def test_round_trip(key_agent, msg, decode):
    payload = P.encode(msg, CTX)
    assert payload == P.encode(msg)
    back = decode(key_agent, payload, CTX)
    assert type(back) is type(msg)
    assert P.encode(back) == payload
    m = msgpack.unpackb(payload)
    assert m["v"] == 1 and isinstance(m["kind"], str)


def test_schemas_cover_every_field_of_the_message_classes():
    for schema in P._BY_KIND.values():
        assert {schema.attribute(name) for name in schema.fields} == {
            f.name for f in dataclasses.fields(schema.cls)}, schema.kind


def test_every_field_is_on_the_wire():
    """No field is left out at its default: a payload has exactly its kind's fields."""
    for _, msg, _ in EXAMPLES:
        wire = wire_map(msg)
        assert set(wire) - {"v", "kind"} == set(P._SCHEMAS[type(msg)].fields), msg


# A message of each protocol, the other protocol's decoder of its role, and the kind's protocol.
CROSSED = [
    (1, Output(1, 3, (1.0, 2.0), 2), FREE.decode_output, "lock-step"),
    (2, GossipRequest(1, 2, 3, (0.0, 1.0)), FREE.decode_request, "lock-step"),
    (1, GossipReply(1, 2, 3, (0.0, 1.0), (1.0, 1.0)), FREE.decode_reply, "lock-step"),
    (1, FreeOutput(1, 3, (1.0, 2.0), ((2, 5, 5),)), LOCK.decode_output, "free-running"),
    (2, FreeRequest(1, 2, 3, (0.0, 1.0), 25), LOCK.decode_request, "free-running"),
    (1, FreeReply(1, 2, 3, (0.0, 1.0), (1.0, 1.0), 25), LOCK.decode_reply, "free-running"),
]


@pytest.mark.parametrize("key_agent, msg, decode, protocol", CROSSED)
def test_a_message_of_the_other_protocol_is_rejected_naming_its_kind(key_agent, msg, decode, protocol):
    kind = P._SCHEMAS[type(msg)].kind
    with pytest.raises(ProtocolError) as e:
        decode(key_agent, P.encode(msg, CTX), CTX)
    assert e.value.reason.startswith(f"kind {kind!r} is a message of the {protocol} protocol, where the "), e.value.reason


@pytest.mark.parametrize("msg, decode, field, value, protocol", [
    (Output(1, 3, (1.0, 2.0)), LOCK.decode_output, "exchanges", [], "free-running"),
    (GossipRequest(2, 1, 3, (0.0, 1.0)), LOCK.decode_request, "xid", 0, "free-running"),
    (GossipReply(1, 2, 3, (0.0, 1.0), (1.0, 1.0)), LOCK.decode_reply, "fresh", False, "free-running"),
    (FreeOutput(1, 3, (1.0, 2.0)), FREE.decode_output, "partner", None, "lock-step"),
    (FreeOutput(1, 3, (1.0, 2.0)), FREE.decode_output, "asked", [], "lock-step"),
    (FreeRequest(2, 1, 3, (0.0, 1.0), 25), FREE.decode_request, "round", 0, "lock-step"),
    (FreeReply(1, 2, 3, (0.0, 1.0), (1.0, 1.0), 25), FREE.decode_reply, "round", 0, "lock-step"),
])
def test_a_field_of_the_other_protocol_is_rejected_by_name(msg, decode, field, value, protocol):
    """Even under this protocol's kind (the form the one shared schema used to accept)."""
    m = wire_map(msg)
    m[field] = value
    with pytest.raises(ProtocolError) as e:
        decode(1, pack(m), CTX)
    kind = P._SCHEMAS[type(msg)].kind
    assert e.value.reason == f"{kind}: field(s) {field} of the {protocol} protocol in a {decode.__self__.protocol} message"


@pytest.mark.parametrize("field, value, reason", [
    ("exchanges", [[2, 5]], "triples"), ("exchanges", [[9, 5, 5]], "not an agent"),
    ("exchanges", [[2, -2, 5]], "out of range"), ("exchanges", 3, "expected an array"),
])
def test_bad_free_running_output_fields_are_rejected(field, value, reason):
    m = wire_map(FreeOutput(1, 3, (1.0, 2.0)))
    m[field] = value
    with pytest.raises(P.ProtocolError, match=reason):
        FREE.decode_output(1, pack(m), CTX)


@pytest.mark.parametrize("field, bad, reason", [
    ("xid", -1, "-1 is out of range"), ("xid", "7", "expected an int"), ("xid", None, "expected an int"),
    ("fresh", 1, "expected a bool"),
])
def test_bad_exchange_ids_and_fresh_flags_are_rejected(field, bad, reason):
    m = wire_map(FreeRequest(1, 2, 3, (0.0, 1.0), 25))
    m[field] = bad
    with pytest.raises(P.ProtocolError, match=f"field '{field}': {reason}"):
        FREE.decode_request(2, pack(m), CTX)


@pytest.mark.parametrize("msg, decode, field, bad, reason", [
    (Output(1, 3, (1.0, 2.0)), LOCK.decode_output, "asked", [2, 9], "9 is not an agent"),
    (Output(1, 3, (1.0, 2.0)), LOCK.decode_output, "asked", None, "expected an array"),
    (GossipRequest(1, 2, 3, (0.0, 1.0)), LOCK.decode_request, "round", -1, "-1 is out of range"),
    (GossipReply(2, 1, 3, (0.0, 1.0), (0.0, 0.0)), LOCK.decode_reply, "round", 1.0, "expected an int"),
])
def test_bad_gossip_round_fields_are_rejected(msg, decode, field, bad, reason):
    m = wire_map(msg)
    m[field] = bad
    with pytest.raises(P.ProtocolError, match=f"field '{field}': {reason}"):
        decode(2 if isinstance(msg, GossipRequest) else msg.sender, pack(m), CTX)


def test_event_kind_travels_as_event():
    assert wire_map(Event("fallback", 1, 2)) == {
        "v": 1, "kind": "event", "event": "fallback", "agent": 1, "t": 2, "detail": {}}


def test_numpy_scalars_encode_as_plain_values():
    msg = record(t=np.int64(3), s=np.array([1.0, 2.0]), certified=np.bool_(True),
                 confidence=np.float64(0.9))
    back = P.decode_step_record(2, P.encode(msg, CTX), CTX)
    assert back.t == 3 and back.s == (1.0, 2.0) and back.certified is True


def test_longest_text_of_widest_characters_round_trips():
    msg = record(milp_status="\U0001F600" * P.MAX_TEXT)
    assert P.decode_step_record(2, P.encode(msg, CTX), CTX).milp_status == msg.milp_status


def test_ints_in_vectors_decode_and_encode_as_floats():
    m = wire_map(Output(1, 2, (1.0, 2.0)))
    m["y"] = [1, -2]
    assert LOCK.decode_output(1, pack(m), CTX).y == (1.0, -2.0)
    assert P.encode(Output(1, 2, (1, -2))) == P.encode(Output(1, 2, (1.0, -2.0)))


# ---------------------------------------------------------------------------------- rejections

def _output(**changes) -> bytes:
    return pack({**wire_map(Output(1, 5, (1.0, 2.0), 2)), **changes})


def _without(msg, field) -> bytes:
    m = wire_map(msg)
    del m[field]
    return pack(m)


REJECTED_OUTPUTS = [
    (b"", "not a valid msgpack"),
    (b"\xc1", "not a valid msgpack"),
    (P.encode(Output(1, 5, (1.0, 2.0)))[:-1], "not a valid msgpack"),
    (P.encode(Output(1, 5, (1.0, 2.0))) + b"\x00", "not a valid msgpack"),
    (pack([1, 2]), "not a map"),
    (pack(7), "not a map"),
    (pack({1: 2}), "not a valid msgpack"),                 # strict_map_key
    (b"\x81\xa1v\xa2\xff\xfe", "not a valid msgpack"),       # invalid UTF-8
    (pack(msgpack.ExtType(1, b"x")), "not a valid msgpack"),
    (_without(Output(1, 5, (1.0, 2.0)), "v"), "version"),
    (_output(v=2), "version"),
    (_output(v=True), "version"),
    (_output(v=1.0), "version"),
    (_without(Output(1, 5, (1.0, 2.0)), "kind"), "kind"),
    (_output(kind="gossip_reply"), "kind"),
    (_output(kind=["output"]), "kind"),
    (_without(Output(1, 5, (1.0, 2.0)), "partner"), "missing field(s) partner"),
    (_without(Output(1, 5, (1.0, 2.0)), "asked"), "missing field(s) asked"),
    (_output(extra=1), "unknown field(s) extra"),
    (_output(sender=True), "field 'sender': expected an int, got bool"),
    (_output(t=True), "field 't': expected an int, got bool"),
    (_output(t=5.0), "field 't': expected an int, got float"),
    (_output(t="5"), "field 't': expected an int"),
    (_output(t=-1), "out of range"),
    (_output(t=101), "out of range"),
    (_output(t=2**64 - 1), "out of range"),
    (_output(y=[1.0]), "vector of length 1, expected 2"),
    (_output(y=[1.0, 2.0, 3.0]), "vector of length 3"),
    (_output(y=(1.0, 2.0, 3.0) * 30), "vector of length 90"),
    (_output(y=[1] * (P.MAX_ROUNDS + 1)), "not a valid msgpack"),   # longer than any array allowed
    (_output(asked=[2] * (P.MAX_ROUNDS + 1)), "not a valid msgpack"),
    (_output(y={"x": 1.0}), "expected an array"),
    (_output(y=[1.0, True]), "expected a number, got bool"),
    (_output(y=[1.0, None]), "expected a number"),
    (_output(y=[1.0, "2"]), "expected a number"),
    (_output(y=[1.0, math.nan]), "NaN"),
    (_output(y=[math.inf, 1.0]), "out of range"),
    (_output(y=[-math.inf, 1.0]), "out of range"),
    (_output(y=[1e10, 1.0]), "out of range"),
    (_output(y=[1.0, -1.000001e9]), "out of range"),
    (_output(sender=2), "does not match key agent 1"),
    (_output(partner=1), "partner equals sender"),
    (_output(partner=9), "9 is not an agent of this run"),
    (_output(partner=0), "out of range"),
    (_output(partner=b"\x01"), "not a valid msgpack"),        # bin is never valid
    (_output(extra="x" * (P.MAX_PAYLOAD_BYTES + 1)), "exceeds"),
    (pack({"v": 1, "kind": "output", "x": "é" * (P.MAX_TEXT * 2 + 1)}), "not a valid msgpack"),
]


@pytest.mark.parametrize("payload, reason", REJECTED_OUTPUTS)
def test_bad_outputs_are_rejected(payload, reason):
    with pytest.raises(ProtocolError) as e:
        LOCK.decode_output(1, payload, CTX)
    assert reason in e.value.reason


@pytest.mark.parametrize("rounds", [65, 98, P.MAX_ROUNDS])
def test_an_output_names_a_partner_in_each_of_up_to_max_rounds_rounds(rounds):
    """A generated swarm of 16 agents gossips 98 rounds a step: its outputs must travel (the
    array limit was once 64, and every output of such a run was dropped as malformed)."""
    ctx = ProtocolContext.of(70_000, 2, 100)          # ids above 65535: 5 bytes each
    msg = Output(1, 5, (1.0, 2.0), None, asked=tuple((r % 3) * 35_000 for r in range(rounds)))
    payload = P.encode(msg, ctx)
    assert len(payload) <= P.MAX_PAYLOAD_BYTES
    assert LOCK.decode_output(1, payload, ctx) == msg


def test_other_arrays_stay_short_though_asked_may_be_long():
    long = [[2, 1, 1]] * (P.MAX_ITEMS + 1)
    payload = pack({**wire_map(FreeOutput(1, 5, (1.0, 2.0), ())), "exchanges": long})
    with pytest.raises(ProtocolError, match="65 entries exceed 64"):
        FREE.decode_output(1, payload, CTX)


def test_payload_must_be_bytes():
    with pytest.raises(ProtocolError, match="not bytes"):
        LOCK.decode_output(1, "text", CTX)  # type: ignore[arg-type]


def test_gossip_ids_are_checked():
    request = wire_map(GossipRequest(1, 3, 7, (1.0, 2.0)))
    with pytest.raises(ProtocolError, match="target 3 does not match key agent 2"):
        LOCK.decode_request(2, pack(request), CTX)
    with pytest.raises(ProtocolError, match="sender equals target"):
        LOCK.decode_request(3, pack({**request, "sender": 3}), CTX)
    with pytest.raises(ProtocolError, match="9 is not an agent"):
        LOCK.decode_request(9, pack({**request, "target": 9}), CTX)
    with pytest.raises(ProtocolError, match="kind 'gossip_request' where gossip_reply"):
        LOCK.decode_reply(3, pack(request), CTX)
    reply = wire_map(GossipReply(3, 1, 7, (1.0, 2.0), (0.0, 0.0)))
    with pytest.raises(ProtocolError, match="sender 3 does not match key agent 1"):
        LOCK.decode_reply(1, pack(reply), CTX)
    with pytest.raises(ProtocolError, match="target equals sender"):
        LOCK.decode_reply(3, pack({**reply, "target": 3}), CTX)
    with pytest.raises(ProtocolError, match="field 'target': 5 is not an agent"):
        LOCK.decode_reply(3, pack({**reply, "target": 5}), CTX)
    with pytest.raises(ProtocolError, match="field 'y': vector of length 3"):
        LOCK.decode_reply(3, pack({**reply, "y": [0.0] * 3}), CTX)


@pytest.mark.parametrize("changes, reason", [
    (dict(confidence=1.5), "out of range"),
    (dict(confidence=math.nan), "NaN"),
    (dict(rho=[-0.1, 1.0]), "out of range"),
    (dict(rho=[-math.inf, 1.0]), "out of range"),
    (dict(rho=[math.nan, 1.0]), "NaN"),
    (dict(objective=math.inf), "out of range"),
    (dict(solve_ms=-1.0), "out of range"),
    (dict(certified=1), "expected a bool, got int"),
    (dict(milp_status=""), "string of length 0"),
    (dict(milp_status=None), "expected a string"),
    (dict(fallback=""), "string of length 0"),
    (dict(active=5), "5 is not an agent"),
    (dict(active=False), "expected an int, got bool"),
    (dict(active=-1), "out of range"),
    (dict(partner=2), "partner equals agent"),
    (dict(agent=3), "does not match key agent 2"),
    (dict(u=[0.0]), "vector of length 1"),
    (dict(t=101), "out of range"),
])
def test_bad_step_records_are_rejected(changes, reason):
    payload = pack({**wire_map(record()), **changes})
    with pytest.raises(ProtocolError) as e:
        P.decode_truth(2, payload, CTX)
    assert reason in e.value.reason


@pytest.mark.parametrize("detail, reason", [
    ({"x": b"bytes"}, "not a valid msgpack"),
    ({"x": math.nan}, "NaN"),
    ({"x": math.inf}, "out of range"),
    ({"x": 2**53 + 1}, "out of range"),
    ({"": 1}, "string of length 0"),
    ({"x": {"y": {"z": {"w": {"deep": 1}}}}}, "nested deeper"),
    ({"x": [0] * (P.MAX_ITEMS + 1)}, "entries exceed"),
    ([1, 2], "expected a map"),
])
def test_bad_event_details_are_rejected(detail, reason):
    payload = pack({**wire_map(Event("bad_message", 2, 1)), "detail": detail})
    with pytest.raises(ProtocolError) as e:
        P.decode_event(2, payload, CTX)
    assert reason in e.value.reason


def test_unknown_event_kind_is_rejected():
    payload = pack({**wire_map(Event("end", 2, 1)), "event": "explode"})
    with pytest.raises(ProtocolError, match="unknown event 'explode'"):
        P.decode_event(2, payload, CTX)


def test_encode_refuses_what_receivers_would_reject():
    with pytest.raises(ProtocolError, match="NaN"):
        P.encode(Output(1, 2, (math.nan, 0.0)))
    with pytest.raises(ProtocolError, match="expected an int, got bool"):
        P.encode(Output(1, True, (0.0, 0.0)))  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="is not an agent"):
        P.encode(Output(7, 2, (0.0, 0.0)), CTX)
    with pytest.raises(ProtocolError, match="vector of length 3"):
        P.encode(Output(1, 2, (0.0, 0.0, 0.0)), CTX)
    with pytest.raises(ProtocolError, match="exceeds"):
        P.encode(Event("bad_message", 1, 2, {f"k{i}": "x" * 1000 for i in range(40)}))
    with pytest.raises(TypeError):
        P.encode({"v": 1})  # type: ignore[arg-type]


# ------------------------------------------------------------------------------- properties

DECODERS = [LOCK.decode_output, LOCK.decode_request, LOCK.decode_reply, FREE.decode_output, FREE.decode_request,
            FREE.decode_reply, P.decode_step_record, P.decode_event, P.decode_truth]
DECODER_OF = {Output: LOCK.decode_output, GossipRequest: LOCK.decode_request, GossipReply: LOCK.decode_reply,
              FreeOutput: FREE.decode_output, FreeRequest: FREE.decode_request, FreeReply: FREE.decode_reply,
              StepRecord: P.decode_step_record, Event: P.decode_event}


@st.composite
def contexts(draw) -> ProtocolContext:
    agents = draw(st.frozensets(st.integers(1, 40), min_size=2, max_size=5))
    return ProtocolContext(agents, draw(st.integers(1, 3)), draw(st.integers(0, 30)))


finite = st.floats(-P.MAX_ABS, P.MAX_ABS, allow_nan=False)
texts = st.text(min_size=1, max_size=12)
detail_scalars = (st.none() | st.booleans() | st.integers(-(2**53), 2**53)
                  | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8))
detail_values = st.recursive(detail_scalars, lambda inner: st.lists(inner, max_size=3)
                             | st.dictionaries(texts, inner, max_size=3), max_leaves=6)


@st.composite
def messages(draw, ctx: ProtocolContext):
    """A valid message of any kind under ``ctx``, and the key agent id it travels under."""
    agents = sorted(ctx.agents)
    me = draw(st.sampled_from(agents))
    other = st.sampled_from([a for a in agents if a != me])
    t = draw(st.integers(0, ctx.max_t))

    def vec(element=finite):
        return tuple(draw(st.lists(element, min_size=ctx.d, max_size=ctx.d)))

    rounds = st.integers(0, 5)
    xids = st.integers(0, P.MAX_INT)
    kind = draw(st.sampled_from(["output", "request", "reply", "free_output", "free_request", "free_reply", "step",
                                 "event"]))
    if kind == "output":
        asked = draw(st.lists(st.just(0) | other, max_size=4))
        return me, Output(me, t, vec(), draw(st.none() | other), tuple(asked))
    if kind == "request":
        return me, GossipRequest(draw(other), me, t, vec(), draw(rounds))
    if kind == "reply":
        return me, GossipReply(me, draw(other), t, vec(), vec(), draw(rounds))
    if kind == "free_output":
        exchanges = draw(st.lists(st.tuples(other, st.integers(-1, 99), st.integers(-1, 99)), max_size=3))
        return me, FreeOutput(me, t, vec(), tuple(exchanges))
    if kind == "free_request":
        return me, FreeRequest(draw(other), me, t, vec(), draw(xids), draw(st.booleans()))
    if kind == "free_reply":
        return me, FreeReply(me, draw(other), t, vec(), vec(), draw(xids), draw(st.booleans()))
    if kind == "event":
        detail = draw(st.dictionaries(texts, detail_values, max_size=4))
        return me, Event(draw(st.sampled_from(EVENT_KINDS)), me, t, detail)
    return me, StepRecord(
        t=t, agent=me, s=vec(), u=vec(), y=vec(), zeta=vec(), estimate=vec(),
        active=draw(st.sampled_from([P.NO_AGENT, *agents])), partner=draw(st.none() | other),
        rho=vec(st.floats(0, P.MAX_ABS) | st.just(math.inf)), certified=draw(st.booleans()),
        confidence=draw(st.floats(0, 1)),
        robustness=draw(finite | st.sampled_from([math.nan, math.inf, -math.inf])),
        milp_status=draw(texts), fallback=draw(st.none() | texts),
        objective=draw(finite | st.just(math.nan)), solve_ms=draw(st.floats(0, P.MAX_ABS)))


def _is_vector(v, ctx, ok=lambda x: math.isfinite(x) and abs(x) <= 1e9) -> bool:
    return type(v) is tuple and len(v) == ctx.d and all(type(x) is float and ok(x) for x in v)


def _is_agent(a, ctx) -> bool:
    return type(a) is int and a in ctx.agents


def _is_text(s) -> bool:
    return type(s) is str and 1 <= len(s) <= P.MAX_TEXT


def assert_valid(msg, key_agent: int | None, ctx: ProtocolContext) -> None:
    """An independent statement of what a decoded message must satisfy."""
    assert type(msg.t) is int and 0 <= msg.t <= ctx.max_t
    if isinstance(msg, (Output, FreeOutput)):
        assert msg.sender == key_agent and _is_agent(msg.sender, ctx) and _is_vector(msg.y, ctx)
        if isinstance(msg, Output):
            assert msg.partner is None or (_is_agent(msg.partner, ctx) and msg.partner != msg.sender)
            assert type(msg.asked) is tuple and all(type(a) is int and a == 0 or _is_agent(a, ctx) for a in msg.asked)
        else:
            assert type(msg.exchanges) is tuple and all(
                type(e) is tuple and len(e) == 3 and _is_agent(e[0], ctx)
                and all(type(x) is int and -1 <= x <= P.MAX_INT for x in e[1:]) for e in msg.exchanges)
    elif isinstance(msg, (GossipRequest, GossipReply, FreeRequest, FreeReply)):
        request = isinstance(msg, (GossipRequest, FreeRequest))
        assert (msg.target if request else msg.sender) == key_agent
        assert _is_agent(msg.sender, ctx) and _is_agent(msg.target, ctx) and msg.sender != msg.target
        assert _is_vector(msg.zeta, ctx) and (request or _is_vector(msg.y, ctx))
        if isinstance(msg, (GossipRequest, GossipReply)):
            assert type(msg.round) is int and 0 <= msg.round <= P.MAX_INT
        else:
            assert type(msg.xid) is int and 0 <= msg.xid <= P.MAX_INT and type(msg.fresh) is bool
    elif isinstance(msg, StepRecord):
        assert msg.agent == key_agent and _is_agent(msg.agent, ctx)
        assert _is_agent(msg.active, ctx) or (type(msg.active) is int and msg.active == 0)
        assert msg.partner is None or (_is_agent(msg.partner, ctx) and msg.partner != msg.agent)
        for v in (msg.s, msg.u, msg.y, msg.zeta, msg.estimate):
            assert _is_vector(v, ctx)
        assert _is_vector(msg.rho, ctx, lambda x: x == math.inf or 0 <= x <= 1e9)
        assert type(msg.certified) is bool and type(msg.confidence) is float
        assert 0 <= msg.confidence <= 1
        assert type(msg.robustness) is float and (not math.isfinite(msg.robustness)
                                                  or abs(msg.robustness) <= 1e9)
        assert type(msg.objective) is float and (math.isnan(msg.objective)
                                                 or abs(msg.objective) <= 1e9)
        assert type(msg.solve_ms) is float and 0 <= msg.solve_ms <= 1e9
        assert _is_text(msg.milp_status) and (msg.fallback is None or _is_text(msg.fallback))
    else:
        assert isinstance(msg, Event) and msg.kind in EVENT_KINDS
        assert msg.agent == key_agent and _is_agent(msg.agent, ctx)
        assert type(msg.detail) is dict
    again = P.encode(msg, ctx)  # what was accepted is a valid message: it re-encodes ...
    assert P.encode(DECODER_OF[type(msg)](key_agent, again, ctx), ctx) == again  # ... and back


def check_all_decoders(payload, key_agent: int, ctx: ProtocolContext) -> None:
    for decode in DECODERS:
        try:
            msg = decode(key_agent, payload, ctx)
        except ProtocolError:
            continue
        assert_valid(msg, key_agent, ctx)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=10)
    | st.binary(max_size=10),
    lambda inner: st.lists(inner, max_size=5)
    | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=15)

FIELDS = sorted({name for s in P._BY_KIND.values() for name in s.fields})
message_like_maps = st.fixed_dictionaries(
    {"v": st.just(1) | msgpack_values,
     "kind": st.sampled_from(sorted(P._BY_KIND)) | msgpack_values},
    optional={name: msgpack_values | st.integers(0, 5) | st.lists(finite, max_size=3)
              for name in FIELDS})

PROPERTY = settings(max_examples=300, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@PROPERTY
@given(st.data())
def test_valid_messages_round_trip(data):
    ctx = data.draw(contexts())
    key_agent, msg = data.draw(messages(ctx))
    payload = P.encode(msg, ctx)
    assert P.encode(msg) == payload
    assert_valid(DECODER_OF[type(msg)](key_agent, payload, ctx), key_agent, ctx)
    check_all_decoders(payload, key_agent, ctx)


@PROPERTY
@given(st.binary(max_size=300), st.integers(-2, 45), contexts())
def test_arbitrary_bytes_raise_only_protocol_error(payload, key_agent, ctx):
    check_all_decoders(payload, key_agent, ctx)


@PROPERTY
@given(msgpack_values | message_like_maps, st.integers(-2, 45), contexts())
def test_arbitrary_msgpack_values_raise_only_protocol_error(value, key_agent, ctx):
    check_all_decoders(pack(value), key_agent, ctx)


def near_misses(ctx: ProtocolContext, key_agent: int) -> tuple[list, list]:
    """Scalars and containers that are almost right somewhere: the edges of every rule."""
    scalars = [True, False, None, 0, -1, 1, 0.5, 2.0, math.nan, math.inf, -math.inf, 1e9, 1e10,
               -1e10, "", "x", 2**64 - 1, -(2**63), ctx.max_t, ctx.max_t + 1, key_agent,
               min(ctx.agents), max(ctx.agents) + 1]
    containers = [[], {}, [0.0] * (ctx.d - 1), [0.0] * (ctx.d + 1), {"x": 1.0},
                  *([x] * ctx.d for x in (math.nan, True, 1e10, None, "1"))]
    return scalars, containers


@PROPERTY
@given(st.data())
def test_random_corruptions_are_rejected_or_valid(data):
    ctx = data.draw(contexts())
    key_agent, msg = data.draw(messages(ctx))
    m = wire_map(msg)
    name = data.draw(st.sampled_from(sorted(m) + ["extra"]))
    if data.draw(st.booleans()):
        m.pop(name, None)
    else:
        m[name] = data.draw(msgpack_values | st.integers(-1, 45) | finite)
    check_all_decoders(pack(m), data.draw(st.sampled_from([key_agent, key_agent + 1])), ctx)


@settings(PROPERTY, max_examples=100)
@given(st.data())
def test_every_single_field_corruption_is_rejected_or_valid(data):
    ctx = data.draw(contexts())
    key_agent, msg = data.draw(messages(ctx))
    decode = DECODER_OF[type(msg)]
    m = wire_map(msg)
    scalars, containers = near_misses(ctx, key_agent)
    corrupted = [{**m, "extra": 0}] + [{k: v for k, v in m.items() if k != name} for name in m]
    for name, value in m.items():
        corrupted += [{**m, name: bad} for bad in scalars + containers]
        if type(value) is list and value:
            corrupted += [{**m, name: [bad, *value[1:]]} for bad in scalars]
    for corrupt in corrupted:
        try:
            got = decode(key_agent, pack(corrupt), ctx)
        except ProtocolError:
            continue
        assert_valid(got, key_agent, ctx)


@PROPERTY
@given(st.data())
def test_truncated_valid_messages_are_rejected(data):
    ctx = data.draw(contexts())
    key_agent, msg = data.draw(messages(ctx))
    payload = P.encode(msg, ctx)
    cut = data.draw(st.integers(0, len(payload) - 1))
    for decode in DECODERS:
        with pytest.raises(ProtocolError):
            decode(key_agent, payload[:cut], ctx)


# ------------------------------------------------------------------------------------- setup

@pytest.fixture(scope="module")
def setup_of_case():
    from dpmtl_core import scenario
    from dpmtl_core.setup import Setup

    sc = scenario.load("case_study").with_run(steps=4)
    return sc, Setup.of(sc)


def test_a_setup_payload_round_trips_exactly(setup_of_case):
    sc, setup = setup_of_case
    payload = P.encode_setup(setup)
    assert len(payload) <= P.setup_payload_limit(sc)
    assert msgpack.unpackb(payload)["kind"] == "setup"
    back = P.decode_setup(payload, sc)
    assert back.digest() == setup.digest() and back.design.V.tobytes() == setup.design.V.tobytes()


def test_bad_setup_payloads_are_rejected_with_a_reason(setup_of_case):
    sc, setup = setup_of_case
    wire = {"kind": "setup", **setup.to_wire()}
    cases = [
        (b"\xc1", "not a valid msgpack payload"),
        (pack([1, 2]), "not a map"),
        (pack({**wire, "kind": "output"}), "kind 'output' where setup was expected"),
        (pack({**wire, "P": [[1.0, 0.0, 0.0, 0.0]] * 4}), "setup: P: P[0, 0] = 1.0, but the diagonal must be 0"),
        (pack({**wire, "rho": wire["rho"][:-1]}), "setup: rho: expected"),
        (b"\x80" + b"\x00" * P.setup_payload_limit(sc), "exceeds"),
    ]
    for payload, reason in cases:
        with pytest.raises(ProtocolError) as e:
            P.decode_setup(payload, sc)
        assert reason in e.value.reason, (reason, e.value.reason)
