"""Scenarios: one TOML file describes a whole run (docs/design.md §5).

``load(name_or_path)`` reads a file (or a scenario shipped in ``dpmtl_core/scenarios/``),
checks every key and value before anything runs, and returns a frozen :class:`Scenario`.
Every error is one :class:`ScenarioError` that names the file, the key path and the reason,
e.g. ``case_study.toml: agents[2].delta: must be in (0, 0.5) for the classic mechanism, got 0.7``.

File layout (every section but ``[scenario]`` is optional and falls back to the documented
defaults below; unknown keys are errors, so a typo never silently becomes a default)::

    [scenario]    name, description
    [run]         steps (τ), seed (root of the SeedSequence tree), period_s (T: the period of a
                  free-running agent's clock, s)
    [environment] dim (|D|), bound (S0: public bound |s_d| ≤ S0 on every coordinate)
    [regions]     NAME = { lo = [...], hi = [...] }  (box; ±inf sides allowed)
                  NAME = { a = [...], b = ... }      (half-plane a·x ≤ b)
    [graph]       edges = [[i, j], ...], gossip = "optimal" | "uniform", rounds (R: rounds of
                  gossip per control step; free-running: R wakes per period over the network),
                  exchange = "pairwise" | "matching" (one pair per round, or a whole matching)
    [system]      formula (over the centroid η), gamma_min (γ_min), r_min (robustness the
                  estimate ζ̂_i must keep; default: controller.r_min)
    [defaults]    per-agent defaults: a, b, c, u_max, nu (adjacency radius ν), epsilon, delta
    [[agents]]    id, initial, formula, and any per-agent key of [defaults]
    [privacy]     mechanism = "classic" | "analytic", noise = "seeded" | "os-entropy"
    [estimator]   consensus_input = "public" | "true-state", bound = "sound" | "paper",
                  order = "paper" | "increment-first" (ζ[t] = Wζ[t−1] + Δz[t], or W(ζ[t−1] + Δz[t])),
                  prior_variance (Σ0 per coordinate), lipschitz = [L1, L2]
    [controller]  horizon (H; 0 = the longest formula's), r_min, cost = "quadratic" | "l1",
                  cost_grid, time_limit_s, others = "cooperative" | "zero",
                  encoding = "standard" | "log"
    [network]     free-running runs only (``dpmtl_core.freerun``, ``freesim``): latency_s, jitter_s
                  (a message takes latency_s + jitter_s·U[0, 1) s), loss (probability a message is
                  lost), drift (each clock's rate error is uniform in ±drift), offset_s (each
                  clock's start offset is uniform in [0, offset_s)), lease_s (silence after which
                  a neighbour counts as lost), deadline (the MILP's deadline, a fraction of the
                  period), exchange_timeout_s (0: 2(latency_s + jitter_s) + period_s/2),
                  max_age (periods a late output may be behind and still update its step),
                  decision_copies (copies of each exchange decision an asker sends; 0: as many as
                  the free-running bound needs, ``dpmtl_core.free_bound.decision_copies``)
    [faults]      free-running simulator only: stalls, crashes, slow = [{agent, at, periods}]:
                  agent frozen (SIGSTOP) / killed and rejoined / solving past the deadline for
                  ``periods`` periods from its step ``at``

Agent ids are 1..n in order. Windows in formulas are integer steps, half-open ``[a,b)`` as the
paper's syntax defines (closed ``[a,b]`` is accepted too).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from dpmtl_core import mtl
from dpmtl_core.encoding import ENCODINGS

SHIPPED = "dpmtl_core.scenarios"


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the file, the key path and the reason
    (``file: key: reason``), one line per error when a file has several (:attr:`errors`, up to
    :data:`MAX_ERRORS` of them, then a line saying how many more)."""

    def __init__(self, message: str, errors: Sequence[str] | None = None) -> None:
        super().__init__(message)
        self.errors: tuple[str, ...] = tuple(errors) if errors is not None else (message,)

    @classmethod
    def of(cls, errors: Sequence["ScenarioError"]) -> "ScenarioError":
        """One error of several (each one line or more), the first :data:`MAX_ERRORS` said."""
        lines = [line for e in errors for line in e.errors]
        shown = lines[:MAX_ERRORS]
        if len(lines) > MAX_ERRORS:
            shown.append(f"... and {len(lines) - MAX_ERRORS} more")
        return cls("\n".join(shown), lines)


