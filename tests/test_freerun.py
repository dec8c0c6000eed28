"""Free-running agents in the discrete-event simulator (README: "Free-running agents"): the protocol on virtual time.

Everything here is pure (no Zenoh): the cores of :mod:`dpmtl_core.freerun` driven by
:mod:`dpmtl_core.freesim`, or by hand where a test needs one message at a time.
"""

from __future__ import annotations

import numpy as np
import pytest

from dpmtl_core import scenario
from dpmtl_core.setup import Setup
from dpmtl_core.freerun import DEADLINE, NOT_RUN, FreeCore, FreeEstimator, Plant
from dpmtl_core.freesim import simulate_free
from dpmtl_core.messages import FreeOutput, FreeReply, FreeRequest

pytestmark = pytest.mark.core


@pytest.fixture(scope="module")
def case() -> scenario.Scenario:
    return scenario.load("case_study")


def free(base: scenario.Scenario, steps: int, **values) -> scenario.Scenario:
    return base.with_values({"run.steps": steps, **values})


# -- the issue's run: faults of known effect ---------------------------------------------------

STALL = (2, 30, 20)     # agent 2 frozen for 20 periods from its step 30
CRASH = (3, 60, 15)     # agent 3 killed at its step 60, restarted 15 periods later


def faults(**network) -> dict:
    return {"faults.stalls": [dict(zip(("agent", "at", "periods"), STALL))],
            "faults.crashes": [dict(zip(("agent", "at", "periods"), CRASH))],
            **{f"network.{k}": v for k, v in network.items()}}


@pytest.fixture(scope="module")
def exact(case):
    """Stall and crash on a network with a fixed latency of 0.1 period: every effect is exact."""
    return simulate_free(free(case, 100, **faults(latency_s=0.1)))


def test_a_stall_and_a_crash_have_their_known_effect_on_the_summary(exact):
    a = exact.summary["async"]
    assert a["deadline_misses"] == {"1": 0, "2": STALL[2], "3": CRASH[2], "4": 0}
    assert a["not_run"] == a["deadline_misses"]
    stall_end, crash_end = STALL[1] + STALL[2], CRASH[1] + CRASH[2]
    # lost after the lease (10 s = 10 periods) of silence, before the neighbour's tick of that time
    assert sorted((x["agent"], x["seen_by"], x["t"]) for x in a["lost"]) == [
        (2, 1, STALL[1] + 9), (2, 3, STALL[1] + 9), (3, 2, CRASH[1] + 9), (3, 4, CRASH[1] + 9)]
    # back once the token is (0.1 period after the thaw or the restart): at the neighbour's step then
    assert sorted((x["agent"], x["seen_by"], x["t"]) for x in a["back"]) == [
        (2, 1, stall_end), (2, 3, stall_end), (3, 2, crash_end), (3, 4, crash_end)]
    assert a["rejoined"] == [{"agent": 3, "t": crash_end, "missed": [CRASH[1], crash_end - 1]}]
    assert a["certified"] is False and exact.summary["certified_steps"] == 0


def test_data_ages_are_one_period_except_while_a_neighbour_is_silent(exact):
    """With latency 0.1 T every tick holds its neighbours' outputs of the step before (age 1). While
    agent 2 is frozen for 20 periods its two neighbours see ages 2..21 (21: the thaw's output
    arrives after their tick); likewise 2..16 for the 15 periods agent 3 is dead."""
    ends = [e for e in exact.events if e.kind == "end" and "ages" in e.detail]
    ages: dict[int, int] = {}
    for e in ends:
        for age, count in e.detail["ages"].items():
            ages[int(age)] = ages.get(int(age), 0) + count
    silent = {**{k: 2 for k in range(2, 22)}}
    for k in range(2, 17):
        silent[k] = silent.get(k, 0) + 2
    assert {k: v for k, v in ages.items() if k != 1} == silent
    assert exact.summary["async"]["data_age_periods"]["max"] == 21


