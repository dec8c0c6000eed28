"""Edges and faults of the command line: every bad input is one line and exit status 2, a failed
environment one line and exit status 1 within a bounded time, a run with records missing exit
status 3, and Ctrl-C on the virtual clock keeps what was simulated (exit status 130). The exit
statuses are declared once, in :mod:`agents.exits`."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime

import pytest

from agents import exits
from agents.runlog import SUMMARY_FILE, read_run
from dpmtl_core import freesim, scenario
from tests.support import ROOT, RUN_TIMEOUT_S, WAIT_S, Launched, await_exit, processes, running

LAUNCH = [sys.executable, "launch.py"]
#: What a user must never read: Rust source paths, Python tracebacks.
LEAKS = re.compile(r"\.rs:\d+|/\.cargo/|Traceback|Json5Err")
#: How long an agent process may take to exit once it has decided to (interpreter teardown, with
#: numpy and Zenoh loaded, on a loaded 2-core machine).
EXIT_S = 5.0


def launch(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(LAUNCH + list(args), cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def faulty(steps: int = 8) -> scenario.Scenario:
    return scenario.load("case_study", steps=steps).with_values({
        "faults.crashes": [{"agent": 2, "at": 2, "periods": 3}],
        "faults.stalls": [{"agent": 3, "at": 1, "periods": 2}]})


# ------------------------------------------------------------------------------ in process (core)

@pytest.mark.core
def test_exit_statuses_are_declared_once_and_listed_in_the_help():
    from agents.launcher import _parser

    assert (exits.EXIT_OK, exits.EXIT_FAILED, exits.EXIT_USAGE, exits.EXIT_INCOMPLETE,
            exits.EXIT_INTERRUPTED) == (0, 1, 2, 3, 130)
    text = " ".join(_parser().format_help().split())
    for code, meaning in exits.MEANINGS.items():
        assert f"{code} {meaning.split()[0]}" in text, (code, text)
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for code in exits.MEANINGS:
        assert re.search(rf"^\| `{code}` \|", readme, re.M), code


@pytest.mark.core
@pytest.mark.parametrize("endpoint, listen, expected", [
    ("foo", True, "expected PROTO/HOST:PORT"),
    ("tcp/127.0.0.1:0", True, "port must be in 1..65535, got 0"),
    ("tcp/127.0.0.1:70000", False, "port must be in 1..65535"),
    ("ws/127.0.0.1:7447", False, "unknown protocol 'ws'"),
    ("tcp/:7447", False, "no host"),
    ("tcp/127.0.0.1:7447x", False, "expected PROTO/HOST:PORT"),
    ("tcp/127.0.0.1:7447", False, None), ("tcp/0.0.0.0:7447", True, None), ("tls/[::1]:7447", True, None),
    ("quic/host.example:7447", False, None), ("udp/10.0.0.1:7447#iface=eth0", False, None),
])
def test_endpoints_are_checked_by_our_own_rule(endpoint, listen, expected):
    from agents.zenoh_io import check_endpoint

    problem = check_endpoint(endpoint, listen=listen)
    assert (problem is None) == (expected is None) and (expected is None or expected in problem), problem


@pytest.mark.core
def test_zenoh_errors_read_as_one_short_line():
    from agents.zenoh_io import error_reason

    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already "
           "in use (os error 98) at /root/.cargo/git/checkouts/zenoh/io/tcp.rs:61.] at /root/.cargo/x/unicast.rs:338.")
    assert error_reason(raw) == "address in use"
    assert error_reason("Unable to connect to any of [Single(tcp/127.0.0.1:9)]!  at /root/.cargo/o.rs:447.") \
        == "no router answers there"
    assert not LEAKS.search(error_reason("something odd at /root/.cargo/git/a/b.rs:12."))


@pytest.mark.core
def test_the_virtual_clock_reports_each_step_as_it_goes():
    """``simulate_free(on_step=...)`` reports a step as soon as no agent can add to it (crashes and
    stalls included): the same records in the same order, and an exception of on_step (Ctrl-C)
    stops the simulation there."""
    sc = faulty()
    seen: list = []
    result = freesim.simulate_free(sc, on_step=lambda t, rs: seen.append((t, rs)))
    assert [t for t, _ in seen] == list(range(sc.steps))
    assert [r for _, rs in seen for r in rs] == result.records
    assert result.records == freesim.simulate_free(sc).records

    class Stop(BaseException):
        pass

    calls = []

    def stop_at_2(t, rs):
        calls.append(t)
        if t == 2:
            raise Stop

    started = time.perf_counter()
    with pytest.raises(Stop):
        freesim.simulate_free(scenario.load("case_study", steps=40), on_step=stop_at_2)
    assert calls == [0, 1, 2]
    assert time.perf_counter() - started < 30


@pytest.mark.core
def test_missing_records_name_the_agents_and_steps():
    from agents.report import missing_records, missing_text
    from dpmtl_core import sim

    result = sim.simulate(scenario.load("case_study", steps=6))
    kept = [r for r in result.records if not (r.agent == 2 and r.t in (1, 2, 3)) and not (r.agent == 4 and r.t == 5)]
    missing = missing_records(6, [1, 2, 3, 4], kept)
    assert missing == {2: [1, 2, 3], 4: [5]}
    assert missing_text(missing) == "records missing: agent 2 (steps 1..3), agent 4 (step 5)"
    assert missing_records(6, [1, 2, 3, 4], result.records) == {}


# ---------------------------------------------------------------------------- the launcher (zenoh)

def _one_line(proc: subprocess.CompletedProcess[str], status: int, expected: str) -> None:
    assert proc.returncode == status, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and expected in errors[0], proc.stderr
    assert not LEAKS.search(proc.stderr), proc.stderr


@pytest.mark.zenoh
@pytest.mark.parametrize("args, expected", [
    (["--listen", "foo"], "--listen: 'foo': expected PROTO/HOST:PORT"),
    (["--connect", "tcp/127.0.0.1:99999"], "--connect: 'tcp/127.0.0.1:99999': port must be in 1..65535"),
    (["--steps", "0"], "--steps: must be >= 1, got 0"),
    (["--clock", "wall", "--start-in", "-5"], "--start-in: must be a finite number of seconds >= 0, got -5"),
    (["--clock", "wall", "--start-in", "nan"], "--start-in: must be a finite number of seconds >= 0, got nan"),
    (["--remote-timeout", "5"], "--remote-timeout: only with --spawn"),
])
def test_bad_input_is_one_line_and_status_2(tmp_path, args, expected):
    out = tmp_path / "runs"
    proc = launch("--steps", "2", *args, "--out", str(out), timeout=120)
    _one_line(proc, exits.EXIT_USAGE, expected)
    assert not out.exists() and proc.stdout == ""


@pytest.mark.zenoh
def test_a_scenario_with_several_errors_reports_them_all(tmp_path):
    from importlib import resources

    text = (resources.files("dpmtl_core.scenarios") / "case_study.toml").read_text(encoding="utf-8")
    path = tmp_path / "two.toml"
    path.write_text(text.replace("gamma_min = 0.9", "gamma_min = 1.5").replace('gossip = "optimal"', 'gossip = "x"'))
    proc = launch("--scenario", str(path), "--out", str(tmp_path / "runs"), timeout=120)
    assert proc.returncode == exits.EXIT_USAGE
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 2 and all(f"error: {path}: " in line for line in errors), proc.stderr
    assert {line.split(": ")[3] for line in errors} == {"system.gamma_min", "graph.gossip"}, errors


@pytest.mark.zenoh
def test_a_port_in_use_is_one_line_and_status_1_before_the_sdp(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        started = time.monotonic()
        proc = launch("--steps", "2", "--listen", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path / "runs"),
                      timeout=120)
    _one_line(proc, exits.EXIT_FAILED, f"error: cannot listen on tcp/127.0.0.1:{port}: address in use")
    assert time.monotonic() - started < 60
    assert not (tmp_path / "runs").exists()


def _unused_port() -> int:
    with socket.socket() as s:   # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.zenoh
def test_connecting_to_no_router_is_one_line_and_status_1(tmp_path):
    """The recorder retries the router at ``--connect`` until ``--connect-timeout`` after the
    launcher's start, then the run gives up on one line."""
    port, timeout = _unused_port(), 2.0
    started = time.monotonic()
    proc = launch("--steps", "2", "--connect", f"tcp/127.0.0.1:{port}", "--connect-timeout", f"{timeout:g}",
                  "--out", str(tmp_path / "runs"), timeout=120)
    _one_line(proc, exits.EXIT_FAILED, f"error: cannot connect to the router at tcp/127.0.0.1:{port}: "
                                       f"no router answers there (retried for {timeout:g} s from the start")
    assert time.monotonic() - started >= timeout
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


