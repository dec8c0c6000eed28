"""ROS 2 over Zenoh: an agent's DP output as a ROS 2 topic in rmw_zenoh's wire format, and a
robot's pose read from one (``--ros2-bridge [DOMAIN]``, ``--ros2-pose TOPIC``; README, "ROS 2").

rmw_zenoh (ROS 2's Zenoh middleware, the format of Jazzy's later releases and of Kilted) maps a
ROS 2 publisher onto a Zenoh publisher. What a ROS 2 node on the same Zenoh network sees:

* **data key** ``<domain>/<topic without its outer slashes>/<pkg>::msg::dds_::<Type>_/<hash>``,
  where ``<hash>`` is the type's RIHS01 hash (``RIHS01_`` and 64 hex digits), here computed by
  rosbags (``Typestore.hash_rihs01``) from its Jazzy type store;
* **payload**: the message in CDR, little endian, starting with the encapsulation header
  ``00 01 00 00`` (rosbags' ``serialize_cdr``);
* **attachment**, 33 bytes: the sequence number (int64 LE, from 1 per publisher), the source time
  (int64 LE, ns since the epoch), the byte 0x10 (the GID's length) and the 16-byte GID. rmw_zenoh
  drops samples without it;
* **liveliness tokens** (the ROS graph: ``ros2 node list``, ``ros2 topic list``)
  ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS>/<enclave>/<namespace>/<node>``, with
  ``/<topic>/<type>/<hash>/<qos>`` after it for a publisher (MP) or subscription (MS); a ``/``
  inside a field is written ``%``. The GID of an entity is the XXH3-128 hash of its token's key
  (low 64 bits first, little endian), as rmw_zenoh computes it, so that the GID a sample carries
  is the one a ROS 2 node derives from the publisher's token.

Agent i is the node ``/dpmtl/agent_<i>`` (namespace :data:`NAMESPACE`) and publishes its output
ỹ_i[t] on :func:`output_topic` as a ``geometry_msgs/msg/PointStamped`` (x, y, z: the first three
coordinates, 0 where the state has fewer; the header's stamp: when it was published; frame
:data:`FRAME_ID`), once per step (a repeated output of the same step is not sent again). With
``--ros2-pose TOPIC`` it also subscribes to TOPIC, a ``PoseStamped`` or ``PointStamped`` (the
type is read from the key, its hash checked), and the position of the latest valid sample is the
agent's measured state (:meth:`Bridge.pose`).

The helpers are pure (no session, no clock) and testable without a network; :class:`Bridge` is
the part declared on an agent's Zenoh session. rosbags and xxhash are the ``ros2`` extra,
imported only when used: :func:`missing` says which is absent.
"""

from __future__ import annotations

import functools
import re
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

#: The ROS 2 distribution whose type store gives the message definitions and their hashes.
DISTRIBUTION = "ROS2_JAZZY"
#: The node namespace of every agent; agent i is the node ``/dpmtl/agent_<i>``.
NAMESPACE = "/dpmtl"
#: The ``header.frame_id`` of a published output: the scenario's plane, in its state units.
FRAME_ID = "world"
#: The published type.
POINT = "geometry_msgs/msg/PointStamped"
#: The types ``--ros2-pose`` reads, and where their position is.
POSE = "geometry_msgs/msg/PoseStamped"
POSE_TYPES = (POSE, POINT)
#: ROS domain ids dpmtl accepts (ROS 2's documented range).
MAX_DOMAIN = 232
#: The QoS field of a token for reliable, volatile, keep-last 10 (rclcpp's default profile): each
#: policy that equals rmw_zenoh's default (reliable, volatile, keep-last, infinite times) is left
#: empty, so only the depth (rmw_zenoh's default is 42) is written.
QOS = "::,10:,:,:,,"
#: Entity ids inside an agent's session: the node, its output publisher, its pose subscription.
NODE_ID, PUBLISHER_ID, SUBSCRIPTION_ID = 0, 1, 2
#: The enclave field (ROS 2's default enclave ``/``).
ENCLAVE = "/"
#: The attachment: int64 LE sequence number, int64 LE source time (ns), the GID's length, the GID.
ATTACHMENT = struct.Struct("<qqB16s")
GID_SIZE = 16
#: CDR little endian, no options: the first four bytes of every payload.
CDR_HEADER = b"\x00\x01\x00\x00"
#: The extra that holds the libraries this module needs.
EXTRA = "pip install 'dpmtl[ros2]'"

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class Ros2Error(ValueError):
    """A sample or a name that is not in rmw_zenoh's format: the reason, for a ``bad_message``."""