def test_missed_steps_apply_the_shifted_plan(exact):
    by = {(r.agent, r.t): r for r in exact.records}
    for agent, at, periods in (STALL, CRASH):
        missed = [by[(agent, t)] for t in range(at, at + periods)]
        assert all(r.milp_status == "missed" and r.fallback == NOT_RUN and not r.certified for r in missed)
        assert by[(agent, at + periods)].milp_status.startswith("optimal")


def test_the_issues_free_running_case_study_meets_every_task(case):
    """Period 1, latencies up to half a period, 5 % loss, ±1 % drift, one agent stalled for 20
    periods and one crashed and rejoined: every agent task and the system task are met."""
    run = simulate_free(free(case, 100, **faults(latency_s=0.0, jitter_s=0.5, loss=0.05, drift=0.01, offset_s=0.3)))
    s, a = run.summary, run.summary["async"]
    assert s["steps"] == 100
    assert all(v["satisfied"] for v in s["agent_spec"].values()), s["agent_spec"]
    assert s["system_spec"]["satisfied"], s["system_spec"]
    assert a["deadline_misses"] == {"1": 0, "2": STALL[2], "3": CRASH[2], "4": 0}
    assert a["messages_lost"] > 0 and sum(a["exchanges"].values()) > 0 and sum(a["declined"].values()) > 0
    # no cascade: only the silent agents are ever dropped, and every one of them comes back
    assert {x["agent"] for x in a["lost"]} == {2, 3}
    assert {(x["agent"], x["seen_by"]) for x in a["lost"]} == {(x["agent"], x["seen_by"]) for x in a["back"]}
    assert len(a["rejoined"]) == 1 and a["rejoined"][0]["agent"] == 3


def test_a_free_running_run_is_reproducible_from_its_seed(case):
    sc = free(case, 25, **{"network.jitter_s": 0.5, "network.loss": 0.1, "network.drift": 0.01})
    one, two = simulate_free(sc), simulate_free(sc)
    assert [r.comparable() for r in one.records] == [r.comparable() for r in two.records]
    other = simulate_free(sc.with_run(seed=7))
    assert [r.comparable() for r in other.records] != [r.comparable() for r in one.records]


def test_a_solve_past_the_deadline_applies_the_shifted_plan(case):
    run = simulate_free(free(case, 25, **{"faults.slow": [{"agent": 1, "at": 5, "periods": 3}]}))
    a = run.summary["async"]
    assert a["deadline_misses"] == {"1": 3, "2": 0, "3": 0, "4": 0} and a["not_run"]["1"] == 0
    late = [r for r in run.records if r.agent == 1 and r.milp_status == "missed"]
    assert [r.t for r in late] == [5, 6, 7] and {r.fallback for r in late} == {DEADLINE}
    assert all(r.solve_ms > 0 for r in late)      # the solve that came too late, as long as it took


# -- the protocol, one message at a time --------------------------------------------------------

@pytest.fixture(scope="module")
def pair_setup(case):
    return Setup.of(free(case, 20))


def two_cores(case, setup):
    """Agents 1 and 2 (neighbours), both past their first step."""
    sc = free(case, 20)
    cores = {i: FreeCore(sc, i, setup) for i in (1, 2)}
    for c in cores.values():
        c.on_deadline(0.0)
        c.solve()
        c.finish_tick(0.0)
    return cores


def exchange_request(cores) -> FreeRequest:
    """Agent 1 asks agent 2 (forcing the wake now)."""
    c = cores[1]
    c.live = {2}
    msgs = c._wake(0.1, 0.0)
    (req,) = msgs
    assert isinstance(req, FreeRequest) and req.target == 2
    return req


def zetas(cores):
    return {i: c.estimator.zeta.copy() for i, c in cores.items()}


