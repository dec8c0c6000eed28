"""MTL to MILP on HiGHS: the lower-bound encoding, cost linearisations and a small model builder.

The controller solves, every step, a mixed-integer linear program whose constraints say "the
robustness of φ is at least a margin at every start time of the horizon" (docs/design.md D5, docs/theory.md §7
and §8). This module builds that program.

**Model builder.** :class:`MILP` collects columns (bounds, cost, integrality) and rows (bounds and
a sparse matrix) in arrays and hands them to HiGHS once, through the matrix API (``passModel``
with a column-wise ``HighsLp``): the expression API is about 60× slower. :func:`solve` runs a
built ``highspy.Highs`` and returns a :class:`SolveResult`. Every model runs with ``threads=1``,
a fixed ``random_seed`` and no output, so the same model gives the same answer (docs/design.md D2).

**Lower-bound encoding** (:func:`encode`). The formula is put in negation normal form
(:meth:`Formula.nnf`); every (subformula, absolute time) gets one variable z in [0, 1], shared by
all start times, and the root at every start is constrained to z ≥ 1. z = 1 means "this
subformula holds with the required margin"; z = 0 leaves it free.

* predicate leaf ``a·x <= b`` at time k with margin r: ``a·x(k) + M z <= b − r‖a‖ + M``, i.e.
  the face holds with signed distance ≥ r when z = 1 and the row is slack when z = 0;
* conjunctions (``&``, ``G``, the inside of an until option): ``z <= z_i`` for every operand;
* disjunctions (``|``, ``F``, the options of ``U``, the per-instant choice of ``R``):
  ``z <= Σ z_i``.

*Which variables are binary, and why.* A disjunction at z = 1 only forces Σ z_i ≥ 1; if its
operands were continuous, two halves would satisfy it while enforcing neither. So **the operands
of every disjunction with at least two live operands are binary** — for ``F[a,b) in(R)`` that is
the leaf's z at each time of the window, one binary per (leaf, absolute time), shared by every
start. Everything else is continuous: by induction every z = 1 node holds (a conjunction at 1
forces its operands to 1; a disjunction at 1 forces some binary operand to 1), so the encoding is
**sound**; setting every z to the truth value of its subformula satisfies every row, so it is
**complete**. Hence, for linear predicates and signal columns within their bounds, the model is
feasible iff ``robustness(φ, signal, j) >= margin`` at every start j (property-tested through
:func:`check_feasible`). Constants fold (``true`` is a column fixed at 1, ``false`` at 0; a
disjunction or conjunction with one live operand is that operand; ``F``/``U``/``R`` with a
one-sample window need no binary).

*Until.* ``φ1 U[a,b) φ2`` at k is the disjunction over t' of the options "φ2 at t' and φ1 on
[k+a, t')". The earlier samples are chained: g(t'+1) <= g(t'), g(t'+1) <= z(φ1, t'), and the
option is ``z <= z(φ2, t'), z <= g(t')``: O(b) rows per until where one row per option and
earlier sample is O(b²) (``until = "pairs"``, kept for comparison). Both have the same
projection onto the other columns (g(t') may be the least φ1 on [k+a, t')), so the same plans
and the same relaxation; nested untils over long windows are where the rows go.

*Regions.* ``in(Box)`` is the conjunction of the box's finite faces, each with depth ≥ r; the
minimum over faces equals the Euclidean depth inside, so this is exact for r ≥ 0 (for r < 0 it
accepts the min-over-faces robustness, which has the same sign as Dist but a smaller magnitude
outside, so it is looser than Euclidean there). ``notin(Box)`` is the disjunction of the
complements of its faces (one binary per face and time): exact for r ≤ 0, and for r > 0
conservative near the corners, where the Euclidean distance to the box exceeds every single
face's distance. A :class:`HalfPlane` region is one face, exact for every r.

**Margins.** ``margin`` is a float or a callable ``margin(leaf_index, abs_time)``, where
``leaf_index`` is the leaf's pre-order index in ``formula.nnf().leaves()`` (the same order as
``formula.leaves()``: NNF keeps the leaves in place). Sharing one variable per (node, absolute
time) is valid because margins depend on (leaf, absolute time) only. A margin of ``+inf`` means
"this leaf cannot be used at that time": its z is fixed to 0 and its rows are made free instead of
relying on a huge M. :meth:`FormulaEncoding.set_margin` changes all margins of a built
``highspy.Highs`` in place (row bounds, big-M coefficients, pruned leaves' bounds).

*The logarithmic disjunction* (``encoding = "log"``, docs/theory.md §7, Kurtz & Lin 2022). A
disjunction of k operands gets private copies w_i ≤ z_i (the operands' z are shared by the
disjunctions of several starts), z ≤ Σ w_i, and ⌈log2 k⌉ binaries that let at most one copy be
nonzero (:meth:`_Encoder.choose_one`); the faces of a ``notin(Box)`` get the same choice without
copies. Sound and complete like the standard encoding, with no binary operands.

**Bounds from a box.** :meth:`FormulaEncoding.set_bounds` takes M from the box the columns are
bounded by now (the controller: the step's reachable set) and fixes to 0 the indicators whose
face cannot hold anywhere in it, and to 1 a predicate's z whose faces hold throughout it.

**Big-M.** Each predicate row gets its own M from the bounds of its columns, taken when
:func:`encode` runs: ``M = max(max_box(a·x) − (b − r‖a‖), 1)`` (the floor of 1 keeps the
coefficient in the matrix; any M at least the bound is valid). If a needed bound is infinite, M
falls back to :data:`BIG_M_FALLBACK` = 1e4: still sound, but complete only while
``a·x − b + r‖a‖ <= 1e4`` on the chosen trajectory. The columns' bounds may be tightened after
encoding (M stays valid) but not widened.

**Cost bounds.** With big-M rows alone, every indicator may be a fraction in the relaxation,
so a cost that is small when the plan stays put relaxes to 0 and the solver proves nothing.
:func:`cost_bounds` takes lower bounds on what each leaf (and each ordered walk through leaves)
costs, carries them through the formula (a conjunction costs its dearest operand and its
operands' walks joined, a disjunction its cheapest operand) and adds rows ``C >= Σ c_i w_i``
per disjunction over private copies w_i of its operands: valid for every plan, so the optimum
is kept, and the relaxation then costs the cheapest way to meet the formula.

**Costs.** HiGHS cannot solve MIQP (docs/theory.md §7), so Σu² is replaced by tangent cuts
(:func:`quadratic_cost`, docs/theory.md §7: grid g_j = −U + j·h, w ≥ 2 g_j u − g_j², error at most
h²/4 per scalar); :func:`l1_cost` gives Σ|u|.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Union

import highspy
import numpy as np

from .mtl import (
    Always,
    And,
    Eventually,
    FalseF,
    Formula,
    InRegion,
    Or,
    Predicate,
    Release,
    TrueF,
    Until,
)

__all__ = [
    "BIG_M_FALLBACK",
    "ENCODINGS",
    "MILP",
    "SolveResult",
    "solve",
    "encode",
    "FormulaEncoding",
    "quadratic_cost",
    "TangentCuts",
    "l1_cost",
    "cost_bounds",
    "check_feasible",
]

#: M used for a predicate row when a bound it needs is infinite (module docstring).
BIG_M_FALLBACK = 1e4

#: A face counts as unable to hold in a box only if min a·x exceeds b − r‖a‖ by more than this
#: (:meth:`FormulaEncoding.set_bounds`; below HiGHS' feasibility tolerance it could still be met).
_HOLD_TOL = 1e-7

#: The encodings of a disjunction (module docstring): one binary per operand, or ⌈log2 k⌉.
ENCODINGS = ("standard", "log")

#: Options set on every model: deterministic and silent (docs/design.md D2).
BASE_OPTIONS: Mapping[str, object] = {"output_flag": False, "threads": 1, "random_seed": 0}

Margin = Union[float, Callable[[int, int], float]]


# --------------------------------------------------------------------------------------------
# Model builder
# --------------------------------------------------------------------------------------------


def _column(value, n: int, field: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{field} must be a scalar or have {n} entries, got shape {arr.shape}")
    if np.isnan(arr).any():
        raise ValueError(f"{field} contains NaN")
    return arr


def _read_only(arr: np.ndarray) -> np.ndarray:
    view = arr.view()
    view.flags.writeable = False
    return view


class MILP:
    """A mixed-integer linear program under construction: min cost·x, lower <= A x <= upper,
    lb <= x <= ub, some columns integer."""

    def __init__(self) -> None:
        self._lb = np.zeros(0)
        self._ub = np.zeros(0)
        self._cost = np.zeros(0)
        self._integer = np.zeros(0, dtype=bool)
        self._row_lower = np.zeros(0)
        self._row_upper = np.zeros(0)
        self._entries: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (row, col, value) blocks

    @property
    def num_cols(self) -> int:
        return self._lb.size

    @property
    def num_rows(self) -> int:
        return self._row_lower.size

    @property
    def lb(self) -> np.ndarray:
        """Column lower bounds (read-only; change them with :meth:`set_bounds`)."""
        return _read_only(self._lb)

    @property
    def ub(self) -> np.ndarray:
        """Column upper bounds (read-only)."""
        return _read_only(self._ub)

    @property
    def integer(self) -> np.ndarray:
        """Boolean mask of the integer columns (read-only)."""
        return _read_only(self._integer)

    def add_vars(self, n: int, lb, ub, integer: bool = False, cost=0.0) -> np.ndarray:
        """Add ``n`` columns; ``lb``, ``ub``, ``cost`` are scalars or length-n arrays. Returns
        their indices."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n must be a non-negative integer, got {n!r}")
        lo, hi = _column(lb, n, "lb"), _column(ub, n, "ub")
        if (lo > hi).any():
            raise ValueError(f"lb exceeds ub for column {int(np.argmax(lo > hi)) + self.num_cols}")
        c = _column(cost, n, "cost")
        if not np.isfinite(c).all():
            raise ValueError("cost must be finite")
        cols = np.arange(self.num_cols, self.num_cols + n)
        self._lb = np.concatenate([self._lb, lo])
        self._ub = np.concatenate([self._ub, hi])
        self._cost = np.concatenate([self._cost, c])
        self._integer = np.concatenate([self._integer, np.full(n, bool(integer))])
        return cols

    def set_bounds(self, cols, lb, ub) -> None:
        """Change the bounds of existing columns (before :meth:`build`)."""
        cols = self._check_cols(cols)
        lo, hi = _column(lb, cols.size, "lb"), _column(ub, cols.size, "ub")
        if (lo > hi).any():
            raise ValueError("lb exceeds ub")
        self._lb[cols] = lo
        self._ub[cols] = hi

    def set_integer(self, cols) -> None:
        """Make existing columns integer."""
        self._integer[self._check_cols(cols)] = True

    def add_rows(self, lower, upper, A) -> np.ndarray:
        """Add rows ``lower <= A x <= upper``. ``A`` is a scipy.sparse matrix over the columns so
        far (it may have fewer columns) or COO triplets ``(rows, cols, values)`` with rows
        numbered from 0; ``lower``/``upper`` are scalars or one entry per row (with triplets and
        scalar bounds, the rows are 0 … max(rows)). Returns the row indices."""
        if hasattr(A, "tocoo"):   # a scipy.sparse matrix (duck-typed: the agents never import scipy)
            coo = A.tocoo()
            m = coo.shape[0]
            if coo.shape[1] > self.num_cols:
                raise ValueError(f"A has {coo.shape[1]} columns but the model has {self.num_cols}")
            r, c, v = coo.row, coo.col, coo.data
        else:
            try:
                r, c, v = (np.asarray(part) for part in A)
            except (TypeError, ValueError):
                raise ValueError(
                    "A must be a scipy.sparse matrix or a (rows, cols, values) triplet"
                ) from None
            if np.ndim(lower) or np.ndim(upper):
                m = max(np.size(lower), np.size(upper))
            else:  # scalar bounds: as many rows as the triplets name
                m = int(np.max(r)) + 1 if np.size(r) else 1
            if r.shape != c.shape or r.shape != v.shape or r.ndim != 1:
                raise ValueError("A's rows, cols and values must be 1-D arrays of one length")
            if r.size and (r.min() < 0 or r.max() >= m):
                raise ValueError(f"A's row indices must lie in [0, {m})")
            self._check_cols(c)
        lo, hi = _column(lower, m, "lower"), _column(upper, m, "upper")
        if (lo > hi).any():
            raise ValueError(f"lower exceeds upper for row {int(np.argmax(lo > hi))}")
        v = np.asarray(v, dtype=float)
        if not np.isfinite(v).all():
            raise ValueError("A has non-finite entries")
        rows = np.arange(self.num_rows, self.num_rows + m)
        self._entries.append((np.asarray(r, np.int64) + self.num_rows, np.asarray(c, np.int64), v))
        self._row_lower = np.concatenate([self._row_lower, lo])
        self._row_upper = np.concatenate([self._row_upper, hi])
        return rows

    def _check_cols(self, cols) -> np.ndarray:
        cols = np.asarray(cols)
        if cols.size and (cols.dtype.kind not in "iu" or cols.min() < 0 or cols.max() >= self.num_cols):
            raise ValueError(f"column indices must be integers in [0, {self.num_cols})")
        return cols.astype(np.int64).ravel()

    def columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The constraint matrix in compressed columns, as HiGHS takes it: (start, index, value),
        each column's rows in increasing order and duplicate entries summed (scipy's canonical CSC,
        computed with numpy so that building a model needs no scipy)."""
        if self._entries:
            r, c, v = (np.concatenate(p) for p in zip(*self._entries))
        else:
            r = c = np.zeros(0, np.int64)
            v = np.zeros(0)
        order = np.lexsort((r, c))
        r, c, v = r[order], c[order], v[order]
        if r.size:
            first = np.flatnonzero(np.concatenate([[True], (r[1:] != r[:-1]) | (c[1:] != c[:-1])]))
            if first.size < r.size:
                r, c, v = r[first], c[first], np.add.reduceat(v, first)
        start = np.zeros(self.num_cols + 1, np.int64)
        np.cumsum(np.bincount(c, minlength=self.num_cols), out=start[1:])
        return start, r, v

    def matrix(self) -> "scipy.sparse.csc_array":  # noqa: F821 (scipy is imported here only)
        """The constraint matrix as a scipy.sparse CSC array (duplicate entries summed)."""
        import scipy.sparse as sp

        start, index, value = self.columns()
        return sp.csc_array((value, index, start), shape=(self.num_rows, self.num_cols))

    def build(
        self, time_limit: float | None = None, options: Mapping[str, object] | None = None,
        relaxed: bool = False,
    ) -> highspy.Highs:
        """A ``highspy.Highs`` holding this model, passed in one ``passModel`` call; with
        ``relaxed``, its LP relaxation (every column continuous, integer columns keep their
        bounds)."""
        start, index, value = self.columns()
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = self.num_cols, self.num_rows
        lp.col_cost_ = self._cost
        lp.col_lower_, lp.col_upper_ = self._lb, self._ub
        lp.row_lower_, lp.row_upper_ = self._row_lower, self._row_upper
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_ = start.astype(np.int32)
        lp.a_matrix_.index_ = index.astype(np.int32)
        lp.a_matrix_.value_ = value
        if self._integer.any() and not relaxed:
            kinds = (highspy.HighsVarType.kContinuous, highspy.HighsVarType.kInteger)
            lp.integrality_ = [kinds[int(flag)] for flag in self._integer]
        highs = highspy.Highs()
        settings = dict(BASE_OPTIONS)
        if time_limit is not None:
            if not time_limit > 0:
                raise ValueError(f"time_limit must be positive, got {time_limit}")
            settings["time_limit"] = float(time_limit)
        settings.update(options or {})
        for name, value in settings.items():
            if highs.setOptionValue(name, value) != highspy.HighsStatus.kOk:
                raise ValueError(f"HiGHS rejected option {name}={value!r}")
        if highs.passModel(lp) == highspy.HighsStatus.kError:
            raise RuntimeError("HiGHS rejected the model")
        return highs

    def solve(
        self, time_limit: float | None = None, options: Mapping[str, object] | None = None
    ) -> SolveResult:
        """Build and solve once."""
        return solve(self.build(time_limit, options))


@dataclass(frozen=True)
class SolveResult:
    """The outcome of one solve.

    ``status`` is "optimal", "infeasible", "time_limit", "unbounded", "infeasible_or_unbounded",
    ... ; ``x`` and ``objective`` are set whenever HiGHS holds a feasible primal solution
    (``primal_status == "feasible"``), which under a time limit is the incumbent. ``bound`` is
    the proven lower bound on the optimum: a MILP's dual bound, an optimal LP's objective.
    """

    status: str
    primal_status: str
    objective: float | None
    x: np.ndarray | None
    solve_ms: float
    mip_gap: float | None
    bound: float | None = None

    @property
    def has_solution(self) -> bool:
        return self.x is not None


_STATUS = {
    highspy.HighsModelStatus.kOptimal: "optimal",
    highspy.HighsModelStatus.kModelEmpty: "optimal",  # no columns: trivially optimal
    highspy.HighsModelStatus.kInfeasible: "infeasible",
    highspy.HighsModelStatus.kUnboundedOrInfeasible: "infeasible_or_unbounded",
    highspy.HighsModelStatus.kUnbounded: "unbounded",
    highspy.HighsModelStatus.kTimeLimit: "time_limit",
    highspy.HighsModelStatus.kIterationLimit: "iteration_limit",
    highspy.HighsModelStatus.kSolutionLimit: "solution_limit",
    highspy.HighsModelStatus.kInterrupt: "interrupted",
}
_PRIMAL = {0: "none", 1: "infeasible", 2: "feasible"}


def solve(highs: highspy.Highs) -> SolveResult:
    """Run a built model and collect status, incumbent and wall time."""
    start = time.perf_counter()
    highs.run()
    solve_ms = (time.perf_counter() - start) * 1e3
    model_status = highs.getModelStatus()
    status = _STATUS.get(model_status)
    if status is None:
        status = "error: " + highs.modelStatusToString(model_status)
    info = _Info(highs)   # the few values read, one by one (the whole HighsInfo is a costly copy)
    primal = _PRIMAL.get(int(info.primal_solution_status), "none")
    if model_status == highspy.HighsModelStatus.kModelEmpty:
        primal = "feasible"
    x = objective = gap = bound = None
    if primal == "feasible":
        x = np.array(highs.getSolution().col_value)
        objective = float(info.objective_function_value)
        gap = float(info.mip_gap) if math.isfinite(info.mip_gap) else None
        if status == "optimal":
            dual = float(info.mip_dual_bound)
            bound = dual if math.isfinite(dual) and info.mip_node_count >= 0 else objective
    return SolveResult(status, primal, objective, x, solve_ms, gap, bound)


def column_bounds(highs: highspy.Highs, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the columns ``cols`` of a built model, in their order.

    HiGHS reads a set of columns only in ascending order without repeats; any other set gives
    an error status and zeros, so the set is sorted and the result put back in order."""
    cols = np.asarray(cols, dtype=np.int32)
    unique, back = np.unique(cols, return_inverse=True)
    status, _, _, lower, upper, _ = highs.getCols(unique.size, unique)
    if status != highspy.HighsStatus.kOk:
        raise RuntimeError(f"HiGHS could not read the bounds of {unique.size} columns")
    return np.asarray(lower, dtype=float)[back], np.asarray(upper, dtype=float)[back]


