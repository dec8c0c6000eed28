"""Free-running agents over Zenoh on the wall clock (README: "Free-running agents"), with real processes.

The recorder lives in the test process (as in ``tests/test_runtime.py``), every agent is its own
``python -m agents ... --clock wall`` process. Step k is due at ``T0 + k·period`` on the wall
clock (``time.time()``): that promise is what is under test, so the faults are injected at such
times (waiting until a promised wall-clock time is waiting for the event itself); everything
else is awaited on the recorder and on process exit, each with a time-out.

The period is a generous 1.0 s: a healthy agent meets the MILP's deadline (0.8 of the period)
even on a loaded 2-core machine, so a deadline miss of a healthy agent is a finding, not noise.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.recorder import Recorder
from agents.runlog import SUMMARY_FILE
from dpmtl_core import scenario
from dpmtl_core.freerun import DEADLINE
from dpmtl_core.messages import GossipRequest, Output

REPO = Path(__file__).resolve().parent.parent
STEPS = 40
PERIOD_S = 1.0
SEED = 2210
#: T0 is this long after the agents are started: four processes importing numpy/scipy/cvxpy and
#: connecting, on two (loaded) cores, before step 0 is due (an agent that is late for its first
#: ticks catches them up as steps not run, which would be deadline misses of healthy agents).
START_MARGIN_S = 10.0
#: Agent 2 is frozen (SIGSTOP) from T0 + 10.5 periods to T0 + 20.5: ten periods.
STOP_AT, CONT_AT = 10.5, 20.5
#: Agent 3 is killed (SIGKILL) at T0 + 24.5 periods and restarted with --rejoin at T0 + 28.5.
KILL_AT, REJOIN_AT = 24.5, 28.5
EXIT_TIMEOUT_S = 60.0


def free_command(agent: int, run_id: str, endpoint: str, start_at: float, plant: Path, *extra: str) -> list[str]:
    from agents.launcher import agent_command

    return agent_command(agent, "case_study", run_id, endpoint, STEPS, SEED,
                         wall=(start_at, PERIOD_S, plant)) + list(extra)


def wait_until(when: float) -> None:
    """Sleep until wall-clock time ``when`` (``time.time()``). Only for the times the free-running
    protocol promises (T0 + k·period: when step k is due): the clock is what is under test."""
    delay = when - time.time()
    if delay > 0:
        time.sleep(delay)


def tails(logs: dict[str, Path], chars: int = 3000) -> str:
    return "\n".join(f"--- {name}\n{path.read_text(errors='replace')[-chars:]}" for name, path in logs.items()
                     if path.exists())


def send_lock_step_messages(endpoint: str, run_id: str) -> zenoh.Reply:
    """From a client of the run's router: a lock-step output on agent 2's key (agents 1 and 3
    subscribe to it) and a lock-step gossip request to agent 1, both valid in a lock-step run and
    malformed here. Returns agent 1's answer to the request."""
    session = zenoh.open(zenoh_io.client_config(endpoint))
    try:
        session.put(P.output_key(run_id, 2), P.encode(Output(2, 5, (0.0, 0.0))))
        replies: queue.Queue = queue.Queue()
        session.get(P.gossip_key(run_id, 1), replies.put, payload=P.encode(GossipRequest(2, 1, 5, (0.0, 0.0))),
                    timeout=EXIT_TIMEOUT_S)
        return replies.get(timeout=EXIT_TIMEOUT_S)
    finally:
        session.close()


def losses(events) -> dict[tuple[int, int], list[str]]:
    """Per (seen_by, lost agent): its neighbour_lost / neighbour_back events, in the order that
    observer sent them (one publisher's messages arrive in order)."""
    seq: dict[tuple[int, int], list[str]] = {}
    for e in events:
        if e.kind in ("neighbour_lost", "neighbour_back"):
            seq.setdefault((e.agent, e.detail["neighbour"]), []).append(e.kind.removeprefix("neighbour_"))
    return seq


# ------------------------------------------------------------- a frozen and a killed agent

