"""Parameter sweeps: a grid of scenario variants × seeds, one row of metrics per run, and
per-point means with 95 % confidence intervals over the seeds (README, "Sweeps").

A variation is ``KEY=V1,V2,...`` with ``KEY`` a dotted key of the scenario file
(``privacy.mechanism``, ``controller.horizon``, ``estimator.consensus_input``, ``graph.gossip``,
...). ``agents.*.epsilon`` sets the key for every agent, ``agents.2.epsilon`` for agent 2 only;
``KEY*=F1,F2`` multiplies the scenario's value by each factor (for per-agent values, each agent's
own). Values are read as TOML values: ``1``, ``0.5``, ``true``, ``"analytic"`` or a bare word.
Several variations give the grid of every combination. Every point is validated like a scenario
file before anything runs.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import time
import tomllib
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from dpmtl_core import scenario as scenario_mod
from dpmtl_core.scenario import Scenario

#: The per-run metrics, in the order of the CSV columns after the varied keys, the clock and the
#: seed (``est_error_<i>`` per agent come after ``wall_s``). ``rho_coverage`` and ``rho_max_ratio``
#: are :func:`dpmtl_core.metrics.rho_coverage` and :func:`~dpmtl_core.metrics.rho_max_ratio`;
#: ``deadline_misses`` (summed over the agents) and ``data_age_p95`` (periods) are from
#: ``summary["async"]``, NaN for lock-step runs.
METRICS = ("est_error", "rho_coverage", "rho_max_ratio", "certified_from_step", "certified_steps", "fallbacks",
           "agent_specs_met", "system_spec_met", "min_robustness", "energy", "solve_ms_median", "deadline_misses",
           "data_age_p95", "wall_s")

#: How a sweep's runs are simulated: ``lockstep`` by :func:`dpmtl_core.sim.simulate`,
#: ``virtual`` free-running on virtual time by :func:`dpmtl_core.freesim.simulate_free`.
CLOCKS = ("lockstep", "virtual")

#: What ``sweep.png`` plots against the first varied key.
PLOTTED = ("est_error", "certified_from_step", "min_robustness", "energy")


@dataclass(frozen=True)
class Vary:
    """One ``--vary``: a dotted key and its values (factors when ``scale``)."""

    key: str
    values: tuple[Any, ...]
    scale: bool = False

    @property
    def column(self) -> str:
        """The CSV column of this variation (``*`` marks a factor)."""
        return self.key + ("*" if self.scale else "")


def toml_value(text: str) -> Any:
    """``text`` read as a TOML value (``0.05``, ``true``, ``[{agent = 2, at = 3}]``); a bare word
    that is no TOML value is the string itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_vary(text: str) -> Vary:
    """``KEY=V1,V2`` or ``KEY*=F1,F2`` (module docstring); ValueError naming what is wrong."""
    key, sep, values = text.partition("=")
    if not sep or not key or not values:
        raise ValueError(f"--vary {text!r}: expected KEY=V1,V2,... or KEY*=F1,F2,...")
    scale = key.endswith("*")
    key = key.rstrip("*")
    parsed = tuple(toml_value(v.strip()) for v in values.split(","))
    if scale and not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in parsed):
        raise ValueError(f"--vary {text!r}: the factors of {key}* must be numbers")
    if len(set(map(repr, parsed))) != len(parsed):
        raise ValueError(f"--vary {text!r}: a value is repeated")
    return Vary(key, parsed, scale)


@dataclass(frozen=True)
class Point:
    """One grid point: the varied values (by column) and the validated scenario."""

    values: dict[str, Any]
    scenario: Scenario


