"""Benchmark of the Diff-MILP controller on the case study (prints figures; asserts nothing).

    python benchmarks/bench_controller.py [--steps 500] [--rebuild-steps 30]

1. The whole in-process run of ``--steps`` steps: wall time, and per agent the per-step solve
   time (median, p95, max) and the MILP size (rows, columns, binaries).
2. Build once and update in place against rebuilding the model every step: the first
   ``--rebuild-steps`` steps of agent 1 are replayed both ways from the same inputs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dpmtl_core import scenario, sim
from dpmtl_core.agent_core import Setup
from dpmtl_core.controller import Controller


def stats(ms: list[float]) -> str:
    a = np.array(ms)
    return f"{np.median(a):8.1f} {np.percentile(a, 95):8.1f} {a.max():8.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rebuild-steps", type=int, default=30)
    args = ap.parse_args()
    sc = scenario.load("case_study").with_run(steps=args.steps)

    start = time.perf_counter()
    result = sim.simulate(sc)
    wall = time.perf_counter() - start
    setup = Setup.of(sc)
    sizes = Controller(sc, 1, setup.design.V, setup.rho)
    print(f"case study, {args.steps} steps in process: wall {wall:.1f} s "
          f"({wall / args.steps * 1e3:.0f} ms per step for 4 agents)")
    print(f"MILP per agent: {sizes.num_rows} rows, {sizes.num_cols} columns, {sizes.num_binaries} binaries")
    print("agent   median      p95      max   (solve ms per step)")
    for a in sc.agents:
        print(f"{a.id:5d} {stats([r.solve_ms for r in result.records if r.agent == a.id])}")

    # replay agent 1's inputs: in place against rebuilt
    recs = [r for r in result.records if r.agent == 1][: args.rebuild_steps]
    kept = Controller(sc, 1, setup.design.V, setup.rho)
    in_place, rebuilt = [], []
    for r in recs:
        s_hat = np.array([a.initial for a in sc.agents], dtype=float) * 0 + np.array(r.zeta)
        s = np.array(r.s)
        history, previous = list(kept.history), kept.previous
        t0 = time.perf_counter()
        kept.make_step(r.t, s, s_hat, s_hat)
        in_place.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        fresh = Controller(sc, 1, setup.design.V, setup.rho)
        fresh.history, fresh.previous = history, previous
        fresh.make_step(r.t, s, s_hat, s_hat)
        rebuilt.append((time.perf_counter() - t0) * 1e3)
    print(f"agent 1, first {len(recs)} steps   median      p95      max   (ms per step, build + solve)")
    print(f"update in place      {stats(in_place)}")
    print(f"rebuild every step   {stats(rebuilt)}")
    print(f"ratio rebuild / update (median): {np.median(rebuilt) / np.median(in_place):.2f}")


if __name__ == "__main__":
    main()
