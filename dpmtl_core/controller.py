"""The Diff-MILP controller of one agent (docs/theory.md §8, docs/design.md D5), with one ``make_step``.

At step t agent i plans its inputs u_i[t..t+2H−1] (cooperatively also the others' inputs u_l, as
the paper's notation has it) and applies only its own first input. Per coordinate d and plan
step k:

    s[k+1]  = a_i s[k] + b_i u_i[k]                      own true state, s[0] = s_i[t] (measured)
    ŝ_l[k+1] = a_l ŝ_l[k] + b_l u_l[k]                   the others' states as agent i predicts them
                                                         (zero innovation, docs/theory.md §6); ŝ_i = s
    ζ̂[k+1]  = V ζ̂[k] + ŝ[k+1] − ŝ[k]                   its copy of every agent's consensus state
    φ_i  holds on s at every start j ∈ [0, H−1] with robustness ≥ r_min
    φ_s  holds on ζ̂_i at every start j with robustness ≥ r_min, and where a certificate is
         possible with the confidence offsets m[t+k] of ``certificate`` / ``error_bound``
    |u_l[k]_d| ≤ u_max,l;  cost Σ u² by tangent cuts, added lazily (or Σ|u|)

Two models behind one interface (:func:`make_controller` picks by ``controller.others``):
:class:`CooperativeController` holds every agent's ŝ_l and ζ̂_l over the plan, so it grows with n;
:class:`OwnController` (``others = "zero"``) predicts the others as unforced, so every ŝ_l and
ζ̂_l but the own are fixed by the data and eliminated: ζ̂_i is an affine map of the own planned
states, one row per (k, d) whose constants are set every step. Same feasible set in
(u_i, s, ζ̂_i), same optimum, and a size that does not depend on n.

Memory of the past. A receding horizon that enforces F[0,N) only from now on can put the visit
off forever (every plan meets it at its last sample, and every next plan again). So each spec is
also enforced at the H − 1 starts before t whose windows reach into the plan, over the realised
past (own states; own ζ_i), as BluSTL keeps its history: an obligation taken on stays due. If
the past can no longer be honoured (the realised ζ_i missed a deadline), those starts are dropped
for this step and the status says so.

The step's problem. :meth:`Controller.problem` returns the data of a step (:class:`StepProblem`:
the initial values, the realised past, and the attempts in order: margins, certifiable, enforced
starts), and :meth:`Controller.solve` solves one; ``make_step`` is the two and the step's memory.
The bench and the cvxpy baseline read the same problem.

The model is built once (HiGHS, threads = 1) and updated in place every step: the initial
values are column bounds, the offsets are row bounds and big-M coefficients. Column bounds of
the later states are this step's reachable sets, and (``bounds = "reach"``, the default) every
big-M and the predicates' indicators are taken from them each step
(:meth:`FormulaEncoding.set_bounds`), and cost bounds say what meeting each disjunction of the
own formula's predicates costs at least (:meth:`Controller._add_cost_bounds`, docs/theory.md
§7): on the swarm's approach the relaxation is then as costly as the MILP, where with big-M from
the environment bound (``bounds = "environment"``, kept for the bench and used with the Σ|u|
cost) it cost 0. The disjunctions' encoding is ``controller.encoding``. On infeasibility or a time-out without an incumbent the shifted previous plan
is applied (then the safe default u = 0) and the reason is returned. An infeasible step is
also explained (``Plan.explanation``, :mod:`dpmtl_core.feasibility`): which predicate of which
formula cannot hold, when, and by how much, from the current state if that decides it, else from
a relaxed copy of the model; the fallback, the records and the models are the same either way.

How a step is solved (``strategy``):

* ``"lp-first"`` (default). The model is held twice, as the MILP and as its LP relaxation
  (binaries in [0, 1]), and every change goes to both. Each round solves the relaxation first,
  hot-started from the previous round's basis (a few simplex pivots when little changed). Its
  optimum is a lower bound on the MILP's, so when its binaries come out integral it *is* a MILP
  optimum (exact: no gap, no tolerance beyond HiGHS' feasibility tolerances), and when it is
  infeasible so is the MILP. When it is fractional, a few integral guesses (the indicators'
  truth values on its signal or on the shifted previous plan's, rounded-up binaries; see
  ``_by_guesses``) are tried as LPs with those binaries fixed, in a copy of the relaxation
  (:attr:`_Twin.fixing`, so that each of the two keeps its own basis from step to step): one
  that is integral at the relaxation's cost is a MILP optimum. Only otherwise is the MILP
  solved, by branch and bound on the relaxation (:mod:`dpmtl_core.branching`, from the
  cheapest integral point the guesses found), and past its node limit by HiGHS' MILP solver
  (from that point, or the previous plan's binaries shifted by one step, as MIP start). A fractional relaxation gets its violated
  tangent cuts before the guesses and the tree, and so does every node of the tree
  (:attr:`Controller.node_cuts`): each LP cost then bounds the quadratic cost as the cuts
  promise, and the tree's point needs no second round of cuts and tree. After the steps that
  reach the goal, a step costs a few LP pivots instead of a MILP solve.
* ``"baseline"``: every round is a MILP solved from scratch (the strategy before ``"lp-first"``,
  kept for the bench's side-by-side figures).

Both return an optimum of the same problem. Where the optimum is not unique (the tangent-cut cost
is piecewise linear, and cooperatively the others' planned inputs are often free), the two may
pick different tied plans; a run is deterministic either way, but with ``"lp-first"`` the plan
chosen among ties also depends on the basis the previous step left.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from typing import Any
from dataclasses import dataclass

import highspy
import numpy as np

from dpmtl_core import branching, certificate, encoding, error_bound, feasibility, mtl
from dpmtl_core.scenario import Scenario

#: How a step is solved (module docstring).
STRATEGIES = ("lp-first", "baseline")

#: Where big-M comes from (module docstring): this step's reachable set, taken every step, or
#: the environment bound's reachable set, taken once at build (the model before, kept for the bench).
BIG_M_BOUNDS = ("reach", "environment")

#: HiGHS options of the ``"lp-first"`` MILP. These models are small (tens of binaries) with
#: weak big-M relaxations, and the sub-MIP and feasibility-jump heuristics cost more than the
#: branching they save: on the 32-agent swarm's first steps they are half of a MILP solve
#: (README, "Speed and scale"). Options change how fast HiGHS proves an optimum, not what it is.
_MILP_OPTIONS = {"mip_heuristic_run_rins": False, "mip_heuristic_run_rens": False,
                 "mip_heuristic_run_feasibility_jump": False}


@dataclass(frozen=True)
class Attempt:
    """One try at a step's MILP: the system spec's margins, whether they certify, the starts."""

    margin: Callable[[int, int], float]   # margin(leaf, j) of φ_s over the signal [past | plan]
    certifiable: bool                     # the confidence offsets are imposed
    starts: tuple[int, ...]               # enforced starts j (signal index; the plan begins at H − 1)
    note: str | None                      # why this attempt relaxes the one before it


@dataclass(frozen=True)
class StepProblem:
    """The data of one agent's Diff-MILP at absolute step ``t`` (units: the paper's).

    ``s`` (d,) the own true state, ``s_hat`` (n, d) the Kalman means, ``zeta_hat`` (n, d) the
    consensus copy, ``past_s`` and ``past_z`` (H − 1, d) the realised own states and ζ_i before
    t (a padding where t < H − 1: no enforced start reads it), and the attempts in order; the
    first that has a solution is the step's plan. φ_i's margin is ``r_min`` everywhere.
    """

    t: int
    s: np.ndarray
    s_hat: np.ndarray
    zeta_hat: np.ndarray
    past_s: np.ndarray
    past_z: np.ndarray
    attempts: tuple[Attempt, ...]


@dataclass(frozen=True)
class Plan:
    """The result of one :meth:`Controller.make_step` (units: the paper's)."""

    u: np.ndarray            # (d,) the input applied now, u_i[t]
    inputs: np.ndarray       # (2H, d) agent i's own planned inputs
    states: np.ndarray       # (2H+1, d) its planned true states
    centroid: np.ndarray     # (2H+1, d) its predicted centroid estimate ζ̂_i
    status: str              # HiGHS model status ("optimal", "time_limit", "infeasible", ...)
    fallback: str | None     # why a fallback was applied, or None
    certified: bool          # the confidence offsets were imposed and met
    confidence: float        # lower bound on P(η ⊨ φ_s at t) from the plan (docs/theory.md §4)
    robustness: float        # robustness of φ_i on the planned states at j = 0
    objective: float
    solve_ms: float
    planned: np.ndarray      # (n,) bool: the agents whose inputs the model plans (the controller's, shared)
    planned_inputs: np.ndarray   # (planned agents, 2H, d) their planned inputs, in agent order
    milp_solves: int         # MILP solves this step (the rest were LP relaxations)
    problem: StepProblem | None   # what was solved (None: nothing, see Controller.missed)
    attempt: int             # the index of the attempt in problem.attempts that gave the plan (−1: none)
    explanation: "feasibility.Infeasibility | None" = None   # why an infeasible step had no plan

    @property
    def all_inputs(self) -> np.ndarray:
        """(n, 2H, d) every agent's planned inputs, 0 for the unplanned: built when asked, so a
        plan of the own-row model keeps its own inputs only, not n rows of zeros."""
        out = np.zeros((self.planned.size,) + self.planned_inputs.shape[1:])
        out[self.planned] = self.planned_inputs
        return out


def reach_bounds(start: Any, a: Any, b: Any, u_max: Any, steps: int) -> np.ndarray:
    """Bounds B[k] ≥ |s[k]| for k = 0..steps when |s[0]| ≤ start and |u| ≤ u_max; for arrays
    of agents (shape (n,)), every agent's at once, (n, steps + 1)."""
    start, a, b, u_max = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (start, a, b, u_max)))
    out = np.empty(start.shape + (steps + 1,))
    out[..., 0] = start
    for k in range(steps):
        out[..., k + 1] = np.abs(a) * out[..., k] + np.abs(b) * u_max
    return out


