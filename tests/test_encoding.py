"""Tests of dpmtl_core.encoding: model builder, lower-bound MTL encoding, costs."""

from __future__ import annotations

import math

import highspy
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dpmtl_core.encoding import (
    BIG_M_FALLBACK,
    ENCODINGS,
    MILP,
    check_feasible,
    column_bounds,
    cost_bounds,
    encode,
    l1_cost,
    quadratic_cost,
    solve,
)
from dpmtl_core.mtl import Box, InRegion, parse
from tests.strategies import CASE_STUDY, Q3, REGIONS, formula_and_signal

pytestmark = pytest.mark.core

A_DYN = B_DYN = 0.1
#: Tolerances under which a row violated by 1e-6 counts as violated (as in check_feasible).
TIGHT = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9}


def case_study_model(margin=0.1, steps: int = 30, starts=range(15)):
    """The benchmark's model: agent 1's task at every start, from s[0] = (-100, -100)."""
    milp = MILP()
    s = milp.add_vars(steps * 2, -100.0, 100.0).reshape(steps, 2)
    u = milp.add_vars((steps - 1) * 2, -2.0, 2.0).reshape(steps - 1, 2)
    milp.set_bounds(s[0], -100.0, -100.0)
    n = (steps - 1) * 2
    cols = np.column_stack([s[1:].ravel(), s[:-1].ravel(), u.ravel()]).ravel()
    milp.add_rows(0.0, 0.0, (np.repeat(np.arange(n), 3), cols, np.tile([1.0, -A_DYN, -B_DYN], n)))
    enc = encode(milp, parse(CASE_STUDY, REGIONS, dim=2), s, starts, margin)
    quadratic_cost(milp, u.ravel(), 2.0, 33)
    return milp, enc, s, u


def lp_arrays(highs: highspy.Highs):
    """Bounds and the dense matrix of the model held by ``highs``."""
    lp = highs.getLp()
    m = lp.a_matrix_
    shape = (lp.num_row_, lp.num_col_)
    data = (np.array(m.value_), np.array(m.index_), np.array(m.start_))
    kind = sp.csc_array if m.format_ == highspy.MatrixFormat.kColwise else sp.csr_array
    return {
        "col_lower": np.array(lp.col_lower_),
        "col_upper": np.array(lp.col_upper_),
        "row_lower": np.array(lp.row_lower_),
        "row_upper": np.array(lp.row_upper_),
        "A": kind(data, shape=shape).toarray(),
    }


# --------------------------------------------------------------------------------------------
# Model builder
# --------------------------------------------------------------------------------------------


def test_milp_solves_a_small_mip():
    milp = MILP()
    x = milp.add_vars(2, 0.0, 10.0, integer=True, cost=[-1.0, -1.0])
    milp.add_rows(-math.inf, [3.5, 1.0], sp.csr_array(np.array([[1.0, 1.0], [1.0, -1.0]])))
    result = milp.solve()
    assert result.status == "optimal"
    assert result.primal_status == "feasible"
    assert result.objective == pytest.approx(-3.0)
    assert result.x[x].sum() == pytest.approx(3.0)
    assert result.solve_ms > 0


def test_column_bounds_reads_any_order_and_repeats():
    """HiGHS reads a column set only ascending without repeats (else zeros and an error
    status); column_bounds gives each column's bounds in the order asked."""
    m = MILP()
    m.add_vars(4, [0.0, 10.0, 20.0, 30.0], [1.0, 11.0, 21.0, 31.0])
    h = m.build()
    lower, upper = column_bounds(h, np.array([3, 0, 3, 1]))
    assert lower.tolist() == [30.0, 0.0, 30.0, 10.0] and upper.tolist() == [31.0, 1.0, 31.0, 11.0]
    assert h.getCols(2, np.array([1, 0], dtype=np.int32))[3].tolist() == [0.0, 0.0]   # why it exists


def test_milp_reports_infeasible():
    milp = MILP()
    x = milp.add_vars(1, 0.0, 1.0)
    milp.add_rows(2.0, math.inf, ([0], x, [1.0]))
    result = milp.solve()
    assert result.status == "infeasible"
    assert result.x is None and result.objective is None and not result.has_solution