#: How many errors of one scenario file are reported together.
MAX_ERRORS = 10
#: Most gossip rounds per step (``graph.rounds``). A lock-step output carries one entry per round
#: (``Output.asked``), so this bounds its size on the wire: 4096 entries of at most 5 bytes. The
#: generated 25 × 40 grid asks for about 3,400.
MAX_ROUNDS = 4096


class _Errors:
    """The errors of one file, collected: :meth:`check` runs a validation step and keeps its
    :class:`ScenarioError` (the step's result is then None); :meth:`raise_any` raises them as one."""

    def __init__(self) -> None:
        self.found: list[ScenarioError] = []

    def add(self, error: ScenarioError) -> None:
        self.found.append(error)

    def check(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            return fn(*args)
        except ScenarioError as e:
            self.found.append(e)
            return None

    def raise_any(self) -> None:
        if self.found:
            raise ScenarioError.of(self.found)


# ----------------------------------------------------------------------------------------------
# Checkers: each takes a value from the file and returns it converted, or raises _Bad(reason).
# The file and the key path are added where the error is caught.


class _Bad(Exception):
    """A value's reason for rejection; the caller adds file and key path."""


def _number(lo: float = -math.inf, hi: float = math.inf, *, lo_open: bool = False,
            hi_open: bool = False) -> Callable[[Any], float]:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise _Bad(f"must be a number, got {v!r}")
        try:
            v = float(v)
        except OverflowError:
            raise _Bad("must be finite, got an integer too large for a float") from None
        if not math.isfinite(v):
            raise _Bad(f"must be finite, got {v}")
        if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
            raise _Bad(f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}, got {v:g}")
        return v
    return check


def _integer(lo: int = 0, hi: int | None = None, why: str = "") -> Callable[[Any], int]:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _Bad(f"must be an integer, got {v!r}")
        if v < lo:
            raise _Bad(f"must be >= {lo}, got {v}")
        if hi is not None and v > hi:
            raise _Bad(f"must be <= {hi}{why}, got {v}")
        return v
    return check


def _choice(*options: str) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if v not in options:
            raise _Bad(f"must be one of {', '.join(repr(o) for o in options)}, got {v!r}")
        return v
    check.options = options  # type: ignore[attr-defined]  # read by choices()
    return check


def _text(v: Any) -> str:
    if not isinstance(v, str):
        raise _Bad(f"must be a string, got {v!r}")
    return v


def _vector(v: Any, *, allow_inf: bool = False) -> tuple[float, ...]:
    if not isinstance(v, list) or not v:
        raise _Bad(f"must be a non-empty list of numbers, got {v!r}")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise _Bad(f"must be a list of numbers, got {v!r}")
        try:
            x = float(x)
        except OverflowError:
            raise _Bad("must be finite, got an integer too large for a float") from None
        if math.isnan(x):
            raise _Bad(f"must be a list of numbers, got {v!r}")
        if not allow_inf and not math.isfinite(x):
            raise _Bad(f"must be finite, got {v!r}")
        out.append(x)
    return tuple(out)


def _same(v: Any) -> Any:
    return v


def _lipschitz(v: Any) -> tuple[float, float]:
    lip = _vector(v)
    if len(lip) != 2 or min(lip) <= 0:
        raise _Bad(f"must be [L1, L2] with both > 0, got {list(lip)}")
    return lip[0], lip[1]


def _faults(v: Any) -> tuple[tuple[int, int, int], ...]:
    """[{agent, at, periods}, ...] as (agent, at, periods) triples; the agent ids and steps are
    checked against the run in :func:`from_mapping`."""
    if not isinstance(v, list):
        raise _Bad(f"must be a list of {{agent, at, periods}} tables, got {v!r}")
    out = []
    for k, entry in enumerate(v):
        if not isinstance(entry, dict) or set(entry) != {"agent", "at", "periods"}:
            raise _Bad(f"entry {k}: must be a table with exactly the keys agent, at, periods, got {entry!r}")
        for key, lo in (("agent", 1), ("at", 0), ("periods", 1)):
            x = entry[key]
            if isinstance(x, bool) or not isinstance(x, int) or x < lo:
                raise _Bad(f"entry {k}: {key} must be an integer >= {lo}, got {x!r}")
        out.append((entry["agent"], entry["at"], entry["periods"]))
    return tuple(out)


def _fault_tables(v: tuple[tuple[int, int, int], ...]) -> list[dict[str, int]]:
    return [{"agent": a, "at": t, "periods": p} for a, t, p in v]


def _listed(v: Any) -> Any:
    """A value as the file writes it: tuples become lists."""
    return [_listed(x) for x in v] if isinstance(v, tuple) else v


_REQUIRED = object()


def _key(path: str, check: Callable[[Any], Any] = _same, default: Any = _REQUIRED, *,
         out: Callable[[Any], Any] = _listed, **kw: Any) -> Any:
    """A field read from the file at ``path`` (``"section.key"``, or a whole section): its check,
    its default (or required), and how :meth:`Scenario.resolved` writes it back."""
    return field(metadata={"path": path, "check": check, "default": default, "out": out}, **kw)


def _resolved(obj: Any, flat: bool = False) -> dict[str, Any]:
    """The fields of ``obj`` that come from the file, in the file's layout: nested by section,
    or ``flat`` (an agent's keys, whose defaults come from the ``[defaults]`` section)."""
    out: dict[str, Any] = {}
    for f in fields(obj):
        if "path" not in f.metadata:
            continue
        section, _, key = f.metadata["path"].rpartition(".")
        value = f.metadata["out"](getattr(obj, f.name))
        if section and not flat:
            out.setdefault(section, {})[key] = value
        else:
            out[key] = value
    return out


@dataclass(frozen=True)
class AgentSpec:
    """One agent: scalar dynamics s[t+1] = a s[t] + b u[t], output y = c s, |u_d| ≤ u_max.

    The keys a … delta are those of the ``[defaults]`` section, which any agent may override."""

    id: int = _key("id")
    initial: tuple[float, ...] = _key("initial")
    formula_text: str = _key("formula")
    formula: mtl.Formula = field(compare=False, repr=False)
    a: float = _key("defaults.a", _number(), 1.0)
    b: float = _key("defaults.b", _number(), 1.0)
    c: float = _key("defaults.c", _number(), 1.0)
    u_max: float = _key("defaults.u_max", _number(0, lo_open=True), 1.0)
    nu: float = _key("defaults.nu", _number(0, lo_open=True), 1.0)
    epsilon: float = _key("defaults.epsilon", _number(0, lo_open=True), 1.0)
    delta: float = _key("defaults.delta", _number(0, 1, lo_open=True, hi_open=True), 0.1)


def _region_dict(region: mtl.Region) -> dict[str, Any]:
    if isinstance(region, mtl.Box):
        return {"lo": [float(x) for x in region.lo], "hi": [float(x) for x in region.hi]}
    return {"a": [float(x) for x in region.a], "b": float(region.b)}


@dataclass(frozen=True)
class Scenario:
    """A validated run description. Build with :func:`load`; change with :meth:`with_run`.

    Each field that comes from the file declares its key, check and default here, once; the
    loader and :meth:`resolved` read those declarations."""

    name: str = _key("scenario.name", _text)
    description: str = _key("scenario.description", _text, "")
    source: str
    steps: int = _key("run.steps", _integer(1), 500)
    seed: int = _key("run.seed", _integer(0), 0)
    dim: int = _key("environment.dim", _integer(1), 2)
    bound: float = _key("environment.bound", _number(0, lo_open=True), 100.0)
    regions: Mapping[str, mtl.Region] = _key(  # default: no regions
        "regions", default={}, out=lambda rs: {k: _region_dict(r) for k, r in rs.items()}, repr=False)
    edges: tuple[tuple[int, int], ...] = _key("graph.edges")
    gossip: str = _key("graph.gossip", _choice("optimal", "uniform"), "optimal")
    rounds: int = _key("graph.rounds", _integer(1, MAX_ROUNDS, ": a lock-step output names one partner per round"), 1)
    exchange: str = _key("graph.exchange", _choice("pairwise", "matching"), "pairwise")
    system_text: str = _key("system.formula", _text, "true")
    system: mtl.Formula = field(compare=False, repr=False)
    gamma_min: float = _key("system.gamma_min", _number(0, 1, hi_open=True), 0.9)
    system_r_min: float = _key("system.r_min", _number(0, lo_open=True), None)  # None: controller.r_min
    agents: tuple[AgentSpec, ...] = _key("agents", out=lambda agents: [_resolved(a, flat=True) for a in agents])
    mechanism: str = _key("privacy.mechanism", _choice("classic", "analytic"), "classic")
    noise: str = _key("privacy.noise", _choice("seeded", "os-entropy"), "seeded")
    consensus_input: str = _key("estimator.consensus_input", _choice("public", "true-state"), "public")
    bound_variant: str = _key("estimator.bound", _choice("sound", "paper"), "sound")
    order: str = _key("estimator.order", _choice("paper", "increment-first"), "paper")
    prior_variance: float = _key("estimator.prior_variance", _number(0, lo_open=True), 1e4)
    lipschitz: tuple[float, float] = _key("estimator.lipschitz", _lipschitz, (1.0, 1.0))
    horizon: int = _key("controller.horizon", _integer(0), 0)  # 0: the longest formula's
    r_min: float = _key("controller.r_min", _number(0, lo_open=True), 0.1)
    cost: str = _key("controller.cost", _choice("quadratic", "l1"), "quadratic")
    cost_grid: int = _key("controller.cost_grid", _integer(3), 33)
    time_limit_s: float = _key("controller.time_limit_s", _number(0, lo_open=True), 5.0)
    others: str = _key("controller.others", _choice("cooperative", "zero"), "cooperative")
    encoding: str = _key("controller.encoding", _choice(*ENCODINGS), ENCODINGS[0])
    period_s: float = _key("run.period_s", _number(0, lo_open=True), 1.0)
    latency_s: float = _key("network.latency_s", _number(0), 0.0)
    jitter_s: float = _key("network.jitter_s", _number(0), 0.0)
    loss: float = _key("network.loss", _number(0, 1, hi_open=True), 0.0)
    drift: float = _key("network.drift", _number(0, 0.1), 0.0)
    offset_s: float = _key("network.offset_s", _number(0), 0.0)
    lease_s: float = _key("network.lease_s", _number(0, lo_open=True), 10.0)
    deadline: float = _key("network.deadline", _number(0, 1, lo_open=True), 0.8)
    exchange_timeout_s: float = _key("network.exchange_timeout_s", _number(0), 0.0)
    max_age: int = _key("network.max_age", _integer(1), 16)
    decision_copies: int = _key("network.decision_copies", _integer(0), 0)   # 0: as many as the bound needs
    stalls: tuple[tuple[int, int, int], ...] = _key("faults.stalls", _faults, (), out=_fault_tables)
    crashes: tuple[tuple[int, int, int], ...] = _key("faults.crashes", _faults, (), out=_fault_tables)
    slow: tuple[tuple[int, int, int], ...] = _key("faults.slow", _faults, (), out=_fault_tables)
    raw: Mapping[str, Any] = field(compare=False, repr=False)

    @property
    def exchange_timeout(self) -> float:
        """How long (s) a free-running agent waits for its partner's reply."""
        return self.exchange_timeout_s or 2 * (self.latency_s + self.jitter_s) + self.period_s / 2

    @property
    def n(self) -> int:
        """Number of agents |Z|."""
        return len(self.agents)

    @property
    def adjacency(self) -> np.ndarray:
        """0/1 adjacency matrix, agent ids 1..n mapped to rows 0..n-1."""
        adj = np.zeros((self.n, self.n), dtype=int)
        for i, j in self.edges:
            adj[i - 1, j - 1] = adj[j - 1, i - 1] = 1
        return adj

    def neighbours(self, agent: int) -> tuple[int, ...]:
        """Ids of ``agent``'s graph neighbours, ascending."""
        return self._neighbour_lists.get(agent, ())

    @functools.cached_property
    def _neighbour_lists(self) -> dict[int, tuple[int, ...]]:
        """Every agent's neighbours, once (the simulator asks for each message it sends)."""
        out: dict[int, set[int]] = {}
        for i, j in self.edges:
            out.setdefault(i, set()).add(j)
            out.setdefault(j, set()).add(i)
        return {a: tuple(sorted(js)) for a, js in out.items()}

    def with_run(self, steps: int | None = None, seed: int | None = None) -> "Scenario":
        """The same scenario with another run length or seed (validated like the file).

        Unlike a file, an override may ask for fewer steps than the horizon H (a smoke run):
        the plans still look 2H ahead, and the summary marks the specs as not evaluated."""
        raw = {k: dict(v) if isinstance(v, dict) else v for k, v in self.raw.items()}
        run = dict(raw.get("run", {}))
        if steps is not None:
            run["steps"] = steps
        if seed is not None:
            run["seed"] = seed
        raw["run"] = run
        return from_mapping(raw, self.source, short_run_ok=True)

    def resolved(self) -> dict[str, Any]:
        """The scenario as a plain mapping (the file's layout) with every default filled in."""
        return _resolved(self)

    def __hash__(self) -> int:
        """Equal scenarios hash alike, so a scenario can key a dict or a cache: 8 bytes of the
        SHA-256 of its resolved mapping as canonical JSON, computed once (the same in every
        process, so a scenario that was pickled with it keeps a valid hash)."""
        return self._hash

    @functools.cached_property
    def _hash(self) -> int:
        text = json.dumps(self.resolved(), sort_keys=True, default=repr).encode()
        return int.from_bytes(hashlib.sha256(text).digest()[:8], "little", signed=True)

    def with_values(self, changes: Mapping[str, Any]) -> "Scenario":
        """The scenario with dotted keys set (as in the file: ``{"privacy.mechanism":
        "analytic", "agents.*.epsilon": 2.0}``; see :func:`set_key`), validated like a file."""
        raw = copy.deepcopy(self.resolved())
        for key, value in changes.items():
            set_key(raw, key, value)
        label = ", ".join(f"{k}={v!r}" for k, v in changes.items())
        return from_mapping(raw, f"{self.source} with {label}", short_run_ok=True)


def _sections(*classes: type) -> dict[str, dict[str, Any]]:
    """section -> key -> field, for every ``"section.key"`` field of ``classes``, in order."""
    out: dict[str, dict[str, Any]] = {}
    for cls in classes:
        for f in fields(cls):
            section, _, key = f.metadata.get("path", "").rpartition(".")
            if section:
                out.setdefault(section, {})[key] = f
    return out


_SECTIONS = _sections(Scenario, AgentSpec)
_AGENT_KEYS = {f.metadata["path"].rpartition(".")[2] for f in fields(AgentSpec) if "path" in f.metadata}
_TOP = set(_SECTIONS) | {"regions", "agents"}


def set_key(raw: dict[str, Any], key: str, value: Any, scale: bool = False) -> None:
    """Set dotted ``key`` (``section.key``, ``agents.*.key`` for every agent, ``agents.ID.key``
    for one) in a resolved scenario mapping, in place; ``scale``: multiply the value there by
    ``value``. ValueError naming the key when there is no such key."""
    parts = key.split(".")
    if parts[0] == "agents":
        if len(parts) != 3:
            raise ValueError(f"{key}: expected agents.*.KEY or agents.ID.KEY")
        who, field = parts[1], parts[2]
        ids = [a["id"] for a in raw["agents"]]
        if who != "*" and (not who.isdigit() or int(who) not in ids):
            raise ValueError(f"{key}: no agent with id {who} (ids: {', '.join(map(str, ids))})")
        targets = [a for a in raw["agents"] if who == "*" or a["id"] == int(who)]
        for a in targets:
            if field not in a:
                raise ValueError(f"{key}: agents have no key {field!r} (known: {', '.join(a)})")
            a[field] = a[field] * value if scale else value
        return
    if len(parts) != 2 or parts[0] not in raw or not isinstance(raw[parts[0]], dict):
        raise ValueError(f"{key}: expected SECTION.KEY with a section of the scenario "
                         f"({', '.join(k for k, v in raw.items() if isinstance(v, dict))}) or agents.*.KEY")
    section, field = parts
    if field not in raw[section]:
        raise ValueError(f"{key}: section [{section}] has no key {field!r} (known: {', '.join(raw[section])})")
    if scale:
        current = raw[section][field]
        if not isinstance(current, (int, float)) or isinstance(current, bool):
            raise ValueError(f"{key}*: the scenario's value {current!r} is not a number")
        value = current * value
    raw[section][field] = value


def shipped() -> list[str]:
    """Names of the scenarios shipped with the package."""
    return sorted(p.name[:-5] for p in resources.files(SHIPPED).iterdir() if p.name.endswith(".toml"))


def load(name_or_path: str | Path, *, steps: int | None = None, seed: int | None = None) -> Scenario:
    """Load and validate a scenario file, or a shipped scenario by name (see :func:`shipped`);
    ``steps`` and ``seed`` override the file's run (:meth:`Scenario.with_run`)."""
    sc = _load(name_or_path)
    return sc if steps is None and seed is None else sc.with_run(steps=steps, seed=seed)


def _load(name_or_path: str | Path) -> Scenario:
    path = Path(name_or_path)
    if path.suffix not in (".toml", ".json") and str(name_or_path) in shipped():
        res = resources.files(SHIPPED) / f"{name_or_path}.toml"
        return from_mapping(_parse_toml(res.read_text(encoding="utf-8"), res.name), res.name)
    if not path.is_file():
        known = ", ".join(shipped())
        raise ScenarioError(f"{name_or_path}: no such scenario file, and not a shipped scenario ({known})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read the file: {exc}") from None
    if path.suffix == ".json":
        import json

        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"{path}: line {exc.lineno}: {exc.msg}") from None
    else:
        data = _parse_toml(text, str(path))
    return from_mapping(data, str(path))


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None


