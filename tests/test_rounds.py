"""Gossip rounds, matching exchanges and the increment-first order (docs/theory.md §12).

Known answers of the matching design, the schedules, ρ for R rounds and both orders; the round
machine of the lock-step core (order independence, both-or-neither exchanges, time-outs); and
the generated swarms, which certify their system task with their defaults."""

from __future__ import annotations


import numpy as np
import pytest

from dpmtl_core import agent_core, error_bound, gossip, privacy, scenario, sim
from dpmtl_core.estimation import own_filters
from dpmtl_core.agent_core import AgentCore, Timeouts
from dpmtl_core.setup import Setup
from dpmtl_core.messages import GossipReply, GossipRequest, Output
from dpmtl_core.swarm import SWARM_CONTRACTION, swarm

pytestmark = pytest.mark.core

C4 = np.array([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])


def _case(steps: int = 6, **changes) -> scenario.Scenario:
    return scenario.load("case_study").with_values(changes).with_run(steps=steps)


# ------------------------------------------------------------------------- the matching design


def test_the_c4_matching_design_halves_lambda2():
    d = gossip.optimal_matching(C4)
    assert d.classes == (((0, 1), (2, 3)), ((0, 3), (1, 2)))
    np.testing.assert_array_equal(d.pi, [0.5, 0.5])
    # W̄ = I − L/4 for the 4-cycle: eigenvalues 1, 1/2, 1/2, 0
    np.testing.assert_allclose(np.linalg.eigvalsh(d.W), [0.0, 0.5, 0.5, 1.0], atol=1e-12)
    assert d.lambda2 == pytest.approx(0.5, abs=1e-12)
    assert d.lambda2 < gossip.optimal_gossip(C4).lambda2 == pytest.approx(0.75)


@pytest.mark.parametrize("graph", ["ring", "grid"])
def test_a_matching_round_is_a_projection_and_its_moments_are_exact(graph):
    adj = swarm(8, graph, rows=2 if graph == "grid" else None).adjacency
    d = gossip.optimal_matching(adj)
    covered = sorted(e for m in d.classes for e in m)
    assert covered == sorted(zip(*np.nonzero(np.triu(adj))))          # every edge in one class
    second = np.zeros((8, 8))
    for c, m in enumerate(d.classes):
        assert len({a for e in m for a in e}) == 2 * len(m)                # disjoint pairs
        W = gossip.matching_matrix(8, m)
        np.testing.assert_array_equal(W @ W, W)                            # a projection ...
        np.testing.assert_array_equal(W, W.T)
        second += d.pi[c] * W.T @ W
    np.testing.assert_allclose(second, d.W, atol=1e-15)                    # ... so E[WᵀW] = E[W]
    assert abs(d.pi.sum() - 1) < 1e-12 and np.all(d.pi >= 0)


def test_the_matching_probabilities_beat_uniform_on_an_uneven_grid():
    adj = swarm(32, "grid", rows=4).adjacency
    d = gossip.optimal_matching(adj)
    uniform = gossip.matching_design(32, d.classes, np.full(len(d.classes), 1 / len(d.classes)))
    assert d.lambda2 < uniform.lambda2 - 1e-3      # 0.9688 against 0.9810: the long rows matter more


def test_the_schedules_are_prefixes_and_one_round_is_the_papers():
    one = gossip.GossipSchedule.from_seed(7, 4, 30)
    again = gossip.GossipSchedule.from_seed(7, 4, 30, rounds=1)
    np.testing.assert_array_equal(one.active_indices, again.active_indices)
    four = gossip.GossipSchedule.from_seed(7, 4, 30, rounds=4)
    short = gossip.GossipSchedule.from_seed(7, 4, 10, rounds=4)
    np.testing.assert_array_equal(four.active_indices[:10], short.active_indices)
    assert four.rounds == 4 and one.rounds == 1
    # step t round r draws the (tR + r)-th pair of the stream: round 0 of step 0 is the paper's step 0
    assert four.active(0, 0) == one.active(0)
    classes = gossip.matching_classes(7, [0.25, 0.75], 30, 4)
    np.testing.assert_array_equal(classes[:10], gossip.matching_classes(7, [0.25, 0.75], 10, 4))
    assert 0.6 < classes.mean() < 0.9                                      # P(class 1) = 0.75


# ------------------------------------------------------------------------------ ρ for R rounds


