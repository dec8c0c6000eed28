"""The run as Foxglove channels: the live view of ``--foxglove`` and the MCAP file of ``dpmtl export
--format mcap`` write the same channels from the same step records (README, "Watching a run").

Channels, in the plane of the first two coordinates (frame ``world``, z = 0):

* ``/agent/<i>/output``: ỹ_i[t], the agent's published DP output (JSON ``{t, y}``);
* ``/agent/<i>/zeta``: its consensus estimate ζ_i[t], its own estimate z_i[t] and the error bound
  ρ[t] (JSON ``{t, zeta, estimate, rho}``);
* ``/agent/<i>/state``: its true state and input (JSON ``{t, s, u}``), from the evaluation stream;
* ``/centroid``: the true centroid η[t] (JSON ``{t, eta}``), from the same stream;
* ``/certificate``: per step, whether every agent certified γ_min, and per agent its certificate,
  confidence, planned robustness and MILP status (JSON);
* ``/events``: the run's events as ``foxglove.Log``;
* ``/regions``: the scenario's regions and the bound as a ``SceneUpdate`` of line primitives;
* ``/scene``: a ``SceneUpdate`` per step: per agent ỹ_i (small sphere), ζ_i with ρ as a disc, the
  true position and the last :data:`TRAIL` steps of its true path, and the true centroid;
* ``/agent/<i>/plan``: in the in-process simulation only, the agent's planned path, the planned
  true states of its MILP from s_i[t] on (JSON ``{t, states}``; also a thin line in ``/scene``).

The view holds what the recorder holds and nothing more: the step records of the evaluation
stream (true states included, as in the run log) and the events. An agent's MILP plan never leaves
its process (README, "The privacy boundary"), so over Zenoh no channel carries it; the in-process
simulator runs every agent in the launcher's process, which has the plans. With ``ros2``, each agent's
DP output and ζ_i are also written as ``geometry_msgs/msg/PointStamped`` (CDR, ``ros2msg`` schema)
on ``/dpmtl/agent_<i>/output`` and ``/dpmtl/agent_<i>/zeta`` (ROS 2 names may not start a token
with a digit).

foxglove-sdk (the ``viz`` extra) and rosbags (the ``ros2`` extra) are imported only here and only
when asked for; :func:`require` turns their absence into one line naming the extra.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Iterable, Sequence

from dpmtl_core.messages import Event, StepRecord

log = logging.getLogger("dpmtl.live_view")

#: ``--foxglove`` without a port.
DEFAULT_PORT = 8765
#: Steps of each agent's true path drawn in ``/scene`` (the whole path is on ``/agent/<i>/state``).
TRAIL = 40
#: Events that are shown as warnings.
WARNINGS = frozenset({"neighbour_lost", "bad_message", "fallback", "barrier_timeout", "gossip_failed",
                      "infeasible", "exchange_undone"})
#: The ROS 2 type of the ``ros2`` channels.
POINT_STAMPED = "geometry_msgs/msg/PointStamped"

_COLOURS = ((0.12, 0.47, 0.71), (1.0, 0.50, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.40, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))   # matplotlib's tab10, as the plots


class MissingExtra(RuntimeError):
    """An optional dependency is not installed; the message is the one line to show."""


def require(module: str, extra: str, what: str) -> Any:
    """``module`` imported, or MissingExtra naming ``pip install 'dpmtl[extra]'`` for ``what``."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(f"{what} needs {module.split('.')[0]} (pip install 'dpmtl[{extra}]')") from None


def _vec(name: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}, "description": name}


_SCHEMAS: dict[str, dict[str, Any]] = {
    "output": {"t": {"type": "integer"}, "y": _vec("published DP output, state units")},
    "zeta": {"t": {"type": "integer"}, "zeta": _vec("consensus estimate of the centroid"),
             "estimate": _vec("own estimate z_i"), "rho": _vec("error bound per coordinate")},
    "state": {"t": {"type": "integer"}, "s": _vec("true state"), "u": _vec("applied input")},
    "centroid": {"t": {"type": "integer"}, "eta": _vec("true centroid")},
    "plan": {"t": {"type": "integer"}, "states": {"type": "array", "items": _vec("planned true state"),
                                                  "description": "s_i[t], s_i[t+1], ... as planned"}},
    "certificate": {"t": {"type": "integer"}, "all_certified": {"type": "boolean"},
                    "agents": {"type": "array", "items": {"type": "object", "properties": {
                        "agent": {"type": "integer"}, "certified": {"type": "boolean"},
                        "confidence": {"type": "number"}, "robustness": {"type": "number"},
                        "milp_status": {"type": "string"}}}}},
}


