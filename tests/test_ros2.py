"""ROS 2 over Zenoh (agents/ros2.py): rmw_zenoh's keys, attachment, CDR and liveliness tokens, and
a robot's pose as an agent's state (``--ros2-bridge``, ``--ros2-pose``).

The layout is checked against rmw_zenoh's, independently of the code under test where it can be:
the PointStamped type hash is the published constant, the CDR is read back by rosbags, the
attachment by ``struct``, the GID is recomputed with xxhash, and the token fields are split at the
positions rmw_zenoh's liveliness keys have.
"""

from __future__ import annotations

import queue
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import xxhash
import zenoh

from agents import launcher, ros2, zenoh_io
from agents.recorder import Recorder
from dpmtl_core import privacy, scenario, seeding
from dpmtl_core.agent_core import AgentCore
from dpmtl_core.setup import Setup
from tests.support import wait_until_matched

REPO = Path(__file__).resolve().parent.parent
#: geometry_msgs/msg/PointStamped's RIHS01 hash as ROS 2 (Iron and later) publishes it.
POINT_HASH = "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897"
POINT_KEY = f"0/dpmtl/agent_1/output/geometry_msgs::msg::dds_::PointStamped_/{POINT_HASH}"
#: The fields of an rmw_zenoh liveliness key, in order (rmw_zenoh's liveliness_utils).
FIELDS = ("admin", "domain", "zid", "nid", "id", "entity", "enclave", "namespace", "node",
          "topic", "type", "hash", "qos")
TIMEOUT_S = 120.0


def fields(token: str) -> dict[str, str]:
    parts = token.split("/")
    assert len(parts) in (9, 13), token
    return dict(zip(FIELDS, parts))


def pose_stamped(x: float, y: float, z: float, stamp_ns: int = 5, frame: str = "world") -> bytes:
    """A geometry_msgs/PoseStamped in CDR, made with rosbags directly."""
    ts = ros2.typestore()
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Pose, Pt, Q = ts.types["geometry_msgs/msg/Pose"], ts.types["geometry_msgs/msg/Point"], \
        ts.types["geometry_msgs/msg/Quaternion"]
    msg = ts.types[ros2.POSE](header=H(stamp=T(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame),
                              pose=Pose(position=Pt(x=x, y=y, z=z), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)))
    return bytes(ts.serialize_cdr(msg, ros2.POSE))


# ---------------------------------------------------------------------------- the wire format

@pytest.mark.core
def test_the_output_key_has_the_domain_the_topic_the_dds_type_and_rosbags_hash():
    assert ros2.type_hash(ros2.POINT) == POINT_HASH
    assert ros2.output_topic(1) == "/dpmtl/agent_1/output"
    assert ros2.topic_key(0, ros2.output_topic(1), ros2.POINT) == POINT_KEY
    assert ros2.topic_key(42, "/robot1/pose/", ros2.POSE).startswith(
        "42/robot1/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_")


@pytest.mark.core
def test_liveliness_tokens_are_laid_out_field_by_field_with_slashes_as_percent():
    node = fields(ros2.node_token(3, "a1b2", 7))
    assert node == {"admin": "@ros2_lv", "domain": "3", "zid": "a1b2", "nid": "0", "id": "0", "entity": "NN",
                    "enclave": "%", "namespace": "%dpmtl", "node": "agent_7"}
    pub = fields(ros2.entity_token("MP", 3, "a1b2", 7, 1, ros2.output_topic(7), ros2.POINT))
    assert {k: pub[k] for k in FIELDS[:9]} == {**node, "id": "1", "entity": "MP"}
    assert pub["topic"] == "%dpmtl%agent_7%output"
    assert (pub["type"], pub["hash"]) == ("geometry_msgs::msg::dds_::PointStamped_", POINT_HASH)
    # reliable, volatile, keep-last 10: only the depth differs from rmw_zenoh's defaults
    reliability, durability, history, deadline, lifespan, liveliness = pub["qos"].split(":")
    assert (reliability, durability, history, deadline, lifespan, liveliness) == ("", "", ",10", ",", ",", ",,")
    sub = fields(ros2.entity_token("MS", 3, "a1b2", 7, 2, "/robot7/pose", ros2.POSE))
    assert (sub["entity"], sub["id"], sub["topic"], sub["type"]) == \
        ("MS", "2", "%robot7%pose", "geometry_msgs::msg::dds_::PoseStamped_")
    with pytest.raises(ValueError, match="MP or MS"):
        ros2.entity_token("SS", 0, "a", 1, 1, "/x", ros2.POINT)


