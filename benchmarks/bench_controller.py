"""Benchmark of the Diff-MILP controller on the case study (prints figures; asserts nothing).

    python -m benchmarks.bench_controller [--steps 500] [--rebuild-steps 30]

1. The whole in-process run of ``--steps`` steps: wall time, and per agent the per-step solve
   time (median, p95, max) and the MILP size (rows, columns, binaries).
2. Build once and update in place against rebuilding the model every step: agent 1's recorded
   step problems (its own state, the KF means and the consensus copy the run gave its controller)
   of the first ``--rebuild-steps`` steps are replayed both ways.
3. The solve strategies side by side (``lp-first`` against the MILP-every-round ``baseline``) on
   every recorded step.

This is section 1 of ``python launch.py bench`` (:mod:`benchmarks.bench`), which also compares with
the cvxpy baseline, runs over Zenoh and measures scale.
"""

from __future__ import annotations

import argparse
import dataclasses

from benchmarks import bench


def main() -> None:
    """Run the benchmark and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--rebuild-steps", type=int, default=30)
    args = ap.parse_args()
    sizes = dataclasses.replace(bench.FULL, case_steps=args.steps, replay_steps=args.rebuild_steps, baseline_t=())
    run = bench.case_study_inproc(args.steps)
    c, _ = bench.controller_section(run, sizes)
    sc, result = run["scenario"], run["result"]
    print(f"case study, {args.steps} steps in process: wall {run['wall_s']:.1f} s "
          f"({run['wall_s'] / args.steps * 1e3:.0f} ms per step for {sc.n} agents)")
    print(f"MILP per agent: {c['rows']} rows ({c['rows_after_cuts']} after lazy cuts), {c['cols']} columns, "
          f"{c['binaries']} binaries")
    print("agent   median      p95      max   (solve ms per step)")
    for a in sc.agents:
        st = bench.stats([r.solve_ms for r in result.records if r.agent == a.id])
        print(f"{a.id:5d} {st['median']:8.1f} {st['p95']:8.1f} {st['max']:8.1f}")
    print(f"agent 1, first {c['replay_steps']} steps   median      p95      max   (ms per step, build + solve)")
    for name, key in (("update in place    ", "update_ms"), ("rebuild every step ", "rebuild_ms")):
        st = c[key]
        print(f"{name}  {st['median']:8.1f} {st['p95']:8.1f} {st['max']:8.1f}")
    st = c["strategies"]
    print(f"ratio rebuild / update (median): {c['rebuild_over_update']:.2f}")
    print(f"solve ms, the same {st['steps']} steps   median      p95      max   MILP solves")
    for name in ("baseline", "lp-first"):
        t = st[name]["solve_ms"]
        print(f"{name:20} {t['median']:8.1f} {t['p95']:8.1f} {t['max']:8.1f} {st[name]['milp_solves']:8d}")
    print(f"ratio baseline / lp-first (median): {st['ratio_median']:.1f}; same optimum on "
          f"{st['same_optimum_steps']} of {st['steps']} steps")


if __name__ == "__main__":
    main()