def _json_schema(name: str) -> dict[str, Any]:
    return {"title": f"dpmtl.{name}", "type": "object", "properties": _SCHEMAS[name]}


def _num(v: float) -> float | None:
    """JSON has no NaN or infinity: None for them."""
    return float(v) if math.isfinite(v) else None


def region_segments(scenario: dict[str, Any]) -> list[tuple[str, list[tuple[tuple[float, float], tuple[float, float]]]]]:
    """(name, boundary segments) of each region inside the environment's bound, then the bound
    itself (``bound``): the segments the plots draw (:func:`agents.plots.region_edges`)."""
    from agents.plots import region_edges

    env = scenario.get("environment", {})
    if int(env.get("dim", 2)) < 2:
        return []
    lim = float(env.get("bound", 0.0)) or 100.0
    out = [(str(name), region_edges(spec, lim)) for name, spec in scenario.get("regions", {}).items()]
    corners = [(-lim, -lim), (lim, -lim), (lim, lim), (-lim, lim)]
    out.append(("bound", [(corners[k], corners[(k + 1) % 4]) for k in range(4)]))
    return [(n, e) for n, e in out if e]


class Channels:
    """The run's channels in one foxglove ``Context`` (a live server's or an MCAP file's), and
    what to log on them for the scenario, a step and an event. ``ros2``: the PointStamped
    channels too (needs rosbags); ``plans``: the planned paths' channels too. Not thread-safe:
    one thread logs."""

    def __init__(self, scenario: dict[str, Any], context: Any, *, ros2: bool = False, plans: bool = False) -> None:
        fox = require("foxglove", "viz", "the Foxglove view")
        from foxglove import channels as fc

        self._fox, self.scenario = fox, scenario
        self.agents = [int(a["id"]) for a in scenario.get("agents", [])]
        self.dim = int(scenario.get("environment", {}).get("dim", 2))
        self._scale = (float(scenario.get("environment", {}).get("bound", 0.0)) or 100.0) / 100.0
        ch = lambda topic, name: fox.Channel(topic, schema=_json_schema(name), context=context)  # noqa: E731
        kinds = ("output", "zeta", "state") + (("plan",) if plans else ())
        self._agent = {i: {k: ch(f"/agent/{i}/{k}", k) for k in kinds} for i in self.agents}
        self._plans: dict[int, list[list[float]]] = {}
        self._centroid = ch("/centroid", "centroid")
        self._certificate = ch("/certificate", "certificate")
        self._events = fc.LogChannel("/events", context=context)
        self._regions = fc.SceneUpdateChannel("/regions", context=context)
        self._scene = fc.SceneUpdateChannel("/scene", context=context)
        self._trail: dict[int, deque[Any]] = {i: deque(maxlen=TRAIL) for i in self.agents}   # Point3s
        self._eta_trail: deque[Any] = deque(maxlen=TRAIL)
        self._region_update = self._make_regions()
        self._ros2 = _Ros2(fox, context, self.agents) if ros2 else None

    # -- what is logged --------------------------------------------------------------------------

    def regions(self, log_time: int) -> None:
        """The regions on ``/regions`` (a live view logs them again for late subscribers)."""
        self._regions.log(self._region_update, log_time=log_time)

    def plan(self, agent: int, states: Sequence[Sequence[float]]) -> None:
        """Agent ``agent``'s planned true states of the coming step (shown with that step)."""
        self._plans[agent] = [[float(v) for v in row] for row in states]

    def step(self, t: int, records: Sequence[StepRecord], log_time: int) -> None:
        """Everything of step ``t`` (``records``: the step's records, one per agent present)."""
        rec = sorted(records, key=lambda r: r.agent)
        for r in rec:
            chans = self._agent.get(r.agent)
            if chans is None:
                continue
            chans["output"].log({"t": t, "y": list(r.y)}, log_time=log_time)
            chans["zeta"].log({"t": t, "zeta": list(r.zeta), "estimate": list(r.estimate), "rho": list(r.rho)},
                              log_time=log_time)
            chans["state"].log({"t": t, "s": list(r.s), "u": list(r.u)}, log_time=log_time)
            if r.agent in self._plans and "plan" in chans:
                chans["plan"].log({"t": t, "states": self._plans[r.agent]}, log_time=log_time)
            if self._ros2 is not None:
                self._ros2.step(r, log_time)
        if rec and len(rec) == len(self.agents):
            eta = [sum(r.s[d] for r in rec) / len(rec) for d in range(len(rec[0].s))]
            self._centroid.log({"t": t, "eta": eta}, log_time=log_time)
        else:
            eta = None
        self._certificate.log({"t": t, "all_certified": bool(rec) and all(r.certified for r in rec),
                               "agents": [{"agent": r.agent, "certified": bool(r.certified),
                                           "confidence": _num(r.confidence), "robustness": _num(r.robustness),
                                           "milp_status": r.milp_status} for r in rec]}, log_time=log_time)
        if self.dim >= 2:
            self._scene.log(self._make_scene(rec, eta, log_time), log_time=log_time)

    def event(self, ev: Event, log_time: int) -> None:
        """The event on ``/events`` as a ``Log``: a warning for the kinds of :data:`WARNINGS`."""
        m = self._fox.messages
        detail = ev.detail.get("message") if ev.kind == "infeasible" else None
        text = f"t={ev.t} {ev.kind}: " + (detail or json.dumps(ev.detail, default=str, sort_keys=True))
        self._events.log(m.Log(timestamp=_stamp(m, log_time),
                               level=m.LogLevel.Warning if ev.kind in WARNINGS else m.LogLevel.Info,
                               message=text, name=f"agent {ev.agent}" if ev.agent else "run"), log_time=log_time)

    def note(self, text: str, log_time: int) -> None:
        """A line of the run itself (not of an agent) on ``/events``."""
        m = self._fox.messages
        self._events.log(m.Log(timestamp=_stamp(m, log_time), level=m.LogLevel.Info, message=text, name="run"),
                         log_time=log_time)

    # -- scenes ----------------------------------------------------------------------------------

    def _make_regions(self) -> Any:
        m = self._fox.messages
        entities = []
        for k, (name, edges) in enumerate(region_segments(self.scenario)):
            grey = name == "bound"
            colour = _colour(m, (0.3, 0.3, 0.3) if grey else _COLOURS[(k + 7) % len(_COLOURS)], 1.0)
            points = [m.Point3(x=p[0], y=p[1], z=0.0) for seg in edges for p in seg]
            entities.append(m.SceneEntity(frame_id="world", id=f"region/{name}", lines=[m.LinePrimitive(
                type=m.LinePrimitiveLineType.LineList, thickness=2.0, scale_invariant=True, points=points,
                color=colour)], texts=[] if grey else [m.TextPrimitive(
                    pose=_pose(m, *edges[0][0]), billboard=True, font_size=12.0, scale_invariant=True,
                    color=colour, text=name)]))
        return m.SceneUpdate(entities=entities)

    def _make_scene(self, rec: Sequence[StepRecord], eta: list[float] | None, log_time: int) -> Any:
        m, size = self._fox.messages, 1.5 * self._scale
        stamp = _stamp(m, log_time)
        entities = []
        for r in rec:
            c = _COLOURS[(r.agent - 1) % len(_COLOURS)]
            self._trail[r.agent].append(m.Point3(x=float(r.s[0]), y=float(r.s[1]), z=0.0))
            trail = list(self._trail[r.agent])
            entities.append(m.SceneEntity(
                timestamp=stamp, frame_id="world", id=f"agent/{r.agent}",
                spheres=[m.SpherePrimitive(pose=_pose(m, r.s[0], r.s[1]), size=m.Vector3(x=size, y=size, z=size),
                                           color=_colour(m, c, 1.0)),
                         m.SpherePrimitive(pose=_pose(m, r.y[0], r.y[1]),
                                           size=m.Vector3(x=size / 2, y=size / 2, z=size / 2),
                                           color=_colour(m, c, 0.6))],
                cylinders=[m.CylinderPrimitive(pose=_pose(m, r.zeta[0], r.zeta[1]),
                                               size=m.Vector3(x=2 * r.rho[0], y=2 * r.rho[1], z=0.01 * size),
                                               bottom_scale=1.0, top_scale=1.0, color=_colour(m, c, 0.15))],
                lines=([m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=2.0, scale_invariant=True,
                                        points=trail, color=_colour(m, c, 1.0))] if len(trail) > 1 else [])
                + ([m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=1.0, scale_invariant=True,
                                    points=[m.Point3(x=p[0], y=p[1], z=0.0) for p in self._plans.pop(r.agent)],
                                    color=_colour(m, c, 0.5))] if r.agent in self._plans else []),
                texts=[m.TextPrimitive(pose=_pose(m, r.s[0], r.s[1]), billboard=True, font_size=12.0,
                                       scale_invariant=True, color=_colour(m, c, 1.0), text=str(r.agent))]))
        if eta is not None:
            self._eta_trail.append(m.Point3(x=float(eta[0]), y=float(eta[1]), z=0.0))
            entities.append(m.SceneEntity(
                timestamp=stamp, frame_id="world", id="centroid",
                spheres=[m.SpherePrimitive(pose=_pose(m, eta[0], eta[1]), size=m.Vector3(x=size, y=size, z=size),
                                           color=_colour(m, (0.0, 0.0, 0.0), 1.0))],
                lines=[m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, thickness=1.5, scale_invariant=True,
                                       points=list(self._eta_trail),
                                       color=_colour(m, (0.0, 0.0, 0.0), 1.0))] if len(self._eta_trail) > 1 else []))
        return m.SceneUpdate(entities=entities)