class AgentProcess:
    """``python -m agents ...`` with its log (stderr) read line by line on a thread."""

    def __init__(self, cmd: list[str]) -> None:
        self.started = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=ROOT, text=True, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        self.lines: list[str] = []
        self._new = threading.Condition()
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self) -> None:
        for line in self.proc.stderr:
            with self._new:
                self.lines.append(line)
                self._new.notify_all()

    def wait_for(self, pattern: str, timeout: float) -> str:
        """The first log line matching ``pattern`` (awaited at most ``timeout`` s)."""
        with self._new:
            ok = self._new.wait_for(lambda: any(re.search(pattern, x) for x in self.lines) or
                                    (self.proc.poll() is not None and not self._reader.is_alive()), timeout)
            found = [x for x in self.lines if re.search(pattern, x)]
        assert ok and found, f"no {pattern!r} in the log:\n{self.text}"
        return found[0]

    def finish(self, timeout: float) -> int:
        try:
            status = self.proc.wait(timeout)
            self.proc_ended = time.monotonic()
            return status
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._reader.join(WAIT_S)

    @property
    def text(self) -> str:
        return "".join(self.lines)


@pytest.mark.zenoh
def test_agents_started_before_their_router_retry_and_the_run_completes(tmp_path):
    """Four agents are started with no router at their endpoint; once each has logged its first
    failed attempt, the router and the recorder come up there, and the run completes."""
    from agents.launcher import agent_command
    from agents.recorder import Recorder
    from agents.zenoh_io import open_router

    steps, run_id = 2, "late-router"
    endpoint = f"tcp/127.0.0.1:{_unused_port()}"
    sc = scenario.load("case_study", steps=steps)
    agents = {i: AgentProcess(agent_command(i, "case_study", run_id, endpoint, steps, sc.seed)
                              + ["--barrier-timeout", "120"]) for i in (1, 2, 3, 4)}
    router = rec = None
    try:
        for i, a in agents.items():
            a.wait_for(rf"agent {i}: no router at {re.escape(endpoint)} yet \(no router answers there\); retrying",
                       timeout=RUN_TIMEOUT_S)
        router, _ = open_router(endpoint)
        rec = Recorder(sc, run_id, endpoint, tmp_path / run_id).start()
        finished = rec.wait(RUN_TIMEOUT_S)
        codes = {i: a.finish(RUN_TIMEOUT_S) for i, a in agents.items()}
        rec.wait_for_ends([i for i, code in codes.items() if code == 0])   # as the launcher waits
    finally:
        for a in agents.values():
            if a.proc.poll() is None:
                a.finish(0)
        summary = rec.close() if rec is not None else None
        if router is not None:
            router.close()
    logs = "\n".join(f"--- agent {i}\n{a.text[-2000:]}" for i, a in agents.items())
    assert finished and codes == {1: 0, 2: 0, 3: 0, 4: 0}, logs
    assert summary["steps"] == steps and len(rec.records) == 4 * steps, summary


