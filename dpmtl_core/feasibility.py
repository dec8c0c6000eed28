"""Why a task cannot hold: the pre-run check of the initial states, and the explanation of an
infeasible Diff-MILP (README, "Infeasible tasks, explained").

Both name predicates: the leaves of a formula (``in(Big)``, ``x <= 3``), by their text in
negation normal form, the formula they belong to (the agent's own φ_i, or the system formula φ_s),
the times and the amounts in state units (how far the leaf's robustness falls short of the margin
the MILP asks of it: ``r_min`` for φ_i).

**The initial state** (:func:`initial_findings`, :func:`initial_warnings`; inside :func:`explain`
the step's current state). The formula is evaluated at start 0 with the known sample (the
initial state) at its true robustness and every later sample as if the plan could put it
anywhere (robustness +inf). If even that optimistic value misses the margin, no plan can help
and the state decides it, with no solve. What is reported is the cheapest repair: the known
(leaf, time) pairs whose robustness would have to rise, and by how much, for the optimistic
value to meet the margin (an AND, a G and an until's left side add their operands' repairs; an
OR, an F and the choice of an until's instant take the cheapest). Example: agent 3 at
s = (20, −40) with ``in(Big) U[0,20) in(Mid)``, Big = |s_d| ≤ 30. The until at t = 0 needs in(Mid)
at 0, or in(Big) at 0 (the left side holds on [0, t') for the instant t' > 0 that in(Mid) is
reached); in(Big) is false there by 10 and in(Mid) by more, so: "in(Big) is false at t = 0 by
10". The system formula is checked on the true centroid η[0] with margin 0 (the run table's
test); its MILP form is on each agent's estimate ζ̂_i, which the check per step covers.

**The relaxation** (:func:`relax`), when the current state alone does not decide it (a region
the inputs cannot reach in the window, a system task that the own one rules out, ...). A copy of
the step's MILP exactly as the controller's last attempt left it (this step's initial values and
bounds, the margins and enforced starts of that attempt, the tangent cuts; the controller's own
models are read, never changed) gets one slack σ ≥ 0 **per (predicate leaf, time)**, for the
leaves of both formulas: each of the leaf's predicate rows then asks robustness ≥ margin − σ. The
cost is replaced by Σσ (plus the plan's cost times :data:`TIE_BREAK`, which picks the cheapest plan
among the least shortfalls), and the optimum is the least total shortfall; the (leaf, time) pairs with
σ > 0 say which predicates would have to give, when, and by how much. Per (leaf, time) rather
than per leaf, so that the report has the times; the total amount rather than the number of
relaxed leaves, so that the amounts are the least ones. For a box the amount is the largest
violation over its faces (the encoding's measure), which is the Euclidean distance whenever a
single face is violated. The solve has a time limit (:data:`TIME_LIMIT_S`); an explanation found
at the limit is marked not ``exact`` (its total is an upper bound on the least).

Only an infeasible step is explained, so a feasible step costs nothing more. The result, an
:class:`Infeasibility`, is ``Plan.explanation`` of the controller's plan; it changes nothing the
agent applies or records. The drivers (the in-process simulator, the Zenoh agent) put it in the
run log as an ``infeasible`` event (:func:`event`), and :func:`summary` turns those events into
the run summary's ``infeasible`` section.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from dpmtl_core import encoding, mtl
from dpmtl_core.messages import Event, StepRecord

if TYPE_CHECKING:   # pragma: no cover
    from dpmtl_core.controller import Controller, StepProblem
    from dpmtl_core.scenario import Scenario

__all__ = ["TIME_LIMIT_S", "Shortfall", "Infeasibility", "initial_findings", "initial_warnings",
           "explain", "relax", "event", "summary", "describe_region"]

#: The relaxed MILP's time limit in seconds (at most the scenario's ``controller.time_limit_s``).
TIME_LIMIT_S = 2.0
#: The weight of the plan's own cost (Σu²) in the relaxed objective, next to Σσ with weight 1:
#: among the least shortfalls, the cheapest plan (so the relaxed plan, whose robustness the
#: explanation quotes, does not wander where the slacks make room for free).
TIE_BREAK = 1e-6
#: A slack below this (state units) is solver round-off, not a shortfall.
SLACK_TOL = 1e-6
#: Bounds of an ``infeasible`` event's detail (the wire's limits: agents/protocol.py).
MAX_LEAVES, MAX_TIMES, MAX_MESSAGE = 8, 16, 1000
#: The event kind (:data:`dpmtl_core.messages.EVENT_KINDS`).
EVENT = "infeasible"


# ------------------------------------------------------------------------------------ results

@dataclass(frozen=True)
class Shortfall:
    """One predicate leaf that cannot hold with its margin, at the times listed."""

    formula: str                          # "own" (φ_i) or "system" (φ_s)
    leaf: int                             # pre-order index among the formula's leaves
    text: str                             # the leaf as it must hold (NNF), e.g. "in(Big)"
    margin: float                         # the robustness the MILP asks of it
    times: tuple[int, ...]                # absolute steps
    amounts: tuple[float, ...]            # per time: margin − what it can get (state units)
    robustness: tuple[float | None, ...]  # per time: its robustness there (the state's, or the relaxed plan's)

    @property
    def total(self) -> float:
        return float(sum(self.amounts))

    def to_detail(self) -> dict[str, Any]:
        k = MAX_TIMES
        return {"formula": self.formula, "leaf": self.leaf, "text": self.text[:200], "margin": _finite(self.margin),
                "times": list(self.times[:k]), "amounts": [_finite(a) for a in self.amounts[:k]],
                "robustness": [_finite(r) for r in self.robustness[:k]],
                "count": len(self.times), "sum": _finite(self.total)}


@dataclass(frozen=True)
class Infeasibility:
    """Why one agent's step (or, before the run, its task) cannot hold.

    ``agent`` is 0 for the system formula on the true centroid (before the run only); ``t`` the
    step (0 before the run); ``source`` ``"initial state"`` (decided by the known state, no solve)
    or ``"relaxation"``; ``shortfalls`` the leaves, empty when not even relaxing every predicate
    helps (a ``false``, a ``notin`` of the whole space) or when the relaxation found nothing in
    its time limit; ``exact``: the amounts are the least (always for the initial state)."""

    agent: int
    t: int
    source: str
    shortfalls: tuple[Shortfall, ...]
    exact: bool
    message: str
    explain_ms: float = 0.0

    @property
    def total(self) -> float:
        return float(sum(s.total for s in self.shortfalls))

    def to_detail(self) -> dict[str, Any]:
        """The ``infeasible`` event's detail: plain JSON types, within the wire's limits."""
        return {"source": self.source, "exact": self.exact, "total": _finite(self.total),
                "message": self.message[:MAX_MESSAGE],
                "leaves": [s.to_detail() for s in self.shortfalls[:MAX_LEAVES]],
                "more_leaves": max(0, len(self.shortfalls) - MAX_LEAVES),
                "explain_ms": round(float(self.explain_ms), 3)}


def _finite(x: float | None) -> float | None:
    """A JSON number (rounded to 1e-9: solver round-off is not information), or None."""
    return round(float(x), 9) if x is not None and math.isfinite(x) else None


# --------------------------------------------------------------------------------- formatting

def _num(x: float) -> str:
    """A number for a message: 4 significant digits, no "-0"."""
    text = f"{x:.4g}"
    return "0" if text == "-0" else text


def _vec(v: Iterable[float]) -> str:
    return "(" + ", ".join(_num(float(x)) for x in v) + ")"


def describe_region(region: mtl.Region) -> str:
    """A box or half-plane in words: ``|s_d| <= 30``, ``s_1 in [10, 12], s_2 >= 0``, ``x + y <= 3``."""
    if isinstance(region, mtl.HalfPlane):
        return str(mtl.Predicate(region.a, region.b))
    lo, hi = region.lo, region.hi
    if len(set(hi)) == 1 and math.isfinite(hi[0]) and all(l == -h for l, h in zip(lo, hi)):
        return f"|s_d| <= {_num(hi[0])}"
    parts = []
    for d, (l, h) in enumerate(zip(lo, hi)):
        name = f"s_{d + 1}"
        if math.isfinite(l) and math.isfinite(h):
            parts.append(f"{name} in [{_num(l)}, {_num(h)}]")
        elif math.isfinite(l):
            parts.append(f"{name} >= {_num(l)}")
        elif math.isfinite(h):
            parts.append(f"{name} <= {_num(h)}")
    return ", ".join(parts) or "the whole space"


def _regions(leaves: Iterable[mtl.Formula]) -> list[str]:
    seen: dict[str, str] = {}
    for leaf in leaves:
        if isinstance(leaf, mtl.InRegion) and leaf.name not in seen:
            seen[leaf.name] = f"{leaf.name} = {describe_region(leaf.region)}"
    return list(seen.values())


def _leaf_state(leaf_text: str, t: int, rho: float, margin: float) -> str:
    if rho < 0:
        return f"{leaf_text} is false at t = {t} by {_num(-rho)}"
    return f"{leaf_text} holds at t = {t} by only {_num(rho)}, less than its margin {_num(margin)}"


def _times(times: tuple[int, ...], amounts: tuple[float, ...]) -> str:
    if len(times) <= 4:
        return (f"at t = {', '.join(map(str, times))} by {', '.join(_num(a) for a in amounts)}")
    return (f"at {len(times)} times from t = {times[0]} to {times[-1]} by {_num(min(amounts))} to "
            f"{_num(max(amounts))} (sum {_num(sum(amounts))})")


# ---------------------------------------------------------------- the initial state: no solve

Repair = dict[tuple[int, int], float]   # (leaf index, time) -> amount


class _Optimist:
    """The cheapest repair of an NNF formula when only some samples are known (module docstring).

    ``value(leaf, k)`` is the leaf's robustness at time k, or None where k is not known (then
    the leaf may hold with any margin); ``margin(leaf, k)`` what it must reach. :meth:`repair`
    returns the (leaf, time) amounts of the cheapest repair ({} when nothing is needed), or None
    when no repair exists (``false``, a leaf that can never hold)."""

    def __init__(self, nnf: mtl.Formula, value: Callable[[int, int], float | None],
                 margin: Callable[[int, int], float], last_known: int) -> None:
        self.value, self.margin, self.last_known = value, margin, last_known
        self.nodes: list[mtl.Formula] = []
        self.kids: list[list[int]] = []
        self.leaf_index: dict[int, int] = {}
        self._number(nnf)
        # a node with neither ``false`` nor a leaf that never holds needs nothing where it reads
        # only unknown samples (after ``last_known``): the recursion stops there
        self.fragile = [False] * len(self.nodes)
        for pos in range(len(self.nodes) - 1, -1, -1):
            node = self.nodes[pos]
            self.fragile[pos] = (isinstance(node, mtl.FalseF) or self._never(node)
                                 or any(self.fragile[c] for c in self.kids[pos]))
        self.memo: dict[tuple[int, int], Repair | None] = {}

    @staticmethod
    def _never(node: mtl.Formula) -> bool:
        """notin(the whole space): a leaf that cannot hold."""
        return isinstance(node, mtl.InRegion) and node.negated and not node.region.halfplanes()

    def _number(self, node: mtl.Formula) -> int:   # pre-order, as encoding._Encoder numbers them
        pos = len(self.nodes)
        self.nodes.append(node)
        self.kids.append([])
        if isinstance(node, (mtl.Predicate, mtl.InRegion)):
            self.leaf_index[pos] = len(self.leaf_index)
        for child in node.children:
            self.kids[pos].append(self._number(child))
        return pos

    @staticmethod
    def _cost(r: Repair | None) -> float:
        return math.inf if r is None else sum(r.values())

    @staticmethod
    def _all(parts: Iterable[Repair | None]) -> Repair | None:
        out: Repair = {}
        for p in parts:
            if p is None:
                return None
            for key, amount in p.items():
                out[key] = max(out.get(key, 0.0), amount)
        return out

    def _best(self, parts: Iterable[Repair | None]) -> Repair | None:
        best: Repair | None = None
        for p in parts:
            if p is not None and (best is None or self._cost(p) < self._cost(best)):
                best = p
                if not best:
                    break
        return best

    def repair(self, pos: int = 0, k: int = 0) -> Repair | None:
        key = (pos, k)
        if key not in self.memo:
            self.memo[key] = self._repair(pos, k)
        return self.memo[key]

    def _repair(self, pos: int, k: int) -> Repair | None:
        node, kids = self.nodes[pos], self.kids[pos]
        if k > self.last_known and not self.fragile[pos]:
            return {}
        if isinstance(node, mtl.TrueF):
            return {}
        if isinstance(node, mtl.FalseF):
            return None
        if pos in self.leaf_index:
            leaf = self.leaf_index[pos]
            if self._never(node):
                return None
            rho = self.value(leaf, k)
            if rho is None:
                return {}
            need = self.margin(leaf, k) - rho
            return {(leaf, k): need} if need > 0 else {}
        if isinstance(node, mtl.And):
            return self._all(self.repair(c, k) for c in kids)
        if isinstance(node, mtl.Or):
            return self._best(self.repair(c, k) for c in kids)
        window = range(k + node.a, k + node.b)
        if isinstance(node, mtl.Eventually):
            return self._best(self.repair(kids[0], t) for t in window)
        if isinstance(node, mtl.Always):
            return self._all(self.repair(kids[0], t) for t in window)
        left, right = kids
        if isinstance(node, mtl.Until):   # some t': right at t' and left on [k+a, t')
            options, prefix = [], {}
            for t in window:
                options.append(self._all([self.repair(right, t), prefix]))
                if prefix is None:
                    break
                prefix = self._all([prefix, self.repair(left, t)])
            return self._best(options)
        if isinstance(node, mtl.Release):  # every t': right at t' or left somewhere on [k+a, t')
            parts, best_left = [], None
            for t in window:
                parts.append(self._best([self.repair(right, t), best_left]))
                best_left = self._best([best_left, self.repair(left, t)])
            return self._all(parts)
        raise TypeError(f"{type(node).__name__} cannot appear in negation normal form")


def _known_repair(formula: mtl.Formula, known: Mapping[int, np.ndarray], margin: Callable[[int, int], float],
                  start: int) -> tuple[Repair | None, tuple[mtl.Formula, ...]]:
    """The cheapest repair of ``formula`` at ``start`` with the samples ``known`` (time → state)
    and every other sample free; and the NNF's leaves."""
    nnf = formula.nnf()
    leaves = nnf.leaves()

    def value(leaf: int, k: int) -> float | None:
        if k not in known:
            return None
        return float(leaves[leaf].robustness(np.asarray(known[k], dtype=float)[None, :], 0))

    return _Optimist(nnf, value, margin, max(known)).repair(0, start), leaves


