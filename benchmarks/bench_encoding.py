"""Size and speed of the MTL encoding on the case study's agent-level task.

Agent 1 of the paper's case study: φ = F[5,10) in(R1) & G[0,15) in(Q3), with R1 = [−10, 10]² and
Q3 the (−, −) quadrant, imposed with margin r_min = 0.1 at every start j = 0 … 14 of a
30-sample horizon (states s[0..29], inputs u[0..28] ∈ [−2, 2]²), dynamics
s[k+1] = 0.1 s[k] + 0.1 u[k] from s[0] = (−100, −100), state bounds |s| <= 100, and the
tangent-cut cost (m = 33) for Σ‖u‖².

Prints the model size, the time to encode and to pass the model, the time to update all margins
in place, and the median solve time over 20 solves. Run: ``python -m benchmarks.bench_encoding``.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from dpmtl_core.encoding import MILP, encode, quadratic_cost, solve
from dpmtl_core.mtl import Box, parse

STEPS = 30
STARTS = range(15)
A, B = 0.1, 0.1
U_MAX, S_BOUND, R_MIN, GRID = 2.0, 100.0, 0.1, 33
REPEATS = 20


def build_model():
    """The MILP, its formula encoding and the input columns."""
    regions = {"R1": Box([-10, -10], [10, 10]), "Q3": Box([-np.inf, -np.inf], [0, 0])}
    formula = parse("F[5,10) in(R1) & G[0,15) in(Q3)", regions, dim=2)
    milp = MILP()
    s = milp.add_vars(STEPS * 2, -S_BOUND, S_BOUND).reshape(STEPS, 2)
    u = milp.add_vars((STEPS - 1) * 2, -U_MAX, U_MAX).reshape(STEPS - 1, 2)
    milp.set_bounds(s[0], [-100.0, -100.0], [-100.0, -100.0])
    # s[k+1] − A s[k] − B u[k] = 0
    n = (STEPS - 1) * 2
    rows = np.repeat(np.arange(n), 3)
    cols = np.column_stack([s[1:].ravel(), s[:-1].ravel(), u.ravel()]).ravel()
    vals = np.tile([1.0, -A, -B], n)
    milp.add_rows(0.0, np.zeros(n), (rows, cols, vals))
    encoding = encode(milp, formula, s, STARTS, R_MIN)
    quadratic_cost(milp, u.ravel(), U_MAX, GRID)
    return milp, encoding, u


def main() -> None:
    t0 = time.perf_counter()
    milp, encoding, u = build_model()
    encode_ms = (time.perf_counter() - t0) * 1e3
    build_times, solve_times, result = [], [], None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        highs = milp.build()
        build_times.append((time.perf_counter() - t0) * 1e3)
        result = solve(highs)
        solve_times.append(result.solve_ms)
    t0 = time.perf_counter()
    encoding.set_margin(highs, 0.2)
    update_ms = (time.perf_counter() - t0) * 1e3
    plan = result.x[u].reshape(-1, 2)
    print(f"formula       {encoding.formula}  at starts 0..{max(STARTS)}, margin {R_MIN}")
    print(f"binaries      {milp.integer.sum()}")
    print(f"rows          {milp.num_rows}")
    print(f"columns       {milp.num_cols}")
    print(f"encode ms     {encode_ms:.2f}  (model construction in Python)")
    print(f"build ms      {statistics.median(build_times):.2f}  (passModel, median of {REPEATS})")
    print(f"update ms     {update_ms:.2f}  (set_margin in place)")
    print(f"solve ms      {statistics.median(solve_times):.2f}  (median of {REPEATS})")
    print(f"status        {result.status}, objective {result.objective:.6f}", end="")
    print(f", true Σu² of the plan {np.sum(plan**2):.6f}")


if __name__ == "__main__":
    main()
