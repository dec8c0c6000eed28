"""The live view (``--foxglove``) and its MCAP twin (``dpmtl export --format mcap [--ros2]``):
the channels a Foxglove client is offered and receives during a run over Zenoh, the MCAP file as
the ``mcap``, ``mcap-ros2-support`` and rosbags readers decode it, and the one-line errors when an
extra is missing (README, "Watching a run")."""

from __future__ import annotations

import json
import subprocess
import sys

from pathlib import Path
from typing import NamedTuple

import pytest

from agents import export, launcher, live_view
from agents.protocol import ProtocolContext
from agents.runlog import RunLogWriter
from agents.exits import EXIT_OK, EXIT_USAGE
from agents.recorder import Recorder
from benchmarks.foxglove_client import FoxgloveClient
from dpmtl_core import scenario, sim
from tests.support import ROOT, RUN_TIMEOUT_S

STEPS = 3
AGENTS = (1, 2, 3, 4)


def topics(ros2: bool = False) -> set[str]:
    """Every channel of a four-agent run."""
    out = {"/centroid", "/certificate", "/events", "/regions", "/scene"}
    out |= {f"/agent/{i}/{k}" for i in AGENTS for k in ("output", "zeta", "state")}
    if ros2:
        out |= {f"/dpmtl/agent_{i}/{k}" for i in AGENTS for k in ("output", "zeta")}
    return out


class Run(NamedTuple):
    run_dir: Path
    records: list
    plans: dict   # (t, agent) -> the planned true states of that step


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """A short run of the case study in process, its run log written as the launcher writes it."""
    sc = scenario.load("case_study", steps=STEPS)
    plans = {}
    result = sim.simulate(sc, on_core=lambda core: plans.__setitem__((core.t, core.id), core.plan.states.copy()))
    run_dir = tmp_path_factory.mktemp("runs") / "run"
    writer = RunLogWriter(run_dir, ctx=ProtocolContext.for_scenario(sc), seed=sc.seed, scenario=sc.resolved(),
                          noise=sc.noise, transport="inproc")
    for r in result.records:
        writer.append_step(r)
    writer.close()
    return Run(run_dir, result.records, plans)


def read_mcap(path) -> dict[str, list]:
    """topic -> [(schema name, encoding, log time, data)] with the plain ``mcap`` reader."""
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(
                (schema.name if schema else None, channel.message_encoding, message.log_time, message.data))
    return out


@pytest.mark.core
def test_the_mcap_export_has_the_view_channels_with_the_runs_values(run, tmp_path, capsys):
    out = tmp_path / "run.mcap"
    assert export.main([str(run.run_dir), "--format", "mcap", "--out", str(out)]) == EXIT_OK
    assert f"{STEPS} steps" in capsys.readouterr().out
    got = read_mcap(out)
    assert set(got) == topics()
    by = {(r.t, r.agent): r for r in run.records}
    for i in AGENTS:
        outputs = got[f"/agent/{i}/output"]
        assert [m[3] and json.loads(m[3]) for m in outputs] == [{"t": t, "y": list(by[t, i].y)} for t in range(STEPS)]
        assert [m[2] for m in outputs] == [t * 1_000_000_000 for t in range(STEPS)]   # t × period_s
        zeta = [json.loads(m[3]) for m in got[f"/agent/{i}/zeta"]]
        assert [(z["zeta"], z["rho"]) for z in zeta] == [(list(by[t, i].zeta), list(by[t, i].rho)) for t in range(STEPS)]
        assert outputs[0][:2] == ("dpmtl.output", "json")
    cert = [json.loads(m[3]) for m in got["/certificate"]]
    assert [c["all_certified"] for c in cert] == [all(by[t, i].certified for i in AGENTS) for t in range(STEPS)]
    eta = json.loads(got["/centroid"][-1][3])["eta"]
    assert eta == pytest.approx([sum(by[STEPS - 1, i].s[d] for i in AGENTS) / 4 for d in range(2)], abs=1e-12)
    assert {m[0] for k in ("/scene", "/regions") for m in got[k]} == {"foxglove.SceneUpdate"}
    assert len(got["/scene"]) == STEPS and len(got["/regions"]) == 1
    assert got["/events"][0][:2] == ("foxglove.Log", "protobuf")
    again = tmp_path / "again.mcap"
    assert export.main([str(run.run_dir), "--format", "mcap", "--out", str(again)]) == EXIT_OK
    assert again.read_bytes() == out.read_bytes()   # log times from t: one file per run