def _shortfalls(repair: Repair, leaves: tuple[mtl.Formula, ...], formula: str, margin: Callable[[int, int], float],
                known: Mapping[int, np.ndarray], time_of: Callable[[int], int]) -> tuple[Shortfall, ...]:
    out = []
    for (leaf, k), amount in sorted(repair.items()):
        rho = float(leaves[leaf].robustness(np.asarray(known[k], dtype=float)[None, :], 0))
        out.append(Shortfall(formula, leaf, str(leaves[leaf]), float(margin(leaf, k)), (time_of(k),),
                             (float(amount),), (rho,)))
    return tuple(out)


def _state_clause(found: tuple[Shortfall, ...], leaves: tuple[mtl.Formula, ...], state_name: str,
                  state: np.ndarray) -> str:
    said = " and ".join(_leaf_state(s.text, s.times[0], s.robustness[0], s.margin) for s in found)
    extra = [f"{state_name} = {_vec(state)}"] + _regions(leaves[s.leaf] for s in found)
    return f"{said} ({', '.join(extra)})"


def initial_findings(scenario: "Scenario") -> list[Infeasibility]:
    """What the initial states already decide (module docstring): one :class:`Infeasibility`
    per agent whose φ_i cannot hold with margin ``r_min`` from its initial state, and one with
    agent 0 if φ_s cannot hold on the true centroid η[0] (margin 0). Pure; no solve."""
    out = []
    for a in scenario.agents:
        s0 = np.asarray(a.initial, dtype=float)
        r_min = scenario.r_min
        repair, leaves = _known_repair(a.formula, {0: s0}, lambda leaf, k: r_min, 0)
        if repair is None:
            out.append(Infeasibility(a.id, 0, "initial state", (), True,
                                     f"agent {a.id}: `{a.formula_text}` cannot hold whatever the states "
                                     "(it needs `false`, or notin of the whole space)"))
        elif repair:
            found = _shortfalls(repair, leaves, "own", lambda leaf, k: r_min, {0: s0}, lambda k: k)
            out.append(Infeasibility(a.id, 0, "initial state", found, True,
                                     f"agent {a.id}: {_state_clause(found, leaves, 's', s0)}: "
                                     f"`{a.formula_text}` cannot hold"))
    if not isinstance(scenario.system, mtl.TrueF):
        eta0 = np.mean([a.initial for a in scenario.agents], axis=0)
        repair, leaves = _known_repair(scenario.system, {0: eta0}, lambda leaf, k: 0.0, 0)
        if repair is None:
            out.append(Infeasibility(0, 0, "initial state", (), True,
                                     f"system: `{scenario.system_text}` cannot hold whatever the states"))
        elif repair:
            found = _shortfalls(repair, leaves, "system", lambda leaf, k: 0.0, {0: eta0}, lambda k: k)
            said = " and ".join(_leaf_state(s.text, 0, s.robustness[0], 0.0).replace(" at t = 0", " at t = 0 on the centroid")
                                for s in found)
            extra = [f"eta = {_vec(eta0)}"] + _regions(leaves[s.leaf] for s in found)
            out.append(Infeasibility(0, 0, "initial state", found, True,
                                     f"system: {said} ({', '.join(extra)}): `{scenario.system_text}` cannot "
                                     "hold on the true centroid"))
    return out