def make_controller(scenario: Scenario, agent: int, V: np.ndarray, rho: np.ndarray,
                    strategy: str = "lp-first", exact: bool = False, bounds: str = "reach") -> "Controller":
    """The controller of agent ``agent`` (1..n): :class:`OwnController` when the scenario's
    ``controller.others`` is ``"zero"``, else :class:`CooperativeController` (arguments as
    :class:`Controller`)."""
    cls = OwnController if scenario.others == "zero" else CooperativeController
    return cls(scenario, agent, V, rho, strategy, exact, bounds)


#: The run's public prediction data, shared by every agent of a process (docs/design.md D5):
#: V^k and the unforced gains G are the same for all agents, and (2H + 2) n × n matrices per
#: agent were what made an agent's memory grow with n². Keyed by the V array's identity (the
#: entry holds V, so the key stays valid); the last few runs' entries are kept.
_SHARED: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_SHARED_MAX = 8


def _shared(key: tuple, V: np.ndarray, make: Callable[[], np.ndarray]) -> np.ndarray:
    """``make()`` once per ``key`` (which includes ``id(V)``), read-only."""
    hit = _SHARED.get(key)
    if hit is not None and hit[0] is V:
        return hit[1]
    value = make()
    value.setflags(write=False)
    if len(_SHARED) >= _SHARED_MAX:
        _SHARED.pop(next(iter(_SHARED)))
    _SHARED[key] = (V, value)
    return value


def _v_powers(V: np.ndarray, K: int) -> np.ndarray:
    """V^k for k = 0 … K + 1, (K + 2, n, n), shared (:func:`_shared`)."""
    def make() -> np.ndarray:
        n = V.shape[0]
        Vp = np.empty((K + 2, n, n))
        Vp[0] = np.eye(n)
        for k in range(1, K + 2):
            Vp[k] = Vp[k - 1] @ V
        return Vp
    return _shared(("Vp", id(V), K), V, make)


def _unforced_gain(Vp: np.ndarray, powers: np.ndarray, lag: int) -> np.ndarray:
    """G[k] = Σ_{q=1..k} V^{k−q+lag} diag(a^q − a^{q−1}), (K + 1, n, n): the unforced ζ̂'s
    response to ŝ[0] (:meth:`Controller._reach_maps`)."""
    K, n = powers.shape[0] - 1, powers.shape[1]
    step = powers[1:] - powers[:-1]                                    # q = 1..K
    G = np.zeros((K + 1, n, n))
    for k in range(1, K + 1):
        G[k] = sum(Vp[k - q + lag] * step[q - 1][None, :] for q in range(1, k + 1))
    return G


class _Twin:
    """The MILP and its LP relaxation as HiGHS models that every change goes to: the MILP, the
    relaxation (:attr:`lp`, also the branching's tree), and a copy of the relaxation for the
    LPs that fix binaries (:attr:`fixing`: the guesses and the cuts' convergence).

    The relaxations get each change at once; the MILP's are held, the last value of each bound
    and coefficient and the added rows in order, and sent in one call per kind when the MILP is
    next read (:attr:`milp`). Most steps never solve the MILP, and the model it then holds is
    the same as if every change had been sent as it came.

    Each relaxation keeps the basis its last solve left, so the next step's relaxation starts
    from this step's optimum, and the next guess from this step's guess: a receding horizon's
    consecutive problems are close, and then need a few simplex pivots instead of the tens
    that going back and forth between the two kinds of LP costs (docs/design.md D14)."""

    #: Hold the MILP's changes until it is read (False: send each at once, the path before; the
    #: bench's side-by-side figures).
    lazy = True
    #: Fix binaries in a copy of the relaxation (False: in the relaxation itself, the path
    #: before; the bench's side-by-side figures).
    copy_for_fixing = True

    def __init__(self, milp: highspy.Highs, lp: highspy.Highs) -> None:
        self._milp, self.lp = milp, lp
        self._copy: highspy.Highs | None = None     # made when first asked for (:attr:`fixing`)
        self._cols: dict[int, tuple[float, float]] = {}
        self._rows: dict[int, tuple[float, float]] = {}
        self._coeffs: dict[tuple[int, int], float] = {}
        self._added: list[tuple] = []

    @property
    def milp(self) -> highspy.Highs:
        """The MILP, with every change so far."""
        if self._added or self._cols or self._rows or self._coeffs:
            self._flush()
        return self._milp

    @property
    def fixing(self) -> highspy.Highs:
        """The relaxation to fix binaries in: the copy, made from :attr:`lp` as it is when first
        asked for (its model, options and basis; agents whose relaxation is always integral
        never need it), or :attr:`lp` itself on the path before."""
        if not self.copy_for_fixing:
            return self.lp
        if self._copy is None:
            copy, ok = highspy.Highs(), highspy.HighsStatus.kOk
            if (copy.passOptions(self.lp.getOptions()) != ok or copy.passModel(self.lp.getLp()) != ok
                    or copy.setBasis(self.lp.getBasis()) != ok):
                raise RuntimeError("HiGHS could not copy the relaxation")
            self._copy = copy
        return self._copy

    def _relaxations(self) -> tuple[highspy.Highs, ...]:
        return (self.lp,) if self._copy is None else (self.lp, self._copy)

    def _flush(self) -> None:
        m, ok = self._milp, highspy.HighsStatus.kOk
        for args in self._added:
            if m.addRows(*args) != ok:
                raise RuntimeError("HiGHS rejected rows added to the MILP")
        for pending, change in ((self._cols, m.changeColsBounds), (self._rows, m.changeRowsBounds)):
            if pending:
                index = np.fromiter(pending, dtype=np.int32, count=len(pending))
                bounds = np.array(list(pending.values()), dtype=float).reshape(-1, 2)
                if change(index.size, index, bounds[:, 0].copy(), bounds[:, 1].copy()) != ok:
                    raise RuntimeError("HiGHS rejected bounds sent to the MILP")
        for (row, col), value in self._coeffs.items():
            if m.changeCoeff(row, col, value) == highspy.HighsStatus.kError:
                raise RuntimeError(f"HiGHS rejected the MILP's coefficient at ({row}, {col})")
        self._added, self._cols, self._rows, self._coeffs = [], {}, {}, {}

    def changeColsBounds(self, n: int, cols, lower, upper) -> highspy.HighsStatus:   # noqa: N802 (HiGHS' name)
        self._cols.update(zip(np.asarray(cols).tolist(), zip(np.asarray(lower, float).tolist(),
                                                           np.asarray(upper, float).tolist())))
        return self._sent([lp.changeColsBounds(n, cols, lower, upper) for lp in self._relaxations()])

    def changeRowsBounds(self, n: int, rows, lower, upper) -> highspy.HighsStatus:   # noqa: N802
        self._rows.update(zip(np.asarray(rows).tolist(), zip(np.asarray(lower, float).tolist(),
                                                           np.asarray(upper, float).tolist())))
        return self._sent([lp.changeRowsBounds(n, rows, lower, upper) for lp in self._relaxations()])

    def changeCoeff(self, row: int, col: int, value: float) -> highspy.HighsStatus:   # noqa: N802
        self._coeffs[(row, col)] = value
        return self._sent([lp.changeCoeff(row, col, value) for lp in self._relaxations()])

    def addRows(self, *args) -> highspy.HighsStatus:   # noqa: N802
        self._added.append(args)
        return self._sent([lp.addRows(*args) for lp in self._relaxations()])

    def _sent(self, statuses: list[highspy.HighsStatus]) -> highspy.HighsStatus:
        """An error if a relaxation gave one, else the relaxation's status."""
        if not self.lazy:
            self._flush()
        return highspy.HighsStatus.kError if highspy.HighsStatus.kError in statuses else statuses[0]