@pytest.mark.core
def test_the_gid_is_xxh3_128_of_the_token_low_half_first():
    token = ros2.entity_token("MP", 0, "a1b2", 1, 1, ros2.output_topic(1), ros2.POINT)
    g = ros2.gid(token)
    value = int.from_bytes(xxhash.xxh3_128_digest(token.encode()), "big")   # canonical form: big endian
    assert len(g) == 16 and g[:8] == (value & (2**64 - 1)).to_bytes(8, "little") \
        and g[8:] == (value >> 64).to_bytes(8, "little")
    assert ros2.gid(token + "x") != g


@pytest.mark.core
def test_the_attachment_is_33_bytes_seq_time_length_gid():
    gid = bytes(range(16))
    packed = ros2.Attachment(7, -3, gid).pack()
    assert len(packed) == 33
    assert struct.unpack("<q", packed[:8])[0] == 7 and struct.unpack("<q", packed[8:16])[0] == -3
    assert packed[16] == 0x10 and packed[17:] == gid
    assert ros2.Attachment.unpack(packed) == ros2.Attachment(7, -3, gid)
    for bad, reason in ((None, "without an attachment"), (packed[:32], "32 bytes, not 33"),
                        (packed[:16] + b"\x0f" + gid, "GID length byte 0x0f")):
        with pytest.raises(ros2.Ros2Error, match=reason):
            ros2.Attachment.unpack(bad)


@pytest.mark.core
def test_an_output_is_a_point_stamped_in_cdr_that_rosbags_reads_back():
    stamp = 1_765_000_000_123_456_789
    payload = ros2.encode_point([1.5, -2.25], stamp)
    assert payload[:4] == b"\x00\x01\x00\x00"
    msg = ros2.typestore().deserialize_cdr(payload, ros2.POINT)
    assert (msg.point.x, msg.point.y, msg.point.z) == (1.5, -2.25, 0.0)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_765_000_000, 123_456_789,
                                                                                     "world")
    assert ros2.decode_position(ros2.POINT, payload) == ros2.Position((1.5, -2.25, 0.0), stamp, "world")
    with pytest.raises(ValueError, match="1 to 3 coordinates"):
        ros2.encode_point([1, 2, 3, 4], stamp)


@pytest.mark.core
def test_a_pose_is_read_from_pose_stamped_and_bad_samples_are_refused_with_their_reason():
    assert ros2.decode_position(ros2.POSE, pose_stamped(3.0, -4.0, 0.5, 10**9 + 2)) == \
        ros2.Position((3.0, -4.0, 0.5), 10**9 + 2, "world")
    good = ros2.topic_key(0, "/robot1/pose", ros2.POSE)
    assert ros2.key_type(good, 0, "/robot1/pose") == ros2.POSE
    refused = {
        good.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64: "another definition of the type",
        "0/robot1/pose/nav_msgs::msg::dds_::Odometry_/RIHS01_" + "1" * 64: "a pose is read from",
        "1/robot1/pose/x/y": "not a data key",
    }
    for key, reason in refused.items():
        with pytest.raises(ros2.Ros2Error, match=reason):
            ros2.key_type(key, 0, "/robot1/pose")
    with pytest.raises(ros2.Ros2Error, match="not the CDR little-endian header"):
        ros2.decode_position(ros2.POSE, b"\x00\x00\x00\x00" + pose_stamped(1, 2, 3)[4:])
    with pytest.raises(ros2.Ros2Error, match="cannot be read as CDR"):
        ros2.decode_position(ros2.POSE, pose_stamped(1, 2, 3)[:20])


@pytest.mark.core
def test_names_domains_and_the_missing_extra_are_said_in_one_line(monkeypatch):
    for name in ("robot1/pose", "/robot1/", "/1robot/pose", "/robot 1", "/"):
        with pytest.raises(ros2.Ros2Error, match="absolute ROS 2 topic name"):
            ros2.check_topic(name)
    assert ros2.check_topic("/robot_1/pose") == "/robot_1/pose"
    assert ros2.flag_problem(233, 2) == "--ros2-bridge: a ROS domain id is 0..232, got 233"
    assert ros2.flag_problem(0, 4).startswith("--ros2-bridge: the scenario has dim = 4")
    assert ros2.flag_problem(0, 2, ["pose"]).startswith("--ros2-pose: 'pose' is not an absolute")
    assert ros2.flag_problem(0, 2, ["/robot1/pose"]) is None
    monkeypatch.setitem(sys.modules, "rosbags", None)   # as if the extra were not installed
    assert ros2.flag_problem(0, 2) == ("--ros2-bridge needs the ros2 extra (rosbags not installed): "
                                       "pip install 'dpmtl[ros2]'")


