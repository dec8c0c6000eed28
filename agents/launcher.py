"""dpmtl launcher: run a scenario and report on it (the ``dpmtl`` console script).

``python launch.py`` runs the paper's case study over Zenoh: an embedded router on a free
loopback port, the recorder in this process, and one OS process per agent
(``python -m agents ...``, started with ``subprocess``: Zenoh is not fork-safe). It shows a
progress bar of steps on stderr and, at the end, prints a table of results on stdout (and
nothing else there) and leaves everything in ``runs/<run-id>/``: the run log (``log.msgpack``),
``summary.json``, the resolved scenario (``scenario.json``), the plots, and each local agent's
output (``agent-<i>.log``); ``runs/latest`` points at the newest run. ``--transport inproc``
runs every agent's core in this process instead (``dpmtl_core.sim``) and writes the same
directory. ``--spawn`` starts only some agents here and prints the commands for the others.

The run's setup (the gossip design P, V, λ2 from the SDP and the error bound ρ) is computed once,
here, before anything starts; the recorder serves it to every agent, on every host, on the
queryable ``dpmtl/<run>/setup`` (:mod:`agents.recorder`, :mod:`agents.agent`), and the run log's
header describes it.

``python launch.py report DIR`` prints the same table for an existing run directory and redraws
its plots, from the run log alone. ``python launch.py bench [--quick] [--out FILE]`` measures
the controller, the cvxpy baseline, the runtime and swarms up to 32 agents (``agents/bench.py``).

Exit status: 0 when the run completed, 1 when it failed (an agent died, the log is unreadable,
...), 2 for a bad command line or a bad scenario (reported before anything starts), 130 after
Ctrl-C and 143 after SIGTERM (what was recorded is kept).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Sequence

from dpmtl_core import __version__
from dpmtl_core.scenario import Scenario, ScenarioError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
#: Seconds a child gets to exit after SIGTERM before it is killed.
GRACE_S = 5.0
PROG = "dpmtl"


class Stopped(BaseException):
    """Raised in the main thread by the SIGINT/SIGTERM handler (a BaseException, like Ctrl-C)."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def status(self) -> int:
        return 128 + self.signum


def _err(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------- signals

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
        self._held += 1
        try:
            yield
        finally:
            self._held -= 1
        if not self._held and self._pending is not None and not self._shielded:
            signum, self._pending = self._pending, None
            raise Stopped(signum)

    def shield(self) -> None:
        self._shielded = True

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


# ------------------------------------------------------------------------------------ progress

class Progress:
    """A progress bar of completed steps on ``stream``.

    On a terminal the line is redrawn in place (``\\r``); otherwise a line is printed each time
    another tenth of the run is done, so logs of batch jobs stay short. Thread-safe (the Zenoh
    recorder reports steps from its own thread).
    """

    WIDTH = 30

    def __init__(self, total: int, stream: Any = None, label: str = "step") -> None:
        self.total = max(int(total), 1)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.start = time.monotonic()
        self.done = 0
        self._next_tenth = 1
        self._drawn = False
        self._last_draw = 0.0
        self._lock = threading.Lock()

    @staticmethod
    def _clock(seconds: float) -> str:
        seconds = int(round(seconds))
        return f"{seconds // 60}:{seconds % 60:02d}"

    def begin(self) -> None:
        """Show the empty bar (on a terminal) before the first step is done."""
        with self._lock:
            self.start = time.monotonic()
            if self.tty and not self._drawn:
                self.stream.write(f"\r[{'-' * self.WIDTH}] 0/{self.total} {self.label}s   0%  starting ")
                self.stream.flush()
                self._drawn = True

    def update(self, done: int) -> None:
        with self._lock:
            if done <= self.done:
                return
            self.done = min(done, self.total)
            now = time.monotonic()
            elapsed = now - self.start
            pct = 100 * self.done // self.total
            if self.tty:
                if now - self._last_draw < 0.1 and self.done < self.total:
                    return
                self._last_draw = now
                fill = self.WIDTH * self.done // self.total
                eta = elapsed / self.done * (self.total - self.done)
                line = (f"\r[{'#' * fill}{'-' * (self.WIDTH - fill)}] {self.done}/{self.total} "
                        f"{self.label}s {pct:3d}%  {self._clock(elapsed)} elapsed, {self._clock(eta)} left ")
                self.stream.write(line)
                self._drawn = True
            else:
                if pct < 10 * self._next_tenth and self.done < self.total:
                    return
                self._next_tenth = pct // 10 + 1
                self.stream.write(f"{PROG}: {self.done}/{self.total} {self.label}s ({pct}%), "
                                  f"{elapsed:.1f} s\n")
            self.stream.flush()

    def close(self) -> None:
        with self._lock:
            if self.tty and self._drawn:
                self.stream.write("\n")
                self.stream.flush()
                self._drawn = False


# ---------------------------------------------------------------------------------- run ids

def make_run_id(name: str, now: datetime | None = None) -> str:
    """``<scenario>-<UTC timestamp>-<6 hex digits>``, usable as a Zenoh key chunk (≤ 64 chars)."""
    now = now or datetime.now(timezone.utc)
    safe = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:40] or "run"
    return f"{safe}-{now:%Y%m%dT%H%M%SZ}-{secrets.token_hex(3)}"


