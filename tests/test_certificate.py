"""Confidence allocation and composition over formula trees (THEORY §4)."""

from __future__ import annotations

import pytest

from dpmtl_core import certificate, mtl

pytestmark = pytest.mark.core

REGIONS = {"R": mtl.Box((-1.0, -1.0), (1.0, 1.0)), "Q": mtl.Box((-float("inf"), -float("inf")), (0.0, 0.0))}


def nnf(text: str) -> mtl.Formula:
    return mtl.parse(text, REGIONS, dim=2).nnf()


def test_always_over_15_samples_needs_0_993333_per_sample():
    g = certificate.leaf_gammas(nnf("G[0,15) in(R)"), 0.9)
    assert g == {0: pytest.approx(1 - 0.1 / 15)}
    assert g[0] == pytest.approx(0.993333, abs=1e-6)


def test_eventually_passes_gamma_and_conjunction_splits_it():
    g = certificate.leaf_gammas(nnf("F[5,10) in(R) & G[0,15) in(Q)"), 0.9)
    assert g[0] == pytest.approx(0.95)                    # F: the chosen sample, after ∧ split
    assert g[1] == pytest.approx(1 - 0.05 / 15)           # G over 15 samples of the other half


def test_allocation_certifies_the_root_by_the_composition_rules():
    f = nnf("(F[0,3) in(R) | G[0,2) in(Q)) & (in(R) U[0,4) in(Q))")
    gammas = certificate.leaf_gammas(f, 0.8)
    bound = certificate.lower_bound(f, lambda leaf, tau: gammas[leaf], 0)
    assert bound >= 0.8 - 1e-12


def test_lower_bound_rules():
    f = nnf("G[0,3) in(R)")
    assert certificate.lower_bound(f, lambda leaf, tau: 0.9, 0) == pytest.approx(0.7)   # union bound
    f = nnf("F[0,3) in(R)")
    assert certificate.lower_bound(f, lambda leaf, tau: [0.2, 0.6, 0.4][tau], 0) == pytest.approx(0.6)
    f = nnf("in(R) & in(Q)")
    assert certificate.lower_bound(f, lambda leaf, tau: [0.7, 0.8][leaf], 0) == pytest.approx(0.5)
    f = nnf("G[0,20) in(R)")
    assert certificate.lower_bound(f, lambda leaf, tau: 0.9, 0) == 0.0                  # clipped


def test_possible_tracks_the_boolean_structure():
    f = nnf("F[0,3) in(R) & G[0,2) in(Q)")
    only_late_R = lambda leaf, tau: leaf == 1 or tau == 2
    assert certificate.possible(f, only_late_R, 0)
    assert not certificate.possible(f, lambda leaf, tau: leaf == 1, 0)
    assert not certificate.possible(f, lambda leaf, tau: not (leaf == 1 and tau == 1), 0)


def test_max_depth_of_regions():
    assert certificate.max_depth(REGIONS["R"]) == 1.0
    assert certificate.max_depth(REGIONS["Q"]) == float("inf")
    assert certificate.max_depth(REGIONS["R"], negated=True) == float("inf")