def test_milp_options_are_deterministic():
    highs = MILP().build(time_limit=5.0)
    value = lambda name: highs.getOptionValue(name)[1]  # noqa: E731  (status, value)
    assert value("threads") == 1
    assert value("random_seed") == 0
    assert value("output_flag") is False
    assert value("time_limit") == 5.0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda m: m.add_vars(2, [0.0, 2.0], 1.0), "lb exceeds ub for column 2"),
        (lambda m: m.add_vars(2, [0.0, 0.0, 0.0], 1.0), "lb must be a scalar or have 2 entries"),
        (lambda m: m.add_vars(-1, 0.0, 1.0), "n must be a non-negative integer"),
        (lambda m: m.add_rows(0.0, 1.0, ([0], [5], [1.0])), r"column indices must be .* in \[0, 1\)"),
        (lambda m: m.add_rows(1.0, 0.0, ([0], [0], [1.0])), "lower exceeds upper for row 0"),
        (lambda m: m.add_rows([0.0], [1.0], ([1], [0], [1.0])), r"row indices must lie in \[0, 1\)"),
        (lambda m: m.add_rows(0.0, 1.0, ([0], [0], [math.inf])), "non-finite"),
        (lambda m: m.add_rows(0.0, 1.0, sp.csr_array(np.ones((1, 3)))), "A has 3 columns but the"),
        (lambda m: m.add_rows(0.0, 1.0, "A"), "scipy.sparse matrix or a"),
        (lambda m: m.build(time_limit=0), "time_limit must be positive"),
        (lambda m: m.build(options={"no_such_option": 1}), "no_such_option"),
    ],
)
def test_milp_rejects_bad_input(call, match):
    milp = MILP()
    milp.add_vars(1, 0.0, 1.0)
    with pytest.raises(ValueError, match=match):
        call(milp)


def test_time_limit_returns_the_incumbent():
    milp, _, _, _ = case_study_model()
    reference = milp.solve()
    assert reference.status == "optimal"
    highs = milp.build(time_limit=1e-4)
    highs.setSolution(_solution(reference.x))  # a MIP start: the incumbent
    result = solve(highs)
    assert result.status == "time_limit"
    assert result.primal_status == "feasible"
    assert result.x is not None and result.objective >= reference.objective - 1e-6


def _solution(x: np.ndarray) -> highspy.HighsSolution:
    sol = highspy.HighsSolution()
    sol.col_value = list(x)
    sol.value_valid = True
    return sol


# --------------------------------------------------------------------------------------------
# The encoding: feasibility equals robustness >= margin
# --------------------------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(formula_and_signal(with_regions=False), st.integers(-30, 30).map(lambda v: v / 10),
       st.sampled_from(ENCODINGS))
def test_feasible_iff_robustness_at_least_margin(case, margin, kind):
    """Sound and complete, with either encoding of the disjunctions."""
    formula, signal, t = case
    rho = formula.robustness(signal, t)
    assume(abs(rho - margin) > 1e-6)
    assert check_feasible(formula, signal, margin, t, kind) == (rho >= margin)


@pytest.mark.parametrize("kind", ENCODINGS)
def test_a_signal_with_subnormal_values_is_decided_like_zero(kind):
    """Found by the property above: on a signal fixed at 5e-324, HiGHS' presolve called the
    logarithmic encoding of this formula infeasible, where its robustness is -5e-324 >= -0.1."""
    formula = parse("(!(x <= 1.25)) R[3,6) ((x <= 1.25) -> (x <= 0))")
    signal = np.array([[5e-324]] * 4 + [[2.0]] + [[5e-324]])
    assert formula.robustness(signal, 0) == -5e-324
    assert check_feasible(formula, signal, -0.1, 0, kind)
    assert not check_feasible(formula, signal, 0.1, 0, kind)


def test_several_starts_are_feasible_iff_each_is():
    """check_feasible at a sequence of starts is one model that holds iff every start does."""
    formula = parse("F[0,2] x >= 1")
    signal = np.array([[0.0], [2.0], [0.0], [0.0], [0.0]])     # met from starts 0 and 1 only
    assert [check_feasible(formula, signal, 0.5, t) for t in range(3)] == [True, True, False]
    assert check_feasible(formula, signal, 0.5, [0, 1])
    assert not check_feasible(formula, signal, 0.5, [0, 1, 2])


@settings(max_examples=150, deadline=None)
@given(formula_and_signal(with_regions=False), st.sampled_from(ENCODINGS),
       st.one_of(st.none(), st.lists(st.integers(0, 20), min_size=2, max_size=2)))
