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

The flood (``benchmarks/flood.py``, which the fault bench runs too) is as fast as the agents
reject it, and no faster (``BACKLOG``): an agent's loop takes
its messages in arrival order, so a flood it cannot keep up with delays its real messages
without bound, and a gossip request that waits in the partner's inbox past the gossip time-out
(half the barrier time-out) makes the requester publish without a partner. Both sides then skip
the exchange consistently, but the records differ from the clean run's and the runtime records
no event for an abandoned exchange; that limit of the agent is not what this test measures.
"""

from __future__ import annotations

import json
from collections import Counter

import pytest

from agents import protocol as P
from agents.protocol import ProtocolContext, ProtocolError
from agents.runlog import SUMMARY_FILE, read_run
from benchmarks.flood import HUGE, Flooder, bad_outputs, bad_replies, bad_requests, bad_truth
from dpmtl_core import scenario
from tests.support import SMOKE_STEPS, Launched, comparable

#: Steps of the flooded run (those of the in-process reference run, ``inproc_records``).
STEPS = SMOKE_STEPS
N = 4
CASE = scenario.load("case_study").with_run(steps=STEPS)
CTX = ProtocolContext.of(N, CASE.dim, STEPS - 1)


@pytest.mark.core
def test_every_flood_message_is_rejected():
    """The flood's own check: nothing in it is acceptable (else it could change the run)."""
    for j in range(1, N + 1):
        for why, payload in bad_outputs(CASE, j):
            with pytest.raises(ProtocolError):
                P.LOCKSTEP.decode_output(j, payload, CTX)
        with pytest.raises(ProtocolError):
            P.LOCKSTEP.decode_output(j, HUGE, CTX)
        for why, payload in bad_requests(CASE, j):
            try:
                req = P.LOCKSTEP.decode_request(j, payload, CTX)
            except ProtocolError:
                continue
            assert req.sender not in CASE.neighbours(j), why  # the core refuses these
        for t in range(1, STEPS):
            for why, payload in bad_replies(CASE, j, CASE.neighbours(j)[0], t):
                with pytest.raises(ProtocolError):
                    reply = P.LOCKSTEP.decode_reply(j, payload, CTX)
                    if reply.target != CASE.neighbours(j)[0]:  # the agent checks whom it is for
                        raise ProtocolError("for another agent")
        for why, payload in bad_truth(CASE, j):
            with pytest.raises(ProtocolError):
                P.decode_truth(j, payload, CTX)


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_flooded_run_gives_the_clean_records(tmp_path, inproc_records, record_property):
    run = Launched("--steps", str(STEPS), out=tmp_path / "runs")
    flooder = None
    try:
        endpoint, run_id, run_dir = run.started()
        flooder = Flooder(endpoint, run_id, CASE)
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