@pytest.mark.zenoh
@pytest.mark.slow
def test_free_running_agents_ride_out_a_stopped_and_a_killed_agent(router, tmp_path):
    """Agent 2 is frozen for ten periods, agent 3 is killed and restarted with ``--rejoin``. The
    others never miss a tick (after step 0: see below); the frozen one misses the steps it slept
    through, the killed one those it was dead, caught up from its plant file; every step has
    every agent's record and the specifications hold; the neighbours lose only the faulty
    agents and take them back."""
    sc = scenario.load("case_study").with_run(steps=STEPS, seed=SEED).with_values({"run.period_s": PERIOD_S})
    run_id = "free-faults"
    rec = Recorder(sc, run_id, router, tmp_path / run_id, clock="wall").start()
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}

    def start(name: str, agent: int, *extra: str) -> subprocess.Popen:
        logs[name] = tmp_path / f"agent-{name}.log"
        with open(logs[name], "w") as out:
            procs[name] = subprocess.Popen(
                free_command(agent, run_id, router, t0, tmp_path / f"plant-{agent}.json", *extra),
                cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        return procs[name]

    started = time.time()
    t0 = round(started + START_MARGIN_S, 3)
    try:
        for i in (1, 2, 3, 4):
            start(str(i), i)
        # The faults, at the times the protocol promises for steps (T0 + k·period).
        wait_until(t0 + STOP_AT * PERIOD_S)
        procs["2"].send_signal(signal.SIGSTOP)
        answer = send_lock_step_messages(router, run_id)
        wait_until(t0 + CONT_AT * PERIOD_S)
        procs["2"].send_signal(signal.SIGCONT)
        wait_until(t0 + KILL_AT * PERIOD_S)
        procs["3"].send_signal(signal.SIGKILL)
        assert procs["3"].wait(EXIT_TIMEOUT_S) == -signal.SIGKILL
        plant = json.loads((tmp_path / "plant-3.json").read_text())
        wait_until(t0 + REJOIN_AT * PERIOD_S)
        rejoined_at = time.time()
        start("3-rejoin", 3, "--rejoin")
        finished = rec.wait(max(t0 + STEPS * PERIOD_S - time.time(), 0.0) + 120.0)
        codes = {name: p.wait(EXIT_TIMEOUT_S) for name, p in procs.items() if name != "3"}
        # as the launcher waits: the late ends of the agents whose (last) process exited 0
        rec.wait_for_ends([int(name[0]) for name, code in codes.items() if code == 0])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
        summary = rec.close()
    records = rec.records
    detail = tails(logs)
    assert finished, f"the recorder still waits for agents; logs:\n{detail}"
    assert codes == {"1": 0, "2": 0, "4": 0, "3-rejoin": 0}, f"exit statuses {codes}; logs:\n{detail}"

    a = summary["async"]
    figures = (f"deadline misses {a['deadline_misses']}, not run {a['not_run']}, data age (periods) "
               f"{a['data_age_periods']}, exchanges {a['exchanges']}, requests {a['requests']}, declined "
               f"{a['declined']}, aborted {a['aborted']}, stale {a['stale']}, lost {a['lost']}, back {a['back']}, "
               f"rejoined {a['rejoined']}, plant of the killed agent at t = {plant['t']}, restarted "
               f"{rejoined_at - t0:.2f} periods after T0; solve_ms {summary['solve_ms']}, at step 0 "
               f"{ {r.agent: r.solve_ms and round(r.solve_ms) for r in records if r.t == 0} }")
    print(figures)
    assert a["clock"] == "wall" and a["period_s"] == PERIOD_S and a["certified"] is False
    # Every agent has a record of every step: the restarted process caught up the steps it missed.
    assert summary["steps"] == STEPS, figures
    assert summary["recorder"]["agents_finished"] == [1, 2, 3, 4], summary["recorder"]
    assert all(v["satisfied"] for v in summary["agent_spec"].values()), summary["agent_spec"]
    assert summary["system_spec"]["satisfied"], summary["system_spec"]

    # The healthy agents never miss a tick, but for step 0's. Its MILP is the run's hardest
    # (~100-150 ms alone, against ~15 ms for a later step), and all four agents solve it at the
    # same instant T0 on two cores: measured in five runs on a loaded 2-core machine, 140-740 ms
    # against the 800 ms deadline (0.8 of the period), later steps at most ~200 ms. So a healthy agent
    # may miss step 0 (once, with its own solve late: not a step it did not run), nothing after.
    late = {(r.agent, r.t, r.fallback) for r in records if r.agent in (1, 4) and r.milp_status == "missed"}
    assert all(t == 0 and fallback == DEADLINE for _, t, fallback in late), (late, figures)
    assert a["deadline_misses"]["1"] <= 1 and a["deadline_misses"]["4"] <= 1, figures
    assert a["not_run"]["1"] == a["not_run"]["4"] == 0, figures
    # Agent 2 slept through ten periods: the steps due while it was frozen are not run (9 or 10,
    # by the phase of the stop and the resume against the ticks; 11 or 12 if it was slow to come
    # back on a loaded machine), each also a deadline miss.
    assert 9 <= a["not_run"]["2"] <= 12, figures
    assert a["deadline_misses"]["2"] >= a["not_run"]["2"], figures
    # Agent 3 was dead from step 25 (its plant says where it stopped) until its new process ticked.
    assert plant["t"] in (24, 25), plant
    assert 0 < a["not_run"]["3"] < 10, figures
    assert [r["agent"] for r in a["rejoined"]] == [3], figures
    (rejoin,) = a["rejoined"]
    first, last = rejoin["missed"]
    assert first == plant["t"] and rejoin["t"] == last + 1, rejoin
    assert a["not_run"]["3"] == last - first + 1, figures
    assert a["deadline_misses"]["3"] >= a["not_run"]["3"], figures

    # Nobody dropped a healthy agent, and every loss ended with the agent back.
    assert {e["agent"] for e in a["lost"]} <= {2, 3}, figures
    neighbours = {2: {1, 3}, 3: {2, 4}}
    for e in a["lost"] + a["back"]:
        assert e["seen_by"] in neighbours[e["agent"]], e
    for pair, kinds in losses(rec.events).items():
        assert kinds == ["lost", "back"] * (len(kinds) // 2) and kinds, (pair, kinds, figures)
    # The lease (DEFAULT_LEASE_MS) is far shorter than ten periods: a frozen agent 2 is lost to
    # its neighbours, and a killed agent 3 too; both are back before the end.
    assert zenoh_io.DEFAULT_LEASE_MS < 10 * PERIOD_S * 1000
    assert {(e["seen_by"], e["agent"]) for e in a["lost"]} == {(1, 2), (3, 2), (2, 3), (4, 3)}, figures
    assert (tmp_path / run_id / SUMMARY_FILE).is_file()

    # The lock-step messages were refused (the request with an error reply), recorded and logged
    # by each agent that got one, the reason naming the other protocol.
    assert answer.err is not None and b"is a message of the lock-step protocol" in answer.err.payload.to_bytes()
    crossed = {(e.agent, e.detail["kind"]) for e in rec.events
               if e.kind == "bad_message" and "of the lock-step protocol" in e.detail["reason"]}
    assert crossed == {(1, "output"), (3, "output"), (1, "gossip_request")}, crossed
    for i in (1, 3):
        assert "is a message of the lock-step protocol" in logs[str(i)].read_text(errors="replace")


# ------------------------------------------------------------------------- bad command lines

def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          stdin=subprocess.DEVNULL, timeout=120)


@pytest.mark.zenoh
def test_wall_clock_command_lines_without_what_they_need_exit_2(tmp_path):
    from agents.launcher import agent_command

    base = agent_command(1, "case_study", "r1", "tcp/127.0.0.1:7447")[1:] + ["--clock", "wall"]  # no python
    no_start = _run(*base, "--plant", str(tmp_path / "plant-1.json"))
    assert no_start.returncode == 2, no_start.stderr
    assert len(no_start.stderr.splitlines()) == 1 and "--start-at" in no_start.stderr, no_start.stderr

    missing = tmp_path / "no-such-plant.json"
    no_plant = _run(*base, "--start-at", repr(time.time() + 5), "--plant", str(missing), "--rejoin")
    assert no_plant.returncode == 2, no_plant.stderr
    assert len(no_plant.stderr.splitlines()) == 1, no_plant.stderr
    assert "--rejoin" in no_plant.stderr and str(missing) in no_plant.stderr, no_plant.stderr
    assert not missing.exists()

    bad = tmp_path / "bad-plant.json"
    bad.write_text('{"t": 3, "s": [1.0], "previous": null}')
    bad_plant = _run(*base, "--start-at", repr(time.time() + 5), "--plant", str(bad), "--rejoin")
    assert bad_plant.returncode == 2 and len(bad_plant.stderr.splitlines()) == 1, bad_plant.stderr
    assert f"--rejoin: {bad}: s: expected 2 finite numbers" in bad_plant.stderr, bad_plant.stderr

    inproc = _run("launch.py", "--clock", "wall", "--transport", "inproc", "--out", str(tmp_path / "runs"))
    assert inproc.returncode == 2, inproc.stderr
    assert "--clock wall" in inproc.stderr and "--transport inproc" in inproc.stderr, inproc.stderr
    assert not (tmp_path / "runs").exists()  # refused before anything was started or written
