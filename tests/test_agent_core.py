"""The sans-IO agent core: its records do not depend on the order of a step's events, it answers
only the step's active neighbour, and what it sends never carries its private state."""

from __future__ import annotations

import numpy as np
import pytest

from dpmtl_core import scenario, sim
from dpmtl_core.agent_core import AgentCore, Setup
from dpmtl_core.messages import GossipReply, GossipRequest, Output

pytestmark = pytest.mark.core


def _drive(sc, steps: int, rng: np.random.Generator | None):
    """Run the cores like the simulator, but deliver each step's messages in a random order and
    start the agents in a random order (a neighbour may be one step ahead)."""
    setup = Setup.of(sc)
    cores = {a.id: AgentCore(sc, a.id, setup) for a in sc.agents}
    records, sent = [], []
    for _ in range(steps):
        pending = []
        order = list(cores) if rng is None else list(rng.permutation(list(cores)))
        for i in order:
            pending += cores[int(i)].start_step()
        while pending:
            k = 0 if rng is None else int(rng.integers(len(pending)))
            m = pending.pop(k)
            sent.append(m)
            targets = sc.neighbours(m.sender) if isinstance(m, Output) else (m.target,)
            for j in targets:
                pending += cores[j].receive(m)
        for i in sorted(cores):
            records.append(cores[i].finish_step())
    return records, sent


def test_records_do_not_depend_on_event_order():
    sc = scenario.load("case_study").with_run(steps=5)
    reference = [r.comparable() for r in sim.simulate(sc).records]
    for seed in (1, 2):
        records, _ = _drive(sc, 5, np.random.default_rng(seed))
        assert [r.comparable() for r in records] == reference


def test_messages_carry_no_private_state():
    sc = scenario.load("case_study").with_run(steps=4)
    records, sent = _drive(sc, 4, None)
    private = {float(x) for r in records for x in (*r.s, *r.u)}
    for m in sent:
        values = set(m.y) if isinstance(m, Output) else set(m.zeta) | set(getattr(m, "y", ()))
        assert not values & private, m


def test_gossip_only_with_the_steps_active_neighbour():
    sc = scenario.load("case_study").with_run(steps=3)
    setup = Setup.of(sc)
    core = AgentCore(sc, 1, setup)
    core.start_step()                                # step 0: nobody gossips
    impostor = GossipRequest(sender=3, target=1, t=1, zeta=(0.0, 0.0))   # 3 is not a neighbour of 1
    assert core.receive(impostor) == []
    stray = GossipReply(sender=2, target=1, t=0, zeta=(0.0, 0.0), y=(0.0, 0.0))
    assert core.receive(stray) == []
    events = core.take_events()
    assert [e.kind for e in events] == ["bad_message", "bad_message"]
    assert "active neighbour" in events[0].detail["reason"]


def test_lost_neighbour_leaves_the_barrier_and_the_partner_choice():
    sc = scenario.load("case_study").with_run(steps=3)
    setup = Setup.of(sc)
    core = AgentCore(sc, 1, setup)
    core.start_step()
    assert core.waiting_for == {2, 4}
    core.neighbour_lost(4)
    assert core.waiting_for == {2}
    core.receive(Output(sender=2, t=0, y=(10.0, 10.0)))
    assert core.ready
    core.finish_step()
    assert [e.kind for e in core.take_events()] == ["neighbour_lost"]


def test_finish_before_ready_is_an_error():
    sc = scenario.load("case_study").with_run(steps=3)
    core = AgentCore(sc, 2, Setup.of(sc))
    core.start_step()
    with pytest.raises(RuntimeError, match="waiting for"):
        core.finish_step()
