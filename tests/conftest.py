"""Shared fixtures and the test tiers.

Markers say what a test needs (``pyproject.toml`` lists them): ``core`` (no processes, no
network: ``pytest -m core`` is the quick loop), ``zenoh`` (a router and Zenoh sessions, or any
subprocess: agent processes, the launcher, another interpreter), ``slow``
(long-running), ``netns`` (root and network namespaces). A test marked ``core`` that starts a
process or opens a socket or a Zenoh session fails: the tier is checked, not only declared.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from hypothesis import settings

from agents import zenoh_io
from tests.support import ROOT, RUN_TIMEOUT_S, SMOKE_STEPS, await_exit, comparable, descendants, processes

try:
    # matplotlib lists the machine's fonts (fc-list, a process) the first time it is imported
    # without its font cache: here, once per session, not inside a core test's guard below
    import matplotlib.font_manager  # noqa: F401
except ImportError:                 # the plots' extra is not installed: no test draws
    pass

#: Every process a test starts inherits this variable, set to the pid of its pytest process (an
#: xdist worker has its own): how the check below finds what a session left, even an orphan.
SESSION_MARK = "DPMTL_TEST_SESSION"
#: How long the check waits for processes still ending when the session ends (a launcher's child
#: gets agents.supervise.GRACE_S after SIGTERM); the variable DPMTL_LEFTOVER_WAIT_S sets another
#: (the check's own test: tests/test_edges.py).
LEFTOVER_WAIT_S = float(os.environ.get("DPMTL_LEFTOVER_WAIT_S", "5.0"))
# The property tests draw the same examples on every run (the seed is a hash of the test): the
# suite's verdict is the code's, not the draw's. HYPOTHESIS_PROFILE=explore draws new examples
# every run (a search for counterexamples; pin what it finds as a plain test).
settings.register_profile("check", derandomize=True, database=None)
settings.register_profile("explore")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "check"))

#: Helpers of the interpreter that end with it, not processes a test left.
_INTERPRETER_HELPERS = re.compile(r"multiprocessing\.(resource_tracker|forkserver)")
#: This checkout's programs: launch.py, python -m agents.
_OURS = re.compile(r"(^|\s|/)launch\.py(\s|$)|\s-m agents(\s|$)")


def _boot_time() -> float:
    return time.clock_gettime(time.CLOCK_BOOTTIME)


def _started(pid: int) -> float | None:
    """When process ``pid`` started, on the boot clock (s); None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace").rsplit(")", 1)[1].split()
        return int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _mark(pid: int) -> str | None:
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    prefix = f"{SESSION_MARK}=".encode()
    return next((e[len(prefix):].decode() for e in env if e.startswith(prefix)), None)


def _in_checkout(pid: int) -> bool:
    try:
        return Path(os.readlink(f"/proc/{pid}/cwd")).resolve() == ROOT
    except OSError:
        return False


def leftovers(since: float) -> dict[int, str]:
    """The processes this pytest process left (pid -> command line): its living descendants, the
    processes carrying its :data:`SESSION_MARK`, and those of this checkout's programs run in the
    checkout and started since ``since`` (boot clock) that carry no other session's mark."""
    me, table = os.getpid(), processes()
    found = descendants(me, table)
    for pid, (_, state, cmdline) in table.items():
        if pid == me or state in "ZX":
            continue
        mark = _mark(pid)
        if mark == str(me):
            found.add(pid)
        elif mark is None and _OURS.search(cmdline) and (_started(pid) or 0) >= since and _in_checkout(pid):
            found.add(pid)
    return {pid: table[pid][2] for pid in sorted(found) if not _INTERPRETER_HELPERS.search(table[pid][2])}


@pytest.fixture(scope="session", autouse=True)
def _no_process_left_behind() -> Iterator[None]:
    """The suite leaves no process behind: what a session's tests started must have ended when it
    ends (after LEFTOVER_WAIT_S for those still ending), or the session errors, naming them (and
    kills them). Works per xdist worker: each marks its own children."""
    if not Path("/proc/self/stat").exists():   # the check reads Linux's /proc
        yield
        return
    os.environ[SESSION_MARK] = str(os.getpid())
    since = _boot_time()
    yield
    left = leftovers(since)
    if left:
        still = await_exit(set(left), LEFTOVER_WAIT_S)
        left = {pid: cmd for pid, cmd in left.items() if pid in still}
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    if left:
        raise AssertionError(f"the tests left {len(left)} process(es) running: " +
                             "; ".join(f"pid {pid}: {cmd[:200]}" for pid, cmd in left.items()))


class NotCore(AssertionError):
    pass


@pytest.fixture(autouse=True)
def _core_stays_pure(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """In a ``core`` test, starting a process or opening a socket or a Zenoh session fails."""
    if request.node.get_closest_marker("core") is None:
        return

    def refuse(what: str):
        def refused(*args, **kwargs):
            raise NotCore(f"a test marked core {what}: mark it by what it needs instead")
        return refused

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse("starts a process"))
    monkeypatch.setattr(socket.socket, "connect", refuse("opens a connection"))
    monkeypatch.setattr(socket.socket, "bind", refuse("binds a socket"))
    monkeypatch.setattr(zenoh, "open", refuse("opens a Zenoh session"))


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """An embedded Zenoh router on a free loopback port (one per test module): its endpoint."""
    session, endpoint = zenoh_io.open_router()
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture(scope="session")
def inproc_records(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """The reference: the records of ``launch.py --transport inproc --steps SMOKE_STEPS`` (the
    case study), which the launcher runs over Zenoh (attacked, flooded) must reproduce."""
    out = tmp_path_factory.mktemp("inproc")
    proc = subprocess.run([sys.executable, "launch.py", "--transport", "inproc", "--steps", str(SMOKE_STEPS),
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=RUN_TIMEOUT_S,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    (run_dir,) = [d for d in out.iterdir() if not d.is_symlink()]
    records = comparable(run_dir)
    assert len(records) == 4 * SMOKE_STEPS
    return records
