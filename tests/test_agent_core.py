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


# --------------------------------------------------------------------------- the setup on the wire

@pytest.fixture(scope="module")
def case_setup():
    sc = scenario.load("case_study").with_run(steps=15)
    return sc, Setup.of(sc)


def test_a_setup_survives_its_wire_form_bit_for_bit(case_setup):
    """to_wire → msgpack → from_wire gives the sender's arrays exactly, and the same records."""
    import msgpack

    sc, setup = case_setup
    back = Setup.from_wire(msgpack.unpackb(msgpack.packb(setup.to_wire())), sc)
    for mine, theirs in ((setup.design.P, back.design.P), (setup.design.V, back.design.V), (setup.rho, back.rho)):
        assert mine.dtype == theirs.dtype and mine.shape == theirs.shape
        assert mine.tobytes() == theirs.tobytes()
    assert back.design.lambda2 == setup.design.lambda2 and back.design.method == setup.design.method == "sdp"
    assert back.digest() == setup.digest() and setup.disagreement(back) is None
    assert np.array_equal(back.schedule.active_indices, setup.schedule.active_indices)
    assert np.array_equal(back.schedule.draws, setup.schedule.draws)
    short = sc.with_run(steps=3)
    assert [r.comparable() for r in sim.simulate(short, setup=Setup.from_wire(Setup.of(short).to_wire(), short)).records] \
        == [r.comparable() for r in sim.simulate(short).records]


def _bad(wire: dict, path: tuple, value) -> dict:
    import copy

    out = copy.deepcopy(wire)
    target = out
    for k in path[:-1]:
        target = target[k]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return out


_DELETE = object()
# (what is changed, new value, field named in the error, words of the reason)
BAD_SETUPS = [
    (("P",), _DELETE, "payload", "missing field(s) P"),
    (("extra",), 1, "payload", "unknown field(s) extra"),
    (("v",), 2, "v", "unsupported version"),
    (("method",), "uniform", "method", "scenario's gossip is 'optimal'"),
    (("solver",), "", "solver", "expected a name"),
    (("solve_s",), -1.0, "solve_s", "finite number >= 0"),
    (("P",), [[0.0]], "P", "expected 4 rows of 4 numbers, got 1 rows"),
    (("P", 0), [0.0, 0.5, 0.0], "P", "row 0: expected 4 numbers"),
    (("P", 0, 1), True, "P", "expected numbers, got bool"),
    (("P", 0, 1), float("nan"), "P", "finite"),
    (("P", 0, 2), 0.1, "P", "agents 1 and 3 are not neighbours"),
    (("P", 0, 1), 0.9, "P", "row 0 (agent 1) sums to"),
    (("V", 0, 0), 0.5, "V", "is not E[W] of P"),
    (("V", 1, 1), float("inf"), "V", "finite"),
    (("lambda2",), 0.5, "lambda2", "not the second eigenvalue"),
    (("lambda2",), "0.75", "lambda2", "expected a number"),
    (("rho",), [[1.0, 1.0]], "rho", "expected 46 rows of 2 numbers"),
    (("rho", 3, 1), -1.0, "rho", ">= 0"),
    (("rho", 3, 1), float("nan"), "rho", "NaN not"),
]


@pytest.mark.parametrize("path, value, field, words", BAD_SETUPS,
                         ids=[f"{'.'.join(map(str, b[0]))}={b[1]!r}" for b in BAD_SETUPS])
def test_a_malformed_setup_is_refused_naming_the_field(case_setup, path, value, field, words):
    from dpmtl_core.agent_core import SetupError

    sc, setup = case_setup
    with pytest.raises(SetupError) as e:
        Setup.from_wire(_bad(setup.to_wire(), path, value), sc)
    assert e.value.field == field and words in e.value.reason, str(e.value)
    assert str(e.value).startswith(f"setup: {field}: ")


def test_a_setup_for_another_run_length_is_refused(case_setup):
    from dpmtl_core.agent_core import SetupError

    sc, setup = case_setup
    with pytest.raises(SetupError, match="rho: expected 47 rows"):
        Setup.from_wire(setup.to_wire(), sc.with_run(steps=16))
    with pytest.raises(SetupError, match="payload: expected a map"):
        Setup.from_wire([1, 2], sc)


def test_disagreement_names_the_entry_beyond_the_tolerance(case_setup):
    import dataclasses

    sc, setup = case_setup
    close = dataclasses.replace(setup, rho=setup.rho * (1 + 1e-13))
    assert setup.disagreement(close) is None
    far = dataclasses.replace(setup, rho=setup.rho * (1 + 1e-10))
    why = setup.disagreement(far)
    assert why is not None and why.startswith("rho[") and "> 1e-12" in why
    assert far.digest() != setup.digest() and close.digest() != setup.digest()
    V = setup.design.V.copy()
    V[0, 1] += 1e-9
    other = dataclasses.replace(setup, design=dataclasses.replace(setup.design, V=V))
    assert setup.disagreement(other).startswith("V[0, 1] = ")
