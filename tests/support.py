"""Shared pieces of the tests that run the launcher: where the checkout is, how long a run may
take, the launcher as a subprocess (:class:`Launched`) and a run's records in comparable form."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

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

    def __init__(self, *args: str, out: Path, env: dict[str, str] | None = None, netns: str | None = None) -> None:
        inside = ["ip", "netns", "exec", netns] if netns else []   # in a network namespace (a host)
        self.proc = subprocess.Popen([*inside, sys.executable, "launch.py", *args, "--out", str(out)], cwd=ROOT,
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


def ip(*args: str) -> None:
    """``ip ARGS`` (iproute2), failing on an error."""
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextlib.contextmanager
def namespaces(hosts: Iterable[str]) -> Iterator[tuple[dict[str, str], str]]:
    """A network namespace per host, removed at the end: ({host: namespace}, the tag that makes
    this process's names unique, for its links). Skips the test, with the reason, where namespaces
    cannot be made (not root, no iproute2)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`)")
    tag = str(os.getpid())[-6:]
    names = {h: f"dpmtl{h}{tag}" for h in hosts}
    made = []
    try:
        try:
            for n in names.values():
                ip("netns", "add", n)
                made.append(n)
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot create network namespaces here: {exc.stderr.strip()}")
        yield names, tag
    finally:
        for n in made:
            subprocess.run(["ip", "netns", "del", n], capture_output=True)