def initial_warnings(scenario: "Scenario") -> list[str]:
    """The pre-run warnings (not refusals): one line per task that the initial states already
    rule out (:func:`initial_findings`), e.g. "agent 3: in(Big) is false at t = 0 by 10
    (s = (20, -40), Big = |s_d| <= 30): `in(Big) U[0,20) in(Mid)` cannot hold". Empty when
    nothing is decided before the run. Pure, and cheap (one evaluation per formula)."""
    return [f.message for f in initial_findings(scenario)]


# ------------------------------------------------------------------- a step: state, then relax

def explain(controller: "Controller", problem: "StepProblem") -> Infeasibility:
    """Why ``problem`` (the step the controller just found infeasible, its model still as the
    last attempt left it) has no plan: the current state's verdict if it decides (no solve), else
    :func:`relax`."""
    start = time.perf_counter()
    c, t = controller, problem.t
    P = c.H - 1
    attempt = problem.attempts[-1]
    me = c.me
    who = f"agent {me.id}: step {t}"
    s = np.asarray(problem.s, dtype=float)
    zeta = np.clip(np.asarray(problem.zeta_hat[c.i], dtype=float), -c.bz[0], c.bz[0])
    r_min = c.sc.r_min
    own, own_leaves = _known_repair(me.formula, {P: s}, lambda leaf, j: r_min, P)
    parts, found = [], []
    if own is None:
        parts.append(f"`{me.formula_text}` cannot hold whatever the states (it needs `false`, or notin of "
                     "the whole space)")
    elif own:
        got = _shortfalls(own, own_leaves, "own", lambda leaf, j: r_min, {P: s}, lambda j: t - P + j)
        found += got
        parts.append(f"{_state_clause(got, own_leaves, 's', s)}: `{me.formula_text}` cannot hold from this state")
    if not isinstance(c.sc.system, mtl.TrueF):
        system, sys_leaves = _known_repair(c.sc.system, {P: zeta}, attempt.margin, P)
        if system is None:
            parts.append(f"the system formula `{c.sc.system_text}` cannot hold whatever the states")
        elif system:
            got = _shortfalls(system, sys_leaves, "system", attempt.margin, {P: zeta}, lambda j: t - P + j)
            found += got
            parts.append(f"in the system formula, on this agent's centroid estimate, "
                         f"{_state_clause(got, sys_leaves, 'zeta', zeta)}: `{c.sc.system_text}` cannot hold "
                         "from this estimate")
    if parts:
        return Infeasibility(me.id, t, "initial state", tuple(found), True, f"{who}: " + "; ".join(parts),
                             (time.perf_counter() - start) * 1e3)
    return relax(controller, problem, start)