@pytest.mark.core
@pytest.mark.parametrize("argv, message", [
    (["--ros2-pose", "1=/robot1/pose"], "--ros2-pose: only with --ros2-bridge [DOMAIN]"),
    (["--ros2-bridge", "--transport", "inproc"], "--ros2-bridge: only with lock-step agent processes over Zenoh"),
    (["--ros2-bridge", "--secure"], "--ros2-bridge: not with --secure"),
    (["--ros2-bridge", "--ros2-pose", "5=/robot5/pose"], "--ros2-pose: no agent 5 in case_study (ids 1..4)"),
    (["--ros2-bridge", "--ros2-pose", "1"], "--ros2-pose: expected AGENT=TOPIC like 1=/robot1/pose"),
    (["--ros2-bridge", "--ros2-pose", "1=robot1"], "--ros2-pose: 'robot1' is not an absolute ROS 2 topic name"),
    (["--ros2-bridge", "300"], "--ros2-bridge: a ROS domain id is 0..232, got 300"),
    (["--ros2-bridge"], "--ros2-bridge needs the ros2 extra (rosbags not installed): pip install 'dpmtl[ros2]'"),
])
def test_bad_ros2_flags_exit_2_with_one_line_before_anything_starts(argv, message, capsys, monkeypatch, tmp_path):
    if argv == ["--ros2-bridge"]:
        monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(SystemExit) as exit_:
        launcher.main([*argv, "--out", str(tmp_path)])
    assert exit_.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert list(tmp_path.iterdir()) == []


@pytest.mark.core
def test_the_launcher_hands_each_agent_its_ros2_flags(tmp_path):
    from agents import __main__ as agent_cli
    from agents.supervise import Signals

    opts = launcher.RunOptions(scenario="case_study", ros2_bridge=4, ros2_pose=((2, "/robot2/pose"),))
    run = launcher._ZenohRun(scenario.load("case_study"), opts, "r1", tmp_path / "r1", Signals())
    assert (run.ros2(1), run.ros2(2)) == ((4, None), (4, "/robot2/pose"))
    for agent in (1, 2):
        cmd = launcher.agent_command(agent, "case_study", "r1", "tcp/127.0.0.1:7447", ros2=run.ros2(agent))
        args = agent_cli.parser().parse_args(cmd[3:])
        assert (args.ros2_bridge, args.ros2_pose) == run.ros2(agent)
    plain = launcher._ZenohRun(scenario.load("case_study"), launcher.RunOptions(scenario="case_study"), "r1",
                               tmp_path / "r1", Signals())
    assert plain.ros2(1) is None and "--ros2-bridge" not in launcher.agent_command(1, "s", "r1", "tcp/h:1")


@pytest.mark.core
def test_a_measured_state_replaces_the_plant_and_is_privatized_with_the_seeded_noise():
    sc = scenario.load("case_study").with_run(steps=3)
    core = AgentCore(sc, 2, Setup.of(sc))
    spec = sc.agents[1]
    noise = privacy.GaussianNoise(privacy.agent_sigma(spec, sc.mechanism), sc.dim,
                                  seeding.generator(sc.seed, "privacy_noise", 2))
    pose = np.array([12.5, -3.0])
    core.measure(pose)
    core.start_step(0.0)
    assert np.array_equal(core.y, spec.c * pose + noise.draw())
    with pytest.raises(RuntimeError, match="between steps only"):
        core.measure(pose)
    with pytest.raises(ValueError, match="2 finite coordinates"):
        AgentCore(sc, 2, Setup.of(sc)).measure([1.0, float("nan")])


# ------------------------------------------------------------------------- over a real router

ROBOT_PERIOD_S = 0.02
ROBOT_POSE = (12.5, -3.0, 0.75)