class Controller:
    """Diff-MILP for agent ``agent`` of ``scenario``; call :meth:`make_step` once per step.

    The interface of both models (:func:`make_controller`); a subclass adds the plant: the
    input, state and centroid columns with their rows (:meth:`_plant`) and how the step's initial
    values enter the model (:meth:`_set_initial`).
    """

    #: Solve a fractional step by branching on the relaxation (:mod:`dpmtl_core.branching`);
    #: False: by HiGHS' MILP solver (the path before, kept for the bench's side-by-side figures).
    branch = True

    #: Add the violated tangent cuts of a fractional relaxation before its guesses and tree, and
    #: at every node of the tree (:func:`dpmtl_core.branching.branch`'s ``separate``); False:
    #: only at integral points (the path before, kept for the bench's side-by-side figures).
    node_cuts = True

    #: The shifted previous plan's point (the second guess of :meth:`_by_guesses`) by an LP with
    #: the planned inputs fixed (True: the path before, kept for the bench's side-by-side
    #: figures), rather than from the relaxation's point and the plant's impulse responses.
    shift_by_lp = False

    def __init__(self, scenario: Scenario, agent: int, V: np.ndarray, rho: np.ndarray,
                 strategy: str = "lp-first", exact: bool = False, bounds: str = "reach") -> None:
        """``V`` = E[W] (n×n); ``rho`` (T, d): the error bound ρ_d[t] for every absolute step t;
        ``strategy``: one of :data:`STRATEGIES`; ``exact``: the reference model for tests, with
        every tangent cut of the grid from the start and a MIP gap of 0 (slow); ``bounds``: one
        of :data:`BIG_M_BOUNDS`, where big-M and the indicators' bounds come from."""
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if bounds not in BIG_M_BOUNDS:
            raise ValueError(f"bounds must be one of {BIG_M_BOUNDS}, got {bounds!r}")
        # With Σ|u| the optimum is tied almost everywhere and the plan chosen among ties decides
        # later steps (the two-agent claim scenario certifies less often with other ties), and
        # no cost bound applies: that cost keeps the model with big-M from the environment bound.
        self.bounds = bounds if scenario.cost == "quadratic" else "environment"
        self.exact = exact
        self.sc, self.i, self.V = scenario, agent - 1, np.asarray(V, dtype=float)
        # The prediction's update order (docs/theory.md §12): "paper" ζ̂[k+1] = Vζ̂[k] + Δŝ[k+1];
        # "increment-first" ζ̂[k+1] = V(ζ̂[k] + Δŝ[k+1]), i.e. the increments pass V once more.
        self.lag = 1 if scenario.order == "increment-first" else 0
        self.rho = np.asarray(rho, dtype=float)
        self.strategy = strategy
        self.H = scenario.horizon
        self.K = 2 * self.H
        self.me = scenario.agents[self.i]
        self.phi = self.me.formula.nnf()
        self.phi_s = scenario.system.nnf()
        self.rule = error_bound.RULE_FOR_VARIANT[scenario.bound_variant]
        self.gammas = certificate.leaf_gammas(self.phi_s, scenario.gamma_min)
        self.depths = [certificate.max_depth(leaf.region, leaf.negated) if isinstance(leaf, mtl.InRegion)
                       else math.inf for leaf in self.phi_s.leaves()]
        self.previous: np.ndarray | None = None          # the last plan's own inputs (the fallback)
        self._previous_x: np.ndarray | None = None       # the last solution (the next MIP start)
        self.history: list[tuple[np.ndarray, np.ndarray]] = []   # (s, ζ_i) of the last H − 1 steps
        self._offsets_at: tuple[int, dict] = (-1, {})    # the offsets of one step, computed once
        self._possible: dict[frozenset, bool] = {}        # _certifiable by pattern
        self._last_guess = 0                              # see _by_guesses
        self._skip_guesses = False   # the last MILP's optimum was above its relaxation (_by_guesses)
        self.highs_milp_runs = 0     # fractional steps left to HiGHS' MILP solver (_solve_milp)
        #: Explain an infeasible step (:mod:`dpmtl_core.feasibility`) in ``Plan.explanation``;
        #: it costs time only on such steps, outside ``solve_ms``, and changes nothing applied.
        self.explain = True
        self.highs = self._build()

    # -- model ------------------------------------------------------------------------------

    def _build(self):
        sc, n, K, d = self.sc, self.sc.n, self.K, self.sc.dim
        m = encoding.MILP()
        self.a = np.array([ag.a for ag in sc.agents])
        self.b = np.array([ag.b for ag in sc.agents])
        self.umax = np.array([ag.u_max for ag in sc.agents])

        # Column bounds: the reachable sets bs[l, k] ≥ |ŝ_l[k]| (the own state from |s| ≤ S0, the
        # others' estimates from 2·S0) and bz[k] ≥ |ζ̂[k]|, since V is row-stochastic:
        # |ζ̂[k+1]| ≤ |ζ̂[k]| + max_l |ŝ_l[k+1] − ŝ_l[k]|.
        S0 = sc.bound
        starts = np.where(np.arange(n) == self.i, S0, 2 * S0)
        step = np.max(error_bound.displacement_bound(self.a, self.b, self.umax, starts, K), axis=0)
        self.bz = 2 * S0 + np.concatenate([[0.0], np.cumsum(step)])
        self.planned = np.ones(n, bool) if sc.others == "cooperative" else np.arange(n) == self.i
        self.planned.setflags(write=False)       # every plan refers to it (Plan.planned)
        self._own_at = int(np.count_nonzero(self.planned[:self.i]))   # the own among the planned
        # The agents whose ŝ and ζ̂ rows are columns of the model (all, or the own one): the
        # controller keeps their bounds and reachable-set radii only, so an own-row model keeps
        # O(K) of them, not O(n K), beside the run's shared data (docs/design.md D13).
        self._kept: slice | list[int] = slice(None) if sc.others == "cooperative" else [self.i]
        self.bs = reach_bounds(starts[self._kept], self.a[self._kept], self.b[self._kept],
                               self.umax[self._kept], K)        # (kept agents, K+1)
        self._others_s0 = 2 * S0                                 # |ŝ_l[0]| for l ≠ i
        self._reach_maps()
        U, own_s, own_z = self._plant(m)     # U: (planned agents, K, d) input columns
        self._inputs = U

        self._cuts = None
        planned_cols = U.ravel()
        if sc.cost == "quadratic":
            self._cuts = encoding.TangentCuts(m, planned_cols, float(self.umax[self.planned].max()),
                                              grid=sc.cost_grid, initial=sc.cost_grid if self.exact else 9)
        else:
            encoding.l1_cost(m, planned_cols)

        # the realised past: P = H − 1 samples before t, fixed each step by their bounds
        P = self.H - 1
        self.past_s = m.add_vars(P * d, -S0, S0).reshape(P, d)
        self.past_z = m.add_vars(P * d, -self.bz[0], self.bz[0]).reshape(P, d)
        starts = range(P + self.H)   # signal index j ↔ absolute start t − P + j
        self._own = encoding.encode(m, self.phi, np.vstack([self.past_s, own_s]), starts, sc.r_min, sc.encoding)
        self._sys = encoding.encode(m, self.phi_s, np.vstack([self.past_z, own_z]), starts,
                                    self._margin(0, self._certifiable(0)), sc.encoding)
        self._add_cost_bounds(m)
        self._col_lb, self._col_ub = m.lb.copy(), m.ub.copy()   # the columns' bounds, as last set
        self._own_s, self._own_z = own_s, own_z
        self._binaries = np.flatnonzero(m.integer)
        # the order to branch in (dpmtl_core.branching): by the time of the predicate a binary
        # indicates, the others (a disjunction's selectors) first
        when = {col: j for enc in (self._own, self._sys) for (_, j), col in enc.leaf_columns.items()}
        self._branch_order = np.array(sorted(self._binaries.tolist(), key=lambda c: (when.get(c, -1), c)),
                                      dtype=np.int32)
        pairs = [(col, enc.leaf_columns[leaf, j + 1]) for enc in (self._own, self._sys)
                 for (leaf, j), col in enc.leaf_columns.items() if (leaf, j + 1) in enc.leaf_columns]
        pairs = np.array(pairs, dtype=np.int32).reshape(-1, 2)
        pairs = pairs[np.isin(pairs[:, 0], self._binaries)]
        self._shift = (pairs[:, 0].copy(), pairs[:, 1].copy())   # leaf binary at j ← its value at j + 1
        self.num_rows, self.num_cols = m.num_rows, m.num_cols
        self.num_binaries = int(self._binaries.size)
        gap = {"mip_rel_gap": 0.0, "mip_abs_gap": 0.0} if self.exact else {}
        limit = None if self.exact else sc.time_limit_s
        if self.strategy == "baseline":
            return m.build(time_limit=limit, options=gap)
        milp = m.build(time_limit=limit, options={**_MILP_OPTIONS, **gap})
        self._mip_rel_gap = float(milp.getOptionValue("mip_rel_gap")[1])   # what HiGHS calls optimal
        self._mip_abs_gap = float(milp.getOptionValue("mip_abs_gap")[1])
        return _Twin(milp, m.build(time_limit=limit, options=gap, relaxed=True))

    def _add_cost_bounds(self, m: encoding.MILP) -> None:
        """Rows that bound the cost below by what meeting a disjunction of the own formula's
        predicates costs (docs/theory.md §7): for each such disjunction, with operands the
        predicates p_k at plan steps k, private copies w_k ≤ z(p_k), Σ_k w_k ≥ z, and

            Σ (own tangent-cut columns) ≥ Σ_k c_k w_k,

        where c_k ≤ the least tangent-cut cost of any own inputs that make p_k hold at step k
        from this step's state (:meth:`_reach_costs`, set every step). Every plan meets these rows
        with w on one operand that holds, so they cut off no plan and keep the optimum; in the
        relaxation they bound the cost by the cheapest operand's c_k where the big-M rows alone
        bound it by 0. Only with the quadratic cost and ``bounds = "reach"``."""
        self._cost_bound = None
        self._cost_consts = None          # :meth:`_reach_costs`' step-independent arrays
        if self._cuts is None or self.bounds != "reach":
            return
        enc, P, K, d = self._own, self.H - 1, self.K, self.sc.dim
        faces = {}
        for leaf, node in enumerate(enc.leaves):
            if isinstance(node, mtl.Predicate):
                a = np.zeros(d)
                a[:len(node.a)] = node.a
                faces[leaf] = [(a, node.b)]
            elif isinstance(node, mtl.InRegion) and not node.negated and node.region.halfplanes():
                faces[leaf] = node.region.halfplanes()
        leaf_of = {col: key for key, col in enc.leaf_columns.items()}
        rows, cols, vals, entries, r = [], [], [], [], 0
        own_w = self._cuts.w.reshape(-1, K, d)[self._own_at].ravel()
        for z, operands in enc.disjunctions:
            keys = [leaf_of.get(c) for c in operands]
            if any(key is None or key[0] not in faces for key in keys):
                continue
            w = m.add_vars(len(operands), 0.0, 1.0)
            for wk, c in zip(w, operands):             # w_k − z(p_k) <= 0
                rows += [r, r]; cols += [int(wk), int(c)]; vals += [1.0, -1.0]; r += 1
            rows += [r] * (1 + len(w)); cols += [int(z)] + list(w); vals += [1.0] + [-1.0] * len(w); r += 1
            cost_row = r                                 # Σ own w − Σ c_k w_k >= 0
            rows += [r] * len(own_w); cols += list(own_w); vals += [1.0] * len(own_w); r += 1
            entries += [(cost_row, int(wk), key[0], key[1] - P) for wk, key in zip(w, keys)]
        if not entries:
            return
        lower = np.full(r, -math.inf)
        upper = np.zeros(r)
        cost_rows = sorted({e[0] for e in entries})
        lower[cost_rows], upper[cost_rows] = 0.0, math.inf
        base = m.add_rows(lower, upper, (rows, cols, vals))
        e = np.array(entries, dtype=np.int64)
        # per entry: (model row, copy column, leaf, plan step k); the coefficient −c_k goes in later
        self._cost_bound = (base[e[:, 0]].astype(np.int32), e[:, 1].astype(np.int32), e[:, 2], e[:, 3],
                            faces, np.zeros(len(e)))

    def _reach_costs(self, s: np.ndarray) -> None:
        """Set the coefficients c_k of :meth:`_add_cost_bounds`' rows from the own state ``s``:
        s[k] = a^k s + Σ_m a^(k−1−m) b u[m], so by Cauchy–Schwarz Σ‖u‖² ≥ dist(a^k s, P)² / Σ_m
        (a^(k−1−m) b)² for the predicate's set P (shrunk by r_min; the distance is exact for an
        axis-aligned box, else the largest face's), less the tangent cuts' shortfall H²/4 per
        scalar (H the widest gap of the cuts in place; cuts added later only raise the cost)."""
        rows, copies, leaves, ks, faces, sent = self._cost_bound
        a, b, K, d, r_min = self.me.a, self.me.b, self.K, self.sc.dim, self.sc.r_min
        if self._cost_consts is None:      # what does not depend on the step, once
            k_all = np.arange(K + 1)
            gain = np.concatenate([[0.0], np.cumsum(b * b * a ** (2 * np.arange(K)))])   # Σ g² at k
            per_leaf = []
            for leaf, fs in faces.items():
                A = np.array([fa for fa, _ in fs], dtype=float)                          # (faces, d)
                norm = np.array([np.linalg.norm(fa) for fa, _ in fs])
                shift = np.array([fb - r_min * np.linalg.norm(fa) for fa, fb in fs])
                axes = [np.flatnonzero(fa) for fa, _ in fs]
                aligned = all(ax.size == 1 for ax in axes)
                groups = ([[f for f, ax in enumerate(axes) if ax[0] == c]
                           for c in sorted({int(ax[0]) for ax in axes})] if aligned else [])
                per_leaf.append((leaf, A.T.copy(), shift, norm, aligned, groups))
            slot = {leaf: n for n, (leaf, *_rest) in enumerate(per_leaf)}
            where = np.array([slot[leaf] for leaf in leaves], dtype=np.int64)
            inside = (ks > 0) & (ks <= K)
            self._cost_consts = (k_all, a ** k_all, gain, np.maximum(k_all, 1), per_leaf, where, inside,
                                 np.where(inside, ks, 0))
        k_all, a_pow, gain, steps, per_leaf, where, inside, k_at = self._cost_consts
        free = a_pow[:, None] * s[None, :]                                         # (K+1, d)
        present = self._cuts.present.reshape(-1, K * d, self._cuts.g.size)[self._own_at]
        common = self._cuts.g[present.all(axis=0)]         # the cuts every own scalar has
        gap = float(np.max(np.diff(common)))
        # the tangent-cut cost of |v|, the largest of the common cuts (a lower bound on every scalar's)
        phi = lambda v: np.max(2 * common[:, None] * np.abs(v)[None, :] - common[:, None] ** 2, axis=0)
        table = np.empty((len(per_leaf), K + 1))
        for n, (leaf, At, shift, norm, aligned, groups) in enumerate(per_leaf):
            viol = (np.maximum(free @ At - shift, 0.0) / norm).T                  # (faces, K+1)
            per_axis = [np.max(viol[g], axis=0) for g in groups]
            if aligned and abs(a) == 1.0:
                # every |gain| is |b|: by Jensen the k inputs of an axis cost at least k φ(dist/(k|b|))
                c = sum(k_all * phi(v / (steps * abs(b))) for v in per_axis)
            else:
                dist2 = sum(v ** 2 for v in per_axis) if aligned else np.max(viol, axis=0) ** 2
                with np.errstate(divide="ignore", invalid="ignore"):
                    c = np.where(gain > 0, dist2 / np.where(gain > 0, gain, 1.0), 0.0) - k_all * d * gap * gap / 4
            table[n] = np.maximum(c, 0.0)
        coef = np.where(inside, table[where, k_at], 0.0)
        coef[coef < 1e-6] = 0.0         # dropped, rather than a tiny entry HiGHS would warn about
        for j in np.flatnonzero(coef != sent).tolist():
            if self.highs.changeCoeff(int(rows[j]), int(copies[j]), -float(coef[j])) == highspy.HighsStatus.kError:
                raise RuntimeError("HiGHS rejected a cost-bound coefficient")
        sent[:] = coef

    @property
    def cost_bound_rows(self) -> np.ndarray:
        """The rows of :meth:`_add_cost_bounds` that bound the cost (none without them)."""
        return np.zeros(0, np.int32) if self._cost_bound is None else np.unique(self._cost_bound[0])

    @property
    def rows_now(self) -> int:
        """Rows in the model now: :attr:`num_rows` plus the tangent cuts added so far."""
        model = self.highs if self.strategy == "baseline" else self.highs.lp
        return int(model.getNumRow())

    def _reach_maps(self) -> None:
        """Precompute the step's reachable box (:meth:`_reach_box`): the unforced trajectory is
        linear in the initial values, ŝ_l[k] = a_l^k ŝ_l[0] and ζ̂[k] = V^k ζ̂[0] + G[k] ŝ[0] with
        G[k]_ml = Σ_{q=1..k} (V^{k−q})_ml (a_l^q − a_l^{q−1}); the radius that the planned inputs
        add is the sum of their impulse responses' magnitudes times u_max (Rs, Rz: (kept agents,
        K+1)). The own row's responses themselves are kept too (:meth:`_shifted_plan`)."""
        n, K, lag = self.sc.n, self.K, self.lag
        Vp = _v_powers(self.V, K)
        powers = _shared(("powers", id(self.V), K, self.a.tobytes()), self.V,
                         lambda: self.a[None, :] ** np.arange(K + 1)[:, None])    # (K+1, n): a_l^k
        G = _shared(("G", id(self.V), K, lag, self.a.tobytes()), self.V, lambda: _unforced_gain(Vp, powers, lag))
        Vp = Vp[:K + 1]
        # The plant is time-invariant, so u_l[j]'s response is u_l[0]'s delayed by j, and the
        # radius at k sums the magnitudes of u_l[0]'s response at 1..k.
        Rs, Rz = np.zeros((n, K + 1)), np.zeros((n, K + 1))
        # The own row's responses as (K+1, K) maps from a planned agent's inputs (u[j] moves
        # step k by the response at k − j), for :meth:`_shifted_plan`.
        own_s, own_z = np.zeros((K + 1, K)), np.zeros((int(np.count_nonzero(self.planned)), K + 1, K))
        for at, l in enumerate(np.flatnonzero(self.planned)):
            sh, z = np.zeros(K + 1), np.zeros((K + 1, n))
            for k in range(K):        # a unit u_l[0]: ŝ_l[1] = b_l, then ŝ_l[k+1] = a_l ŝ_l[k]
                sh[k + 1] = self.b[l] if k == 0 else self.a[l] * sh[k]
                if lag:
                    z[k + 1] = z[k]
                    z[k + 1, l] += sh[k + 1] - sh[k]
                    z[k + 1] = self.V @ z[k + 1]
                else:
                    z[k + 1] = self.V @ z[k]
                    z[k + 1, l] += sh[k + 1] - sh[k]
            Rs[l] += self.umax[l] * np.cumsum(np.abs(sh))
            Rz += self.umax[l] * np.cumsum(np.abs(z), axis=0).T
            for j in range(K):
                own_z[at, j + 1:, j] = z[1:K + 1 - j, self.i]
                if l == self.i:
                    own_s[j + 1:, j] = sh[1:K + 1 - j]
        self._unforced = (powers, Vp, G)
        self._responses = (own_s, own_z)
        self._radius = (Rs[self._kept], Rz[self._kept])

    def _reach_box(self, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray):
        """Per-step column bounds (lo_s, hi_s, lo_z, hi_z), each (r, K+1, d) for the r agents
        whose rows the model holds (all n, or the own one): the unforced trajectory from this
        step's initial values ± the radius the planned inputs can add, within the model's
        global bounds (so every big-M stays valid: bounds only tighten). For the own row alone
        this costs O(K n d) instead of O(K n² d)."""
        sh = np.clip(s_hat, -self._others_s0, self._others_s0).astype(float)
        sh[self.i] = s
        z = np.clip(zeta_hat, -self.bz[0], self.bz[0]).astype(float)
        powers, Vp, G = self._unforced
        rows = self._kept
        cs = powers.T[rows, :, None] * sh[rows, None, :]                            # (r, K+1, d)
        cz = np.einsum("knm,md->nkd", Vp[:, rows], z) + np.einsum("knm,md->nkd", G[:, rows], sh)
        Rs, Rz = self._radius
        gs, gz = self.bs[:, :, None], self.bz[None, :, None]
        return (np.maximum(cs - Rs[:, :, None], -gs), np.minimum(cs + Rs[:, :, None], gs),
                np.maximum(cz - Rz[:, :, None], -gz), np.minimum(cz + Rz[:, :, None], gz))

    def _plant(self, m: encoding.MILP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Add the input, state and centroid columns and their rows; return (inputs of the
        planned agents (l, K, d) in agent order, own states (K+1, d), own ζ̂_i (K+1, d))."""
        raise NotImplementedError

    def _set_initial(self, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> None:
        """Put the step's initial values (clipped to the model's bounds) into the model, and
        bound the later states by :meth:`_reach_box`."""
        raise NotImplementedError

    def _set_cols(self, cols: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Change the bounds of signal columns in the model, and remember them for big-M."""
        cols = np.asarray(cols, dtype=np.int32)
        self._col_lb[cols], self._col_ub[cols] = lo, hi
        if self.highs.changeColsBounds(len(cols), cols, lo, hi) != highspy.HighsStatus.kOk:
            raise RuntimeError("HiGHS rejected the step's column bounds")

    def _margin(self, t: int, certifiable: bool) -> Callable[[int, int], float]:
        """margin(leaf, j) of the system spec at absolute step t.

        ``j`` indexes the signal [past | plan], so plan step k = j − (H − 1). The past is not
        certified (it happened) and needs only to have held (margin 0); the plan's samples need
        r_min, and, when ``certifiable``, the confidence offsets (+inf where a leaf cannot reach
        its offset: it may not be used there).
        """
        P, r_min = self.H - 1, self.sc.system_r_min
        offset = self._offsets(t) if certifiable else None

        def margin(leaf: int, j: int) -> float:
            k = j - P
            if k < 0:
                return 0.0   # the past: what the realised ζ_i did, not a depth it can still reach
            if offset is None:
                return r_min
            return offset[leaf, k] if offset[leaf, k] <= self.depths[leaf] else math.inf
        return margin

    def _offsets(self, t: int) -> dict[tuple[int, int], float]:
        """The confidence offset max(r_min, m) of every (leaf, plan step k) at absolute step t."""
        if self._offsets_at[0] != t:
            out = {}
            for leaf, g in self.gammas.items():
                m = np.maximum(self.sc.system_r_min, error_bound.predicate_margin(self._rho_from(t), g, self.rule))
                out.update(((leaf, k), float(v)) for k, v in enumerate(m))
            self._offsets_at = (t, out)
        return self._offsets_at[1]

    def _rho_from(self, t: int) -> np.ndarray:
        """ρ[t + k] for the plan steps k = 0..2H (the last row repeated past the end)."""
        return self.rho[np.minimum(t + np.arange(self.K + 1), len(self.rho) - 1)]

    def _certifiable(self, t: int) -> bool:
        """Whether the offsets at t can be met at every start of the plan (docs/theory.md §4). It
        depends only on which (leaf, k) can reach their offset, so it is computed once per
        pattern."""
        offset = self._offsets(t)
        pattern = frozenset(key for key, m in offset.items() if m <= self.depths[key[0]])
        if pattern not in self._possible:
            self._possible[pattern] = all(
                certificate.possible(self.phi_s, lambda leaf, k: (leaf, k) in pattern, j) for j in range(self.H))
        return self._possible[pattern]

    # -- step -------------------------------------------------------------------------------

    def problem(self, t: int, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> StepProblem:
        """The problem :meth:`make_step` would solve at absolute step ``t`` from the own state
        ``s`` (d,), the KF means ``s_hat`` (n, d) and the consensus copy ``zeta_hat`` (n, d)."""
        s, s_hat, zeta_hat = (np.array(v, dtype=float) for v in (s, s_hat, zeta_hat))
        P, d = self.H - 1, self.sc.dim
        past = self.history[-P:] if P else []
        pad = [(s, zeta_hat[self.i])] * (P - len(past))   # before t = 0: no enforced start reads it
        fixed = pad + past
        past_s = np.array([f[0] for f in fixed], float).reshape(P, d)
        past_z = np.array([f[1] for f in fixed], float).reshape(P, d)
        with_past = tuple(range(max(0, P - t), P + self.H))   # starts at absolute times >= 0
        from_now = tuple(range(P, P + self.H))
        uncertified = self._margin(t, False)
        attempts = []
        if self._certifiable(t):
            attempts.append(Attempt(self._margin(t, True), True, with_past, None))
            attempts.append(Attempt(uncertified, False, with_past, "certificate not reachable"))
        else:
            attempts.append(Attempt(uncertified, False, with_past, None))
        attempts.append(Attempt(uncertified, False, from_now, "past obligations dropped"))
        return StepProblem(t, s, s_hat, zeta_hat, past_s, past_z, tuple(attempts))

    def make_step(self, t: int, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> Plan:
        """Plan at absolute step ``t`` (arguments as in :meth:`problem`) and remember the step's
        own state and ζ_i as the past of the next steps; return the :class:`Plan`."""
        problem = self.problem(t, s, s_hat, zeta_hat)
        plan = self.solve(problem)
        P = self.H - 1
        self.history = (self.history + [(problem.s, problem.zeta_hat[self.i].copy())])[-max(P, 1):]
        return plan

    def checkpoint(self) -> tuple:
        """What :meth:`make_step` changes (the fallback, the MIP start, the past), to
        :meth:`restore` when its plan comes too late to be applied."""
        return self.previous, self._previous_x, list(self.history)

    def restore(self, state: tuple) -> None:
        """Undo the steps since :meth:`checkpoint` returned ``state``."""
        self.previous, self._previous_x, history = state
        self.history = list(history)

    def missed(self, t: int, s: np.ndarray, zeta_i: np.ndarray, reason: str) -> Plan:
        """The plan of step ``t`` when no solve came in time (a deadline miss, or a step the agent
        did not run): the previous plan shifted by one step (u = 0 past its end, or throughout
        if there is none). It becomes the past and the next fallback as a solved plan does; it
        certifies nothing (confidence 0) and is no MIP start. ``s``: s_i[t]; ``zeta_i``: ζ_i[t]."""
        d, K = self.sc.dim, self.K
        s = np.asarray(s, dtype=float)
        inputs = np.zeros((K, d)) if self.previous is None else np.vstack([self.previous[1:], np.zeros((1, d))])
        self.previous, self._previous_x = inputs, None
        self.history = (self.history + [(s, np.asarray(zeta_i, dtype=float))])[-max(self.H - 1, 1):]
        states = self._rollout(s, inputs)
        robustness = float(self.me.formula.robustness_trace(states[:self.me.formula.horizon])[0])
        return Plan(u=inputs[0].copy(), inputs=inputs, states=states, centroid=np.full((K + 1, d), np.nan),
                    status="missed", fallback=reason, certified=False, confidence=0.0, robustness=robustness,
                    objective=math.nan, solve_ms=0.0, planned=self.planned,
                    planned_inputs=self._own_only(inputs), milp_solves=0, problem=None, attempt=-1)

    def _own_only(self, inputs: np.ndarray) -> np.ndarray:
        """The planned agents' inputs when only the own are known: ``inputs`` and zeros."""
        out = np.zeros(self._inputs.shape[:1] + inputs.shape)     # (planned agents, K, d)
        out[self._own_at] = inputs
        return out

    def solve(self, problem: StepProblem) -> Plan:
        """Solve ``problem`` in the model (its attempts in order) and return the :class:`Plan`;
        the plan becomes the fallback and MIP start of the next solve."""
        h, d, K = self.highs, self.sc.dim, self.K
        s = problem.s
        self._set_initial(s, problem.s_hat, problem.zeta_hat)
        if self.H > 1:
            ps = np.clip(problem.past_s, -self.sc.bound, self.sc.bound).ravel()
            pz = np.clip(problem.past_z, -self.bz[0], self.bz[0]).ravel()
            cols = np.concatenate([self.past_s.ravel(), self.past_z.ravel()]).astype(np.int32)
            vals = np.concatenate([ps, pz])
            self._set_cols(cols, vals, vals)
        if self.bounds == "reach":
            for enc in (self._own, self._sys):
                enc.set_bounds(h, self._col_lb, self._col_ub)
        if self._cost_bound is not None:
            self._reach_costs(s)

        t0 = time.perf_counter()
        solves = 0
        for index, attempt in enumerate(problem.attempts):
            self._sys.set_margin(h, attempt.margin)
            self._own.set_starts(h, attempt.starts)
            self._sys.set_starts(h, attempt.starts)
            result, n = self._solve_rounds()
            solves += n
            if result.has_solution:
                break
        solve_ms = (time.perf_counter() - t0) * 1e3
        if not solves:
            self._skip_guesses = False
        certifiable = attempt.certifiable

        if result.has_solution:
            x = result.x
            planned_inputs = x[self._inputs]
            inputs = planned_inputs[self._own_at]
            states = x[self._own_s]
            centroid = x[self._own_z]
            fallback = None if result.status == "optimal" else f"HiGHS {result.status}: incumbent used"
            status = result.status if attempt.note is None else f"{result.status} ({attempt.note})"
            objective = float(result.objective)
            self._previous_x = x
        else:
            if self.previous is not None:
                inputs = np.vstack([self.previous[1:], np.zeros((1, d))])
                fallback = f"HiGHS {result.status}: shifted previous plan"
            else:
                inputs = np.zeros((K, d))
                fallback = f"HiGHS {result.status}: safe default u = 0"
            planned_inputs = self._own_only(inputs)
            states = self._rollout(s, inputs)
            centroid = np.full((K + 1, d), np.nan)
            objective = math.nan
            certifiable = False
            status = result.status
            self._previous_x = None
        self.previous = inputs
        robustness = float(self.me.formula.robustness_trace(states[:self.me.formula.horizon])[0])   # at j = 0
        confidence = self._confidence(problem.t, centroid) if result.has_solution else 0.0
        # Why, read off the model as the last attempt left it (a copy is relaxed; nothing above changes)
        explanation = (feasibility.explain(self, problem)
                       if self.explain and not result.has_solution and result.status == "infeasible" else None)
        return Plan(u=inputs[0].copy(), inputs=inputs, states=states, centroid=centroid,
                    status=status, fallback=fallback, certified=bool(certifiable and result.has_solution),
                    confidence=confidence, robustness=robustness, objective=objective, solve_ms=solve_ms,
                    planned=self.planned, planned_inputs=planned_inputs, milp_solves=solves, problem=problem,
                    attempt=index, explanation=explanation)

    def _solve_rounds(self) -> tuple[encoding.SolveResult, int]:
        """Solve, adding violated tangent cuts until the cost is within h²/4 per scalar; return
        the result and how many MILP solves it took."""
        if self.strategy == "baseline":
            solves = 0
            while True:
                result = encoding.solve(self.highs)
                solves += 1
                if self._cuts is None or not result.has_solution or not self._cuts.separate(self.highs, result.x):
                    return result, solves
        return self._solve_lp_first()

    def _solve_lp_first(self) -> tuple[encoding.SolveResult, int]:
        """The ``"lp-first"`` rounds (module docstring). After a MILP solve that needed new cuts,
        the cuts are converged with its binaries fixed, on the LP (hot-started pivots, not MILP
        solves). Cuts only raise the optimum, so the MILP's dual bound still bounds it: when the
        converged point costs no more than that bound, within HiGHS' gap, it is optimal and the
        step is closed; else it is the next MILP's start."""
        twin, solves = self.highs, 0
        incumbent, start = None, None      # the best integral point known; HiGHS' MIP start (x)
        while True:
            result = encoding.solve(twin.lp)
            if result.status == "infeasible":
                return result, solves              # the relaxation is infeasible: so is the MILP
            while (self.node_cuts and self._cuts is not None and result.status == "optimal"
                   and not self._integral(result.x) and self._cuts.separate(twin, result.x)):
                result = encoding.solve(twin.lp)   # a fractional point's cuts first: a tighter bound
            if result.status == "optimal" and not self._integral(result.x):
                result, found = self._by_guesses(result)
                if found is not None and (incumbent is None or found.objective < incumbent.objective):
                    incumbent = found
                if found is not None and start is None:
                    start = found.x
            if not (result.status == "optimal" and self._integral(result.x)):
                result = self._solve_milp(result, incumbent, start)
                solves += 1
            if self._cuts is None or not result.has_solution or not self._cuts.separate(twin, result.x):
                return result, solves
            fixed = self._converge_cuts(result.x)
            if fixed.has_solution and result.bound is not None and self._within_gap(fixed.objective, result.bound):
                # new cuts only raise the optimum, so the last bound still holds
                return dataclasses.replace(fixed, bound=result.bound), solves
            incumbent = fixed if fixed.has_solution else None
            start = fixed.x if fixed.has_solution else result.x

    def _solve_milp(self, relaxed: encoding.SolveResult, incumbent: encoding.SolveResult | None,
                    start: np.ndarray | None) -> encoding.SolveResult:
        """The MILP's optimum when the relaxation ``relaxed`` is fractional: by branching on the
        relaxation from ``incumbent`` (:mod:`dpmtl_core.branching`), or, past its node limit or
        with :attr:`branch` off, by HiGHS' MILP solver from the point ``start`` (else the
        previous plan's binaries shifted by one step)."""
        if self.branch and relaxed.status == "optimal":
            separate = ((lambda x: self._cuts.separate(self.highs, x))
                        if self.node_cuts and self._cuts is not None else None)
            tree = branching.branch(self.highs.lp, self._branch_order, relaxed, incumbent, self._within_gap,
                                    separate=separate)
            if tree.result is not None:
                # an optimum above the relaxation's cost: no guess could have closed this step
                self._skip_guesses = tree.result.has_solution and not self._within_gap(
                    tree.result.objective, relaxed.objective)
                return tree.result
            if tree.incumbent is not None:
                start = tree.incumbent.x
        mip_start = (np.arange(start.size, dtype=np.int32), start) if start is not None else self._shifted_start()
        if mip_start is not None:
            self.highs.milp.setSolution(len(mip_start[0]), mip_start[0], mip_start[1])
        self.highs_milp_runs += 1
        return encoding.solve(self.highs.milp)

    def _within_gap(self, objective: float, bound: float) -> bool:
        """Whether a feasible point of this cost is optimal given a lower bound on the optimum,
        by HiGHS' own criterion (mip_abs_gap, or mip_rel_gap relative to the cost)."""
        return objective - bound <= max(self._mip_abs_gap, self._mip_rel_gap * abs(objective))

    def _converge_cuts(self, x: np.ndarray) -> encoding.SolveResult:
        """Fix the binaries at their values in ``x`` and add cuts on the LP until none is
        violated; return that LP's result (a feasible point of the MILP with every cut)."""
        b = self._binaries.astype(np.int32)
        with self._fixed(b, np.round(x[b])):
            while True:
                result = encoding.solve(self.highs.fixing)
                if not result.has_solution or not self._cuts.separate(self.highs, result.x):
                    return result

    def _integral(self, x: np.ndarray) -> bool:
        return branching.fractional(x[self._binaries]) is None

    def _by_guesses(self, relaxed: encoding.SolveResult
                    ) -> tuple[encoding.SolveResult, encoding.SolveResult | None]:
        """(a MILP optimum found by LPs alone, or ``relaxed`` if no guess gives one; the cheapest
        integral point the guesses found, an incumbent for the MILP, or None).

        Each guess fixes binaries and re-solves the relaxation. It is accepted when the result is
        integral and costs the relaxation's optimum within HiGHS' MIP gap: the relaxation's cost
        is a lower bound, so that point is a MILP optimum. The guesses, in order:

        1. the predicate indicators at their truth values on the relaxation's signal (the
           encoding's completeness assignment, :meth:`FormulaEncoding.indicator_values`);
        2. the same on the signal of the previous plan shifted by one step (its inputs from
           j + 1, then zero): the receding horizon's own candidate, which meets the tasks
           whenever the previous plan did, and costs nothing where the tangent-cut cost is flat
           around u = 0 (|u| ≤ h/2), where agents at rest often plan such moves;
        3. every binary rounded up from its relaxed value (an indicator at 1 only asks its
           predicate to hold, which the relaxed signal nearly does);
        4. the previous plan's binaries shifted by one step.

        The guess that closed the last step closed this way is tried first (at rest, the same
        one closes step after step). With :attr:`branch`, none is tried after a step whose tree
        found the optimum above the relaxation's cost (no guess could have closed it), until a
        step closes without the MILP or at the relaxation's cost: on the approach such steps
        follow each other, and the tree's first dive (:mod:`dpmtl_core.branching`) finds the
        guesses' points itself (docs/design.md D14).
        """
        if self._skip_guesses:
            return relaxed, None

        def on_shifted_plan():
            shifted = self._shifted_plan(relaxed.x)
            return None if shifted is None else self._truth_values(shifted)

        b = self._binaries.astype(np.int32)
        guesses = [lambda: self._truth_values(relaxed.x), on_shifted_plan,
                   lambda: (b, np.ceil(relaxed.x[b] - branching.INTEGRALITY_TOL)), self._shifted_start]
        first = self._last_guess     # the guess that closed the last such step goes first
        best = None
        for k in [first] + [k for k in range(len(guesses)) if k != first]:
            guess = guesses[k]()
            if guess is None or not guess[0].size:
                continue
            fixed = self._fixed_lp(*guess)
            if fixed.status != "optimal" or not self._integral(fixed.x):
                continue
            if self._within_gap(fixed.objective, relaxed.objective):
                self._last_guess = k
                return dataclasses.replace(fixed, bound=relaxed.objective), None
            if best is None or fixed.objective < best.objective:
                best = fixed
        return relaxed, best

    def _truth_values(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The binary predicate indicators' truth values on the signal in ``x``."""
        parts = [enc.indicator_values(x) for enc in (self._own, self._sys)]
        cols = np.concatenate([c for c, _ in parts])
        vals = np.concatenate([v for _, v in parts])
        keep = np.isin(cols, self._binaries)
        return cols[keep], vals[keep]

    def _shifted_plan(self, relaxed: np.ndarray) -> np.ndarray | None:
        """The relaxation's point ``relaxed`` with every planned input set to the previous
        solution's, shifted by one step (zero at the end), and the own states and ζ̂_i moved
        with them; None without a previous solution.

        The plant is linear, so the signal moves by the inputs' change through its impulse
        responses (:meth:`_reach_maps`): the point an LP with those inputs fixed would find for
        the signal, without solving it. Only the signal is read (:meth:`_truth_values`); the
        guess it gives is checked by its own LP. With :attr:`shift_by_lp`, that LP is solved
        (None if it is infeasible)."""
        if self._previous_x is None:
            return None
        u = self._previous_x[self._inputs]
        shifted = np.concatenate([u[:, 1:], np.zeros_like(u[:, :1])], axis=1)
        if self.shift_by_lp:
            result = self._fixed_lp(self._inputs.ravel(), shifted.ravel())
            return result.x if result.status == "optimal" else None
        change = shifted - relaxed[self._inputs]                       # (planned agents, K, d)
        own_s, own_z = self._responses
        x = relaxed.copy()
        x[self._own_s] += own_s @ change[self._own_at]
        x[self._own_z] += np.einsum("lkj,ljd->kd", own_z, change)
        return x

    def _fixed_lp(self, cols: np.ndarray, vals: np.ndarray) -> encoding.SolveResult:
        """The relaxation re-solved with columns ``cols`` fixed at ``vals``."""
        with self._fixed(cols, vals):
            return encoding.solve(self.highs.fixing)

    @contextlib.contextmanager
    def _fixed(self, cols: np.ndarray, vals: np.ndarray) -> Iterator[None]:
        """The relaxation's copy for fixings (:attr:`_Twin.fixing`) with columns ``cols``
        fixed at ``vals`` (clipped to their bounds) for the block; the bounds are restored after."""
        lp, cols = self.highs.fixing, np.asarray(cols, dtype=np.int32)
        lower, upper = encoding.column_bounds(lp, cols)
        vals = np.clip(vals, lower, upper)
        lp.changeColsBounds(cols.size, cols, vals, vals)
        try:
            yield
        finally:
            lp.changeColsBounds(cols.size, cols, lower, upper)

    def _shifted_start(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The previous solution's leaf binaries one step on (the value at signal index j + 1 as
        the one at j): a partial MIP start, which HiGHS completes or drops."""
        if self._previous_x is None or not self._shift[0].size:
            return None
        return self._shift[0], np.round(self._previous_x[self._shift[1]])

    def _rollout(self, s: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        out = [s]
        for u in inputs:
            out.append(self.me.a * out[-1] + self.me.b * u)
        return np.array(out)

    def _confidence(self, t: int, centroid: np.ndarray) -> float:
        """Lower bound on P(η ⊨ φ_s at t) if ζ̂_i follows the plan (docs/theory.md §4 caveat: only j = 0 is realised)."""
        rho = self._rho_from(t)
        table = [error_bound.confidence_from_margin(leaf.robustness_trace(centroid), rho, self.rule)
                 for leaf in self.phi_s.leaves()]

        def p(leaf: int, k: int) -> float:
            return float(table[leaf][k]) if k < len(centroid) else 0.0   # beyond the plan: depth −inf

        return float(certificate.lower_bound(self.phi_s, p, 0))


class CooperativeController(Controller):
    """Every agent's inputs, predicted states ŝ_l and consensus copy ζ̂_l are columns (the paper's
    notation): the model grows with n."""

    def _plant(self, m: encoding.MILP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, K, d, a, b = self.sc.n, self.K, self.sc.dim, self.a, self.b
        ub_u = np.repeat(self.umax[:, None, None], K, axis=1).repeat(d, axis=2)
        U = m.add_vars(n * K * d, -ub_u.ravel(), ub_u.ravel()).reshape(n, K, d)

        # predicted states SH[l, k, d] (own row = the true planned state), consensus copy Z[l, k, d]
        SH = np.empty((n, K + 1, d), dtype=int)
        for l in range(n):
            lim = np.repeat(self.bs[l][:, None], d, axis=1).ravel()
            SH[l] = m.add_vars((K + 1) * d, -lim, lim).reshape(K + 1, d)
        bz = np.tile(np.repeat(self.bz, d), n)
        Z = m.add_vars(n * (K + 1) * d, -bz, bz).reshape(n, K + 1, d)

        rows, cols, vals = [], [], []
        r = 0
        for l in range(n):
            for k in range(K):
                for c in range(d):   # ŝ_l[k+1] − a_l ŝ_l[k] − b_l u_l[k] = 0
                    rows += [r, r, r]; cols += [SH[l, k + 1, c], SH[l, k, c], U[l, k, c]]
                    vals += [1.0, -a[l], -b[l]]; r += 1
        nz = np.nonzero(self.V)
        for k in range(K):
            for l in range(n):
                sel = nz[1][nz[0] == l]
                for c in range(d):
                    if self.lag:   # ζ̂_l[k+1] − Σ_m V_lm (ζ̂_m[k] + ŝ_m[k+1] − ŝ_m[k]) = 0
                        rows += [r] * (1 + 3 * len(sel)); cols += [Z[l, k + 1, c]]
                        cols += list(Z[sel, k, c]) + list(SH[sel, k + 1, c]) + list(SH[sel, k, c])
                        w = list(-self.V[l, sel])
                        vals += [1.0] + w + w + [-x for x in w]; r += 1
                        continue
                    # ζ̂_l[k+1] − Σ_m V_lm ζ̂_m[k] − ŝ_l[k+1] + ŝ_l[k] = 0
                    rows += [r] * (3 + len(sel)); cols += [Z[l, k + 1, c], SH[l, k + 1, c], SH[l, k, c]]
                    cols += list(Z[sel, k, c]); vals += [1.0, -1.0, 1.0] + list(-self.V[l, sel]); r += 1
        m.add_rows(np.zeros(r), np.zeros(r), (rows, cols, vals))
        self._SH, self._Z = SH, Z
        return U, SH[self.i], Z[self.i]

    def _set_initial(self, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> None:
        lo_s, hi_s, lo_z, hi_z = self._reach_box(s, s_hat, zeta_hat)   # k = 0: the values themselves
        cols = np.concatenate([self._SH.ravel(), self._Z.ravel()]).astype(np.int32)
        lo, hi = np.concatenate([lo_s.ravel(), lo_z.ravel()]), np.concatenate([hi_s.ravel(), hi_z.ravel()])
        self._set_cols(cols, lo, hi)


class OwnController(Controller):
    """``others = "zero"``: only the own inputs, states and centroid estimate are columns.

    With the others unforced, ŝ_l[k] = a_l^k ŝ_l[0] for l ≠ i, and unrolling the consensus
    propagation gives agent i's own row as an affine map of its own planned states:

        ζ̂_i[k] = (V^k ζ̂[0])_i + Σ_{l≠i} Σ_{m=1..k} (V^{k−m})_il (a_l^m − a_l^{m−1}) ŝ_l[0]
                 + Σ_{m=1..k} (V^{k−m})_ii (s[m] − s[m−1]).

    So the model holds one row per (k, d) for ζ̂_i (its last sum as coefficients, the rest as
    the row's right-hand side, set every step) instead of the n(2H)d rows of every ŝ_l and ζ̂_l:
    its size does not grow with n. The eliminated columns were fixed by the equations, and their
    bounds (the reachable sets) are implied, so the feasible set in (u_i, s, ζ̂_i) and the
    optimum are those of the full model. Column bounds and big-M are as in the full model.
    """

    def _plant(self, m: encoding.MILP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        K, d, i, a, b = self.K, self.sc.dim, self.i, self.a, self.b
        U = m.add_vars(K * d, -self.umax[i], self.umax[i]).reshape(K, d)
        S = m.add_vars((K + 1) * d, -np.repeat(self.bs[0], d), np.repeat(self.bs[0], d)).reshape(K + 1, d)
        Z = m.add_vars((K + 1) * d, -np.repeat(self.bz, d), np.repeat(self.bz, d)).reshape(K + 1, d)
        rows, cols, vals = [], [], []
        r = 0
        for k in range(K):
            for c in range(d):   # s[k+1] − a_i s[k] − b_i u[k] = 0
                rows += [r, r, r]; cols += [S[k + 1, c], S[k, c], U[k, c]]
                vals += [1.0, -a[i], -b[i]]; r += 1
        m.add_rows(np.zeros(r), np.zeros(r), (rows, cols, vals))
        # V^j for j = 0..K+1; p[j] = (V^j)_ii; increments pass V ``lag`` more times
        lag = self.lag
        Vp = _v_powers(self.V, K)
        p = Vp[:, i, i]
        rows, cols, vals = [], [], []
        r = 0
        for k in range(1, K + 1):
            for c in range(d):   # ζ̂_i[k] − Σ_m p[k−m+lag] (s[m] − s[m−1]) = constant
                coef = np.zeros(k + 1)
                for mm in range(1, k + 1):
                    coef[mm] -= p[k - mm + lag]
                    coef[mm - 1] += p[k - mm + lag]
                rows += [r] * (k + 2); cols += [Z[k, c]] + list(S[: k + 1, c]); vals += [1.0] + list(coef); r += 1
        self._zero_rows = m.add_rows(np.zeros(r), np.zeros(r), (rows, cols, vals))
        # The rows' constants are linear in the data: (V^k ζ̂[0])_i + Σ_{l≠i} G[k]_il ŝ_l[0], with
        # G[k]_il = Σ_{m=1..k} (V^{k−m+lag})_il (a_l^m − a_l^{m−1}) the run's shared unforced gain
        # (:meth:`_reach_maps`): both maps are row i of shared arrays, views that cost no memory.
        G = self._unforced[2]
        self._zero_maps = (Vp[1:K + 1, i], G[1:K + 1, i])                          # two (K, n) views
        return U[None], S, Z

    def _set_initial(self, s: np.ndarray, s_hat: np.ndarray, zeta_hat: np.ndarray) -> None:
        """Fix s[0] and ζ̂_i[0], bound the later ones by this step's reachable box, and set the
        affine map's constants."""
        h, i = self.highs, self.i
        shat0 = np.clip(s_hat, -self._others_s0, self._others_s0)
        shat0[i] = 0.0                      # the own state enters through the rows' coefficients
        zeta0 = np.clip(zeta_hat, -self.bz[0], self.bz[0])
        lo_s, hi_s, lo_z, hi_z = self._reach_box(s, s_hat, zeta_hat)   # k = 0: the values themselves
        cols = np.concatenate([self._own_s.ravel(), self._own_z.ravel()]).astype(np.int32)
        self._set_cols(cols, np.concatenate([lo_s[0].ravel(), lo_z[0].ravel()]),
                       np.concatenate([hi_s[0].ravel(), hi_z[0].ravel()]))
        Vz, G = self._zero_maps
        rhs = (Vz @ zeta0 + G @ shat0).ravel()                                 # (K, d), k-major like the rows
        rows = self._zero_rows.astype(np.int32)
        if h.changeRowsBounds(len(rows), rows, rhs, rhs) != highspy.HighsStatus.kOk:
            raise RuntimeError("HiGHS rejected the consensus map's constants")