# ----------------------------------------------------------------------------------------------
# Validation: one generic pass over each section's declared keys, then what needs several keys.


def _section(data: Mapping[str, Any], name: str, err: Callable[[str, str], ScenarioError],
             errors: _Errors | None = None) -> dict[str, Any]:
    """The keys of section ``name``, checked, defaults filled in, by field name. With ``errors``,
    every bad key of the section is collected there (and left out of the result); without, the
    first is raised."""
    def bad(e: ScenarioError) -> None:
        if errors is None:
            raise e
        errors.add(e)

    table = data.get(name, {})
    if not isinstance(table, dict):
        bad(err(name, f"must be a table, got {type(table).__name__}"))
        return {}
    keys = _SECTIONS[name]
    for key in table:
        if key not in keys:
            bad(err(f"{name}.{key}", f"unknown key; known: {', '.join(keys)}"))
    out = {}
    for key, f in keys.items():
        if key not in table:
            if f.metadata["default"] is _REQUIRED:
                bad(err(f"{name}.{key}", "is required"))
                continue
            out[f.name] = f.metadata["default"]
            continue
        try:
            out[f.name] = f.metadata["check"](table[key])
        except _Bad as reason:
            bad(err(f"{name}.{key}", str(reason)))
    return out


def from_mapping(data: Mapping[str, Any], source: str = "<scenario>", *, short_run_ok: bool = False) -> Scenario:
    """Validate a parsed scenario mapping (the TOML file's layout) into a :class:`Scenario`.

    ``short_run_ok`` admits ``run.steps`` < H (see :meth:`Scenario.with_run`)."""

    def err(path: str, reason: str) -> ScenarioError:
        return ScenarioError(f"{source}: {path}: {reason}")

    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: must be a table of sections")
    # Every error of the file is collected (each key's own checks, then those across keys that
    # the keys they need allow) and raised together: one line each, up to MAX_ERRORS.
    errors = _Errors()
    for key in data:
        if key not in _TOP:
            errors.add(err(key, f"unknown section; known: {', '.join(sorted(_TOP))}"))
    v = {name: _section(data, name, err, errors) for name in _SECTIONS}
    defaults = v.pop("defaults")
    v = {k: x for section in v.values() for k, x in section.items()}
    if not {"dim", "bound", "mechanism"} <= v.keys() or len(defaults) < len(_SECTIONS["defaults"]):
        errors.raise_any()   # the agents and regions cannot be checked without these
    dim, bound = v["dim"], v["bound"]

    regions = errors.check(_regions, data.get("regions", {}), dim, err)
    if regions is None:
        errors.raise_any()
    agents = _agents(data.get("agents"), defaults, regions, dim, bound, v["mechanism"], err, errors)
    listed = data.get("agents")
    n_listed = len(listed) if isinstance(listed, list) else 0
    edges = errors.check(_edges, v["edges"], n_listed, err) if "edges" in v and n_listed else None
    system = errors.check(_formula, v["system_text"], regions, dim, "system.formula", err) \
        if "system_text" in v else None
    for kind in ("stalls", "crashes", "slow"):
        for k, (agent, at, periods) in enumerate(v.get(kind, ())):
            if n_listed and agent > n_listed:
                errors.add(err(f"faults.{kind}[{k}].agent", f"agent {agent} is not defined (ids are 1..{n_listed})"))
            if "steps" in v and at + periods > v["steps"] and not short_run_ok:
                errors.add(err(f"faults.{kind}[{k}]", f"steps {at}..{at + periods - 1} go past the run ({v['steps']} steps)"))
            if kind == "crashes" and at == 0:
                errors.add(err(f"faults.{kind}[{k}].at", "an agent can crash at step 1 at the earliest"))
    errors.raise_any()
    assert system is not None and edges is not None

    longest = max([a.formula.horizon for a in agents] + [system.horizon])
    horizon = v["horizon"] or longest
    if horizon < longest:
        errors.add(err("controller.horizon", f"must be at least the longest formula horizon H(φ) = {longest}, got {horizon}"))
    elif horizon > v["steps"] and not short_run_ok:
        errors.add(err("run.steps", f"the run ({v['steps']} steps) is shorter than the horizon H = {horizon}"))
    errors.raise_any()
    if v["system_r_min"] is None:
        v["system_r_min"] = v["r_min"]
    v.update(regions=regions, agents=agents, edges=edges, system=system, horizon=horizon)
    return Scenario(source=source, raw=_plain(data), **v)


