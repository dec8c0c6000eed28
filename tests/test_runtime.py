"""The Zenoh runtime end to end: an in-process router and recorder, real agent processes.

Every agent is its own OS process (``python -m agents ...`` through ``subprocess``, never fork).
Tests wait on the recorder, on queues and on process exit, each with a time-out; nothing sleeps
to wait for an event. The main check (docs/design.md D1): for the same scenario and seed the records of
a run over Zenoh are those of the in-process simulator, record for record.
"""

from __future__ import annotations

import json
import queue
import re
import struct
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.protocol import KeyKind
from agents.recorder import Recorder
from agents.runlog import SUMMARY_FILE, read_run
from agents.agent import HEAVY_MODULES
from agents.launcher import agent_command
from dpmtl_core import scenario, sim
from dpmtl_core.setup import Setup
from dpmtl_core.estimation import ConsensusInput, PublicModel, consensus_update
from dpmtl_core.messages import Event, Output, StepRecord

REPO = Path(__file__).resolve().parent.parent
#: Upper bound on one whole run over Zenoh (start-up of four processes included).
RUN_TIMEOUT_S = 240.0
EXIT_TIMEOUT_S = 30.0
CASE_STEPS = 15        # the shortest case-study run: steps >= H = 15
CENTROID_STEPS = 15    # likewise (H = 15)


# ------------------------------------------------------------------------------------ helpers

@dataclass
class Observer:
    """A plain client of the router: what anyone who can connect sees of a run.

    It subscribes to ``dpmtl/<run>/**`` (every publication of the run) and declares a queryable on
    ``agent/*/gossip`` that answers nothing: it receives every gossip request, as any client can in
    the default profile. Its own thread finalizes the queries (no Zenoh calls in callbacks).
    """

    endpoint: str
    run_id: str
    samples: list[tuple[str, bytes, zenoh.SampleKind]] = field(default_factory=list)
    requests: list[tuple[str, bytes]] = field(default_factory=list)

    def __enter__(self) -> "Observer":
        self._queries: queue.Queue = queue.Queue()
        self._session = zenoh.open(zenoh_io.client_config(self.endpoint))
        self._session.declare_subscriber(
            f"{P.ROOT}/{self.run_id}/**",
            lambda s: self.samples.append((str(s.key_expr), s.payload.to_bytes(), s.kind)))
        self._session.declare_queryable(P.agent_wildcard(self.run_id, KeyKind.GOSSIP), self._queries.put)
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()
        return self

    def _drain(self) -> None:
        while (query := self._queries.get()) is not None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self.requests.append((str(query.key_expr), payload))
            query.drop()  # no reply: the requester's get ends with the real agent's reply only

    def __exit__(self, *exc: object) -> None:
        self._session.close()
        self._queries.put(None)
        self._thread.join(EXIT_TIMEOUT_S)


