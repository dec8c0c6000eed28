"""Faults (docs/design.md D10) with real processes: dead and hung agents, a stopped or crashed launcher,
bad scenarios. No mocks, no sleeps to wait for an event: waits are on queues, on the launcher's
output and on process exit, each with a time-out.

What other files already cover, and is not repeated here: a neighbour missing at the start (the
start barrier's time-out, ``tests/test_runtime.py``), Ctrl-C of the launcher
(``tests/test_launch.py``), a run log cut anywhere in its last frame (``tests/test_runlog.py``) and
``report`` on a log cut in the middle of a record (``tests/test_launch.py``), one bad scenario for
both transports (``tests/test_launch.py``).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import pytest
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.agent import EXIT_FAILED, EXIT_OK
from agents.launcher import agent_command
from agents.recorder import Recorder
from agents.runlog import SUMMARY_FILE, read_run
from agents.supervise import CLEANUP_DEADLINE_S, ORPHAN_POLL_S
from agents.transport import Transport
from dpmtl_core import scenario
from dpmtl_core.messages import Event
from tests.support import ROOT, RUN_TIMEOUT_S, Launched

LEASE_MS = zenoh_io.DEFAULT_LEASE_MS
EXIT_TIMEOUT_S = 60.0
#: Steps of the runs here: enough for a fault in the middle and several steps after it.
STEPS = 7
#: The step after whose completion the fault is injected.
FAULT_AFTER = 2


def _gone(pid: int) -> bool:
    """True if process ``pid`` no longer runs (a zombie waiting to be reaped counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def wait_gone(pids, timeout: float) -> list[int]:
    """Pids still running after waiting up to ``timeout`` s for them to end (polling /proc)."""
    deadline = time.monotonic() + timeout
    left = [p for p in pids if not _gone(p)]
    while left and time.monotonic() < deadline:
        time.sleep(0.05)  # polling another process's exit: nothing to wait on from here
        left = [p for p in left if not _gone(p)]
    return left


def kill_all(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def whole_steps(records) -> int:
    """Number of steps with a record of every agent."""
    have = {(r.t, r.agent) for r in records}
    return sum(all((t, a) in have for a in (1, 2, 3, 4)) for t in {t for t, _ in have})


# ---------------------------------------------------------------- a dead agent, via the launcher

@pytest.mark.zenoh
@pytest.mark.slow
def test_a_killed_agent_is_named_in_the_summary_and_the_others_finish(tmp_path):
    """``launch.py``: agent 2 is SIGKILLed once step FAULT_AFTER is recorded. Its neighbours (1
    and 3) lose it, stop waiting for it and never choose it as a partner again; every other agent
    runs to the last step; summary and report name the lost agent and the step."""
    run = Launched("--steps", str(STEPS), out=tmp_path / "runs")
    pids: dict[int, int] = {}
    try:
        _, _, run_dir = run.started()
        pids = run.agent_pids(4)
        run.wait_steps(FAULT_AFTER + 1, STEPS)
        os.kill(pids[2], signal.SIGKILL)
        status = run.finish()
    finally:
        if run.proc.poll() is None:
            run.finish(0)
        kill_all(pids.values())
    assert status == 1, run.text  # a run in which an agent died is reported as failed ...
    assert "agent 2 exited with status -9" in run.text
    log = read_run(run_dir)  # ... and is complete for the others
    assert not log.truncated
    last = {a: max(r.t for r in log.records if r.agent == a) for a in (1, 2, 3, 4)}
    assert last[1] == last[3] == last[4] == STEPS - 1 and FAULT_AFTER <= last[2] < STEPS - 1, last
    lost = [e for e in log.events if e.kind == "neighbour_lost"]
    assert {(e.agent, e.detail["neighbour"]) for e in lost} == {(1, 2), (3, 2)}
    for e in lost:
        # Lost at the step after agent 2's last record; or one later, if agent 2 had published
        # its output of that step before it died (the neighbours used it and dropped agent 2
        # from the next step on); or at its last step, if the token's loss arrived first.
        assert e.t in (last[2], last[2] + 1, last[2] + 2), (e, last[2])
    loss_t = {e.agent: e.t for e in lost}
    for r in log.records:
        if r.agent in (1, 3) and r.t > loss_t[r.agent]:
            assert r.partner != 2, r  # never a partner again
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert sorted((x["agent"], x["seen_by"], x["t"]) for x in summary["lost_agents"]) == \
        sorted((2, e.agent, e.t) for e in lost)
    # (summary["steps"] counts the steps with a record of every agent: those before the loss)
    assert summary["recorder"]["agents_gone"] == [2] and summary["recorder"]["agents_finished"] == [1, 3, 4]
    assert summary["stopped"] == "agent 2 failed"
    for e in lost:
        assert f"2 (seen by {e.agent} at t = {e.t})" in run.stdout, run.stdout


# ------------------------------------------------------- hung agents, with an in-process recorder

class Run:
    """A run with the recorder in this process and one process per agent: events are timed as
    they reach the recorder, and the test can stop, continue or kill agents."""

    def __init__(self, endpoint: str, tmp: Path, run_id: str, extra: dict[int, tuple[str, ...]]) -> None:
        self.sc = scenario.load("case_study").with_run(steps=STEPS)
        self.run_id, self.run_dir = run_id, tmp / run_id
        self.steps: queue.Queue[int] = queue.Queue()
        self.events: queue.Queue[tuple[float, Event]] = queue.Queue()
        self.recorder = Recorder(self.sc, run_id, endpoint, self.run_dir,
                                 on_step=lambda t, records: self.steps.put(t),
                                 on_event=lambda e: self.events.put((time.monotonic(), e))).start()
        self.logs = {i: open(tmp / f"{run_id}-agent{i}.log", "w+") for i in range(1, 5)}
        self.procs = {}
        for i in range(1, 5):
            cmd = agent_command(i, "case_study", run_id, endpoint, STEPS, self.sc.seed) + list(extra.get(i, ()))
            self.procs[i] = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=self.logs[i],
                                             stderr=subprocess.STDOUT)
        self.summary: dict | None = None

    def wait_step(self, t: int) -> None:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while self.steps.get(timeout=max(deadline - time.monotonic(), 0.0)) < t:
            pass

    def wait_event(self, pred, timeout: float) -> tuple[float, Event]:
        deadline = time.monotonic() + timeout
        while True:
            at, e = self.events.get(timeout=max(deadline - time.monotonic(), 0.0))
            if pred(e):
                return at, e

    def log(self, i: int) -> str:
        """Agent ``i``'s output so far (after close: all of it)."""
        if self.logs[i].closed:
            return self.texts[i]
        self.logs[i].seek(0)
        return self.logs[i].read()

    def close(self) -> dict:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
        if self.summary is None:   # the late ends of agents that exited 0, as the launcher waits for them
            self.recorder.wait_for_ends([i for i, p in self.procs.items() if p.returncode == 0])
            self.summary = self.recorder.close()
        self.texts = {i: self.log(i) for i in self.logs}
        for f in self.logs.values():
            f.close()
        return self.summary


def watch_token(endpoint: str, run_id: str, agent: int) -> tuple[zenoh.Session, queue.Queue]:
    """A session watching ``agent``'s liveliness token: (time, kind) of each change."""
    session = zenoh.open(zenoh_io.client_config(endpoint))
    q: queue.Queue = queue.Queue()
    session.liveliness().declare_subscriber(P.alive_key(run_id, agent),
                                            lambda s: q.put((time.monotonic(), s.kind)), history=True)
    return session, q


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_hung_agent_is_noticed_after_about_one_lease(router, tmp_path):
    """SIGSTOP agent 2 after step FAULT_AFTER: its token goes after about one lease (the router
    hears nothing more from it), its neighbours record it lost, and the run finishes without it."""
    run = Run(router, tmp_path, "hung-2", {})
    watcher, tokens = watch_token(router, "hung-2", 2)
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while tokens.get(timeout=max(deadline - time.monotonic(), 0.0))[1] != zenoh.SampleKind.PUT:
            pass
        run.wait_step(FAULT_AFTER)
        stopped_at = time.monotonic()
        os.kill(run.procs[2].pid, signal.SIGSTOP)
        dropped_at, kind = tokens.get(timeout=10 * LEASE_MS / 1000)
        assert kind == zenoh.SampleKind.DELETE
        lost_at, lost = run.wait_event(lambda e: e.kind == "neighbour_lost", RUN_TIMEOUT_S)
        assert run.recorder.wait(RUN_TIMEOUT_S), "the others did not finish"
        codes = {i: run.procs[i].wait(EXIT_TIMEOUT_S) for i in (1, 3, 4)}
    finally:
        watcher.close()
        summary = run.close()
    lease = LEASE_MS / 1000
    token_s, noticed_s = dropped_at - stopped_at, lost_at - stopped_at
    print(f"\nSIGSTOP: token gone after {token_s:.2f} s, first neighbour_lost at the recorder after "
          f"{noticed_s:.2f} s (lease {lease:.1f} s)")
    assert 0.5 * lease <= token_s <= 1.5 * lease, token_s  # the lease, not a closed socket
    assert token_s <= noticed_s <= token_s + lease + 2.0, noticed_s  # then one grace, maybe one step
    assert lost.detail["neighbour"] == 2 and lost.agent in (1, 3)
    assert codes == {1: 0, 3: 0, 4: 0}
    log = read_run(run.run_dir)
    assert {(e.agent, e.detail["neighbour"]) for e in log.events if e.kind == "neighbour_lost"} == {(1, 2), (3, 2)}
    assert {a: max(r.t for r in log.records if r.agent == a) for a in (1, 3, 4)} == {1: STEPS - 1, 3: STEPS - 1,
                                                                                    4: STEPS - 1}
    assert summary["recorder"]["agents_gone"] == [2]
    assert {x["agent"] for x in summary["lost_agents"]} == {2}


def watch_outputs(endpoint: str, run_id: str) -> tuple[zenoh.Session, dict[tuple[int, int], float]]:
    """A session timing the arrival of every agent's outputs: (agent, t) -> time."""
    session = zenoh.open(zenoh_io.client_config(endpoint))
    ctx = P.ProtocolContext.of(4, 2, STEPS - 1)
    arrivals: dict[tuple[int, int], float] = {}

    def arrived(sample: zenoh.Sample) -> None:
        at = time.monotonic()
        _, agent = P.parse_key(run_id, str(sample.key_expr))
        arrivals.setdefault((agent, P.LOCKSTEP.decode_output(agent, sample.payload.to_bytes(), ctx).t), at)

    session.declare_subscriber(P.agent_wildcard(run_id, P.KeyKind.OUTPUT), arrived)
    return session, arrivals


#: What this process's clock may add to, or take from, the agents' own timing: a message's trip
#: through the router to this process, and a loaded machine's delay in running an agent whose
#: deadline has passed. The agents' promises are exact; only their observation here is not.
OBSERVED_S = 2.0


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_hung_agent_with_a_long_lease_is_dropped_at_the_barrier_time_out(router, tmp_path):
    """Agent 2 announces a 60 s lease, so its token outlives a SIGSTOP: only the barrier time-out
    can save its neighbours. They publish a ``barrier_timeout`` event (phase "step") naming it, go
    on without it, and finish. Continued after the others are done (and the recorder is gone),
    agent 2 does not wait forever either.

    The window is the agents' rule (``agents/agent.py``): a neighbour j still missing from step t
    times out ``barrier + slack`` after the later of j's own output of step t and the last message
    it heard from agent 2. That last message can come well before the SIGSTOP (agent 2 may sit
    in its own barrier for a while), so the window counts from the outputs seen on the wire, not
    from the signal."""
    barrier = 4.0
    # the agents' rule: barrier time-out + slack (solve time limit + gossip time-out, barrier / 2)
    expected = barrier + scenario.load("case_study").time_limit_s + barrier / 2
    extra = {i: ("--barrier-timeout", str(barrier)) for i in (1, 3, 4)}
    extra[2] = ("--barrier-timeout", str(barrier), "--lease-ms", "60000")
    watcher, arrivals = watch_outputs(router, "hung-long-2")
    run = Run(router, tmp_path, "hung-long-2", extra)
    try:
        run.wait_step(FAULT_AFTER)
        stopped_at = time.monotonic()
        os.kill(run.procs[2].pid, signal.SIGSTOP)
        at, timeout_event = run.wait_event(lambda e: e.kind == "barrier_timeout" and 2 in e.detail["missing"],
                                           RUN_TIMEOUT_S)
        seen = arrivals.copy()  # before SIGCONT below lets agent 2 publish again
        codes = {i: run.procs[i].wait(RUN_TIMEOUT_S) for i in (1, 3, 4)}
        assert codes == {1: 0, 3: 0, 4: 0}, {i: run.log(i)[-2000:] for i in (1, 3, 4)}
        summary = run.recorder.close()
        run.summary = summary
        os.kill(run.procs[2].pid, signal.SIGCONT)
        code2 = run.procs[2].wait(barrier + EXIT_TIMEOUT_S)
    finally:
        watcher.close()
        run.close()
    j, t = timeout_event.agent, timeout_event.t
    last_of_2 = max(at2 for (a, _), at2 in seen.items() if a == 2)
    own = seen[(j, t)]
    print(f"\nbarrier time-out event of agent {j} at t = {t}: {at - max(own, last_of_2):.2f} s after the later "
          f"of its output and agent 2's last ({at - stopped_at:.2f} s after SIGSTOP; time-out with slack "
          f"{expected:g} s)")
    assert timeout_event.detail["missing"] == [2] and timeout_event.detail["phase"] == "step"
    assert j in (1, 3) and timeout_event.detail["waited_s"] >= expected - 0.01  # from its own output, exactly
    assert max(t2 for a, t2 in seen if a == 2) < t  # agent 2 stopped before its output of step t
    # Never before the time-out counted from agent 2's last message (its last output, or later) ...
    assert at >= max(own, last_of_2) + expected - OBSERVED_S, (at - max(own, last_of_2), expected)
    # ... and at most one time-out after the later of j's output and the stop (2 is silent since).
    assert at <= max(own, stopped_at) + expected + OBSERVED_S, (at - max(own, stopped_at), expected)
    log = read_run(run.run_dir)
    timeouts = {(e.agent, tuple(e.detail["missing"])) for e in log.events if e.kind == "barrier_timeout"}
    lost = {(e.agent, e.detail["neighbour"]) for e in log.events if e.kind == "neighbour_lost"}
    assert {(1, (2,)), (3, (2,))} <= timeouts and {(1, 2), (3, 2)} <= lost
    # No cascade: agent 4, two hops away, waits for 1 and 3 while they wait out agent 2, but
    # their heartbeats (their output repeated every barrier / 2) keep its deadline off.
    assert timeouts == {(1, (2,)), (3, (2,))} and lost == {(1, 2), (3, 2)}
    assert {a: max(r.t for r in log.records if r.agent == a) for a in (1, 3, 4)} == {1: STEPS - 1, 3: STEPS - 1,
                                                                                    4: STEPS - 1}
    # It ended by itself (the wait above is bounded), and says why: its neighbours and the
    # recorder are gone. (With no live neighbour left it may run its remaining steps alone.)
    assert code2 in (EXIT_OK, EXIT_FAILED), code2
    assert "the recorder's token went away" in run.log(2), run.log(2)[-2000:]


# ------------------------------------------------------------------ the launcher stopped or crashed

@pytest.mark.zenoh
@pytest.mark.slow
def test_sigterm_stops_every_agent_and_keeps_a_readable_log(tmp_path):
    """SIGTERM (what a batch system or ``kill`` sends) mid-run: status 143, no agent process left,
    and ``report`` reads the run up to its last step. (Ctrl-C is in tests/test_launch.py.)"""
    steps = 60
    run = Launched("--steps", str(steps), out=tmp_path / "runs")
    pids: dict[int, int] = {}
    try:
        _, _, run_dir = run.started()
        pids = run.agent_pids(4)
        run.wait_steps(1, steps)
        run.signal(signal.SIGTERM)
        status = run.finish()
        left = wait_gone(pids.values(), 5.0)
    finally:
        if run.proc.poll() is None:
            run.finish(0)
        kill_all(pids.values())
    assert status == 128 + signal.SIGTERM, run.text
    assert left == [], f"agent processes left behind: {left}"
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["stopped"] == "SIGTERM" and not summary["complete"] and 1 <= summary["steps"] < steps
    rep = subprocess.run([sys.executable, "launch.py", "report", str(run_dir)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert f"{summary['steps']} of {steps} steps" in rep.stdout
    log = read_run(run_dir)  # closed by the launcher: whole, with its end frame
    assert not log.truncated and whole_steps(log.records) >= summary["steps"]


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_crashed_launcher_leaves_a_readable_log_and_no_agent_waits_forever(tmp_path):
    """SIGKILL of the launcher (a crash: no clean-up at all). The run log is read up to the last
    whole record and ``report`` says it was cut; the orphaned agents end by themselves, within
    their clean-up deadline (agents.supervise.die_with_parent)."""
    steps = 60
    run = Launched("--steps", str(steps), out=tmp_path / "runs")
    pids: dict[int, int] = {}
    try:
        _, _, run_dir = run.started()
        pids = run.agent_pids(4)
        run.wait_steps(2, steps)
        run.signal(signal.SIGKILL)
        assert run.finish() == -signal.SIGKILL
        # The kernel sends each agent SIGTERM as the launcher dies (or the watchdog notices within
        # ORPHAN_POLL_S), and a clean-up that hangs is ended CLEANUP_DEADLINE_S later.
        bound = ORPHAN_POLL_S + CLEANUP_DEADLINE_S + EXIT_TIMEOUT_S
        left = wait_gone(pids.values(), bound)
    finally:
        kill_all(pids.values())
    assert left == [], f"agents still running {bound:g} s after the launcher died: {left}"
    log = read_run(run_dir)
    assert log.truncated and not (run_dir / SUMMARY_FILE).exists()
    assert whole_steps(log.records) >= 2
    rep = subprocess.run([sys.executable, "launch.py", "report", str(run_dir)], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert "cut" in rep.stderr and f"of {steps} steps" in rep.stdout


# ---------------------------------------------------------------------------- bad scenarios

CASE_TEXT = (resources.files("dpmtl_core.scenarios") / "case_study.toml").read_text(encoding="utf-8")

# (name, (old, new) edits of the case study, words the error must contain besides the file name)
BAD_SCENARIOS = [
    ("not TOML", [("[graph]", "[graph")], "not valid TOML"),
    ("unknown key", [("[run]", "[run]\nsteeps = 3")], "run.steeps"),
    ("wrong type", [("horizon = 15", 'horizon = "15"')], "controller.horizon"),
    ("MTL syntax error", [('formula = "F[0,15) in(R2)"', 'formula = "F[0,15) in(R2"')], "system.formula"),
    ("unknown region", [('formula = "F[0,15) in(R2)"', 'formula = "F[0,15) in(R9)"')], "R9"),
    ("edge to an unknown agent", [("[3, 4]]", "[3, 5]]")], "graph.edges"),
    ("disconnected graph", [("edges = [[1, 2], [1, 4], [2, 3], [3, 4]]", "edges = [[1, 2], [3, 4]]")],
     "not connected"),
    ("negative epsilon", [("epsilon = 1.791759469228055", "epsilon = -1.0")], "agents[0].epsilon"),
    ("delta out of range", [("delta = 0.1\n", "delta = 1.5\n")], "agents[0].delta"),
    ("bad mechanism", [('mechanism = "classic"', 'mechanism = "laplace"')], "privacy.mechanism"),
    ("empty region", [("R1 = { lo = [-10.0, -10.0], hi = [10.0, 10.0] }",
                       "R1 = { lo = [10.0, -10.0], hi = [-10.0, 10.0] }")], "regions.R1"),
    ("wrong dimension", [("initial = [-100.0, -100.0]", "initial = [-100.0, -100.0, 0.0]")], "agents[0].initial"),
    ("no steps", [("steps = 500", "steps = 0")], "run.steps"),
]


@pytest.mark.zenoh
@pytest.mark.parametrize("name, edits, words", BAD_SCENARIOS, ids=[b[0] for b in BAD_SCENARIOS])
def test_every_scenario_error_stops_the_launcher_before_anything_starts(tmp_path, name, edits, words):
    """Under the secure profile, the one with the most to do before a run (its logins): the
    scenario is read before any profile's first step, so the default profile would add nothing
    but time (it is tests/test_launch.py's one bad scenario, for both transports)."""
    text = CASE_TEXT
    for old, new in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, new)
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "runs"
    args = ["--scenario", str(path), "--out", str(out), "--secure"]
    proc = subprocess.run([sys.executable, "launch.py", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 2, proc.stderr
    assert str(path) in proc.stderr and words in proc.stderr, proc.stderr
    assert "router" not in proc.stderr and "pid" not in proc.stderr  # nothing was started
    assert not out.exists() and proc.stdout == ""  # no run directory, no credentials, no table


@pytest.mark.zenoh
@pytest.mark.parametrize("args, words", [
    (["--scenario", "no_such_scenario"], "no_such_scenario"),
    (["--seed", "-1"], "seed"),
    (["--steps", "-3"], "steps"),
])
def test_bad_run_options_stop_the_launcher_before_anything_starts(tmp_path, args, words):
    out = tmp_path / "runs"
    proc = subprocess.run([sys.executable, "launch.py", *args, "--out", str(out)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 2 and words in proc.stderr, proc.stderr
    assert "pid" not in proc.stderr and not out.exists() and proc.stdout == ""


@pytest.mark.zenoh
def test_an_agent_still_sending_without_its_token_is_waited_for_and_a_silent_one_for_a_lease(router, tmp_path):
    """The launcher's wait for the ends of agents on other hosts (``Recorder.wait_for_ends``): an
    agent whose token never reaches the recorder (lost on the way, as when a router of the mesh
    goes away) but whose records keep coming is running, so it is waited for beyond one lease,
    until its end; one that is silent (no token, nothing sent) is waited for one lease from the
    call, then not. Records go every 50 ms: the lease (3 s) bounds the gap between two of them."""
    from dpmtl_core import sim

    lease_s = 3.0
    sc = scenario.load("case_study").with_run(steps=200)
    records = [r for r in sim.simulate(sc).records if r.agent == 1]
    run_id = "no-token"
    rec = Recorder(sc, run_id, router, tmp_path / run_id, lease_ms=int(lease_s * 1000)).start()
    agent = zenoh.open(zenoh_io.client_config(router))
    results: dict[int, tuple[bool, float]] = {}   # agent -> (its wait's result, when it returned)

    def wait(i: int) -> None:
        results[i] = (rec.wait_for_ends([i]), time.monotonic())

    waiters = {i: threading.Thread(target=wait, args=(i,)) for i in (1, 2)}
    try:
        truth = agent.declare_publisher(P.truth_key(run_id, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        began = time.monotonic()
        for th in waiters.values():
            th.start()
        sent = 0
        while time.monotonic() < began + 2.5 * lease_s:   # agent 1 runs on, past one lease
            truth.put(P.encode(records[sent]))
            sent += 1
            time.sleep(0.05)   # the agent's pace; what the test awaits are the waiters, below
        assert waiters[1].is_alive(), results
        truth.put(P.encode(Event("end", 1, records[sent - 1].t, {"published": sent, "gossip": 0, "rejected": 0})))
        for th in waiters.values():
            th.join(RUN_TIMEOUT_S)
    finally:
        agent.close()
        rec.close()
    ended, waited_1 = results[1][0], results[1][1] - began   # from before the waits began
    silent, waited_2 = results[2][0], results[2][1] - began
    print(f"agent 1 (sending, no token): {ended} after {waited_1:.2f} s; agent 2 (silent): {silent} after {waited_2:.2f} s")
    assert ended and waited_1 >= 2.5 * lease_s and len(rec.records) == sent
    assert not silent and waited_2 >= lease_s


@pytest.mark.zenoh
def test_the_recorders_sync_answer_comes_once_everything_put_before_is_recorded(router, tmp_path):
    """What a finished agent does before it closes its session (``Transport.sync``): a get on
    the setup key with ``sync``, which the recorder answers once it has handled everything that
    arrived before it. So after each burst of 50 records from one session, a True answer means
    every record put so far is recorded, and this holds for 20 bursts beside a busy Python thread
    in the recorder's process (with the truth stream and the queryable on Python threads of their
    own, about one burst in five was short there); a plain get on the key still gives the setup;
    and with the recorder gone the sync answers False (nothing to wait for)."""
    from dpmtl_core import sim
    from dpmtl_core.agent_core import AgentCore

    sc = scenario.load("case_study").with_run(steps=250)
    records = sim.simulate(sc).records
    run_id = "sync"
    rec = Recorder(sc, run_id, router, tmp_path / run_id).start()
    session = zenoh.open(zenoh_io.client_config(router))
    stop = threading.Event()

    def hold_the_gil() -> None:   # a loop in Python, as a live view or plotting in the launcher
        while not stop.is_set():
            sum(i * i for i in range(20_000))

    busy = threading.Thread(target=hold_the_gil, daemon=True)
    busy.start()
    try:
        io = Transport(session, AgentCore(sc, 1, rec.setup), run_id, sc, P.LOCKSTEP)
        short = []
        for start in range(0, len(records), 50):
            for r in records[start:start + 50]:
                session.put(P.truth_key(run_id, r.agent), P.encode(r), congestion_control=zenoh.CongestionControl.BLOCK)
            assert io.sync()
            if len(rec.records) != start + 50:
                short.append((start + 50, len(rec.records)))
        assert not short, short   # (records put, records recorded) when the sync answered
        assert len(rec.records) == len(records) == 1000
        setup = session.get(P.setup_key(run_id), timeout=RUN_TIMEOUT_S).recv()
        assert setup.ok.payload.to_bytes() == P.encode_setup(rec.setup)
        rec.close()
        assert not io.sync(timeout=2.0)
    finally:
        stop.set()
        busy.join()
        session.close()
        rec.close()


@pytest.mark.zenoh
def test_the_end_of_an_agent_counted_gone_too_early_is_still_recorded(router, tmp_path):
    """Under load an agent's last records and end event can reach the recorder after its token's
    deletion and the grace (they queue in the router behind its other messages, and Zenoh sends
    declarations ahead of data). The launcher waits for the end of every agent whose process
    exited with status 0 (``Recorder.wait_for_ends``): here the grace is 0, the token goes first,
    and the record and end come after the recorder counted the agent gone and the run done."""
    from dpmtl_core import sim

    sc = scenario.load("case_study").with_run(steps=1)
    record = next(r for r in sim.simulate(sc).records if r.agent == 1)
    run_id = "late-end"
    rec = Recorder(sc, run_id, router, tmp_path / run_id, grace_s=0.0).start()
    agent = zenoh.open(zenoh_io.client_config(router))
    try:
        truth = agent.declare_publisher(P.truth_key(run_id, 1), congestion_control=zenoh.CongestionControl.BLOCK)
        token = agent.liveliness().declare_token(P.alive_key(run_id, 1))
        while 1 not in rec.alive:
            assert rec.wait(0.05) is False
        for i in (2, 3, 4):
            rec.agent_exited(i, EXIT_FAILED)   # never started: gone at once
        assert rec.wait_for_ends([1], timeout=0.0) is False
        token.undeclare()
        assert rec.wait(RUN_TIMEOUT_S), "the recorder did not count agent 1 gone"
        assert rec.summary()["recorder"]["agents_gone"] == [1, 2, 3, 4] and not rec.records
        truth.put(P.encode(record))
        truth.put(P.encode(Event("end", 1, record.t, {"published": 1, "gossip": 0, "rejected": 0})))
        assert rec.wait_for_ends([1], timeout=RUN_TIMEOUT_S), rec.summary()["recorder"]
    finally:
        agent.close()
        summary = rec.close()
    assert [(r.t, r.agent) for r in rec.records] == [(0, 1)]
    assert rec.records[0].comparable() == record.comparable()
    assert summary["recorder"]["agents_finished"] == [1] and summary["recorder"]["agents_gone"] == [2, 3, 4]