@pytest.mark.zenoh
def test_a_bridge_sends_each_step_once_and_keeps_the_latest_valid_pose(router):
    """On a real session: a step's output repeated (a heartbeat) is not sent again, sequence
    numbers count what was sent; a pose outside the scenario's bound is refused with its reason
    and the latest valid one is kept."""
    got: queue.Queue = queue.Queue()
    with zenoh.open(zenoh_io.client_config(router)) as agent, zenoh.open(zenoh_io.client_config(router)) as robot:
        robot.declare_subscriber(f"5/{ros2.output_topic(3).strip('/')}/**",
                                 lambda s: got.put(s.attachment.to_bytes()))
        bridge = ros2.Bridge(agent, 3, 5, 2, 100.0, "/robot3/pose")
        wait_until_matched(bridge.publisher, TIMEOUT_S)
        assert [bridge.publish(t, (1.0, 2.0)) for t in (0, 0, 1, 0, 2)] == [True, False, True, False, True]
        assert [struct.unpack("<q", got.get(timeout=TIMEOUT_S)[:8])[0] for _ in range(3)] == [1, 2, 3]
        key, gid = ros2.topic_key(5, "/robot3/pose", ros2.POINT), bytes(16)
        poses = robot.declare_publisher(key)
        wait_until_matched(poses, TIMEOUT_S)
        for seq, xyz in enumerate(((1.0, 2.0, 0.0), (150.0, 0.0, 0.0), (-4.0, 7.5, 9.0)), start=1):
            poses.put(ros2.encode_point(xyz, 1), attachment=ros2.Attachment(seq, 1, gid).pack())
        deadline = time.monotonic() + TIMEOUT_S
        while not np.array_equal(bridge.pose(), [-4.0, 7.5]):   # the three arrive in order
            assert time.monotonic() < deadline, bridge.pose()
            time.sleep(0.01)
        assert bridge.take_rejected() == [("position (150.0, 0.0) is outside the scenario's bound |s_d| <= 100",
                                           key)]
        assert bridge.take_rejected() == []


def play_robot(session: zenoh.Session, stop: threading.Event) -> None:
    """A robot's localization in rmw_zenoh's format on ``/robot1/pose``, every ROBOT_PERIOD_S until
    ``stop``: each round a PoseStamped of another definition (type hash), one without an
    attachment, then the robot's pose as rmw_zenoh sends it."""
    key = ros2.topic_key(0, "/robot1/pose", ros2.POSE)
    other = key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    payload, gid, seq = pose_stamped(*ROBOT_POSE), bytes(range(16)), 0
    while not stop.wait(ROBOT_PERIOD_S):
        seq += 1
        session.put(other, payload, attachment=ros2.Attachment(seq, time.time_ns(), gid).pack())
        session.put(key, payload)
        session.put(key, payload, attachment=ros2.Attachment(seq, time.time_ns(), gid).pack())