def missing() -> str | None:
    """Why the ROS 2 bridge cannot run here (a library of the ``ros2`` extra is missing), or None."""
    absent = []
    for module in ("rosbags", "xxhash"):
        try:
            __import__(module)
        except ImportError:
            absent.append(module)
    if not absent:
        return None
    return f"needs the ros2 extra ({', '.join(absent)} not installed): {EXTRA}"


def flag_problem(domain: int, dim: int, topics: Iterable[str] = ()) -> str | None:
    """What is wrong with ``--ros2-bridge DOMAIN`` and ``--ros2-pose TOPIC`` for a scenario of
    dimension ``dim`` (one line naming the flag), or None."""
    problem = missing()
    if problem:
        return f"--ros2-bridge {problem}"
    try:
        check_domain(domain)
    except Ros2Error as e:
        return f"--ros2-bridge: {e}"
    if not 1 <= dim <= 3:
        return f"--ros2-bridge: the scenario has dim = {dim}; a geometry_msgs/PointStamped carries at most 3"
    for topic in topics:
        try:
            check_topic(topic)
        except Ros2Error as e:
            return f"--ros2-pose: {e}"
    return None


# -- names and keys -----------------------------------------------------------------------------

def check_topic(name: str) -> str:
    """``name`` if it is an absolute ROS 2 topic name (``/robot1/pose``); Ros2Error otherwise."""
    if not name.startswith("/") or name == "/" or name.endswith("/") \
            or not all(_NAME.fullmatch(token) for token in name[1:].split("/")):
        raise Ros2Error(f"{name!r} is not an absolute ROS 2 topic name (e.g. /robot1/pose: tokens of "
                        f"letters, digits and _, not starting with a digit)")
    return name


def check_domain(domain: int) -> int:
    """``domain`` if it is a ROS domain id (0..:data:`MAX_DOMAIN`); Ros2Error otherwise."""
    if not 0 <= domain <= MAX_DOMAIN:
        raise Ros2Error(f"a ROS domain id is 0..{MAX_DOMAIN}, got {domain}")
    return domain


def node_name(agent: int) -> str:
    """Agent ``agent``'s ROS 2 node name (in :data:`NAMESPACE`)."""
    return f"agent_{agent}"


def output_topic(agent: int) -> str:
    """The topic of agent ``agent``'s DP output: ``/dpmtl/agent_<i>/output`` (the node's ``~/output``)."""
    return f"{NAMESPACE}/{node_name(agent)}/output"


def dds_type(msgtype: str) -> str:
    """rmw_zenoh's name of ``pkg/msg/Type`` in keys and tokens: ``pkg::msg::dds_::Type_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@functools.cache
def typestore() -> Any:
    """rosbags' type store of :data:`DISTRIBUTION` (loaded once; about half a second)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(getattr(Stores, DISTRIBUTION))


@functools.cache
def type_hash(msgtype: str) -> str:
    """The RIHS01 hash of ``msgtype`` (``RIHS01_<64 hex>``), computed by rosbags."""
    return typestore().hash_rihs01(msgtype)


def topic_key(domain: int, topic: str, msgtype: str) -> str:
    """The Zenoh key of ``topic`` carrying ``msgtype`` in ROS domain ``domain``."""
    return f"{domain}/{topic.strip('/')}/{dds_type(msgtype)}/{type_hash(msgtype)}"


def topic_wildcard(domain: int, topic: str) -> str:
    """The key expression of ``topic`` in ``domain`` with any type (the last two chunks)."""
    return f"{domain}/{topic.strip('/')}/*/*"


def key_type(key: str, domain: int, topic: str) -> str:
    """The ROS type (``pkg/msg/Type``) that a data key of ``topic`` names, its hash checked
    against rosbags'; Ros2Error if the key is not one of :data:`POSE_TYPES` with that hash."""
    prefix = f"{domain}/{topic.strip('/')}/"
    parts = key[len(prefix):].split("/") if key.startswith(prefix) else []
    if len(parts) != 2:
        raise Ros2Error(f"{key!r} is not a data key of {topic} in domain {domain}")
    for msgtype in POSE_TYPES:
        if parts[0] == dds_type(msgtype):
            if parts[1] != type_hash(msgtype):
                raise Ros2Error(f"{msgtype} with type hash {parts[1][:80]}, not {type_hash(msgtype)} "
                                f"({DISTRIBUTION}'s definition): another definition of the type")
            return msgtype
    raise Ros2Error(f"type {parts[0][:80]} on {topic}: a pose is read from {' or '.join(POSE_TYPES)}")