def relax(controller: "Controller", problem: "StepProblem", started: float | None = None) -> Infeasibility:
    """The least total shortfall of the predicates that would give ``problem`` a plan, by the
    relaxed copy of the controller's model (module docstring)."""
    import highspy

    start = time.perf_counter() if started is None else started
    c, t, P = controller, problem.t, controller.H - 1
    me = c.me
    model = c.highs if c.strategy == "baseline" else c.highs.milp
    lp = model.getLp()
    lp.col_cost_ = TIE_BREAK * np.asarray(lp.col_cost_, dtype=float)   # the plan's cost only breaks ties
    lp.offset_ = 0.0
    lower, upper = np.array(lp.col_lower_, dtype=float), np.array(lp.col_upper_, dtype=float)
    for enc in (c._own, c._sys):   # undo the indicators' fixings from the box: a slack may choose them
        cols, lower[cols], upper[cols] = enc.loose_bounds()
    lp.col_lower_, lp.col_upper_ = lower, upper
    row_lower = np.array(lp.row_lower_, dtype=float)
    row_lower[c.cost_bound_rows] = -math.inf      # they assume the predicates hold unrelaxed
    lp.row_lower_ = row_lower
    h = highspy.Highs()
    limit = min(TIME_LIMIT_S, c.sc.time_limit_s)
    for name, value in {**encoding.BASE_OPTIONS, "time_limit": float(limit)}.items():
        h.setOptionValue(name, value)
    if h.passModel(lp) == highspy.HighsStatus.kError:
        raise RuntimeError("HiGHS rejected the relaxed copy of the model")

    own_cols = np.vstack([c.past_s, c._own_s])
    sys_cols = np.vstack([c.past_z, c._own_z])
    formulas = {"own": (c._own, own_cols, me.formula_text), "system": (c._sys, sys_cols, c.sc.system_text)}
    slack_of: list[tuple[str, int, int]] = []      # new column -> (formula, leaf, signal index j)
    margins: list[float] = []
    rows_all, cols_all, vals_all = [], [], []
    base = lp.num_col_
    for name, (enc, _, _) in formulas.items():
        entries, usable, rows, entry, norm = enc.predicate_rows()
        index = np.full(len(entries), -1)
        for e in np.flatnonzero(usable):
            index[e] = base + len(slack_of)
            slack_of.append((name, *entries[e]))
        margin = enc.margins
        margins += [margin[entries[e]] for e in np.flatnonzero(usable)]
        keep = index[entry] >= 0
        rows_all.append(rows[keep])
        cols_all.append(index[entry[keep]])
        vals_all.append(-norm[keep])
    n_new = len(slack_of)
    if n_new:
        r = np.concatenate(rows_all).astype(np.int32)
        col = np.concatenate(cols_all) - base
        v = np.concatenate(vals_all)
        order = np.argsort(col, kind="stable")
        r, col, v = r[order], col[order], v[order]
        starts = np.searchsorted(col, np.arange(n_new)).astype(np.int32)
        status = h.addCols(n_new, np.ones(n_new), np.zeros(n_new), np.full(n_new, math.inf), int(r.size),
                           starts, r, v)
        if status == highspy.HighsStatus.kError:
            raise RuntimeError("HiGHS rejected the slack columns")
    result = encoding.solve(h)
    ms = (time.perf_counter() - start) * 1e3
    who = f"agent {me.id}: step {t}"
    if not result.has_solution:
        why = ("relaxing every predicate does not help: a formula needs `false`, or notin of the whole space"
               if result.status == "infeasible" else
               f"the relaxed problem found no point in {limit:g} s ({result.status})")
        return Infeasibility(me.id, t, "relaxation", (), result.status == "infeasible",
                             f"{who}: no plan meets the tasks; {why}", ms)

    x = result.x
    slack = x[base:base + n_new]
    grouped: dict[tuple[str, int], list[tuple[int, float, float | None]]] = {}
    margin_of: dict[tuple[str, int], float] = {}
    for k in np.flatnonzero(slack > SLACK_TOL):
        name, leaf, j = slack_of[k]
        enc, cols, _ = formulas[name]
        signal = x[cols]
        rho = float(enc.leaves[leaf].robustness(signal, j))
        grouped.setdefault((name, leaf), []).append((t - P + j, float(slack[k]), rho))
        margin_of[(name, leaf)] = max(margin_of.get((name, leaf), -math.inf), float(margins[k]))
    found = []
    for (name, leaf), items in sorted(grouped.items(), key=lambda kv: (kv[0][0] != "own", kv[0][1])):
        items.sort()
        enc = formulas[name][0]
        found.append(Shortfall(name, leaf, str(enc.leaves[leaf]), margin_of[(name, leaf)],
                               tuple(i[0] for i in items), tuple(i[1] for i in items), tuple(i[2] for i in items)))
    exact = result.status == "optimal"
    total = sum(s.total for s in found)
    clauses = []
    for s in found:
        whose = (f"of its own formula `{formulas['own'][2]}`" if s.formula == "own" else
                 f"of the system formula `{formulas['system'][2]}` (on its centroid estimate)")
        rob = [r for r in s.robustness if r is not None]
        there = (f"robustness {_num(rob[0])} there on the relaxed plan" if len(s.times) == 1 and rob else
                 f"robustness {_num(min(rob))} to {_num(max(rob))} there on the relaxed plan" if rob else "")
        clauses.append(f"{s.text} {whose} {_times(s.times, s.amounts)} ({there}; margin {_num(s.margin)})")
    regions = _regions(formulas[s.formula][0].leaves[s.leaf] for s in found)
    bound = "" if exact else f" (at most: the relaxation stopped at its {limit:g} s limit)"
    message = (f"{who}: no plan meets the tasks; the least total shortfall of the predicates that gives one is "
               f"{_num(total)}{bound}: " + "; ".join(clauses) + (f" ({', '.join(regions)})" if regions else ""))
    return Infeasibility(me.id, t, "relaxation", tuple(found), exact, message, ms)


