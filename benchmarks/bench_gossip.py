"""Time Boyd's gossip SDP with each installed SDP solver (THEORY §2, DESIGN D6).

For the 4-cycle of the case study, a ring of 16 and an 8×8 grid, prints the median wall-clock
time of :func:`dpmtl_core.gossip.optimal_gossip` (model build, solve and clean-up) per solver,
the λ2 each solver reaches and the λ2 of the uniform design.

    python benchmarks/bench_gossip.py [--repeat N]
"""

from __future__ import annotations

import argparse
import statistics
import time

import cvxpy as cp
import numpy as np

from dpmtl_core.gossip import DEFAULT_SOLVER, SDP_SOLVERS, optimal_gossip, uniform_gossip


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per graph and solver (median reported)")
    args = parser.parse_args()
    solvers = [s for s in SDP_SOLVERS if s in cp.installed_solvers()]
    optimal_gossip(ring(4), solver=solvers[0])  # warm-up: imports and cvxpy's first compile
    print(f"default solver: {DEFAULT_SOLVER}; median of {args.repeat} runs")
    print(f"{'graph':<12} {'n':>3} {'solver':<9} {'median s':>9} {'lambda2':>11} {'uniform':>11}")
    for name, adj in GRAPHS.items():
        uniform = uniform_gossip(adj).lambda2
        for solver in solvers:
            times, lambda2 = [], float("nan")
            for _ in range(args.repeat):
                start = time.perf_counter()
                lambda2 = optimal_gossip(adj, solver=solver).lambda2
                times.append(time.perf_counter() - start)
            print(
                f"{name:<12} {len(adj):>3} {solver:<9} {statistics.median(times):>9.3f} "
                f"{lambda2:>11.7f} {uniform:>11.7f}"
            )


if __name__ == "__main__":
    main()