def test_an_exchange_whose_reply_is_lost_is_applied_by_neither(case, pair_setup):
    cores = two_cores(case, pair_setup)
    before = zetas(cores)
    req = exchange_request(cores)
    got = cores[2].receive(req, 0.2)
    assert isinstance(got.messages[0], FreeReply)      # the reply is lost on the way
    assert cores[2].busy and cores[2].receive(FreeRequest(3, 2, 1, (0.0, 0.0), 9), 0.3).declined  # in an exchange
    cores[1].on_deadline(0.1 + cores[1].sc.exchange_timeout)    # the reply's time-out: aborted
    (out,) = cores[1].on_deadline(1.0)                          # the next tick's output says so
    assert isinstance(out, FreeOutput) and (2, req.xid, -1) in out.exchanges
    cores[2].receive(out, 1.05)
    assert not cores[2].busy
    after = zetas(cores)
    np.testing.assert_array_equal(after[1], before[1])
    np.testing.assert_array_equal(after[2], before[2])


def test_losing_the_partner_of_an_open_exchange_sends_the_abort_it_counts(case, pair_setup):
    """The repeat of the current output that carries the abort is returned to be sent, and it is
    counted once: the partner, if it is only slow, learns the decision one latency later."""
    cores = two_cores(case, pair_setup)
    req = exchange_request(cores)
    repeated = cores[1].counts["repeated"]
    (out,) = cores[1].neighbour_lost(2, 0.15)
    assert isinstance(out, FreeOutput) and (2, req.xid, -1) in out.exchanges
    assert cores[1].counts["repeated"] == repeated + 1 and cores[1].counts["aborted"] == 1
    assert cores[1].neighbour_lost(2, 0.2) == []             # already gone: nothing more


def test_an_exchange_is_applied_by_both_when_the_decision_comes_in_a_later_output(case, pair_setup):
    cores = two_cores(case, pair_setup)
    before = zetas(cores)
    req = exchange_request(cores)
    (reply,) = cores[2].receive(req, 0.2).messages
    cores[1].receive(reply, 0.3)                                 # committed here
    np.testing.assert_allclose(cores[1].estimator.zeta, (before[1] + before[2]) / 2)
    assert cores[2].busy                                         # still waiting for the decision
    declined = cores[2].receive(FreeRequest(1, 2, 0, (0.0, 0.0), 99), 0.4)
    assert declined.declined and not declined.messages
    z_before = cores[1].estimator.z.copy()
    (lost_output,) = cores[1].on_deadline(1.0)                   # this output is lost...
    cores[1].solve()
    cores[1].finish_tick(1.0)
    increment = cores[1].estimator.z - z_before                 # agent 1's own step moved its ζ
    (out,) = cores[1].on_deadline(2.0)                           # ...the next one arrives
    assert (2, req.xid, req.xid) in out.exchanges
    cores[2].receive(out, 2.1)
    np.testing.assert_allclose(cores[2].estimator.zeta, (before[1] + before[2]) / 2)
    # the sum is preserved (the pairwise W of the snapshots), whatever moved ζ in between
    np.testing.assert_allclose(cores[1].estimator.zeta + cores[2].estimator.zeta,
                               before[1] + before[2] + increment)


def test_a_partner_that_lost_its_asker_still_applies_a_commit_it_hears_later(case, pair_setup):
    cores = two_cores(case, pair_setup)
    before = zetas(cores)
    req = exchange_request(cores)
    (reply,) = cores[2].receive(req, 0.2).messages
    cores[1].receive(reply, 0.3)
    cores[2].neighbour_lost(1, 0.5)
    assert not cores[2].busy                                     # no longer blocked by the lost asker
    (out,) = cores[1].on_deadline(1.0)
    cores[2].neighbour_back(1, 1.0)
    cores[2].receive(out, 1.1)
    np.testing.assert_allclose(cores[1].estimator.zeta + cores[2].estimator.zeta, before[1] + before[2])