def test_feasible_iff_robustness_with_loose_bounds(case, kind, widths):
    """Same, with the signal pinned by rows inside bounds [-10, 10]: big-M comes from the bounds;
    with ``widths``, set_bounds then takes M and fixes indicators from a box around the signal,
    and nothing the signal needs is cut."""
    formula, signal, t = case
    rho = formula.robustness(signal, t)
    assume(abs(rho - 0.5) > 1e-6)
    milp = MILP()
    cols = milp.add_vars(signal.size, -10.0, 10.0).reshape(signal.shape)
    pin = (np.arange(signal.size), cols.ravel(), np.ones(signal.size))
    milp.add_rows(signal.ravel(), signal.ravel(), pin)
    enc = encode(milp, formula, cols, [t], 0.5, kind)
    highs = milp.build(options=TIGHT)
    if widths is not None:
        flat = cols.ravel()
        lb, ub = np.array(milp.lb), np.array(milp.ub)
        lb[flat] = np.maximum(signal.ravel() - widths[0] / 4, -10.0)
        ub[flat] = np.minimum(signal.ravel() + widths[1] / 4, 10.0)
        highs.changeColsBounds(flat.size, flat.astype(np.int32), lb[flat], ub[flat])
        enc.set_bounds(highs, lb, ub)
        assert np.all(enc.big_m <= BIG_M_FALLBACK)
    result = solve(highs)
    assert result.status in ("optimal", "infeasible")
    assert (result.status == "optimal") == (rho >= 0.5)


@settings(max_examples=150, deadline=None)
@given(formula_and_signal(with_regions=True, constants=False))
def test_regions_are_sound_for_nonnegative_margins(case):
    """With regions and margin >= 0 the encoding never accepts a violating signal; it is exact
    when the NNF has no notin(Box) leaf with more than one face."""
    formula, signal, t = case
    rho = formula.robustness(signal, t)
    margin = 0.25
    assume(abs(rho - margin) > 1e-6)
    feasible = check_feasible(formula, signal, margin, t)
    if feasible:
        assert rho >= margin
    exact = not any(
        isinstance(leaf, InRegion) and leaf.negated and len(leaf.region.halfplanes()) > 1
        for leaf in formula.nnf().leaves()
    )
    if exact:
        assert feasible == (rho >= margin)


def test_box_margins_known_answers():
    inside = parse("in(R1)", REGIONS)
    assert check_feasible(inside, [[3.0, -4.0]], 5.9)  # depth 6
    assert not check_feasible(inside, [[3.0, -4.0]], 6.1)
    outside = parse("notin(R1)", REGIONS)
    # (12, 13): Euclidean distance sqrt(13) = 3.61, largest face excess 3: conservative above 3.
    assert check_feasible(outside, [[12.0, 13.0]], 2.9)
    assert not check_feasible(outside, [[12.0, 13.0]], 3.1)
    assert outside.robustness([[12.0, 13.0]]) > 3.1
    quadrant = parse("in(Q3)", REGIONS)
    assert check_feasible(quadrant, [[-0.2, -0.15]], 0.1)
    assert not check_feasible(quadrant, [[-0.2, -0.05]], 0.1)


def test_constant_formulas():
    s = [[0.0]]
    assert check_feasible(parse("true"), s, 100.0)
    assert not check_feasible(parse("false"), s, -100.0)
    assert not check_feasible(parse("x <= 1 & false"), s, 0.0)
    assert check_feasible(parse("x >= 1 | true"), s, 0.0)
    everywhere = {"E": Box([-math.inf], [math.inf])}
    assert check_feasible(parse("in(E)", everywhere), s, 5.0)
    assert not check_feasible(parse("notin(E)", everywhere), s, -5.0)


def test_encode_rejects_bad_input():
    milp = MILP()
    s = milp.add_vars(10, -1.0, 1.0).reshape(5, 2)
    f = parse("F[0,3) x <= 0")
    with pytest.raises(ValueError, match=r"start 3 needs samples 0..5 \(horizon 3\) but the signal"):
        encode(milp, f, s, [3], 0.0)
    with pytest.raises(ValueError, match="starts is empty"):
        encode(milp, f, s, [], 0.0)
    with pytest.raises(ValueError, match="integer array of column indices"):
        encode(milp, f, s.astype(float), [0], 0.0)
    with pytest.raises(ValueError, match="outside"):
        encode(milp, f, s + 100, [0], 0.0)
    with pytest.raises(ValueError, match="margin must be finite or \\+inf"):
        encode(milp, f, s, [0], float("nan"))
    with pytest.raises(ValueError, match=r"margin\(0, 1\) = -inf"):
        encode(milp, f, s, [0], lambda leaf, k: -math.inf if k == 1 else 0.0)
    with pytest.raises(ValueError, match="region 'R1' has dim 2 but the signal has 1"):
        encode(milp, parse("in(R1)", REGIONS), s[:, :1], [0], 0.0)


# --------------------------------------------------------------------------------------------
# Sharing, binaries, big-M
# --------------------------------------------------------------------------------------------


