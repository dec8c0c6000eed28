"""Runs from Python: :func:`run` does what ``python launch.py`` does and returns what it recorded.

    import agents
    result = agents.run("case_study", transport="inproc", steps=20)
    result.summary["certified_from_step"], len(result.records)

The command line and this function share one path (:func:`agents.launcher.execute`): the same
validation, run directory, run log, summary and printed table.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from agents.exits import EXIT_OK
from agents.launcher import SET_SCENARIO, RunOptions, execute, workers_problem
from dpmtl_core.messages import Event, StepRecord
from dpmtl_core.scenario import Scenario


@dataclass(frozen=True)
class RunResult:
    """What a run left: its exit ``status`` (:mod:`agents.exits`), ``run_dir``, the ``summary``
    (``summary.json``), and the ``records`` and ``events`` of its run log."""

    status: int
    run_dir: Path
    summary: dict[str, Any]
    records: list[StepRecord]
    events: list[Event]

    @property
    def ok(self) -> bool:
        """True when the run finished with every record (exit status 0)."""
        return self.status == EXIT_OK


def run(scenario: str | os.PathLike[str] | Scenario, *, transport: str = "zenoh", clock: str = "lockstep",
        steps: int | None = None, seed: int | None = None, out: str | os.PathLike[str] | None = None,
        values: Mapping[str, Any] | None = None, **options: Any) -> RunResult:
    """Run ``scenario`` (a shipped name, a file, or a :class:`Scenario`) and return its result.

    ``transport``: ``"zenoh"`` (one process per agent) or ``"inproc"``; ``clock``: ``"lockstep"``,
    ``"virtual"`` (the free-running simulator, in process) or ``"wall"`` (free-running agents over
    Zenoh); ``steps``, ``seed``: override the scenario's; ``out``: the directory that receives the
    run directory (default ``runs``); ``values``: scenario keys to set, as ``--set`` does
    (``{"graph.rounds": 4}``). ``options``: the other flags of ``python launch.py`` by name:
    ``spawn``, ``listen``, ``connect``, ``connect_timeout``, ``secure``, ``start_in``, ``remote_timeout``,
    ``ros2_bridge`` (a ROS domain id), ``ros2_pose`` ((agent, topic) pairs) and ``workers`` (the
    in-process lock-step run on that many worker processes, :mod:`agents.pool`; the simulator
    alone, without a run directory, is :func:`agents.pool.simulate_pool`). A bad scenario, value
    or option raises ValueError naming it, before anything starts.
    """
    from agents.runlog import read_run
    from dpmtl_core import scenario as scenario_mod

    if clock == "virtual":
        transport = "inproc"
    problem = workers_problem(options.get("workers", 1), transport, clock)
    if problem:
        raise ValueError(problem)
    sc = scenario if isinstance(scenario, Scenario) else scenario_mod.load(scenario)
    if steps is not None or seed is not None:
        sc = sc.with_run(steps=steps, seed=seed)
    if values:
        sc = sc.with_values(dict(values))
    changed = not isinstance(scenario, (str, os.PathLike)) or bool(values) or steps is not None or seed is not None
    outdir = Path("runs" if out is None else out)
    scenario_arg = str(scenario) if not changed else ""
    if changed and transport == "zenoh":   # the agent processes load exactly this scenario
        outdir.mkdir(parents=True, exist_ok=True)
        path = (outdir / f"{sc.name}-{SET_SCENARIO}").resolve()
        path.write_text(json.dumps(sc.resolved()), encoding="utf-8")
        scenario_arg = str(path)
    opts = RunOptions(scenario=scenario_arg, transport=transport, clock=clock, out=outdir, **options)
    status, run_dir = execute(sc, opts)
    log = read_run(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    return RunResult(status, run_dir, summary, log.records, log.events)


__all__ = ["RunResult", "run"]
