"""``python launch.py bench --faults``: the fault matrix. Each row is one fault injected into a short
real run (``python launch.py`` as a user runs it, over Zenoh, one process per agent), and what
must hold after it.

The invariant: nothing is lost beyond the faulted agent's own steps (its records after the fault).
For the faults of the run's infrastructure (the router, the recorder, the disk) every agent's
records up to the fault are readable and the run exits with its documented non-zero status
(:mod:`agents.exits`). A log cut mid-write is read up to its last whole record; a corrupted one
is reported in one line that names the file and the byte, never a traceback. A killed launcher
ends the agents it started (the kernel's SIGTERM: exit 143); agents started apart from it, as on
other hosts (``--spawn none``), notice that its recorder is gone and stop by themselves (exit 1).

Every run is the generated three-agent ring (:func:`dpmtl_core.swarm.swarm`), lock-step (8 steps)
or free-running on the wall clock (16 steps of 0.25 s; the recorder row runs longer, so that its
agents cannot reach their last step within the bound); the fault comes once step
:data:`FAULT_AFTER` is recorded. The rows run :data:`WORKERS` at a time, so that the waits of one
(a lease, a barrier time-out) overlap the start-up of another. The Zenoh lease is the one the
configs declare (:data:`agents.zenoh_io.DEFAULT_LEASE_MS`).

Per row (the JSON's ``rows``): ``fault``, ``clock``, ``agent`` (the faulted agent, or None),
``after_step`` (the last step every agent had recorded when the fault came), ``status`` (the
run's exit status: the launcher's; ``report``'s for the log rows; for a killed launcher, the
statuses of the agents, in ``agent_status``: those it started, or, for the recorder rows, those
started apart from it as on other hosts), ``lost``
(agent -> the steps missing from the records), ``log`` (``whole``, ``cut`` or the reader's
error), ``records``, ``traceback`` (a Python traceback on the launcher's stderr), ``expected``
(the invariant in words), ``held``, ``xfail`` (a row that states behaviour not built yet: why),
``seconds``, and for a killed launcher ``ended_s`` (when the last of its agents had exited, s after
the kill) and ``bound_s`` (the bound on it that follows from the code).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import queue
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from agents import zenoh_io
from agents.exits import EXIT_FAILED, EXIT_INCOMPLETE, EXIT_OK, EXIT_TERMINATED
from agents.report import missing_records
from agents.runlog import LOG_FILE, SUMMARY_FILE, RunLogError, read_run
from agents.supervise import PARENT_ENV
from agents.transport import LOSS_GRACE_S

SCHEMA = "dpmtl-bench-faults/1"
#: The checkout (``launch.py`` lives here).
SOURCE_ROOT = Path(__file__).resolve().parent.parent
#: The Zenoh lease of every session (s), as ``broker_config/router.json5`` declares it.
LEASE_S = zenoh_io.DEFAULT_LEASE_MS / 1000.0
#: Agents of the runs (a ring: every agent has two neighbours, so a faulted one leaves a pair).
AGENTS = 3
#: The faulted agent.
VICTIM = 2
LOCK_STEPS, WALL_STEPS, PERIOD_S = 8, 16, 0.25
#: The fault comes once this step is recorded for every agent.
FAULT_AFTER = 2
#: The agents' ``--barrier-timeout`` where the row waits for it (a recorder or router gone).
BARRIER_S = 3.0
#: ``--start-in`` of a free-running run with an agent started by the bench (``--spawn``).
START_IN_S = 6.0
#: What a process gets, past the deadline it acts on, to close its session and exit on a loaded machine.
EXIT_SLACK_S = 2.0
#: The wall-clock jump: from step JUMP_STEP on, the faulted agent's clock reads JUMP_S later.
JUMP_STEP, JUMP_S = 6, 1.0
#: The slow agent is stopped for this long: a quarter of the lease, well under it.
SLOW_S = LEASE_S / 4
#: The disk of the disk-full row: room for the header and a few steps, not for the whole log.
DISK_BYTES = 32 * 1024
DISK_STEPS = 40
#: The flood's rate (messages per second): a third of the hostile-input test's, as the rows share two cores.
FLOOD_RATE = 1000.0
#: Rows run at the same time.
WORKERS = 3
#: Upper bound on one row (start-up on a loaded machine included), and on one launcher run.
ROW_TIMEOUT_S = 600.0
#: What a user must never read.
TRACEBACK = re.compile(r"Traceback \(most recent call last\)|\.rs:\d+")


class Launched:
    """``python launch.py ARGS --out OUT`` as a child process, its stderr read line by line on a
    thread (the bench's rows and the tests that run the launcher)."""

    def __init__(self, *args: str, out: Path, env: dict[str, str] | None = None, netns: str | None = None) -> None:
        inside = ["ip", "netns", "exec", netns] if netns else []   # in a network namespace (a host)
        self.proc = subprocess.Popen([*inside, sys.executable, "launch.py", *args, "--out", str(out)], cwd=SOURCE_ROOT,
                                     text=True, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, env=env)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.stderr: list[str] = []
        self.stdout = ""
        self._threads = [threading.Thread(target=self._pump, daemon=True),
                         threading.Thread(target=self._read_stdout, daemon=True)]
        for th in self._threads:
            th.start()

    def _pump(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def _read_stdout(self) -> None:
        self.stdout = self.proc.stdout.read()

    def wait_for(self, pattern: str, timeout: float = ROW_TIMEOUT_S) -> re.Match:
        """The first stderr line from now on matching ``pattern`` (queue.Empty after ``timeout``)."""
        deadline = time.monotonic() + timeout
        while True:
            line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            if line is None:
                raise RuntimeError("the launcher ended early:\n" + "".join(self.stderr))
            if m := re.search(pattern, line):
                return m

    def started(self) -> tuple[str, str, Path]:
        """(router endpoint, run id, run directory) once the recorder is recording."""
        endpoint = self.wait_for(r"router: listening on (\S+)")[1]
        m = self.wait_for(r"run (\S+): recording into (.+?)/?$")
        return endpoint, m[1], Path(m[2])

    def recording(self) -> tuple[str, Path]:
        """(run id, run directory) once the recorder is recording (with or without a router of its own)."""
        m = self.wait_for(r"run (\S+): recording into (.+?)/?$")
        return m[1], Path(m[2])

    def agent_pids(self, n: int) -> dict[int, int]:
        """The pids of the ``n`` agents the launcher starts, as it prints them."""
        pids: dict[int, int] = {}
        while len(pids) < n:
            m = self.wait_for(r"agent (\d+): pid (\d+)")
            pids[int(m[1])] = int(m[2])
        return pids

    def wait_steps(self, done: int, steps: int) -> int:
        """Wait until the progress shows at least ``done`` of ``steps`` steps recorded."""
        while True:
            k = int(self.wait_for(rf"\b(\d+)/{steps} steps")[1])
            if k >= done:
                return k

    def finish(self, timeout: float = ROW_TIMEOUT_S) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            for th in self._threads:
                th.join(5.0)
            for pipe in (self.proc.stdout, self.proc.stderr):
                if not any(th.is_alive() for th in self._threads):
                    pipe.close()

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    @property
    def text(self) -> str:
        return "".join(self.stderr)


@dataclass
class Row:
    """One fault and what was found after it (the module docstring says what each field is)."""

    fault: str
    clock: str
    agent: int | None
    expected: str
    after_step: int | None = None
    status: int | None = None
    agent_status: dict[int, int] = field(default_factory=dict)
    lost: dict[int, list[int]] = field(default_factory=dict)
    log: str = "none"
    records: int = 0
    traceback: bool = False
    held: bool = False
    xfail: str | None = None
    seconds: float = 0.0
    note: str = ""
    ended_s: float | None = None
    bound_s: float | None = None


def _signal(pid: int, signum: int) -> None:
    try:
        os.kill(pid, signum)
    except ProcessLookupError:
        pass


def _adopt_orphans() -> bool:
    """Make this process the reaper of its orphaned descendants (Linux ``PR_SET_CHILD_SUBREAPER``),
    so that the exit statuses of the agents a killed launcher leaves can be read; False elsewhere."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _reap(pids: Sequence[int], timeout: float) -> dict[int, int]:
    """Exit statuses (``-signal`` if killed) of adopted processes ``pids`` that end within ``timeout``."""
    out: dict[int, int] = {}
    deadline = time.monotonic() + timeout
    left = list(pids)
    while left and time.monotonic() < deadline:
        for pid in list(left):
            try:
                done, status = os.waitpid(pid, os.WNOHANG)
            except ChildProcessError:      # not ours (no subreaper): nothing to read
                left.remove(pid)
                continue
            if done:
                out[pid] = os.waitstatus_to_exitcode(status)
                left.remove(pid)
        time.sleep(0.05)  # polling adopted processes: nothing to wait on for several at once
    return out


def _wait_all(procs: dict[int, subprocess.Popen[bytes]], timeout: float) -> dict[int, int]:
    """Agent -> exit status of the processes ``procs`` that end within ``timeout``."""
    deadline = time.monotonic() + timeout
    out: dict[int, int] = {}
    for i, proc in procs.items():
        with contextlib.suppress(subprocess.TimeoutExpired):
            out[i] = proc.wait(max(deadline - time.monotonic(), 0.0))
    return out


def _read(row: Row, run_dir: Path, steps: int) -> None:
    """Fill ``row.log``, ``records`` and ``lost`` from the run log in ``run_dir``."""
    try:
        log = read_run(run_dir)
    except (RunLogError, OSError) as e:
        row.log = f"error: {e}"
        return
    row.log = "cut" if log.truncated else "whole"
    row.records = len(log.records)
    row.lost = missing_records(steps, range(1, AGENTS + 1), log.records)


def _up_to(row: Row, step: int | None) -> bool:
    """Every agent's records of steps 0..``step`` are in the log."""
    return step is not None and all(t > step for steps in row.lost.values() for t in steps)


def only_own_steps_lost(row: Row) -> bool:
    """The agent rows' invariant: readable, and only the faulted agent's steps after the fault missing."""
    return (row.log in ("whole", "cut") and set(row.lost) <= {row.agent} and _up_to(row, row.after_step))


class Matrix:
    """The rows, each a method returning its :class:`Row`, in a working directory."""

    def __init__(self, workdir: Path) -> None:
        from dpmtl_core import scenario
        from dpmtl_core.swarm import swarm

        self.workdir = workdir
        self.scenario = workdir / "ring3.json"
        self.scenario.write_text(json.dumps(swarm(AGENTS, "ring", steps=WALL_STEPS).resolved()), encoding="utf-8")
        self.adopting = _adopt_orphans()
        #: A solve's time limit (s, ``controller.time_limit_s``): how long a signal or a deadline may wait for it.
        self.time_limit_s = float(scenario.load(str(self.scenario)).time_limit_s)

    def _args(self, clock: str, steps: int | None = None) -> list[str]:
        args = ["--scenario", str(self.scenario)]
        if clock == "wall":
            return args + ["--clock", "wall", "--period", repr(PERIOD_S), "--steps", str(steps or WALL_STEPS)]
        return args + ["--steps", str(steps or LOCK_STEPS)]

    def _out(self, name: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=f"{name}-", dir=self.workdir))

    def _finish(self, row: Row, run: Launched, run_dir: Path | None, steps: int, extra: Sequence[int] = ()) -> Row:
        row.status = run.finish()
        for pid in extra:                 # a stopped agent the launcher could not end: end it
            _signal(pid, signal.SIGKILL)
        row.traceback = bool(TRACEBACK.search(run.text))
        if run_dir is not None:
            _read(row, run_dir, steps)
        return row

    # -- an agent -------------------------------------------------------------------------------

    def agent_signal(self, clock: str, signum: int) -> Row:
        """SIGKILL or SIGSTOP agent VICTIM once step FAULT_AFTER is recorded."""
        name = "SIGKILL" if signum == signal.SIGKILL else "SIGSTOP"
        steps = WALL_STEPS if clock == "wall" else LOCK_STEPS
        # the launcher reports an agent that died (1); a stopped one is dropped by its neighbours after
        # the lease, the others run to the end, and the run ends with records missing (3)
        want = EXIT_FAILED if signum == signal.SIGKILL else EXIT_INCOMPLETE
        row = Row(f"agent {VICTIM} {name}", clock, VICTIM,
                  f"only agent {VICTIM}'s steps after the fault lost; exit {want}")
        run = Launched(*self._args(clock), out=self._out(name))
        pids: dict[int, int] = {}
        try:
            _, run_dir = run.recording()
            pids = run.agent_pids(AGENTS)
            row.after_step = run.wait_steps(FAULT_AFTER + 1, steps) - 1
            _signal(pids[VICTIM], signum)
            self._finish(row, run, run_dir, steps, [pids[VICTIM]] if signum == signal.SIGSTOP else [])
        finally:
            run.finish(0)
            for pid in pids.values():
                _signal(pid, signal.SIGKILL)
        row.held = only_own_steps_lost(row) and row.status == want
        return row

    def slow_agent(self) -> Row:
        """Agent VICTIM of a free-running run stopped for SLOW_S (under the lease), then continued:
        it misses its deadlines meanwhile and catches up; nothing is lost."""
        row = Row(f"slow agent {VICTIM} (stopped {SLOW_S:g} s)", "wall", VICTIM,
                  f"nothing lost (its missed ticks are recorded as deadline misses); exit {EXIT_OK}")
        run = Launched(*self._args("wall"), out=self._out("slow"))
        pids: dict[int, int] = {}
        try:
            _, run_dir = run.recording()
            pids = run.agent_pids(AGENTS)
            row.after_step = run.wait_steps(FAULT_AFTER + 1, WALL_STEPS) - 1
            _signal(pids[VICTIM], signal.SIGSTOP)
            time.sleep(SLOW_S)  # the fault is a stop of this length
            _signal(pids[VICTIM], signal.SIGCONT)
            self._finish(row, run, run_dir, WALL_STEPS)
        finally:
            run.finish(0)
            for pid in pids.values():
                _signal(pid, signal.SIGKILL)
        misses = _summary(run_dir).get("async", {}).get("deadline_misses", {})
        row.note = f"deadline misses {misses}"
        row.held = only_own_steps_lost(row) and row.status == EXIT_OK
        return row

    def clock_jump(self) -> Row:
        """Agent VICTIM's wall clock jumps JUMP_S ahead when step JUMP_STEP is due (``python -m
        agents --test-clock-jump``; the others' clocks do not): it skips the steps in between,
        recorded as not run, and runs the rest early."""
        row = Row(f"wall-clock jump +{JUMP_S:g} s (agent {VICTIM})", "wall", VICTIM,
                  f"nothing lost beyond agent {VICTIM}'s own steps; exit {EXIT_OK}")
        here = ",".join(str(i) for i in range(1, AGENTS + 1) if i != VICTIM)
        run = Launched(*self._args("wall"), "--spawn", here, "--start-in", repr(START_IN_S), "--remote-timeout", "60",
                       out=self._out("jump"))
        agent = None
        try:
            _, run_dir = run.recording()
            cmd = run.wait_for(rf"\s\s+agent {VICTIM}: (python .+)$")[1].split()
            cmd[0] = sys.executable
            cmd += ["--test-clock-jump", f"{JUMP_STEP}:{JUMP_S!r}",
                    "--plant", str(run_dir / f"plant-{VICTIM}.json")]
            with open(run_dir / f"agent-{VICTIM}.log", "w") as out:
                agent = subprocess.Popen(cmd, cwd=SOURCE_ROOT, stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT)
            row.after_step = JUMP_STEP - 1
            self._finish(row, run, run_dir, WALL_STEPS)
            row.agent_status = {VICTIM: agent.wait(ROW_TIMEOUT_S)}
        finally:
            run.finish(0)
            if agent is not None and agent.poll() is None:
                agent.kill()
                agent.wait()
        misses = _summary(run_dir).get("async", {}).get("deadline_misses", {})
        row.note = f"deadline misses {misses}"
        row.held = only_own_steps_lost(row) and row.status == EXIT_OK
        return row

    def flood(self) -> Row:
        """A flood of malformed messages (:class:`benchmarks.flood.Flooder`) for the whole run."""
        from benchmarks.flood import Flooder
        from dpmtl_core import scenario

        row = Row("malformed-message flood", "lockstep", None, f"nothing lost; exit {EXIT_OK}")
        run = Launched(*self._args("lockstep"), out=self._out("flood"))
        flooder = None
        try:
            endpoint, run_id, run_dir = run.started()
            flooder = Flooder(endpoint, run_id, scenario.load(str(self.scenario), steps=LOCK_STEPS), FLOOD_RATE)
            row.after_step = -1
            self._finish(row, run, run_dir, LOCK_STEPS)
        finally:
            if flooder is not None:
                flooder.close()
            run.finish(0)
        rejected = _summary(run_dir).get("messages", {}).get("rejected", 0)
        row.note = f"{sum(flooder.sent.values())} flood messages, {rejected} rejected by the agents"
        row.held = row.log == "whole" and not row.lost and row.status == EXIT_OK and rejected > 0
        self.clean_run = run_dir if row.held else getattr(self, "clean_run", None)
        return row

    # -- the infrastructure ------------------------------------------------------------------------

    def router_kill(self) -> Row:
        """The router the run ``--connect``s to, a process of its own, is SIGKILLed: every agent
        loses its neighbours and the recorder, goes on alone, unrecorded, and exits 1."""
        row = Row("router SIGKILL (--connect)", "lockstep", None,
                  f"records up to the fault readable; every process ends; exit {EXIT_FAILED}")
        with _router() as router:
            run = Launched(*self._args("lockstep"), "--connect", router.endpoint, "--barrier-timeout",
                           repr(BARRIER_S), out=self._out("router"))
            try:
                _, run_dir = run.recording()
                row.after_step = run.wait_steps(FAULT_AFTER + 1, LOCK_STEPS) - 1
                router.kill()
                self._finish(row, run, run_dir, LOCK_STEPS)
            finally:
                run.finish(0)
        row.held = row.log in ("whole", "cut") and _up_to(row, row.after_step) and row.status == EXIT_FAILED \
            and not row.traceback
        return row

    def recorder_kill(self, clock: str) -> Row:
        """The launcher, the recorder's process, is SIGKILLed while the router (its own process,
        ``--connect``) stays up. The agents run as on other hosts (``--spawn none``, started by the
        bench, not the launcher's children): they must notice the recorder's token gone and stop by
        themselves, exit 1 -- a lock-step agent one barrier time-out after it (or at its last step),
        a free-running one :data:`~agents.transport.LOSS_GRACE_S` after it."""
        # the token goes at once when the process dies (at most a lease, were it hung); the agent then
        # waits out its grace, and checks it between solves (at most one solve's time limit)
        grace = BARRIER_S if clock == "lockstep" else LOSS_GRACE_S
        bound = LEASE_S + grace + self.time_limit_s + EXIT_SLACK_S
        # free-running: enough steps after the fault that an agent that did not stop cannot end within the bound
        steps = FAULT_AFTER + 2 + math.ceil(bound / PERIOD_S) if clock == "wall" else LOCK_STEPS
        row = Row("recorder SIGKILL", clock, None,
                  f"records up to the fault readable; every agent exits {EXIT_FAILED} within {bound:g} s", bound_s=bound)
        agents: dict[int, subprocess.Popen[bytes]] = {}
        ended = 0.0
        with _router() as router:
            # step 0 is due the launcher's default --start-in after the commands are printed (its
            # DEFAULT_REMOTE_START_IN_S): the bench starts all three agents at once, next to other rows
            run = Launched(*self._args(clock, steps), "--connect", router.endpoint, "--barrier-timeout", repr(BARRIER_S),
                           "--spawn", "none", "--remote-timeout", repr(ROW_TIMEOUT_S), out=self._out("recorder"))
            try:
                _, run_dir = run.recording()
                env = {k: v for k, v in os.environ.items() if k != PARENT_ENV}   # not the launcher's children
                for _ in range(AGENTS):
                    m = run.wait_for(r"\s\s+agent (\d+): (python .+)$")
                    i, cmd = int(m[1]), shlex.split(m[2])
                    cmd[0] = sys.executable
                    if clock == "wall":
                        cmd += ["--plant", str(run_dir / f"plant-{i}.json")]
                    with open(run_dir / f"agent-{i}.log", "w") as out:
                        agents[i] = subprocess.Popen(cmd, cwd=SOURCE_ROOT, env=env, stdin=subprocess.DEVNULL,
                                                     stdout=out, stderr=subprocess.STDOUT)
                row.after_step = run.wait_steps(FAULT_AFTER + 1, steps) - 1
                run.signal(signal.SIGKILL)
                killed = time.monotonic()
                self._finish(row, run, run_dir, steps)
                row.agent_status = _wait_all(agents, 2 * bound)
                ended = row.ended_s = time.monotonic() - killed
            finally:
                run.finish(0)
                for proc in agents.values():
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
        row.note = f"agents ended {ended:.1f} s after the kill" if len(row.agent_status) == len(agents) \
            else f"agents {sorted(set(agents) - set(row.agent_status))} still running {ended:.0f} s after the kill"
        if clock == "wall":   # an agent up after step 0 was due catches up at once, and may end before the fault
            spare = [float(m[1]) for i in agents if (m := re.search(r"step 0 at \S+ \(in (-?[\d.]+) s\)",
                                                                    (run_dir / f"agent-{i}.log").read_text()))]
            row.note += f"; the last agent was up {min(spare, default=float('nan')):.1f} s before step 0 was due"
        row.held = row.log == "cut" and _up_to(row, row.after_step) and row.status == -signal.SIGKILL \
            and row.agent_status == {i: EXIT_FAILED for i in range(1, AGENTS + 1)} and ended <= bound
        return row

    def launcher_kill(self) -> Row:
        """The launcher is SIGKILLed (the router and the recorder are in it): the agents it started
        end with it, at once (the kernel's SIGTERM, :func:`agents.supervise.die_with_parent`), exit
        143 -- at most one solve's time limit later, as Python runs the handler between solves."""
        bound = self.time_limit_s + EXIT_SLACK_S
        row = Row("launcher SIGKILL", "lockstep", None,
                  f"records up to the fault readable; every agent exits {EXIT_TERMINATED} within {bound:g} s",
                  bound_s=bound)
        pids: dict[int, int] = {}
        ended = 0.0
        run = Launched(*self._args("lockstep"), out=self._out("launcher"))
        try:
            _, run_dir = run.recording()
            pids = run.agent_pids(AGENTS)
            row.after_step = run.wait_steps(FAULT_AFTER + 1, LOCK_STEPS) - 1
            run.signal(signal.SIGKILL)
            killed = time.monotonic()
            self._finish(row, run, run_dir, LOCK_STEPS)
            codes = _reap(list(pids.values()), 2 * bound)
            ended = row.ended_s = time.monotonic() - killed
            row.agent_status = {i: codes[p] for i, p in pids.items() if p in codes}
        finally:
            run.finish(0)
            for pid in pids.values():
                _signal(pid, signal.SIGKILL)
            _reap(list(pids.values()), 5.0)
        if not self.adopting:
            row.note = "the agents' statuses cannot be read here (no PR_SET_CHILD_SUBREAPER)"
        else:
            row.note = f"agents ended {ended:.1f} s after the kill" if len(row.agent_status) == AGENTS \
                else f"agents {sorted(set(pids) - set(row.agent_status))} still running {ended:.0f} s after the kill"
        row.held = row.log == "cut" and _up_to(row, row.after_step) and row.status == -signal.SIGKILL \
            and row.agent_status == {i: EXIT_TERMINATED for i in pids} and ended <= bound
        return row

    def disk_full(self) -> Row:
        """The run directory is on a tmpfs of DISK_BYTES, which fills while recording."""
        row = Row(f"disk full ({DISK_BYTES // 1024} KiB tmpfs)", "lockstep", None,
                  f"records up to the fault readable; one line, no traceback; exit {EXIT_FAILED}")
        mnt = self._out("disk")
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs", str(mnt)],
                                 capture_output=True, text=True)
        if mounted.returncode != 0:
            row.xfail = f"skipped: cannot mount a tmpfs here ({mounted.stderr.strip() or 'mount failed'})"
            row.log = "skipped"
            return row
        try:
            run = Launched(*self._args("lockstep", DISK_STEPS), out=mnt)
            try:
                _, run_dir = run.recording()
                self._finish(row, run, run_dir, DISK_STEPS)
            finally:
                run.finish(0)
            # the fault is wherever the disk filled: the last step every agent recorded
            row.after_step = min((t for steps in row.lost.values() for t in steps), default=DISK_STEPS) - 1
            errors = [line.strip() for line in run.stderr if "error" in line.lower()]
            row.note = errors[-1] if errors else ""
        finally:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
        row.held = row.log in ("whole", "cut") and 0 <= row.after_step < DISK_STEPS - 1 \
            and row.status == EXIT_FAILED and not row.traceback
        return row

    # -- the run log, for report ----------------------------------------------------------------

    def log_cut(self, run_dir: Path) -> Row:
        """The log of a finished run cut in the middle of a record (a crash mid-write): ``report``
        reads it up to its last whole record, says it was cut, and exits 0."""
        row = Row("log cut mid-record", "-", None, "read up to its last whole record; report says so; exit 0")
        cut = self._copy(run_dir, "cut")
        data = (cut / LOG_FILE).read_bytes()
        ends = _frame_ends(data)
        row.after_step = None
        half = (ends[-3] + ends[-2]) // 2        # half-way through the last step record before the end
        (cut / LOG_FILE).write_bytes(data[:half])
        whole = read_run(run_dir)
        rep = _report(cut)
        row.status, row.traceback = rep.returncode, bool(TRACEBACK.search(rep.stderr))
        _read(row, cut, LOCK_STEPS)
        kept = len([e for e in ends if e <= half]) - 1   # frames after the header
        row.note = f"{row.records} of {len(whole.records)} records read; report: {_last_line(rep.stderr)}"
        row.held = row.log == "cut" and row.records + _events(cut) == kept and rep.returncode == EXIT_OK \
            and "cut" in rep.stderr and not row.traceback
        return row

    def log_corrupt(self, run_dir: Path) -> Row:
        """Bytes in the middle of a finished run's log overwritten: ``report`` says where, in one
        line, and exits 1 (the log is unreadable)."""
        row = Row("log corrupted mid-file", "-", None, f"one line naming the file and the byte; exit {EXIT_FAILED}")
        bad = self._copy(run_dir, "corrupt")
        data = bytearray((bad / LOG_FILE).read_bytes())
        ends = _frame_ends(bytes(data))
        at = ends[len(ends) // 2]                 # the first byte of a frame in the middle
        data[at:at + 4] = b"\xc1\xc1\xc1\xc1"     # never used in msgpack
        (bad / LOG_FILE).write_bytes(bytes(data))
        rep = _report(bad)
        row.status, row.traceback = rep.returncode, bool(TRACEBACK.search(rep.stderr))
        _read(row, bad, LOCK_STEPS)
        lines = [line for line in rep.stderr.splitlines() if line.strip()]
        row.note = _last_line(rep.stderr)
        row.held = rep.returncode == EXIT_FAILED and len(lines) == 1 and str(bad / LOG_FILE) in lines[0] \
            and f"byte {at}" in lines[0] and not row.traceback and row.log.startswith("error")
        return row

    def _copy(self, run_dir: Path, name: str) -> Path:
        dst = self._out(name) / run_dir.name
        shutil.copytree(run_dir, dst)
        (dst / SUMMARY_FILE).unlink(missing_ok=True)   # a crash leaves no summary
        return dst


class _Router:
    """A Zenoh router in a process of its own (so that it can be killed), on a free loopback port."""

    CODE = ("import sys\nfrom agents import zenoh_io\nsession, endpoint = zenoh_io.open_router()\n"
            "print(endpoint, flush=True)\nsys.stdin.read()\nsession.close()\n")

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", self.CODE], cwd=SOURCE_ROOT, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.endpoint = self.proc.stdout.readline().strip()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


@contextlib.contextmanager
def _router() -> Iterator[_Router]:
    router = _Router()
    try:
        yield router
    finally:
        router.kill()


def _frame_ends(data: bytes) -> list[int]:
    """The byte offsets where each frame of a run log ends."""
    import msgpack

    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    ends = []
    for _ in unpacker:
        ends.append(unpacker.tell())
    return ends


def _events(run_dir: Path) -> int:
    return len(read_run(run_dir).events)


def _report(run_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "launch.py", "report", str(run_dir)], cwd=SOURCE_ROOT,
                          capture_output=True, text=True, timeout=ROW_TIMEOUT_S, stdin=subprocess.DEVNULL)