def test_a_late_output_updates_its_own_step_and_a_too_old_one_is_discarded(case, pair_setup):
    sc = free(case, 20)
    on_time, late = (FreeEstimator(sc, 1, pair_setup.design.V, max_age=3) for _ in range(2))
    rng = np.random.default_rng(0)
    ys = {k: rng.normal(size=(4, 2)) for k in range(6)}
    s = np.array(sc.agents[0].initial)
    for t in range(5):
        for j in (2, 4):
            on_time.hear(j, t, ys[t][j - 1])
            if t != 1:
                late.hear(j, t, ys[t][j - 1])
        if t == 3:      # step 1's outputs arrive two steps late
            assert all(late.hear(j, 1, ys[1][j - 1]) for j in (2, 4))
        a, b = on_time.make_step(t, s, ys[t][0]), late.make_step(t, s, ys[t][0])
        on_time.applied(np.zeros(2))
        late.applied(np.zeros(2))
    np.testing.assert_array_equal(a[2], b[2])                    # ŝ at step 4: the same
    assert not late.hear(2, 1, ys[1][1])                          # step 1 <= 4 - max_age: fixed


@pytest.mark.parametrize("key, value, reason", [
    ("network.loss", 1.0, "network.loss"),
    ("network.drift", 0.5, "network.drift"),
    ("network.latency_s", -0.1, "network.latency_s"),
    ("faults.stalls", [{"agent": 9, "at": 3, "periods": 2}], r"faults.stalls\[0\].agent: agent 9 is not defined"),
    ("faults.crashes", [{"agent": 2, "at": 0, "periods": 2}], r"faults.crashes\[0\].at"),
    ("faults.slow", [{"agent": 2, "at": 3}], "exactly the keys agent, at, periods"),
    ("run.period_s", 0, "run.period_s"),
])
def test_bad_network_and_fault_settings_are_rejected_naming_the_key(case, key, value, reason):
    with pytest.raises(scenario.ScenarioError, match=reason):
        case.with_values({key: value})


def test_a_fault_past_the_end_of_the_run_is_rejected(tmp_path):
    text = scenario.resources.files(scenario.SHIPPED).joinpath("case_study.toml").read_text()
    path = tmp_path / "late.toml"
    path.write_text(text + '\n[faults]\nstalls = [{ agent = 1, at = 495, periods = 10 }]\n')
    with pytest.raises(scenario.ScenarioError, match=r"late.toml: faults.stalls\[0\]: steps 495..504 go past the run"):
        scenario.load(path)



def test_the_plant_survives_its_file_and_a_bad_one_names_its_field(case):
    sc = free(case, 20)
    core = FreeCore(sc, 1, Setup.of(sc))
    for k in range(3):
        core.on_deadline(float(k))
        core.solve()
        core.finish_tick(float(k))
    plant = core.plant()
    assert plant.t == 3 and Plant.from_wire(plant.to_wire(), sc) == plant
    rejoined = FreeCore(sc, 1, Setup.of(sc), rejoin=plant)
    rejoined.on_deadline(5.0)                                     # due at 3, 4 and 5: two not run
    rejoined.solve()
    records = rejoined.finish_tick(5.0)
    assert [(r.t, r.milp_status) for r in records][:2] == [(3, "missed"), (4, "missed")] and records[2].t == 5
    assert records[0].s == plant.s and records[0].u == plant.previous[1]    # the plant's plan, shifted
    for wire, reason in (({**plant.to_wire(), "t": -1}, "t: expected a step"),
                         ({**plant.to_wire(), "s": [0.0, "x"]}, "s: expected 2 finite numbers"),
                         ({**plant.to_wire(), "previous": [[0.0, 0.0]]}, "previous: expected 30 planned inputs"),
                         ({"t": 3}, "exactly t, s and previous")):
        with pytest.raises(ValueError, match=reason):
            Plant.from_wire(wire, sc)
