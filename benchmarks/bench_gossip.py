"""Time Boyd's gossip SDP: the structured interior-point method against the cvxpy path (docs/design.md D6).

For the 4-cycle of the case study, a ring of 16 and an 8×8 grid, prints the median wall-clock
and CPU time of :func:`dpmtl_core.gossip.optimal_gossip` (model build, solve and clean-up) with
the new default solver and with an old, cvxpy-based one, their ratios (old/new), the λ2 each
reaches (checked equal to 1e-7) and the λ2 of the uniform design.

    python -m benchmarks.bench_gossip [--repeat N] [--old SCS|CLARABEL]

:func:`first_order` measures the designs used above ``FIRST_ORDER_ABOVE`` agents (section
``gossip`` of ``python launch.py bench``).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

import numpy as np

from dpmtl_core.gossip import DEFAULT_SOLVER, SDP_SOLVERS, optimal_gossip, uniform_gossip

#: Largest |λ2(new) − λ2(old)| accepted.
AGREE = 1e-7


def ring(n: int) -> np.ndarray:
    """Adjacency of the cycle C_n."""
    adj = np.zeros((n, n))
    for k in range(n):
        adj[k, (k + 1) % n] = adj[(k + 1) % n, k] = 1
    return adj


def grid(rows: int, cols: int) -> np.ndarray:
    """Adjacency of the rows×cols grid, nodes numbered row by row."""
    n = rows * cols
    adj = np.zeros((n, n))
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            if c + 1 < cols:
                adj[k, k + 1] = adj[k + 1, k] = 1
            if r + 1 < rows:
                adj[k, k + cols] = adj[k + cols, k] = 1
    return adj


GRAPHS = {"4-cycle": ring(4), "ring of 16": ring(16), "8x8 grid": grid(8, 8)}


def timed(adj: np.ndarray, solver: str, repeat: int) -> tuple[float, float, float]:
    """(median wall-clock s, median CPU s, λ2) of ``repeat`` runs of optimal_gossip(adj, solver).

    CPU time is the figure to compare on a busy machine; wall-clock time includes waiting for it.
    """
    wall, cpu, lambda2 = [], [], float("nan")
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        lambda2 = optimal_gossip(adj, solver=solver).lambda2
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu), lambda2


def first_order(small: dict[str, np.ndarray], large: tuple[int, int]) -> dict[str, Any]:
    """The designs used above FIRST_ORDER_ABOVE agents: on the ``small`` graphs (n <= 64) their
    spectral gap 1 − λ2 as a fraction of the SDP optimum's (pairwise P: supergradient against
    IPM; matching classes: cutting planes against SCS), and on the ``large`` grid (rows, cols)
    their design CPU time, λ2 and the gain of the gap over the uniform design."""
    from dpmtl_core.gossip import optimal_matching

    gaps = []
    for name, adj in small.items():
        fo, ipm, uni = optimal_gossip(adj, solver="SUBGRADIENT"), optimal_gossip(adj, solver="IPM"), uniform_gossip(adj)
        cuts, scs = optimal_matching(adj, solver="CUTS"), optimal_matching(adj, solver="SCS")
        gaps.append({"graph": name, "n": len(adj), "pairwise_gap_fraction": (1 - fo.lambda2) / (1 - ipm.lambda2),
                     "uniform_gap_fraction": (1 - uni.lambda2) / (1 - ipm.lambda2),
                     "matching_gap_fraction": (1 - cuts.lambda2) / (1 - scs.lambda2)})
    rows, cols = large
    adj = grid(rows, cols)
    uni = uniform_gossip(adj)
    timings = {}
    for label, design in (("pairwise, SUBGRADIENT", lambda: optimal_gossip(adj, solver="SUBGRADIENT")),
                          ("matching, CUTS", lambda: optimal_matching(adj, solver="CUTS"))):
        start = time.process_time()
        d = design()
        timings[label] = {"cpu_s": time.process_time() - start, "lambda2": d.lambda2}
    timings["pairwise, SUBGRADIENT"]["gap_gain_over_uniform"] = \
        (1 - timings["pairwise, SUBGRADIENT"]["lambda2"]) / (1 - uni.lambda2) - 1
    return {"gaps": gaps, "large": {"graph": f"{rows}x{cols} grid", "n": rows * cols, "designs": timings}}


def first_order_lines(res: dict[str, Any]) -> list[str]:
    """The printed rows of :func:`first_order`."""
    out = [f"{'graph':<12} {'n':>4}  pairwise supergradient / SDP gap  uniform / SDP  matching cuts / SCS"]
    for g in res["gaps"]:
        out.append(f"{g['graph']:<12} {g['n']:>4}  {g['pairwise_gap_fraction']:>31.4f}  "
                   f"{g['uniform_gap_fraction']:>13.4f}  {g['matching_gap_fraction']:>18.6f}")
    big = res["large"]
    for label, d in big["designs"].items():
        extra = f", gap {d['gap_gain_over_uniform']:+.2%} over uniform" if "gap_gain_over_uniform" in d else ""
        out.append(f"{big['graph']} ({big['n']} agents), {label}: {d['cpu_s']:.2f} s CPU, "
                   f"lambda2 {d['lambda2']:.10f}{extra}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per graph and solver (median reported)")
    parser.add_argument("--old", default="SCS", choices=[s for s in SDP_SOLVERS if s != DEFAULT_SOLVER],
                        help="the cvxpy-based solver to compare with")
    args = parser.parse_args()
    new, old = DEFAULT_SOLVER, args.old
    for solver in (new, old):
        optimal_gossip(ring(4), solver=solver)  # warm-up: imports and cvxpy's first compile
    print(f"new: {new}, old: {old} (cvxpy); median of {args.repeat} runs; λ2 must agree to {AGREE:g}")
    print(f"{'graph':<12} {'n':>3} {'new s':>7} {'old s':>7} {'ratio':>6} {'new cpu':>7} {'old cpu':>7} "
          f"{'ratio':>6} {'lambda2 new':>13} {'lambda2 old':>13} {'agree':>5} {'uniform':>11}")
    failed = False
    for name, adj in GRAPHS.items():
        new_s, new_cpu, new_l2 = timed(adj, new, args.repeat)
        old_s, old_cpu, old_l2 = timed(adj, old, args.repeat)
        agree = abs(new_l2 - old_l2) <= AGREE
        failed |= not agree
        print(f"{name:<12} {len(adj):>3} {new_s:>7.3f} {old_s:>7.3f} {old_s / new_s:>6.1f} {new_cpu:>7.3f} "
              f"{old_cpu:>7.3f} {old_cpu / new_cpu:>6.1f} {new_l2:>13.10f} {old_l2:>13.10f} "
              f"{'yes' if agree else 'NO':>5} {uniform_gossip(adj).lambda2:>11.7f}")
    if failed:
        raise SystemExit("λ2 of the new and old solvers differ by more than the tolerance")


if __name__ == "__main__":
    main()
