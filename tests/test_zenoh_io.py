"""Zenoh edge against real Zenoh: an in-process router and client sessions on loopback.

Callbacks only enqueue; the test thread waits on the queues with a timeout (no sleeps), does
the work and replies, as the agent loop will. A declaration on one client reaches the router a
moment after ``declare_*`` returns, so a put or get sent at once from another client can miss it:
senders first wait until their publisher or querier matches.
"""

from __future__ import annotations

import json
import queue
import re
import socket
from collections.abc import Iterator

import pytest
import zenoh

from agents import protocol as P
from agents import zenoh_io
from agents.protocol import KeyKind, ProtocolContext
from dpmtl_core.messages import GossipReply, GossipRequest, Output
from tests.support import wait_until_matched

RUN = "zenoh-io-test"
CTX = ProtocolContext.of(3, 2, 50)
WAIT_S = 5.0


def setting(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


@pytest.fixture
def clients(router) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    endpoint = router
    opened = []
    try:
        for _ in range(2):
            opened.append(zenoh.open(zenoh_io.client_config(endpoint)))
        yield opened[0], opened[1]
    finally:
        for session in opened:
            session.close()


@pytest.mark.core
def test_config_files_say_what_the_design_says():
    for path, mode in [(zenoh_io.ROUTER_CONFIG, "router"), (zenoh_io.AGENT_CONFIG, "client")]:
        config = zenoh_io.load_config(path)
        assert setting(config, "mode") == mode
        assert setting(config, "scouting/multicast/enabled") is False
        assert setting(config, "scouting/gossip/enabled") is False


@pytest.mark.core
def test_the_lease_is_written_down_once_and_every_config_gets_it(tmp_path):
    """router.json5 holds the lease (a standalone router runs with that file); the other configs
    leave it out, and every config loaded here, default or secure, router or client, gets it."""
    from agents import security

    declared = [p.name for p in sorted(zenoh_io.CONFIG_DIR.glob("*.json5"))
                if re.search(r"^\s*lease\s*:", p.read_text(encoding="utf-8"), flags=re.M)]
    assert declared == ["router.json5"]
    assert zenoh_io.DEFAULT_LEASE_MS == setting(zenoh_io.load_config(zenoh_io.ROUTER_CONFIG), zenoh_io.LEASE_KEY)
    assert setting(zenoh_io.load_config(zenoh_io.AGENT_CONFIG), zenoh_io.LEASE_KEY) != zenoh_io.DEFAULT_LEASE_MS
    sr = security.make_secure_run(tmp_path, "lease", 1)
    for config in (zenoh_io.router_config("tcp/127.0.0.1:7000"), zenoh_io.client_config("tcp/127.0.0.1:7000"),
                   zenoh_io.client_config("tcp/127.0.0.1:7000", credentials=sr.agent_credentials(1)),
                   security.router_config_secure("tcp/127.0.0.1:7000", sr)):
        assert setting(config, zenoh_io.LEASE_KEY) == zenoh_io.DEFAULT_LEASE_MS


@pytest.mark.core
def test_overrides():
    router = zenoh_io.router_config("tcp/127.0.0.1:7000", lease_ms=1500)
    assert setting(router, "listen/endpoints") == ["tcp/127.0.0.1:7000"]
    assert setting(router, "transport/link/tx/lease") == 1500
    client = zenoh_io.client_config("tcp/127.0.0.1:7000", user="agent1", password="pw")
    assert setting(client, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert setting(client, "transport/link/tx/lease") == zenoh_io.DEFAULT_LEASE_MS
    assert setting(client, "transport/auth/usrpwd")["user"] == "agent1"
    assert setting(client, "transport/auth/usrpwd")["password"] == "pw"
    assert setting(zenoh_io.client_config("tcp/127.0.0.1:7000"),
                   "transport/auth/usrpwd")["user"] is None


@pytest.mark.core
def test_endpoints_are_read_in_one_place():
    assert zenoh_io.parse_endpoint("tcp/[::1]:7447#iface=lo") == ("tcp", "[::1]", "7447", "#iface=lo")
    assert zenoh_io.parse_endpoint("tcp/127.0.0.1") is None and zenoh_io.parse_endpoint("") is None
    assert zenoh_io.local_endpoint("tcp/0.0.0.0:7447") == "tcp/127.0.0.1:7447"
    assert zenoh_io.local_endpoint("tls/[::]:7447") == "tls/[::1]:7447"
    assert zenoh_io.local_endpoint("tcp/10.0.0.5:7447") == "tcp/10.0.0.5:7447"


def test_a_wildcard_endpoint_is_reached_at_this_hosts_address():  # looks up the address: a socket
    reach = zenoh_io.parse_endpoint(zenoh_io.reachable_endpoint("tcp/0.0.0.0:7447"))
    assert reach is not None and reach[1] not in ("0.0.0.0", "") and reach[2] == "7447"
    assert zenoh_io.reachable_endpoint("tcp/10.0.0.5:7447") == "tcp/10.0.0.5:7447"


@pytest.mark.core
def test_bad_overrides_are_refused():
    with pytest.raises(ValueError, match="both user and password"):
        zenoh_io.client_config("tcp/127.0.0.1:7000", user="agent1")
    for lease in (0, -5, True, 2.5):
        with pytest.raises(ValueError, match="lease_ms"):
            zenoh_io.client_config("tcp/127.0.0.1:7000", lease_ms=lease)
    with pytest.raises(ValueError, match="cannot set no/such/key"):
        zenoh_io.load_config(zenoh_io.AGENT_CONFIG, {"no/such/key": 1})
    with pytest.raises(FileNotFoundError):
        zenoh_io.load_config(zenoh_io.CONFIG_DIR / "missing.json5")


def test_free_port_is_bindable():
    port = zenoh_io.free_port()
    assert 1024 <= port <= 65535
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        assert s.getsockname()[1] == port


@pytest.mark.zenoh
def test_router_on_a_taken_endpoint_fails(router):
    endpoint = router
    with pytest.raises(zenoh.ZError):
        zenoh_io.open_router(endpoint)


@pytest.mark.zenoh
def test_client_without_router_fails_at_once():
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_io.client_config(f"tcp/127.0.0.1:{zenoh_io.free_port()}"))


@pytest.mark.zenoh
def test_output_reaches_a_subscriber(clients):
    publisher, subscriber = clients
    received: queue.Queue = queue.Queue()
    sub = subscriber.declare_subscriber(
        P.agent_wildcard(RUN, KeyKind.OUTPUT),
        lambda sample: received.put((str(sample.key_expr), sample.payload.to_bytes())))
    pub = publisher.declare_publisher(P.output_key(RUN, 1))
    try:
        wait_until_matched(pub, WAIT_S)
        sent = Output(sender=1, t=4, y=(0.25, -3.5), partner=2)
        pub.put(P.encode(sent, CTX))
        key, payload = received.get(timeout=WAIT_S)
        kind, agent = P.parse_key(RUN, key)
        assert (kind, agent) == (KeyKind.OUTPUT, 1)
        assert P.LOCKSTEP.decode_output(agent, payload, CTX) == sent
    finally:
        pub.undeclare()
        sub.undeclare()


@pytest.mark.zenoh
def test_gossip_query_reaches_a_queryable_and_the_reply_decodes(clients):
    requester, responder = clients
    queries: queue.Queue = queue.Queue()
    replies: queue.Queue = queue.Queue()
    queryable = responder.declare_queryable(P.gossip_key(RUN, 2), queries.put)
    querier = requester.declare_querier(P.gossip_key(RUN, 2), timeout=WAIT_S)
    try:
        wait_until_matched(querier, WAIT_S)
        request = GossipRequest(sender=1, target=2, t=5, zeta=(1.0, 2.0))
        querier.get(replies.put, payload=P.encode(request, CTX))
        query = queries.get(timeout=WAIT_S)
        try:
            _, me = P.parse_key(RUN, str(query.key_expr))
            got = P.LOCKSTEP.decode_request(me, query.payload.to_bytes(), CTX)
            assert got == request
            answer = GossipReply(sender=me, target=got.sender, t=got.t, zeta=(3.0, 4.0),
                                 y=(0.5, 0.5))
            query.reply(P.gossip_key(RUN, me), P.encode(answer, CTX))
        finally:
            query.drop()  # finalizes the query: the requester's get ends now
        reply = replies.get(timeout=WAIT_S)
        assert reply.ok is not None
        kind, agent = P.parse_key(RUN, str(reply.ok.key_expr))
        assert (kind, agent) == (KeyKind.GOSSIP, 2)
        assert P.LOCKSTEP.decode_reply(agent, reply.ok.payload.to_bytes(), CTX) == answer
    finally:
        querier.undeclare()
        queryable.undeclare()


@pytest.mark.zenoh
def test_liveliness_token_appears_and_disappears_when_its_session_closes(router, clients):
    endpoint = router
    watcher_session, _ = clients
    alive = P.alive_key(RUN, 3)
    changes: queue.Queue = queue.Queue()
    # history=True: a token declared before this watcher reached the router is reported too.
    watcher = watcher_session.liveliness().declare_subscriber(
        P.agent_wildcard(RUN, KeyKind.ALIVE),
        lambda sample: changes.put((str(sample.key_expr), sample.kind)), history=True)
    try:
        agent = zenoh.open(zenoh_io.client_config(endpoint))
        try:
            token = agent.liveliness().declare_token(alive)  # noqa: F841 (dropping it undeclares)
            assert changes.get(timeout=WAIT_S) == (alive, zenoh.SampleKind.PUT)
        finally:
            agent.close()
        while (change := changes.get(timeout=WAIT_S)) != (alive, zenoh.SampleKind.DELETE):
            assert change == (alive, zenoh.SampleKind.PUT)  # history and live may both report it
    finally:
        watcher.undeclare()
