"""Tests of dpmtl_core.mtl: regions, parsing, horizons and robust semantics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings

from dpmtl_core.mtl import (
    Always,
    And,
    Box,
    Eventually,
    FalseF,
    HalfPlane,
    Implies,
    InRegion,
    MTLSyntaxError,
    Not,
    Or,
    Predicate,
    Release,
    TrueF,
    Until,
    parse,
)
from tests.strategies import CASE_STUDY, Q3, R1, REGIONS, formula_and_signal

# --------------------------------------------------------------------------------------------
# Regions
# --------------------------------------------------------------------------------------------


def test_box_known_answers():
    # docs/theory.md §10: depth 6 inside R1; (12, 0) at -2; (12, 13) at -sqrt(13) (Euclidean).
    assert R1.signed_distance([3, -4]) == pytest.approx(6.0)
    assert R1.signed_distance([12, 0]) == pytest.approx(-2.0)
    assert R1.signed_distance([12, 13]) == pytest.approx(-math.sqrt(13))
    assert R1.signed_distance([10, 0]) == 0.0


def test_linear_robustness_differs_from_euclidean_outside_corners():
    faces = And(tuple(Predicate(tuple(a), b) for a, b in R1.halfplanes()))
    inside = InRegion("R1", R1)
    assert faces.robustness([[12.0, 0.0]]) == pytest.approx(-2.0)
    assert inside.robustness([[12.0, 0.0]]) == pytest.approx(-2.0)
    assert faces.robustness([[12.0, 13.0]]) == pytest.approx(-3.0)
    assert inside.robustness([[12.0, 13.0]]) == pytest.approx(-math.sqrt(13))
    assert faces.robustness([[3.0, -4.0]]) == pytest.approx(6.0)


def test_quadrant_box_with_infinite_sides():
    assert [(list(a), b) for a, b in Q3.halfplanes()] == [([1.0, 0.0], 0.0), ([0.0, 1.0], 0.0)]
    assert Q3.signed_distance([-1, -3]) == pytest.approx(1.0)
    assert Q3.signed_distance([2, 3]) == pytest.approx(-math.sqrt(13))
    assert Q3.signed_distance([2, -5]) == pytest.approx(-2.0)
    everywhere = Box([-math.inf] * 3, [math.inf] * 3)
    assert everywhere.signed_distance([1.0, 2.0, 3.0]) == math.inf
    assert everywhere.halfplanes() == []


def test_signed_distance_is_vectorised():
    x = np.random.default_rng(1).uniform(-20, 20, size=(4, 5, 2))
    d = R1.signed_distance(x)
    assert d.shape == (4, 5)
    assert d[2, 3] == pytest.approx(float(R1.signed_distance(x[2, 3])))


def test_halfplane():
    h = HalfPlane([1, 1], 1)
    assert h.dim == 2
    assert h.signed_distance([0, 0]) == pytest.approx(1 / math.sqrt(2))
    assert h.signed_distance([[1, 1], [0, 1]]) == pytest.approx([-1 / math.sqrt(2), 0.0])


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Box([1, 0], [0, 1]), "lo[0]"),
        (lambda: Box([0, 0], [1]), "lo has 2 entries"),
        (lambda: Box([0, float("nan")], [1, 1]), "lo contains NaN"),
        (lambda: Box([math.inf], [math.inf]), "lo[0] is +inf"),
        (lambda: Box([], []), "lo must be a non-empty"),
        (lambda: HalfPlane([0, 0], 1), "a must not be the zero vector"),
        (lambda: HalfPlane([1, 0], math.inf), "b must be finite"),
        (lambda: Predicate((0, 0), 1), "a must not be the zero vector"),
        (lambda: Predicate((1, 1, 1, 1), 1), "at most x, y, z"),
        (lambda: Eventually(3, 3, TrueF()), "0 <= a < b"),
        (lambda: Always(1.5, 3, TrueF()), "window bound a"),
        (lambda: And((TrueF(),)), "at least 2 children"),
        (lambda: InRegion("not a name", R1), "name must be an identifier"),
    ],
)
def test_validation_errors_name_the_field(make, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("+", r"\+")):
        make()

pytestmark = pytest.mark.core


# --------------------------------------------------------------------------------------------
# Parsing
# --------------------------------------------------------------------------------------------


def test_parse_case_study():
    f = parse(CASE_STUDY, REGIONS, dim=2)
    assert f == And((Eventually(5, 10, InRegion("R1", R1)), Always(0, 15, InRegion("Q3", Q3))))
    assert str(f) == CASE_STUDY


@pytest.mark.parametrize(
    "text, expected",
    [
        ("2*x - y <= 3", Predicate((2, -1), 3)),
        ("x > 0", Predicate((-1,), 0)),
        ("x >= 0", Predicate((-1,), 0)),
        ("-x >= -1.5", Predicate((1,), 1.5)),
        ("x + 0.5*y < 2", Predicate((1, 0.5), 2)),
        ("y*2 + 1 <= x - 3", Predicate((-1, 2), -4)),
        ("z <= 1e-3", Predicate((0, 0, 1), 0.001)),
        ("true", TrueF()),
        ("notin(R1)", InRegion("R1", R1, negated=True)),
        ("G[0,15] in(Q3)", Always(0, 16, InRegion("Q3", Q3))),
    ],
)
def test_parse_atoms(text, expected):
    assert parse(text, REGIONS) == expected


def test_precedence_and_associativity():
    p, q, r = Predicate((1,), 1), Predicate((0, 1), 1), Predicate((1, 1), 0)
    assert parse("!x <= 1 & y <= 1") == And((Not(p), q))
    assert parse("x <= 1 | y <= 1 & x + y <= 0") == Or((p, And((q, r))))
    assert parse("x <= 1 -> y <= 1 -> x + y <= 0") == Implies(p, Implies(q, r))
    assert parse("(x <= 1 -> y <= 1) -> x + y <= 0") == Implies(Implies(p, q), r)
    assert parse("F[0,2) x <= 1 U[1,3) y <= 1") == Until(1, 3, Eventually(0, 2, p), q)
    assert parse("x <= 1 U[0,2) y <= 1 R[0,3) x + y <= 0") == Until(0, 2, p, Release(0, 3, q, r))
    assert parse("x <= 1 U[0,2) y <= 1 & x + y <= 0") == And((Until(0, 2, p, q), r))
    assert parse("x <= 1 & y <= 1 & x + y <= 0") == And((p, q, r))
    assert parse("G[1,3] !F[0,2) x <= 1") == Always(1, 4, Not(Eventually(0, 2, p)))


@pytest.mark.parametrize(
    "text, message, column",
    [
        ("(x <= 1", "expected ')'", 8),
        ("x <= 1)", "unexpected ')'", 7),
        ("F in(R1)", "expected a window '[a,b)' after 'F'", 3),
        ("F[3,3) in(R1)", "empty window [3,3)", 2),
        ("G[5,2] in(R1)", "reversed window [5,2]", 2),
        ("in(R9)", "unknown region 'R9'", 4),
        ("z > 0", "coordinate 'z' is beyond dim=2", 1),
        ("x <= 1 &&& y <= 1", "expected a formula, got '&'", 9),
        ("x <= 1 true", "unexpected 'true' after a complete formula", 8),
        ("", "empty formula", 1),
        ("   ", "empty formula", 4),
        ("in()", "expected a region name", 4),
        ("2**x<=1", "expected a coordinate (x, y, z) after '*'", 3),
        ("x <= 1 U y <= 1", "expected a window '[a,b)' after 'U'", 10),
        ("F[1.5,3) x <= 1", "window bounds must be non-negative integers", 3),
        ("F[-1,3) x <= 1", "window bounds must be non-negative integers", 3),
        ("F[1,3 x <= 1", "expected ')' or ']' to close the window", 7),
        ("x + y", "expected a comparison operator", 6),
        ("x <= 1 ->", "expected a formula", 10),
        ("x == 1", "unexpected character '='", 3),
        ("x <= 1 $ y", "unexpected character '$'", 8),
        ("X <= 1", "unknown name 'X'", 1),
        ("2x <= 1", "expected '*' between a number and 'x'", 2),
        ("x - x <= 1", "no coordinate", 1),
        ("notin(R1", "expected ')' after the region name", 9),
        ("in(R3D)", "region 'R3D' has dim 3 but dim=2", 4),
    ],
)
def test_syntax_errors_point_at_the_column(text, message, column):
    regions = {**REGIONS, "R3D": Box([0, 0, 0], [1, 1, 1])}
    with pytest.raises(MTLSyntaxError) as info:
        parse(text, regions, dim=2)
    err = info.value
    assert isinstance(err, ValueError)
    assert message in err.reason
    assert err.column == column
    first, _, caret = str(err).splitlines()
    assert first.endswith(f"at column {column}")
    assert caret == " " * (4 + column - 1) + "^"  # the text is shown indented by 4


def test_caret_sits_under_the_offending_character():
    with pytest.raises(MTLSyntaxError) as info:
        parse("F[0,3) in(R9) & x <= 1", REGIONS)
    _, shown, caret = str(info.value).splitlines()
    assert shown[caret.index("^") :].startswith("R9)")


def test_unknown_region_without_regions():
    with pytest.raises(MTLSyntaxError, match="unknown region 'R1' .known: none given."):
        parse("in(R1)")


def test_parse_rejects_bad_arguments():
    with pytest.raises(ValueError, match="dim must be a positive integer"):
        parse("x <= 1", dim=0)
    with pytest.raises(ValueError, match="text must be a string"):
        parse(None)


@pytest.mark.parametrize(
    "text",
    [
        CASE_STUDY,
        "!(x <= 1) -> F[0,3) (2*x - y <= 3) | x + 0.5*y <= 2",
        "(x <= 1 U[2,5) y <= 0) R[0,3) -x <= 0.25",
        "G[0,4) (F[1,3) in(R1) & !in(Q3))",
        "true & (false | notin(R2))",
    ],
)
def test_str_round_trips(text):
    f = parse(text, REGIONS)
    assert parse(str(f), REGIONS) == f
    assert str(parse(str(f), REGIONS)) == str(f)


@settings(max_examples=200, deadline=None)
@given(formula_and_signal())
def test_str_round_trips_random(case):
    formula, _, _ = case
    regions = {leaf.name: leaf.region for leaf in formula.leaves() if isinstance(leaf, InRegion)}
    assert parse(str(formula), regions) == formula
    assert parse(str(formula.nnf()), regions) == formula.nnf()


# --------------------------------------------------------------------------------------------
# Horizon and robustness
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, horizon",
    [
        ("x <= 1", 1),
        ("true", 1),
        (CASE_STUDY, 15),
        ("F[0,15] in(R2)", 16),
        ("F[0,15) in(R2)", 15),
        ("x <= 1 U[2,5) y <= 1", 5),
        ("x <= 1 U[2,5) G[0,3) y <= 1", 7),
        ("G[0,3) F[1,4) x <= 0", 6),
        ("x <= 0 | F[0,9) x <= 0", 9),
    ],
)
def test_horizon(text, horizon):
    assert parse(text, REGIONS).horizon == horizon


def test_boolean_and_temporal_robustness_known_values():
    s = np.array([[1.0], [-2.0], [3.0], [0.5], [-1.0]])
    p = parse("x <= 0")  # robustness -x
    assert p.robustness(s, 1) == 2.0
    assert parse("F[0,3) x <= 0").robustness(s) == 2.0
    assert parse("G[0,3) x <= 0").robustness(s) == -3.0
    assert parse("G[1,2) x <= 0").robustness(s) == 2.0
    assert parse("x <= 0 & x <= 1").robustness(s) == -1.0
    assert parse("x <= 0 | x <= -2").robustness(s) == -1.0
    assert parse("x <= 0 -> x <= -2").robustness(s) == 1.0
    assert parse("!x <= 0").robustness(s) == 1.0
    assert TrueF().robustness(s) == math.inf
    assert FalseF().robustness(s) == -math.inf


def test_until_requires_left_from_t_plus_a_not_from_t():
    # x <= 0 fails at t = 0 and 1 but the window starts at 2, so the paper's until holds.
    s = np.array([[5.0, 5.0], [5.0, 5.0], [-1.0, 5.0], [-2.0, -0.5], [9.0, 9.0]])
    f = parse("x <= 0 U[2,4) y <= 0")
    # t' = 2: min(ρ_y(2) = -5, empty) = -5; t' = 3: min(ρ_y(3) = 0.5, ρ_x(2) = 1) = 0.5.
    assert f.robustness(s) == pytest.approx(0.5)
    g = parse("x <= 0 R[2,4) y <= 0")
    # t' = 2: max(-5, -inf) = -5; t' = 3: max(0.5, 1) = 1 -> min = -5.
    assert g.robustness(s) == pytest.approx(-5.0)
    assert g.robustness(s) == pytest.approx(-parse("!x <= 0 U[2,4) !y <= 0").robustness(s))


def test_short_signal_is_an_error_never_truncated():
    f = parse(CASE_STUDY, REGIONS)
    s = np.zeros((20, 2))
    assert np.isfinite(f.robustness(s, 5))
    with pytest.raises(ValueError, match="signal has 20 samples .* at t=6 needs 21"):
        f.robustness(s, 6)
    with pytest.raises(ValueError, match="needs 15"):
        f.robustness_trace(np.zeros((14, 2)))
    assert f.robustness_trace(s).shape == (6,)


@pytest.mark.parametrize(
    "signal, match",
    [
        (np.zeros(5), "shape"),
        (np.zeros((5, 0)), "shape"),
        (np.full((5, 2), np.nan), "non-finite"),
        (np.zeros((20, 3)), "region 'R1' has dim 2 but the signal has 3"),
    ],
)
def test_bad_signals(signal, match):
    with pytest.raises(ValueError, match=match):
        parse(CASE_STUDY, REGIONS).robustness(signal)


def test_predicate_beyond_signal_dimension():
    with pytest.raises(ValueError, match="uses coordinate 'y' but the signal has 1"):
        parse("y <= 0").robustness(np.zeros((1, 1)))
    with pytest.raises(ValueError, match="t must be a non-negative integer"):
        parse("x <= 0").robustness(np.zeros((3, 1)), -1)


def test_trace_on_a_long_trajectory():
    rng = np.random.default_rng(7)
    s = np.cumsum(rng.normal(size=(500, 2)), axis=0)
    f = parse(CASE_STUDY + " | (x <= 0 U[2,9) in(R2)) R[0,5) notin(R1)", REGIONS)
    trace = f.robustness_trace(s)
    assert trace.shape == (500 - f.horizon + 1,)
    for t in (0, 1, 137, 500 - f.horizon):
        assert trace[t] == pytest.approx(f.robustness(s, t), abs=1e-12)


def _holds(f, s, t) -> bool:
    """Boolean semantics, written independently of the robust one (seed §II-C)."""
    if isinstance(f, TrueF):
        return True
    if isinstance(f, FalseF):
        return False
    if isinstance(f, Predicate):
        return float(np.dot(s[t, : len(f.a)], f.a)) <= f.b
    if isinstance(f, InRegion):
        x, reg = s[t], f.region
        inside = (
            all(l <= v <= h for v, l, h in zip(x, reg.lo, reg.hi))
            if isinstance(reg, Box)
            else float(np.dot(x, reg.a)) <= reg.b
        )
        return inside != f.negated
    if isinstance(f, Not):
        return not _holds(f.child, s, t)
    if isinstance(f, And):
        return all(_holds(c, s, t) for c in f.children)
    if isinstance(f, Or):
        return any(_holds(c, s, t) for c in f.children)
    if isinstance(f, Implies):
        return not _holds(f.left, s, t) or _holds(f.right, s, t)
    window = range(t + f.a, t + f.b)
    if isinstance(f, Eventually):
        return any(_holds(f.child, s, k) for k in window)
    if isinstance(f, Always):
        return all(_holds(f.child, s, k) for k in window)
    def left(k: int) -> list[bool]:  # left at every j in [t+a, k)
        return [_holds(f.left, s, j) for j in range(t + f.a, k)]

    if isinstance(f, Until):
        return any(_holds(f.right, s, k) and all(left(k)) for k in window)
    return all(_holds(f.right, s, k) or any(left(k)) for k in window)


@settings(max_examples=300, deadline=None)
@given(formula_and_signal())
def test_robustness_sign_agrees_with_boolean_semantics(case):
    formula, signal, t = case
    rho = formula.robustness(signal, t)
    assume(rho != 0.0)
    assert _holds(formula, signal, t) == (rho > 0)


@settings(max_examples=300, deadline=None)
@given(formula_and_signal())
def test_nnf_preserves_robustness_and_leaf_order(case):
    formula, signal, t = case
    nnf = formula.nnf()

    def kinds(f):
        yield type(f)
        for c in f.children:
            yield from kinds(c)

    assert not {Not, Implies} & set(kinds(nnf))
    assert nnf.robustness(signal, t) == pytest.approx(formula.robustness(signal, t), abs=1e-12)
    assert nnf.horizon == formula.horizon
    original, pushed = formula.leaves(), nnf.leaves()
    assert len(original) == len(pushed)
    for a, b in zip(original, pushed):
        assert type(a) is type(b)
        assert a == b or Not(a).nnf() == b


@settings(max_examples=300, deadline=None)
@given(formula_and_signal())
def test_trace_equals_pointwise_robustness(case):
    formula, signal, _ = case
    trace = formula.robustness_trace(signal)
    assert trace.shape == (signal.shape[0] - formula.horizon + 1,)
    expected = [formula.robustness(signal, t) for t in range(trace.size)]
    np.testing.assert_allclose(trace, expected, rtol=0, atol=1e-12)
