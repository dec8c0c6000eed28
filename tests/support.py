"""Shared pieces of the tests that run the launcher: where the checkout is, how long a run may
take, the launcher as a subprocess (:class:`Launched`) and a run's records in comparable form."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import subprocess
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from agents.runlog import read_run
from benchmarks.faults import Launched  # noqa: F401  (the launcher as a child process; the fault bench's too)

if TYPE_CHECKING:   # pragma: no cover
    import zenoh

#: The checkout (``launch.py`` lives here).
ROOT = Path(__file__).resolve().parent.parent
#: Upper bound on one whole launcher run (start-up of four agent processes included).
RUN_TIMEOUT_S = 600.0
#: How long the launcher's output threads get to end after it exited.
WAIT_S = 5.0
#: Steps of the short launcher runs (a smoke run: fewer than the horizon, which the launcher
#: allows), and of the in-process reference run they are compared with (``inproc_records``).
SMOKE_STEPS = 4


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


def wait_until_matched(entity: "zenoh.Publisher | zenoh.Querier", timeout: float) -> None:
    """Block until a subscriber (publisher) or queryable (querier) matches ``entity``, at most
    ``timeout`` s: a put or query before that may reach nobody (a declaration travels apart from
    the other traffic)."""
    matched = threading.Event()
    listener = entity.declare_matching_listener(lambda s: matched.set() if s.matching else None)
    try:
        # matching_status is a MatchingStatus, not a bool as the 1.10 stubs say.
        assert entity.matching_status.matching or matched.wait(timeout), "nothing matched"
    finally:
        listener.undeclare()