# ---------------------------------------------------------------------------------- the table

def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def _yes(x: Any) -> str:
    return "n/a" if x is None else ("yes" if x else "NO")


def _percentile(values: list[float], q: float) -> float | None:
    if not values:
        return None
    import numpy as np

    return float(np.percentile(np.array(values, dtype=float), q))


def _columns(rows: list[list[str]], right: Sequence[bool]) -> list[str]:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    out = []
    for r in rows:
        cells = [c.rjust(w) if right[k] else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))]
        out.append("  ".join(cells).rstrip())
    return out


def report_text(run_dir: Path) -> tuple[str, list[str]]:
    """The results table of a run directory, from its log (and ``summary.json`` for what the log
    does not hold: message counts and wall time), and notes for stderr (a cut log, ...)."""
    from agents.runlog import SUMMARY_FILE, read_run
    from dpmtl_core import scenario as scenario_mod
    from dpmtl_core.metrics import PAPER_ESTIMATION_ERROR, summarize

    log = read_run(run_dir)
    header = log.header
    try:
        # The run was validated when it started; a smoke run may be shorter than the horizon.
        sc = scenario_mod.from_mapping(header["scenario"], str(run_dir / "scenario.json"), short_run_ok=True)
    except ScenarioError as e:
        raise ValueError(f"the run's scenario cannot be read back: {e}") from None
    stored: dict[str, Any] = {}
    summary_path = run_dir / SUMMARY_FILE
    if summary_path.is_file():
        try:
            stored = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            stored = {}
    s = summarize(sc, log.records, log.events, None, seed=header["seed"])
    steps = s["steps"]
    notes: list[str] = []
    if log.truncated:
        notes.append(f"the run log was cut (no end frame: the run crashed or is still running); "
                     f"the table covers its {steps} whole steps")
    if steps < sc.steps:
        notes.append(f"the run stopped after {steps} of {sc.steps} steps"
                     + (f" ({stored['stopped']})" if stored.get("stopped") else ""))
    last = steps - 1
    is_case_study = sc.name == "case_study"

    lines = [f"run {run_dir.name}",
             f"scenario {sc.name}: {sc.n} agents, {steps} of {sc.steps} steps, seed {header['seed']}, "
             f"{header['noise']} noise, transport {header['transport']}", ""]

    head = ["agent", "spec phi_i", "min robustness"]
    head += [f"est. error {f'd{d + 1}'}" for d in range(sc.dim)]
    if is_case_study:
        head.append("paper")
    head += ["solve ms median", "p95"]
    rows = [head]
    for a in sc.agents:
        spec = s["agent_spec"].get(str(a.id), {})
        err = s["estimation_error"].get(str(a.id), [None] * sc.dim)
        solve = [r.solve_ms for r in log.records if r.agent == a.id and r.t <= last]
        row = [str(a.id), _yes(spec.get("satisfied")), _fmt(spec.get("min_robustness"), 3)]
        row += [_fmt(e) for e in err]
        if is_case_study:
            row.append(_fmt(PAPER_ESTIMATION_ERROR.get(a.id), 1))
        row += [_fmt(_percentile(solve, 50), 1), _fmt(_percentile(solve, 95), 1)]
        rows.append(row)
    right = [True, False, True] + [True] * sc.dim + ([True] if is_case_study else []) + [True, True]
    lines += _columns(rows, right)
    lines.append("")
    lines.append("est. error: mean over t = 1..T-1 of |zeta_i,d[t] - eta_d[t]| (state units)")
    if is_case_study:
        lines.append("paper: the estimation error the paper reports for the agent (Sec. VI)")
    if any(s["agent_spec"].get(str(a.id), {}).get("satisfied") is None for a in sc.agents):
        lines.append(f"n/a: a spec is judged on whole windows; {steps} steps are fewer than its horizon")
    lines.append("")

    sys_spec = s["system_spec"]
    if sys_spec.get("satisfied") is None:
        system = f"n/a (needs {sc.system.horizon} steps, the run has {steps})"
    else:
        system = (f"{_yes(sys_spec['satisfied'])}, min robustness {_fmt(sys_spec['min_robustness'], 3)} "
                  f"over {sys_spec['starts']} start times")
    cert_from = s["certified_from_step"]
    certificate = (f"from step {cert_from}" if cert_from is not None else "not certified at the end")
    certificate += f" ({s['certified_steps']} of {steps} steps certified for every agent)"
    messages = stored.get("messages")
    # Over Zenoh the agents report their counts when they finish: a stopped run has some or none.
    finished = (stored.get("recorder") or {}).get("agents_finished")
    if not stored:
        msg = "n/a (no summary.json)"
    elif not isinstance(messages, dict) or not messages or finished == []:
        msg = "n/a (not counted: the run was stopped)"
    else:
        msg = (f"{messages.get('published', 0)} outputs published, {messages.get('gossip', 0)} gossip "
               f"requests, {messages.get('rejected', 0)} rejected")
        if isinstance(finished, list) and len(finished) < sc.n:
            msg += f" (counted by agents {', '.join(map(str, finished))} only: the others did not finish)"
    wall = stored.get("wall_s")
    lost = s["lost_agents"]
    facts = [
        ("system spec phi_s (centroid eta)", system),
        (f"certificate (gamma_min = {sc.gamma_min:g})", certificate),
        ("fallbacks", str(s["fallbacks"])),
        ("gossip given up", str(sum(e.kind == "gossip_failed" for e in log.events))),
        ("messages", msg),
        ("lost agents", ", ".join(f"{x['agent']} (seen by {x['seen_by']} at t = {x['t']})" for x in lost) or "none"),
        ("wall time", f"{wall:.1f} s" if isinstance(wall, (int, float)) else "n/a"),
        ("run directory", f"{run_dir}{os.sep}"),
    ]
    width = max(len(k) for k, _ in facts)
    lines += [f"{k.ljust(width)}  {v}" for k, v in facts]
    return "\n".join(lines), notes