@pytest.mark.zenoh
def test_an_agent_with_no_router_exits_1_after_its_barrier_time_out(tmp_path):
    """No router ever comes: the agent retries until its barrier time-out, counted from its
    process's start, then says so on one line and exits 1. Bound, from the code
    (zenoh_io.open_client): no pause runs past the deadline and a refused attempt on loopback
    takes milliseconds, so the error comes within the time-out plus the last pause's overshoot (at
    most RETRY_MAX_S, on a loaded machine), and the process ends EXIT_S after it. The times are
    the agent's own log stamps: its imports (before any attempt) are the machine's, not the code's.
    If they outlast the time-out, the one attempt made is the last."""
    from agents.launcher import agent_command
    from agents.zenoh_io import RETRY_MAX_S

    barrier = 3.0
    endpoint = f"tcp/127.0.0.1:{_unused_port()}"
    started = time.time()
    agent = AgentProcess(agent_command(1, "case_study", "no-router", endpoint, 2, None)
                         + ["--barrier-timeout", f"{barrier:g}"])
    status = agent.finish(RUN_TIMEOUT_S)
    ended = time.time()
    assert status == exits.EXIT_FAILED, agent.text
    errors = [line for line in agent.lines if " ERROR " in line]
    assert len(errors) == 1 and errors[0].rstrip().endswith(
        f"agent 1: cannot connect to the router at {endpoint}: no router answers there "
        f"(retried for {barrier:g} s from the process's start: --barrier-timeout)"), agent.text
    assert not LEAKS.search(agent.text), agent.text

    def stamp(line: str) -> float:   # logging's asctime: local time, to the millisecond
        return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()

    error_s = stamp(errors[0]) - started
    retried = [line for line in agent.lines if "no router at" in line and "retrying" in line]
    # (the process's start time is known to a clock tick, 10 ms, and the stamps to 1 ms)
    assert error_s >= barrier - 0.02, (error_s, agent.text)
    if retried:   # the first attempt came before the deadline
        assert error_s <= barrier + RETRY_MAX_S, (error_s, agent.text)
    assert ended - stamp(errors[0]) <= EXIT_S + 0.01, (ended - stamp(errors[0]), agent.text)


