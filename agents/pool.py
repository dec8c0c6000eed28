"""The in-process simulator on worker processes: the lock-step run's agents split over W workers.

``python launch.py --transport inproc --workers W`` (:func:`simulate_pool`) gives the records,
events and message counts of :func:`dpmtl_core.sim.simulate` (README, "The simulator on worker processes"). The
agents are cut into W contiguous blocks of ids (:func:`dpmtl_core.sim.blocks`: a grid's rows stay
together); worker k holds block k as a :class:`dpmtl_core.sim.Shard`, built from the scenario
and the run's :class:`~dpmtl_core.setup.Setup`, which it is handed once, at its start. Each
step is a series of supersteps (:func:`dpmtl_core.sim.lockstep`): every worker starts the step,
this process routes the messages that cross blocks to the workers of their recipients until
none is left, then every worker finishes the step (estimates and MILPs), all in parallel.

Workers are started with ``spawn`` (nothing of this process's threads or HiGHS state is
copied), ignore SIGINT (Ctrl-C stops this process, which stops them), and die with this process
even if it is SIGKILLed (:func:`agents.supervise.die_with_parent`). What they exchange with this
process goes over their own pipes (pickled: the peers are this process's children, not the
network). A worker's exception, or its death, is a :class:`PoolError` naming the worker and its
agents, never a hang.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
import traceback
from multiprocessing.connection import Connection
from typing import Any, Callable, Mapping, NoReturn

from agents.supervise import die_with_parent
from dpmtl_core import sim
from dpmtl_core.messages import Event, StepRecord
from dpmtl_core.scenario import Scenario
from dpmtl_core.setup import Setup

log = logging.getLogger("dpmtl.pool")

#: Seconds a worker gets to exit after it was told to stop, before it is killed.
STOP_GRACE_S = 2.0


class PoolError(RuntimeError):
    """A worker of the pool failed (its exception) or died (its exit status); the message names
    the worker and its agents."""


def _serve(conn: Connection, scenario: Scenario, setup: Setup, agents: list[int], strategy: str,
           parent: int) -> None:
    """A worker's loop: build the shard, then answer every (phase, args) with ("ok", result) or
    ("error", text, traceback) until told to stop or this process's end of the pipe closes."""
    die_with_parent(parent, signal.SIGKILL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's to handle
    try:
        shard = sim.Shard(scenario, agents, setup, strategy)
        conn.send(("ok", None))
        while True:
            name, args = conn.recv()
            if name == "stop":
                return
            conn.send(("ok", getattr(shard, name)(*args)))
    except (EOFError, BrokenPipeError):   # the parent is gone
        return
    except Exception as e:
        conn.send(("error", f"{type(e).__name__}: {e}", traceback.format_exc()))


class Pool:
    """``workers`` worker processes holding the shards of ``scenario``'s agents (at most one per
    agent); a context manager that stops them on exit. :meth:`run` runs the whole scenario."""

    def __init__(self, scenario: Scenario, setup: Setup, workers: int, strategy: str = "lp-first") -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.scenario = scenario
        self.shards = sim.blocks([a.id for a in scenario.agents], workers)
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        self._phase = "start-up"
        ctx = multiprocessing.get_context("spawn")
        try:
            for k, agents in enumerate(self.shards):
                mine, theirs = ctx.Pipe()
                proc = ctx.Process(target=_serve, name=f"dpmtl-pool-{k}", daemon=True,
                                   args=(theirs, scenario, setup, agents, strategy, os.getpid()))
                proc.start()
                theirs.close()        # only the worker holds its end: its death is our EOF
                self._conns.append(mine)
                self._procs.append(proc)
            self._gather(range(len(self.shards)))
        except BaseException:
            self.close()
            raise

    @property
    def pids(self) -> list[int]:
        """The workers' process ids, by shard."""
        return [p.pid for p in self._procs]

    def describe(self, k: int) -> str:
        """``worker k (agents a..b)``."""
        ids = self.shards[k]
        return f"pool worker {k} (agent{'s' if len(ids) > 1 else ''} " \
               f"{ids[0]}{f'..{ids[-1]}' if len(ids) > 1 else ''}, pid {self._procs[k].pid})"

    def phase(self, name: str, args: Mapping[int, tuple]) -> dict[int, Any]:
        """:class:`~dpmtl_core.sim.Phase`: call ``name`` on the shards in ``args``, in parallel."""
        self._phase = name
        for k, a in args.items():
            try:
                self._conns[k].send((name, a))
            except (BrokenPipeError, ConnectionResetError, EOFError):
                self._died(k)
        return self._gather(args)

    def _gather(self, ks: Any) -> dict[int, Any]:
        out = {}
        for k in ks:
            try:
                reply = self._conns[k].recv()
            except (EOFError, ConnectionResetError):
                self._died(k)
            if reply[0] == "error":
                log.debug("%s: %s", self.describe(k), reply[2])
                raise PoolError(f"{self.describe(k)} failed in phase {self._phase}: {reply[1]}")
            out[k] = reply[1]
        return out

    def _died(self, k: int) -> NoReturn:
        proc = self._procs[k]
        proc.join(STOP_GRACE_S)
        code = proc.exitcode
        how = "is still running but closed its pipe" if code is None else \
            f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with status {code}"
        raise PoolError(f"{self.describe(k)} {how} in phase {self._phase}") from None

    def run(self, on_step: Callable[[int, list[StepRecord]], None] | None = None
            ) -> tuple[list[StepRecord], list[Event], dict[str, int]]:
        """Every step of the scenario: (records, events, message counts), as :func:`dpmtl_core.sim.lockstep`."""
        return sim.lockstep(self.scenario, self.shards, self.phase, on_step)

    def close(self) -> None:
        """Stop the workers (told to stop, killed after :data:`STOP_GRACE_S`) and close the pipes."""
        for conn in self._conns:
            try:
                conn.send(("stop", ()))
            except (OSError, EOFError):
                pass
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in self._procs:
            proc.join(max(deadline - time.monotonic(), 0.0))
            if proc.exitcode is None:
                proc.kill()
                proc.join()
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def simulate_pool(scenario: Scenario, workers: int, steps: int | None = None, seed: int | None = None,
                  on_step: Callable[[int, list[StepRecord]], None] | None = None, strategy: str = "lp-first",
                  setup: Setup | None = None) -> sim.RunResult:
    """:func:`dpmtl_core.sim.simulate` on ``workers`` worker processes (1: in this process): the
    same records, events and message counts; the arguments as there (no ``on_core``: the cores
    live in the workers)."""
    if workers <= 1:
        return sim.simulate(scenario, steps, seed, on_step=on_step, strategy=strategy, setup=setup)
    if steps is not None or seed is not None:
        scenario = scenario.with_run(steps=steps, seed=seed)
    start = time.perf_counter()
    setup = Setup.of(scenario) if setup is None else setup
    with Pool(scenario, setup, workers, strategy) as pool:
        records, events, counts = pool.run(on_step)
    return sim.finish_run(scenario, records, events, counts, time.perf_counter() - start)


__all__ = ["Pool", "PoolError", "simulate_pool"]
