"""Shared MTL test data: the case study's regions and formula, and hypothesis strategies of
formulas and signals (used by ``test_mtl`` and ``test_encoding``)."""

from __future__ import annotations

import hashlib
import math

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dpmtl_core.mtl import (
    Always,
    And,
    Box,
    Eventually,
    FalseF,
    HalfPlane,
    Implies,
    InRegion,
    Not,
    Or,
    Predicate,
    Release,
    TrueF,
    Until,
)

R1 = Box([-10, -10], [10, 10])
R2 = Box([-50, -50], [50, 50])
Q3 = Box([-math.inf, -math.inf], [0, 0])
REGIONS = {"R1": R1, "R2": R2, "Q3": Q3}
CASE_STUDY = "F[5,10) in(R1) & G[0,15) in(Q3)"


# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------


def predicates(dim: int) -> st.SearchStrategy[Predicate]:
    coefficients = st.lists(st.integers(-3, 3), min_size=dim, max_size=dim).filter(any)
    return st.builds(Predicate, coefficients.map(tuple), st.integers(-20, 20).map(lambda v: v / 4))


def boxes(dim: int) -> st.SearchStrategy[Box]:
    """Boxes with integer sides in [-8, 8], each side possibly infinite."""
    low = st.one_of(st.integers(-8, 8), st.just(-math.inf))
    high = st.one_of(st.integers(-8, 8), st.just(math.inf))
    sides = st.lists(st.tuples(low, high).map(sorted), min_size=dim, max_size=dim)
    return sides.map(lambda pairs: Box([lo for lo, _ in pairs], [hi for _, hi in pairs]))


def region_leaves(dim: int) -> st.SearchStrategy[InRegion]:
    halfplanes = st.builds(
        HalfPlane,
        st.lists(st.integers(-3, 3), min_size=dim, max_size=dim).filter(any),
        st.integers(-8, 8),
    )
    def leaf(region, negated):  # a name derived from the region: equal names, equal regions
        return InRegion("A" + hashlib.sha1(repr(region).encode()).hexdigest()[:8], region, negated)

    return st.builds(leaf, st.one_of(boxes(dim), halfplanes), st.booleans())


def formulas(leaves: st.SearchStrategy, depth: int = 3) -> st.SearchStrategy:
    """Random formulas over ``leaves`` with every operator, windows inside [0, 8)."""
    if depth == 0:
        return leaves
    sub = formulas(leaves, depth - 1)
    window = st.tuples(st.integers(0, 4), st.integers(1, 4)).map(lambda p: (p[0], p[0] + p[1]))
    return st.one_of(
        leaves,
        st.builds(Not, sub),
        st.builds(lambda l, r: And((l, r)), sub, sub),
        st.builds(lambda l, r: Or((l, r)), sub, sub),
        st.builds(Implies, sub, sub),
        st.builds(lambda w, c: Eventually(*w, c), window, sub),
        st.builds(lambda w, c: Always(*w, c), window, sub),
        st.builds(lambda w, l, r: Until(*w, l, r), window, sub, sub),
        st.builds(lambda w, l, r: Release(*w, l, r), window, sub, sub),
    )


MAX_SAMPLES = 3 * 7 + 1 + 3  # the largest horizon of a depth-3 formula, plus 3 spare samples
_SIGNALS = arrays(np.float64, (MAX_SAMPLES, 2), elements=st.floats(-10, 10, allow_nan=False))
_FORMULAS: dict[tuple[int, bool, bool], st.SearchStrategy] = {}  # built once: building is slow


@st.composite
def formula_and_signal(draw, with_regions: bool = True, constants: bool = True):
    """(formula, signal, t) over 1 or 2 coordinates, the signal long enough for start t."""
    dim = draw(st.integers(1, 2))
    key = (dim, with_regions, constants)
    if key not in _FORMULAS:
        # one_of picks a branch uniformly: four parts predicates/regions to one part constants.
        choices = [predicates(dim), region_leaves(dim) if with_regions else predicates(dim)] * 2
        if constants:
            choices.append(st.sampled_from([TrueF(), FalseF()]))
        _FORMULAS[key] = formulas(st.one_of(*choices))
    formula = draw(_FORMULAS[key])
    extra = draw(st.integers(0, 3))
    signal = draw(_SIGNALS)[: formula.horizon + extra, :dim]
    t = draw(st.integers(0, extra))
    return formula, signal, t