def _draw(run_dir: Path) -> list[Path]:
    try:
        from agents import plots

        return plots.draw_all(run_dir)
    except Stopped:
        raise
    except Exception as e:  # a plot must never lose a run: say so and go on
        _err(f"could not draw the plots: {type(e).__name__}: {e}")
        return []


def _finish(run_dir: Path) -> int:
    """Draw the plots and print the table of a finished (or stopped) run."""
    paths = _draw(run_dir)
    try:
        table, notes = report_text(run_dir)
    except Exception as e:
        _err(f"cannot read the run back: {e}")
        return EXIT_FAILED
    for note in notes:
        _err(note)
    print(table)
    if paths:
        print("plots: " + ", ".join(p.name for p in paths))
    sys.stdout.flush()
    return EXIT_OK


# ------------------------------------------------------------------------------------ report

def report(argv: Sequence[str]) -> int:
    """``dpmtl report DIR``."""
    parser = argparse.ArgumentParser(
        prog=f"{PROG} report",
        description="Print the results table of a recorded run and redraw its plots, from its run "
                    "log only (a log cut by a crash is read up to its last whole record).")
    parser.add_argument("run_dir", metavar="DIR", type=Path, help="a run directory (runs/<run-id>/)")
    args = parser.parse_args(argv)
    from agents.runlog import LOG_FILE, RunLogError, read_run

    run_dir: Path = args.run_dir
    if run_dir.is_symlink():  # runs/latest: report the run directory it points to
        run_dir = run_dir.parent / os.readlink(run_dir)
    if not (run_dir / LOG_FILE).is_file():
        _err(f"{run_dir}: not a run directory (no {LOG_FILE})")
        return EXIT_USAGE
    try:
        read_run(run_dir)
    except (RunLogError, OSError) as e:
        _err(f"cannot read the run log: {e}")
        return EXIT_FAILED
    return _finish(run_dir)


