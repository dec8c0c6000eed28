"""Hostile input against a live run (docs/design.md D7): a flood of bad messages changes nothing.

The property tests of the decoders (arbitrary bytes and arbitrary msgpack values raise only
ProtocolError; corrupted, truncated and near-miss messages are rejected or valid) are in
``tests/test_protocol.py``. This file checks the running system: while a four-agent run goes over
Zenoh in the default profile (no access control, so anyone who reaches the router can inject), a
client floods every agent's keys. The run must complete with exactly the records of a clean
in-process run with the same seed, every agent must have rejected messages, and each rejection
must be logged with its reason.

What the flood may contain: only messages that *validation rejects* — by the wire protocol
(``agents/protocol.py``) or by the agent core's rules (a gossip request from an agent that is not
the step's active neighbour). A forged but valid-looking message — an Output on agent j's key with
sender j and a step of the run, or a gossip request from the step's real active neighbour — would
be accepted in the default profile and could change the results; keeping such forgeries out is
the secure profile's job (``tests/test_security.py`` attacks a run with exactly those). For the
same reason there are no in-range past steps here: an agent ignores a neighbour's output for a
step it has finished without counting it, since a late duplicate is not an attack.

The flood is as fast as the agents reject it, and no faster (``BACKLOG``): an agent's loop takes
its messages in arrival order, so a flood it cannot keep up with delays its real messages
without bound, and a gossip request that waits in the partner's inbox past the gossip time-out
(half the barrier time-out) makes the requester publish without a partner. Both sides then skip
the exchange consistently, but the records differ from the clean run's and the runtime records
no event for an abandoned exchange; that limit of the agent is not what this test measures.
"""

from __future__ import annotations

import json
import math
import os
import queue
import threading
import time
from collections import Counter

import msgpack
import pytest
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.protocol import ProtocolContext, ProtocolError
from agents.runlog import SUMMARY_FILE, read_run
from dpmtl_core import scenario
from dpmtl_core.messages import Event
from tests.support import SMOKE_STEPS, Launched, comparable

#: Steps of the flooded run (those of the in-process reference run, ``inproc_records``).
STEPS = SMOKE_STEPS
N = 4
#: Upper bound on the flood rate (messages per second, all kinds together). DPMTL_FLOOD_RATE
#: overrides it (e.g. to measure how much flood a machine takes).
MAX_RATE = float(os.environ.get("DPMTL_FLOOD_RATE", "3000"))
#: Most flood messages an agent may have received and not yet rejected (the flooder counts the
#: agents' ``bad_message`` events, which anyone reads in the default profile). An agent handles
#: its inbox in order, so a real message (a neighbour's output, a gossip request or reply) waits
#: behind at most this many rejections, whatever the machine's speed. Without the bound the flood
#: outruns a loaded agent, the backlog grows without limit, and once a gossip request waits longer
#: than the gossip time-out the exchange is abandoned: the records change (a partner is null),
#: and no event says why (see the module docstring).
BACKLOG = 256
#: A 1 MiB payload (far beyond the 16 KiB limit) is sent once every this many rounds.
HUGE_EVERY = 20
CASE = scenario.load("case_study").with_run(steps=STEPS)
CTX = ProtocolContext.of(N, CASE.dim, STEPS - 1)


def pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def other(agent: int) -> int:
    return agent % N + 1


def bad_outputs(j: int) -> list[tuple[str, bytes]]:
    """(what is wrong, payload) of outputs for ``agent/<j>/y`` that validation rejects."""
    good = {"v": 1, "kind": "output", "sender": j, "t": 0, "y": [0.5, -0.5], "partner": None, "asked": []}
    return [
        ("not msgpack", b"\xc1\xc1\xc1"),
        ("empty", b""),
        ("truncated", pack(good)[:-4]),
        ("not a map", pack([1, 2, 3])),
        ("schema version 2", pack({**good, "v": 2})),
        ("no schema version", pack({k: v for k, v in good.items() if k != "v"})),
        ("wrong kind", pack({**good, "kind": "gossip_reply"})),
        ("unknown field", pack({**good, "extra": 1})),
        ("missing field", pack({k: v for k, v in good.items() if k != "y"})),
        ("NaN", pack({**good, "y": [math.nan, 0.0]})),
        ("inf", pack({**good, "y": [math.inf, 0.0]})),
        ("-inf", pack({**good, "y": [0.0, -math.inf]})),
        ("huge number", pack({**good, "y": [1e300, 0.0]})),
        ("bool as number", pack({**good, "y": [True, 0.0]})),
        ("string as number", pack({**good, "y": ["1", 0.0]})),
        ("wrong dimension", pack({**good, "y": [0.0, 0.0, 0.0]})),
        ("array of 65", pack({**good, "y": [0.0] * 65})),
        ("huge array", pack({**good, "y": [0.0] * 4000})),  # 36 kB: over the size limit
        ("step from the past (-1)", pack({**good, "t": -1})),
        ("step after the run", pack({**good, "t": STEPS})),
        ("step from the far future", pack({**good, "t": 2**40})),
        ("step as bool", pack({**good, "t": True})),
        ("step as float", pack({**good, "t": 1.0})),
        ("claims another sender", pack({**good, "sender": other(j)})),
        ("sender not in the run", pack({**good, "sender": 99})),
        ("partner is the sender", pack({**good, "partner": j})),
        ("partner not in the run", pack({**good, "partner": 99})),
        ("a free-running output", pack({**{k: v for k, v in good.items() if k not in ("partner", "asked")},
                                        "kind": "free_output", "exchanges": []})),
        ("a free-running field", pack({**good, "exchanges": []})),
    ]