class _Info:
    """``highs.getInfo()``'s fields, read on demand (the whole record where HiGHS has none valid)."""

    def __init__(self, highs: highspy.Highs) -> None:
        self._highs = highs

    def __getattr__(self, name: str):
        status, value = self._highs.getInfoValue(name)
        if status != highspy.HighsStatus.kOk:
            value = getattr(self._highs.getInfo(), name)
        return value


# --------------------------------------------------------------------------------------------
# Formula encoding
# --------------------------------------------------------------------------------------------


def _margin_function(margin: Margin) -> Callable[[int, int], float]:
    """Validate ``margin`` and return it as a function of (leaf index, absolute time)."""
    if callable(margin):
        def checked(leaf: int, k: int) -> float:
            r = float(margin(leaf, k))
            if math.isnan(r) or r == -math.inf:
                raise ValueError(f"margin({leaf}, {k}) = {r}: must be finite or +inf")
            return r
        return checked
    r = float(margin)
    if math.isnan(r) or r == -math.inf:
        raise ValueError(f"margin must be finite or +inf, got {margin}")
    return lambda leaf, k: r


@dataclass(frozen=True)
class _FaceRows:
    """The predicate rows ``a·x + M z <= b − r‖a‖ + M`` of an encoding, as parallel arrays."""

    rows: np.ndarray  # row index
    z: np.ndarray  # the column multiplied by M
    leaf: np.ndarray  # index into the encoding's list of (leaf index, time)
    norm: np.ndarray  # ‖a‖
    b: np.ndarray
    xmax: np.ndarray  # max of a·x over the columns' bounds (+inf if a bound is infinite)
    cols: np.ndarray  # (rows, w) the signal columns of a, padded with column 0
    coef: np.ndarray  # (rows, w) their coefficients, padded with 0

    def rhs(self, margins: np.ndarray) -> np.ndarray:
        """b − r‖a‖ of every row (r = 0 where the margin is +inf)."""
        r = margins[self.leaf]
        return self.b - np.where(np.isinf(r), 0.0, r) * self.norm

    def extent(self, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) of a·x of every row over the box lb <= x <= ub (full-length column arrays)."""
        lo, hi = self.coef * lb[self.cols], self.coef * ub[self.cols]
        with np.errstate(invalid="ignore"):   # 0 · inf in the padding
            low = np.where(self.coef == 0, 0.0, np.minimum(lo, hi)).sum(axis=1)
            high = np.where(self.coef == 0, 0.0, np.maximum(lo, hi)).sum(axis=1)
        return low, high

    def coefficients(self, margins: np.ndarray, xmax: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(M, row upper bound) of every row, given the margin of every (leaf, time) and the max
        of a·x over the columns' bounds (default: the bounds at :func:`encode`).

        A margin of +inf frees the row (its leaf's z is fixed to 0; M is then irrelevant, 1)."""
        xmax = self.xmax if xmax is None else xmax
        pruned = np.isinf(margins[self.leaf])
        rhs = self.rhs(margins)
        big_m = np.where(np.isfinite(xmax), np.maximum(xmax - rhs, 1.0), BIG_M_FALLBACK)
        big_m = np.where(pruned, 1.0, big_m)
        return big_m, np.where(pruned, math.inf, rhs + big_m)