@pytest.mark.zenoh
def test_an_agent_publishes_ros2_samples_and_takes_its_state_from_a_robots_pose(router, tmp_path):
    """Agent 1 of the case study alone (its neighbours never come), with ``--ros2-bridge 0
    --ros2-pose /robot1/pose``. A plain Zenoh session plays the ROS 2 side: it watches the
    liveliness tokens, plays a robot publishing its pose (:func:`play_robot`, with malformed
    samples in between) and reads the agent's output topic. Every output must be the robot's
    (x, y) plus the agent's seeded DP noise, in CDR that rosbags reads, with rmw_zenoh's
    attachment; the truth records hold the pose as the state; the malformed samples are
    refused with their reasons."""
    sc = scenario.load("case_study").with_run(steps=3)
    run_id = "ros2-pose"
    tokens: queue.Queue = queue.Queue()
    samples: queue.Queue = queue.Queue()
    session = zenoh.open(zenoh_io.client_config(router))
    recorder = proc = robot = None
    stop = threading.Event()
    try:
        session.liveliness().declare_subscriber("@ros2_lv/0/**", lambda s: tokens.put((str(s.key_expr), s.kind)),
                                                history=True)
        session.declare_subscriber(f"0/{ros2.output_topic(1).strip('/')}/**", lambda s: samples.put(
            (str(s.key_expr), s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else None)))
        recorder = Recorder(sc, run_id, router, tmp_path / run_id).start()
        for i in (2, 3, 4):
            recorder.agent_exited(i)
        robot = threading.Thread(target=play_robot, args=(session, stop), daemon=True)
        robot.start()
        started = time.time_ns()
        with open(tmp_path / "agent1.log", "w") as out:
            proc = subprocess.Popen(launcher.agent_command(1, "case_study", run_id, router, sc.steps, sc.seed,
                                                           ros2=(0, "/robot1/pose")) + ["--barrier-timeout", "2"],
                                    cwd=REPO, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        puts: dict[str, str] = {}   # entity kind -> its token
        deadline = time.monotonic() + TIMEOUT_S
        while "MS" not in puts:
            key, kind = tokens.get(timeout=max(deadline - time.monotonic(), 0.0))
            if kind == zenoh.SampleKind.PUT:
                puts[fields(key)["entity"]] = key
        assert recorder.wait(TIMEOUT_S), (tmp_path / "agent1.log").read_text()
        assert proc.wait(TIMEOUT_S) == 0, (tmp_path / "agent1.log").read_text()
        recorder.wait_for_ends([1])   # as the launcher waits: its last record may come after its token went
        got = [samples.get(timeout=TIMEOUT_S) for _ in range(sc.steps)]
        deleted: set[str] = set()
        while deleted != set(puts.values()):   # the tokens go with the process
            key, kind = tokens.get(timeout=TIMEOUT_S)
            if kind == zenoh.SampleKind.DELETE:
                deleted.add(key)
    finally:
        stop.set()
        if robot is not None:
            robot.join(TIMEOUT_S)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        if recorder is not None:
            recorder.close()
        session.close()
    ended = time.time_ns()
    assert samples.empty()   # one sample per step
    # the tokens: the node, its publisher and its subscription, of one session, field by field
    node, pub, sub = (fields(puts[k]) for k in ("NN", "MP", "MS"))
    common = {"admin": "@ros2_lv", "domain": "0", "nid": "0", "enclave": "%", "namespace": "%dpmtl",
              "node": "agent_1", "zid": node["zid"]}
    for token, (entity, id_) in ((node, ("NN", "0")), (pub, ("MP", "1")), (sub, ("MS", "2"))):
        assert {k: token[k] for k in FIELDS[:9]} == {**common, "entity": entity, "id": id_}
    assert (pub["topic"], pub["type"], pub["hash"], pub["qos"]) == \
        ("%dpmtl%agent_1%output", "geometry_msgs::msg::dds_::PointStamped_", POINT_HASH, "::,10:,:,:,,")
    assert (sub["topic"], sub["type"], sub["hash"]) == \
        ("%robot1%pose", "geometry_msgs::msg::dds_::PoseStamped_", ros2.type_hash(ros2.POSE))
    gid = xxhash.xxh3_128_intdigest(puts["MP"].encode()).to_bytes(16, "little")
    # the outputs: rmw_zenoh's key, attachment and CDR; each the pose plus the seeded noise
    spec = sc.agents[0]
    noise = privacy.GaussianNoise(privacy.agent_sigma(spec, sc.mechanism), sc.dim,
                                  seeding.generator(sc.seed, "privacy_noise", 1))
    measured = ROBOT_POSE[:2]
    records = sorted(recorder.records, key=lambda r: r.t)
    assert [r.t for r in records] == list(range(sc.steps))
    for t, (key, payload, attachment) in enumerate(got):
        assert key == POINT_KEY
        assert attachment is not None and len(attachment) == 33 and attachment[16] == 0x10
        seq, stamp = struct.unpack("<qq", attachment[:16])
        assert seq == t + 1 and started <= stamp <= ended and attachment[17:] == gid
        msg = ros2.typestore().deserialize_cdr(payload, ros2.POINT)
        expected = spec.c * np.array(measured) + noise.draw()
        assert (msg.point.x, msg.point.y, msg.point.z) == (expected[0], expected[1], 0.0)
        assert msg.header.frame_id == "world"
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
        assert records[t].s == measured and records[t].y == tuple(expected)
    # the malformed pose samples: refused with their reasons, recorded as bad messages
    pose_key = ros2.topic_key(0, "/robot1/pose", ros2.POSE)
    other = pose_key.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    why = {other: "another definition of the type", pose_key: "sample without an attachment"}
    bad = [e.detail for e in recorder.events if e.kind == "bad_message"]
    assert bad and {d["kind"] for d in bad} == {"ros2_pose"} and {d["key"] for d in bad} == set(why)
    assert all(why[d["key"]] in d["reason"] for d in bad)