@pytest.mark.zenoh
def test_remote_agents_that_never_start_end_the_wait(tmp_path):
    started = time.monotonic()
    proc = launch("--steps", "2", "--spawn", "1,2,3", "--remote-timeout", "3", "--out", str(tmp_path / "runs"),
                  timeout=120)
    _one_line(proc, exits.EXIT_FAILED, "error: agent 4 did not connect within 3 s (--remote-timeout)")
    assert time.monotonic() - started < 90
    assert "pid" not in proc.stderr   # no local agent was started


@pytest.mark.zenoh
def test_ctrl_c_on_the_virtual_clock_keeps_the_steps_so_far(tmp_path):
    run = Launched("--clock", "virtual", "--steps", "60", out=tmp_path / "runs")
    try:
        run.wait_for(r"recording into|: [1-9]\d*/60 steps", timeout=300)
        run.wait_for(r": [1-9]\d*/60 steps", timeout=300)   # progress, step by step
        run.signal(signal.SIGINT)
        status = run.finish(timeout=120)
    finally:
        if run.proc.poll() is None:
            run.proc.kill()
    assert status == exits.EXIT_INTERRUPTED, "".join(run.stderr)
    (run_dir,) = [d for d in (tmp_path / "runs").iterdir() if not d.is_symlink()]
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["stopped"] == "SIGINT" and not summary["complete"]
    log = read_run(run_dir)
    assert 1 <= summary["steps"] < 60 and len({r.t for r in log.records}) >= summary["steps"]
    assert not LEAKS.search("".join(run.stderr))


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_run_with_records_missing_exits_3_and_says_which(tmp_path):
    """Agent 4 runs elsewhere (``--spawn 1,2,3``, started here by hand from the printed command) and
    is killed mid-run: the free-running others go on to the end, and the launcher (and ``report``)
    names agent 4's missing steps and exits with 3, not 0."""
    import shlex

    period, steps = 0.5, 12
    run = Launched("--clock", "wall", "--period", repr(period), "--steps", str(steps), "--spawn", "1,2,3",
                   "--start-in", "8", "--remote-timeout", "60", out=tmp_path / "runs")
    agent = None
    try:
        m = run.wait_for(r"\s\s+agent 4: (.+)$", timeout=300)
        cmd = shlex.split(m[1].rstrip())
        cmd[0] = sys.executable
        start_at = float(cmd[cmd.index("--start-at") + 1])
        agent = subprocess.Popen(cmd, cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL)
        time.sleep(max(start_at + 3 * period - time.time(), 0.0))
        agent.kill()
        agent.wait()
        status = run.finish(timeout=300)
    finally:
        if agent is not None and agent.poll() is None:
            agent.kill()
            agent.wait()
        if run.proc.poll() is None:
            run.proc.kill()
    text = "".join(run.stderr)
    assert status == exits.EXIT_INCOMPLETE, text
    m = re.search(r"records missing: agent 4 \(steps? (\d+)(?:\.\.(\d+))?\); the run is incomplete", text)
    assert m and int(m[2] or m[1]) == steps - 1, text
    assert not re.search(r"records missing: .*agent [123] ", text), text
    (run_dir,) = [d for d in (tmp_path / "runs").iterdir() if not d.is_symlink()]
    rep = launch("report", str(run_dir), timeout=300)
    assert rep.returncode == exits.EXIT_INCOMPLETE, rep.stderr
    assert m[0] in rep.stderr, rep.stderr


# ------------------------------------------------------------------ no recorder, no run