# ---------------------------------------------------------------------------------- children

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
        then stops the agents in order (SIGTERM, then SIGKILL after the grace period)."""
        with open(log_path, "wb") as out:
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.procs[agent] = proc
        self.logs[agent] = log_path
        _err(f"agent {agent}: pid {proc.pid}, log {log_path}")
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
        """SIGTERM every running child, SIGKILL those still running after ``grace`` seconds."""
        live = [p for p in self.procs.values() if p.poll() is None]
        for p in live:
            try:
                p.terminate()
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


# ---------------------------------------------------------------------------------- running

def _parse_spawn(value: str) -> str | frozenset[int]:
    if value in ("all", "none"):
        return value
    try:
        ids = frozenset(int(x) for x in value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected all, none or agent ids like 1,3; got {value!r}") from None
    if not ids or min(ids) < 1:
        raise argparse.ArgumentTypeError(f"agent ids are 1..n; got {value!r}")
    return ids


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Run a dpmtl scenario (by default the paper's four-agent case study) with one "
                    "process per agent over Zenoh, record it and report. "
                    f"'{PROG} report DIR' prints the table of a recorded run and redraws its plots; "
                    f"'{PROG} bench [--quick] [--out FILE]' measures speed and scale.",
        epilog="exit status: 0 done, 1 failed, 2 bad command line or scenario, "
               "130 interrupted (Ctrl-C), 143 terminated (SIGTERM)")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    p.add_argument("--scenario", default="case_study", metavar="NAME|PATH",
                   help="a shipped scenario name or a scenario file, .toml or .json (default: case_study)")
    p.add_argument("--steps", type=int, metavar="N", help="run N steps instead of the scenario's run.steps")
    p.add_argument("--seed", type=int, metavar="N", help="root seed instead of the scenario's run.seed")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR",
                   help="where the run directory <run-id>/ is created (default: runs/)")
    p.add_argument("--transport", choices=("zenoh", "inproc"), default="zenoh",
                   help="zenoh: one process per agent over a Zenoh router (default); inproc: every "
                        "agent in this process, messages in memory (same records)")
    p.add_argument("--listen", metavar="ENDPOINT",
                   help="endpoint of the embedded router, e.g. tcp/0.0.0.0:7447 to accept agents "
                        "from other hosts (default: a free port on 127.0.0.1)")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="use the router at ENDPOINT instead of embedding one")
    p.add_argument("--secure", action="store_true",
                   help="secure profile: the embedded router admits only this run's agents and "
                        "recorder, with fresh per-run logins (runs/<run-id>/secrets/, removed when the "
                        "run ends), and lets each agent write only its own keys; only the recorder "
                        "reads the truth stream; with --listen tls/HOST:PORT also mutual TLS with "
                        "per-run certificates (needs the cryptography package; agents/security.py)")
    p.add_argument("--spawn", type=_parse_spawn, default="all", metavar="all|none|1,3",
                   help="which agents to start on this host (default: all); for the others the "
                        "command to run on their hosts is printed, and the run waits for them")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python launch.py`` and of the ``dpmtl`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        return report(argv[1:])
    if argv and argv[0] == "bench":  # python launch.py bench [--quick] [--out FILE]: agents/bench.py
        from agents.bench import main as bench_main

        return bench_main(argv[1:])
    parser = _parser()
    args = parser.parse_args(argv)
    if args.listen and args.connect:
        parser.error("--listen and --connect exclude each other (embed a router, or use one)")
    if args.secure and args.connect:
        parser.error("--secure needs the embedded router (it makes the run's logins and access rules): "
                     "drop --connect")
    if args.transport == "inproc":
        given = [o for o, v in (("--listen", args.listen), ("--connect", args.connect),
                                ("--spawn", args.spawn != "all"), ("--secure", args.secure)) if v]
        if given:
            parser.error(f"{', '.join(given)}: only with --transport zenoh")

    # The scenario first: every error in it is reported before anything starts.
    from dpmtl_core import scenario as scenario_mod

    try:
        sc = scenario_mod.load(args.scenario, steps=args.steps, seed=args.seed)
    except ScenarioError as e:
        _err(f"error: {e}")
        return EXIT_USAGE
    if isinstance(args.spawn, frozenset):
        unknown = sorted(args.spawn - {a.id for a in sc.agents})
        if unknown:
            parser.error(f"--spawn: no agent {', '.join(map(str, unknown))} in {sc.name} (ids 1..{sc.n})")

    run_id = make_run_id(sc.name)
    run_dir = args.out / run_id
    signals = Signals()
    signals.install()
    try:
        if args.transport == "inproc":
            return _run_inproc(sc, run_dir, signals)
        return _run_zenoh(sc, args, run_id, run_dir, signals)
    except Stopped as e:  # after the run was recorded (drawing, printing) or before it began
        _err(f"{e}: stopped")
        return e.status
    finally:
        signals.restore()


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


LATEST = "latest"


def _link_latest(run_dir: Path) -> None:
    """Point ``<out>/latest`` at the run directory (best effort, replaced atomically)."""
    link = run_dir.parent / LATEST
    if link.exists() and not link.is_symlink():
        return  # a real file or directory of the user's: leave it alone
    tmp = run_dir.parent / f".{LATEST}-{secrets.token_hex(4)}"
    try:
        os.symlink(run_dir.name, tmp, target_is_directory=True)
        os.replace(tmp, link)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass


def _extras(summary: dict[str, Any], sc: Scenario, run_id: str, transport: str,
            stopped: str | None) -> dict[str, Any]:
    """The summary with what the launcher knows besides the records."""
    out = dict(summary)
    out.update(run_id=run_id, transport=transport, planned_steps=sc.steps, stopped=stopped,
               complete=summary.get("steps") == sc.steps)
    return out


def _run_setup(sc: Scenario) -> Any:
    """The run's :class:`~dpmtl_core.agent_core.Setup` (gossip design and ρ), computed once here
    for every agent; None (after saying why) if it cannot be computed."""
    from dpmtl_core.agent_core import Setup

    try:
        return Setup.of(sc)
    except (RuntimeError, ValueError) as e:
        _err(f"cannot compute the run's gossip design and error bound: {e}")
        return None


def _run_inproc(sc: Scenario, run_dir: Path, signals: Signals) -> int:
    from agents.protocol import ProtocolContext
    from agents.runlog import RunLogWriter, setup_header, write_summary
    from dpmtl_core import sim
    from dpmtl_core.metrics import summarize

    setup = _run_setup(sc)
    if setup is None:
        return EXIT_FAILED
    writer = RunLogWriter(run_dir, ctx=ProtocolContext.for_scenario(sc), seed=sc.seed,
                          scenario=sc.resolved(), noise=sc.noise, transport="inproc",
                          setup=setup_header(setup, "computed in process"))
    _link_latest(run_dir)
    progress = Progress(sc.steps)
    records: list[Any] = []

    def on_step(t: int, step: list) -> None:
        for r in step:
            writer.append_step(r)
        records.extend(step)
        progress.update(t + 1)

    start = time.perf_counter()
    stopped: Stopped | None = None
    failure: Exception | None = None
    result = None
    progress.begin()
    try:
        try:
            with StdoutToStderr():
                result = sim.simulate(sc, on_step=on_step, setup=setup)
            for ev in result.events:
                writer.append_event(ev)
        except Stopped as e:
            stopped = e
        except Exception as e:  # keep what was recorded, then report the error
            failure = e
    finally:
        signals.shield()  # from here on a signal only hurries: the clean-up runs to its end
        progress.close()
        writer.close()
    if stopped is None and signals.received is not None:
        stopped = Stopped(signals.received)
    if result is not None:
        summary = dict(result.summary)
    else:
        # The simulator's message counts and events died with it: the summary of the records.
        summary = summarize(sc, records, (), None, wall_s=time.perf_counter() - start)
        summary["messages"] = {}
    reason = (str(stopped) if stopped else None) or (f"error: {type(failure).__name__}" if failure else None)
    write_summary(run_dir, _extras(summary, sc, run_dir.name, "inproc", reason))
    status = _finish(run_dir)
    done = summary["steps"]
    if stopped is not None:
        _err(f"{stopped}: stopped after {done} of {sc.steps} steps; what was recorded is in {run_dir}{os.sep}")
        return stopped.status
    if failure is not None:
        _err(f"the run failed after {done} of {sc.steps} steps: {type(failure).__name__}: {failure}")
        _err(f"what was recorded is in {run_dir}{os.sep}")
        return EXIT_FAILED
    return status


# ------------------------------------------------------------------------------------ zenoh

def _reachable(endpoint: str) -> str:
    """The endpoint a client on another host uses to reach a router listening on ``endpoint``:
    a wildcard address (0.0.0.0, [::]) is replaced by this host's address."""
    m = re.fullmatch(r"(?P<proto>[a-z0-9]+)/(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)(?P<rest>.*)", endpoint)
    if not m or m["host"] not in ("0.0.0.0", "[::]", ""):
        return endpoint
    host = None
    try:  # the address of the interface of the default route (no packet is sent)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))
            host = s.getsockname()[0]
    except OSError:
        pass
    if not host or host.startswith("127."):
        try:
            host = socket.gethostbyname(socket.gethostname())
        except OSError:
            host = None
    return f"{m['proto']}/{host or '<this-host-address>'}:{m['port']}{m['rest']}"


