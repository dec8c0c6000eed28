"""dpmtl launcher: run a scenario and report on it (the ``dpmtl`` console script).

``python launch.py`` runs the paper's case study over Zenoh: an embedded router on a free
loopback port, the recorder in this process, and one OS process per agent
(``python -m agents ...``, started with ``subprocess``: Zenoh is not fork-safe). It shows a
progress bar of steps on stderr and, at the end, prints a table of results on stdout (and
nothing else there) and leaves everything in ``runs/<run-id>/``: the run log (``log.msgpack``),
``summary.json``, the resolved scenario (``scenario.json``), the plots, and each local agent's
output (``agent-<i>.log``); ``runs/latest`` points at the newest run. ``--transport inproc``
runs every agent's core in this process instead (``dpmtl_core.sim``; with ``--workers N`` on N
worker processes, :mod:`agents.pool`) and writes the same directory. ``--spawn`` starts only
some agents here and prints the commands for the others.

The run's setup (the gossip design P, V, λ2 from the SDP and the error bound ρ) is computed once,
here, before anything starts; the recorder serves it to every agent, on every host, on the
queryable ``dpmtl/<run>/setup`` (:mod:`agents.recorder`, :mod:`agents.agent`), and the run log's
header describes it.

``python launch.py report DIR`` prints the same table for an existing run directory and redraws
its plots, from the run log alone (:mod:`agents.report`). ``python launch.py bench [--quick] [--out FILE]`` measures
the controller, the cvxpy baseline, the runtime and swarms up to 32 agents: it runs
``python -m benchmarks`` of the source checkout (:mod:`benchmarks.bench`, not installed with the wheel).

Signals and the agent processes are supervised by :mod:`agents.supervise`; endpoints, configs
and the embedded router come from :mod:`agents.zenoh_io`.

Exit status (:mod:`agents.exits`): 0 when the run completed, 1 when the environment failed (a port
in use, no router, remote agents not started within ``--remote-timeout``, an agent died, the log is
unreadable), 2 for bad input (a flag, an endpoint, a scenario key: one line each, before anything
starts), 3 when the run ended with records missing (the agents and steps are named), 130 after
Ctrl-C and 143 after SIGTERM (what was recorded is kept). What a user reads never holds a
traceback or Zenoh's Rust source paths: Zenoh's errors are turned into one line here, the raw text
logged at DEBUG.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import secrets
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

from agents import report
from agents.exits import EPILOG, EXIT_FAILED, EXIT_OK, EXIT_USAGE
from agents.live_view import DEFAULT_PORT
from agents.report import Progress, finish
from agents.supervise import GRACE_S, PROG, Children, Signals, StdoutToStderr, Stopped, int_flag, OneLineParser, err
from dpmtl_core.feasibility import initial_warnings
from dpmtl_core import __version__
from dpmtl_core.scenario import Scenario

log = logging.getLogger("dpmtl.launcher")


# ---------------------------------------------------------------------------------- run ids

def make_run_id(name: str, now: datetime | None = None) -> str:
    """``<scenario>-<UTC timestamp>-<6 hex digits>``, usable as a Zenoh key chunk (≤ 64 chars)."""
    now = now or datetime.now(timezone.utc)
    safe = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:40] or "run"
    return f"{safe}-{now:%Y%m%dT%H%M%SZ}-{secrets.token_hex(3)}"


# ------------------------------------------------------------------------------------- bench

#: The source checkout this package was imported from (in an installed wheel: site-packages).
SOURCE_ROOT = Path(__file__).resolve().parent.parent


def bench(argv: Sequence[str]) -> int:
    """``dpmtl bench``: replaces this process with ``python -m benchmarks ARGS`` of the source
    checkout (the runtime never imports the bench). Without a checkout it says so at once."""
    if not ((SOURCE_ROOT / "benchmarks" / "bench.py").is_file() and (SOURCE_ROOT / "pyproject.toml").is_file()):
        err("bench: the bench is part of the source checkout, not of the installed package; "
            "run 'python launch.py bench' in a checkout of dpmtl")
        return EXIT_FAILED
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(SOURCE_ROOT), env.get("PYTHONPATH")) if p)
    sys.stdout.flush()
    sys.stderr.flush()
    # -P: the package is found in the checkout only, never in the current directory.
    os.execve(sys.executable, [sys.executable, "-P", "-m", "benchmarks", *argv], env)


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


def _parse_pose(value: str) -> tuple[int, str]:
    """``--ros2-pose I=TOPIC``: the agent id and the topic (checked once the scenario is known)."""
    agent, sep, topic = value.partition("=")
    try:
        if not sep:
            raise ValueError
        return int(agent), topic
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AGENT=TOPIC like 1=/robot1/pose; got {value!r}") from None


def _seconds(positive: bool):
    """A flag of seconds: a finite number, > 0 if ``positive`` else >= 0 (never nan or inf)."""
    def check(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
        if not math.isfinite(value) or value < 0 or (positive and value == 0):
            raise argparse.ArgumentTypeError(
                f"must be a finite number of seconds {'> 0' if positive else '>= 0'}, got {text}")
        return value
    return check


#: ``--spawn`` with agents elsewhere: how long the run waits for them to connect (``--remote-timeout``).
DEFAULT_REMOTE_TIMEOUT_S = 120.0

#: ``--transport``: the first is the default.
TRANSPORTS = ("zenoh", "inproc")


def clocks() -> tuple[str, ...]:
    """``--clock``: the in-process clocks of the core's simulators (:data:`dpmtl_core.sweep.CLOCKS`)
    and the clocks of an agent process (:data:`agents.__main__.CLOCKS`), lock-step first (the default)."""
    from agents.__main__ import CLOCKS
    from dpmtl_core.sweep import CLOCKS as INPROC_CLOCKS

    return tuple(dict.fromkeys(INPROC_CLOCKS + CLOCKS))


def _parser() -> argparse.ArgumentParser:
    clock_choices = clocks()
    p = OneLineParser(
        prog=PROG,
        description="Run a dpmtl scenario (by default the paper's four-agent case study) with one "
                    "process per agent over Zenoh, record it and report. "
                    f"'{PROG} report DIR' prints the table of a recorded run and redraws its plots; "
                    f"'{PROG} bench [--quick] [--out FILE]' measures speed and scale; "
                    f"'{PROG} audit [--help]' audits the privacy claim empirically; "
                    f"'{PROG} sweep [--help]' runs parameter sweeps; "
                    f"'{PROG} export DIR' writes a run's records as one table; "
                    f"'{PROG} new swarm --n N --out FILE.toml' writes a generated scenario.",
        epilog=EPILOG)
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    p.add_argument("--scenario", default="case_study", metavar="NAME|PATH",
                   help="a shipped scenario name or a scenario file, .toml or .json (default: case_study)")
    p.add_argument("--steps", type=int_flag(1), metavar="N", help="run N steps instead of the scenario's run.steps")
    p.add_argument("--seed", type=int_flag(0), metavar="N", help="root seed instead of the scenario's run.seed")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR",
                   help="where the run directory <run-id>/ is created (default: runs/)")
    p.add_argument("--transport", choices=TRANSPORTS, default=TRANSPORTS[0],
                   help="zenoh: one process per agent over a Zenoh router (default); inproc: every "
                        "agent in this process, messages in memory (same records)")
    p.add_argument("--workers", type=int_flag(1), default=1, metavar="N",
                   help="--transport inproc, lock-step: run the agents on N worker processes, blocks of "
                        "agent ids each (same records; default 1: all in this process; agents/pool.py)")
    p.add_argument("--listen", metavar="ENDPOINT",
                   help="endpoint of the embedded router, e.g. tcp/0.0.0.0:7447 to accept agents "
                        "from other hosts (default: a free port on 127.0.0.1)")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="use the router at ENDPOINT instead of embedding one")
    p.add_argument("--connect-timeout", type=_seconds(positive=False), metavar="S",
                   help="with --connect: retry a router that does not answer yet until S seconds after "
                        "the start, then give up with exit status 1 (default: the agents' default barrier "
                        "time-out)")
    p.add_argument("--secure", action="store_true",
                   help="secure profile: the embedded router admits only this run's agents and "
                        "recorder, with fresh per-run logins (runs/<run-id>/secrets/, removed when the "
                        "run ends), and lets each agent write only its own keys; only the recorder "
                        "reads the truth stream; with --listen tls/HOST:PORT also mutual TLS with "
                        "per-run certificates (needs the cryptography package; agents/security.py)")
    p.add_argument("--clock", choices=clock_choices, default=clock_choices[0],
                   help="lockstep: every agent waits for its neighbours' outputs each step (default; the "
                        "paper's model, records reproducible bit for bit); virtual: free-running agents in "
                        "the in-process discrete-event simulator, with the scenario's [network] and "
                        "[faults] (implies --transport inproc; reproducible); wall: free-running agent "
                        "processes over Zenoh on the hosts' clocks")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="changes",
                   help="set a dotted scenario key for this run, the value in TOML (repeatable), e.g. "
                        "network.loss=0.05 or 'faults.stalls=[{agent = 2, at = 30, periods = 20}]'")
    p.add_argument("--period", type=_seconds(positive=True), metavar="S",
                   help="free-running period in seconds (default: the scenario's run.period_s)")
    p.add_argument("--start-in", type=_seconds(positive=False), metavar="S",
                   help="--clock wall: step 0 is due S seconds after the agents are started "
                        f"(default: {LOCAL_START_IN_S:g} + {PER_AGENT_START_IN_S:g} per agent when all start "
                        f"here; {DEFAULT_REMOTE_START_IN_S:g} when some run elsewhere)")
    p.add_argument("--spawn", type=_parse_spawn, default="all", metavar="all|none|1,3",
                   help="which agents to start on this host (default: all); for the others the "
                        "command to run on their hosts is printed, and the run waits for them")
    p.add_argument("--remote-timeout", type=_seconds(positive=True), metavar="S",
                   help="with --spawn or --hosts: how long to wait for the agents started on other hosts to connect "
                        f"before giving up with exit status 1 (default {DEFAULT_REMOTE_TIMEOUT_S:g})")
    p.add_argument("--hosts", type=Path, metavar="FILE",
                   help="a router mesh: FILE's [[hosts]] entries (name, listen, agents) say which host runs "
                        "which agents and where its router listens; this host starts its router (connected "
                        "to every other host's) and its agents, and prints the command for each other host "
                        "(agents/hosts.py)")
    p.add_argument("--host", metavar="NAME",
                   help="with --hosts: which entry this host is (default: the first whose listen address "
                        "belongs to this machine)")
    p.add_argument("--join", metavar="RUN_ID",
                   help="with --hosts: run this host's router and agents in the run RUN_ID recorded elsewhere "
                        "(the command the recording host prints)")
    p.add_argument("--barrier-timeout", type=_seconds(positive=True), metavar="S",
                   help="how long every agent waits for the recorder and its neighbours (passed to each agent "
                        "process, here and in the commands printed for other hosts; default: the agents' 30)")
    p.add_argument("--foxglove", nargs="?", const=DEFAULT_PORT, type=_port, metavar="PORT",
                   help="serve a live Foxglove WebSocket view of the run on 127.0.0.1:PORT (default "
                        f"{DEFAULT_PORT}; 0: a free port); needs the viz extra (agents/live_view.py)")
    p.add_argument("--ros2-bridge", type=int_flag(0), nargs="?", const=0, metavar="DOMAIN",
                   help="also publish each agent's output as a ROS 2 topic, /dpmtl/agent_<i>/output "
                        "(geometry_msgs/PointStamped, rmw_zenoh's format) in ROS domain DOMAIN (default 0); "
                        "needs the ros2 extra")
    p.add_argument("--ros2-pose", type=_parse_pose, action="append", default=[], metavar="I=TOPIC",
                   help="with --ros2-bridge: agent I is a robot: its state at every step is the latest pose "
                        "on the ROS 2 topic TOPIC (geometry_msgs/PoseStamped or PointStamped) (repeatable)")
    return p


def _port(text: str) -> int:
    """``--foxglove``'s port: 0 (any free port) to 65535."""
    if not text.isdigit() or int(text) > 65535:
        raise argparse.ArgumentTypeError(f"must be a port number 0..65535, got {text}")
    return int(text)


