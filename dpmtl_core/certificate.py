"""The system-level certificate: from an error bound ρ to robustness offsets, and back to a probability.

THEORY §4 (the paper's Lemma "MonRul", corrected). If ζ estimates the centroid η with
error bounded by ρ and the predicate π holds on ζ with depth r, then η satisfies π with
probability at least 1 − ρ/r (Markov) or 1 − (ρ/r)² (Chebyshev, when ρ bounds the RMS error).
A formula in negation normal form is certified top-down: the confidence γ_min at the root is
split over the predicate samples (:func:`leaf_gammas`), each sample's γ becomes a required
depth m = ρ/(1 − γ) or ρ/sqrt(1 − γ) (``error_bound``), and the controller asks its MILP for that
depth. Bottom-up, :func:`lower_bound` composes per-sample probabilities with the corrected rules
(∧: Fréchet, ∨ and F: max, G: the union bound, U: per THEORY §4), clipped at 0.

A leaf is identified by its pre-order index in the NNF tree, as in ``encoding``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

from dpmtl_core import error_bound as eb
from dpmtl_core import mtl


def _leaf_nodes(formula: mtl.Formula) -> dict[int, int]:
    """Map id(node) -> pre-order leaf index for the leaves of ``formula``."""
    return {id(leaf): k for k, leaf in enumerate(formula.leaves())}


def leaf_gammas(formula: mtl.Formula, gamma: float) -> dict[int, float]:
    """The confidence each predicate sample must meet so that ``formula`` (NNF) holds w.p. ≥ γ.

    Allocation (THEORY §4): ∨ and F pass γ to each disjunct (the MILP picks one); ∧ of k splits
    1 − γ equally; G, U and R over a window of N samples split 1 − γ equally over the N samples
    (for U and R: at most N samples of either side are needed at once).
    """
    index = _leaf_nodes(formula)
    out: dict[int, float] = {}

    def walk(node: mtl.Formula, g: float) -> None:
        if isinstance(node, (mtl.Predicate, mtl.InRegion)):
            out[index[id(node)]] = g
        elif isinstance(node, mtl.And):
            for child in node.children:
                walk(child, eb.gamma_and(g, len(node.children)))
        elif isinstance(node, mtl.Or):
            for child in node.children:
                walk(child, eb.gamma_or(g))
        elif isinstance(node, mtl.Eventually):
            walk(node.child, eb.gamma_eventually(g))
        elif isinstance(node, mtl.Always):
            walk(node.child, eb.gamma_globally(g, node.b - node.a))
        elif isinstance(node, (mtl.Until, mtl.Release)):
            # the worst choice of t' needs the right side once and the left side b − a − 1 times
            share = eb.gamma_until(g, node.b - node.a - 1)
            walk(node.left, share)
            walk(node.right, share)
        elif not isinstance(node, (mtl.TrueF, mtl.FalseF)):
            raise TypeError(f"not in negation normal form: {node}")

    walk(formula, gamma)
    return out


def possible(formula: mtl.Formula, leaf_ok: Callable[[int, int], bool], t: int = 0) -> bool:
    """Whether ``formula`` (NNF) can hold at ``t`` when leaf ``k`` can hold at time τ iff ``leaf_ok(k, τ)``.

    The controller uses it to tell whether a certificate is possible at all before asking the
    MILP: a leaf whose required depth exceeds its region's maximal depth can never hold.
    """
    index = _leaf_nodes(formula)

    @lru_cache(maxsize=None)
    def ok(node_id: int, tau: int) -> bool:
        node = nodes[node_id]
        if isinstance(node, (mtl.Predicate, mtl.InRegion)):
            return leaf_ok(index[node_id], tau)
        if isinstance(node, mtl.TrueF):
            return True
        if isinstance(node, mtl.FalseF):
            return False
        if isinstance(node, mtl.And):
            return all(ok(id(c), tau) for c in node.children)
        if isinstance(node, mtl.Or):
            return any(ok(id(c), tau) for c in node.children)
        if isinstance(node, mtl.Eventually):
            return any(ok(id(node.child), s) for s in range(tau + node.a, tau + node.b))
        if isinstance(node, mtl.Always):
            return all(ok(id(node.child), s) for s in range(tau + node.a, tau + node.b))
        if isinstance(node, mtl.Until):
            return any(ok(id(node.right), s) and all(ok(id(node.left), r) for r in range(tau + node.a, s))
                       for s in range(tau + node.a, tau + node.b))
        if isinstance(node, mtl.Release):
            return all(ok(id(node.right), s) or any(ok(id(node.left), r) for r in range(tau + node.a, s))
                       for s in range(tau + node.a, tau + node.b))
        raise TypeError(f"not in negation normal form: {node}")

    nodes = {id(n): n for n in _walk(formula)}
    return ok(id(formula), t)


def lower_bound(formula: mtl.Formula, leaf_p: Callable[[int, int], float], t: int = 0) -> float:
    """A lower bound on P(η ⊨ formula at t) from per-sample bounds ``leaf_p(k, τ)`` (THEORY §4)."""
    index = _leaf_nodes(formula)
    nodes = {id(n): n for n in _walk(formula)}

    @lru_cache(maxsize=None)
    def p(node_id: int, tau: int) -> float:
        node = nodes[node_id]
        if isinstance(node, (mtl.Predicate, mtl.InRegion)):
            return min(1.0, max(0.0, leaf_p(index[node_id], tau)))
        if isinstance(node, mtl.TrueF):
            return 1.0
        if isinstance(node, mtl.FalseF):
            return 0.0
        if isinstance(node, mtl.And):
            return float(eb.p_and(*(p(id(c), tau) for c in node.children)))
        if isinstance(node, mtl.Or):
            return float(eb.p_or(*(p(id(c), tau) for c in node.children)))
        window = range(tau + node.a, tau + node.b)
        if isinstance(node, mtl.Eventually):
            return float(eb.p_eventually([p(id(node.child), s) for s in window]))
        if isinstance(node, mtl.Always):
            return float(eb.p_globally([p(id(node.child), s) for s in window]))
        if isinstance(node, mtl.Until):
            return eb.p_until([p(id(node.left), s) for s in window], [p(id(node.right), s) for s in window])
        if isinstance(node, mtl.Release):
            # φ R ψ holds if every ψ(s) holds: a sufficient condition, so a valid lower bound
            return float(eb.p_globally([p(id(node.right), s) for s in window]))
        raise TypeError(f"not in negation normal form: {node}")

    return p(id(formula), t)


def max_depth(region: mtl.Region, negated: bool = False) -> float:
    """The largest depth any point can have in the region (inf where the set is unbounded)."""
    if isinstance(region, mtl.Box) and not negated:
        return float(min((h - l) / 2 for l, h in zip(region.lo, region.hi)))
    return float("inf")


def _walk(node: mtl.Formula):
    yield node
    for child in node.children:
        yield from _walk(child)
