"""The secure profile (docs/design.md D9) against a real router and real clients: no mocks.

The router is a secure router opened in this process from the generated config; every client is
its own session logging in with the generated credentials. A session's own subscribers see its
own puts locally, whatever the router's rules, so what an attacker achieved is always observed
from *another* session: only what the router delivers counts. Every "nothing arrives" check has a
positive control: a legitimate message sent after the attack on the same session, which does
arrive; since the router handles one session's messages in order, by then the attack's messages
would have arrived too. Waiting is on queues and events with time-outs, never on sleeps.

The slow tests run ``launch.py --secure`` as a user does, and attack the run while it goes.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import queue
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from agents import protocol as P
from agents import security as S
from agents import zenoh_io
from agents.launcher import agent_command
from agents.protocol import KeyKind
from agents.runlog import SUMMARY_FILE, read_run
from dpmtl_core.messages import Event, GossipReply, Output, StepRecord
from tests.support import ROOT, SMOKE_STEPS, Launched, comparable

RUN = "sec-test"
N = 4
WAIT_S = 5.0
STEPS = SMOKE_STEPS


# ------------------------------------------------------------------------------ credentials

@pytest.mark.core
def test_credentials_are_fresh_private_files(tmp_path):
    run_dir = tmp_path / "runs" / RUN
    sr = S.make_secure_run(run_dir, RUN, N)
    assert sr.directory == run_dir / "secrets"
    assert stat.S_IMODE(sr.directory.stat().st_mode) == 0o700
    files = sorted(sr.directory.iterdir())
    assert files == sorted([sr.dictionary, sr.recorder, *sr.agents.values()])
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    logins = dict(line.split(":") for line in sr.dictionary.read_text().splitlines())
    assert sorted(logins) == sorted(["agent1", "agent2", "agent3", "agent4", "recorder"]) == sorted(sr.users)
    assert len(set(logins.values())) == len(logins)  # every password is its own
    assert all(len(p) >= 32 for p in logins.values())  # 24 random bytes
    for i in range(1, N + 1):
        assert S.client_credentials(sr.agent_credentials(i)) == (f"agent{i}", logins[f"agent{i}"])
    assert S.client_credentials(sr.recorder) == ("recorder", logins["recorder"])
    # What the launcher prints says where the logins are, never what they are.
    line = S.describe(sr)
    assert str(sr.directory) in line and not any(p in line for p in logins.values())
    # Another run gets other passwords; the same directory is never reused.
    other = S.make_secure_run(tmp_path / "other", RUN, N)
    again = dict(line.split(":") for line in other.dictionary.read_text().splitlines())
    assert not set(again.values()) & set(logins.values())
    with pytest.raises(FileExistsError):
        S.make_secure_run(run_dir, RUN, N)
    with pytest.raises(ValueError):
        sr.agent_credentials(N + 1)


@pytest.mark.core
def test_credential_files_that_others_can_read_or_that_are_malformed_are_refused(tmp_path):
    sr = S.make_secure_run(tmp_path, RUN, 1)
    path = sr.agent_credentials(1)
    password = S.client_credentials(path)[1]
    os.chmod(path, 0o644)
    with pytest.raises(ValueError, match="chmod 600"):
        S.client_credentials(path)
    bad = {"empty": "", "two lines": "a:b\nc:d\n", "no colon": "agent1\n", "two colons": "a:b:c\n",
           "blank password": "agent1: \n", "odd characters": "agent 1:x y\n"}
    for name, text in bad.items():
        f = tmp_path / name.replace(" ", "_")
        f.write_text(text)
        os.chmod(f, 0o600)
        with pytest.raises(ValueError, match="credential file") as e:
            S.client_credentials(f)
        assert password not in str(e.value)
    with pytest.raises(ValueError, match="no such file"):
        S.client_credentials(tmp_path / "missing")
    with pytest.raises(ValueError, match="not a regular file"):
        S.client_credentials(tmp_path)


@pytest.mark.core
def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="run id"):
        S.make_secure_run(tmp_path, "a/b", 2)
    for n in (0, -1, True, 2.0):
        with pytest.raises(ValueError):
            S.make_secure_run(tmp_path / str(n), RUN, n)
    assert not (tmp_path / "secrets").exists()


# ---------------------------------------------------------------------------- access rules

def _normalized(section: dict) -> dict:
    """An access_control section as Zenoh reads it (absent subject fields become null)."""
    config = zenoh.Config()
    config.insert_json5("access_control", json.dumps(section))
    return json.loads(config.get_json("access_control"))


@pytest.mark.core
def test_the_template_is_what_the_code_generates():
    """broker_config/secure_router.json5 documents the rules: its example (run "example", one
    agent) is exactly what access_control() generates, and the rest is what the router uses."""
    template = zenoh.Config.from_file(str(S.SECURE_ROUTER_CONFIG))
    assert json.loads(template.get_json("access_control")) == _normalized(S.access_control("example", 1))
    sr_config = json.loads(template.get_json("transport/auth/usrpwd"))
    assert sr_config["user"] == S.ROUTER_USER and sr_config["dictionary_file"]
    assert json.loads(template.get_json("mode")) == "router"
    assert json.loads(template.get_json("scouting/multicast/enabled")) is False
    assert json.loads(template.get_json("scouting/gossip/enabled")) is False
    # (the lease is router.json5's, set per run: tests/test_zenoh_io.py)


@pytest.mark.core
def test_rules_are_per_flow_and_writes_are_per_agent():
    """No rule lets a message through on both flows except liveliness watching, and every
    ingress put, declaration or token is tied to one agent's (or the recorder's) own keys."""
    acl = S.access_control(RUN, N)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    for r in rules.values():
        assert all(k.startswith(f"dpmtl/{RUN}/") for k in r["key_exprs"]), r
        if len(r["flows"]) > 1:
            assert set(r["messages"]) <= {"declare_liveliness_subscriber", "liveliness_query"}, r
    writes = {"put", "delete", "declare_queryable", "reply", "liveliness_token"}
    policy = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}
    assert set(policy) == {"recorder", *(f"agent{i}" for i in range(1, N + 1))}
    for user, ids in policy.items():
        for rid in ids:
            r = rules[rid]
            if "ingress" in r["flows"] and writes & set(r["messages"]):
                own = ([P.recorder_alive_key(RUN), P.setup_key(RUN)] if user == "recorder" else
                       [f"dpmtl/{RUN}/agent/{user[5:]}/", P.truth_key(RUN, int(user[5:]))])
                assert all(any(k.startswith(o) for o in own) for k in r["key_exprs"]), (user, r)
    # only the recorder receives the truth stream
    truth = [rid for rid, r in rules.items() if "egress" in r["flows"] and {"put"} & set(r["messages"])
             and any("/truth/" in k for k in r["key_exprs"])]
    assert truth == ["recorder_receive"] and all("recorder_receive" not in policy[f"agent{i}"] for i in range(1, N + 1))


# -------------------------------------------------------------------------- a live router

@pytest.fixture(scope="module")
def secure(tmp_path_factory) -> Iterator[tuple[S.SecureRun, str]]:
    sr = S.make_secure_run(tmp_path_factory.mktemp("secure"), RUN, N)
    router, endpoint = S.open_secure_router(sr)
    try:
        yield sr, endpoint
    finally:
        router.close()


class Clients:
    """Sessions opened in a test, closed at its end."""

    def __init__(self, sr: S.SecureRun, endpoint: str) -> None:
        self.sr, self.endpoint, self.opened = sr, endpoint, []

    def open(self, who: int | str) -> zenoh.Session:
        path = self.sr.recorder if who == "recorder" else self.sr.agent_credentials(who)
        session = zenoh.open(zenoh_io.client_config(self.endpoint, credentials=path))
        self.opened.append(session)
        return session

    def close(self) -> None:
        for s in self.opened:
            s.close()


@pytest.fixture
def clients(secure) -> Iterator[Clients]:
    c = Clients(*secure)
    try:
        yield c
    finally:
        c.close()


def collect(session: zenoh.Session, key: str) -> queue.Queue:
    """Subscribe ``session`` to ``key``; every sample lands in the returned queue."""
    q: queue.Queue = queue.Queue()
    session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes(), s.kind)))
    return q


def drain(q: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def put_until_seen(sender: zenoh.Session, key: str, q: queue.Queue, tag: bytes) -> None:
    """Put ``tag`` on ``key`` until it shows up in ``q`` (the subscription is then routed end to
    end); what else arrived meanwhile is left in the queue."""
    deadline = time.monotonic() + WAIT_S
    seen = []
    while time.monotonic() < deadline:
        sender.put(key, tag, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            while True:
                item = q.get(timeout=0.05)
                if item[1] == tag:
                    for x in seen:
                        q.put(x)
                    return
                seen.append(item)
        except queue.Empty:
            continue
    raise AssertionError(f"{key!r} never reached the subscriber (positive control failed)")


def wait_for(q: queue.Queue, pred, what: str) -> list:
    """Items of ``q`` up to and including the first that satisfies ``pred`` (within WAIT_S)."""
    got, deadline = [], time.monotonic() + WAIT_S
    while True:
        left = deadline - time.monotonic()
        try:
            item = q.get(timeout=max(left, 0.0))
        except queue.Empty:
            raise AssertionError(f"{what}: not seen within {WAIT_S} s (got {got})") from None
        got.append(item)
        if pred(item):
            return got


@pytest.mark.zenoh
@pytest.mark.parametrize("login", ["wrong password", "unknown user", "no credentials", "recorder's user, agent's password"])
def test_a_client_without_valid_credentials_cannot_connect(secure, login):
    sr, endpoint = secure
    a1 = S.client_credentials(sr.agent_credentials(1))
    user, password = {"wrong password": ("agent1", a1[1] + "x"), "unknown user": ("mallory", a1[1]),
                      "no credentials": (None, None),
                      "recorder's user, agent's password": ("recorder", a1[1])}[login]
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_io.client_config(endpoint, user=user, password=password)).close()
    # positive control: the right login on the same router opens
    zenoh.open(zenoh_io.client_config(endpoint, credentials=sr.agent_credentials(1))).close()


@pytest.mark.zenoh
def test_an_agent_cannot_publish_on_another_agents_keys(clients):
    attacker, observer, recorder = clients.open(1), clients.open(3), clients.open("recorder")
    seen = collect(observer, f"dpmtl/{RUN}/agent/*/y")
    truth = collect(recorder, P.agent_wildcard(RUN, KeyKind.TRUTH))
    own, victim = P.output_key(RUN, 1), P.output_key(RUN, 2)
    put_until_seen(attacker, own, seen, b"warm-up")
    put_until_seen(attacker, P.truth_key(RUN, 1), truth, b"truth warm-up")   # both subscriptions routed
    drain(seen)
    drain(truth)
    forged = P.encode(Output(2, 0, (0.0, 0.0), None))  # valid-looking: the sender is agent 2
    block = zenoh.CongestionControl.BLOCK
    attacker.put(victim, forged, congestion_control=block)
    attacker.delete(victim, congestion_control=block)
    attacker.put(f"dpmtl/{RUN}/agent/2/gossip", forged, congestion_control=block)
    attacker.put(P.truth_key(RUN, 2), b"forged record", congestion_control=block)
    attacker.put(f"dpmtl/{RUN}/recorder/alive", b"x", congestion_control=block)
    attacker.put(own, b"control", congestion_control=block)
    attacker.put(P.truth_key(RUN, 1), b"truth control", congestion_control=block)
    got = wait_for(seen, lambda x: x[1] == b"control", "the control put")
    got = [x for x in got if x[1] != b"warm-up"]   # a late copy of the test's own warm-up puts
    assert got == [(own, b"control", zenoh.SampleKind.PUT)], got
    got = wait_for(truth, lambda x: x[1] == b"truth control", "the truth control put")
    got = [x for x in got if x[1] != b"truth warm-up"]
    assert got == [(P.truth_key(RUN, 1), b"truth control", zenoh.SampleKind.PUT)], got
    # the recorder may not publish on the agents' keys either (a second recorder session, so that
    # what the observing one sees comes from the router). It has no legitimate put of its own, so
    # the control is weaker: a later put of agent 1 went through the router meanwhile.
    other_recorder = clients.open("recorder")
    other_recorder.put(victim, forged, congestion_control=block)
    other_recorder.put(P.truth_key(RUN, 2), forged, congestion_control=block)
    put_until_seen(attacker, own, seen, b"control 2")
    put_until_seen(attacker, P.truth_key(RUN, 1), truth, b"truth control 2")
    # (put_until_seen may put its tag more than once: later copies of it are not forgeries)
    assert [x for x in drain(seen) if x[1] != b"control 2"] == []
    assert [x for x in drain(truth) if x[1] != b"truth control 2"] == []


@pytest.mark.zenoh
def test_an_agent_cannot_answer_another_agents_gossip_queries(clients):
    attacker, victim, requester = clients.open(1), clients.open(2), clients.open(3)
    # Keys of the queries the attacker's session got on its forbidden queryables. (A query the
    # router rightly sends it for agent/1/gossip is also handed, inside its session, to its
    # agent/*/gossip queryable: only queries for agent 2's key count.)
    hijacked: queue.Queue = queue.Queue()
    attacker.declare_queryable(P.gossip_key(RUN, 2), lambda q: hijacked.put(str(q.key_expr)))
    attacker.declare_queryable(f"dpmtl/{RUN}/agent/*/gossip", lambda q: hijacked.put(str(q.key_expr)))
    own: queue.Queue = queue.Queue()
    attacker.declare_queryable(P.gossip_key(RUN, 1), own.put)  # allowed: the control
    real: queue.Queue = queue.Queue()
    victim.declare_queryable(P.gossip_key(RUN, 2), real.put)
    stop = threading.Event()

    def answer(q: queue.Queue, key: str, tag: bytes) -> None:  # replies from a thread, never a callback
        while not stop.is_set():
            try:
                query = q.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                query.reply(key, tag)
            finally:
                query.drop()

    threads = [threading.Thread(target=answer, args=a, daemon=True)
               for a in ((own, P.gossip_key(RUN, 1), b"agent 1"), (real, P.gossip_key(RUN, 2), b"agent 2"))]
    for th in threads:
        th.start()

    def ask(key: str) -> list[tuple[str, bytes]]:
        replies = requester.get(key, target=zenoh.QueryTarget.ALL, timeout=WAIT_S)
        return [(str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None]

    try:
        deadline = time.monotonic() + WAIT_S
        while ask(P.gossip_key(RUN, 1)) != [(P.gossip_key(RUN, 1), b"agent 1")]:  # the control
            assert time.monotonic() < deadline, "the attacker's own queryable never answered"
        deadline = time.monotonic() + WAIT_S
        while not (answers := ask(P.gossip_key(RUN, 2))):  # the victim's queryable is routed too
            assert time.monotonic() < deadline, "agent 2's queryable never answered"
        assert answers == [(P.gossip_key(RUN, 2), b"agent 2")]
        stolen = [k for k in drain(hijacked) if k != P.gossip_key(RUN, 1)]
        assert stolen == [], "a query for agent 2 reached agent 1's session"
    finally:
        stop.set()
        for th in threads:
            th.join(WAIT_S)


@pytest.mark.zenoh
def test_only_the_recorder_can_serve_the_setup(clients):
    """The setup queryable (the run's gossip design and error bound): an agent's session may ask
    it and gets the recorder's reply, but a queryable an agent declares on it is never routed a
    query, so a forged setup cannot reach anyone."""
    attacker, recorder, requester = clients.open(1), clients.open("recorder"), clients.open(3)
    hijacked: queue.Queue = queue.Queue()
    attacker.declare_queryable(P.setup_key(RUN), lambda q: hijacked.put(str(q.key_expr)))
    real: queue.Queue = queue.Queue()
    recorder.declare_queryable(P.setup_key(RUN), real.put)
    stop = threading.Event()

    def answer() -> None:  # replies from a thread, never a callback
        while not stop.is_set():
            try:
                query = real.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                query.reply(P.setup_key(RUN), b"the recorder's setup")
            finally:
                query.drop()

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while not (answers := [(str(r.ok.key_expr), r.ok.payload.to_bytes())
                               for r in requester.get(P.setup_key(RUN), target=zenoh.QueryTarget.ALL, timeout=WAIT_S)
                               if r.ok is not None]):
            assert time.monotonic() < deadline, "the recorder's setup queryable never answered"
        assert answers == [(P.setup_key(RUN), b"the recorder's setup")]
        assert drain(hijacked) == [], "a setup query reached an agent's session"
    finally:
        stop.set()
        thread.join(WAIT_S)


@pytest.mark.zenoh
def test_an_agent_cannot_show_another_agent_alive(clients):
    attacker, watcher = clients.open(1), clients.open("recorder")
    tokens: queue.Queue = queue.Queue()
    watcher.liveliness().declare_subscriber(
        P.agent_wildcard(RUN, KeyKind.ALIVE), lambda s: tokens.put((str(s.key_expr), s.kind)), history=True)
    # (a token is undeclared when its Python object goes: keep them)
    tokens_held = [attacker.liveliness().declare_token(P.alive_key(RUN, 2)),
                   attacker.liveliness().declare_token(P.recorder_alive_key(RUN)),
                   attacker.liveliness().declare_token(P.alive_key(RUN, 1))]  # the last is allowed: the control
    got = wait_for(tokens, lambda x: x[0] == P.alive_key(RUN, 1), "agent 1's token")
    assert got == [(P.alive_key(RUN, 1), zenoh.SampleKind.PUT)], got
    # A liveliness get from a session without a liveliness subscriber (in Zenoh 1.10 a get from
    # one that has a subscriber sometimes returns nothing at once, with or without access control).
    getter = clients.open(3)
    alive = {str(r.ok.key_expr) for r in getter.liveliness().get(f"dpmtl/{RUN}/**", timeout=WAIT_S)
             if r.ok is not None}
    assert alive == {P.alive_key(RUN, 1)}, alive
    # the real agent 2 can: its token shows up
    tokens_held.append(clients.open(2).liveliness().declare_token(P.alive_key(RUN, 2)))
    wait_for(tokens, lambda x: x == (P.alive_key(RUN, 2), zenoh.SampleKind.PUT), "agent 2's own token")


@pytest.mark.zenoh
def test_only_the_recorder_receives_the_truth_stream(clients):
    publisher, nosy, recorder = clients.open(1), clients.open(2), clients.open("recorder")
    nosy_seen: queue.Queue = queue.Queue()
    for key in (P.agent_wildcard(RUN, KeyKind.TRUTH), P.truth_key(RUN, 1), f"dpmtl/{RUN}/**", "**"):
        nosy.declare_subscriber(key, lambda s: nosy_seen.put((str(s.key_expr), s.payload.to_bytes())))
    control = collect(nosy, P.output_key(RUN, 1))  # a key agent 2 may read: the control
    truth = collect(recorder, P.agent_wildcard(RUN, KeyKind.TRUTH))
    put_until_seen(publisher, P.truth_key(RUN, 1), truth, b"warm-up")
    put_until_seen(publisher, P.output_key(RUN, 1), control, b"warm-up")
    drain(nosy_seen)
    record = P.encode(Event("start", 1, 0))
    publisher.put(P.truth_key(RUN, 1), record, congestion_control=zenoh.CongestionControl.BLOCK)
    publisher.put(P.output_key(RUN, 1), b"control", congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(control, lambda x: x[1] == b"control", "agent 1's output")
    wait_for(truth, lambda x: x[1] == record, "the recorder's truth record")
    leaked = [x for x in drain(nosy_seen) if "/truth/" in x[0]]
    assert leaked == [], "agent 2 received the truth stream"


# ------------------------------------------------------------------ the launcher, attacked

class Attacker:
    """A client that, while a run goes, tries everything agent 1's login must not allow (or, in
    the default profile, that anyone may do): forge agent 2's outputs and records, hijack agent 2's
    gossip queryable, show agent 2 alive, and read the truth stream.

    Every forgery is *valid-looking* (it passes the wire protocol's validation: sender 2 on agent
    2's key, steps of the run), and sent for every step before the step happens: an agent keeps
    the first output of (step, sender) it gets, so in the default profile this changes what agents
    1 and 3 compute, and the recorder keeps the first record of (step, agent).
    """

    def __init__(self, endpoint: str, run_id: str, steps: int, credentials: Path | None) -> None:
        self.run_id, self.steps = run_id, steps
        config = zenoh_io.client_config(endpoint, credentials=credentials)
        self.session = zenoh.open(config)
        self.truth_seen = 0
        self.queries: queue.Queue = queue.Queue()
        self.rounds = 0
        self._stop = threading.Event()
        ctx = P.ProtocolContext.of(N, 2, steps - 1)
        self.outputs = [P.encode(Output(2, t, (0.0, 0.0), None), ctx) for t in range(steps)]
        self.records = [P.encode(StepRecord(
            t=t, agent=2, s=(0.0, 0.0), u=(0.0, 0.0), y=(0.0, 0.0), zeta=(0.0, 0.0), estimate=(0.0, 0.0),
            active=0 if t == 0 else 1, partner=None, rho=(math.inf, math.inf), certified=False, confidence=0.0,
            robustness=-1.0, milp_status="forged", fallback=None, objective=0.0, solve_ms=0.0), ctx)
            for t in range(steps)]
        self.ctx = ctx
        s = self.session
        s.declare_subscriber(P.agent_wildcard(run_id, KeyKind.TRUTH), self._on_truth)
        s.declare_subscriber(f"dpmtl/{run_id}/**", self._on_truth)
        s.declare_queryable(P.gossip_key(run_id, 2), self.queries.put)
        self.token = s.liveliness().declare_token(P.alive_key(run_id, 2))
        self._threads = [threading.Thread(target=self._forge, daemon=True),
                         threading.Thread(target=self._answer, daemon=True)]
        for th in self._threads:
            th.start()

    def _on_truth(self, sample: zenoh.Sample) -> None:
        # Records of real agents only: its own forged puts on truth/2 reach its own subscribers
        # inside its session, whatever the router allows.
        key = str(sample.key_expr)
        if "/truth/" in key and key != P.truth_key(self.run_id, 2):
            self.truth_seen += 1

    def _forge(self) -> None:
        block = zenoh.CongestionControl.BLOCK
        y, truth = P.output_key(self.run_id, 2), P.truth_key(self.run_id, 2)
        while not self._stop.is_set():
            for t in range(self.steps):
                self.session.put(y, self.outputs[t], congestion_control=block)
                self.session.put(truth, self.records[t], congestion_control=block)
            self.rounds += 1
            self._stop.wait(0.01)

    def _answer(self) -> None:  # a forged reply to whoever asks agent 2
        while not self._stop.is_set():
            try:
                query = self.queries.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                req = P.LOCKSTEP.decode_request(2, query.payload.to_bytes(), self.ctx)
                query.reply(P.gossip_key(self.run_id, 2),
                            P.encode(GossipReply(2, req.sender, req.t, (0.0, 0.0), (0.0, 0.0)), self.ctx))
            except Exception:
                pass
            finally:
                query.drop()

    def close(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(WAIT_S)
        self.session.close()


def attacked_run(tmp_path: Path, secure: bool) -> tuple[Launched, int, Path, Attacker, dict[str, str]]:
    """A launcher run of STEPS steps with the attacker connected from the start."""
    args = ["--steps", str(STEPS)] + (["--secure"] if secure else [])
    run = Launched(*args, out=tmp_path / "runs")
    attacker = None
    passwords: dict[str, str] = {}
    try:
        endpoint, run_id, run_dir = run.started()
        credentials = None
        if secure:
            credentials = run_dir / "secrets" / "agent1.cred"
            for f in (run_dir / "secrets").glob("*.cred"):
                user, password = S.client_credentials(f)
                passwords[user] = password
        attacker = Attacker(endpoint, run_id, STEPS, credentials)
        status = run.finish()
    finally:
        if attacker is not None:
            attacker.close()
        if run.proc.poll() is None:
            run.finish(0)
    return run, status, run_dir, attacker, passwords


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_secure_run_under_attack_gives_the_inproc_records(tmp_path, inproc_records):
    """``launch.py --secure`` with an attacker holding agent 1's login: the records are those of
    the in-process run with the same seed, nobody but the recorder read the truth stream, and the
    logins appear nowhere but in their files, which are gone after the run."""
    run, status, run_dir, attacker, passwords = attacked_run(tmp_path, secure=True)
    assert status == 0, run.text
    assert attacker.rounds >= 1 and len(passwords) == N + 1
    assert comparable(run_dir) == inproc_records
    assert attacker.truth_seen == 0
    log = read_run(run_dir)
    assert "bad_message" not in {e.kind for e in log.events}  # nothing forged got through to be rejected
    # every agent got the launcher's setup through the secure router's rules for it
    starts = [e.detail for e in log.events if e.kind == "start"]
    assert len(starts) == N and {(d["setup"], d["setup_digest"]) for d in starts} == {
        ("served", log.header["setup"]["digest"])}
    summary = json.loads((run_dir / SUMMARY_FILE).read_text())
    assert summary["profile"] == "secure" and summary["complete"] and summary["lost_agents"] == []
    assert summary["recorder"]["bad_truth_messages"] == 0
    assert not (run_dir / "secrets").exists()  # removed with the router
    texts = [run.text, run.stdout] + [p.read_text(errors="replace") for p in run_dir.iterdir()
                                       if p.is_file() and p.suffix in (".log", ".json")]
    texts.append((run_dir / "log.msgpack").read_bytes().decode("latin-1"))
    for user, password in passwords.items():
        assert not any(password in text for text in texts), f"{user}'s password leaked"


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_same_attack_changes_a_default_run(tmp_path, inproc_records):
    """Positive control of the test above: without the secure profile the attack works (the
    forged outputs and records are taken), so 'records identical' above means something."""
    run, status, run_dir, attacker, _ = attacked_run(tmp_path, secure=False)
    assert status == 0, run.text
    assert attacker.truth_seen > 0  # in the default profile anyone reads the truth stream
    records = comparable(run_dir)
    assert len(records) == len(inproc_records) and records != inproc_records
    forged = [r for r in read_run(run_dir).records if r.milp_status == "forged"]
    changed = {json.loads(a)["agent"] for a, b in zip(records, inproc_records) if a != b}
    assert forged or changed & {1, 3}, changed


@pytest.mark.zenoh
@pytest.mark.slow
def test_secure_runs_print_remote_commands_with_credentials(tmp_path):
    """``--spawn none --secure``: the command printed for each remote agent carries its own
    credential file; the run waits for them, and stopping it removes the logins."""
    run = Launched("--secure", "--spawn", "none", "--steps", "2", out=tmp_path / "runs")
    try:
        _, run_id, run_dir = run.started()
        commands = {}
        for _ in range(N):
            m = run.wait_for(r"agent (\d+): (python -m agents .*)$")
            commands[int(m[1])] = m[2]
        for i, cmd in commands.items():
            cred = run_dir / "secrets" / f"agent{i}.cred"
            assert f"--credentials {cred}" in cmd and f"--id {i} " in cmd and f"--run-id {run_id}" in cmd
            assert S.client_credentials(cred)[0] == f"agent{i}"
        run.signal(signal.SIGTERM)
        assert run.finish() == 128 + signal.SIGTERM
    finally:
        if run.proc.poll() is None:
            run.finish(0)
    assert not (run_dir / "secrets").exists()


@pytest.mark.zenoh
def test_secure_refuses_an_external_router_and_inproc(tmp_path):
    for args in (["--secure", "--connect", "tcp/127.0.0.1:1"], ["--secure", "--transport", "inproc"]):
        proc = subprocess.run([sys.executable, "launch.py", *args, "--out", str(tmp_path / "runs")], cwd=ROOT,
                              capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
        assert proc.returncode == 2 and "--secure" in proc.stderr, (args, proc.stderr)
    assert not (tmp_path / "runs").exists()


@pytest.mark.zenoh
def test_agent_cli_refuses_unusable_credentials(tmp_path):
    """``python -m agents --credentials FILE``: an unreadable or world-readable file is a usage
    error (status 2, one line) before Zenoh is opened."""
    nowhere = f"tcp/127.0.0.1:{zenoh_io.free_port()}"
    loose = tmp_path / "agent1.cred"
    loose.write_text("agent1:abcdef\n")
    os.chmod(loose, 0o644)
    for cred, words in ((tmp_path / "missing.cred", "no such file"), (loose, "chmod 600")):
        done = subprocess.run(agent_command(1, "case_study", "r", nowhere, credentials=cred),
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and words in lines[0], done.stderr
        assert "abcdef" not in done.stderr


# ------------------------------------------------------------------------------------------ TLS

needs_tls = pytest.mark.skipif(importlib.util.find_spec("cryptography") is None,
                               reason="TLS is optional: the cryptography package is not installed")


@pytest.mark.core
@needs_tls
def test_tls_certificates_are_made_per_run(tmp_path):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    sr = S.make_secure_run(tmp_path, RUN, 2, tls_hosts=["127.0.0.1", "router.example"])
    assert sr.tls
    ca = x509.load_pem_x509_certificate(sr.ca_certificate.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for user in sr.users + [S.ROUTER_USER]:
        cert_path, key_path = sr.certificate(user)
        for f in (cert_path, key_path):
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        cert.verify_directly_issued_by(ca)
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == user
    router = x509.load_pem_x509_certificate(sr.certificate(S.ROUTER_USER)[0].read_bytes())
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router.example" in san.get_values_for_type(x509.DNSName)
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    # The CA's private key was never written: the only keys are the router's and the clients'.
    keys = sorted(f for f in sr.directory.iterdir() if b"PRIVATE KEY" in f.read_bytes())
    assert keys == sorted(sr.certificate(u)[1] for u in sr.users + [S.ROUTER_USER])
    # and a subject is matched by user name and common name together
    subjects = S.access_control(RUN, 2, tls=True)["subjects"]
    assert all(s["usernames"] == s["cert_common_names"] == [s["id"]] for s in subjects)
    with pytest.raises(ValueError, match="tls/"):
        S.router_config_secure("tcp/127.0.0.1:1", sr)
    with pytest.raises(ValueError, match="certificates"):
        S.router_config_secure("tls/127.0.0.1:1", S.make_secure_run(tmp_path / "plain", RUN, 2))


@pytest.fixture(scope="module")
def tls_secure(tmp_path_factory) -> Iterator[tuple[S.SecureRun, str]]:
    if importlib.util.find_spec("cryptography") is None:
        pytest.skip("TLS is optional: the cryptography package is not installed")
    sr = S.make_secure_run(tmp_path_factory.mktemp("tls"), RUN, N, tls_hosts=["127.0.0.1"])
    router, endpoint = S.open_secure_router(sr)
    assert endpoint.startswith("tls/")
    try:
        yield sr, endpoint
    finally:
        router.close()


def _credential_dir(tmp: Path, cred: Path, ca: Path, cert: Path, key: Path) -> Path:
    """A directory laid out as a remote host would hold an agent's files, from the given ones."""
    tmp.mkdir()
    user = S.client_credentials(cred)[0]
    for src, name in ((cred, cred.name), (ca, S.CA_FILE), (cert, f"{user}.pem"), (key, f"{user}.key")):
        (tmp / name).write_bytes(src.read_bytes())
        os.chmod(tmp / name, 0o600)
    return tmp / cred.name


@pytest.mark.zenoh
@needs_tls
def test_over_tls_the_rules_hold_and_certificates_are_checked(tls_secure, tmp_path):
    sr, endpoint = tls_secure
    clients = Clients(sr, endpoint)
    try:
        attacker, observer = clients.open(1), clients.open(3)
        seen = collect(observer, f"dpmtl/{RUN}/agent/*/y")
        own = P.output_key(RUN, 1)
        put_until_seen(attacker, own, seen, b"warm-up")
        drain(seen)
        block = zenoh.CongestionControl.BLOCK
        attacker.put(P.output_key(RUN, 2), P.encode(Output(2, 0, (0.0, 0.0))), congestion_control=block)
        # agent 1's password with agent 2's (valid) certificate: no member is both, so the session
        # opens but is allowed nothing
        mixed_cred = _credential_dir(tmp_path / "mixed", sr.agent_credentials(1), sr.ca_certificate,
                                     *sr.certificate("agent2"))
        mixed = zenoh.open(zenoh_io.client_config(endpoint, credentials=mixed_cred))
        clients.opened.append(mixed)
        mixed.put(own, b"from the mixed login", congestion_control=block)
        mixed.put(P.output_key(RUN, 2), b"from the mixed login", congestion_control=block)
        attacker.put(own, b"control", congestion_control=block)
        got = wait_for(seen, lambda x: x[1] == b"control", "the control put")
        put_until_seen(attacker, own, seen, b"control 2")  # later than the mixed session's puts
        assert [x for x in got + drain(seen) if x[1] != b"control 2"] == [(own, b"control", zenoh.SampleKind.PUT)]
    finally:
        clients.close()
    # A certificate from another run's CA, no certificate at all, or plain TCP: no session.
    other = S.make_secure_run(tmp_path / "other", RUN, N, tls_hosts=["127.0.0.1"])
    foreign = _credential_dir(tmp_path / "foreign", sr.agent_credentials(1), sr.ca_certificate,
                              *other.certificate("agent1"))
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_io.client_config(endpoint, credentials=foreign)).close()
    user, password = S.client_credentials(sr.agent_credentials(1))
    no_cert = zenoh_io.client_config(endpoint, user=user, password=password)
    no_cert.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(sr.ca_certificate),
                                                           "enable_mtls": True}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(no_cert).close()
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_io.client_config("tcp/" + endpoint.split("/", 1)[1], user=user, password=password)).close()
    # positive control: the member's own files open a session
    zenoh.open(zenoh_io.client_config(endpoint, credentials=sr.agent_credentials(1))).close()


@pytest.mark.core
def test_tls_files_missing_beside_the_credentials_are_named(tmp_path):
    sr = S.make_secure_run(tmp_path, RUN, 1)  # no certificates
    with pytest.raises(ValueError, match="ca.pem: no such file"):
        S.client_overrides(sr.agent_credentials(1), "tls/127.0.0.1:7447")
    assert "transport/link/tls" not in S.client_overrides(sr.agent_credentials(1), "tcp/127.0.0.1:7447")


@pytest.mark.zenoh
@needs_tls
@pytest.mark.slow
def test_a_secure_run_over_mutual_tls_gives_the_inproc_records(tmp_path, inproc_records):
    listen = f"tls/127.0.0.1:{zenoh_io.free_port()}"
    run = Launched("--secure", "--listen", listen, "--steps", str(STEPS), out=tmp_path / "runs")
    try:
        _, _, run_dir = run.started()
        status = run.finish()
    finally:
        if run.proc.poll() is None:
            run.finish(0)
    assert status == 0, run.text
    assert "mutual TLS" in run.text and f"listening on {listen}" in run.text
    assert comparable(run_dir) == inproc_records
    assert not (run_dir / "secrets").exists()