def test_one_binary_per_leaf_and_time_shared_by_all_starts():
    milp, enc, _, _ = case_study_model()
    # F[5,10) in(R1) over starts 0..14 touches R1 at times 5..23: 19 binaries, shared. The
    # conjunctions (&, G, the faces of in(Q3) and in(R1)) need none.
    assert enc.num_binaries == 19
    assert int(milp.integer.sum()) == 19
    assert sorted(k for (leaf, k) in enc.leaf_columns if leaf == 0) == list(range(5, 24))
    assert sorted(k for (leaf, k) in enc.leaf_columns if leaf == 1) == list(range(0, 29))
    # Face rows: 4 per R1 time, 2 per Q3 time (the quadrant's infinite sides have no face).
    assert enc.face_rows.size == 4 * 19 + 2 * 29
    # Fifteen separate copies need 5 binaries each.
    copies = 0
    for j in range(15):
        single = MILP()
        s = single.add_vars(60, -100.0, 100.0).reshape(30, 2)
        copies += encode(single, parse(CASE_STUDY, REGIONS), s, [j], 0.1).num_binaries
    assert copies == 75


def test_binaries_only_at_choices():
    milp = MILP()
    s = milp.add_vars(20, -5.0, 5.0).reshape(10, 2)
    assert encode(milp, parse("G[0,5) x <= 0 & y <= 1"), s, [0, 1], 0.0).num_binaries == 0
    assert encode(milp, parse("F[2,3) x <= 0"), s, [0], 0.0).num_binaries == 0  # one sample
    assert encode(milp, parse("x <= 0 | y <= 0"), s, [0, 1, 2], 0.0).num_binaries == 6
    assert encode(milp, parse("notin(R1)", REGIONS), s, [0], 0.0).num_binaries == 4
    assert encode(milp, parse("x <= 0 | true"), s, [0], 0.0).num_binaries == 0


def test_big_m_from_bounds_and_fallback():
    milp = MILP()
    x = milp.add_vars(3, [-5.0, -5.0, -5.0], [5.0, math.inf, 0.0]).reshape(3, 1)
    f = parse("x <= 1")
    tight = encode(milp, f, x[0:1], [0], 0.5)
    assert tight.big_m == pytest.approx([5.0 - (1.0 - 0.5)])
    fallback = encode(milp, f, x[1:2], [0], 0.5)
    assert fallback.big_m == pytest.approx([BIG_M_FALLBACK])
    floor = encode(milp, f, x[2:3], [0], 0.0)  # the row can never bind: M floors at 1
    assert floor.big_m == pytest.approx([1.0])
    scaled = encode(milp, parse("2*x <= 2"), x[0:1], [0], 0.5)  # r scales with ‖a‖ = 2
    assert scaled.big_m == pytest.approx([10.0 - (2.0 - 1.0)])
    A = milp.matrix().toarray()
    assert A[tight.face_rows[0], tight.leaf_columns[(0, 0)]] == pytest.approx(4.5)


def test_pruned_leaf_cannot_be_chosen():
    s = np.array([[1.0], [1.0], [-1.0], [1.0], [-1.0]])
    f = parse("F[0,5) x <= 0")
    assert check_feasible(f, s, 0.5)
    assert check_feasible(f, s, lambda leaf, k: math.inf if k == 2 else 0.5)
    assert not check_feasible(f, s, lambda leaf, k: math.inf if k in (2, 4) else 0.5)
    assert not check_feasible(parse("x <= 0"), s[2:], math.inf)


# --------------------------------------------------------------------------------------------
# Updating margins in place
# --------------------------------------------------------------------------------------------


def _case_margin(leaf: int, k: int) -> float:
    """R1 (leaf 0) unusable before time 8 and 0.5 deep after; Q3 (leaf 1) at 0.1."""
    if leaf == 0:
        return math.inf if k < 8 else 0.5
    return 0.1


@pytest.mark.parametrize("margin", [0.2, _case_margin, 11.0, 0.1])
def test_set_margin_in_place_equals_rebuild(margin):
    milp, enc, _, _ = case_study_model(margin=0.1)
    highs = milp.build()
    assert solve(highs).status == "optimal"
    enc.set_margin(highs, 11.0)  # an infeasible detour first: deeper than R1 allows
    enc.set_margin(highs, margin)
    fresh_milp, fresh_enc, _, _ = case_study_model(margin=margin)
    fresh = fresh_milp.build()
    got, want = lp_arrays(highs), lp_arrays(fresh)
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_allclose(enc.big_m, fresh_enc.big_m)
    assert enc.margins == fresh_enc.margins
    updated, rebuilt = solve(highs), solve(fresh)
    assert updated.status == rebuilt.status
    if rebuilt.status == "optimal":
        assert updated.objective == pytest.approx(rebuilt.objective, rel=1e-6)
    else:
        assert rebuilt.status == "infeasible" and margin == 11.0