def _stamp(m: Any, log_time: int) -> Any:
    return m.Timestamp(sec=log_time // 1_000_000_000, nsec=log_time % 1_000_000_000)


def _pose(m: Any, x: float, y: float) -> Any:
    return m.Pose(position=m.Vector3(x=float(x), y=float(y), z=0.0), orientation=m.Quaternion(x=0, y=0, z=0, w=1))


def _colour(m: Any, rgb: tuple[float, float, float], a: float) -> Any:
    return m.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


class _Ros2:
    """Each agent's ỹ_i and ζ_i as ``geometry_msgs/msg/PointStamped`` in CDR (rosbags' typestore)."""

    def __init__(self, fox: Any, context: Any, agents: Iterable[int]) -> None:
        typesys = require("rosbags.typesys", "ros2", "--ros2")
        self._store = store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
        msgdef, _ = store.generate_msgdef(POINT_STAMPED, ros_version=2)
        schema = fox.Schema(name=POINT_STAMPED, encoding="ros2msg", data=msgdef.encode())
        self._types = store.types
        self._channels = {i: {k: fox.Channel(f"/dpmtl/agent_{i}/{k}", message_encoding="cdr", schema=schema,
                                             context=context) for k in ("output", "zeta")} for i in agents}

    def step(self, r: StepRecord, log_time: int) -> None:
        T = self._types
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=log_time // 1_000_000_000, nanosec=log_time % 1_000_000_000), frame_id="world")
        for k, v in (("output", r.y), ("zeta", r.zeta)):
            point = T["geometry_msgs/msg/Point"](x=float(v[0]), y=float(v[1]) if len(v) > 1 else 0.0,
                                                 z=float(v[2]) if len(v) > 2 else 0.0)
            msg = T[POINT_STAMPED](header=header, point=point)
            self._channels[r.agent][k].log(bytes(self._store.serialize_cdr(msg, POINT_STAMPED)), log_time=log_time)


# ------------------------------------------------------------------------------------ live

class LiveView:
    """A Foxglove WebSocket server (loopback only by default) showing a run as it is recorded.

    :meth:`step` and :meth:`event` only enqueue (they are called on the recorder's worker
    thread, which must stay cheap); one thread of the view builds and logs the messages. The
    regions are logged again each step, so a viewer that connects late still gets them.
    ``subscribed`` is set once a client subscribed to a channel (tests wait for it).
    """

    def __init__(self, scenario: dict[str, Any], port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 name: str = "dpmtl", plans: bool = False) -> None:
        fox = require("foxglove", "viz", "--foxglove")
        view = self
        self.subscribed = threading.Event()

        class _Listener(fox.ServerListener):   # runs on the SDK's thread: only sets the flag
            def on_subscribe(self, client: Any, channel: Any) -> None:
                view.subscribed.set()

        self._context = fox.Context()
        self._channels = Channels(scenario, self._context, plans=plans)
        self._server = fox.start_server(name=name, host=host, port=port, context=self._context,
                                        server_listener=_Listener())
        self.port = int(self._server.port)
        self.url = f"ws://{host}:{self.port}"
        self._inbox: queue.Queue[tuple[Any, ...] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._work, name="dpmtl-live-view", daemon=True)
        self._thread.start()

    def step(self, t: int, records: Sequence[StepRecord]) -> None:
        """Show step ``t`` (enqueued with the time it came)."""
        self._inbox.put(("step", time.time_ns(), t, list(records)))

    def plan(self, agent: int, states: Any) -> None:
        """Show ``agent``'s planned true states (an array, a row per time) with its next step
        (a view made with ``plans``: the in-process simulation, whose process has them)."""
        self._inbox.put(("plan", agent, [list(map(float, row)) for row in states]))

    def event(self, ev: Event) -> None:
        """Show event ``ev`` on ``/events``."""
        self._inbox.put(("event", time.time_ns(), ev))

    def close(self) -> None:
        """Log what is queued, then stop the server."""
        self._inbox.put(None)
        self._thread.join()
        self._server.stop()

    def _work(self) -> None:
        ch = self._channels
        ch.regions(time.time_ns())
        while (item := self._inbox.get()) is not None:
            try:
                if item[0] == "step":
                    ch.regions(item[1])
                    ch.step(item[2], item[3], item[1])
                elif item[0] == "plan":
                    ch.plan(item[1], item[2])
                else:
                    ch.event(item[2], item[1])
            except Exception:   # a message the view cannot show must not stop the run
                log.exception("live view: cannot show %s", item[0])


# ------------------------------------------------------------------------------------ mcap

def write_mcap(run_dir: Path, out: Path, *, ros2: bool = False) -> tuple[int, int]:
    """The run in ``run_dir`` as an MCAP file ``out`` with the live view's channels (zstd chunks),
    from its run log: (steps, events) written. Log time is t × ``run.period_s`` from the epoch,
    so two exports of one run are the same file."""
    fox = require("foxglove", "viz", "--format mcap")
    from agents.runlog import atomic, read_run
    from dpmtl_core.metrics import trajectories

    run = read_run(run_dir)
    scenario = run.header["scenario"]
    period_ns = int(round(float(scenario.get("run", {}).get("period_s", 1.0) or 1.0) * 1e9))
    n = len(scenario.get("agents", []))
    whole = [int(t) for t in trajectories(run.records, n)["t"]]
    by_t: dict[int, list[StepRecord]] = {}
    for r in run.records:
        by_t.setdefault(r.t, []).append(r)
    with atomic(out) as tmp:
        context = fox.Context()
        with fox.open_mcap(tmp, allow_overwrite=True, context=context):
            ch = Channels(scenario, context, ros2=ros2)
            ch.regions(0)
            ch.note(f"run {run_dir.name}: {len(whole)} steps of {n} agents", 0)
            events = sorted(run.events, key=lambda e: e.t)
            k = 0
            for t in whole:
                while k < len(events) and events[k].t <= t:
                    ch.event(events[k], max(events[k].t, 0) * period_ns)
                    k += 1
                ch.step(t, by_t[t], t * period_ns)
            for ev in events[k:]:
                ch.event(ev, max(ev.t, 0) * period_ns)
    return len(whole), len(events)
