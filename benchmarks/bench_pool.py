"""The lock-step simulator in this process against the same run on worker processes, side by side.

``swarm(n, "grid", rows=R)`` (64 agents on an 8×8 grid by default, its generated matching rounds)
runs ``steps`` steps twice in one invocation, with the run's setup computed once for both: first
:func:`dpmtl_core.sim.simulate` (every core in this process, the path without ``--workers``), then
the same run on a :class:`agents.pool.Pool` of ``workers`` worker processes (``--workers``),
start-up of the workers included. Per path: wall and CPU seconds (the pool's: its workers' and
this process's, and each worker's: the busiest one bounds the pool's wall on idle cores); the ratio serial / pool of the walls; whether the records (every field but the
solve time), the events and the message counts are equal; and the pool's supersteps (the
``deliver`` phases) per step, what routing the messages that cross blocks costs. Before both,
the serial run of the path before the controller branched on its relaxation
(``Controller.branch = False``, HiGHS' MILP solver for fractional steps, and ``node_cuts =
False``) and fixed the guesses' binaries in a copy of it (``_Twin.copy_for_fixing = False``,
``Controller.shift_by_lp = True``): its wall beside the serial and the pool's (records differ
from it where a step's tied optima resolve otherwise, docs/design.md D14). The load
average before and after says how much of the cores the two runs had: on a busy machine the
pool's CPU seconds stay those of the serial run, and its wall gains only what idle cores give.

    python -m benchmarks.bench_pool [--n 64] [--rows 8] [--steps 20] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from typing import Any

from agents.pool import Pool
from agents.supervise import StdoutToStderr
from benchmarks import bench_milp
from dpmtl_core import sim
from dpmtl_core.setup import Setup
from dpmtl_core.swarm import swarm


def _events(events: list[Any]) -> list[str]:
    """Each event but the time an explanation took (``explain_ms``), by repr."""
    return [repr((e.kind, e.agent, e.t, {k: v for k, v in e.detail.items() if k != "explain_ms"})) for e in events]


def _cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used so far, from ``/proc`` (0 elsewhere)."""
    try:
        fields = open(f"/proc/{pid}/stat", encoding="ascii").read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def section(n: int = 64, rows: int = 8, steps: int = 20, workers: int = 2) -> dict[str, Any]:
    """Both paths on ``swarm(n, "grid", rows=rows, steps=steps)``: the figures of the module docstring."""
    sc = swarm(n, "grid", rows=rows, steps=steps)
    setup = Setup.of(sc)
    load0 = list(os.getloadavg())
    with StdoutToStderr():
        start, cpu = time.perf_counter(), time.process_time()
        with bench_milp._old_paths(("highs", "integral cuts", "one lp")):
            sim.simulate(sc, setup=setup)
        before_s, before_cpu = time.perf_counter() - start, time.process_time() - cpu
        start, cpu = time.perf_counter(), time.process_time()
        serial = sim.simulate(sc, setup=setup)
        serial_s, serial_cpu = time.perf_counter() - start, time.process_time() - cpu
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        start, cpu = time.perf_counter(), time.process_time()
        supersteps = 0
        with Pool(sc, setup, workers) as pool:
            ready_s = time.perf_counter() - start

            def phase(name: str, args: Any) -> Any:
                nonlocal supersteps
                supersteps += name == "deliver"
                return pool.phase(name, args)

            records, events, counts = sim.lockstep(sc, pool.shards, phase)
            workers_cpu = [_cpu_s(pid) for pid in pool.pids]
        pool_s, pool_cpu = time.perf_counter() - start, time.process_time() - cpu
    after = resource.getrusage(resource.RUSAGE_CHILDREN)   # the workers, stopped and reaped
    pool_cpu += after.ru_utime + after.ru_stime - children.ru_utime - children.ru_stime
    exact = lambda rs: [json.dumps(r.comparable(), sort_keys=True) for r in rs]   # noqa: E731 - floats by repr
    same = exact(serial.records) == exact(records)
    return {"n": n, "rows": rows, "steps": steps, "rounds": sc.rounds, "workers": len(pool.shards),
            "before_s": before_s, "before_cpu_s": before_cpu, "before_over_pool": before_s / pool_s,
            "serial_s": serial_s, "pool_s": pool_s, "pool_startup_s": ready_s, "ratio": serial_s / pool_s,
            "serial_cpu_s": serial_cpu, "pool_cpu_s": pool_cpu, "worker_cpu_s": workers_cpu, "load_avg": [load0[0], os.getloadavg()[0]],
            "supersteps_per_step": supersteps / steps, "records_identical": same,
            "events_identical": _events(serial.events) == _events(events), "messages_identical": serial.messages == counts,
            "messages": counts}


def lines(res: dict[str, Any]) -> list[str]:
    """The printed rows of :func:`section`'s result."""
    return [f"the {res['rows']}x{res['n'] // res['rows']} grid swarm ({res['n']} agents, {res['rounds']} matching "
            f"rounds a step), {res['steps']} steps in process: serial {res['serial_s']:.1f} s, on {res['workers']} "
            f"worker processes {res['pool_s']:.1f} s (start-up {res['pool_startup_s']:.1f} s), "
            f"serial / workers {res['ratio']:.2f}",
            f"the path before (fractional steps to HiGHS' MILP solver, guesses in the relaxation), "
            f"serial: {res['before_s']:.1f} s "
            f"(CPU {res['before_cpu_s']:.1f} s); before / this serial {res['before_s'] / res['serial_s']:.2f}, "
            f"before / workers {res['before_over_pool']:.2f}",
            f"CPU s: serial {res['serial_cpu_s']:.1f}, pool {res['pool_cpu_s']:.1f} (per worker "
            f"{', '.join(f'{c:.1f}' for c in res['worker_cpu_s'])}); load {res['load_avg'][0]:.1f} -> "
            f"{res['load_avg'][1]:.1f}",
            f"{res['supersteps_per_step']:.0f} supersteps a step; records identical: "
            f"{'yes' if res['records_identical'] else 'NO'}, events: {'yes' if res['events_identical'] else 'NO'}, "
            f"message counts: {'yes' if res['messages_identical'] else 'NO'}"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_pool", description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=64, help="agents (default 64)")
    parser.add_argument("--rows", type=int, default=8, help="rows of the grid (default 8)")
    parser.add_argument("--steps", type=int, default=20, help="steps of each run (default 20)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    args = parser.parse_args(argv)
    res = section(args.n, args.rows, args.steps, args.workers)
    print("\n".join(lines(res)))
    print(json.dumps(res))
    return 0 if res["records_identical"] and res["events_identical"] and res["messages_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