def _local(endpoint: str) -> str:
    """The endpoint agents on this host use for a router listening on ``endpoint``."""
    m = re.fullmatch(r"(?P<proto>[a-z0-9]+)/(?P<host>\[[^\]]*\]|[^:/]*):(?P<port>\d+)(?P<rest>.*)", endpoint)
    if m and m["host"] in ("0.0.0.0", ""):
        return f"{m['proto']}/127.0.0.1:{m['port']}{m['rest']}"
    if m and m["host"] == "[::]":
        return f"{m['proto']}/[::1]:{m['port']}{m['rest']}"
    return endpoint


def agent_command(agent: int, scenario_arg: str, run_id: str, connect: str, steps: int, seed: int,
                  python: str = sys.executable, credentials: str | os.PathLike[str] | None = None) -> list[str]:
    """The command line of one agent process (``credentials``: its credential file, secure profile)."""
    cmd = [python, "-m", "agents", "--id", str(agent), "--scenario", scenario_arg, "--run-id", run_id,
           "--connect", connect, "--steps", str(steps), "--seed", str(seed)]
    return cmd + (["--credentials", str(credentials)] if credentials is not None else [])


def _quote(cmd: list[str]) -> str:
    import shlex

    return " ".join(shlex.quote(c) for c in cmd)