def test_rho_with_rounds_and_orders_has_the_closed_form():
    c = error_bound.BoundConstants(n=4, lambda2=0.75, a=1.0, b=1.0, u_max=1.0, s0_bound=10.0)
    G = np.full(6, 2.0)
    lam = np.sqrt(0.75) ** 3
    paper = error_bound.rho(6, 100.0, c, increment=G, rounds=3)
    first = error_bound.rho(6, 100.0, c, increment=G, rounds=3, order="increment-first")
    t = np.arange(7)
    geometric = 2.0 * (1 - lam**t) / (1 - lam)                             # Σ_{k=1}^t λ^{t−k} G
    np.testing.assert_allclose(paper, lam**t * 100 + geometric, rtol=1e-12)
    np.testing.assert_allclose(first, lam**t * 100 + lam * geometric, rtol=1e-12)
    # the paper order keeps the floor G whatever the mixing; increment-first does not
    fast = error_bound.BoundConstants(n=4, lambda2=1e-6, a=1.0, b=1.0, u_max=1.0, s0_bound=10.0)
    assert error_bound.rho(6, 0.0, fast, increment=G)[-1] == pytest.approx(2.0, rel=2e-3)
    assert error_bound.rho(6, 0.0, fast, increment=G, order="increment-first")[-1] < 0.01
    with pytest.raises(ValueError, match="rounds"):
        error_bound.rho(6, 1.0, c, rounds=0)
    with pytest.raises(ValueError, match="order"):
        error_bound.rho(6, 1.0, c, order="sideways")


def test_the_setup_bounds_with_the_rounds_lambda2():
    sc = _case(**{"graph.rounds": 4, "graph.exchange": "matching"})
    setup = Setup.of(sc)
    assert setup.round_lambda2 == pytest.approx(0.5) and setup.rounds == 4
    np.testing.assert_array_equal(setup.rho, error_bound.scenario_rho(sc, setup.matching.lambda2))
    np.testing.assert_allclose(setup.step_V, np.linalg.matrix_power(setup.matching.W, 4))
    assert Setup.from_wire(setup.to_wire(), sc).digest() == setup.digest()
    bad = setup.to_wire()
    bad["matching"]["pi"] = [0.7, 0.7]
    with pytest.raises(ValueError, match="matching: pi"):
        Setup.from_wire(bad, sc)


# -------------------------------------------------------------------------- the round machine


def _drive(sc, steps, rng=None, drop=None):
    """Run the cores like the simulator, delivering a step's messages in random order; ``drop``
    (message → bool) loses messages (their senders then time out)."""
    setup = Setup.of(sc)
    timeouts = Timeouts(10.0, 1.0, 0.0) if drop else None
    cores = {a.id: AgentCore(sc, a.id, setup, timeouts=timeouts) for a in sc.agents}
    records, now = [], 0.0
    _drive.sent = sent = []
    for _ in range(steps):
        pending = [m for i in cores for m in cores[i].start_step(now)]
        while True:
            while pending:
                m = pending.pop(0 if rng is None else int(rng.integers(len(pending))))
                if drop is not None and drop(m):
                    continue
                sent.append(m)
                for j in (sc.neighbours(m.sender) if isinstance(m, Output) else (m.target,)):
                    pending += cores[j].receive(m, now).messages
            if all(c.ready for c in cores.values()):
                break
            now += 1.5          # past every gossip deadline: the waiting agents give their rounds up
            pending = [m for c in cores.values() for m in c.on_deadline(now)]
        records += [cores[i].finish_step() for i in sorted(cores)]
    return records, cores


@pytest.mark.parametrize("changes", [
    {"graph.rounds": 3},
    {"graph.rounds": 3, "graph.exchange": "matching", "estimator.order": "increment-first"},
])
def test_round_records_do_not_depend_on_event_order_and_keep_the_sum(changes):
    sc = _case(**changes)
    reference = sim.simulate(sc)
    for seed in (1, 2):
        records, _ = _drive(sc, sc.steps, np.random.default_rng(seed))
        assert [r.comparable() for r in records] == [r.comparable() for r in reference.records]
    for t in range(sc.steps):   # Σ_i ζ_i[t] = Σ_i z_i[t]: averaging moves nothing in or out
        step = [r for r in reference.records if r.t == t]
        np.testing.assert_allclose(np.sum([r.zeta for r in step], axis=0), np.sum([r.estimate for r in step], axis=0),
                                   atol=1e-9)
    assert reference.messages["gossip"] > sc.steps      # more than one exchange per step


def test_an_exchange_averages_in_floats_with_the_bits_of_numpys_average():
    """The round machine averages ζ as tuples of Python floats (no arrays in a round); numpy's
    0.5 · (a + b) gives the same bits, over magnitudes from 1e-30 to 1e30 and both signs."""
    rng = np.random.default_rng(7)
    a, b = (rng.standard_normal((5000, 3)) * 10.0 ** rng.integers(-30, 31, (5000, 3)) for _ in range(2))
    want = 0.5 * (a + b)
    for x, y, w in zip(a, b, want):
        got = agent_core._average(tuple(x.tolist()), tuple(y.tolist()))
        assert type(got) is tuple and got == tuple(w.tolist())
    assert agent_core._average((1.0, 3.0), [2.0, -1.0]) == (1.5, 1.0)     # a list off the wire too
    with pytest.raises(ValueError):
        agent_core._average((1.0, 2.0), (1.0,))      # lengths differ: an error, as numpy's