def test_set_margin_prunes_and_restores_leaf_bounds():
    milp, enc, _, _ = case_study_model()
    highs = milp.build()
    enc.set_margin(highs, _case_margin)
    upper = lp_arrays(highs)["col_upper"]
    for (leaf, k), col in enc.leaf_columns.items():
        assert upper[col] == (0.0 if leaf == 0 and k < 8 else 1.0)
    result = solve(highs)
    assert result.status == "optimal"
    enc.set_margin(highs, 0.1)
    assert lp_arrays(highs)["col_upper"][list(enc.leaf_columns.values())].min() == 1.0


# --------------------------------------------------------------------------------------------
# Costs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("grid, error", [(5, 0.25), (9, 0.0625), (17, 0.015625), (33, 0.00390625)])
def test_tangent_cut_error_is_h_squared_over_four(grid, error):
    h = 4.0 / (grid - 1)
    midpoints = -2 + h * (np.arange(grid - 1) + 0.5)  # where the cut error peaks
    u_values = np.unique(np.concatenate([np.linspace(-2, 2, 401), midpoints]))
    milp = MILP()
    u = milp.add_vars(u_values.size, u_values, u_values)
    w = quadratic_cost(milp, u, 2.0, grid)
    result = milp.solve()
    assert result.status == "optimal"
    gap = u_values**2 - result.x[w]
    assert gap.min() >= -1e-9
    assert gap.max() == pytest.approx(error, abs=1e-9)
    assert error == pytest.approx(h**2 / 4)


def test_l1_cost():
    milp = MILP()
    u = milp.add_vars(3, [-1.5, 0.0, 2.0], [-1.5, 0.0, 2.0])
    t = l1_cost(milp, u)
    result = milp.solve()
    assert result.objective == pytest.approx(3.5)
    assert result.x[t] == pytest.approx([1.5, 0.0, 2.0])


def test_cost_helpers_reject_bad_input():
    milp = MILP()
    u = milp.add_vars(2, -1.0, 1.0)
    with pytest.raises(ValueError, match="u_max must be positive"):
        quadratic_cost(milp, u, 0.0)
    with pytest.raises(ValueError, match="grid must be an integer >= 2"):
        quadratic_cost(milp, u, 1.0, grid=1)
    with pytest.raises(ValueError, match="column indices"):
        l1_cost(milp, [7])


def test_quadrant_steady_state_minimum_energy():
    """docs/theory.md §10: holding s in Q3 with r_min = 0.1 under s+ = 0.1 s + 0.1 u costs u = (-0.9, -0.9)."""
    milp = MILP()
    s = milp.add_vars(2, -100.0, 100.0)
    u = milp.add_vars(2, -2.0, 2.0)
    # steady state: s = 0.1 s + 0.1 u
    milp.add_rows(0.0, 0.0, ([0, 0, 1, 1], [s[0], u[0], s[1], u[1]], [0.9, -0.1, 0.9, -0.1]))
    encode(milp, parse("in(Q3)", REGIONS), s.reshape(1, 2), [0], 0.1)
    quadratic_cost(milp, u, 2.0, 33)
    result = milp.solve()
    assert result.status == "optimal"
    assert result.x[u] == pytest.approx([-0.9, -0.9])
    assert result.x[s] == pytest.approx([-0.1, -0.1])
    assert np.sum(result.x[u] ** 2) == pytest.approx(1.62)
    assert result.objective == pytest.approx(2 * 0.809375)


def test_case_study_plan_satisfies_the_formula():
    milp, _, s, u = case_study_model()
    result = milp.solve()
    assert result.status == "optimal"
    trajectory = result.x[s]
    rho = parse(CASE_STUDY, REGIONS).robustness_trace(trajectory)
    assert rho.shape == (16,)
    assert rho[:15].min() >= 0.1 - 1e-6
    np.testing.assert_allclose(trajectory[1:], A_DYN * trajectory[:-1] + B_DYN * result.x[u], atol=1e-7)
    assert np.abs(result.x[u]).max() <= 2.0 + 1e-9
    assert Q3.signed_distance(trajectory[:29]).min() >= 0.1 - 1e-6


