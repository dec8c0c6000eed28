"""Supervision of the launcher's process: signals, the agent processes it starts, and stdout.

:class:`Signals` turns SIGINT and SIGTERM into :class:`Stopped` in the main thread at safe
points; :class:`Children` starts agent processes and always stops them (SIGTERM, then SIGKILL
after :data:`GRACE_S`); :class:`StdoutToStderr` keeps C libraries' banners off stdout, which
holds only the results table.

No child outlives its parent, even a SIGKILLed one: :class:`Children` names itself to each child
in :data:`PARENT_ENV`, and the child's entry point (``python -m agents``), or a process pool's
initializer (the sweep's), calls :func:`die_with_parent`: on Linux the kernel then signals the
child when its parent dies (``prctl(PR_SET_PDEATHSIG)``), and everywhere a watchdog thread
notices that ``getppid()`` changed within :data:`ORPHAN_POLL_S`. The signal starts the child's
clean-up (closing its Zenoh session, say), and a clean-up cannot hang: the watchdog has the
kernel's alarm end the orphan :data:`CLEANUP_DEADLINE_S` after it noticed (:func:`end_within`),
whatever the orphan is doing.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Iterator, NoReturn

from agents.exits import EXIT_FAILED, EXIT_INCOMPLETE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE  # noqa: F401  (re-exported)

#: Seconds a child gets to exit after SIGTERM before it is killed.
GRACE_S = 5.0
PROG = "dpmtl"
#: The environment variable that gives a child process its parent's pid (:func:`die_with_parent`).
PARENT_ENV = "DPMTL_PARENT_PID"
#: How often (s) the watchdog thread of :func:`die_with_parent` checks that the parent is there.
ORPHAN_POLL_S = 0.5
#: Seconds a child's clean-up may take, after its parent died (counted from the watchdog noticing)
#: or after SIGTERM, before the kernel's alarm ends it (:func:`end_within`).
CLEANUP_DEADLINE_S = 10.0
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent: int | None = None, signum: int = signal.SIGTERM) -> None:
    """End this process with ``signum`` when process ``parent`` (default: the pid in
    :data:`PARENT_ENV`; nothing happens without one) is gone, even if it was SIGKILLed, and at the
    latest :data:`CLEANUP_DEADLINE_S` later, whatever its handler of ``signum`` is doing.

    Linux: ``prctl(PR_SET_PDEATHSIG)``, so the kernel sends ``signum`` as the parent exits. The
    kernel counts the death of the parent *thread* that started this process, so parents start
    their children from the main thread (the launcher, the sweep's pool). The parent may have died
    before this call: ``getppid()`` is checked after it. Everywhere a daemon thread checks
    ``getppid()`` every :data:`ORPHAN_POLL_S` s; once the parent is gone it arms the deadline
    (:func:`end_within`), which it can do while the main thread is blocked in a call that never
    returns, and sends ``signum`` to the main thread (the kernel's may have reached another
    thread, which does not wake a main thread blocked in a wait)."""
    if parent is None:
        text = os.environ.get(PARENT_ENV, "")
        if not text.isdigit():
            return
        parent = int(text)
    armed = False
    if sys.platform.startswith("linux"):
        import ctypes

        try:
            armed = ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:      # gone already (before the prctl, or between fork and here)
        end_within(CLEANUP_DEADLINE_S)
        os.kill(os.getpid(), signum)
        return
    if signum == signal.SIGKILL and armed:
        return                      # no clean-up to bound, no handler to wake

    main = threading.main_thread().ident
    assert main is not None

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(ORPHAN_POLL_S)
        end_within(CLEANUP_DEADLINE_S)
        # To the main thread itself: the kernel's signal may have gone to another thread, and a
        # main thread blocked in a wait would run its handler only when that wait ends.
        signal.pthread_kill(main, signum)

    threading.Thread(target=watch, name="dpmtl-orphan-watchdog", daemon=True).start()


def end_within(seconds: float) -> None:
    """Have the kernel end this process in ``seconds`` (rounded up to whole seconds) unless it has
    ended by then: ``SIGALRM``, whose default action ends the process without running any of its
    code, so a clean-up that hangs (a session's close, a finalizer) cannot keep it alive. An
    earlier call's alarm is kept if it is due sooner."""
    left = signal.alarm(0)
    due = max(1, math.ceil(seconds))
    signal.alarm(min(left, due) if left else due)


class Stopped(BaseException):
    """Raised in the main thread by the SIGINT/SIGTERM handler (a BaseException, like Ctrl-C)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def status(self) -> int:
        """The exit status: 128 + the signal's number."""
        return 128 + self.signum



def err(message: str) -> None:
    """One line on stderr, prefixed with the program's name."""
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def int_flag(lo: int):
    """An integer flag's type: >= ``lo``."""
    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value
    return check


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a bad command line is one line on stderr (``dpmtl: error: --steps: must be
    >= 1, got 0``) and exit status 2, without the usage block."""

    def error(self, message: str) -> NoReturn:
        message = re.sub(r"^argument ([^:]+): ", lambda m: m[1].split("/")[-1] + ": ", message)
        err(f"error: {message} (see {self.prog} --help)")
        sys.exit(EXIT_USAGE)



class Signals:
    """SIGINT and SIGTERM raise :class:`Stopped` in the main thread, once.

    Inside :meth:`held` (starting a process, opening a session: steps that must not be cut in
    half) the signal is raised when the block ends. After :meth:`shield` (the clean-up) a signal
    never raises; it only asks to hurry (children are killed without the grace period), as does
    any signal after the first.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self.hurry = threading.Event()
        self._old: dict[int, Any] = {}
        self._held = 0
        self._pending: int | None = None
        self._shielded = False

    def install(self) -> None:
        """Handle SIGINT and SIGTERM (in the main thread only; elsewhere nothing changes)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, frame: Any) -> None:
        if self.received is not None or self._shielded:
            self.received = self.received or signum
            self.hurry.set()
            return
        self.received = signum
        if self._held:
            self._pending = signum
            return
        raise Stopped(signum)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """A block a signal does not cut: :class:`Stopped` is raised when it ends."""
        self._held += 1
        try:
            yield
        finally:
            self._held -= 1
        if not self._held and self._pending is not None and not self._shielded:
            signum, self._pending = self._pending, None
            raise Stopped(signum)

    def shield(self) -> None:
        """From now on a signal only sets :attr:`hurry` (the clean-up runs to its end)."""
        self._shielded = True

    def restore(self) -> None:
        """Put back the handlers that were there before :meth:`install`."""
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


class Children:
    """The agent processes this launcher started; stops them all, always."""

    def __init__(self, signals: Signals) -> None:
        self.procs: dict[int, subprocess.Popen[bytes]] = {}
        self.logs: dict[int, Path] = {}
        self.signals = signals
        self._reported: set[int] = set()

    def start(self, agent: int, cmd: list[str], log_path: Path) -> subprocess.Popen[bytes]:
        """Start one agent process, its stdout and stderr going to ``log_path``.

        subprocess (fork + exec at once) is safe after Zenoh sessions are open in this process;
        a bare fork is not. A new session: Ctrl-C in the terminal reaches the launcher only, which
        then stops the agents in order (SIGTERM, then SIGKILL after the grace period). The child
        is told this process's pid (:data:`PARENT_ENV`) and ends with it (:func:`die_with_parent`)."""
        env = {**os.environ, PARENT_ENV: str(os.getpid())}
        with open(log_path, "wb") as out:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, env=env)
        self.procs[agent] = proc
        self.logs[agent] = log_path
        err(f"agent {agent}: pid {proc.pid}, log {log_path}")
        return proc

    def exited(self) -> dict[int, int]:
        """Agents whose process has ended since the last call: id -> exit status."""
        out = {}
        for a, p in self.procs.items():
            if a not in self._reported and p.poll() is not None:
                self._reported.add(a)
                out[a] = p.returncode
        return out

    def wait(self, timeout: float) -> bool:
        """Wait until every child exited; False on time-out."""
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            left = deadline - time.monotonic()
            try:
                p.wait(timeout=max(left, 0.0))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop(self, grace: float = GRACE_S) -> None:
        """SIGTERM every running child, SIGKILL those still running after ``grace`` seconds. A
        stopped child (SIGSTOP) is continued after the SIGTERM, so that it ends now, not after the grace."""
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            try:
                p.terminate()
                p.send_signal(signal.SIGCONT)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace
        for p in live:
            while p.poll() is None and time.monotonic() < deadline and not self.signals.hurry.is_set():
                try:
                    p.wait(timeout=0.05)
                except subprocess.TimeoutExpired:
                    pass
            if p.poll() is None:
                p.kill()
        for p in live:
            p.wait()


class StdoutToStderr:
    """Send what is written to file descriptor 1 (C libraries' banners, e.g. HiGHS's) to stderr
    while it is active: stdout is kept for the results table."""

    def __enter__(self) -> "StdoutToStderr":
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(2, 1)
        return self

    def __exit__(self, *exc: Any) -> None:
        sys.stdout.flush()
        os.dup2(self._saved, 1)
        os.close(self._saved)