def non_neighbour(i: int) -> int:
    return next(a for a in range(1, N + 1) if a != i and a not in CASE.neighbours(i))


def bad_requests(i: int) -> list[tuple[str, bytes]]:
    """(what is wrong, payload) of gossip requests to ``agent/<i>/gossip`` that are rejected: by
    the protocol, or by the core (the sender is not a neighbour, so never the step's active one)."""
    sender = CASE.neighbours(i)[0]
    good = {"v": 1, "kind": "gossip_request", "sender": sender, "target": i, "t": 1, "zeta": [0.5, 0.5], "round": 0}
    return [
        ("not msgpack", b"\xc1"),
        ("empty", b""),
        ("schema version 0", pack({**good, "v": 0})),
        ("wrong kind", pack({**good, "kind": "output"})),
        ("NaN", pack({**good, "zeta": [0.0, math.nan]})),
        ("inf", pack({**good, "zeta": [math.inf, 0.0]})),
        ("huge array", pack({**good, "zeta": [1.0] * 4000})),
        ("claims another target", pack({**good, "target": other(i)})),
        ("sender is the target", pack({**good, "sender": i})),
        ("sender not in the run", pack({**good, "sender": 99})),
        ("step from the past (-1)", pack({**good, "t": -1})),
        ("step after the run", pack({**good, "t": STEPS})),
        ("a free-running request", pack({**{k: v for k, v in good.items() if k != "round"},
                                         "kind": "free_request", "xid": 0, "fresh": False})),
        # valid on the wire; the core refuses it (counted and logged like the others)
        ("sender not a neighbour", pack({**good, "sender": non_neighbour(i), "t": 1})),
        ("sender not a neighbour, later step", pack({**good, "sender": non_neighbour(i), "t": STEPS - 1})),
    ]


def bad_replies(sender: int, target: int, t: int) -> list[tuple[str, bytes]]:
    """Replies a hijacker sends back on ``agent/<sender>/gossip`` to a real request of ``target``."""
    good = {"v": 1, "kind": "gossip_reply", "sender": sender, "target": target, "t": t,
            "zeta": [0.5, 0.5], "y": [0.5, 0.5], "round": 0}
    return [
        ("not msgpack", b"\xc1"),
        ("schema version 2", pack({**good, "v": 2})),
        ("NaN", pack({**good, "zeta": [math.nan, 0.0]})),
        ("claims another sender", pack({**good, "sender": other(sender)})),
        ("for another agent", pack({**good, "target": sender})),
        ("step after the run", pack({**good, "t": STEPS})),
    ]


def bad_truth(j: int) -> list[tuple[str, bytes]]:
    """Malformed payloads on ``truth/<j>`` (for the recorder)."""
    return [("not msgpack", b"\xc1"), ("schema version 2", pack({"v": 2, "kind": "event"})),
            ("claims another agent", P.encode(Event("start", other(j), 0)))]


HUGE = b"\x00" * (1 << 20)


@pytest.mark.core
def test_every_flood_message_is_rejected():
    """The flood's own check: nothing in it is acceptable (else it could change the run)."""
    for j in range(1, N + 1):
        for why, payload in bad_outputs(j):
            with pytest.raises(ProtocolError):
                P.LOCKSTEP.decode_output(j, payload, CTX)
        with pytest.raises(ProtocolError):
            P.LOCKSTEP.decode_output(j, HUGE, CTX)
        for why, payload in bad_requests(j):
            try:
                req = P.LOCKSTEP.decode_request(j, payload, CTX)
            except ProtocolError:
                continue
            assert req.sender not in CASE.neighbours(j), why  # the core refuses these
        for t in range(1, STEPS):
            for why, payload in bad_replies(j, CASE.neighbours(j)[0], t):
                with pytest.raises(ProtocolError):
                    reply = P.LOCKSTEP.decode_reply(j, payload, CTX)
                    if reply.target != CASE.neighbours(j)[0]:  # the agent checks whom it is for
                        raise ProtocolError("for another agent")
        for why, payload in bad_truth(j):
            with pytest.raises(ProtocolError):
                P.decode_truth(j, payload, CTX)