def _check_ros2(args: argparse.Namespace, sc: Scenario) -> str | None:
    """What is wrong with the ROS 2 flags for scenario ``sc`` (one line), or None."""
    if args.ros2_pose and args.ros2_bridge is None:
        return "--ros2-pose: only with --ros2-bridge [DOMAIN]"
    if args.ros2_bridge is None:
        return None
    if args.transport != "zenoh" or args.clock != "lockstep":
        return "--ros2-bridge: only with lock-step agent processes over Zenoh (--transport zenoh --clock lockstep)"
    if args.secure:
        return "--ros2-bridge: not with --secure (the secure profile's access rules admit dpmtl keys only)"
    ids = [i for i, _ in args.ros2_pose]
    for i in ids:
        if not 1 <= i <= sc.n:
            return f"--ros2-pose: no agent {i} in {sc.name} (ids 1..{sc.n})"
        if ids.count(i) > 1:
            return f"--ros2-pose: agent {i} is given twice"
    from agents import ros2

    return ros2.flag_problem(args.ros2_bridge, sc.dim, [topic for _, topic in args.ros2_pose])


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python launch.py`` and of the ``dpmtl`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        return report.report(argv[1:])
    if argv and argv[0] == "bench":
        return bench(argv[1:])
    if argv and argv[0] == "audit":
        from agents import audit

        return audit.main(argv[1:])
    if argv and argv[0] == "sweep":
        from agents import sweep

        return sweep.main(argv[1:])
    if argv and argv[0] == "export":
        from agents import export

        return export.main(argv[1:])
    if argv and argv[0] == "new":
        from agents import new

        return new.main(argv[1:])
    parser = _parser()
    args = parser.parse_args(argv)
    if args.listen and args.connect:
        parser.error("--listen and --connect exclude each other (embed a router, or use one)")
    if args.secure and args.connect:
        parser.error("--secure needs the embedded router (it makes the run's logins and access rules): "
                     "drop --connect")
    if args.clock == "virtual":
        args.transport = "inproc"
    if args.clock == "wall" and args.transport == "inproc":
        parser.error("--clock wall runs agent processes over Zenoh: drop --transport inproc "
                     "(--clock virtual is the in-process free-running simulator)")
    if args.clock == "lockstep" and (args.period is not None or args.start_in is not None):
        parser.error("--period, --start-in: only with --clock virtual or wall")
    if args.start_in is not None and args.clock != "wall":
        parser.error("--start-in: only with --clock wall")
    if args.connect_timeout is not None and not args.connect:
        parser.error("--connect-timeout: only with --connect (a router that is already running)")
    if args.remote_timeout is not None and args.spawn == "all" and args.hosts is None:
        parser.error("--remote-timeout: only with --spawn or --hosts (agents on other hosts)")
    if args.hosts is None and (args.host or args.join):
        parser.error(f"{'--host' if args.host else '--join'}: only with --hosts FILE")
    if args.hosts is not None:
        given = [o for o, v in (("--listen", args.listen), ("--connect", args.connect), ("--spawn", args.spawn != "all"),
                                ("--secure", args.secure), ("--transport inproc", args.transport != "zenoh"),
                                (f"--clock {args.clock}", args.clock != "lockstep")) if v]
        if given:
            parser.error(f"{', '.join(given)}: not with --hosts (a lock-step run over the hosts' routers)")
    if args.join is not None:
        from agents.protocol import validate_run_id

        try:
            validate_run_id(args.join)
        except ValueError as e:
            parser.error(f"--join: {e}")
    for flag, value in (("--listen", args.listen), ("--connect", args.connect)):
        if value is not None and args.transport == "zenoh":
            from agents.zenoh_io import check_endpoint

            problem = check_endpoint(value, listen=flag == "--listen")
            if problem:
                parser.error(f"{flag}: {problem}")
    problem = workers_problem(args.workers, args.transport, args.clock)
    if problem:
        parser.error(problem)
    if args.transport == "inproc":
        given = [o for o, v in (("--listen", args.listen), ("--connect", args.connect),
                                ("--spawn", args.spawn != "all"), ("--secure", args.secure),
                                ("--barrier-timeout", args.barrier_timeout is not None)) if v]
        if given:
            parser.error(f"{', '.join(given)}: only with --transport zenoh")

    # The scenario first: every error in it is reported before anything starts.
    from dpmtl_core import scenario as scenario_mod

    try:
        sc = scenario_mod.load(args.scenario, steps=args.steps, seed=args.seed)
        changes = dict(_setting(text) for text in args.changes)
        if args.period is not None:
            changes["run.period_s"] = args.period
        if changes:
            sc = sc.with_values(changes)
    except ValueError as e:   # a ScenarioError (one line per error), or a --set the scenario has no key for
        for error in getattr(e, "errors", (str(e),)):   # each "file: key: reason" (a formula's caret below it)
            err(f"error: {error}")
        return EXIT_USAGE
    if isinstance(args.spawn, frozenset):
        unknown = sorted(args.spawn - {a.id for a in sc.agents})
        if unknown:
            parser.error(f"--spawn: no agent {', '.join(map(str, unknown))} in {sc.name} (ids 1..{sc.n})")
    problem = _check_ros2(args, sc)
    if problem:
        parser.error(problem)
    mesh = None
    if args.hosts is not None:
        from agents import hosts

        try:
            plan = hosts.load(args.hosts, sc.n)
            mesh = (plan, plan.here(args.host), _forwarded(args))
        except hosts.HostsError as e:
            err(f"error: {e}")
            return EXIT_USAGE
    opts = RunOptions(scenario=args.scenario, transport=args.transport, clock=args.clock, out=args.out,
                      spawn=args.spawn, listen=args.listen, connect=args.connect, secure=args.secure,
                      start_in=args.start_in, remote_timeout=args.remote_timeout, changes=bool(args.changes),
                      mesh=mesh, join=args.join, barrier_timeout=args.barrier_timeout,
                      connect_timeout=args.connect_timeout, foxglove=args.foxglove,
                      ros2_bridge=args.ros2_bridge, ros2_pose=tuple(args.ros2_pose), workers=args.workers)
    return execute(sc, opts)[0]


def workers_problem(workers: int, transport: str, clock: str) -> str | None:
    """What is wrong with ``--workers`` (one line), or None: more than one only for the
    lock-step simulator in process."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        return f"--workers: must be an integer >= 1, got {workers!r}"
    if workers > 1 and (transport != "inproc" or clock != "lockstep"):
        return (f"--workers {workers}: only with --transport inproc --clock lockstep (the lock-step "
                f"simulator's agents on worker processes), not --transport {transport} --clock {clock}")
    return None


def _forwarded(args: argparse.Namespace) -> list[str]:
    """The flags every host of a mesh runs with (:func:`agents.hosts.member_command`)."""
    out = ["--scenario", args.scenario, "--hosts", str(args.hosts)]
    out += ["--steps", str(args.steps)] if args.steps is not None else []
    out += ["--seed", str(args.seed)] if args.seed is not None else []
    for text in args.changes:
        out += ["--set", text]
    return out + (["--barrier-timeout", repr(args.barrier_timeout)] if args.barrier_timeout is not None else [])


@dataclass(frozen=True)
class RunOptions:
    """How a run is carried out, besides its scenario: what ``python launch.py`` takes from its
    flags and :func:`agents.run` from its arguments (README, "The command line").

    ``scenario``: the name or path the agent processes load (a path to the resolved scenario when
    it was changed: ``changes``); ``spawn``: ``"all"``, ``"none"`` or the ids started here;
    ``ros2_pose``: (agent, topic) pairs; the rest as the flags of the same names."""

    scenario: str
    transport: str = "zenoh"
    clock: str = "lockstep"
    out: Path = Path("runs")
    spawn: str | frozenset[int] = "all"
    listen: str | None = None
    connect: str | None = None
    secure: bool = False
    start_in: float | None = None
    remote_timeout: float | None = None
    changes: bool = False
    #: ``--hosts``: (the :class:`agents.hosts.Mesh`, this host's entry, the flags every host runs with)
    mesh: tuple[Any, Any, list[str]] | None = None
    join: str | None = None
    barrier_timeout: float | None = None
    connect_timeout: float | None = None
    foxglove: int | None = None
    ros2_bridge: int | None = None
    ros2_pose: tuple[tuple[int, str], ...] = ()
    workers: int = 1


def execute(sc: Scenario, opts: RunOptions) -> tuple[int, Path]:
    """Run ``sc`` as ``opts`` say, record it into ``opts.out/<run id>/`` and print its table: the
    exit status (:mod:`agents.exits`) and the run directory. Signals stop it as they stop the
    command line (the handlers are installed only in the main thread)."""
    # Tasks the initial states already rule out: a warning, not a refusal (README, "Infeasible tasks, explained").
    for warning in initial_warnings(sc):
        err(f"warning: {warning}")
    run_id = opts.join or make_run_id(sc.name)
    run_dir = Path(opts.out) / run_id
    signals = Signals()
    main_thread = threading.current_thread() is threading.main_thread()
    view = None
    if opts.foxglove is not None:   # before anything starts (README, "Watching a run")
        from agents.live_view import LiveView, MissingExtra

        try:
            # the in-process simulator holds every agent's plan: the view shows them there
            plans = opts.transport == "inproc" and opts.clock == "lockstep" and opts.workers == 1
            view = LiveView(sc.resolved(), opts.foxglove, plans=plans)
        except MissingExtra as e:
            err(f"error: {e}")
            return EXIT_USAGE, run_dir
        except RuntimeError as e:
            err(f"error: --foxglove: cannot serve on 127.0.0.1:{opts.foxglove}: {str(e).split(': ', 1)[-1]}")
            return EXIT_FAILED, run_dir
        err(f"foxglove: live view on {view.url} (Foxglove: Open connection, Foxglove WebSocket)")
    if main_thread:
        signals.install()
    try:
        if opts.transport == "inproc":
            return _run_inproc(sc, run_dir, signals, opts.clock, view, opts.workers), run_dir
        return _run_zenoh(sc, opts, run_id, run_dir, signals, view), run_dir
    except Stopped as e:  # after the run was recorded (drawing, printing) or before it began
        err(f"{e}: stopped")
        return e.status, run_dir
    finally:
        if main_thread:
            signals.restore()
        if view is not None:
            view.close()


def _setting(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--set``, the value read as TOML (a bare word is a string)."""
    from dpmtl_core.sweep import toml_value

    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise ValueError(f"--set {text!r}: expected KEY=VALUE")
    return key.strip(), toml_value(value.strip())


LATEST = "latest"
#: ``--clock wall``: how long after the commands are printed step 0 is due when agents run on other hosts.
DEFAULT_REMOTE_START_IN_S = 30.0
#: ``--clock wall``, every agent on this host: step 0 is due this long plus this long per agent after
#: the agents are started.
LOCAL_START_IN_S, PER_AGENT_START_IN_S = 3.0, 0.5
#: The scenario with the ``--set`` values, written into the run directory for the agent processes.
SET_SCENARIO = "scenario-set.json"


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
    """The run's :class:`~dpmtl_core.setup.Setup` (gossip design and ρ), computed once here
    for every agent; None (after saying why) if it cannot be computed."""
    from dpmtl_core.setup import Setup

    try:
        return Setup.of(sc)
    except (RuntimeError, ValueError) as e:
        err(f"cannot compute the run's gossip design and error bound: {e}")
        return None


def _run_inproc(sc: Scenario, run_dir: Path, signals: Signals, clock: str = "lockstep", view: Any = None,
                workers: int = 1) -> int:
    from agents.protocol import ProtocolContext
    from agents.runlog import RunLogWriter, setup_header, write_summary
    from dpmtl_core import freesim, sim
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
        if view is not None:
            view.step(t, step)

    start = time.perf_counter()
    stopped: Stopped | None = None
    failure: Exception | None = None
    result = None
    progress.begin()
    try:
        try:
            with StdoutToStderr():
                if clock == "virtual":
                    result = freesim.simulate_free(sc, on_step=on_step, setup=setup)
                elif workers > 1:
                    from agents.pool import simulate_pool

                    result = simulate_pool(sc, workers, on_step=on_step, setup=setup)
                else:
                    result = sim.simulate(sc, on_step=on_step, setup=setup, on_core=None if view is None else
                                          lambda core: view.plan(core.id, core.plan.states))
            for ev in result.events:
                writer.append_event(ev)
                if view is not None:
                    view.event(ev)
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
        summary = summarize(sc, records, (), None, wall_s=time.perf_counter() - start, clock=clock)
        summary["messages"] = {}
    reason = (str(stopped) if stopped else None) or (f"error: {type(failure).__name__}" if failure else None)
    write_summary(run_dir, _extras(summary, sc, run_dir.name, "inproc", reason))
    status = finish(run_dir)
    done = summary["steps"]
    if stopped is not None:
        err(f"{stopped}: stopped after {done} of {sc.steps} steps; what was recorded is in {run_dir}{os.sep}")
        return stopped.status
    if failure is not None:
        err(f"the run failed after {done} of {sc.steps} steps: {type(failure).__name__}: {failure}")
        err(f"what was recorded is in {run_dir}{os.sep}")
        return EXIT_FAILED
    return status


# ------------------------------------------------------------------------------------ zenoh

def agent_command(agent: int, scenario_arg: str, run_id: str, connect: str, steps: int | None = None,
                  seed: int | None = None, python: str = sys.executable,
                  credentials: str | os.PathLike[str] | None = None,
                  wall: tuple[float, float, str | os.PathLike[str]] | None = None,
                  ros2: tuple[int, str | None] | None = None) -> list[str]:
    """The command line of one agent process (``python -m agents``, :mod:`agents.__main__`): the one
    builder of it, for the launcher, the bench and the tests. ``steps``, ``seed``: the run's (left
    to the scenario if None); ``credentials``: its credential file, secure profile; ``wall``:
    (T0, period, plant file) of a free-running agent, ``--clock wall``; ``ros2``: (ROS domain,
    pose topic or None) with ``--ros2-bridge``. More options (e.g.
    ``--barrier-timeout``) are appended by the caller."""
    cmd = [python, "-m", "agents", "--id", str(agent), "--scenario", str(scenario_arg), "--run-id", run_id,
           "--connect", connect]
    cmd += ["--steps", str(steps)] if steps is not None else []
    cmd += ["--seed", str(seed)] if seed is not None else []
    if wall is not None:
        start_at, period, plant = wall
        cmd += ["--clock", "wall", "--start-at", repr(start_at), "--period", repr(period), "--plant", str(plant)]
    if ros2 is not None:
        cmd += ["--ros2-bridge", str(ros2[0])] + (["--ros2-pose", ros2[1]] if ros2[1] is not None else [])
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


class _Failed(Exception):
    """A step of a run over Zenoh could not be done: the message for stderr (exit status 1)."""


@dataclass
class _ZenohRun:
    """One run over Zenoh, built up in steps (router, recorder, agents), supervised, and always
    closed, whatever happened."""

    sc: Scenario
    args: RunOptions
    run_id: str
    run_dir: Path
    signals: Signals
    router: Any = None
    secure: Any = None  # the run's logins (agents.security.SecureRun) with --secure
    rec: Any = None
    progress: Progress | None = None
    exits: dict[int, int] = field(default_factory=dict)   # agent -> its exit status, once ended
    started_agents: bool = False
    start_at: float | None = None   # --clock wall: when step 0 is due (time.time())
    view: Any = None   # --foxglove: the live view the recorder shows every step and event

    def wall(self, agent: int, here: bool = True) -> tuple[float, float, str] | None:
        """The free-running flags of ``agent`` (None in a lock-step run); a remote agent keeps its
        plant file in its own working directory."""
        if self.args.clock != "wall":
            return None
        if self.start_at is None:
            n_here = self.sc.n if self.args.spawn == "all" else 0 if self.args.spawn == "none" else len(self.args.spawn)
            default = (LOCAL_START_IN_S + PER_AGENT_START_IN_S * n_here if n_here == self.sc.n
                       else DEFAULT_REMOTE_START_IN_S)  # someone types
            start_in = self.args.start_in if self.args.start_in is not None else default
            self.start_at = round(time.time() + start_in, 3)
        plant = self.run_dir / f"plant-{agent}.json" if here else f"plant-{self.run_id}-{agent}.json"
        return self.start_at, self.sc.period_s, str(plant)

    def ros2(self, agent: int) -> tuple[int, str | None] | None:
        """The ROS 2 flags of ``agent`` (None without ``--ros2-bridge``)."""
        if self.args.ros2_bridge is None:
            return None
        return self.args.ros2_bridge, dict(self.args.ros2_pose).get(agent)

    def __post_init__(self) -> None:
        self.children = Children(self.signals)

    def agent_flags(self) -> list[str]:
        """The agents' options that the launcher passes on (``--barrier-timeout``)."""
        bt = self.args.barrier_timeout
        return [] if bt is None else ["--barrier-timeout", repr(bt)]

    def open_router(self) -> tuple[str, str]:
        """The router's endpoint and the one this host's clients use: ``--connect``'s, or those of
        an embedded router (the secure profile's with ``--secure``)."""
        import zenoh

        from agents import zenoh_io

        args = self.args
        if args.connect:
            return args.connect, args.connect
        listen = args.mesh[1].listen if args.mesh else args.listen
        try:
            with self.signals.held():
                if args.mesh:   # this host's router of the mesh: connected to every other host's
                    peers = args.mesh[0].peers(args.mesh[1])
                    self.router, endpoint = zenoh_io.open_router(
                        listen, config=lambda at: zenoh_io.router_config(at, peers=peers))
                elif args.secure:
                    from agents import security

                    tls = args.listen is not None and args.listen.startswith("tls/")
                    hosts = (security.tls_hosts(args.listen, zenoh_io.reachable_endpoint(args.listen))
                             if tls else None)
                    self.secure = security.make_secure_run(self.run_dir, self.run_id, self.sc.n, tls_hosts=hosts)
                    self.router, endpoint = security.open_secure_router(self.secure, args.listen)
                    err(security.describe(self.secure))
                else:
                    self.router, endpoint = zenoh_io.open_router(args.listen)
        except (zenoh.ZError, ValueError, OSError) as e:
            if self.secure is not None:
                shutil.rmtree(self.run_dir, ignore_errors=True)  # only the logins were written
            log.debug("opening the router on %s: %s", listen, e)
            raise _Failed(f"error: cannot listen on {listen or 'a loopback port'}: "
                          f"{zenoh_io.error_reason(e)}") from None
        err(f"router: listening on {endpoint}")
        return endpoint, zenoh_io.local_endpoint(endpoint)

    def start_recorder(self, local: str, setup: Any) -> None:
        """Start the recorder (it serves ``setup`` to every agent) and show the progress bar."""
        import zenoh

        from agents import zenoh_io
        from agents.agent import DEFAULT_BARRIER_TIMEOUT_S
        from agents.recorder import Recorder

        progress = self.progress = Progress(self.sc.steps)
        # --connect: a router started a moment after the launcher is retried, until the time-out
        # counted from this process's start (an embedded router is up already: one attempt).
        timeout = self.args.connect_timeout
        timeout = DEFAULT_BARRIER_TIMEOUT_S if timeout is None else timeout
        retry = max(timeout - zenoh_io.process_age(), 0.0) if self.args.connect else 0.0
        try:
            with self.signals.held():
                self.rec = Recorder(self.sc, self.run_id, local, self.run_dir,
                                    on_step=lambda t, records: progress.update(t + 1),
                                    credentials=self.secure.recorder if self.secure else None,
                                    setup=setup, clock=self.args.clock, connect_timeout=retry,
                                    connect_stop=lambda: self.signals.received is not None, view=self.view).start()
        except (zenoh.ZError, ValueError, OSError) as e:
            shutil.rmtree(self.run_dir, ignore_errors=True)  # nothing was recorded
            if self.signals.received is not None:    # Ctrl-C while the router was retried
                raise Stopped(self.signals.received) from None
            log.debug("the recorder connecting to %s: %s", local, e)
            tried = f" (retried for {timeout:g} s from the start: --connect-timeout)" if self.args.connect else ""
            raise _Failed(f"error: cannot connect to the router at {local}: {zenoh_io.error_reason(e)}{tried}") from None
        _link_latest(self.run_dir)
        err(f"run {self.run_id}: recording into {self.run_dir}{os.sep}")

    def wait_for_remote(self, remote: list[int], endpoint: str) -> None:
        """Print the command of each agent to start on another host; wait until all are connected."""
        from agents import zenoh_io
        from agents.agent import DEFAULT_BARRIER_TIMEOUT_S

        reach, secure = zenoh_io.reachable_endpoint(endpoint), self.secure
        waits = self.args.barrier_timeout or DEFAULT_BARRIER_TIMEOUT_S
        if self.args.mesh:   # one command per host: its router and its agents
            from agents.hosts import member_command

            mesh, here, forward = self.args.mesh
            err(f"host {here.name}: this host; run these on the other hosts, within {waits:g} s of each other "
                f"(an agent waits that long for its neighbours); this run waits for their agents:")
            for host in mesh.hosts:
                if host is not here:
                    err(f"  host {host.name}: {_quote(member_command(host, self.run_id, forward))}")
        elif self.args.clock == "wall":
            start_at = self.wall(remote[0], here=False)[0]
            err(f"start these agents on their hosts before step 0 is due, in {start_at - time.time():.0f} s "
                f"(--start-in; steps before an agent is up count as missed); this run waits for them:")
        else:
            err(f"start these agents on their hosts, within {waits:g} s of each other "
                f"(an agent waits that long for its neighbours); this run waits for them:")
        # with --set, the scenario the agents must load is the run's scenario-set.json
        scenario_arg = SET_SCENARIO if self.args.changes else self.args.scenario
        for i in remote if not self.args.mesh else ():
            cred = secure.agent_credentials(i) if secure else None
            cmd = agent_command(i, scenario_arg, self.run_id, reach, self.sc.steps, self.sc.seed,
                                python="python", credentials=cred, wall=self.wall(i, here=False),
                                ros2=self.ros2(i)) + self.agent_flags()
            err(f"  agent {i}: {_quote(cmd)}")
            if self.args.changes:
                err(f"    (copy {self.run_dir / SET_SCENARIO} to that host first, into its working directory)")
            if cred is not None:
                files = [cred] + ([secure.ca_certificate, *secure.certificate(f"agent{i}")] if secure.tls else [])
                err(f"    (copy {', '.join(map(str, files))} to that host first, into one directory, "
                    f"keeping them private: chmod 600)")
        waiting = set(remote)
        timeout = self.args.remote_timeout or DEFAULT_REMOTE_TIMEOUT_S
        deadline = time.monotonic() + timeout
        while waiting:
            if time.monotonic() >= deadline:
                raise _Failed(f"error: agent {', '.join(map(str, sorted(waiting)))} did not connect within "
                              f"{timeout:g} s (--remote-timeout); nothing was run")
            self.rec.wait(0.2)
            up = waiting & self.rec.alive
            for i in sorted(up) if not self.args.mesh else ():
                err(f"agent {i}: connected")
            for host in self.args.mesh[0].hosts if self.args.mesh else ():
                if up & set(host.agents) and not (waiting - up) & set(host.agents):
                    err(f"host {host.name}: its {len(host.agents)} agents are connected")
            waiting -= up

    def start_local(self, spawn: list[int], scenario_arg: str, local: str) -> None:
        """Start this host's agent processes."""
        for i in spawn:
            cmd = agent_command(i, scenario_arg, self.run_id, local, self.sc.steps, self.sc.seed,
                                credentials=self.secure.agent_credentials(i) if self.secure else None,
                                wall=self.wall(i), ros2=self.ros2(i)) + self.agent_flags()
            with self.signals.held():  # a started process is always in `children`, to be stopped
                self.children.start(i, cmd, self.run_dir / f"agent-{i}.log")
            self.started_agents = True

    def member(self) -> int:
        """``--join``: this host's part of a mesh run (its router is open): start its agents, wait
        until they have exited and the run's recorder (on another host) has closed, so the router
        routes for the mesh to the end; the exit status (1 if an agent failed)."""
        import zenoh

        from agents import protocol

        host = self.args.mesh[1].name
        gone = threading.Event()   # the recorder's token went away (its DELETE)
        recorder = protocol.recorder_alive_key(self.run_id)
        with self.signals.held():
            watch = self.router.liveliness().declare_subscriber(
                recorder, lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)
        try:
            while not self.children.wait(0.2):
                pass
            self._note_exits(tell_recorder=False)
            # declared before this query: a token found now is seen going
            if any(True for _ in self.router.liveliness().get(recorder, timeout=2.0)):
                err(f"host {host}: its agents have exited; waiting for the run's recorder to close")
                while not gone.wait(0.5):
                    pass
        finally:
            watch.undeclare()
        for i, code in sorted(self.failures.items()):
            err(f"agent {i} exited with status {code}; the end of {self.children.logs[i]}:")
            print(_tail(self.children.logs[i]), file=sys.stderr)
        err(f"host {host}: done ({len(self.children.procs) - len(self.failures)} of {len(self.children.procs)} "
            "agents exited with status 0)")
        return EXIT_FAILED if self.failures else EXIT_OK

    def supervise(self) -> None:
        """Wait for the run's end, telling the recorder about agent processes that exit."""
        assert self.progress is not None and self.rec is not None
        self.progress.begin()
        while not self.rec.wait(0.2):
            self._note_exits(tell_recorder=True)
        self.children.wait(GRACE_S)  # after its end event an agent only syncs with the recorder and closes
        self._note_exits(tell_recorder=False)
        # An agent that exited with status 0 had published its end event: under load the recorder
        # may have counted it gone before that came. Wait for it, and for the agents of other
        # hosts, whose exit this process cannot see, until each has ended or been silent for a lease.
        remote = set(self.rec.agents) - set(self.children.procs)
        self.rec.wait_for_ends(remote | {i for i, status in self.exits.items() if status == 0})

    def _note_exits(self, tell_recorder: bool) -> None:
        for i, status in self.children.exited().items():
            self.exits[i] = status
            if tell_recorder:
                self.rec.agent_exited(i, status)

    @property
    def failures(self) -> dict[int, int]:
        """Agent -> its non-zero exit status."""
        return {i: status for i, status in self.exits.items() if status != 0}

    def close(self) -> tuple[dict[str, Any] | None, str | None]:
        """Stop the agents, close the recorder and the router, remove the logins; returns the
        recorder's summary (None if it never started) and why closing failed, if it did."""
        self.signals.shield()  # from here on a signal only hurries: the clean-up runs to its end
        self.children.stop()
        summary = failure = None
        if self.rec is not None:
            try:
                summary = self.rec.close()  # records what arrived until now (it may report steps)
            except Exception as e:
                failure = f"the recorder failed to close: {type(e).__name__}: {e}"
        if self.progress is not None:
            self.progress.close()
        if self.router is not None:
            try:
                self.router.close()
            except Exception:
                pass
        if self.secure is not None:  # the logins are worthless once the router is closed: remove them
            shutil.rmtree(self.secure.directory, ignore_errors=True)
        return summary, failure

    def conclude(self, summary: dict[str, Any], stopped: Stopped | None, failure: str | None) -> int:
        """Write ``summary.json``, print the table and what went wrong; the exit status."""
        from agents.runlog import write_summary

        sc, run_dir = self.sc, self.run_dir
        reason = (str(stopped) if stopped else None) or (f"error: {failure}" if failure else None) \
            or (f"agent {', '.join(map(str, sorted(self.failures)))} failed" if self.failures else None)
        write_summary(run_dir, {**_extras(summary, sc, self.run_id, "zenoh", reason),
                                "profile": "secure" if self.secure is not None else "default",
                                **({"hosts": {h.name: list(h.agents) for h in self.args.mesh[0].hosts}}
                                   if self.args.mesh else {})})
        status = finish(run_dir)
        for i, code in sorted(self.failures.items()):
            err(f"agent {i} exited with status {code}; the end of {self.children.logs[i]}:")
            print(_tail(self.children.logs[i]), file=sys.stderr)
        done = summary.get("steps", 0)
        if stopped is not None:
            err(f"{stopped}: stopped after {done} of {sc.steps} steps; "
                f"{'every agent process was stopped; ' if self.started_agents else ''}"
                f"what was recorded is in {run_dir}{os.sep}")
            return stopped.status
        if failure is not None:
            err(f"the run failed after {done} of {sc.steps} steps: {failure}")
            return EXIT_FAILED
        return EXIT_FAILED if self.failures else status


def _run_zenoh(sc: Scenario, args: RunOptions, run_id: str, run_dir: Path,
               signals: Signals, view: Any = None) -> int:
    """A run over Zenoh: the router, the recorder, the agents here and elsewhere, to the end."""
    try:
        import zenoh  # noqa: F401

        import agents.recorder  # noqa: F401
    except ImportError as e:
        err(f"the Zenoh runtime is not available ({e}); use --transport inproc")
        return EXIT_FAILED
    ids = [a.id for a in sc.agents]
    spawn = ids if args.spawn == "all" else [] if args.spawn == "none" else sorted(args.spawn)
    if args.mesh:
        spawn = sorted(args.mesh[1].agents)
    remote = [i for i in ids if i not in spawn]
    scenario_arg = args.scenario
    if Path(scenario_arg).is_file():
        scenario_arg = str(Path(scenario_arg).resolve())
    if args.changes:   # the agents load the scenario with the --set values from this file
        from agents.runlog import atomic

        run_dir.mkdir(parents=True, exist_ok=True)
        path = (run_dir / SET_SCENARIO).resolve()
        with atomic(path) as tmp:
            tmp.write_text(json.dumps(sc.resolved()), encoding="utf-8")
        scenario_arg = str(path)

    run = _ZenohRun(sc, args, run_id, run_dir, signals, view=view)
    stopped: Stopped | None = None
    failure: str | None = None
    try:
        try:
            endpoint, local = run.open_router()  # first: a port in use is said before the SDP runs
            if args.join:   # a mesh host without the recorder: its router and agents
                run_dir.mkdir(parents=True, exist_ok=True)
                err(f"run {run_id}: host {args.mesh[1].name}: the agents' logs go into {run_dir}{os.sep}")
                run.start_local(spawn, scenario_arg, local)
                return run.member()
            setup = _run_setup(sc)  # once, for every agent on every host: the recorder serves it
            if setup is None:
                return EXIT_FAILED
            run.start_recorder(local, setup)
            if remote:
                run.wait_for_remote(remote, endpoint)
            run.start_local(spawn, scenario_arg, local)
            run.supervise()
        except _Failed as e:  # before anything was recorded
            err(str(e))
            return EXIT_FAILED
        except Stopped as e:
            stopped = e
        except Exception as e:  # keep what was recorded, then report the error
            failure = f"{type(e).__name__}: {e}"
    finally:
        summary, close_failure = run.close()
    failure = failure or close_failure
    if stopped is None and signals.received is not None:
        stopped = Stopped(signals.received)
    if summary is None:
        if failure:
            err(f"the run failed: {failure}")
        return stopped.status if stopped else EXIT_FAILED
    return run.conclude(summary, stopped, failure)