def mangle(name: str) -> str:
    """A name as a token field: each ``/`` written ``%``."""
    return name.replace("/", "%")


def node_token(domain: int, zid: str, agent: int) -> str:
    """The liveliness key of agent ``agent``'s node, declared by the session ``zid``."""
    return "/".join(["@ros2_lv", str(domain), zid, str(NODE_ID), str(NODE_ID), "NN", mangle(ENCLAVE),
                     mangle(NAMESPACE), node_name(agent)])


def entity_token(kind: str, domain: int, zid: str, agent: int, entity: int, topic: str, msgtype: str,
                 qos: str = QOS) -> str:
    """The liveliness key of a publisher (``kind`` ``"MP"``) or subscription (``"MS"``) of agent
    ``agent``'s node on ``topic`` with ``msgtype``."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"kind must be MP or MS, got {kind!r}")
    node = node_token(domain, zid, agent).split("/")
    node[4], node[5] = str(entity), kind
    return "/".join([*node, mangle(topic), dds_type(msgtype), type_hash(msgtype), qos])


def gid(token: str) -> bytes:
    """The GID of the entity whose liveliness key is ``token``: XXH3-128 of the key, low half
    first, little endian (rmw_zenoh's)."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode("utf-8")).to_bytes(GID_SIZE, "little")


# -- attachment and payloads ----------------------------------------------------------------------

@dataclass(frozen=True)
class Attachment:
    """What rides with every sample: its sequence number, source time (ns since the epoch) and
    the publisher's GID."""

    seq: int
    stamp_ns: int
    gid: bytes

    def pack(self) -> bytes:
        """The 33 bytes of the attachment."""
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"a GID has {GID_SIZE} bytes, got {len(self.gid)}")
        return ATTACHMENT.pack(self.seq, self.stamp_ns, GID_SIZE, self.gid)

    @classmethod
    def unpack(cls, data: bytes | None) -> "Attachment":
        """The attachment in ``data``; Ros2Error if it is not rmw_zenoh's 33 bytes."""
        if data is None:
            raise Ros2Error("sample without an attachment (rmw_zenoh sends sequence number, time and GID)")
        if len(data) != ATTACHMENT.size:
            raise Ros2Error(f"attachment of {len(data)} bytes, not {ATTACHMENT.size}")
        seq, stamp, size, source = ATTACHMENT.unpack(data)
        if size != GID_SIZE:
            raise Ros2Error(f"attachment: GID length byte {size:#04x}, not {GID_SIZE:#04x}")
        return cls(seq, stamp, source)


def encode_point(values: Any, stamp_ns: int, frame_id: str = FRAME_ID) -> bytes:
    """A ``PointStamped`` in CDR: ``values`` (1 to 3 coordinates; z, y then 0) stamped ``stamp_ns``."""
    v = [float(x) for x in np.asarray(values, dtype=float).ravel()]
    if not 1 <= len(v) <= 3:
        raise ValueError(f"a PointStamped holds 1 to 3 coordinates, got {len(v)}")
    v += [0.0] * (3 - len(v))
    ts = typestore()
    T, H = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    Pt, Ps = ts.types["geometry_msgs/msg/Point"], ts.types[POINT]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    msg = Ps(header=H(stamp=T(sec=sec, nanosec=nsec), frame_id=frame_id), point=Pt(x=v[0], y=v[1], z=v[2]))
    return bytes(ts.serialize_cdr(msg, POINT))


@dataclass(frozen=True)
class Position:
    """A position read from a ``PointStamped`` or ``PoseStamped``: (x, y, z), its header's stamp
    (ns) and frame."""

    xyz: tuple[float, float, float]
    stamp_ns: int
    frame_id: str


def decode_position(msgtype: str, payload: bytes) -> Position:
    """The position in a CDR ``payload`` of ``msgtype`` (one of :data:`POSE_TYPES`); Ros2Error if
    it cannot be read."""
    if msgtype not in POSE_TYPES:
        raise Ros2Error(f"a pose is read from {' or '.join(POSE_TYPES)}, not {msgtype}")
    if payload[:4] != CDR_HEADER:
        raise Ros2Error(f"payload starts with {payload[:4].hex()}, not the CDR little-endian header 00010000")
    try:
        msg = typestore().deserialize_cdr(payload, msgtype)
    except Exception as e:  # rosbags raises several kinds on a short or garbled buffer
        raise Ros2Error(f"{msgtype}: cannot be read as CDR: {type(e).__name__}: {str(e)[:120]}") from None
    p = msg.point if msgtype == POINT else msg.pose.position
    stamp = msg.header.stamp
    return Position((float(p.x), float(p.y), float(p.z)), stamp.sec * 1_000_000_000 + stamp.nanosec,
                    msg.header.frame_id)


