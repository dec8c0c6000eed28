"""``dpmtl export RUN_DIR``: a run log as one tidy table, one row per (t, agent), that pandas,
polars or a spreadsheet read without this package.

Columns: ``t``, ``agent``; per coordinate d = 1..D ``s_d``, ``u_d``, ``y_d`` (the noisy output),
``zeta_d``, ``eta_d`` (the true centroid at t), ``estimate_d`` (the agent's own estimate z_i),
``rho_d``; then ``active``, ``partner``, ``robustness``, ``certified``, ``confidence``,
``milp_status``, ``fallback``, ``objective``, ``solve_ms``. A missing value (no partner, no
fallback, a NaN objective) is an empty cell. Only whole steps (every agent recorded) are
exported; for a cut log the command says how many.

``--format mcap`` writes the run instead as the live view's Foxglove channels in an MCAP file
(:func:`agents.live_view.write_mcap`; the ``viz`` extra), and ``--ros2`` adds each agent's DP
output and ζ_i as ROS 2 ``geometry_msgs/msg/PointStamped`` messages (the ``ros2`` extra).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
from pathlib import Path
from typing import Any, Sequence

from agents.runlog import atomic
from agents.supervise import EXIT_FAILED, EXIT_OK, EXIT_USAGE, PROG, err


#: ``--format``: the first is the default.
FORMATS = ("csv", "parquet", "mcap")


def rows(run_dir: Path) -> tuple[list[str], list[dict[str, Any]], str | None]:
    """(columns, rows, note) of the run in ``run_dir``; the note says what a cut log lacks."""
    from agents.runlog import read_run
    from dpmtl_core.metrics import trajectories

    log = read_run(run_dir)
    n = len(log.header["scenario"]["agents"])
    tr = trajectories(log.records, n)
    whole = set(int(t) for t in tr["t"])
    eta = {int(t): tr["eta"][k] for k, t in enumerate(tr["t"])}
    records = sorted((r for r in log.records if r.t in whole), key=lambda r: (r.t, r.agent))
    dim = len(records[0].s) if records else int(log.header["scenario"]["environment"]["dim"])
    per_coord = ("s", "u", "y", "zeta", "eta", "estimate", "rho")
    columns = ["t", "agent"] + [f"{f}_{d + 1}" for f in per_coord for d in range(dim)] + [
        "active", "partner", "robustness", "certified", "confidence", "milp_status", "fallback", "objective",
        "solve_ms"]
    out = []
    for r in records:
        row: dict[str, Any] = {"t": r.t, "agent": r.agent}
        for f in per_coord:
            values = eta[r.t] if f == "eta" else getattr(r, f)
            row.update({f"{f}_{d + 1}": float(v) for d, v in enumerate(values)})
        row.update(active=r.active, partner=r.partner, robustness=r.robustness, certified=r.certified,
                   confidence=r.confidence, milp_status=r.milp_status, fallback=r.fallback, objective=r.objective,
                   solve_ms=r.solve_ms)
        out.append(row)
    note = None
    if log.truncated or len(whole) < len({r.t for r in log.records}):
        note = (f"the run log was cut (no end frame): exported its {len(whole)} whole steps"
                if log.truncated else f"exported the {len(whole)} steps that every agent recorded")
    return columns, out, note


def _cell(v: Any) -> Any:
    """A CSV cell: empty for a missing value (None or NaN)."""
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else v


def write_csv(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    """``rows`` as CSV with a header of ``columns`` (missing values empty), written atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, columns, lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    writer.writerows({k: _cell(v) for k, v in r.items()} for r in rows)
    with atomic(path) as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")


def write_parquet(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    """``rows`` as a parquet table of ``columns``, written atomically (ImportError without pyarrow)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist([{c: r.get(c) for c in columns} for r in rows])
    with atomic(path) as tmp:
        pq.write_table(table, tmp)


def main(argv: Sequence[str]) -> int:
    """``dpmtl export RUN_DIR [--format csv|parquet|mcap] [--ros2] [--out FILE]``: the exit status."""
    p = argparse.ArgumentParser(prog=f"{PROG} export",
                                description="Write a run's step records as one table, a row per (t, agent).")
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path, help="a run directory (runs/<run-id>/)")
    p.add_argument("--format", choices=FORMATS, default=FORMATS[0],
                   help="csv (default), parquet (needs pyarrow) or mcap (the live view's Foxglove channels; "
                        "needs the viz extra)")
    p.add_argument("--ros2", action="store_true",
                   help="with --format mcap: also each agent's output and zeta as ROS 2 PointStamped (CDR; "
                        "needs the ros2 extra)")
    p.add_argument("--out", type=Path, metavar="FILE",
                   help="where to write (default: RUN_DIR/steps.csv, .parquet or .mcap)")
    args = p.parse_args(argv)
    from agents.runlog import LOG_FILE, RunLogError

    if args.ros2 and args.format != "mcap":
        err("error: --ros2: only with --format mcap")
        return EXIT_USAGE
    if not (args.run_dir / LOG_FILE).is_file():
        err(f"error: {args.run_dir}: no {LOG_FILE} (not a run directory)")
        return EXIT_USAGE
    if args.format == "mcap":
        return _mcap(args.run_dir, args.out or args.run_dir / "steps.mcap", args.ros2)
    try:
        columns, table, note = rows(args.run_dir)
    except RunLogError as e:
        err(f"error: {e}")
        return EXIT_FAILED
    out = args.out or args.run_dir / f"steps.{args.format}"
    if args.format == "parquet":
        try:
            write_parquet(out, table, columns)
        except ImportError:
            err("error: --format parquet needs pyarrow (pip install pyarrow); --format csv needs nothing")
            return EXIT_USAGE
    else:
        write_csv(out, table, columns)
    if note:
        err(note)
    print(f"{len(table)} rows ({len({r['t'] for r in table})} steps x {len({r['agent'] for r in table})} agents) in {out}")
    return EXIT_OK


def _mcap(run_dir: Path, out: Path, ros2: bool) -> int:
    """``--format mcap``: the exit status (2 naming the extra when one is missing)."""
    from agents.live_view import MissingExtra, write_mcap
    from agents.runlog import RunLogError

    try:
        steps, events = write_mcap(run_dir, out, ros2=ros2)
    except MissingExtra as e:
        err(f"error: {e}")
        return EXIT_USAGE
    except RunLogError as e:
        err(f"error: {e}")
        return EXIT_FAILED
    print(f"{steps} steps and {events} events{' (with ROS 2 messages)' if ros2 else ''} in {out}")
    return EXIT_OK