class ZenohRun:
    """One run over Zenoh: the recorder in this process, one process per agent in ``agents``.

    ``start()`` launches everything; ``finish()`` waits for the recorder and the processes (with
    time-outs), kills what is left, closes the recorder and returns ``self`` with ``records``,
    ``summary``, ``codes`` (exit statuses, in ``agents`` order) and ``logs`` (each agent's output).
    """

    def __init__(self, endpoint: str, sc: scenario.Scenario, scenario_arg: str, run_id: str, tmp: Path, *,
                 observe: bool = False, agents: list[int] | None = None, extra: tuple[str, ...] = (),
                 on_step=None) -> None:
        self.endpoint, self.scenario, self.scenario_arg, self.run_id = endpoint, sc, scenario_arg, run_id
        self.tmp, self.run_dir = tmp, tmp / run_id
        self.agents = list(range(1, sc.n + 1)) if agents is None else agents
        self.extra, self.on_step = extra, on_step
        self.observer = Observer(endpoint, run_id) if observe else None
        self.steps_reported: list[int] = []
        self.procs: dict[int, subprocess.Popen] = {}

    def _step(self, t: int, records: list[StepRecord]) -> None:
        self.steps_reported.append(t)
        if self.on_step is not None:
            self.on_step(t, records)

    def start(self) -> "ZenohRun":
        if self.observer is not None:
            self.observer.__enter__()
        self.recorder = Recorder(self.scenario, self.run_id, self.endpoint, self.run_dir, on_step=self._step).start()
        for i in self.agents:
            with open(self.tmp / f"{self.run_id}-agent{i}.log", "w") as out:
                self.procs[i] = subprocess.Popen(
                    agent_command(i, self.scenario_arg, self.run_id, self.endpoint, self.scenario.steps,
                                  self.scenario.seed) + list(self.extra),
                    cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        for i in set(range(1, self.scenario.n + 1)) - set(self.agents):
            self.recorder.agent_exited(i)  # never started: the recorder must not wait for it
        return self

    def finish(self, timeout: float = RUN_TIMEOUT_S) -> "ZenohRun":
        try:
            self.finished = self.recorder.wait(timeout)
            self.codes = [self.procs[i].wait(EXIT_TIMEOUT_S) for i in self.agents]
            # as the launcher does: the last record and end of an agent that exited 0 may come after
            # the recorder counted it gone (its token's deletion overtook them)
            self.recorder.wait_for_ends([i for i, code in zip(self.agents, self.codes) if code == 0])
        finally:
            for p in self.procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()
            self.summary = self.recorder.close()
            if self.observer is not None:
                self.observer.__exit__()
        self.records = self.recorder.records
        self.logs = {i: (self.tmp / f"{self.run_id}-agent{i}.log").read_text() for i in self.agents}
        return self

    def assert_clean(self) -> None:
        detail = "\n".join(f"--- agent {i}\n{text[-3000:]}" for i, text in self.logs.items())
        assert self.finished, f"the run did not finish; logs:\n{detail}"
        assert self.codes == [0] * len(self.codes), f"exit codes {self.codes}; logs:\n{detail}"


def run_over_zenoh(endpoint: str, sc: scenario.Scenario, scenario_arg: str, run_id: str, tmp: Path,
                   **kw) -> ZenohRun:
    return ZenohRun(endpoint, sc, scenario_arg, run_id, tmp, **kw).start().finish()


def canonical(records: list[StepRecord]) -> list[str]:
    """Comparable records as JSON text (NaN objectives compare equal as text)."""
    return [json.dumps(r.comparable(), sort_keys=True) for r in records]


def assert_same_records(net: list[StepRecord], inproc: list[StepRecord]) -> None:
    a, b = canonical(net), canonical(inproc)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x == y, f"zenoh record differs from the simulator's:\n  zenoh {x}\n  sim   {y}"


# ------------------------------------------------------------------ the case study over Zenoh

@pytest.fixture(scope="module")
def case_study() -> scenario.Scenario:
    return scenario.load("case_study").with_run(steps=CASE_STEPS)


@pytest.fixture(scope="module")
def case_net(router, case_study, tmp_path_factory) -> ZenohRun:
    """The case study over Zenoh, watched by an :class:`Observer` (its silent gossip queryable takes
    part in every exchange, as a curious client may in the default profile). The observer is up
    before the recorder, and agents start only once the recorder is: a message it missed would
    fail the wire tests, never pass them."""
    run = run_over_zenoh(router, case_study, "case_study", "case-net", tmp_path_factory.mktemp("case"), observe=True)
    run.assert_clean()
    return run


@pytest.fixture(scope="module")
def case_setup(case_study) -> Setup:
    return Setup.of(case_study)


@pytest.fixture(scope="module")
def case_sim(case_study, case_setup) -> sim.RunResult:
    return sim.simulate(case_study, setup=case_setup)


@pytest.mark.zenoh
@pytest.mark.slow
def test_case_study_over_zenoh_gives_the_simulators_records(case_net, case_sim):
    assert_same_records(case_net.records, case_sim.records)
    assert case_net.steps_reported == list(range(CASE_STEPS))  # on_step once per step, in order
    assert case_net.summary["messages"] == case_sim.summary["messages"]
    assert case_net.summary["messages"]["published"] == 4 * CASE_STEPS
    for key in ("steps", "agent_spec", "system_spec", "estimation_error", "certified_steps", "fallbacks"):
        assert case_net.summary[key] == case_sim.summary[key], key
    assert case_net.summary["recorder"]["agents_finished"] == [1, 2, 3, 4]
    # the run directory: log (complete, same records), resolved scenario, summary
    log = read_run(case_net.run_dir)
    assert not log.truncated and log.header["transport"] == "zenoh" and log.header["seed"] == case_net.scenario.seed
    assert canonical(sorted(log.records, key=lambda r: (r.t, r.agent))) == canonical(case_net.records)
    kinds = [e.kind for e in log.events]
    assert kinds.count("start") == 4 and kinds.count("end") == 4 and "bad_message" not in kinds
    assert json.loads((case_net.run_dir / SUMMARY_FILE).read_text()) == json.loads(
        json.dumps(case_net.summary, allow_nan=False))


@pytest.mark.zenoh
@pytest.mark.slow
def test_every_agent_runs_with_the_launchers_setup_bit_for_bit(case_net, case_setup):
    """The recorder (here: in the test's process, as in the launcher's) computed the setup once
    and served it; the header holds its P and V exactly, and every agent says (in its start
    event) that it used the served setup, whose digest over P, V, λ2 and ρ is the header's."""
    header = read_run(case_net.run_dir).header["setup"]
    assert header["source"] == "served by the recorder"
    assert header["V"] == case_setup.design.V.tolist() and header["P"] == case_setup.design.P.tolist()
    assert header["lambda2"] == case_setup.design.lambda2 and header["digest"] == case_setup.digest()
    starts = {e.agent: e.detail for e in read_run(case_net.run_dir).events if e.kind == "start"}
    assert sorted(starts) == [1, 2, 3, 4]
    for agent, detail in starts.items():
        assert detail["setup"] == "served" and detail["setup_digest"] == case_setup.digest(), (agent, detail)


@pytest.mark.slow
def test_an_agent_process_imports_nothing_a_step_does_not_need(case_net):
    """Handed its setup, an agent of the case study never imports cvxpy, scipy (any part of it)
    or matplotlib: each start event lists those of HEAVY_MODULES the process had imported when
    it was ready for step 0."""
    starts = [e.detail for e in read_run(case_net.run_dir).events if e.kind == "start"]
    assert len(starts) == 4 and all(set(d["heavy_imports"]) <= set(HEAVY_MODULES) for d in starts)
    loaded = set().union(*(d["heavy_imports"] for d in starts))
    assert loaded == set(), starts


@pytest.mark.slow
def test_centroid_goal_over_zenoh_gives_the_simulators_records_despite_bad_messages(router, tmp_path):
    """The cooperative scenario (optimal gossip from the SDP, served by the recorder), while a
    rogue client sends agent 2 an output forged under agent 1's key and a garbage gossip request:
    agent 2 drops both with a logged reason and a count, and the records do not change."""
    sc = scenario.load("centroid_goal").with_run(steps=CENTROID_STEPS)
    run_id = "centroid-net"
    ctx = P.ProtocolContext.for_scenario(sc)
    rogue = zenoh.open(zenoh_io.client_config(router))
    try:
        up: queue.Queue = queue.Queue()
        rogue.liveliness().declare_subscriber(P.alive_key(run_id, 2), lambda s: up.put(s.kind), history=True)
        run = ZenohRun(router, sc, "centroid_goal", run_id, tmp_path).start()
        try:
            assert up.get(timeout=RUN_TIMEOUT_S) == zenoh.SampleKind.PUT  # agent 2 has declared everything
            forged = Output(sender=3, t=0, y=(0.0, 0.0), partner=None)
            rogue.put(P.output_key(run_id, 1), P.encode(forged, ctx))
            answers: queue.Queue = queue.Queue()
            rogue.get(P.gossip_key(run_id, 2), answers.put, payload=b"\xc1 not msgpack", timeout=RUN_TIMEOUT_S)
            answer = answers.get(timeout=RUN_TIMEOUT_S)
            assert answer.ok is None and answer.err is not None  # refused, at once, with a reason
            assert b"msgpack" in answer.err.payload.to_bytes()
        finally:
            run.finish()
    finally:
        rogue.close()
    run.assert_clean()
    inproc = sim.simulate(sc)
    assert_same_records(run.records, inproc.records)
    for key in ("published", "gossip"):
        assert run.summary["messages"][key] == inproc.summary["messages"][key]
    bad = [e for e in read_run(run.run_dir).events if e.kind == "bad_message"]
    assert {(e.agent, e.detail["kind"]) for e in bad if e.agent == 2} == {(2, "output"), (2, "gossip_request")}
    assert run.summary["messages"]["rejected"] == len(bad)
    assert "does not match key agent 1" in run.logs[2] and "not a valid msgpack payload" in run.logs[2]


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.parametrize("changes", [
    {"graph.rounds": 3},
    {"graph.rounds": 80, "graph.exchange": "matching", "estimator.order": "increment-first"},
], ids=["pairwise-3", "matching-80-increment-first"])
def test_gossip_rounds_over_zenoh_give_the_simulators_records(router, tmp_path, changes):
    """Each round is one query and one reply per pair inside the step (docs/theory.md §12); the
    agents load the scenario from a file, as remote agents of a ``--set`` run do. 80 rounds: an
    output names a partner per round, more entries than any other array on the wire (the
    generated swarms of more than 8 agents ask for 98 to 3,400)."""
    sc = scenario.load("case_study").with_values(changes).with_run(steps=CASE_STEPS)
    path = tmp_path / "rounds.json"
    path.write_text(json.dumps(sc.resolved()), encoding="utf-8")
    run = run_over_zenoh(router, sc, str(path), "rounds-net", tmp_path)
    run.assert_clean()
    inproc = sim.simulate(sc)
    assert_same_records(run.records, inproc.records)
    assert run.summary["messages"] == inproc.summary["messages"]
    assert inproc.summary["messages"]["gossip"] > 2 * CASE_STEPS          # several exchanges a step


# --------------------------------------------------------------------- what the wire carries

@pytest.mark.zenoh
@pytest.mark.slow
def test_the_wire_carries_only_protocol_keys_and_noisy_outputs(case_net):
    sc, run_id = case_net.scenario, "case-net"
    ctx = P.ProtocolContext.for_scenario(sc)
    seen = case_net.observer.samples
    kinds = {P.parse_key(run_id, key)[0] for key, _, _ in seen}
    # Default profile: the truth stream is visible to any client (the secure profile's ACL
    # restricts it to the recorder); gossip travels as queries, which a subscriber does not see.
    assert kinds == {KeyKind.OUTPUT, KeyKind.TRUTH}
    assert all(kind == zenoh.SampleKind.PUT for _, _, kind in seen)
    truth = {(r.t, r.agent): r for r in case_net.records}
    outputs = {}
    for key, payload, _ in seen:
        kind, agent = P.parse_key(run_id, key)
        if kind is not KeyKind.OUTPUT:
            continue
        out = P.LOCKSTEP.decode_output(agent, payload, ctx)  # every y payload passes the validator
        assert (out.t, agent) not in outputs
        outputs[(out.t, agent)] = out
        record = truth[(out.t, agent)]
        c = sc.agents[agent - 1].c
        y, s = np.array(out.y), np.array(record.s)
        assert out.y == record.y
        assert np.all(y != s) and np.all(y != c * s), f"agent {agent} published its state at t={out.t}"
        for secret in (*record.s, *(c * s)):  # not even hidden in the payload's bytes
            assert struct.pack(">d", float(secret)) not in payload
    assert set(outputs) == set(truth)  # one output per agent per step, all seen


# ------------------------------------------------------------------ privacy boundary (D3)

def replay_zeta(sc: scenario.Scenario, outputs: dict[tuple[int, int], Output | StepRecord],
                pairs: dict[int, tuple[int, int]], steps: int) -> dict[tuple[int, int], np.ndarray]:
    """Every agent's ζ[t] from public information only: the scenario's public model, the noisy
    outputs ỹ[t] and the committed exchanges (t -> (active, partner))."""
    model = PublicModel.from_scenario(sc)
    inputs = {k: ConsensusInput("public", model.a[k - 1], model.b[k - 1], model.c[k - 1], model.sigma2[k - 1],
                                model.q[k - 1], np.zeros(sc.dim), sc.prior_variance)
              for k in range(1, sc.n + 1)}
    zeta: dict[tuple[int, int], np.ndarray] = {}
    z_prev: dict[int, np.ndarray] = {}
    for t in range(steps):
        pair = pairs.get(t)
        for k in range(1, sc.n + 1):
            z = inputs[k].step(np.array(outputs[(t, k)].y))
            if t == 0:
                zeta[(t, k)] = z
            else:
                other = None if pair is None or k not in pair else pair[1] if k == pair[0] else pair[0]
                zeta[(t, k)] = consensus_update(zeta[(t - 1, k)], None if other is None else zeta[(t - 1, other)],
                                                z, z_prev[k])
            z_prev[k] = z
    return zeta


@pytest.mark.zenoh
@pytest.mark.slow
def test_public_zeta_is_reproduced_from_the_wire_alone(case_net):
    """D3 on real traffic: ỹ and the partner fields seen on the wire are all a replay needs to
    reproduce every ζ an agent computed, hence every ζ it sent (ζ_i[t−1] goes out in the exchange
    of step t, in the request or in the reply). Agent i's ζ depends only on its own ỹ_i and on the
    ζ's its partners sent it, which are replayed the same way, so the replay runs all agents side
    by side. The requests a third-party queryable received on the wire are checked against it too
    (replies go to the requester only)."""
    sc, run_id = case_net.scenario, "case-net"
    ctx = P.ProtocolContext.for_scenario(sc)
    outputs: dict[tuple[int, int], Output] = {}
    for key, payload, _ in case_net.observer.samples:
        kind, agent = P.parse_key(run_id, key)
        if kind is KeyKind.OUTPUT:
            out = P.LOCKSTEP.decode_output(agent, payload, ctx)
            outputs[(out.t, out.sender)] = out
    pairs = {o.t: (o.sender, o.partner) for o in outputs.values() if o.partner is not None}
    assert len(pairs) == case_net.summary["messages"]["gossip"] == CASE_STEPS - 1  # every exchange completed
    zeta = replay_zeta(sc, outputs, pairs, CASE_STEPS)
    # every ζ the agents computed (each is sent in the next exchange it takes part in) ...
    for r in case_net.records:
        assert np.array_equal(zeta[(r.t, r.agent)], np.array(r.zeta)), f"agent {r.agent} t={r.t}"
    # ... and every ζ actually seen in a gossip request on the wire: ζ_sender[t-1]
    requests = []
    for key, payload in case_net.observer.requests:
        kind, target = P.parse_key(run_id, key)
        assert kind is KeyKind.GOSSIP
        requests.append(P.LOCKSTEP.decode_request(target, payload, ctx))
    assert {(q.t, q.sender, q.target) for q in requests} == {(t, a, l) for t, (a, l) in pairs.items()}
    for q in requests:
        assert np.array_equal(zeta[(q.t - 1, q.sender)], np.array(q.zeta))
    # the replies carried ζ_partner[t-1]: reproduced above as the partner's record at t-1


class _Enough(Exception):
    pass


def simulate_prefix(sc: scenario.Scenario, steps: int) -> list[StepRecord]:
    """The first ``steps`` records of the simulator (it stops there)."""
    records: list[StepRecord] = []

    def on_step(t: int, step: list[StepRecord]) -> None:
        records.extend(step)
        if t + 1 >= steps:
            raise _Enough

    with pytest.raises(_Enough):
        sim.simulate(sc, on_step=on_step)
    return records


@pytest.mark.core
def test_true_state_zeta_is_not_reproducible_from_public_information(case_study):
    """In the paper's "true-state" mode the same replay fails: ζ carries the private state.
    (The replay is exact in public mode: see the test above, on real traffic.)"""
    raw = case_study.resolved()
    raw["estimator"]["consensus_input"] = "true-state"
    sc = scenario.from_mapping(raw, "case_study (true-state)")
    steps = 3
    records = {(r.t, r.agent): r for r in simulate_prefix(sc, steps)}
    pairs = {r.t: (r.agent, r.partner) for r in records.values() if r.partner is not None and r.agent == r.active}
    zeta = replay_zeta(sc, records, pairs, steps)
    for t in range(steps):
        worst = max(float(np.max(np.abs(zeta[(t, a)] - np.array(records[(t, a)].zeta)))) for a in range(1, sc.n + 1))
        assert worst > 1e-3, f"true-state ζ at t={t} replayed from public data to within {worst}"


# --------------------------------------------------------------------------------- faults

@pytest.mark.zenoh
@pytest.mark.slow
def test_a_missing_neighbour_times_out_at_the_start_and_the_run_goes_on(router, tmp_path):
    """Barrier time-out rule: agent 4 never comes; its neighbours (1 and 3) publish a
    barrier_timeout event naming it after --barrier-timeout seconds, drop it, and finish."""
    sc = scenario.load("centroid_goal").with_run(steps=CENTROID_STEPS)
    run = run_over_zenoh(router, sc, "centroid_goal", "missing-4", tmp_path, agents=[1, 2, 3],
                         extra=("--barrier-timeout", "3"))
    run.assert_clean()
    assert len(run.records) == 3 * CENTROID_STEPS and {r.agent for r in run.records} == {1, 2, 3}
    log = read_run(run.run_dir)
    timeouts = {e.agent: e for e in log.events if e.kind == "barrier_timeout"}
    assert set(timeouts) == set(sc.neighbours(4)) == {1, 3}
    assert all(e.t == 0 and e.detail["missing"] == [4] for e in timeouts.values())
    lost = {(e.agent, e.detail["neighbour"]) for e in log.events if e.kind == "neighbour_lost"}
    assert lost == {(1, 4), (3, 4)}
    assert all(r.partner != 4 for r in run.records)  # never chosen as a partner
    assert run.summary["recorder"]["agents_gone"] == [4]


# ---------------------------------------------------------------------- the setup handed out

class PoseAsRecorder:
    """A plain client posing as a run's recorder: it holds ``recorder/alive``, answers every query
    on the ``setup`` key with ``payload`` (from its own thread, never a callback), and collects
    the events of the truth stream in arrival order."""

    def __init__(self, endpoint: str, run_id: str, sc: scenario.Scenario, payload: bytes) -> None:
        self.endpoint, self.run_id, self.payload = endpoint, run_id, payload
        self.ctx = P.ProtocolContext.for_scenario(sc)
        self.truth: queue.Queue = queue.Queue()
        self.seen: list[Event] = []

    def __enter__(self) -> "PoseAsRecorder":
        self._queries: queue.Queue = queue.Queue()
        self._session = zenoh.open(zenoh_io.client_config(self.endpoint))
        self._session.declare_subscriber(P.agent_wildcard(self.run_id, KeyKind.TRUTH),
                                         lambda s: self.truth.put((str(s.key_expr), s.payload.to_bytes())))
        self._session.declare_queryable(P.setup_key(self.run_id), self._queries.put)
        self._thread = threading.Thread(target=self._answer, daemon=True)
        self._thread.start()
        self._token = self._session.liveliness().declare_token(P.recorder_alive_key(self.run_id))
        return self

    def _answer(self) -> None:
        while (query := self._queries.get()) is not None:
            try:
                query.reply(P.setup_key(self.run_id), self.payload)
            finally:
                query.drop()

    def event(self, kind: str, timeout: float = RUN_TIMEOUT_S) -> Event:
        """The first event of ``kind`` (waiting for it if it has not come yet)."""
        while not any(e.kind == kind for e in self.seen):
            key, payload = self.truth.get(timeout=timeout)
            item = P.decode_truth(P.parse_key(self.run_id, key)[1], payload, self.ctx)
            if isinstance(item, Event):
                self.seen.append(item)
        return next(e for e in self.seen if e.kind == kind)

    def __exit__(self, *exc: object) -> None:
        self._session.close()
        self._queries.put(None)
        self._thread.join(EXIT_TIMEOUT_S)


def run_alone(endpoint: str, run_id: str, sc: scenario.Scenario, tmp: Path, *extra: str) -> subprocess.Popen:
    """Agent 1 of ``sc`` by itself: its neighbours never come, so it starts after 2 s without them."""
    out = open(tmp / f"{run_id}-agent1.log", "w")
    return subprocess.Popen(agent_command(1, "case_study", run_id, endpoint, sc.steps, sc.seed)
                            + ["--barrier-timeout", "2", *extra],
                            cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def short_case():
    sc = scenario.load("case_study").with_run(steps=2)
    return sc, Setup.of(sc)


@pytest.mark.slow
def test_a_malformed_served_setup_is_rejected_with_its_reason_and_the_agent_goes_on(router, tmp_path, short_case):
    sc, setup = short_case
    bad = {"kind": "setup", **setup.to_wire()}
    bad["P"][0][1] += 0.25
    with PoseAsRecorder(router, "bad-setup", sc, msgpack.packb(bad)) as rec:
        proc = run_alone(router, "bad-setup", sc, tmp_path)
        try:
            rejected, start, end = rec.event("bad_message"), rec.event("start"), rec.event("end")
            code = proc.wait(EXIT_TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    log = (tmp_path / "bad-setup-agent1.log").read_text()
    assert code == 0, log
    assert rejected.detail["kind"] == "setup" and rejected.detail["key"] == P.setup_key("bad-setup")
    assert rejected.detail["reason"] == "setup: P: row 0 (agent 1) sums to 1.25, not 1"
    assert "rejected a served setup: setup: P: row 0 (agent 1) sums to 1.25" in log
    assert start.detail["setup"] == "computed (the served setup was rejected)"
    assert start.detail["setup_digest"] == setup.digest()  # computed here, on the same machine
    assert end.detail["rejected"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("served", ["the same", "off by 1e-9"])
def test_an_agent_that_computes_its_setup_checks_it_against_the_served_one(router, tmp_path, short_case, served):
    """``--setup compute``: the agent computes its own and compares it with the served one. Equal
    (this machine's own setup): it runs, and says so; ρ off by a relative 1e-9: it stops at once
    with status 1, naming the first entry that differs."""
    import dataclasses

    sc, setup = short_case
    run_id = "compute-" + served.split()[0]
    offer = setup if served == "the same" else dataclasses.replace(setup, rho=setup.rho * (1 + 1e-9))
    with PoseAsRecorder(router, run_id, sc, P.encode_setup(offer)) as rec:
        proc = run_alone(router, run_id, sc, tmp_path, "--setup", "compute")
        try:
            if served == "the same":
                start = rec.event("start")
            code = proc.wait(RUN_TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    log = (tmp_path / f"{run_id}-agent1.log").read_text()
    if served == "the same":
        assert code == 0, log
        assert start.detail["setup"] == "computed, agrees with the served one"
        assert start.detail["setup_digest"] == setup.digest()
    else:
        assert code == 1, log
        assert re.search(r"the setup computed here disagrees with the served one: rho\[\d+, \d\] = ", log), log
        assert "> 1e-12" in log and rec.seen == []  # it never started


# ------------------------------------------------------------------------------ the CLI

def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.zenoh
def test_bad_scenario_exits_non_zero_with_one_line_before_opening_zenoh(tmp_path):
    # No router listens on this port: an agent that opened Zenoh would fail later, with status 1
    # and another message.
    nowhere = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    missing = tmp_path / "no-such-scenario.toml"
    done = run_cli("--id", "1", "--scenario", str(missing), "--run-id", "r1", "--connect", nowhere)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no-such-scenario.toml" in lines[0] and "error" in lines[0], done.stderr

    bad = tmp_path / "bad.toml"
    bad.write_text((Path(scenario.__file__).parent / "scenarios" / "case_study.toml").read_text()
                   .replace("[run]", "[run]\nsteeps = 3", 1))
    done = run_cli("--id", "1", "--scenario", str(bad), "--run-id", "r1", "--connect", nowhere)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "steeps" in lines[0], done.stderr


@pytest.mark.zenoh
def test_bad_arguments_exit_with_status_2_and_one_line():
    nowhere = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    for args, words in [
        (["--id", "9", "--scenario", "case_study", "--run-id", "r", "--connect", nowhere], "agents 1..4"),
        (["--id", "1", "--scenario", "case_study", "--run-id", "a/b", "--connect", nowhere], "run id"),
        (["--id", "1", "--scenario", "case_study", "--run-id", "r", "--connect", nowhere, "--barrier-timeout", "0"],
         "barrier-timeout"),
    ]:
        done = run_cli(*args)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and words in lines[0], (args, done.stderr)


@pytest.mark.slow
def test_the_start_up_figure_is_measured_on_a_real_agent_process():
    """benchmarks.startup.agent_startup_s (the bench's figure): seconds from process start to the
    agent's token, a real process against a real recorder; a figure, not a speed test. What it
    promises: the token is declared only once the agent holds its setup, so a figure below the
    barrier time-out is an agent that used the served setup (without one it waits that long
    before it computes its own); the clock starts before the process, so a time-out shorter than
    an interpreter's start is never met; an agent that exits is reported with its status."""
    from agents.agent import DEFAULT_BARRIER_TIMEOUT_S
    from benchmarks.startup import agent_startup_s

    seconds = agent_startup_s("centroid_goal", 2)
    assert isinstance(seconds, float) and 0.0 < seconds < DEFAULT_BARRIER_TIMEOUT_S
    with pytest.raises(RuntimeError, match=r"agent 2 not ready after 0\.01 s"):
        agent_startup_s("centroid_goal", 2, timeout=0.01)
    with pytest.raises(RuntimeError, match="agent 2 exited with status 2"):
        agent_startup_s("centroid_goal", 2, extra=("--setup", "nowhere"))
    with pytest.raises(ValueError, match="agent must be in 1..4"):
        agent_startup_s("centroid_goal", 5)
