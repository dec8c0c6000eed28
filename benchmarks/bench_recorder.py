"""The recorder's truth stream: records per second, and what a sync answer finds, side by side.

    python -m benchmarks.bench_recorder [--records 2000] [--bursts 3] [--busy 0,1]

A :class:`agents.recorder.Recorder` in this process on an embedded router, and one client
session that puts the case study's first ``records`` step records on their agents' truth keys
in one burst (congestion control BLOCK) and then asks the recorder to confirm them, as a
finished agent does (:meth:`agents.transport.Transport.sync`); ``bursts`` times, each into a
fresh recorder. Per path, :attr:`Recorder.in_order` True (the truth subscriber's and the setup
queryable's callbacks on the Zenoh thread that received them) or False (the path before:
zenoh-python's default, each callback on a Python thread of its own), and per number of busy
Python threads beside the recorder in its process (each a loop in Python that holds the GIL,
as a live view or plotting would): records per second, from the first put until every record
is recorded; and how many the recorder held when the sync answered, which must be all of them
(docs/design.md D10).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.recorder import Recorder
from agents.transport import Transport
from dpmtl_core import scenario, sim
from dpmtl_core.agent_core import AgentCore
from dpmtl_core.setup import Setup

#: How long a burst may take to be recorded before the bench gives up on it (s).
DEADLINE_S = 120.0


def _busy(stop: threading.Event) -> None:
    while not stop.is_set():
        sum(i * i for i in range(20_000))


def burst(sc: scenario.Scenario, setup: Setup, records: list, endpoint: str, out: Path, run_id: str,
          in_order: bool) -> dict[str, float]:
    """One burst into a fresh recorder: records per second, and those held at the sync's answer."""
    rec = Recorder(sc, run_id, endpoint, out / run_id, setup=setup)
    rec.in_order = in_order
    rec.start()
    session = None
    try:
        session = zenoh.open(zenoh_io.client_config(endpoint))
        io = Transport(session, AgentCore(sc, 1, setup), run_id, sc, P.LOCKSTEP)
        start = time.perf_counter()
        for r in records:
            session.put(P.truth_key(run_id, r.agent), P.encode(r), congestion_control=zenoh.CongestionControl.BLOCK)
        confirmed = io.sync()
        at_answer = len(rec.records)
        while len(rec.records) < len(records) and time.perf_counter() - start < DEADLINE_S:
            time.sleep(0.001)
        wall = time.perf_counter() - start
        return {"confirmed": confirmed, "at_answer": at_answer, "recorded": len(rec.records),
                "records_per_s": len(rec.records) / wall}
    finally:
        if session is not None:
            session.close()
        rec.close()


def section(records: int = 2000, bursts: int = 3, busy: tuple[int, ...] = (0, 1)) -> list[dict[str, Any]]:
    """Both paths, alternating burst by burst, for each number of busy threads."""
    case_study = scenario.load("case_study")
    sc = case_study.with_run(steps=math.ceil(records / case_study.n))
    setup = Setup.of(sc)      # once: the simulation and every recorder serve the same one
    recs = sim.simulate(sc, setup=setup).records[:records]
    router, endpoint = zenoh_io.open_router()
    out = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for threads in busy:
                stop = threading.Event()
                hogs = [threading.Thread(target=_busy, args=(stop,), daemon=True) for _ in range(threads)]
                for h in hogs:
                    h.start()
                runs: dict[bool, list[dict[str, float]]] = {True: [], False: []}
                try:
                    for k in range(bursts):
                        for in_order in (True, False):
                            runs[in_order].append(burst(sc, setup, recs, endpoint, Path(tmp),
                                                        f"b{threads}-{k}-{int(in_order)}", in_order))
                finally:
                    stop.set()
                    for h in hogs:
                        h.join()
                for in_order, rs in runs.items():
                    out.append({"path": "in order (now)" if in_order else "a thread per callback (before)",
                                "busy_threads": threads, "records": records,
                                "records_per_s_median": statistics.median(r["records_per_s"] for r in rs),
                                "short_at_answer": sum(r["at_answer"] < records for r in rs),
                                "all_recorded": all(r["recorded"] == records for r in rs), "bursts": rs})
    finally:
        router.close()
    return out


def lines(rows: list[dict[str, Any]]) -> list[str]:
    out = ["path                              busy threads  records/s (median)  syncs answered short"]
    for r in rows:
        out.append(f"{r['path']:34s}{r['busy_threads']:12d}{r['records_per_s_median']:20.0f}"
                   f"{r['short_at_answer']:12d} of {len(r['bursts'])}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=2000)
    ap.add_argument("--bursts", type=int, default=3)
    ap.add_argument("--busy", default="0,1", help="numbers of busy Python threads, comma-separated")
    args = ap.parse_args(argv)
    rows = section(args.records, args.bursts, tuple(int(b) for b in args.busy.split(",")))
    print("\n".join(lines(rows)), file=sys.stderr)
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
