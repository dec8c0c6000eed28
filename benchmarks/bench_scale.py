"""Generated grid swarms of 64, 256 and 1,000 agents in the virtual-time simulator: setup, the
approach and steady steps, and memory per agent.

    python -m benchmarks.bench_scale [--sizes 8x8,16x16,25x40] [--steps 16]   (figures as JSON)

Each size runs in a fresh Python process (so its resident memory is its own): ``swarm(n,
"grid", rows=R, steps=T)`` with its defaults, then :func:`dpmtl_core.freesim.simulate_free`.
Per size:

* **setup**: the scenario (its matching design decides the rounds), the run's
  :class:`~dpmtl_core.setup.Setup` (the gossip design and ρ), and building the n agent cores
  with their controllers (s, wall clock);
* **steps**: CPU seconds per agent per step, from the process's CPU time between the moments
  step t is complete for every agent (so a step is charged with what ran since the last one:
  in free-running agents drift, so this is an attribution, not a measurement of one agent);
  the *approach* is t <= 4 (the agents far from their goals, up to the step where most plans first
  meet the system task's certificate, the hardest), the *steady* steps are t >= 8
  but the last (it is complete only when the run ends, so it is charged with nothing);
  and the median solve per step (``StepRecord.solve_ms``);
* **memory**: resident set (VmRSS) after the cores are built, after step 8 and after the last step, minus
  the process before the cores, per agent, beside the run's shared public data (V^k and the
  unforced gains that every controller of the process reads, :mod:`dpmtl_core.controller`).

This is section ``scale_virtual`` of ``python launch.py bench`` (:mod:`benchmarks.bench`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

#: The sizes of the full bench: (rows, cols).
SIZES = ((8, 8), (16, 16), (25, 40))
#: Steps of a run: the approach (t <= 4, as bench_milp's approach) and at least eight steady
#: steps (t >= 8).
STEPS = 16
APPROACH, STEADY = 5, 8


def proc_status(pid: int) -> dict[str, float]:
    """VmHWM and VmRSS of a process in MiB (empty once it is gone)."""
    out = {}
    try:
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmHWM", "VmRSS"):
                    out[key] = float(value.split()[0]) / 1024.0   # kB -> MiB
    except OSError:
        pass
    return out


def one(rows: int, cols: int, steps: int) -> dict[str, Any]:
    """Run one size in this process (module docstring); its figures."""
    from dpmtl_core import controller, freesim
    from dpmtl_core.setup import Setup
    from dpmtl_core.swarm import swarm

    n = rows * cols
    t0 = time.perf_counter()
    sc = swarm(n, "grid", rows=rows, steps=steps)
    t1 = time.perf_counter()
    setup = Setup.of(sc)
    t2 = time.perf_counter()
    def rss() -> float:
        return proc_status(os.getpid())["VmRSS"]

    base = rss()
    marks: dict[str, float] = {}
    cpu: list[float] = []
    solve: list[float] = []

    def on_ready() -> None:
        marks["cores"] = time.perf_counter()
        marks["rss_cores"] = rss()
        cpu.append(time.process_time())

    def on_step(t: int, records: list) -> None:
        cpu.append(time.process_time())
        solve.append(statistics.median(r.solve_ms for r in records))
        if t == STEADY:
            marks["rss_steady"] = rss()

    run = freesim.simulate_free(sc, setup=setup, on_step=on_step, on_ready=on_ready)
    rss_end = rss()
    per_agent = [(b - a) / n * 1e3 for a, b in zip(cpu, cpu[1:])]           # ms of CPU per agent, by step
    shared = sum(v.nbytes for _, v in controller._SHARED.values()) / 2**20
    return {
        "n": n, "grid": f"{rows}x{cols}", "steps": steps, "rounds": sc.rounds,
        "setup_s": {"scenario": t1 - t0, "setup": t2 - t1, "cores": marks["cores"] - t2},
        "cpu_ms_per_agent": {"approach_median": statistics.median(per_agent[:APPROACH]),
                             "steady_median": statistics.median(per_agent[STEADY:-1]),
                             "by_step": per_agent},
        "solve_ms_median": {"approach": statistics.median(solve[:APPROACH]),
                            "steady": statistics.median(solve[STEADY:])},
        "memory_mib": {"process_before_cores": base, "per_agent_built": (marks["rss_cores"] - base) / n,
                       "per_agent_steady": (marks["rss_steady"] - base) / n, "per_agent_end": (rss_end - base) / n, "shared_public": shared, "process_end": rss_end},
        "records": len(run.records),
    }


def section(sizes: tuple[tuple[int, int], ...] = SIZES, steps: int = STEPS,
            timeout_s: float = 7200.0) -> list[dict[str, Any]]:
    """Every size, each in a fresh process; a size that fails or times out gives its error."""
    out = []
    for rows, cols in sizes:
        print(f"bench scale: {rows}x{cols} grid, {steps} steps in virtual time", file=sys.stderr, flush=True)
        cmd = [sys.executable, "-m", "benchmarks.bench_scale", "--one", f"{rows}x{cols}", "--steps", str(steps)]
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
        except subprocess.TimeoutExpired:
            out.append({"n": rows * cols, "grid": f"{rows}x{cols}", "error": f"timed out after {timeout_s:.0f} s"})
            continue
        if done.returncode != 0:
            out.append({"n": rows * cols, "grid": f"{rows}x{cols}",
                        "error": (done.stderr.strip().splitlines() or ["no output"])[-1]})
            continue
        out.append(json.loads(done.stdout))
    return out


def lines(rows: list[dict[str, Any]]) -> list[str]:
    """The printed table of :func:`section`."""
    out = ["n      grid    rounds  setup s (scenario/design/cores)  CPU ms/agent approach  steady  "
           "solve ms approach  steady  MiB/agent built  t=8   end  shared MiB"]
    for r in rows:
        if "error" in r:
            out.append(f"{r['n']:<6} {r['grid']:<7} error: {r['error']}")
            continue
        s, c, v, m = r["setup_s"], r["cpu_ms_per_agent"], r["solve_ms_median"], r["memory_mib"]
        out.append(f"{r['n']:<6} {r['grid']:<7} {r['rounds']:>6}  {s['scenario']:6.1f} {s['setup']:6.1f} "
                   f"{s['cores']:7.1f}             {c['approach_median']:10.1f} {c['steady_median']:7.1f}  "
                   f"{v['approach']:10.1f} {v['steady']:7.1f}  {m['per_agent_built']:10.2f} "
                   f"{m['per_agent_steady']:5.2f} {m['per_agent_end']:5.2f}  {m['shared_public']:8.1f}")
    return out


def _size(text: str) -> tuple[int, int]:
    rows, _, cols = text.partition("x")
    return int(rows), int(cols)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_scale", description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default=",".join(f"{r}x{c}" for r, c in SIZES),
                        help="grids as ROWSxCOLS, comma-separated (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=STEPS, help="steps per run (default: %(default)s)")
    parser.add_argument("--one", metavar="ROWSxCOLS", help=argparse.SUPPRESS)   # one size, in this process
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(one(*_size(args.one), args.steps)))
        return 0
    rows = section(tuple(_size(s) for s in args.sizes.split(",")), args.steps)
    print("\n".join(lines(rows)))
    print(json.dumps(rows), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