# ------------------------------------------------------------------------ events and summary

def event(plan: Any, agent: int, t: int) -> Event | None:
    """The ``infeasible`` event of a step whose plan carries an explanation, else None."""
    why = getattr(plan, "explanation", None)
    return None if why is None else Event(EVENT, agent, t, why.to_detail())


def summary(scenario: "Scenario", records: Iterable[StepRecord], events: Iterable[Event]) -> dict[str, Any]:
    """The run summary's ``infeasible`` section: per agent id (as a string) whose MILP was
    infeasible at some step, ``first_step``, ``steps`` (how many), and the explanation of its
    first explained step (``source``, ``exact``, ``total``, ``leaves``: formula, leaf, text,
    margin, times, amounts, robustness; ``message``). Without an ``infeasible`` event (a log
    of a driver that does not record them) ``source`` is None and ``leaves`` empty."""
    steps: dict[int, list[int]] = {}
    for r in records:
        if r.milp_status == "infeasible":
            steps.setdefault(r.agent, []).append(r.t)
    first_event: dict[int, Event] = {}
    for e in events:
        if e.kind == EVENT and (e.agent not in first_event or e.t < first_event[e.agent].t):
            first_event[e.agent] = e
    out: dict[str, Any] = {}
    for agent in sorted(set(steps) | set(first_event)):
        ts = steps.get(agent, [])
        e = first_event.get(agent)
        d = dict(e.detail) if e is not None else {}
        out[str(agent)] = {
            "first_step": min(ts + ([e.t] if e is not None else [])),
            "steps": len(ts),
            "explained_step": None if e is None else e.t,
            "source": d.get("source"),
            "exact": d.get("exact"),
            "total": d.get("total"),
            "leaves": list(d.get("leaves", [])),
            "message": d.get("message", "no explanation recorded"),
        }
    return out
