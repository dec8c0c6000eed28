"""The Diff-MILP controller: known answers, build-once-and-update equals rebuild, fallbacks, certificate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dpmtl_core import scenario
from dpmtl_core.agent_core import Setup
from dpmtl_core.controller import Controller, reach_bounds

pytestmark = pytest.mark.core


def _one_agent(formula: str, initial=(-1.0, -1.0), u_max=2.0, regions=None, steps=40, **controller):
    """A scenario of two agents (the smallest connected graph) where agent 1 carries the test formula."""
    regions = regions or {"Q3": {"lo": [-math.inf, -math.inf], "hi": [0.0, 0.0]}}
    data = {
        "scenario": {"name": "controller-test"},
        "run": {"steps": steps, "seed": 3},
        "environment": {"dim": 2, "bound": 100.0},
        "regions": regions,
        "graph": {"edges": [[1, 2]], "gossip": "uniform"},
        "system": {"formula": "true"},
        "defaults": {"a": 0.1, "b": 0.1, "c": 0.1, "u_max": u_max, "epsilon": 1.0, "delta": 0.1},
        "agents": [{"id": 1, "initial": list(initial), "formula": formula},
                   {"id": 2, "initial": [1.0, 1.0], "formula": "true"}],
        "controller": {"horizon": 15, "others": "zero", **controller},
    }
    return scenario.from_mapping(data, "controller-test")


def _steps(c: Controller, sc, n_steps: int):
    s = np.array(sc.agents[0].initial)
    s_hat = np.array([a.initial for a in sc.agents])
    plans = []
    for t in range(n_steps):
        plan = c.make_step(t, s, s_hat, s_hat)
        plans.append(plan)
        s = sc.agents[0].a * s + sc.agents[0].b * plan.u
        s_hat[0] = s
    return plans


def test_quadrant_minimum_energy_steady_state():
    """THEORY §10: staying in Q̃3 with r_min = 0.1 costs u = (−0.9, −0.9) at s = (−0.1, −0.1);
    the tangent-cut cost of one stage is 2 · 0.809375 with 33 cut points on [−2, 2]."""
    sc = _one_agent("G[0,15) in(Q3)")
    setup = Setup.of(sc)
    c = Controller(sc, 1, setup.design.V, setup.rho)
    plans = _steps(c, sc, 6)
    last = plans[-1]
    np.testing.assert_allclose(last.u, [-0.9, -0.9], atol=0.07)     # within one cut spacing
    np.testing.assert_allclose(last.states[5], [-0.1, -0.1], atol=1e-6)
    # samples s[1..28] are constrained (starts j <= 14, windows of 15); u[28], u[29] are free, so 0
    assert last.objective == pytest.approx(28 * 2 * 0.809375, abs=1e-9)
    assert all(p.status == "optimal" and p.fallback is None for p in plans)
    assert last.robustness == pytest.approx(0.1, abs=1e-6)


def test_update_in_place_equals_rebuild():
    sc = scenario.load("case_study")
    setup = Setup.of(sc)
    kept = Controller(sc, 3, setup.design.V, setup.rho)
    s = np.array(sc.agents[2].initial)
    s_hat = np.array([a.initial for a in sc.agents])
    zeta = s_hat + np.array([[1.0, -2.0], [0.5, 0.5], [0.0, 0.0], [-3.0, 1.0]])
    for t in range(3):
        fresh = Controller(sc, 3, setup.design.V, setup.rho)
        fresh.history = list(kept.history)
        fresh.previous = kept.previous
        a, b = kept.make_step(t, s, s_hat, zeta), fresh.make_step(t, s, s_hat, zeta)
        np.testing.assert_array_equal(a.inputs, b.inputs)
        assert a.objective == b.objective and a.status == b.status
        s = 0.1 * s + 0.1 * a.u
        s_hat[2] = s


def test_infeasible_task_falls_back_to_default_then_shifted_plan():
    # x >= 50 within the horizon is out of reach from x = 0 with |u| <= 2 and a = b = 0.1
    sc = _one_agent("F[0,15) x >= 50", initial=(0.0, 0.0), regions={})
    setup = Setup.of(sc)
    c = Controller(sc, 1, setup.design.V, setup.rho)
    first = c.make_step(0, np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)))
    assert first.fallback is not None and "safe default" in first.fallback
    assert first.status == "infeasible"
    np.testing.assert_array_equal(first.u, [0.0, 0.0])


def test_shifted_previous_plan_after_a_feasible_step():
    sc = _one_agent("G[0,15) in(Q3)")
    setup = Setup.of(sc)
    c = Controller(sc, 1, setup.design.V, setup.rho)
    good = c.make_step(0, np.array([-1.0, -1.0]), np.array([[-1.0, -1.0], [1.0, 1.0]]), np.zeros((2, 2)))
    assert good.fallback is None
    # a state outside Q3 makes G[0,15) in(Q3) infeasible at once: the shifted plan is applied
    bad = c.make_step(1, np.array([5.0, 5.0]), np.array([[5.0, 5.0], [1.0, 1.0]]), np.zeros((2, 2)))
    assert bad.fallback is not None and "shifted previous plan" in bad.fallback
    np.testing.assert_array_equal(bad.u, good.inputs[1])


def test_reach_bounds_contain_every_trajectory():
    rng = np.random.default_rng(0)
    bounds = reach_bounds(100.0, 0.1, 0.1, 2.0, 30)
    for _ in range(200):
        s = rng.uniform(-100, 100)
        for k in range(30):
            s = 0.1 * s + 0.1 * rng.uniform(-2, 2)
            assert abs(s) <= bounds[k + 1] + 1e-12
    np.testing.assert_allclose(bounds[:3], [100.0, 10.2, 1.22])


def test_certificate_is_recorded_only_once_reachable():
    """Case study, sound bound: uncertified at t = 0, certified once the margin fits in R2."""
    sc = scenario.load("case_study")
    setup = Setup.of(sc)
    c = Controller(sc, 1, setup.design.V, setup.rho)
    s_hat = np.array([a.initial for a in sc.agents]) * 0.0
    early = c.make_step(0, np.array([-0.1, -0.1]), s_hat, s_hat)
    assert not early.certified and early.confidence < sc.gamma_min
    late = Controller(sc, 1, setup.design.V, setup.rho).make_step(40, np.array([-0.1, -0.1]), s_hat, s_hat)
    assert late.certified and late.confidence >= sc.gamma_min
