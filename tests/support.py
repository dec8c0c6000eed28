"""Shared pieces of the tests that run the launcher: where the checkout is, how long a run may
take, the launcher as a subprocess (:class:`Launched`) and a run's records in comparable form."""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from agents.runlog import read_run

#: The checkout (``launch.py`` lives here).
ROOT = Path(__file__).resolve().parent.parent
#: Upper bound on one whole launcher run (start-up of four agent processes included).
RUN_TIMEOUT_S = 600.0
#: How long the launcher's output threads get to end after it exited.
WAIT_S = 5.0
#: Steps of the short launcher runs (a smoke run: fewer than the horizon, which the launcher
#: allows), and of the in-process reference run they are compared with (``inproc_records``).
SMOKE_STEPS = 4


class Launched:
    """``launch.py`` run as a subprocess, its stderr read line by line on a thread."""

    def __init__(self, *args: str, out: Path, env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen([sys.executable, "launch.py", *args, "--out", str(out)], cwd=ROOT,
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

    def wait_for(self, pattern: str, timeout: float = RUN_TIMEOUT_S) -> re.Match:
        """The first stderr line from now on matching ``pattern``."""
        deadline = time.monotonic() + timeout
        while True:
            line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.0))
            assert line is not None, "the launcher ended early:\n" + "".join(self.stderr)
            if m := re.search(pattern, line):
                return m

    def started(self) -> tuple[str, str, Path]:
        """(router endpoint, run id, run directory) once the recorder is recording."""
        endpoint = self.wait_for(r"router: listening on (\S+)")[1]
        m = self.wait_for(r"run (\S+): recording into (.+?)/?$")
        return endpoint, m[1], Path(m[2])

    def finish(self, timeout: float = RUN_TIMEOUT_S) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            for th in self._threads:
                th.join(WAIT_S)
            for pipe in (self.proc.stdout, self.proc.stderr):
                if not any(th.is_alive() for th in self._threads):
                    pipe.close()

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    @property
    def text(self) -> str:
        return "".join(self.stderr)


def comparable(run_dir: Path) -> list[str]:
    """The records of the run in ``run_dir``, by (t, agent), as JSON text (NaN compares equal)."""
    records = sorted(read_run(run_dir).records, key=lambda r: (r.t, r.agent))
    return [json.dumps(r.comparable(), sort_keys=True) for r in records]


# ------------------------------------------------------------------ processes, from /proc

def processes() -> dict[int, tuple[int, str, str]]:
    """Every process of this host (Linux ``/proc``): pid -> (parent pid, state, command line)."""
    out: dict[int, tuple[int, str, str]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text(encoding="ascii", errors="replace")
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:   # gone meanwhile
            continue
        fields = stat.rsplit(")", 1)[1].split()
        out[int(entry.name)] = (int(fields[1]), fields[0], cmdline)
    return out


def descendants(root: int, table: dict[int, tuple[int, str, str]] | None = None) -> set[int]:
    """The pids of the living (not zombie) descendants of process ``root``."""
    table = processes() if table is None else table
    children: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    found, todo = set(), [root]
    while todo:
        for pid in children.get(todo.pop(), []):
            if pid not in found:
                found.add(pid)
                todo.append(pid)
    return {pid for pid in found if table[pid][1] not in "ZX"}


def running(pid: int) -> bool:
    """Whether process ``pid`` exists and has not ended (a zombie has)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace").rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in "ZX"


def await_exit(pids: set[int], timeout: float) -> set[int]:
    """Wait until every process in ``pids`` has ended, at most ``timeout`` s; those still running.
    The end of each is awaited as an event (a pidfd becomes readable when its process ends)."""
    import select

    deadline = time.monotonic() + timeout
    fds: dict[int, int] = {}
    try:
        for pid in pids:
            try:
                fds[os.pidfd_open(pid)] = pid
            except ProcessLookupError:
                pass
        poller = select.poll()
        for fd in fds:
            poller.register(fd, select.POLLIN)
        waiting = set(fds)
        while waiting and (left := deadline - time.monotonic()) > 0:
            for fd, _ in poller.poll(left * 1000):
                poller.unregister(fd)
                waiting.discard(fd)
    finally:
        for fd in fds:
            os.close(fd)
    return {pid for pid in pids if running(pid)}