# -- the part on an agent's session ---------------------------------------------------------------

class Bridge:
    """Agent ``agent``'s ROS 2 entities on ``session`` in ``domain``: its node, the publisher of its
    output and, with ``pose_topic``, the subscription to its robot's pose.

    ``dim`` and ``bound`` are the scenario's: a pose is the first ``dim`` coordinates of its
    position and must lie in the public bound |s_d| ≤ ``bound``. The subscription's callback
    (Zenoh's thread) only decodes and keeps the latest valid pose, or the reason for refusing a
    sample; the agent's loop takes them (:meth:`pose`, :meth:`take_rejected`).
    """

    def __init__(self, session: zenoh.Session, agent: int, domain: int, dim: int, bound: float,
                 pose_topic: str | None = None) -> None:
        if not 1 <= dim <= 3:
            raise ValueError(f"a PointStamped carries at most 3 coordinates; the scenario has dim = {dim}")
        self.agent, self.domain, self.dim, self.bound = agent, check_domain(domain), dim, float(bound)
        self.pose_topic = None if pose_topic is None else check_topic(pose_topic)
        zid = str(session.zid())
        self.key = topic_key(domain, output_topic(agent), POINT)
        self.tokens = [node_token(domain, zid, agent),
                       entity_token("MP", domain, zid, agent, PUBLISHER_ID, output_topic(agent), POINT)]
        self.gid = gid(self.tokens[1])
        self.seq = 0
        self.last_t = -1
        self._lock = threading.Lock()
        self._pose: np.ndarray | None = None
        self._have_pose = threading.Event()
        self._rejected: list[tuple[str, str]] = []
        self.publisher = session.declare_publisher(self.key, reliability=zenoh.Reliability.RELIABLE)
        self.entities: list[Any] = [self.publisher]
        if self.pose_topic is not None:
            self.pose_key = topic_wildcard(domain, self.pose_topic)
            self.tokens.append(entity_token("MS", domain, zid, agent, SUBSCRIPTION_ID, self.pose_topic, POSE))
            self.entities.append(session.declare_subscriber(self.pose_key, self._on_pose))
        live = session.liveliness()
        self.entities += [live.declare_token(t) for t in self.tokens]

    def publish(self, t: int, y: Any) -> bool:
        """Publish output ỹ[t] once (a repeat of step t or earlier is not sent again); True if sent."""
        if t <= self.last_t:
            return False
        self.last_t = t
        self.seq += 1
        stamp = time.time_ns()
        self.publisher.put(encode_point(y, stamp), attachment=Attachment(self.seq, stamp, self.gid).pack())
        return True

    def _on_pose(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            Attachment.unpack(sample.attachment.to_bytes() if sample.attachment is not None else None)
            position = decode_position(key_type(key, self.domain, self.pose_topic), sample.payload.to_bytes())
            s = np.array(position.xyz[:self.dim])
            if not np.all(np.isfinite(s)) or np.any(np.abs(s) > self.bound):
                raise Ros2Error(f"position {position.xyz[:self.dim]} is outside the scenario's bound "
                                f"|s_d| <= {self.bound:g}")
        except Ros2Error as e:
            with self._lock:
                self._rejected.append((str(e), key))
            return
        with self._lock:
            self._pose = s
        self._have_pose.set()

    def wait_for_pose(self, timeout: float) -> bool:
        """Wait at most ``timeout`` s for the first valid pose; True once there is one."""
        return self._have_pose.wait(timeout)

    def pose(self) -> np.ndarray | None:
        """The latest valid pose (the first ``dim`` coordinates), or None before the first."""
        with self._lock:
            return None if self._pose is None else self._pose.copy()

    def take_rejected(self) -> list[tuple[str, str]]:
        """(reason, key) of every pose sample refused since the last call."""
        with self._lock:
            out, self._rejected = self._rejected, []
        return out


__all__ = ["Attachment", "Bridge", "CDR_HEADER", "DISTRIBUTION", "FRAME_ID", "NAMESPACE", "POINT", "POSE",
           "POSE_TYPES", "Position", "QOS", "Ros2Error", "check_domain", "check_topic", "decode_position",
           "dds_type", "encode_point", "entity_token", "flag_problem", "gid", "key_type", "mangle", "missing", "node_name",
           "node_token", "output_topic", "topic_key", "topic_wildcard", "type_hash"]