@pytest.mark.core
def test_ros2_point_stamped_messages_decode_with_mcap_ros2_and_rosbags(run, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.typesys import Stores, get_typestore

    out = tmp_path / "ros2.mcap"
    assert export.main([str(run.run_dir), "--format", "mcap", "--ros2", "--out", str(out)]) == EXIT_OK
    got = read_mcap(out)
    assert set(got) == topics(ros2=True)
    by = {(r.t, r.agent): r for r in run.records}
    store = get_typestore(Stores.ROS2_HUMBLE)
    decoded: dict[str, list] = {}
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _, msg in reader.iter_decoded_messages(topics=sorted(topics(ros2=True) - topics())):
            assert schema.name == live_view.POINT_STAMPED and schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            decoded.setdefault(channel.topic, []).append(msg)
    for i in AGENTS:
        for k, field in (("output", "y"), ("zeta", "zeta")):
            topic = f"/dpmtl/agent_{i}/{k}"
            want = [getattr(by[t, i], field) for t in range(STEPS)]
            assert [(p.point.x, p.point.y) for p in decoded[topic]] == want
            assert [(p.header.stamp.sec, p.header.frame_id) for p in decoded[topic]] == [(t, "world") for t in range(STEPS)]
            raw = [store.deserialize_cdr(m[3], live_view.POINT_STAMPED) for m in got[topic]]
            assert [(p.point.x, p.point.y, p.point.z) for p in raw] == [(*w, 0.0) for w in want]


@pytest.mark.core
@pytest.mark.parametrize("missing, argv, extra", [
    ("foxglove", ["--format", "mcap"], "viz"),
    ("rosbags", ["--format", "mcap", "--ros2"], "ros2"),
])
def test_a_missing_extra_is_one_line_naming_it_and_exit_2(run, tmp_path, capsys, monkeypatch, missing, argv, extra):
    for name in [m for m in sys.modules if m == missing or m.startswith(missing + ".")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, missing, None)   # as if not installed: import fails
    out = tmp_path / "x.mcap"
    assert export.main([str(run.run_dir), *argv, "--out", str(out)]) == EXIT_USAGE
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"pip install 'dpmtl[{extra}]'" in lines[0], lines
    assert not out.exists() and not list(tmp_path.iterdir())
    if missing == "foxglove":
        assert launcher.main(["--transport", "inproc", "--steps", "1", "--foxglove", "--out", str(tmp_path)]) == EXIT_USAGE
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line == "dpmtl: error: --foxglove needs foxglove (pip install 'dpmtl[viz]')"
        assert not list(tmp_path.iterdir())   # nothing started


@pytest.mark.core
@pytest.mark.parametrize("argv, says", [(["--foxglove", "70000"], "--foxglove: must be a port number 0..65535, got 70000"),
                                        (["--foxglove", "x"], "--foxglove: must be a port number 0..65535, got x")])
def test_a_bad_foxglove_port_is_refused(argv, says, capsys):
    with pytest.raises(SystemExit) as e:
        launcher.main(argv)
    assert e.value.code == EXIT_USAGE and says in capsys.readouterr().err


@pytest.mark.core
def test_ros2_only_with_mcap(run, capsys):
    assert export.main([str(run.run_dir), "--ros2"]) == EXIT_USAGE
    assert capsys.readouterr().err.strip() == "dpmtl: error: --ros2: only with --format mcap"


@pytest.mark.zenoh
def test_a_foxglove_client_is_offered_the_channels_and_gets_each_step_while_the_run_goes_on(router, tmp_path):
    """The recorder of a run over Zenoh (four agent processes) shows it on a live view: a
    standard-library WebSocket client sees the channels advertised, subscribes to all, and has
    step t's messages while the recorder is still at step t (its on_step for t waits for them)."""
    sc = scenario.load("case_study", steps=3)
    view = live_view.LiveView(sc.resolved(), port=0)
    client = FoxgloveClient(view.url)
    procs: list[subprocess.Popen] = []
    live: dict[int, bool] = {}
    try:
        assert {c["topic"] for c in client.channels.values()} == topics()
        kinds = {c["topic"]: (c["encoding"], c["schemaName"]) for c in client.channels.values()}
        assert kinds["/scene"] == ("protobuf", "foxglove.SceneUpdate") and kinds["/events"] == ("protobuf", "foxglove.Log")
        assert kinds["/agent/1/output"] == ("json", "dpmtl.output")
        client.subscribe()
        assert view.subscribed.wait(10.0)

        def on_step(t, records):   # the recorder's worker, right after it gave step t to the view
            live[t] = client.wait_for(lambda ms: any(m.topic == "/certificate" and json.loads(m.payload)["t"] == t
                                                     for m in ms), 10.0)

        rec = Recorder(sc, "live-view", router, tmp_path / "run", on_step=on_step, view=view).start()
        try:
            for i in AGENTS:
                log = open(tmp_path / f"agent{i}.log", "w")
                procs.append(subprocess.Popen(launcher.agent_command(i, "case_study", "live-view", router, 3, sc.seed),
                                              cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT))
                log.close()
            assert rec.wait(RUN_TIMEOUT_S)
            codes = [p.wait(RUN_TIMEOUT_S) for p in procs]
            rec.wait_for_ends([i for i, code in zip(AGENTS, codes) if code == 0])   # as the launcher waits
        finally:
            rec.close()
        ends = lambda ms: sum(m.topic == "/events" and b"end" in m.payload for m in ms) == len(AGENTS)  # noqa: E731
        assert client.wait_for(ends, 10.0)
        assert live == {0: True, 1: True, 2: True}
        by = {(r.t, r.agent): r for r in rec.records}
        for i in AGENTS:
            got = [json.loads(m.payload) for m in client.of(f"/agent/{i}/output")]
            assert got == [{"t": t, "y": list(by[t, i].y)} for t in range(3)]
        texts = b"".join(m.payload for m in client.of("/events"))
        assert texts.count(b" start: ") == len(AGENTS) and texts.count(b" end: ") == len(AGENTS)
        assert len(client.of("/scene")) == 3 and len(client.of("/regions")) >= 3
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()
        client.close()
        view.close()


@pytest.mark.core
def test_report_animate_writes_a_gif_of_the_run(run, capsys):
    from PIL import Image, ImageChops

    from agents import report

    assert report.report([str(run.run_dir), "--animate"]) == EXIT_OK
    assert capsys.readouterr().out.strip().endswith("animation: paths.gif")
    with Image.open(run.run_dir / "paths.gif") as gif:
        assert gif.n_frames == STEPS   # fewer steps than frames: one frame a step
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(gif.convert("RGB"))
    assert all(ImageChops.difference(a, b).getbbox() is not None for a, b in zip(frames, frames[1:]))  # it moves


@pytest.mark.core
def test_the_in_process_simulation_shows_each_agents_planned_path(run, tmp_path):
    """Only the in-process simulator's process holds the plans (``plans=True``): the channel
    ``/agent/<i>/plan`` carries agent i's planned true states of step t, from s_i[t] on, whose
    next state is the one the agent then reached."""
    import foxglove

    context, out = foxglove.Context(), tmp_path / "plans.mcap"
    by = {(r.t, r.agent): r for r in run.records}
    with foxglove.open_mcap(out, context=context):
        ch = live_view.Channels(scenario.load("case_study", steps=STEPS).resolved(), context, plans=True)
        for t in range(STEPS):
            for i in AGENTS:
                ch.plan(i, run.plans[t, i])
            ch.step(t, [by[t, i] for i in AGENTS], t)
    got = read_mcap(out)
    assert set(got) == topics() - {"/events", "/regions"} | {f"/agent/{i}/plan" for i in AGENTS}
    for i in AGENTS:
        plans = [json.loads(m[3]) for m in got[f"/agent/{i}/plan"]]
        assert [p["t"] for p in plans] == list(range(STEPS))
        assert all(len(p["states"]) == len(run.plans[p["t"], i]) > 2 for p in plans)
        assert [tuple(p["states"][0]) for p in plans] == [by[t, i].s for t in range(STEPS)]
        reached = [v for t in range(1, STEPS) for v in by[t, i].s]
        assert [v for p in plans[:-1] for v in p["states"][1]] == pytest.approx(reached, abs=1e-9)