@dataclass(eq=False)
class FormulaEncoding:
    """What :func:`encode` added for one formula, and the handle to change its margins in place.

    ``formula`` is the NNF that was encoded and ``leaves`` its leaves (the margin's leaf index
    points here); ``roots`` maps each start to its root column; ``binaries``, ``columns`` and
    ``rows`` are everything added; ``leaf_columns`` maps (leaf index, absolute time) to its z.
    """

    formula: Formula
    leaves: tuple[Formula, ...]
    starts: tuple[int, ...]
    roots: dict[int, int]
    binaries: np.ndarray
    columns: np.ndarray
    rows: np.ndarray
    leaf_columns: dict[tuple[int, int], int]
    _leaf_upper: np.ndarray = field(repr=False)  # 1, or 0 for a leaf that can never hold
    _faces: _FaceRows = field(repr=False)
    _margins: np.ndarray = field(repr=False)  # per entry of leaf_columns, in its order
    root_rows: dict[int, int] = field(default_factory=dict)  # start -> its row "root z >= 1"
    encoding: str = "standard"
    disjunctions: tuple[tuple[int, tuple[int, ...]], ...] = ()   # (z, its live operands) of every disjunction
    conjunctions: tuple[tuple[int, tuple[int, ...]], ...] = ()   # (z, its live operands) of every conjunction
    # (min, max) of a·x per predicate row over the box of the last set_bounds (None: not called)
    _extent: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    # what the model holds: M and upper bound per predicate row, bounds per indicator column
    _sent: tuple = field(default=(), repr=False)
    # the indicator columns (leaf z and face indicators), where the leaves and the faces' z are among them
    _indicators: tuple = field(default=(), repr=False)

    def __post_init__(self) -> None:
        leaf_cols = np.fromiter(self.leaf_columns.values(), dtype=np.int64, count=len(self.leaf_columns))
        cols = np.unique(np.concatenate([leaf_cols, self._faces.z.astype(np.int64)]))
        self._indicators = (cols.astype(np.int32), np.searchsorted(cols, leaf_cols),
                            np.searchsorted(cols, self._faces.z))
        big_m, upper = self._faces.coefficients(self._margins)
        _, lo, hi = self._indicator_bounds(tight=False)
        self._sent = (big_m, upper, lo, hi)

    @property
    def num_binaries(self) -> int:
        return int(self.binaries.size)

    @property
    def margins(self) -> dict[tuple[int, int], float]:
        """The current margin of every (leaf index, absolute time) in the model."""
        return dict(zip(self.leaf_columns, self._margins.tolist()))

    @property
    def face_rows(self) -> np.ndarray:
        """The predicate rows, one per (leaf, time, face)."""
        return self._faces.rows.copy()

    @property
    def big_m(self) -> np.ndarray:
        """The current M of every predicate row, in the order of :attr:`face_rows`."""
        return self._sent[0].copy()

    def set_starts(self, highs: highspy.Highs, enforced: Iterable[int]) -> None:
        """Enforce the formula at the starts in ``enforced`` only (of those given to :func:`encode`);
        the others' root rows are relaxed in place. The controller uses it to switch on the
        starts in the past as their absolute time becomes >= 0."""
        on = set(enforced)
        unknown = on - set(self.starts)
        if unknown:
            raise ValueError(f"starts {sorted(unknown)} were not encoded (encoded: {self.starts})")
        rows = np.array(list(self.root_rows.values()), dtype=np.int32)
        if rows.size:
            lower = np.array([1.0 if j in on else -math.inf for j in self.root_rows], dtype=float)
            if highs.changeRowsBounds(rows.size, rows, lower, np.full(rows.size, math.inf)) != highspy.HighsStatus.kOk:
                raise RuntimeError("HiGHS rejected the new root row bounds")

    def set_margin(self, highs: highspy.Highs, margin: Margin) -> None:
        """Change every margin of the model already in ``highs`` in place: predicate row
        bounds, their big-M coefficients, and the bounds of pruned leaves. Only what differs
        from the margins in the model is sent to HiGHS."""
        fn = _margin_function(margin)
        margins = np.array([fn(leaf, k) for leaf, k in self.leaf_columns], dtype=float)
        if not np.array_equal(margins, self._margins):
            self._margins = margins
            self._send(highs)

    def set_bounds(self, highs: highspy.Highs, lb: np.ndarray, ub: np.ndarray) -> None:
        """Take big-M and the indicators' bounds from the box ``lb <= x <= ub`` (every column of
        the model, as it now bounds them in ``highs``): M = max_box(a·x) − (b − r‖a‖) per row,
        an indicator whose face cannot hold anywhere in the box fixed to 0, and one whose faces
        all hold throughout it fixed to 1 (every row is monotone in the indicators, so this
        removes no plan). Exact for that box: the optimum is the model's. Call it whenever the
        columns' bounds change (the controller: every step, from the reachable set); later
        :meth:`set_margin` calls keep using it."""
        self._extent = self._faces.extent(np.asarray(lb, dtype=float), np.asarray(ub, dtype=float))
        self._send(highs)

    def loose_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(columns, lower, upper) of the indicators without :meth:`set_bounds`' fixings: what a
        copy of the model that relaxes the predicates (:mod:`dpmtl_core.feasibility`) restores."""
        cols, lo, hi = self._indicator_bounds(tight=False)
        return cols.copy(), lo, hi

    def _indicator_bounds(self, tight: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cols, leaf_at, face_at = self._indicators
        lo, hi = np.zeros(cols.size), np.ones(cols.size)
        hi[leaf_at] = np.where(np.isinf(self._margins), 0.0, self._leaf_upper)
        if tight and self._extent is not None:
            f = self._faces
            rhs = f.rhs(self._margins)
            pruned = np.isinf(self._margins[f.leaf])
            xmin, xmax = self._extent
            never = pruned | (xmin > rhs + _HOLD_TOL)
            always = ~pruned & (xmax <= rhs)
            np.minimum.at(hi, face_at, np.where(never, 0.0, 1.0))
            always_z = np.ones(cols.size)
            np.minimum.at(always_z, face_at, always.astype(float))
            # only a leaf's z (the rows over it are monotone in it; the face indicators of a
            # logarithmic notin are not: at most one of them may be nonzero)
            has_face = np.zeros(cols.size, bool)
            has_face[face_at] = True
            is_leaf = np.zeros(cols.size, bool)
            is_leaf[leaf_at] = True
            lo = np.where(has_face & is_leaf & (always_z > 0), 1.0, 0.0)
        return cols, np.minimum(lo, hi), hi

    def _send(self, highs: highspy.Highs) -> None:
        """Send the M, row bounds and indicator bounds that differ from those in ``highs``."""
        f, ok = self._faces, highspy.HighsStatus.kOk
        xmax = None if self._extent is None else self._extent[1]
        big_m, upper = f.coefficients(self._margins, xmax)
        sent_m, sent_upper, sent_lo, sent_hi = self._sent
        sel = np.flatnonzero(upper != sent_upper)
        if sel.size and highs.changeRowsBounds(sel.size, f.rows[sel], np.full(sel.size, -math.inf), upper[sel]) != ok:
            raise RuntimeError("HiGHS rejected the new row bounds")
        sel = np.flatnonzero(big_m != sent_m)
        for row, col, value in zip(f.rows[sel].tolist(), f.z[sel].tolist(), big_m[sel].tolist()):
            if highs.changeCoeff(row, col, value) != ok:
                raise RuntimeError(f"HiGHS rejected the coefficient at ({row}, {col})")
        cols, lo, hi = self._indicator_bounds()
        sel = np.flatnonzero((lo != sent_lo) | (hi != sent_hi))
        if sel.size and highs.changeColsBounds(sel.size, cols[sel], lo[sel], hi[sel]) != ok:
            raise RuntimeError("HiGHS rejected the new column bounds")
        self._sent = (big_m, upper, lo, hi)

    def predicate_rows(self) -> tuple[list[tuple[int, int]], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What a relaxed copy of the model needs (:func:`dpmtl_core.feasibility.relax`): the
        (leaf index, time) entries in :attr:`leaf_columns` order; per entry whether it can be
        relaxed (a finite margin, and a leaf that can hold at all); and per predicate row its row
        index, its entry's index and ‖a‖ (a slack s of the entry enters the row as −‖a‖ s, so
        s is in state units: the row then asks robustness ≥ margin − s)."""
        f = self._faces
        usable = np.isfinite(self._margins) & (self._leaf_upper > 0)
        return list(self.leaf_columns), usable, f.rows.copy(), f.leaf.copy(), f.norm.copy()

    def indicator_values(self, x: np.ndarray, tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
        """(columns, values): every predicate indicator set to the truth, on the signal in ``x``,
        of the faces it switches (a·x <= b − r‖a‖ within ``tol``, at the current margins).

        This is the assignment of the completeness argument (module docstring): if the signal
        meets the formula with its margins, these indicators and the truth values of the other
        nodes satisfy every row. The controller fixes them to turn an LP point into a MILP one."""
        f = self._faces
        r = self._margins[f.leaf]
        holds = np.isfinite(r) & (np.sum(f.coef * x[f.cols], axis=1) <= f.b - np.where(np.isfinite(r), r, 0.0) * f.norm + tol)
        cols, first = np.unique(f.z, return_inverse=True)
        values = np.ones(cols.size)
        np.minimum.at(values, first, holds.astype(float))   # an indicator holds iff all its faces do
        return cols.astype(np.int32), values


class _Encoder:
    """One pass of :func:`encode`: memoised (node position, absolute time) → column."""

    def __init__(
        self, milp: MILP, nnf: Formula, signal: np.ndarray, margin: Callable[[int, int], float],
        mode: str = "standard", until: str = "chain",
    ) -> None:
        self.milp, self.signal, self.margin = milp, signal, margin
        self.log = mode == "log"
        self.chain = until == "chain"
        self.col_lb, self.col_ub = milp.lb.copy(), milp.ub.copy()  # for big-M, taken now
        # Positions in pre-order; a position, not node equality, identifies a subformula.
        self.nodes: list[Formula] = []
        self.kids: list[list[int]] = []
        self.leaf_index: dict[int, int] = {}
        self._number(nnf)
        self.memo: dict[tuple[int, int], int] = {}
        self.new_lb: list[float] = []
        self.new_ub: list[float] = []
        self.binary: dict[int, None] = {}  # ordered set
        self.rows_r: list[int] = []
        self.rows_c: list[int] = []
        self.rows_v: list[float] = []
        self.row_lower: list[float] = []
        self.row_upper: list[float] = []
        self.consts: dict[bool, int] = {}
        self.disjunctions: list[tuple[int, tuple[int, ...]]] = []   # (z, live operands)
        self.conjunctions: list[tuple[int, tuple[int, ...]]] = []
        self.leaf_columns: dict[tuple[int, int], int] = {}
        self.leaf_upper: list[float] = []
        self.leaf_margin: list[float] = []
        # One entry per predicate row: (row, z column, leaf key, ‖a‖, b, max a·x over the bounds).
        self.faces: list[tuple[int, int, int, float, float, float]] = []
        self.face_terms: list[tuple[np.ndarray, np.ndarray]] = []   # (columns, coefficients) of a

    def _number(self, node: Formula) -> int:
        pos = len(self.nodes)
        self.nodes.append(node)
        self.kids.append([])
        if isinstance(node, (Predicate, InRegion)):
            self.leaf_index[pos] = len(self.leaf_index)
        for child in node.children:
            self.kids[pos].append(self._number(child))
        return pos

    # -- columns and rows --
    def var(self, lb: float = 0.0, ub: float = 1.0) -> int:
        self.new_lb.append(lb)
        self.new_ub.append(ub)
        return self.milp.num_cols + len(self.new_lb) - 1

    def row(self, entries: list[tuple[int, float]], lower: float, upper: float) -> int:
        r = len(self.row_lower)
        for col, value in entries:
            self.rows_r.append(r)
            self.rows_c.append(col)
            self.rows_v.append(value)
        self.row_lower.append(lower)
        self.row_upper.append(upper)
        return r

    def const(self, value: bool) -> int:
        if value not in self.consts:
            self.consts[value] = self.var(float(value), float(value))
        return self.consts[value]

    def conj(self, cols: list[int]) -> int:
        """z ≤ every operand (no binary)."""
        if self.consts.get(False) in cols:
            return self.const(False)
        live = list(dict.fromkeys(c for c in cols if c != self.consts.get(True)))
        if not live:
            return self.const(True)
        if len(live) == 1:
            return live[0]
        z = self.var()
        self.conjunctions.append((z, tuple(live)))
        for c in live:
            self.row([(z, 1.0), (c, -1.0)], -math.inf, 0.0)
        return z

    def disj(self, cols: list[int]) -> int:
        """z ≤ Σ operands, with binary operands (module docstring)."""
        if self.consts.get(True) in cols:
            return self.const(True)
        live = list(dict.fromkeys(c for c in cols if c != self.consts.get(False)))
        if not live:
            return self.const(False)
        if len(live) == 1:
            return live[0]
        z = self.var()
        self.disjunctions.append((z, tuple(live)))
        if self.log:   # private copies w_i <= c_i carry the choice: the operands may be shared
            copies = [self.var() for _ in live]
            for w, c in zip(copies, live):
                self.row([(w, 1.0), (c, -1.0)], -math.inf, 0.0)
            self.choose_one(copies)
            live = copies
        else:
            for c in live:
                self.binary[c] = None
        self.row([(z, 1.0)] + [(c, -1.0) for c in live], -math.inf, 0.0)
        return z

    def choose_one(self, cols: list[int]) -> None:
        """At most one of the continuous ``cols`` is nonzero, by ⌈log2 k⌉ binaries y_l (the
        logarithmic disjunction): Σ_{i: bit l of i is 1} c_i <= y_l and Σ_{bit l is 0} c_i <= 1 − y_l."""
        for bit in range(max(1, math.ceil(math.log2(len(cols))))):
            y = self.var()
            self.binary[y] = None
            ones = [c for i, c in enumerate(cols) if (i >> bit) & 1]
            zeros = [c for i, c in enumerate(cols) if not (i >> bit) & 1]
            self.row([(c, 1.0) for c in ones] + [(y, -1.0)], -math.inf, 0.0)
            self.row([(c, 1.0) for c in zeros] + [(y, 1.0)], -math.inf, 1.0)

    # -- the recursion --
    def z(self, pos: int, k: int) -> int:
        key = (pos, k)
        if key not in self.memo:
            self.memo[key] = self._encode(pos, k)
        return self.memo[key]

    def _encode(self, pos: int, k: int) -> int:
        node, kids = self.nodes[pos], self.kids[pos]
        if isinstance(node, TrueF):
            return self.const(True)
        if isinstance(node, FalseF):
            return self.const(False)
        if pos in self.leaf_index:
            return self.leaf(pos, k)
        if isinstance(node, And):
            return self.conj([self.z(c, k) for c in kids])
        if isinstance(node, Or):
            return self.disj([self.z(c, k) for c in kids])
        window = range(k + node.a, k + node.b)
        if isinstance(node, Eventually):
            return self.disj([self.z(kids[0], t) for t in window])
        if isinstance(node, Always):
            return self.conj([self.z(kids[0], t) for t in window])
        left, right = kids
        def lefts(t: int) -> list[int]:  # left at every s in [k+a, t)
            return [self.z(left, s) for s in range(k + node.a, t)]

        if isinstance(node, Until):  # some t': right at t' and left on [k+a, t')
            # "left on [k+a, t')" as a chain g(t'+1) <= g(t'), g(t'+1) <= left(t'): O(b) rows
            # where one conjunction per option is O(b²), with the same projection (the same
            # relaxation and the same plans: g(t') may be the least left on [k+a, t')).
            if not self.chain:
                return self.disj([self.conj([self.z(right, t)] + lefts(t)) for t in window])
            options, held = [], None
            for t in window:
                options.append(self.conj([self.z(right, t)] + ([] if held is None else [held])))
                if t + 1 < window.stop:
                    held = self.conj([self.z(left, t)] + ([] if held is None else [held]))
            return self.disj(options)
        if isinstance(node, Release):  # every t': right at t' or left somewhere on [k+a, t')
            return self.conj([self.disj([self.z(right, t)] + lefts(t)) for t in window])
        raise TypeError(f"{type(node).__name__} cannot appear in negation normal form")

    def leaf(self, pos: int, k: int) -> int:
        node, leaf = self.nodes[pos], self.leaf_index[pos]
        if isinstance(node, Predicate):
            faces = [(np.array(node.a), node.b)]
        elif node.negated:
            faces = [(-a, -b) for a, b in node.region.halfplanes()]
        else:
            faces = node.region.halfplanes()
        r = self.margin(leaf, k)
        upper = 0.0 if (isinstance(node, InRegion) and node.negated and not faces) else 1.0
        z = self.var(0.0, 0.0 if math.isinf(r) else upper)
        key = len(self.leaf_upper)
        self.leaf_columns[(leaf, k)] = z
        self.leaf_upper.append(upper)
        self.leaf_margin.append(r)
        # notin(Box) with several faces: z ≤ Σ face indicators (a disjunction of faces).
        choose = isinstance(node, InRegion) and node.negated and len(faces) > 1
        indicators = [self.var() for _ in faces] if choose else [z] * len(faces)
        if choose:
            if self.log:
                self.choose_one(indicators)
            else:
                self.binary.update(dict.fromkeys(indicators))
            self.row([(z, 1.0)] + [(y, -1.0) for y in indicators], -math.inf, 0.0)
        for (a, b), y in zip(faces, indicators):
            nz = np.flatnonzero(a)
            cols = self.signal[k, nz]
            coef = a[nz]
            xmax = float(np.sum(np.maximum(coef * self.col_lb[cols], coef * self.col_ub[cols])))
            r_row = self.row([(int(c), float(v)) for c, v in zip(cols, coef)], -math.inf, math.inf)
            self.faces.append((r_row, y, key, float(np.linalg.norm(a)), float(b), xmax))
            self.face_terms.append((cols, coef))
        return z

    def finish(self, nnf: Formula, starts: tuple[int, ...], roots: dict[int, int]) -> FormulaEncoding:
        """Add the collected columns and rows to the model."""
        columns = self.milp.add_vars(len(self.new_lb), np.array(self.new_lb), np.array(self.new_ub))
        binaries = np.array(list(self.binary), dtype=np.int64)
        self.milp.set_integer(binaries)
        face = np.array(self.faces, dtype=float).reshape(-1, 6)
        width = max((c.size for c, _ in self.face_terms), default=0)
        face_cols = np.zeros((len(self.face_terms), width), dtype=np.int64)
        face_coef = np.zeros((len(self.face_terms), width))
        for k, (c, v) in enumerate(self.face_terms):
            face_cols[k, : c.size], face_coef[k, : c.size] = c, v
        local_rows = face[:, 0].astype(np.int64)
        faces = _FaceRows(
            rows=(self.milp.num_rows + local_rows).astype(np.int32),
            z=face[:, 1].astype(np.int32),
            leaf=face[:, 2].astype(np.int64),
            norm=face[:, 3],
            b=face[:, 4],
            xmax=face[:, 5],
            cols=face_cols,
            coef=face_coef,
        )
        margins = np.array(self.leaf_margin, dtype=float)
        big_m, upper = faces.coefficients(margins)
        row_upper = np.array(self.row_upper, dtype=float)
        row_upper[local_rows] = upper
        entries = (
            np.concatenate([np.array(self.rows_r, dtype=np.int64), local_rows]),
            np.concatenate([np.array(self.rows_c, dtype=np.int64), faces.z]),
            np.concatenate([np.array(self.rows_v, dtype=float), big_m]),
        )
        rows = self.milp.add_rows(np.array(self.row_lower, dtype=float), row_upper, entries)
        return FormulaEncoding(
            formula=nnf,
            leaves=nnf.leaves(),
            starts=starts,
            roots=roots,
            binaries=binaries,
            columns=columns,
            rows=rows,
            leaf_columns=self.leaf_columns,
            _leaf_upper=np.array(self.leaf_upper, dtype=float),
            _faces=faces,
            _margins=margins,
            encoding="log" if self.log else "standard",
            disjunctions=tuple(self.disjunctions),
            conjunctions=tuple(self.conjunctions),
        )


def encode(
    milp: MILP, formula: Formula, signal: np.ndarray, starts: Iterable[int], margin: Margin,
    encoding: str = "standard", until: str = "chain",
) -> FormulaEncoding:
    """Add to ``milp`` the constraints ``robustness(formula, signal, j) >= margin`` for every
    start ``j`` (lower-bound encoding; module docstring), its disjunctions by ``encoding``, one
    of :data:`ENCODINGS`; ``until``: ``"chain"`` (the default) or ``"pairs"`` (one row per
    option and earlier sample, O(b²) per until; kept for comparison, the same model projected).

    ``signal`` is an integer array (T, d) of column indices: the state at time k, coordinate i,
    is column ``signal[k, i]``. ``margin`` is a float or ``margin(leaf_index, abs_time)``.
    """
    if not isinstance(formula, Formula):
        raise ValueError(f"formula must be a Formula, got {type(formula).__name__}")
    sig = np.asarray(signal)
    if sig.ndim != 2 or sig.shape[0] == 0 or sig.shape[1] == 0 or sig.dtype.kind not in "iu":
        raise ValueError(
            f"signal must be an integer array of column indices of shape (T, d), "
            f"got {sig.dtype} {sig.shape}"
        )
    if sig.min() < 0 or sig.max() >= milp.num_cols:
        raise ValueError(f"signal holds column indices outside [0, {milp.num_cols})")
    starts = tuple(dict.fromkeys(int(j) for j in starts))
    if not starts:
        raise ValueError("starts is empty")
    T = sig.shape[0]
    for j in starts:
        if j < 0 or j + formula.horizon > T:
            raise ValueError(
                f"start {j} needs samples 0..{j + formula.horizon - 1} (horizon {formula.horizon}) "
                f"but the signal has {T}"
            )
    for leaf in formula.leaves():
        leaf.check_dim(sig.shape[1])
    nnf = formula.nnf()
    if encoding not in ENCODINGS:
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    if until not in ("chain", "pairs"):
        raise ValueError(f"until must be 'chain' or 'pairs', got {until!r}")
    enc = _Encoder(milp, nnf, sig.astype(np.int64), _margin_function(margin), encoding, until)
    roots = {j: enc.z(0, j) for j in starts}
    root_rows = {}
    for j, col in roots.items():
        if col != enc.consts.get(True):
            root_rows[j] = enc.row([(col, 1.0)], 1.0, math.inf)
    result = enc.finish(nnf, starts, roots)
    result.root_rows = {j: int(result.rows[r]) for j, r in root_rows.items()}
    return result


#: At most this many alternative visit sets per node (:func:`cost_bounds`); beyond, their
#: intersection stands for them (a subset of every alternative: a lower bound still).
_MAX_ALTERNATIVES = 32
#: Visit sets up to this size are ordered exhaustively; of larger ones, their dearest leaves.
_MAX_ORDERED = 6


def cost_bounds(
    milp: MILP, enc: FormulaEncoding, cost_cols: np.ndarray, leaf_cost: Callable[[int, int, float], float],
    walk_cost: Callable[[tuple[int, ...]], float | None] | None = None,
) -> int:
    """Rows that bound a nonnegative cost Σ ``cost_cols`` below by what meeting each disjunction
    of ``enc`` costs; returns how many disjunctions got one.

    ``leaf_cost(leaf, k, r)`` is a lower bound on the cost of every plan in which leaf ``leaf``
    holds at time ``k`` with margin ``r`` (0 if none is known). Through the formula it gives a
    lower bound c(n) per encoded node: a conjunction costs the most of its operands, a
    disjunction the least. With ``walk_cost``, c(n) also counts the walk a node asks for:
    ``walk_cost(leaves)`` is a lower bound on the cost of a plan in which the leaves hold one
    after the other in that order (``None`` for a leaf that is not a place to visit, such as a
    ``notin``; a leaf that costs 0 alone adds no visit), valid for margins >= 0; a node's
    alternatives are sets of leaves (a conjunction
    joins its operands' sets, a disjunction lists them) and it costs at least the cheapest
    alternative's cheapest order. Each disjunction z ≤ Σ z_i gets private copies w_i ≤ z_i,
    Σ w_i ≥ z and ``C ≥ Σ c(z_i) w_i``, each root ``C ≥ c(root) z``, where one column
    C <= Σ ``cost_cols`` carries the cost. A plan puts w on one operand that holds, so the rows
    cut off no plan and keep the optimum (for the margins at this call); in the relaxation,
    where the big-M rows let every z_i be a fraction and the cost relax to 0, they bound the
    cost by the cheapest operand's c, and branching raises that bound.
    """
    cost_cols = milp._check_cols(cost_cols)
    if not callable(leaf_cost):
        raise ValueError("leaf_cost must be a function (leaf, k, margin) -> cost")
    if walk_cost is not None and not callable(walk_cost):
        raise ValueError("walk_cost must be a function (leaves in order) -> cost or None")

    def checked(c, what: str) -> float:
        c = float(c)
        if not (c >= 0.0 and math.isfinite(c)):
            raise ValueError(f"{what} = {c}: must be finite and >= 0")
        return c

    lower: dict[int, float] = {}
    alts: dict[int, frozenset[frozenset[int]]] = {}
    visits = {}
    for (leaf, k), col in enc.leaf_columns.items():
        r = enc.margins[(leaf, k)]
        lower[col] = 0.0 if math.isinf(r) else checked(leaf_cost(leaf, k, r), f"leaf_cost({leaf}, {k}, {r})")
        if walk_cost is not None:
            if leaf not in visits:   # a place the start is in adds no visit (a subset's walk is a bound too)
                alone = walk_cost((leaf,))
                visits[leaf] = alone is not None and checked(alone, f"walk_cost(({leaf},))") > 0.0
            alts[col] = frozenset([frozenset([leaf] if visits[leaf] else [])])
    walks: dict[frozenset[int], float] = {}

    def walk(leaves: frozenset[int]) -> float:
        if leaves not in walks:
            if not leaves:
                walks[leaves] = 0.0
            else:   # the dearest _MAX_ORDERED leaves alone, in their cheapest order
                kept = sorted(leaves, key=lambda leaf: -walk_cost((leaf,)))[:_MAX_ORDERED]
                walks[leaves] = min(checked(walk_cost(order), f"walk_cost({order})")
                                    for order in itertools.permutations(sorted(kept)))
        return walks[leaves]

    nodes = sorted([(z, ops, True) for z, ops in enc.conjunctions] + [(z, ops, False) for z, ops in enc.disjunctions])
    for z, ops, conj in nodes:   # operands are created before their node
        c = [lower.get(o, 0.0) for o in ops]
        lower[z] = max(c) if conj else min(c)
        if walk_cost is None:
            continue
        empty = frozenset([frozenset()])
        if conj:   # every union of one alternative per operand
            joined = empty
            for o in ops:
                joined = frozenset(x | y for x in joined for y in alts.get(o, empty))
                if len(joined) > _MAX_ALTERNATIVES:
                    joined = frozenset([frozenset.intersection(*joined)])
        else:
            joined = frozenset().union(*(alts.get(o, empty) for o in ops))
            if len(joined) > _MAX_ALTERNATIVES:
                joined = frozenset([frozenset.intersection(*joined)])
        alts[z] = joined
        lower[z] = max(lower[z], min(walk(x) for x in joined))
    total = int(milp.add_vars(1, 0.0, math.inf)[0])          # C <= Σ cost_cols
    rows, cols, vals = [0] * (cost_cols.size + 1), cost_cols.tolist() + [total], [1.0] * cost_cols.size + [-1.0]
    r, count, low, high = 1, 0, [0.0], [math.inf]
    for z in dict.fromkeys(enc.roots.values()):             # C − c(root) z >= 0
        if lower.get(z, 0.0) > 0.0:
            rows += [r, r]; cols += [total, int(z)]; vals += [1.0, -lower[z]]; r += 1
            low.append(0.0); high.append(math.inf)
    for z, ops in enc.disjunctions:
        c = [lower.get(o, 0.0) for o in ops]
        if max(c) <= 0.0:
            continue
        count += 1
        w = milp.add_vars(len(ops), 0.0, 1.0)
        for wk, o in zip(w, ops):                            # w_k − z_k <= 0
            rows += [r, r]; cols += [int(wk), int(o)]; vals += [1.0, -1.0]; r += 1
            low.append(-math.inf); high.append(0.0)
        rows += [r] * (1 + len(w)); cols += [int(z)] + w.tolist(); vals += [1.0] + [-1.0] * len(w); r += 1
        low.append(-math.inf); high.append(0.0)              # z − Σ w <= 0
        rows += [r] * (1 + len(w)); cols += [total] + w.tolist(); vals += [1.0] + [-ck for ck in c]; r += 1
        low.append(0.0); high.append(math.inf)               # C − Σ c_k w_k >= 0
    milp.add_rows(np.array(low), np.array(high), (np.array(rows), np.array(cols), np.array(vals)))
    return count


# --------------------------------------------------------------------------------------------
# Costs
# --------------------------------------------------------------------------------------------


def quadratic_cost(milp: MILP, cols: np.ndarray, u_max: float, grid: int = 33) -> np.ndarray:
    """Tangent-cut outer approximation of Σ u² over ``cols``: one column w per u with
    ``w >= 2 g_j u − g_j²`` at g_j = −u_max + j·h, h = 2·u_max/(grid−1), and cost Σ w.

    At the optimum ``0 <= u² − w <= h²/4`` for ``|u| <= u_max`` (docs/theory.md §7). Returns the w columns.
    """
    cols = milp._check_cols(cols)
    if not (math.isfinite(u_max) and u_max > 0):
        raise ValueError(f"u_max must be positive and finite, got {u_max}")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 2:
        raise ValueError(f"grid must be an integer >= 2, got {grid!r}")
    g = np.linspace(-u_max, u_max, grid)
    w = milp.add_vars(cols.size, 0.0, math.inf, cost=1.0)  # u² >= 0, so w >= 0 is valid
    n = cols.size
    r = np.arange(n * grid)
    rows = np.concatenate([r, r])
    entries = np.concatenate([np.repeat(cols, grid), np.repeat(w, grid)])
    values = np.concatenate([np.tile(2.0 * g, n), np.full(n * grid, -1.0)])
    milp.add_rows(-math.inf, np.tile(g**2, n), (rows, entries, values))  # 2 g u − w <= g²
    return w


class TangentCuts:
    """Σ u² by tangent cuts of the same grid as :func:`quadratic_cost`, added only where needed.

    A plan uses few distinct input values, so most of the grid's m cuts per scalar never bind.
    This starts each scalar with ``initial`` evenly spaced cuts of the grid (ends included) and,
    after each solve, :meth:`separate` adds to the model in place the cut at the grid point
    nearest to every scalar whose u² − w exceeds h²/4. When it adds nothing, every scalar is
    within h²/4 of u² — the guarantee of the full grid (docs/theory.md §7) — with a fraction of its rows.
    Cuts stay in the model for later steps, where plans are alike.
    """

    def __init__(self, milp: MILP, cols, u_max: float, grid: int = 33, initial: int = 9) -> None:
        self.cols = milp._check_cols(cols)
        if not (math.isfinite(u_max) and u_max > 0):
            raise ValueError(f"u_max must be positive and finite, got {u_max}")
        if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 2:
            raise ValueError(f"grid must be an integer >= 2, got {grid!r}")
        self.g = np.linspace(-u_max, u_max, grid)
        self.h = 2 * u_max / (grid - 1)
        self.u_max = u_max
        n = self.cols.size
        self.w = milp.add_vars(n, 0.0, math.inf, cost=1.0)   # u² >= 0, so w >= 0 is valid
        self.present = np.zeros((n, grid), dtype=bool)
        self.present[:, np.unique(np.linspace(0, grid - 1, min(grid, initial)).round().astype(int))] = True
        scalar, point = np.nonzero(self.present)
        milp.add_rows(-math.inf, self.g[point] ** 2, self._entries(np.arange(scalar.size), scalar, point))

    def _entries(self, rows: np.ndarray, scalar: np.ndarray, point: np.ndarray):
        """COO triplets of the cuts 2 g u − w <= g² for (scalar, grid point) pairs."""
        return (np.concatenate([rows, rows]), np.concatenate([self.cols[scalar], self.w[scalar]]),
                np.concatenate([2.0 * self.g[point], -np.ones(scalar.size)]))

    def wanted(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(scalars, grid points) of the cuts :meth:`separate` adds for the solution ``x``: at
        the grid point nearest to every scalar whose u² − w exceeds h²/4 (there the most violated
        cut) that has no cut yet."""
        u, w = np.clip(x[self.cols], -self.u_max, self.u_max), x[self.w]
        point = np.clip(np.rint((u + self.u_max) / self.h).astype(int), 0, self.g.size - 1)
        scalar = np.flatnonzero((u * u - w > self.h ** 2 / 4 + 1e-9) & ~self.present[np.arange(u.size), point])
        return scalar, point[scalar]

    def separate(self, highs: highspy.Highs, x: np.ndarray) -> int:
        """Add the violated cuts for the solution ``x`` (:meth:`wanted`) to ``highs``; return how
        many were added."""
        scalar, point = self.wanted(x)
        if scalar.size == 0:
            return 0
        self.present[scalar, point] = True
        k = scalar.size
        starts = np.arange(0, 2 * k, 2, dtype=np.int32)
        index = np.column_stack([self.cols[scalar], self.w[scalar]]).ravel().astype(np.int32)
        value = np.column_stack([2.0 * self.g[point], -np.ones(k)]).ravel()
        status = highs.addRows(k, np.full(k, -math.inf), self.g[point] ** 2, 2 * k, starts, index, value)
        if status != highspy.HighsStatus.kOk:
            raise RuntimeError("HiGHS rejected the new tangent cuts")
        return k


def l1_cost(milp: MILP, cols: np.ndarray) -> np.ndarray:
    """Σ |u| over ``cols``: one column t per u with ``t >= u``, ``t >= −u`` and cost Σ t.
    Returns the t columns."""
    cols = milp._check_cols(cols)
    n = cols.size
    t = milp.add_vars(n, 0.0, math.inf, cost=1.0)
    r = np.arange(2 * n)
    entries = np.concatenate([np.tile(cols, 2), np.tile(t, 2)])
    values = np.concatenate([np.ones(n), -np.ones(n), -np.ones(2 * n)])
    milp.add_rows(-math.inf, np.zeros(2 * n), (np.concatenate([r, r]), entries, values))
    return t


# --------------------------------------------------------------------------------------------
# Feasibility check on a fixed signal
# --------------------------------------------------------------------------------------------

#: Tolerances for :func:`check_feasible`: tighter than HiGHS' defaults so that a row violated
#: by 1e-6 is reported infeasible (a relaxed integrality of 1e-6 times M would hide it).
_EXACT = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9}


def check_feasible(formula: Formula, signal: np.ndarray, margin: Margin, t: int | Iterable[int] = 0,
                   encoding: str = "standard") -> bool:
    """Whether the encoding of ``formula`` at start ``t`` (or at every start of a sequence, all
    in one model) is feasible on the fixed float signal (T, d): the signal is imposed as column
    bounds and HiGHS decides, to its feasibility tolerance. ``encoding``: one of :data:`ENCODINGS`.

    Subnormal values (below 2.2e-308 in magnitude) are imposed as 0: HiGHS 1.16's presolve
    finds a feasible model with a column fixed at 5e-324 infeasible (it is optimal with presolve
    off, and at 1e-300), and 0 is within any tolerance of them."""
    sig = np.asarray(signal, dtype=float)
    if sig.ndim != 2 or not np.isfinite(sig).all():
        raise ValueError(f"signal must be a finite array of shape (T, d), got shape {sig.shape}")
    sig = np.where(np.abs(sig) < np.finfo(float).tiny, 0.0, sig)
    milp = MILP()
    cols = milp.add_vars(sig.size, sig.ravel(), sig.ravel()).reshape(sig.shape)
    encode(milp, formula, cols, [t] if isinstance(t, int) else list(t), margin, encoding)
    result = milp.solve(options=_EXACT)
    if result.status in ("optimal", "infeasible"):
        return result.status == "optimal"
    raise RuntimeError(f"HiGHS returned {result.status!r} on a fixed-signal feasibility check")