@pytest.mark.zenoh
def test_free_running_agents_stop_when_the_recorder_is_gone(router, tmp_path):
    """Free-running agents whose recorder goes (its session closed) once they run stop by
    themselves, log why and exit 1. Bound, from the code: the recorder's token goes at once with
    its session (within one lease if it hung), the loss takes effect LOSS_GRACE_S later, a tick
    under way ends within the controller's time limit, and the process exits (EXIT_S)."""
    from agents.launcher import agent_command
    from agents.recorder import Recorder
    from agents.transport import LOSS_GRACE_S
    from agents.zenoh_io import DEFAULT_LEASE_MS

    period, run_id = 0.5, "no-recorder"
    sc = scenario.load("case_study", steps=200).with_values({"run.period_s": period})
    rec = Recorder(sc, run_id, router, tmp_path / run_id, clock="wall").start()
    start_at = round(time.time() + 3.0, 3)
    agents = {i: AgentProcess(agent_command(i, "case_study", run_id, router, sc.steps, sc.seed,
                                            wall=(start_at, period, tmp_path / f"plant-{i}.json")))
              for i in (1, 2)}   # two are enough (free-running agents tick without their neighbours)
    try:
        for i, a in agents.items():   # each agent is in its loop (ticking, or waiting for step 0)
            a.wait_for(rf"agent {i}: free-running on run {run_id}", timeout=RUN_TIMEOUT_S)
        rec.close()
        gone = time.monotonic()
        bound = DEFAULT_LEASE_MS / 1000 + LOSS_GRACE_S + sc.time_limit_s + EXIT_S
        codes = {i: a.finish(bound + 1.0) for i, a in agents.items()}   # +1: the assert below says how long
        took = {i: a.proc_ended - gone for i, a in agents.items()}
    finally:
        for a in agents.values():
            if a.proc.poll() is None:
                a.finish(0)
        rec.close()
    logs = "\n".join(f"--- agent {i}\n{a.text[-2000:]}" for i, a in agents.items())
    assert codes == {1: exits.EXIT_FAILED, 2: exits.EXIT_FAILED}, logs
    print("recorder gone; agents exited after (s):", took, "bound", bound)
    assert all(took_s <= bound for took_s in took.values()), (took, bound)
    for i, a in agents.items():
        assert re.search(rf"agent {i}: the recorder of run {run_id} is gone .*stopping at step -?\d+", a.text), a.text


@pytest.mark.zenoh
def test_agents_end_with_a_sigkilled_launcher(tmp_path):
    """The launcher is SIGKILLed once it has started its agents: they end too (the kernel sends
    each SIGTERM as its parent dies, agents.supervise.die_with_parent). Bound, from the code: the
    signal at once (or the watchdog within ORPHAN_POLL_S), a solve under way ends within the
    controller's time limit, then the process exits (EXIT_S)."""
    from agents.supervise import ORPHAN_POLL_S

    sc = scenario.load("case_study")
    run = Launched("--steps", "500", out=tmp_path / "runs")
    pids: set[int] = set()
    try:
        for _ in sc.agents:
            pids.add(int(run.wait_for(r"agent \d+: pid (\d+), log ")[1]))
        run.proc.kill()
        run.finish(RUN_TIMEOUT_S)
        left = await_exit(pids, ORPHAN_POLL_S + sc.time_limit_s + EXIT_S)
    finally:
        for pid in pids:   # never leave one behind, whatever happened
            if running(pid):
                os.kill(pid, signal.SIGKILL)
    assert len(pids) == sc.n and not left, {pid: processes().get(pid) for pid in left}


# A parent that starts a child whose clean-up never ends (SIGTERM ignored, the main thread asleep
# for good), prints the child's pid once the child is armed, and waits to be killed.
_HUNG_CHILD = ("import signal, time\n"
               "from agents.supervise import die_with_parent\n"
               "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
               "die_with_parent()\n"
               "print('armed', flush=True)\n"
               "while True:\n"
               "    time.sleep(60)\n")
_PARENT_OF_HUNG = ("import os, subprocess, sys, time\n"
                   "from agents.supervise import PARENT_ENV\n"
                   "child = subprocess.Popen([sys.executable, '-c', sys.argv[1]], stdout=subprocess.PIPE, text=True,\n"
                   "                         env={**os.environ, PARENT_ENV: str(os.getpid())})\n"
                   "assert child.stdout.readline() == 'armed\\n'\n"
                   "print(child.pid, flush=True)\n"
                   "time.sleep(300)\n")


