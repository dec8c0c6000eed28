"""``dpmtl sweep``: run a grid of scenario variants × seeds in worker processes (or on a Dask
cluster) and write the results with confidence intervals (:mod:`dpmtl_core.sweep`).

Files in the output directory:

* ``runs/<key>.json``: one finished run (its point, clock, seed and metrics), written atomically.
  The key hashes the resolved scenario, the seed and the clock (``--clock``), so a sweep run again
  with the same directory does only the runs that have no file yet, and a killed sweep loses only
  the runs in flight. ``--clock virtual`` runs the points free-running on virtual time
  (:func:`dpmtl_core.freesim.simulate_free`) instead of lock-step.
* ``results.csv`` (and ``results.parquet`` where pyarrow is installed): one row per (point, seed)
  of the current grid, with its ``clock``.
* ``points.csv``: per point, the mean and the 95 % interval over the seeds of every metric.
* ``sweep.png``: the main metrics against the first varied key, with the intervals as bands.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import json
import os
import signal
import time
from pathlib import Path
from typing import Any, Sequence

from agents.export import write_csv, write_parquet
from agents.runlog import atomic
from agents.supervise import EXIT_FAILED, EXIT_OK, EXIT_USAGE, PROG, StdoutToStderr, die_with_parent, err
from dpmtl_core.scenario import ScenarioError


def _parser() -> argparse.ArgumentParser:
    from dpmtl_core.sweep import CLOCKS

    p = argparse.ArgumentParser(
        prog=f"{PROG} sweep",
        description="Run every combination of the --vary values for --seeds seeds each, in process "
                    "(the records equal the Zenoh runs'), and write results.csv, points.csv (means and "
                    "95 %% intervals over seeds) and sweep.png. Run again with the same --out to finish "
                    "an interrupted sweep.")
    p.add_argument("--scenario", default="case_study", metavar="NAME|PATH",
                   help="a shipped scenario name or a scenario file (default: case_study)")
    p.add_argument("--steps", type=int, metavar="N", help="steps per run instead of the scenario's run.steps")
    p.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="seeds per point: the scenario's run.seed and the K - 1 after it (default: 1)")
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2",
                   help="a dotted scenario key and its values (repeatable: the grid of all); "
                        "agents.*.KEY for every agent, agents.ID.KEY for one; KEY*=F1,F2 scales")
    p.add_argument("--clock", choices=CLOCKS, default=CLOCKS[0],
                   help="lockstep: the lock-step simulator (default); virtual: free-running agents on "
                        "virtual time ([network], [faults]; never certified)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="J",
                   help="worker processes (default: the number of cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask cluster at ADDRESS (tcp://HOST:PORT; needs the 'cluster' extra)")
    p.add_argument("--out", type=Path, default=Path("runs") / "sweep", metavar="DIR",
                   help="output directory (default: runs/sweep)")
    return p


def _executor(args: argparse.Namespace):
    """A ``concurrent.futures``-style executor: a Dask client or a local process pool."""
    if args.scheduler:
        try:
            from distributed import Client
        except ImportError:
            raise SystemExit(f"{PROG}: error: --scheduler needs dask.distributed: pip install -e '.[cluster]'") from None
        return Client(args.scheduler).get_executor()
    # Workers end with the sweep, even a SIGKILLed one (they write nothing: the sweep writes the runs).
    return cf.ProcessPoolExecutor(max_workers=max(1, args.jobs), initializer=die_with_parent,
                                  initargs=(os.getpid(), signal.SIGKILL))


def tables(points: list[Any], done: dict[str, dict[str, Any]], seeds: list[int],
           clock: str = "lockstep") -> tuple[list[dict], list[dict], list[str], list[str]]:
    """(results rows, point rows, their columns) of the current grid on ``clock`` from the
    finished runs."""
    from dpmtl_core import sweep

    varied = list(points[0].values) if points else []
    results, per_point = [], []
    metric_cols: list[str] = list(sweep.METRICS)
    for k, point in enumerate(points):
        rows = []
        for seed in seeds:
            run = done.get(sweep.run_key(point.scenario, seed, clock))
            if run is not None:
                rows.append({"point": k, **point.values, "clock": clock, "seed": seed, **run["metrics"]})
        results += rows
        for row in rows:
            metric_cols += [c for c in row if c.startswith("est_error_") and c not in metric_cols]
        summary: dict[str, Any] = {"point": k, **point.values, "clock": clock, "runs": len(rows)}
        for m in metric_cols:
            mean, lo, hi = sweep.interval(float(r[m]) for r in rows if m in r)
            summary.update({m: mean, f"{m}_lo": lo, f"{m}_hi": hi})
        per_point.append(summary)
    result_cols = ["point"] + varied + ["clock", "seed"] + metric_cols
    point_cols = ["point"] + varied + ["clock", "runs"] + [c for m in metric_cols for c in (m, f"{m}_lo", f"{m}_hi")]
    return results, per_point, result_cols, point_cols


def main(argv: Sequence[str]) -> int:
    """``dpmtl sweep ...``: the exit status."""
    args = _parser().parse_args(argv)
    from agents.report import Progress
    from dpmtl_core import scenario as scenario_mod
    from dpmtl_core import sweep

    try:
        base = scenario_mod.load(args.scenario)
        varies = [sweep.parse_vary(v) for v in args.vary]
        points = sweep.grid(base, varies, args.steps)
    except (ScenarioError, ValueError) as e:
        err(f"error: {e}")
        return EXIT_USAGE
    if args.seeds < 1 or args.jobs < 1:
        err(f"error: --seeds and --jobs must be >= 1, got {args.seeds} and {args.jobs}")
        return EXIT_USAGE
    seeds = [base.seed + k for k in range(args.seeds)]
    runs_dir = args.out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    done = {p.stem: json.loads(p.read_text(encoding="utf-8")) for p in runs_dir.glob("*.json")}
    todo = [(k, point, seed) for k, point in enumerate(points) for seed in seeds
            if sweep.run_key(point.scenario, seed, args.clock) not in done]
    total = len(points) * len(seeds)
    err(f"sweep of {base.name} ({args.clock} clock): {len(points)} points x {len(seeds)} seeds = {total} runs, "
        f"{total - len(todo)} already done, {len(todo)} to run"
        + (f" on {args.scheduler}" if args.scheduler else f" in {min(args.jobs, max(len(todo), 1))} processes"))
    start = time.perf_counter()
    failed = 0
    progress = Progress(max(len(todo), 1), label="run")
    progress.begin()
    if todo:
        with StdoutToStderr(), _executor(args) as pool:
            futures = {pool.submit(sweep.run_metrics, point.scenario.resolved(), seed, args.clock): (k, point, seed)
                       for k, point, seed in todo}
            for n, fut in enumerate(cf.as_completed(futures), 1):
                k, point, seed = futures[fut]
                try:
                    metrics = fut.result()
                except Exception as e:  # one failed run must not lose the others
                    failed += 1
                    err(f"run of point {k} ({point.values}), seed {seed} failed: {type(e).__name__}: {e}")
                    continue
                key = sweep.run_key(point.scenario, seed, args.clock)
                done[key] = {"point": point.values, "clock": args.clock, "seed": seed, "metrics": metrics}
                with atomic(runs_dir / f"{key}.json") as tmp:
                    tmp.write_text(json.dumps(done[key]) + "\n", encoding="utf-8")
                progress.update(n)
    progress.close()
    results, per_point, result_cols, point_cols = tables(points, done, seeds, args.clock)
    write_csv(args.out / "results.csv", results, result_cols)
    write_csv(args.out / "points.csv", per_point, point_cols)
    with contextlib.suppress(ImportError):      # parquet where pyarrow is installed
        write_parquet(args.out / "results.parquet", results, result_cols)
    if varies:
        from agents import plots

        plots.draw_sweep(per_point, [v.column for v in varies], args.out / "sweep.png")
    print(f"{len(results)} of {total} runs in {args.out}/results.csv ({time.perf_counter() - start:.1f} s); "
          f"per point with 95 % intervals: {args.out}/points.csv" + (", plot: sweep.png" if varies else ""))
    return EXIT_FAILED if failed else EXIT_OK