def test_set_starts_relaxes_and_restores_starts_in_place():
    """The controller switches starts on and off (the past before t = 0) without rebuilding."""
    from dpmtl_core import encoding as enc_mod
    from dpmtl_core import mtl as mtl_mod

    milp = enc_mod.MILP()
    values = np.array([[0.0], [2.0], [2.0]])
    cols = milp.add_vars(3, values.ravel(), values.ravel()).reshape(3, 1)
    formula = mtl_mod.parse("x >= 1", dim=1)
    encoded = enc_mod.encode(milp, formula, cols, range(3), 0.0)
    highs = milp.build()
    assert not enc_mod.solve(highs).has_solution          # x[0] = 0 violates the start 0
    encoded.set_starts(highs, [1, 2])
    assert enc_mod.solve(highs).has_solution
    encoded.set_starts(highs, [0, 1, 2])
    assert not enc_mod.solve(highs).has_solution
    with pytest.raises(ValueError, match="not encoded"):
        encoded.set_starts(highs, [3])


# --------------------------------------------------------------------------------------------
# The logarithmic disjunction and the bounds from a box
# --------------------------------------------------------------------------------------------


def test_bounds_from_a_box_fix_the_indicators_and_tighten_m():
    """x(k) ∈ [k − 1, k + 1] at k = 0..4 and F[0,5) x >= 2.5: the faces that cannot hold (k < 2)
    fix their indicator to 0, those that hold throughout (k = 4) to 1, and M = max − (b − r)."""
    milp = MILP()
    x = milp.add_vars(5, -10.0, 10.0).reshape(5, 1)
    enc = encode(milp, parse("F[0,5) x >= 2"), x, [0], 0.5)
    highs = milp.build()
    lb, ub = np.array(milp.lb), np.array(milp.ub)
    k = np.arange(5.0)
    lb[x.ravel()], ub[x.ravel()] = k - 1, k + 1
    highs.changeColsBounds(5, x.ravel().astype(np.int32), k - 1, k + 1)
    assert enc.big_m == pytest.approx([10 - (-2.5)] * 5)       # −x <= −2.5 over [−10, 10]
    enc.set_bounds(highs, lb, ub)
    # −x <= −2.5: max of −x over [k − 1, k + 1] is 1 − k, so M = 1 − k + 2.5, floored at 1
    assert enc.big_m == pytest.approx(np.maximum(3.5 - k, 1.0))
    z = [enc.leaf_columns[(0, int(t))] for t in k]
    lp = highs.getLp()
    lower, upper = np.array(lp.col_lower_)[z], np.array(lp.col_upper_)[z]
    assert upper.tolist() == [0.0, 0.0, 1.0, 1.0, 1.0]   # x(0) <= 1, x(1) <= 2: never >= 2.5
    assert lower.tolist() == [0.0, 0.0, 0.0, 0.0, 1.0]   # x(4) >= 3 throughout
    cols, lo, hi = enc.loose_bounds()
    assert set(cols.tolist()) >= set(z) and np.all(lo == 0) and np.all(hi == 1)


def _known_answer(formula: str, bounds, encoding: str, fixed=None, step=None, regions=None, leaf_cost=None,
                  relaxed=False, walk_cost=None, until="chain"):
    """min Σ|x| over a signal with the given per-sample bounds (fixed samples, |x[k+1] − x[k]| <=
    step) subject to ``formula`` at start 0 with margin 0: the result and the signal; with
    ``leaf_cost`` (and ``walk_cost``), the cost bounds of :func:`cost_bounds` too; ``relaxed``:
    the LP relaxation; ``until`` as :func:`encode`'s."""
    lo, hi = (np.array(b, dtype=float) for b in bounds)
    milp = MILP()
    x = milp.add_vars(lo.size, lo.ravel(), hi.ravel()).reshape(lo.shape)
    for k, v in (fixed or {}).items():
        milp.set_bounds(x[k], v, v)
    if step is not None:
        n = x.shape[0] - 1
        r = np.repeat(np.arange(n), 2)
        cols = np.column_stack([x[1:, 0], x[:-1, 0]]).ravel()
        milp.add_rows(-step, step, (r, cols, np.tile([1.0, -1.0], n)))
    enc = encode(milp, parse(formula, regions or {}, dim=x.shape[1]), x, [0], 0.0, encoding, until)
    t = l1_cost(milp, x.ravel())
    if leaf_cost is not None:
        cost_bounds(milp, enc, t, leaf_cost, walk_cost)
    result = solve(milp.build(options={"mip_rel_gap": 0.0, "mip_abs_gap": 0.0}, relaxed=relaxed))
    return result, result.x[x] if result.has_solution else None, enc


