"""``python -m agents``: one agent process of a run (see :mod:`agents.agent`).

    python -m agents --id I --scenario S --run-id R --connect ENDPOINT
                     [--steps N] [--seed N] [--config FILE] [--credentials FILE]
                     [--barrier-timeout S] [--lease-ms MS] [--setup served|compute]
                     [--clock lockstep|wall --start-at T0 --plant FILE [--period S] [--rejoin]]
                     [--ros2-bridge DOMAIN [--ros2-pose TOPIC]] [--log-level LEVEL]

``--scenario`` is a shipped scenario name (``case_study``, ...) or a ``.toml``/``.json`` file;
``--steps`` and ``--seed`` override the scenario's run length and root seed (every agent of a run
must be given the same). ``--connect`` is the router's endpoint, e.g. ``tcp/127.0.0.1:7447``.
``--config`` is a Zenoh client config (JSON5) to use instead of ``broker_config/agent.json5``,
e.g. one with credentials for the secure profile. ``--credentials`` is the agent's credential
file of a secure run (one ``user:password`` line, mode 0600; see ``agents/security.py``).
``--barrier-timeout`` (s, default :data:`agents.agent.DEFAULT_BARRIER_TIMEOUT_S`) is how long the
agent waits for the recorder and its neighbours at the start, and (plus the controller's time
limit and the gossip time-out, counted from the neighbour's last message) for a neighbour's output
of a step, before it carries on without them: see :mod:`agents.agent`; with ``--clock wall``, only
for the recorder and the setup; a router that does not answer yet is retried until that long after
the process started (:func:`agents.zenoh_io.open_client`). ``--lease-ms`` (default :data:`agents.zenoh_io.DEFAULT_LEASE_MS`,
read from ``broker_config/router.json5``) is the Zenoh lease. The command line the launcher runs is
built by :func:`agents.launcher.agent_command`.
``--setup`` (default ``served``): use the gossip design and error bound the run's recorder serves
(computed once by the launcher; the agent computes its own only if none is served in time), or
``compute`` them here and stop if they differ from the served ones (see :mod:`agents.agent`).

``--clock wall`` runs the agent free-running on the host's clock (:mod:`agents.free_agent`):
step k is due at ``T0 + k·period`` (``--start-at T0`` in seconds since the epoch, as
``time.time()``; ``--period`` overrides the scenario's ``run.period_s``); after every step the
plant's state is written to ``--plant FILE``, and ``--rejoin`` restarts a killed agent from it.
``--setup compute`` is for lock-step agents only: a free-running agent always uses the served setup,
so ``--clock wall --setup compute`` is refused.
``--ros2-bridge DOMAIN`` (lock-step only; the ``ros2`` extra) also publishes the agent's outputs
as a ROS 2 topic in rmw_zenoh's format in that ROS domain, and ``--ros2-pose TOPIC`` takes the
agent's state at every step from a robot's pose on TOPIC (:mod:`agents.ros2`, :mod:`agents.agent`).
Exit status (:mod:`agents.exits`): 0 after the last step; 1 when the run failed (no router, no
recorder, an internal error); 2 for a bad command line or scenario (a bad ``--connect`` endpoint
too), reported on one line before Zenoh is opened; 130 after SIGINT, 143 after SIGTERM (a clean-up
after SIGTERM that takes longer than :data:`agents.supervise.CLEANUP_DEADLINE_S` is ended by the
kernel's SIGALRM). Started by the launcher, the process ends with it
(:func:`agents.supervise.die_with_parent`).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
from pathlib import Path
from typing import NoReturn

from agents.exits import EXIT_INTERRUPTED, EXIT_USAGE

PROG = "python -m agents"


class _Usage(Exception):
    """A bad command line or scenario: one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not argparse's usage + error
        raise _Usage(message)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _natural(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _instant(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite time in seconds since the epoch, got {text}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


def _jump(text: str) -> tuple[int, float]:
    step, sep, by = text.partition(":")
    try:
        k, s = int(step), float(by)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected STEP:SECONDS, got {text!r}") from None
    if not sep or k < 0 or not math.isfinite(s):
        raise argparse.ArgumentTypeError(f"expected STEP:SECONDS with STEP >= 0 and finite SECONDS, got {text!r}")
    return k, s


#: The clocks of an agent process (``--clock``): lock-step (:mod:`agents.agent`) and the host's wall
#: clock (:mod:`agents.free_agent`); the first is the default. (Kept here, where nothing heavy is
#: imported: the launcher's ``--clock`` is built from it.)
CLOCKS = ("lockstep", "wall")
#: The levels of ``--log-level``.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def parser() -> argparse.ArgumentParser:
    """The command line of an agent process. Defaults and choices come from where they are declared:
    the runtime (:mod:`agents.agent`, :mod:`agents.zenoh_io`) and the controller."""
    from agents.agent import DEFAULT_BARRIER_TIMEOUT_S, SETUP_MODES
    from agents.zenoh_io import DEFAULT_LEASE_MS
    from dpmtl_core.controller import STRATEGIES

    p = _Parser(prog=PROG, description="One dpmtl agent process: a Zenoh client of the run's router.")
    p.add_argument("--id", type=_positive_int, required=True, help="agent id (1..n)")
    p.add_argument("--scenario", required=True, help="shipped scenario name or scenario file (.toml, .json)")
    p.add_argument("--run-id", required=True, help="run id (1-64 of A-Z a-z 0-9 _ -), the same for every agent")
    p.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--steps", type=_positive_int, help="run length (overrides the scenario)")
    p.add_argument("--seed", type=_natural, help="root seed (overrides the scenario)")
    p.add_argument("--config", type=Path, help="Zenoh client config (JSON5) instead of broker_config/agent.json5")
    p.add_argument("--credentials", type=Path, metavar="FILE",
                   help="credential file (user:password, mode 0600) of a secure run (launch.py --secure)")
    p.add_argument("--barrier-timeout", type=_seconds, default=None, metavar="S",
                   help="seconds to wait for the router (counted from the process's start), the recorder, "
                        f"neighbours and their outputs (default {DEFAULT_BARRIER_TIMEOUT_S:g})")
    p.add_argument("--lease-ms", type=_positive_int, default=None, metavar="MS",
                   help=f"Zenoh lease in ms (default {DEFAULT_LEASE_MS})")
    p.add_argument("--setup", choices=SETUP_MODES, default=SETUP_MODES[0],
                   help="served: use the gossip design and error bound the recorder serves (default); "
                        "compute: compute them here and stop if they differ from the served ones")
    p.add_argument("--strategy", choices=STRATEGIES, default=STRATEGIES[0],
                   help=f"how the controller solves a step (default {STRATEGIES[0]}; baseline: a MILP every "
                        "round, for the bench)")
    p.add_argument("--clock", choices=CLOCKS, default=CLOCKS[0],
                   help="lockstep (default): wait for the neighbours every step; wall: free-running on "
                        "the host's clock (needs --start-at and --plant)")
    p.add_argument("--start-at", type=_instant, metavar="T0", help="--clock wall: when step 0 is due (time.time())")
    p.add_argument("--period", type=_seconds, metavar="S", help="--clock wall: the period (overrides run.period_s)")
    p.add_argument("--plant", type=Path, metavar="FILE", help="--clock wall: where the plant's state is kept")
    p.add_argument("--rejoin", action="store_true", help="--clock wall: restart from the plant file's state")
    p.add_argument("--test-clock-jump", type=_jump, metavar="K:S",
                   help="--clock wall, for tests and the fault bench only: from when step K is due, this "
                        "agent's clock reads S seconds later (earlier if S < 0), a simulated wall-clock jump")
    p.add_argument("--ros2-bridge", type=_natural, metavar="DOMAIN",
                   help="also publish the outputs as a ROS 2 topic (rmw_zenoh's format) in ROS domain DOMAIN")
    p.add_argument("--ros2-pose", metavar="TOPIC",
                   help="with --ros2-bridge: take this agent's state from a robot's pose on TOPIC "
                        "(geometry_msgs/PoseStamped or PointStamped)")
    p.add_argument("--log-level", default="INFO", choices=LOG_LEVELS,
                   help="logging level on stderr (default INFO)")
    return p


def _check_ros2(args: argparse.Namespace, dim: int) -> None:
    """The ROS 2 flags against the clock, the scenario and what is installed; _Usage if they do not fit."""
    from agents import ros2

    if args.clock != "lockstep":
        raise _Usage("--ros2-bridge: only with --clock lockstep")
    problem = ros2.flag_problem(args.ros2_bridge, dim, [args.ros2_pose] if args.ros2_pose is not None else [])
    if problem:
        raise _Usage(problem)


def _sigterm(signum: int, frame: object) -> NoReturn:
    # The parent-death signal (die_with_parent) comes once per thread that inherited it: ignore the
    # later ones, or one arriving after the interpreter restored the default would end us with -15.
    signal.signal(signum, signal.SIG_IGN)
    from agents.supervise import CLEANUP_DEADLINE_S, end_within

    end_within(CLEANUP_DEADLINE_S)   # the clean-up below (the session's close) cannot hang
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    from agents.supervise import die_with_parent

    die_with_parent()   # started by the launcher: end with it (SIGTERM), even if it is SIGKILLed
    try:
        args = parser().parse_args(argv)
        from agents import protocol

        try:
            protocol.validate_run_id(args.run_id)
        except ValueError as e:
            raise _Usage(str(e)) from None
        if not args.connect.strip():
            raise _Usage("--connect: an endpoint is required, e.g. tcp/127.0.0.1:7447")
        from agents.zenoh_io import check_endpoint

        problem = check_endpoint(args.connect)
        if problem:
            raise _Usage(f"--connect: {problem}")
        if args.config is not None and not args.config.is_file():
            raise _Usage(f"--config: {args.config}: no such file")
        from dpmtl_core.scenario import ScenarioError, load

        try:
            sc = load(args.scenario, steps=args.steps, seed=args.seed)
        except ScenarioError as e:
            raise _Usage(f"scenario: {e}") from None
        if args.id > sc.n:
            raise _Usage(f"--id: scenario {sc.name} has agents 1..{sc.n}, got {args.id}")
        wall_only = [f for f, v in (("--start-at", args.start_at), ("--period", args.period),
                                    ("--plant", args.plant), ("--rejoin", args.rejoin or None),
                                    ("--test-clock-jump", args.test_clock_jump)) if v is not None]
        if args.clock == "lockstep" and wall_only:
            raise _Usage(f"{', '.join(wall_only)}: only with --clock wall")
        if args.clock == "wall" and args.setup != "served":
            raise _Usage(f"--setup {args.setup}: only with --clock lockstep (a free-running agent uses the "
                         "setup the recorder serves)")
        if args.ros2_pose is not None and args.ros2_bridge is None:
            raise _Usage("--ros2-pose: only with --ros2-bridge DOMAIN")
        if args.ros2_bridge is not None:
            _check_ros2(args, sc.dim)
        if args.clock == "wall":
            if args.start_at is None or args.plant is None:
                raise _Usage("--clock wall needs --start-at T0 and --plant FILE")
            if args.rejoin and not args.plant.is_file():
                raise _Usage(f"--rejoin: {args.plant}: no such file (the plant of the killed agent)")
            if args.rejoin:
                import json

                from dpmtl_core.freerun import Plant
                try:
                    rejoin = Plant.from_wire(json.loads(args.plant.read_text(encoding="utf-8")), sc)
                except (OSError, UnicodeDecodeError, ValueError) as e:   # JSONDecodeError is a ValueError
                    raise _Usage(f"--rejoin: {args.plant}: {e}") from None
            if args.period is not None:
                sc = sc.with_values({"run.period_s": args.period})
        from agents import agent, zenoh_io

        lease_ms = args.lease_ms or zenoh_io.DEFAULT_LEASE_MS
        barrier_timeout = agent.DEFAULT_BARRIER_TIMEOUT_S if args.barrier_timeout is None else args.barrier_timeout
        try:  # checks the endpoint and the config file; nothing is opened yet
            zenoh_io.client_config(args.connect, lease_ms, config=args.config, credentials=args.credentials)
        except (ValueError, OSError) as e:
            raise _Usage(str(e).split(" at /")[0]) from None
    except _Usage as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return EXIT_USAGE

    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    signal.signal(signal.SIGTERM, _sigterm)
    try:
        if args.clock == "wall":
            import time

            from agents.free_agent import jumped_clock, run_free_agent

            jump = args.test_clock_jump
            clock = time.time if jump is None else jumped_clock(args.start_at + jump[0] * sc.period_s, jump[1])
            return run_free_agent(sc, args.id, args.run_id, args.connect, start_at=args.start_at,
                                  plant_file=args.plant, rejoin=rejoin if args.rejoin else None,
                                  config=args.config,
                                  credentials=args.credentials, lease_ms=lease_ms, strategy=args.strategy,
                                  setup_timeout=barrier_timeout, clock=clock)
        return agent.run_agent(sc, args.id, args.run_id, args.connect, config=args.config,
                               credentials=args.credentials, lease_ms=lease_ms, setup_mode=args.setup,
                               strategy=args.strategy, barrier_timeout=barrier_timeout,
                               ros2_domain=args.ros2_bridge, ros2_pose=args.ros2_pose)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