@pytest.mark.zenoh
def test_an_orphan_whose_clean_up_hangs_is_ended_by_the_deadline():
    """A child of a SIGKILLed parent whose clean-up never ends (it ignores the parent-death
    SIGTERM) is ended by the kernel's alarm (agents.supervise.end_within): not before
    CLEANUP_DEADLINE_S after its parent died (the alarm is armed once the watchdog sees it), and at
    most one watchdog poll later, plus the scheduler's latency on a loaded machine (EXIT_S)."""
    from agents.supervise import CLEANUP_DEADLINE_S, ORPHAN_POLL_S

    parent = subprocess.Popen([sys.executable, "-c", _PARENT_OF_HUNG, _HUNG_CHILD], cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stdin=subprocess.DEVNULL)
    child = None
    try:
        child = int(parent.stdout.readline())
        killed = time.monotonic()   # before the kill: the alarm is armed after the parent died
        parent.kill()
        parent.wait(RUN_TIMEOUT_S)
        left = await_exit({child}, ORPHAN_POLL_S + CLEANUP_DEADLINE_S + EXIT_S)
        took = time.monotonic() - killed
    finally:
        parent.kill()
        if child is not None and running(child):
            os.kill(child, signal.SIGKILL)
    print(f"orphan ended {took:.2f} s after its parent was killed (deadline {CLEANUP_DEADLINE_S:g} s)")
    assert not left, "the orphan outlived its clean-up deadline"
    assert took >= CLEANUP_DEADLINE_S, took


# ------------------------------------------------------------------ the suite leaves nothing behind

_LEAVING = '''
import subprocess, sys
from pathlib import Path

import pytest

ORPHAN = ("import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(300)'], "
          "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); print(p.pid)")


@pytest.mark.zenoh
def test_leaves_an_orphan():
    # the grandchild outlives its parent: only the session's mark finds it
    pid = subprocess.run([sys.executable, "-c", ORPHAN], capture_output=True, text=True, check=True).stdout
    Path({pidfile!r}).write_text(pid.strip())


@pytest.mark.zenoh
def test_ends_its_process():
    assert subprocess.run([sys.executable, "-c", "pass"]).returncode == 0
'''


@pytest.mark.zenoh
def test_a_session_that_leaves_a_process_behind_fails(tmp_path):
    """A pytest run (two xdist workers) with this suite's conftest, where one test leaves an
    orphaned process: the session errors, naming that process and no other, and kills it."""
    pidfile = tmp_path / "orphan.pid"
    (tmp_path / "test_leaving.py").write_text(_LEAVING.format(pidfile=str(pidfile)), encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                           str(ROOT / "pyproject.toml"), "--rootdir", str(ROOT), "-p", "tests.conftest",
                           "-n", "2", str(tmp_path / "test_leaving.py")],
                          cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, stdin=subprocess.DEVNULL,
                          env={**os.environ, "DPMTL_LEFTOVER_WAIT_S": "0.5"})   # the orphan will not end
    out = proc.stdout + proc.stderr
    orphan = int(pidfile.read_text())
    assert proc.returncode != 0, out
    named = re.findall(r"the tests left (\d+) process\(es\) running: pid (\d+): ", out)
    assert set(named) == {("1", str(orphan))}, out
    assert "2 passed" in out and not running(orphan), out


_BLAS_THREADS = ("import os, sys\n"
                 "if sys.argv[1] == 'runtime':\n"
                 "    import agents\n"
                 "import numpy as np\n"
                 "a = np.random.default_rng(0).random((600, 600))\n"
                 "a @ a\n"
                 "print(len(os.listdir('/proc/self/task')))\n")


@pytest.mark.zenoh
def test_a_process_of_the_runtime_runs_one_blas_thread_unless_told_otherwise():
    """Importing the runtime (what every entry point does first: the launcher, an agent, a pool
    worker, the bench) sets one BLAS thread before numpy loads BLAS, so a process that multiplies
    large matrices has no other thread; a value the user set is kept; and without the runtime,
    numpy's BLAS starts a thread per core (the control, on a machine with more than one)."""
    def threads(mode: str, **env: str) -> int:
        clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        proc = subprocess.run([sys.executable, "-c", _BLAS_THREADS, mode], cwd=ROOT, env={**clean, **env},
                              capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
        assert proc.returncode == 0, proc.stderr
        return int(proc.stdout.strip())

    assert threads("runtime") == 1
    assert threads("runtime", OPENBLAS_NUM_THREADS="2") == 2
    if (os.cpu_count() or 1) > 1:
        assert threads("numpy alone") > 1