#: Small problems with a known optimum (formula, per-sample bounds, extra, optimum, binaries
#: standard / log), in the manner of a solver's known-answer tests.
KNOWN = [
    ("x <= -3 | x >= 2", ([[-10.0]], [[10.0]]), {}, 2.0, (2, 1)),
    ("F[0,4) x >= 5", ([[-10.0]] * 4, [[10.0]] * 4), {}, 5.0, (4, 2)),
    ("G[0,3) (x <= -1 | x >= 1)", ([[-10.0]] * 3, [[10.0]] * 3), {}, 3.0, (6, 3)),
    # until with |x[k+1] − x[k]| <= 1 from x(0) = 0: right at t' = 3 (0, 0, 1, 2) beats t' = 2 (0, 1, 2, 1)
    ("(x <= 1) U[0,4) (x >= 2)", ([[-10.0]] * 4, [[10.0]] * 4), {"fixed": {0: 0.0}, "step": 1.0}, 3.0, None),
    # leave the box [−1.5, 3] × [−2, 1.25] from the origin: the nearest face is y = 1.25
    ("notin(B)", ([[-10.0, -10.0]], [[10.0, 10.0]]), {"regions": {"B": Box([-1.5, -2.0], [3.0, 1.25])}},
     1.25, (4, 2)),
]


@pytest.mark.parametrize("encoding", ["standard", "log"])
@pytest.mark.parametrize("formula, bounds, extra, optimum, binaries", KNOWN, ids=[k[0] for k in KNOWN])
def test_known_answers_for_each_encoding(formula, bounds, extra, optimum, binaries, encoding):
    result, x, enc = _known_answer(formula, bounds, encoding, **extra)
    assert result.status == "optimal"
    assert result.objective == pytest.approx(optimum, abs=1e-5)     # HiGHS' feasibility tolerance
    assert np.sum(np.abs(x)) == pytest.approx(optimum, abs=1e-5)
    assert parse(formula, extra.get("regions", {}), dim=x.shape[1]).robustness(x, 0) >= -1e-5
    if binaries is not None:
        assert enc.num_binaries == binaries[encoding == "log"]
        assert enc.encoding == encoding


#: Known answers with cost bounds (formula, bounds, extra, the cost of each leaf at any time —
#: Σ|x| >= |x[k]|, so ``x >= 5`` costs 5 —, optimum, LP bound without / with the cost bounds).
COSTED = [
    ("x <= -3 | x >= 2", ([[-10.0]], [[10.0]]), {}, (3.0, 2.0), 2.0),
    ("F[0,4) x >= 5", ([[-10.0]] * 4, [[10.0]] * 4), {}, (5.0,), 5.0),
    # an until: the right operand costs 2 wherever it is chosen; the optimum 3 needs branching
    ("(x <= 1) U[0,4) (x >= 2)", ([[-10.0]] * 4, [[10.0]] * 4), {"fixed": {0: 0.0}, "step": 1.0}, (0.0, 2.0), 2.0),
    # a conjunction under a disjunction costs its dearest operand: 4, not 1
    ("(x >= 1 & x >= 4) | x <= -6", ([[-10.0]], [[10.0]]), {}, (1.0, 4.0, 6.0), 4.0),
]


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("formula, bounds, extra, costs, lp_bound", COSTED, ids=[k[0] for k in COSTED])
def test_cost_bounds_keep_the_optimum_and_raise_the_lp_bound(formula, bounds, extra, costs, lp_bound, encoding):
    plain = _known_answer(formula, bounds, encoding, **extra)[0]
    costed = _known_answer(formula, bounds, encoding, leaf_cost=lambda leaf, k, r: costs[leaf], **extra)[0]
    assert costed.status == plain.status == "optimal"
    assert costed.objective == pytest.approx(plain.objective, abs=1e-6)   # no plan cut off
    loose = _known_answer(formula, bounds, encoding, relaxed=True, **extra)[0]
    tight = _known_answer(formula, bounds, encoding, leaf_cost=lambda leaf, k, r: costs[leaf], relaxed=True,
                          **extra)[0]
    assert loose.objective == pytest.approx(0.0, abs=1e-6)                 # big-M alone: no motion
    assert tight.objective == pytest.approx(lp_bound, abs=1e-6) and tight.objective <= plain.objective + 1e-6


def test_cost_bounds_reject_bad_leaf_costs():
    milp = MILP()
    x = milp.add_vars(2, -10.0, 10.0)
    enc = encode(milp, parse("x <= -3 | x >= 2"), x.reshape(2, 1), [0], 0.0)
    with pytest.raises(ValueError, match="leaf_cost"):
        cost_bounds(milp, enc, x, lambda leaf, k, r: -1.0)
    with pytest.raises(ValueError, match="leaf_cost must be a function"):
        cost_bounds(milp, enc, x, 3.0)