def _tail(path: Path, lines: int = 12) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return ""
    return "\n".join("    " + line for line in text.splitlines()[-lines:])


def _run_zenoh(sc: Scenario, args: argparse.Namespace, run_id: str, run_dir: Path,
               signals: Signals) -> int:
    try:
        import zenoh

        from agents import zenoh_io
        from agents.recorder import Recorder
        from agents.runlog import write_summary
    except ImportError as e:
        _err(f"the Zenoh runtime is not available ({e}); use --transport inproc")
        return EXIT_FAILED

    setup = _run_setup(sc)  # once, for every agent on every host: the recorder serves it
    if setup is None:
        return EXIT_FAILED
    ids = [a.id for a in sc.agents]
    spawn = ids if args.spawn == "all" else [] if args.spawn == "none" else sorted(args.spawn)
    remote = [i for i in ids if i not in spawn]
    scenario_arg = args.scenario
    if Path(scenario_arg).is_file():
        scenario_arg = str(Path(scenario_arg).resolve())

    router = None
    secure = None  # the run's logins (agents.security.SecureRun) with --secure
    rec = None
    children = Children(signals)
    progress: Progress | None = None
    stopped: Stopped | None = None
    failure: str | None = None
    agent_failures: dict[int, int] = {}
    started_agents = False
    try:
        if args.connect:
            endpoint = local = args.connect
        else:
            try:
                with signals.held():
                    if args.secure:
                        from agents import security

                        tls = args.listen is not None and args.listen.startswith("tls/")
                        hosts = security.tls_hosts(args.listen, _reachable(args.listen)) if tls else None
                        secure = security.make_secure_run(run_dir, run_id, sc.n, tls_hosts=hosts)
                        router, endpoint = security.open_secure_router(secure, args.listen)
                        _err(security.describe(secure))
                    else:
                        router, endpoint = zenoh_io.open_router(args.listen)
            except (zenoh.ZError, ValueError) as e:
                _err(f"cannot open the router on {args.listen or 'a loopback port'}: {e}")
                if secure is not None:
                    shutil.rmtree(run_dir, ignore_errors=True)  # only the logins were written
                return EXIT_FAILED
            local = _local(endpoint)
            _err(f"router: listening on {endpoint}")
        progress = Progress(sc.steps)
        try:
            with signals.held():
                rec = Recorder(sc, run_id, local, run_dir, on_step=lambda t, records: progress.update(t + 1),
                               credentials=secure.recorder if secure else None, setup=setup).start()
        except (zenoh.ZError, ValueError) as e:
            _err(f"the recorder cannot connect to the router at {local}: {e}")
            shutil.rmtree(run_dir, ignore_errors=True)  # nothing was recorded
            return EXIT_FAILED
        _link_latest(run_dir)
        _err(f"run {run_id}: recording into {run_dir}{os.sep}")

        if remote:
            reach = _reachable(endpoint)
            from agents.agent import DEFAULT_BARRIER_TIMEOUT_S

            _err(f"start these agents on their hosts, within {DEFAULT_BARRIER_TIMEOUT_S:g} s of each other "
                 f"(an agent waits that long for its neighbours); this run waits for them:")
            for i in remote:
                cred = secure.agent_credentials(i) if secure else None
                cmd = agent_command(i, args.scenario, run_id, reach, sc.steps, sc.seed, python="python",
                                    credentials=cred)
                _err(f"  agent {i}: {_quote(cmd)}")
                if cred is not None:
                    files = [cred] + ([secure.ca_certificate, *secure.certificate(f"agent{i}")] if secure.tls else [])
                    _err(f"    (copy {', '.join(map(str, files))} to that host first, into one directory, "
                         f"keeping them private: chmod 600)")
            waiting = set(remote)
            while waiting:
                rec.wait(0.2)
                up = waiting & rec.alive
                for i in sorted(up):
                    _err(f"agent {i}: connected")
                waiting -= up
        for i in spawn:
            cmd = agent_command(i, scenario_arg, run_id, local, sc.steps, sc.seed,
                                credentials=secure.agent_credentials(i) if secure else None)
            with signals.held():  # a started process is always in `children`, to be stopped
                children.start(i, cmd, run_dir / f"agent-{i}.log")
            started_agents = True
        progress.begin()

        while not rec.wait(0.2):
            for i, status in children.exited().items():
                rec.agent_exited(i)
                if status != 0:
                    agent_failures[i] = status
        children.wait(GRACE_S)  # after its end event an agent only closes its session
        for i, status in children.exited().items():
            if status != 0:
                agent_failures[i] = status
    except Stopped as e:
        stopped = e
    except Exception as e:  # keep what was recorded, then report the error
        failure = f"{type(e).__name__}: {e}"
    finally:
        signals.shield()  # from here on a signal only hurries: the clean-up runs to its end
        children.stop()
        summary = None
        if rec is not None:
            try:
                summary = rec.close()  # records what arrived until now (it may report steps)
            except Exception as e:
                failure = failure or f"the recorder failed to close: {type(e).__name__}: {e}"
        if progress is not None:
            progress.close()
        if router is not None:
            try:
                router.close()
            except Exception:
                pass
        if secure is not None:  # the logins are worthless once the router is closed: remove them
            shutil.rmtree(secure.directory, ignore_errors=True)

    if stopped is None and signals.received is not None:
        stopped = Stopped(signals.received)
    if summary is None:
        if failure:
            _err(f"the run failed: {failure}")
        return stopped.status if stopped else EXIT_FAILED
    reason = (str(stopped) if stopped else None) or (f"error: {failure}" if failure else None) \
        or (f"agent {', '.join(map(str, sorted(agent_failures)))} failed" if agent_failures else None)
    write_summary(run_dir, {**_extras(summary, sc, run_id, "zenoh", reason),
                            "profile": "secure" if secure is not None else "default"})
    status = _finish(run_dir)
    for i, code in sorted(agent_failures.items()):
        _err(f"agent {i} exited with status {code}; the end of {children.logs[i]}:")
        print(_tail(children.logs[i]), file=sys.stderr)
    done = summary.get("steps", 0)
    if stopped is not None:
        _err(f"{stopped}: stopped after {done} of {sc.steps} steps; "
             f"{'every agent process was stopped; ' if started_agents else ''}"
             f"what was recorded is in {run_dir}{os.sep}")
        return stopped.status
    if failure is not None:
        _err(f"the run failed after {done} of {sc.steps} steps: {failure}")
        return EXIT_FAILED
    if agent_failures:
        return EXIT_FAILED
    return status


if __name__ == "__main__":
    sys.exit(main())
