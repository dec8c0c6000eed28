"""A flood of malformed messages against a live run (docs/design.md D7), for ``tests/test_hostile.py``
and the fault bench (:mod:`benchmarks.faults`).

A :class:`Flooder` floods a run's keys from its own Zenoh session with messages that validation
rejects: by the wire protocol (``agents/protocol.py``) or by the agent core's rules (a gossip
request from an agent that is not a neighbour, so never the step's active one). A second session
hijacks the gossip queryables and answers the agents' real requests with bad replies. Only
rejected messages: a forged but valid-looking one would be accepted in the default profile and
could change the results (keeping those out is the secure profile's job). The flood is as fast as
the agents reject it, and no faster (:data:`BACKLOG`): an agent's loop takes its messages in
arrival order, so a flood it cannot keep up with would delay its real messages without bound.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import Counter

import msgpack
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.protocol import ProtocolContext, ProtocolError
from dpmtl_core.messages import Event
from dpmtl_core.scenario import Scenario

#: Upper bound on the flood rate (messages per second, all kinds together). DPMTL_FLOOD_RATE
#: overrides it (e.g. to measure how much flood a machine takes).
MAX_RATE = float(os.environ.get("DPMTL_FLOOD_RATE", "3000"))
#: Most flood messages an agent may have received and not yet rejected (the flooder counts the
#: agents' ``bad_message`` events, which anyone reads in the default profile). An agent handles
#: its inbox in order, so a real message (a neighbour's output, a gossip request or reply) waits
#: behind at most this many rejections, whatever the machine's speed. Without the bound the flood
#: outruns a loaded agent, the backlog grows without limit, and once a gossip request waits longer
#: than the gossip time-out the exchange is abandoned: the records change (a partner is null),
#: and no event says why (``tests/test_hostile.py``).
BACKLOG = 256
#: A 1 MiB payload (far beyond the 16 KiB limit) is sent once every this many rounds.
HUGE_EVERY = 20


def pack(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def other(sc: Scenario, agent: int) -> int:
    """Another agent of the run than ``agent``."""
    return agent % sc.n + 1


def bad_outputs(sc: Scenario, j: int) -> list[tuple[str, bytes]]:
    """(what is wrong, payload) of outputs for ``agent/<j>/y`` that validation rejects."""
    d, steps = sc.dim, sc.steps
    good = {"v": 1, "kind": "output", "sender": j, "t": 0, "y": [0.5, -0.5] * (d // 2) + [0.5] * (d % 2),
            "partner": None, "asked": []}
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
        ("NaN", pack({**good, "y": [math.nan] + [0.0] * (d - 1)})),
        ("inf", pack({**good, "y": [math.inf] + [0.0] * (d - 1)})),
        ("-inf", pack({**good, "y": [0.0] * (d - 1) + [-math.inf]})),
        ("huge number", pack({**good, "y": [1e300] + [0.0] * (d - 1)})),
        ("bool as number", pack({**good, "y": [True] + [0.0] * (d - 1)})),
        ("string as number", pack({**good, "y": ["1"] + [0.0] * (d - 1)})),
        ("wrong dimension", pack({**good, "y": [0.0] * (d + 1)})),
        ("array of 65", pack({**good, "y": [0.0] * 65})),
        ("huge array", pack({**good, "y": [0.0] * 4000})),  # 36 kB: over the size limit
        ("step from the past (-1)", pack({**good, "t": -1})),
        ("step after the run", pack({**good, "t": steps})),
        ("step from the far future", pack({**good, "t": 2**40})),
        ("step as bool", pack({**good, "t": True})),
        ("step as float", pack({**good, "t": 1.0})),
        ("claims another sender", pack({**good, "sender": other(sc, j)})),
        ("sender not in the run", pack({**good, "sender": 99})),
        ("partner is the sender", pack({**good, "partner": j})),
        ("partner not in the run", pack({**good, "partner": 99})),
        ("a free-running output", pack({**{k: v for k, v in good.items() if k not in ("partner", "asked")},
                                        "kind": "free_output", "exchanges": []})),
        ("a free-running field", pack({**good, "exchanges": []})),
    ]


def non_neighbour(sc: Scenario, i: int) -> int | None:
    """An agent that is not a neighbour of ``i`` (None in a complete graph)."""
    return next((a for a in range(1, sc.n + 1) if a != i and a not in sc.neighbours(i)), None)


def bad_requests(sc: Scenario, i: int) -> list[tuple[str, bytes]]:
    """(what is wrong, payload) of gossip requests to ``agent/<i>/gossip`` that are rejected: by
    the protocol, or by the core (the sender is not a neighbour, so never the step's active one)."""
    d, steps = sc.dim, sc.steps
    sender = sc.neighbours(i)[0]
    good = {"v": 1, "kind": "gossip_request", "sender": sender, "target": i, "t": 1, "zeta": [0.5] * d, "round": 0}
    stranger = non_neighbour(sc, i)
    return [
        ("not msgpack", b"\xc1"),
        ("empty", b""),
        ("schema version 0", pack({**good, "v": 0})),
        ("wrong kind", pack({**good, "kind": "output"})),
        ("NaN", pack({**good, "zeta": [0.0] * (d - 1) + [math.nan]})),
        ("inf", pack({**good, "zeta": [math.inf] + [0.0] * (d - 1)})),
        ("huge array", pack({**good, "zeta": [1.0] * 4000})),
        ("claims another target", pack({**good, "target": other(sc, i)})),
        ("sender is the target", pack({**good, "sender": i})),
        ("sender not in the run", pack({**good, "sender": 99})),
        ("step from the past (-1)", pack({**good, "t": -1})),
        ("step after the run", pack({**good, "t": steps})),
        ("a free-running request", pack({**{k: v for k, v in good.items() if k != "round"},
                                         "kind": "free_request", "xid": 0, "fresh": False})),
        # valid on the wire; the core refuses it (counted and logged like the others)
    ] + ([] if stranger is None else [
        ("sender not a neighbour", pack({**good, "sender": stranger, "t": 1})),
        ("sender not a neighbour, later step", pack({**good, "sender": stranger, "t": steps - 1})),
    ])


def bad_replies(sc: Scenario, sender: int, target: int, t: int) -> list[tuple[str, bytes]]:
    """Replies a hijacker sends back on ``agent/<sender>/gossip`` to a real request of ``target``."""
    d = sc.dim
    good = {"v": 1, "kind": "gossip_reply", "sender": sender, "target": target, "t": t,
            "zeta": [0.5] * d, "y": [0.5] * d, "round": 0}
    return [
        ("not msgpack", b"\xc1"),
        ("schema version 2", pack({**good, "v": 2})),
        ("NaN", pack({**good, "zeta": [math.nan] + [0.0] * (d - 1)})),
        ("claims another sender", pack({**good, "sender": other(sc, sender)})),
        ("for another agent", pack({**good, "target": sender})),
        ("step after the run", pack({**good, "t": sc.steps})),
    ]


def bad_truth(sc: Scenario, j: int) -> list[tuple[str, bytes]]:
    """Malformed payloads on ``truth/<j>`` (for the recorder)."""
    return [("not msgpack", b"\xc1"), ("schema version 2", pack({"v": 2, "kind": "event"})),
            ("claims another agent", P.encode(Event("start", other(sc, j), 0)))]


HUGE = b"\x00" * (1 << 20)


class Flooder:
    """Floods a run's keys from its own session until closed, at most ``rate`` messages per second, keeping every agent's backlog of
    unrejected flood messages under ``BACKLOG``; a second session hijacks the gossip queryables
    and answers the agents' real requests with bad replies."""

    def __init__(self, endpoint: str, run_id: str, sc: Scenario, rate: float = MAX_RATE) -> None:
        self.run_id, self.sc, self.max_rate = run_id, sc, rate
        self.ctx = ProtocolContext.for_scenario(sc)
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
            item = P.decode_truth(agent, sample.payload.to_bytes(), self.ctx)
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
        s, run, sc, n = self.session, self.run_id, self.sc, self.sc.n
        block = zenoh.CongestionControl.BLOCK
        outputs = {j: bad_outputs(sc, j) for j in range(1, n + 1)}
        requests = {i: bad_requests(sc, i) for i in range(1, n + 1)}
        truth = {j: bad_truth(sc, j) for j in range(1, n + 1)}
        ignore = zenoh.handlers.Callback(lambda reply: None)

        def per_round(huge: bool) -> Counter:
            """Flood messages one round delivers to each agent: the outputs on its neighbours'
            keys (it subscribes to those) and the requests to its own queryable."""
            load = Counter()
            for j in range(1, n + 1):
                for i in sc.neighbours(j):
                    load[i] += len(outputs[j]) + huge
                load[j] += len(requests[j]) + huge
            return load

        if not self._wait(lambda: len(self._alive) == n):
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
            for j in range(1, n + 1):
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
            ahead = sum(self.sent.values()) / self.max_rate - self.elapsed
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
                req = P.LOCKSTEP.decode_request(target, payload, self.ctx)
                if req.sender in self.sc.neighbours(target):  # a real agent's request: answer it badly
                    for _, reply in bad_replies(self.sc, target, req.sender, req.t):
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