def test_walk_costs_count_the_visits_in_order():
    """Two places at two samples: Σ|x| >= |x(t1)| + |x(t2)| = 2 + 3, where a single leaf's cost
    bounds it by 3 only."""
    formula, bounds = "F[0,3) x >= 2 & F[0,3) x <= -3", ([[-10.0]] * 3, [[10.0]] * 3)
    costs = (2.0, 3.0)
    calls = []

    def walk(order):
        calls.append(order)
        return sum(costs[leaf] for leaf in order)

    for encoding in ENCODINGS:
        leaf = _known_answer(formula, bounds, encoding, leaf_cost=lambda leaf, k, r: costs[leaf], relaxed=True)[0]
        walked = _known_answer(formula, bounds, encoding, leaf_cost=lambda leaf, k, r: costs[leaf], relaxed=True,
                               walk_cost=walk)[0]
        best = _known_answer(formula, bounds, encoding, leaf_cost=lambda leaf, k, r: costs[leaf], walk_cost=walk)[0]
        assert leaf.objective == pytest.approx(3.0, abs=1e-6)
        assert walked.objective == pytest.approx(5.0, abs=1e-6)
        assert best.status == "optimal" and best.objective == pytest.approx(5.0, abs=1e-6)
    assert (0, 1) in calls and (1, 0) in calls          # both orders tried


def test_walk_costs_skip_leaves_that_are_not_places():
    """A leaf whose walk cost is None (a notin, say) adds no visit: only the leaf's own cost."""
    formula, bounds = "F[0,3) x >= 2 & G[0,3) x <= 9", ([[-10.0]] * 3, [[10.0]] * 3)
    walk = lambda order: None if 1 in order else 2.0 * len(order)
    tight = _known_answer(formula, bounds, "standard", leaf_cost=lambda leaf, k, r: 0.0, relaxed=True,
                          walk_cost=walk)[0]
    assert tight.objective == pytest.approx(2.0, abs=1e-6)


#: Untils whose optimum is known, from x(0) = 0 with |x[k+1] − x[k]| <= 1 (Σ|x|).
UNTILS = [
    ("(x <= 1) U[0,4) (x >= 2)", 4, 3.0),                             # 0, 0, 1, 2
    ("(x >= -5) U[1,4) (x >= 2)", 4, 3.0),                            # a window that starts at 1
    ("(x <= 3) U[0,3) ((x <= 0) U[0,3) (x >= 1))", 5, 1.0),           # nested: 0, 1, …
    ("F[0,2) ((x >= -1) U[0,3) (x >= 2))", 5, 4.0),                   # 0, 1, 2, 1, 0: until under an eventually
]


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("formula, samples, optimum", UNTILS, ids=[u[0] for u in UNTILS])
def test_until_chain_equals_pairs(formula, samples, optimum, encoding):
    """The chained until (O(b) rows) and one row per option and earlier sample (O(b²)) give the
    same optimum and the same LP relaxation."""
    bounds = ([[-10.0]] * samples, [[10.0]] * samples)
    extra = {"fixed": {0: 0.0}, "step": 1.0}
    got = {until: (_known_answer(formula, bounds, encoding, until=until, **extra),
                   _known_answer(formula, bounds, encoding, until=until, relaxed=True, **extra)[0])
           for until in ("chain", "pairs")}
    ((chain, _, chain_enc), chain_lp), ((pairs, _, pairs_enc), pairs_lp) = got["chain"], got["pairs"]
    assert chain.status == pairs.status == "optimal"
    assert chain.objective == pytest.approx(optimum, abs=1e-5) and pairs.objective == pytest.approx(optimum, abs=1e-5)
    assert chain_lp.objective == pytest.approx(pairs_lp.objective, abs=1e-6)
    assert chain_enc.num_binaries == pairs_enc.num_binaries


def test_until_chain_has_fewer_rows_for_long_windows():
    milp = {}
    for until in ("chain", "pairs"):
        m = MILP()
        x = m.add_vars(30, -10.0, 10.0).reshape(30, 1)
        encode(m, parse("(x <= 1) U[0,30) (x >= 2)"), x, [0], 0.0, until=until)
        milp[until] = m.num_rows
    assert milp["pairs"] > 30 * 29 / 2 > 2 * milp["chain"]     # one row per (option, earlier sample)
    with pytest.raises(ValueError, match="until must be"):
        m = MILP()
        encode(m, parse("x <= 1"), m.add_vars(1, -1.0, 1.0).reshape(1, 1), [0], 0.0, until="tree")
