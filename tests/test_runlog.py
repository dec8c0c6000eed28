"""Run log: round trip, a crash leaves a readable log, garbage is an error with file and offset."""

from __future__ import annotations

import json
import math

import msgpack
import pytest

from agents import runlog
from agents.protocol import ProtocolContext, encode
from agents.runlog import RunLogError, RunLogWriter, read_run, write_summary
from dpmtl_core.messages import Event, StepRecord

pytestmark = pytest.mark.core

CTX = ProtocolContext.of(2, 2, 10)
SCENARIO = {"name": "tiny", "graph": {"edges": [[1, 2]]}, "run": {"steps": 10, "seed": 7}}


def record(t: int, agent: int) -> StepRecord:
    return StepRecord(t=t, agent=agent, s=(float(t), -float(t)), u=(0.5, 0.0), y=(t + 0.1, 0.2),
                      zeta=(1.0, 2.0), estimate=(0.9, 1.9), active=1,
                      partner=None if agent == 1 else 1, rho=(math.inf, 0.3), certified=t > 2,
                      confidence=0.95 if t > 2 else 0.0, robustness=0.25, milp_status="optimal",
                      fallback=None, objective=math.nan, solve_ms=3.5)


def writer(directory, **kw) -> RunLogWriter:
    return RunLogWriter(directory, ctx=CTX, seed=7, scenario=SCENARIO, noise="seeded",
                        transport="in-process", **kw)


def write_run(directory, steps: int = 3, close: bool = True) -> tuple[list, list]:
    records, events = [], [Event("start", 1, 0), Event("start", 2, 0)]
    w = writer(directory)
    for e in events:
        w.append_event(e)
    for t in range(steps):
        for agent in (1, 2):
            records.append(record(t, agent))
            w.append_step(records[-1])
    events.append(Event("neighbour_lost", 2, steps, {"neighbour": 1}))
    w.append_event(events[-1])
    if close:
        w.close()
    return records, events


def same(a: list, b: list) -> bool:
    """Equal as encoded (NaN objectives make dataclass equality useless)."""
    return [encode(x) for x in a] == [encode(x) for x in b]


def test_round_trip(tmp_path):
    run = tmp_path / "runs" / "r1"
    records, events = write_run(run)
    log = read_run(run)
    assert same(log.records, records) and same(log.events, events)
    assert log.truncated is False and log.path == run
    assert log.header["seed"] == 7 and log.header["scenario"] == SCENARIO
    assert log.header["noise"] == "seeded" and log.header["transport"] == "in-process"
    assert log.header["wire"] == {"agents": [1, 2], "d": 2, "max_t": 10}
    assert set(log.header["versions"]) == {"python", "numpy", "scipy", "highspy", "zenoh",
                                           "msgpack", "dpmtl"}
    assert log.header["versions"]["zenoh"].startswith("1.")
    assert json.loads((run / "scenario.json").read_text()) == SCENARIO


def test_frames_are_maps_with_version_and_kind(tmp_path):
    write_run(tmp_path, steps=1)
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed((tmp_path / runlog.LOG_FILE).read_bytes())
    frames = list(unpacker)
    assert [f["kind"] for f in frames] == ["header", "event", "event", "step", "step", "event",
                                           "end"]
    assert all(f["v"] == 1 for f in frames)
    assert frames[-1]["steps"] == 2 and frames[-1]["events"] == 3


def test_each_step_is_flushed_before_close(tmp_path):
    w = writer(tmp_path)
    try:
        for t in range(3):
            w.append_step(record(t, 1))
            log = read_run(tmp_path)
            assert len(log.records) == t + 1 and log.truncated
    finally:
        w.close()
    assert not read_run(tmp_path).truncated


def test_context_manager_closes(tmp_path):
    with writer(tmp_path) as w:
        w.append_step(record(0, 2))
    assert not read_run(tmp_path).truncated
    w.close()  # closing again does nothing
    with pytest.raises(ValueError, match="closed"):
        w.append_step(record(1, 2))


def test_cut_anywhere_in_the_last_frame_reads_up_to_the_previous_one(tmp_path):
    full = tmp_path / "full"
    records, events = write_run(full, close=False)  # last frame: an event
    data = (full / runlog.LOG_FILE).read_bytes()
    last = len(encode(events[-1]))
    for cut in range(len(data) - last, len(data)):
        run = tmp_path / f"cut{cut}"
        run.mkdir()
        (run / runlog.LOG_FILE).write_bytes(data[:cut])
        log = read_run(run)
        assert log.truncated
        assert same(log.records, records) and same(log.events, events[:-1])


def test_cut_in_the_end_frame_is_truncated(tmp_path):
    records, events = write_run(tmp_path)
    path = tmp_path / runlog.LOG_FILE
    path.write_bytes(path.read_bytes()[:-3])
    log = read_run(tmp_path)
    assert log.truncated and same(log.records, records) and same(log.events, events)