def _plain(data: Any) -> Any:
    """A deep copy of the parsed mapping, so later edits of the caller's dict change nothing."""
    if isinstance(data, Mapping):
        return {k: _plain(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_plain(v) for v in data]
    return data


def _regions(table: Any, dim: int, err: Callable[[str, str], ScenarioError]) -> dict[str, mtl.Region]:
    if not isinstance(table, dict):
        raise err("regions", "must be a table of NAME = { lo, hi } or NAME = { a, b }")
    out: dict[str, mtl.Region] = {}
    for name, spec in table.items():
        path = f"regions.{name}"
        if not name.isidentifier():
            raise err(path, "a region name must be letters, digits and _ (not starting with a digit)")
        if not isinstance(spec, dict):
            raise err(path, "must be a table { lo = [...], hi = [...] } or { a = [...], b = ... }")
        try:
            if set(spec) == {"lo", "hi"}:
                lo, hi = _vector(spec["lo"], allow_inf=True), _vector(spec["hi"], allow_inf=True)
                region: mtl.Region = mtl.Box(lo, hi)
            elif set(spec) == {"a", "b"}:
                region = mtl.HalfPlane(_vector(spec["a"]), _number()(spec["b"]))
            else:
                raise _Bad(f"must have keys lo, hi (box) or a, b (half-plane), got {', '.join(spec) or 'none'}")
        except (_Bad, ValueError) as bad:
            raise err(path, str(bad)) from None
        if region.dim != dim:
            raise err(path, f"has dimension {region.dim}, the environment has dim = {dim}")
        out[name] = region
    return out


def _formula(text: str, regions: Mapping[str, mtl.Region], dim: int, path: str,
             err: Callable[[str, str], ScenarioError]) -> mtl.Formula:
    try:
        return mtl.parse(text, regions, dim=dim)
    except ValueError as exc:
        raise err(path, str(exc)) from None


def _agents(table: Any, defaults: dict[str, Any], regions: Mapping[str, mtl.Region], dim: int,
            bound: float, mechanism: str, err: Callable[[str, str], ScenarioError],
            errors: _Errors | None = None) -> tuple[AgentSpec, ...]:
    """The ``[[agents]]`` entries, checked. With ``errors``, the errors of every entry are
    collected there (an entry with one is left out); without, the first is raised."""
    collect = _Errors() if errors is None else errors
    out: list[AgentSpec | None] = []
    if not isinstance(table, list) or not table:
        collect.add(err("agents", "at least one [[agents]] entry is required"))
    else:
        out = [collect.check(_agent, k, entry, defaults, regions, dim, bound, mechanism, err)
               for k, entry in enumerate(table)]
    if errors is None:
        collect.raise_any()
    return tuple(a for a in out if a is not None)


def _agent(k: int, entry: Any, defaults: dict[str, Any], regions: Mapping[str, mtl.Region], dim: int,
           bound: float, mechanism: str, err: Callable[[str, str], ScenarioError]) -> AgentSpec:
    """Entry ``k`` of ``[[agents]]``; its errors (every key's) raised together."""
    path = f"agents[{k}]"
    if not isinstance(entry, dict):
        raise err(path, "must be a table")
    errors = _Errors()
    for key in entry:
        if key not in _AGENT_KEYS:
            errors.add(err(f"{path}.{key}", f"unknown key; known: {', '.join(sorted(_AGENT_KEYS))}"))
    for key in ("id", "initial", "formula"):
        if key not in entry:
            errors.add(err(f"{path}.{key}", "is required"))
    if "id" in entry and (isinstance(entry["id"], bool) or not isinstance(entry["id"], int) or entry["id"] != k + 1):
        errors.add(err(f"{path}.id", f"agent ids must be 1..n in order; expected {k + 1}, got {entry['id']!r}"))
    values = dict(defaults)
    for key, f in _SECTIONS["defaults"].items():
        if key in entry:
            try:
                values[f.name] = f.metadata["check"](entry[key])
            except _Bad as bad:
                errors.add(err(f"{path}.{key}", str(bad)))
    if mechanism == "classic" and not values["delta"] < 0.5:
        where, used = (f"{path}.delta", "") if "delta" in entry else ("defaults.delta", f" (used by {path})")
        errors.add(err(where, f"must be in (0, 0.5) for the classic mechanism, got {values['delta']:g}{used}"))
    initial = None
    if "initial" in entry:
        try:
            initial = _vector(entry["initial"])
        except _Bad as bad:
            errors.add(err(f"{path}.initial", str(bad)))
        else:
            if len(initial) != dim:
                errors.add(err(f"{path}.initial", f"must have {dim} coordinates (environment.dim), got {len(initial)}"))
            elif max(abs(x) for x in initial) > bound:
                errors.add(err(f"{path}.initial",
                               f"{list(initial)} is outside the environment bound |s_d| <= {bound:g}"))
    formula = None
    if "formula" in entry:
        if not isinstance(entry["formula"], str):
            errors.add(err(f"{path}.formula", f"must be a string, got {entry['formula']!r}"))
        else:
            formula = errors.check(_formula, entry["formula"], regions, dim, f"{path}.formula", err)
    errors.raise_any()
    return AgentSpec(id=k + 1, initial=initial, formula_text=entry["formula"], formula=formula, **values)


def _edges(value: Any, n: int, err: Callable[[str, str], ScenarioError]) -> tuple[tuple[int, int], ...]:
    if not isinstance(value, list):
        raise err("graph.edges", f"must be a list of [i, j] pairs, got {value!r}")
    edges: set[tuple[int, int]] = set()
    for k, e in enumerate(value):
        path = f"graph.edges[{k}]"
        if (not isinstance(e, list) or len(e) != 2
                or any(isinstance(x, bool) or not isinstance(x, int) for x in e)):
            raise err(path, f"must be a pair of agent ids [i, j], got {e!r}")
        i, j = e
        for x in (i, j):
            if not 1 <= x <= n:
                raise err(path, f"agent {x} is not defined (ids are 1..{n})")
        if i == j:
            raise err(path, f"self-loop on agent {i}")
        edges.add((min(i, j), max(i, j)))
    _check_connected(edges, n, err)
    return tuple(sorted(edges))


def _check_connected(edges: set[tuple[int, int]], n: int, err: Callable[[str, str], ScenarioError]) -> None:
    parent = list(range(n + 1))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for i, j in edges:
        parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for x in range(1, n + 1):
        groups.setdefault(find(x), []).append(x)
    if len(groups) > 1:
        parts = "; ".join("{" + ", ".join(map(str, g)) + "}" for g in groups.values())
        raise err("graph.edges", f"the graph is not connected: components {parts}")


def choices(path: str) -> tuple[str, ...]:
    """The values a key with a fixed set of them may take, as its declaration in :class:`Scenario`
    or :class:`AgentSpec` lists them (the default first), e.g. ``choices("privacy.mechanism") ==
    ("classic", "analytic")``: for command-line options that set such a key. ValueError for a
    path that is not such a key."""
    for cls in (Scenario, AgentSpec):
        for f in fields(cls):
            if f.metadata.get("path") == path:
                options = getattr(f.metadata["check"], "options", None)
                if options is None:
                    raise ValueError(f"{path}: not a key with a fixed set of values")
                return options
    raise ValueError(f"{path}: no such scenario key")


def to_toml(data: Mapping[str, Any], header: str = "") -> str:
    """A scenario mapping (the file's layout, e.g. :attr:`Scenario.raw`) as the text of a TOML
    file that :func:`load` reads back to the same scenario: a table per section, a list of
    tables (``agents``) as ``[[agents]]``, nested tables (regions) inline; ``header`` lines
    become comments at the top. Floats keep every digit (``repr``); ±inf are TOML's ``inf``."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            f = float(v)
            return ("inf" if f > 0 else "-inf") if math.isinf(f) else "nan" if math.isnan(f) else repr(f)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
        if isinstance(v, Mapping):
            return "{" + ", ".join(f"{_toml_key(k)} = {value(x)}" for k, x in v.items()) + "}"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def table(name: str, body: Mapping[str, Any], brackets: str) -> list[str]:
        return [f"{brackets[0]}{name}{brackets[1]}"] + [f"{_toml_key(k)} = {value(v)}" for k, v in body.items()] + [""]

    lines = [f"# {line}".rstrip() for line in header.splitlines()] + ([""] if header else [])
    for name, section in data.items():
        if isinstance(section, Mapping):
            lines += table(name, section, "[]")
        elif isinstance(section, (list, tuple)) and section and all(isinstance(x, Mapping) for x in section):
            for item in section:
                lines += table(name, item, ("[[", "]]"))
        else:
            raise TypeError(f"section {name!r} must be a table or a list of tables")
    return "\n".join(lines)


def _toml_key(k: object) -> str:
    k = str(k)
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else '"' + k.replace("\\", "\\\\").replace('"', '\\"') + '"'


__all__ = ["AgentSpec", "Scenario", "ScenarioError", "choices", "from_mapping", "load", "shipped", "to_toml"]