def _summary(run_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((run_dir / SUMMARY_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _last_line(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return lines[-1] if lines else ""


def _timed(fn: Callable[[], Row]) -> Row:
    start = time.perf_counter()
    row = fn()
    row.seconds = time.perf_counter() - start
    return row


def run(workdir: Path) -> list[Row]:
    """Every row (the process rows :data:`WORKERS` at a time, then the log rows); in matrix order."""
    m = Matrix(workdir)
    longest = lambda: m.recorder_kill("wall")   # noqa: E731  (its agents' start-in: run first, to overlap the others)
    jobs: list[Callable[[], Row]] = [
        lambda: m.agent_signal("lockstep", signal.SIGKILL), lambda: m.agent_signal("lockstep", signal.SIGSTOP),
        lambda: m.agent_signal("wall", signal.SIGKILL), lambda: m.agent_signal("wall", signal.SIGSTOP),
        m.router_kill, lambda: m.recorder_kill("lockstep"), longest, m.launcher_kill,
        m.disk_full, m.flood, m.clock_jump, m.slow_agent,
    ]
    order = sorted(range(len(jobs)), key=lambda k: jobs[k] is not longest)
    with ThreadPoolExecutor(WORKERS) as pool:
        futures = {k: pool.submit(_timed, jobs[k]) for k in order}
        rows = [futures[k].result() for k in range(len(jobs))]
    clean = getattr(m, "clean_run", None)
    if clean is not None:
        rows += [_timed(lambda: m.log_cut(clean)), _timed(lambda: m.log_corrupt(clean))]
    return rows


def _lost_text(row: Row) -> str:
    if row.log.startswith("error") or row.log == "skipped":
        return "-"
    if not row.lost:
        return "nothing"
    return "; ".join(f"agent {a}: steps {s[0]}..{s[-1]}" if len(s) > 1 else f"agent {a}: step {s[0]}"
                     for a, s in sorted(row.lost.items()))


def table(rows: Sequence[Row]) -> list[str]:
    """The matrix as a Markdown table (what the bench prints)."""
    out = ["| fault | clock | lost (records missing) | log | exit status | invariant held |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        status = "-" if r.status is None else str(r.status)
        if r.agent_status:
            status += " (agents: " + ", ".join(f"{a}: {c}" for a, c in sorted(r.agent_status.items())) + ")"
        held = "yes" if r.held else ("expected to fail: " + r.xfail if r.xfail else "NO")
        log = r.log if not r.log.startswith("error") else "unreadable (reported)"
        out.append(f"| {r.fault} | {r.clock} | {_lost_text(r)} | {log} | {status} | {held} |")
    notes = [f"- {r.fault} ({r.clock}): {r.note}" for r in rows if r.note]
    return out + ([""] + notes if notes else [])


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m benchmarks --faults [--out FILE]``: the table on stdout, the rows as JSON; exit 1
    if an invariant that should hold did not."""
    parser = argparse.ArgumentParser(prog="dpmtl bench --faults", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, metavar="FILE",
                        help="where to write the JSON (default: runs/bench-faults-<UTC time>.json)")
    args = parser.parse_args(argv)
    out = args.out or Path("runs") / f"bench-faults-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%SZ')}.json"
    workdir = Path(tempfile.mkdtemp(prefix="dpmtl-faults-"))
    start = time.perf_counter()
    try:
        rows = run(workdir)
    except Exception as e:
        print(f"dpmtl bench --faults: failed: {type(e).__name__}: {e} (working files kept in {workdir})",
              file=sys.stderr)
        return 1
    wall = time.perf_counter() - start
    res = {"schema": SCHEMA, "command": f"python launch.py bench --faults --out {out}",
           "started": datetime.now(timezone.utc).isoformat(timespec="seconds"), "lease_s": LEASE_S,
           "wall_s": wall, "cpus": os.cpu_count() or 0, "rows": [asdict(r) for r in rows]}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n", encoding="utf-8")
    print("\n".join(table(rows)))
    print(f"\n{len(rows)} faults in {wall:.0f} s (lease {LEASE_S:g} s); written: {out}")
    shutil.rmtree(workdir, ignore_errors=True)
    failed = [r.fault for r in rows if not r.held and not r.xfail]
    if failed:
        print(f"dpmtl bench --faults: invariant broken: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
