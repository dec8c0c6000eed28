"""Generated scenarios: a swarm of ``n`` agents on a ring or a grid, for benchmarks and scaling tests.

:func:`swarm` writes the scenario in the file's layout and validates it with
:func:`dpmtl_core.scenario.from_mapping`, so a generated scenario is checked like a file and its
:meth:`~dpmtl_core.scenario.Scenario.resolved` form loads back as the same scenario.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dpmtl_core import gossip
from dpmtl_core.scenario import Scenario, from_mapping


#: Above this many agents :func:`swarm` plans only each agent's own inputs (``others = "zero"``):
#: the cooperative Diff-MILP plans every agent's inputs, so its size grows with n, and already at
#: n = 8 its first solves take seconds (``python launch.py bench`` measures both modes against n).
SWARM_COOPERATIVE_MAX = 4

#: For n > 4 agents the generated swarm gossips in matching rounds with the increment-first
#: order, and R is the smallest number of rounds with sqrt(λ2(E[W_M]))^R ≤ this contraction per
#: step: the bound's floor λ/(1 − λ)·G then stays under a fifth of the increment term G, so ρ falls
#: below what the system task's certificate needs (docs/theory.md §12; README, "Gossip rounds, the
#: update order, and swarms that certify").
SWARM_CONTRACTION = 0.15

#: The geometry of :func:`swarm`: start radius, goal radius, goal half-width, central box
#: half-width, task window, input bound, environment bound.
_SWARM = {"start": 40.0, "goal": 20.0, "goal_half": 4.0, "centre_half": 30.0, "window": 8,
          "u_max": 3.0, "bound": 50.0}


#: The graphs a generated swarm can gossip on, the default first.
GRAPHS = ("ring", "grid")


def swarm(n: int, graph: str = "ring", *, steps: int = 50, seed: int = 0, rows: int | None = None,
          others: str | None = None, rounds: int | None = None, exchange: str | None = None,
          order: str | None = None) -> Scenario:
    """A generated scenario of ``n`` agents gossiping on a ``"ring"`` or a 2-D ``"grid"``.

    The grid is ``rows`` × (n / rows), numbered row by row; without ``rows`` n must be a square
    (rows = √n). So n = 8 and 32 make 2 × 4 and 4 × 8 grids with ``rows = 2`` and ``rows = 4``.

    Agents are single integrators (a = b = c = 1, |u_d| ≤ 3) starting on a circle of radius 40,
    agent i on the ray at angle 2π(i − 1)/n. Agent i's own task is ``F[0,8) in(Goal<i>)``:
    visit, within every 8-step window, the box of half-width 4 centred at radius 20 on its own
    ray. The system task is ``F[0,8) in(Centre)`` over the centroid: visit, within every 8-step
    window, the central box of half-width 30. Both are reachable from the start and compatible:
    the goal's near face is at most 16.1 away per coordinate (with r_min = 0.1), six steps at full
    speed, and every goal box lies inside Centre, so each agent's estimate of the centroid (which
    starts at its own position) is pulled into Centre by the agent's own task; a run measures the
    machinery, not luck.

    The γ_min certificate of the system task: with a = 1 and |u_d| ≤ 3 each agent may move by 3
    per coordinate every step, so with the paper's gossip (one pairwise exchange per step, the
    increment added after it) ρ stays far above Centre's depth of 30 and nothing is certified.
    So for n > 4 the defaults are ``exchange = "matching"``, ``order = "increment-first"`` and
    ``rounds`` = the smallest R with sqrt(λ2)^R ≤ :data:`SWARM_CONTRACTION` for the graph's
    matching design (docs/theory.md §12): 24 for the 8-ring, 394 for the 32-ring, 120 for the
    4 × 8 grid. For n ≤ 4 they are the paper's (1, ``"pairwise"``, ``"paper"``). ``rounds``,
    ``exchange`` and ``order`` override them.

    ``others`` is the controller's choice (``"cooperative"`` | ``"zero"``); by default
    cooperative up to :data:`SWARM_COOPERATIVE_MAX` agents and ``"zero"`` above. The environment
    bound is 50 (tighter big-M than 100); privacy levels ε ∈ {1, 1.5, 2} in turn, δ = 0.1.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    if graph == "ring":
        if rows is not None:
            raise ValueError("rows applies to a grid only")
        edges = [[i, i % n + 1] for i in range(1, n + 1)] if n > 2 else [[1, 2]]
    elif graph == "grid":
        if rows is None:
            side = math.isqrt(n)
            if side * side != n:
                raise ValueError(f"a grid needs a square number of agents, got {n} (or give rows)")
            rows = side
        if isinstance(rows, bool) or not isinstance(rows, int) or rows < 1 or n % rows:
            raise ValueError(f"rows must be a positive divisor of n = {n}, got {rows!r}")
        cols = n // rows
        edges = [[r * cols + c + 1, r * cols + c + 2] for r in range(rows) for c in range(cols - 1)]
        edges += [[r * cols + c + 1, (r + 1) * cols + c + 1] for r in range(rows - 1) for c in range(cols)]
    else:
        raise ValueError(f"graph must be one of {', '.join(map(repr, GRAPHS))}, got {graph!r}")
    if others is None:
        others = "cooperative" if n <= SWARM_COOPERATIVE_MAX else "zero"
    large = n > SWARM_COOPERATIVE_MAX
    exchange = exchange or ("matching" if large else "pairwise")
    order = order or ("increment-first" if large else "paper")
    if rounds is None:
        rounds = _rounds_for(n, edges, exchange) if large else 1
    g = _SWARM
    half, gh, w = g["centre_half"], g["goal_half"], g["window"]
    regions: dict[str, Any] = {"Centre": {"lo": [-half, -half], "hi": [half, half]}}
    agents = []
    for i in range(n):
        ang = 2 * math.pi * i / n
        x, y = g["start"] * math.cos(ang), g["start"] * math.sin(ang)
        gx, gy = g["goal"] * math.cos(ang), g["goal"] * math.sin(ang)
        regions[f"Goal{i + 1}"] = {"lo": [round(gx - gh, 6), round(gy - gh, 6)],
                                   "hi": [round(gx + gh, 6), round(gy + gh, 6)]}
        agents.append({"id": i + 1, "initial": [round(x, 6), round(y, 6)],
                       "formula": f"F[0,{w}) in(Goal{i + 1})", "epsilon": 1.0 + i % 3 * 0.5, "delta": 0.1})
    shape = f"{rows}x{n // rows} grid" if graph == "grid" else "ring"
    data = {
        "scenario": {"name": f"swarm-{graph}-{n}",
                     "description": f"generated: {n} agents on a {shape}, controller.others = {others}"},
        "run": {"steps": steps, "seed": seed},
        "environment": {"dim": 2, "bound": g["bound"]},
        "regions": regions,
        "graph": {"edges": edges, "gossip": "optimal", "rounds": rounds, "exchange": exchange},
        "system": {"formula": f"F[0,{w}) in(Centre)", "gamma_min": 0.9},
        "defaults": {"a": 1.0, "b": 1.0, "c": 1.0, "u_max": g["u_max"], "nu": 1.0},
        "agents": agents,
        "controller": {"others": others},
        "estimator": {"order": order},
    }
    return from_mapping(data, f"swarm({n}, {graph!r})")


def _rounds_for(n: int, edges: list[list[int]], exchange: str) -> int:
    """The smallest R with sqrt(λ2)^R ≤ :data:`SWARM_CONTRACTION` for the graph's design."""
    adj = np.zeros((n, n))
    for i, j in edges:
        adj[i - 1, j - 1] = adj[j - 1, i - 1] = 1
    lam2 = (gossip.optimal_matching(adj).lambda2 if exchange == "matching" else gossip.optimal_gossip(adj).lambda2)
    return max(1, math.ceil(math.log(SWARM_CONTRACTION) / math.log(math.sqrt(lam2))))


__all__ = ["SWARM_CONTRACTION", "SWARM_COOPERATIVE_MAX", "swarm"]