class Flooder:
    """Floods a run's keys from its own session until closed, keeping every agent's backlog of
    unrejected flood messages under ``BACKLOG``; a second session hijacks the gossip queryables
    and answers the agents' real requests with bad replies."""

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.run_id = run_id
        self.session = zenoh.open(zenoh_io.client_config(endpoint))
        self.hijacker = zenoh.open(zenoh_io.client_config(endpoint))
        self.sent = Counter()
        self.replies_sent = 0
        self.elapsed = 0.0
        self.waits = 0                   # rounds held back until the agents caught up
        self._stop = threading.Event()
        self._queries: queue.Queue = queue.Queue()
        self._changed = threading.Condition()
        self._delivered = Counter()      # agent -> flood messages the router delivers to it
        self._rejected = Counter()       # agent -> its bad_message events seen so far
        self._alive: set[int] = set()
        # Up before the flood: every rejection is counted, and the flood starts once every agent
        # has declared its token, which it does after its subscribers and queryable.
        self.session.declare_subscriber(P.agent_wildcard(run_id, P.KeyKind.TRUTH), self._on_truth)
        self.session.liveliness().declare_subscriber(P.agent_wildcard(run_id, P.KeyKind.ALIVE), self._on_alive,
                                                     history=True)
        self.hijacker.declare_queryable(P.agent_wildcard(run_id, P.KeyKind.GOSSIP), self._queries.put)
        self._threads = [threading.Thread(target=self._flood, daemon=True),
                         threading.Thread(target=self._hijack, daemon=True)]
        for th in self._threads:
            th.start()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        try:
            _, agent = P.parse_key(self.run_id, str(sample.key_expr))
            item = P.decode_truth(agent, sample.payload.to_bytes(), CTX)
        except ProtocolError:
            return  # the flood's own bad truth messages
        if isinstance(item, Event) and item.kind == "bad_message":
            with self._changed:
                self._rejected[item.agent] += 1
                self._changed.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            _, agent = P.parse_key(self.run_id, str(sample.key_expr))
        except ProtocolError:
            return
        with self._changed:
            (self._alive.add if sample.kind == zenoh.SampleKind.PUT else self._alive.discard)(agent)
            self._changed.notify_all()

    def _wait(self, pred) -> bool:
        """Wait until ``pred()`` (under the lock) or the flood is stopped; False if stopped."""
        with self._changed:
            while not pred():
                if self._stop.is_set():
                    return False
                self._changed.wait(0.1)  # wakes on every counted rejection; the timeout sees stop
        return not self._stop.is_set()

    def _flood(self) -> None:
        s, run = self.session, self.run_id
        block = zenoh.CongestionControl.BLOCK
        outputs = {j: bad_outputs(j) for j in range(1, N + 1)}
        requests = {i: bad_requests(i) for i in range(1, N + 1)}
        truth = {j: bad_truth(j) for j in range(1, N + 1)}
        ignore = zenoh.handlers.Callback(lambda reply: None)

        def per_round(huge: bool) -> Counter:
            """Flood messages one round delivers to each agent: the outputs on its neighbours'
            keys (it subscribes to those) and the requests to its own queryable."""
            load = Counter()
            for j in range(1, N + 1):
                for i in CASE.neighbours(j):
                    load[i] += len(outputs[j]) + huge
                load[j] += len(requests[j]) + huge
            return load

        if not self._wait(lambda: len(self._alive) == N):
            return
        start = time.monotonic()
        rounds = 0
        while not self._stop.is_set():
            huge = rounds % HUGE_EVERY == 0
            load = per_round(huge)
            ready = lambda: all(self._delivered[i] + load[i] - self._rejected[i] <= BACKLOG for i in load)
            with self._changed:
                behind = not ready()
            self.waits += behind
            if behind and not self._wait(ready):
                break
            with self._changed:
                self._delivered.update(load)
            for j in range(1, N + 1):
                for _, payload in outputs[j]:
                    s.put(P.output_key(run, j), payload, congestion_control=block)
                self.sent["output"] += len(outputs[j])
                for _, payload in requests[j]:
                    s.get(P.gossip_key(run, j), ignore, payload=payload, timeout=1.0)
                self.sent["gossip_request"] += len(requests[j])
                for _, payload in truth[j]:
                    s.put(P.truth_key(run, j), payload, congestion_control=block)
                self.sent["truth"] += len(truth[j])
                if huge:
                    s.put(P.output_key(run, j), HUGE, congestion_control=block)
                    s.get(P.gossip_key(run, j), ignore, payload=HUGE, timeout=1.0)
                    self.sent["huge"] += 2
            rounds += 1
            self.elapsed = time.monotonic() - start
            ahead = sum(self.sent.values()) / MAX_RATE - self.elapsed
            if ahead > 0:
                self._stop.wait(ahead)
        self.elapsed = time.monotonic() - start

    def _hijack(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._queries.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                kind, target = P.parse_key(self.run_id, str(query.key_expr))
                payload = query.payload.to_bytes() if query.payload is not None else b""
                req = P.LOCKSTEP.decode_request(target, payload, CTX)
                if req.sender in CASE.neighbours(target):  # a real agent's request: answer it badly
                    for _, reply in bad_replies(target, req.sender, req.t):
                        query.reply(P.gossip_key(self.run_id, target), reply)
                        self.replies_sent += 1
            except (ProtocolError, zenoh.ZError):
                pass  # one of the flood's own requests
            finally:
                query.drop()

    @property
    def rate(self) -> float:
        return sum(self.sent.values()) / self.elapsed if self.elapsed else 0.0

    def close(self) -> None:
        self._stop.set()
        with self._changed:
            self._changed.notify_all()
        for th in self._threads:
            th.join(10)
        self.session.close()
        self.hijacker.close()


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_flooded_run_gives_the_clean_records(tmp_path, inproc_records, record_property):
    run = Launched("--steps", str(STEPS), out=tmp_path / "runs")
    flooder = None
    try:
        endpoint, run_id, run_dir = run.started()
        flooder = Flooder(endpoint, run_id)
        status = run.finish()
    finally:
        if flooder is not None:
            flooder.close()
        if run.proc.poll() is None:
            run.finish(0)
    rate = flooder.rate
    record_property("flood_messages", sum(flooder.sent.values()))
    record_property("flood_rate_per_s", round(rate))
    print(f"\nflood: {dict(flooder.sent)} in {flooder.elapsed:.1f} s = {rate:.0f} messages/s; "
          f"{flooder.replies_sent} bad gossip replies; {flooder.waits} rounds waited for the agents")
    assert status == 0, run.text
    assert comparable(run_dir) == inproc_records

    log = read_run(run_dir)
    assert not log.truncated
    bad = [e for e in log.events if e.kind == "bad_message"]
    ends = {e.agent: e.detail for e in log.events if e.kind == "end"}
    assert sorted(ends) == [1, 2, 3, 4]
    per_agent = Counter(e.agent for e in bad)
    for i in range(1, N + 1):
        assert ends[i]["rejected"] > 0, f"agent {i} rejected nothing"
        assert ends[i]["rejected"] == per_agent[i], i  # every rejection was recorded ...
        assert all(type(e.detail.get("reason")) is str and e.detail["reason"] for e in bad if e.agent == i)
        logged = [line for line in (run_dir / f"agent-{i}.log").read_text(errors="replace").splitlines()
                  if f"agent {i}: rejected " in line]
        assert len(logged) == per_agent[i]  # ... and logged, one line each, with its reason
        assert all(line.rsplit(": ", 1)[1].strip() for line in logged)
    print(f"rejections recorded: {len(bad)} ({len(bad) / flooder.elapsed:.0f}/s over the flood), "
          f"per agent {dict(sorted(per_agent.items()))}")
    reasons = " | ".join(e.detail["reason"] for e in bad)
    for expected in ("not a valid msgpack payload", "unsupported schema version", "NaN is not allowed",
                     "does not match key agent", "is out of range", "exceeds", "unknown field",
                     "vector of length 3", "not this step's active neighbour", "of the free-running protocol"):
        assert expected in reasons, expected
    kinds = Counter(e.detail.get("kind") for e in bad)
    assert kinds["output"] > 0 and kinds["gossip_request"] > 0 and kinds["GossipRequest"] > 0
    if flooder.replies_sent:
        assert kinds["gossip_reply"] > 0
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["complete"] and summary["lost_agents"] == []
    assert summary["messages"]["rejected"] == len(bad)
    assert summary["recorder"]["bad_truth_messages"] > 0  # the recorder validates too
    assert all(e.kind != "barrier_timeout" for e in log.events)