def test_an_exchange_whose_reply_is_lost_is_taken_back_by_the_partner():
    sc = _case(**{"graph.rounds": 2, "graph.exchange": "matching", "steps": 3})
    lost = []

    def drop(m):   # lose the first reply of step 1: the asker never commits it
        if isinstance(m, GossipReply) and m.t == 1 and not lost:
            lost.append(m)
            return True
        return False

    records, cores = _drive(sc, 3, drop=drop)
    (reply,) = lost
    asker, partner = cores[reply.target], cores[reply.sender]
    events = [e for c in cores.values() for e in c.take_events()]
    assert any(e.kind == "gossip_failed" and e.agent == asker.id and e.t == 1 for e in events)
    assert any(e.kind == "exchange_undone" and e.agent == partner.id and e.t == 1
               and e.detail == {"partner": asker.id, "round": reply.round} for e in events)
    for t in range(3):          # both or neither: the sum of ζ stays the sum of z
        step = [r for r in records if r.t == t]
        np.testing.assert_allclose(np.sum([r.zeta for r in step], axis=0), np.sum([r.estimate for r in step], axis=0),
                                   atol=1e-9)


def test_requests_from_a_non_asker_or_for_a_round_already_over_are_refused():
    sc = _case(**{"graph.rounds": 2, "graph.exchange": "matching", "steps": 3})
    _, cores = _drive(sc, 2)
    classes = gossip.matching_classes(sc.seed, Setup.of(sc).matching.pi, sc.steps, 2)
    pairs = Setup.of(sc).matching.classes[int(classes[1, 0])]
    lo, hi = next((a + 1, b + 1) for a, b in pairs if 1 in (a + 1, b + 1))   # agent 1's round-0 pair at t = 1
    asker, answerer = min(lo, hi), max(lo, hi)
    late = cores[answerer].receive(GossipRequest(asker, answerer, 1, (0.0, 0.0), round=0))
    assert late.refusal == "gossip request for a round already over"
    wrong_way = cores[asker].receive(GossipRequest(answerer, asker, 1, (0.0, 0.0), round=0))
    assert wrong_way.refusal == "gossip request from an agent that is not this round's asker"
    assert cores[answerer].counts["rejected"] == 1 and cores[asker].counts["rejected"] == 1


@pytest.mark.parametrize("order", ["paper", "increment-first"])
def test_every_zeta_gossiped_between_rounds_is_reproduced_from_public_information(order):
    """The privacy boundary with rounds: agent 2's every gossiped ζ follows from its own noisy
    outputs (the public filter) and the ζ it received, without its private state."""
    sc = _case(steps=8, **{"graph.rounds": 3, "graph.exchange": "matching", "estimator.order": order})
    _drive(sc, sc.steps)
    sent = _drive.sent
    me, public_filter = 2, own_filters(sc, 2)[1]
    outputs = {m.t: np.array(m.y) for m in sent if isinstance(m, Output) and m.sender == me}
    zeta = z_prev = None
    checked = 0
    for t in range(sc.steps):
        z = public_filter.step(outputs[t])
        if t == 0:
            zeta, z_prev = z, z
            continue
        work = zeta + (z - z_prev) if order == "increment-first" else zeta.copy()
        mine = sorted((m for m in sent if m.t == t and isinstance(m, (GossipRequest, GossipReply))
                       and me in (m.sender, m.target)), key=lambda m: (m.round, isinstance(m, GossipReply)))
        for request, reply in zip(mine[::2], mine[1::2]):
            assert (request.round, request.sender, request.target) == (reply.round, reply.target, reply.sender)
            own, other = (request, reply) if request.sender == me else (reply, request)
            assert own.zeta == tuple(work)             # bit for bit
            work = 0.5 * (work + np.array(other.zeta))
            checked += 1
        zeta, z_prev = (work if order == "increment-first" else work + (z - z_prev)), z
    assert checked >= sc.steps      # agent 2 took part in at least one exchange a step on average
    words = privacy.report(sc)["run"]
    assert "post-processing" in words and "exchanged between the 3 gossip rounds" in words


# ------------------------------------------------------------------------------- the swarms


@pytest.mark.slow
@pytest.mark.parametrize("n, graph, rows", [(8, "ring", None), (8, "grid", 2)])
def test_a_generated_swarm_certifies_with_its_defaults(n, graph, rows):
    sc = swarm(n, graph, rows=rows, steps=44)
    assert (sc.exchange, sc.order) == ("matching", "increment-first")
    lam2 = Setup.of(sc).round_lambda2
    assert np.sqrt(lam2) ** sc.rounds <= SWARM_CONTRACTION < np.sqrt(lam2) ** (sc.rounds - 1)
    res = sim.simulate(sc)
    s = res.summary
    assert s["certified_from_step"] is not None and s["certified_from_step"] <= 40
    assert all(v["satisfied"] for v in s["agent_spec"].values()) and s["system_spec"]["satisfied"]
    # the paper's gossip certifies nothing on the same swarm
    paper = sim.simulate(swarm(n, graph, rows=rows, steps=12, rounds=1, exchange="pairwise", order="paper"))
    assert paper.summary["certified_from_step"] is None


def test_small_swarms_keep_the_papers_gossip():
    sc = swarm(4, "ring")
    assert (sc.rounds, sc.exchange, sc.order) == (1, "pairwise", "paper")