def grid(base: Scenario, varies: Sequence[Vary], steps: int | None = None) -> list[Point]:
    """Every combination of the variations, each validated: a bad key raises ValueError naming
    it, a bad value the ScenarioError of the point (naming the key, the value and the reason)."""
    columns = [v.column for v in varies]
    if len(set(columns)) != len(columns):
        raise ValueError(f"--vary: a key is varied twice ({', '.join(columns)})")
    out = []
    for combo in itertools.product(*(v.values for v in varies)):
        raw = copy.deepcopy(base.resolved())
        if steps is not None:
            raw["run"]["steps"] = steps
        label = ", ".join(f"{v.column}={x!r}" for v, x in zip(varies, combo))
        for v, x in zip(varies, combo):
            scenario_mod.set_key(raw, v.key, x, v.scale)
        sc = scenario_mod.from_mapping(raw, f"{base.name} with {label or 'no change'}", short_run_ok=True)
        out.append(Point(dict(zip(columns, combo)), sc))
    return out


def _clock(clock: str) -> str:
    if clock not in CLOCKS:
        raise ValueError(f"clock {clock!r}: must be one of {', '.join(CLOCKS)}")
    return clock


def run_key(sc: Scenario, seed: int, clock: str = "lockstep") -> str:
    """The identity of one run: a hash of the resolved scenario, the seed and the clock (the
    resume key). A lock-step run's key hashes no clock, so it is the key it had before the
    clock was an option (a sweep directory of lock-step runs still resumes)."""
    raw = copy.deepcopy(sc.resolved())
    raw["run"]["seed"] = seed
    if _clock(clock) != "lockstep":
        raw["run"]["clock"] = clock
    return hashlib.sha256(json.dumps(raw, sort_keys=True).encode()).hexdigest()[:16]


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def run_metrics(raw: Mapping[str, Any], seed: int, clock: str = "lockstep") -> dict[str, Any]:
    """Simulate the scenario ``raw`` (a resolved mapping) in process with ``seed`` on ``clock``
    (:data:`CLOCKS`) and return its metrics (:data:`METRICS`, plus ``est_error_<i>``). A plain
    function of plain data, so a worker process or a Dask worker can run it with the package alone."""
    from dpmtl_core import metrics

    sc = scenario_mod.from_mapping(raw, "sweep point", short_run_ok=True).with_run(seed=seed)
    start = time.perf_counter()
    if _clock(clock) == "virtual":
        from dpmtl_core import freesim

        result = freesim.simulate_free(sc)
    else:
        from dpmtl_core import sim

        result = sim.simulate(sc)
    wall = time.perf_counter() - start
    s = result.summary
    free = s.get("async")
    per_agent = {f"est_error_{i}": float(np.mean(e)) for i, e in s["estimation_error"].items()}
    specs = [v.get("min_robustness") for v in s["agent_spec"].values()]
    return {
        "est_error": float(np.mean(list(per_agent.values()))) if per_agent else math.nan,
        "certified_from_step": s["certified_from_step"] if s["certified_from_step"] is not None else math.nan,
        "certified_steps": s["certified_steps"],
        "fallbacks": s["fallbacks"],
        "agent_specs_met": all(bool(v.get("satisfied")) for v in s["agent_spec"].values()),
        "system_spec_met": bool(s["system_spec"].get("satisfied")),
        "min_robustness": float(min(specs)) if all(r is not None for r in specs) and specs else math.nan,
        "energy": float(sum(float(np.dot(r.u, r.u)) for r in result.records)),
        "solve_ms_median": s["solve_ms"]["median"],
        "rho_coverage": _nan(metrics.rho_coverage(result.records, sc.n)),
        "rho_max_ratio": _nan(metrics.rho_max_ratio(result.records, sc.n)),
        "deadline_misses": sum(free["deadline_misses"].values()) if free else math.nan,
        "data_age_p95": _nan(free["data_age_periods"]["p95"]) if free else math.nan,
        "wall_s": wall,
        **per_agent,
    }


def interval(values: Iterable[float]) -> tuple[float, float, float]:
    """(mean, low, high) of the two-sided 95 % Student-t interval of the mean; NaN bounds with
    fewer than two finite values."""
    from scipy.special import stdtrit

    x = np.array([float(v) for v in values], dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan, math.nan
    half = float(stdtrit(x.size - 1, 0.975)) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return mean, mean - half, mean + half