def test_garbage_in_the_middle_names_file_and_offset(tmp_path):
    write_run(tmp_path)
    path = tmp_path / runlog.LOG_FILE
    data = path.read_bytes()
    header_len = len(msgpack.packb(read_run(tmp_path).header))
    for garbage in (b"\xc1", b"\x05", b"\x81\xa1x\x01", msgpack.packb({"v": 1, "kind": "step"}),
                    b"\xdb\xff\xff\xff\xff"):
        path.write_bytes(data[:header_len] + garbage + data[header_len:])
        with pytest.raises(RunLogError) as e:
            read_run(tmp_path)
        assert str(path) in str(e.value) and f"byte {header_len}" in str(e.value)


def test_an_invalid_record_is_an_error(tmp_path):
    write_run(tmp_path)
    path = tmp_path / runlog.LOG_FILE
    good = encode(record(0, 1))
    bad = msgpack.packb({**msgpack.unpackb(good), "agent": 9})
    path.write_bytes(path.read_bytes().replace(good, bad, 1))
    with pytest.raises(RunLogError, match="9 is not an agent"):
        read_run(tmp_path)


def test_log_without_header_or_with_bad_header_is_an_error(tmp_path):
    path = tmp_path / runlog.LOG_FILE
    path.write_bytes(b"")
    with pytest.raises(RunLogError, match="no complete header"):
        read_run(tmp_path)
    path.write_bytes(encode(record(0, 1)))
    with pytest.raises(RunLogError, match="expected a header frame"):
        read_run(tmp_path)
    write_run(tmp_path / "ok")
    header = read_run(tmp_path / "ok").header
    path.write_bytes(msgpack.packb({**header, "wire": {"agents": [], "d": 2, "max_t": 1}}))
    with pytest.raises(RunLogError, match="bad wire context"):
        read_run(tmp_path)


def test_data_after_end_and_wrong_counts_are_errors(tmp_path):
    write_run(tmp_path)
    path = tmp_path / runlog.LOG_FILE
    data = path.read_bytes()
    path.write_bytes(data + encode(record(5, 1)))
    with pytest.raises(RunLogError, match="after the end frame"):
        read_run(tmp_path)
    first_step = encode(record(0, 1))
    path.write_bytes(data.replace(first_step, b"", 1))
    with pytest.raises(RunLogError, match="end frame counts 6 steps"):
        read_run(tmp_path)


def test_writer_refuses_bad_input(tmp_path):
    write_run(tmp_path)
    with pytest.raises(FileExistsError):
        writer(tmp_path)
    with pytest.raises(ValueError, match="noise"):
        RunLogWriter(tmp_path / "x", ctx=CTX, seed=1, scenario={}, noise="random", transport="t")
    with pytest.raises(ValueError, match="seed"):
        RunLogWriter(tmp_path / "x", ctx=CTX, seed=True, scenario={}, noise="seeded", transport="t")
    with pytest.raises(TypeError):
        RunLogWriter(tmp_path / "x", ctx=CTX, seed=1, scenario={"x": object()}, noise="seeded",
                     transport="t")
    assert not (tmp_path / "x").exists()
    with writer(tmp_path / "y") as w:
        with pytest.raises(TypeError):
            w.append_step(Event("start", 1, 0))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="not an agent"):
            w.append_step(record(0, 3))
        with pytest.raises(ValueError, match="out of range"):
            w.append_event(Event("end", 1, 11))


def test_write_summary(tmp_path):
    path = write_summary(tmp_path, {"b": 1, "a": {"z": 2.5, "y": None}})
    assert path == tmp_path / runlog.SUMMARY_FILE
    assert path.read_text() == '{\n  "a": {\n    "y": null,\n    "z": 2.5\n  },\n  "b": 1\n}\n'
    with pytest.raises(ValueError):
        write_summary(tmp_path, {"x": math.nan})
    assert json.loads(path.read_text())["b"] == 1
    assert [p.name for p in tmp_path.iterdir()] == [runlog.SUMMARY_FILE]


def test_a_given_up_exchange_is_logged_and_counted_in_the_report(tmp_path):
    """A ``gossip_failed`` event passes the validator, survives the log and the report counts it."""
    from agents.report import report_text
    from dpmtl_core import scenario, sim

    sc = scenario.load("case_study").with_run(steps=2)
    result = sim.simulate(sc)
    run = tmp_path / "r"
    w = RunLogWriter(run, ctx=ProtocolContext.for_scenario(sc), seed=sc.seed, scenario=sc.resolved(),
                     noise=sc.noise, transport="inproc")
    given_up = Event("gossip_failed", 1, 1, {"partner": 2, "reason": "time-out", "waited_s": 0.002})
    for r in result.records:
        w.append_step(r)
    w.append_event(given_up)
    w.close()
    log = read_run(run)
    assert same(log.events, [given_up])
    table, _ = report_text(run)
    (line,) = [x for x in table.splitlines() if x.startswith("gossip given up")]
    assert line.split()[-1] == "1"
