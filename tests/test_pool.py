"""The lock-step simulator on worker processes (agents/pool.py, ``--workers``): the records (every
field but the solve time), events and message counts of the serial run; bad ``--workers`` values
refused with one line; a worker's failure or death a clear error, never a hang."""

from __future__ import annotations

import json
import os
import signal

import pytest

import agents
from agents import launcher, pool
from agents.exits import EXIT_USAGE
from agents.runlog import read_run
from dpmtl_core import scenario, sim
from dpmtl_core.setup import Setup
from dpmtl_core.swarm import swarm
from tests.test_feasibility import THREE


def _exact(records) -> list[str]:
    """Each record but its solve time, every float by its repr (bit for bit, NaN equal to NaN)."""
    return [json.dumps(r.comparable(), sort_keys=True) for r in records]


def _events(events) -> list[str]:
    """Each event but the time an explanation took (``explain_ms``, machine-dependent), by repr."""
    return [repr((e.kind, e.agent, e.t, {k: v for k, v in e.detail.items() if k != "explain_ms"})) for e in events]


def _same_run(serial: sim.RunResult, records, events, counts) -> None:
    assert _exact(records) == _exact(serial.records)
    assert _events(events) == _events(serial.events) and counts == serial.messages


@pytest.mark.core
def test_blocks_are_contiguous_and_even():
    assert sim.blocks(list(range(1, 9)), 3) == [[1, 2, 3], [4, 5, 6], [7, 8]]
    assert sim.blocks([1, 2], 5) == [[1], [2]] and sim.blocks([1, 2, 3], 1) == [[1, 2, 3]]


@pytest.mark.core
def test_shards_in_process_give_the_serial_run():
    """Three shards stepped in this process by :func:`sim.lockstep` (no worker processes): the
    4-ring as agents 1..2, 3 and 4, so messages cross between every two shards; the run is the
    one-shard run."""
    sc = swarm(4, steps=8, rounds=3, exchange="matching", others="zero")
    setup = Setup.of(sc)
    serial = sim.simulate(sc, setup=setup)
    parts = sim.blocks([a.id for a in sc.agents], 3)
    shards = [sim.Shard(sc, ids, setup) for ids in parts]
    crossed = []

    def phase(name, args):
        crossed.extend(name for _ in args if name == "deliver")
        return {k: getattr(shards[k], name)(*a) for k, a in args.items()}

    _same_run(serial, *sim.lockstep(sc, parts, phase))
    assert crossed and serial.messages["gossip"] > 0


@pytest.mark.zenoh
def test_two_workers_give_the_serial_run_of_the_case_study():
    sc = scenario.load("case_study", steps=6)
    setup = Setup.of(sc)
    serial = sim.simulate(sc, setup=setup)
    steps: list[int] = []
    result = pool.simulate_pool(sc, 2, setup=setup, on_step=lambda t, records: steps.append(t))
    _same_run(serial, result.records, result.events, result.messages)
    assert steps == list(range(6)) and result.summary["messages"] == serial.summary["messages"]


@pytest.mark.zenoh
def test_workers_give_the_serial_events(tmp_path):
    """Agents 1..2 and 3 on two workers: agent 3's infeasible steps give the same fallback and
    explanation events, in the same order after the first worker's, as the serial run."""
    path = tmp_path / "three.toml"
    path.write_text(THREE, encoding="utf-8")
    sc = scenario.load(path, steps=2)
    serial = sim.simulate(sc)
    result = pool.simulate_pool(sc, 2)
    _same_run(serial, result.records, result.events, result.messages)
    assert {e.kind for e in serial.events} >= {"fallback", "infeasible"}


@pytest.mark.zenoh
def test_workers_from_the_command_line_with_rounds(tmp_path, capsys):
    """``--transport inproc --workers 2`` on swarm(8) (a ring) with ``--set graph.rounds=4``, 9
    steps: agents 1..4 and 5..8 on two workers, the edges 4-5 and 8-1 between them; the run log
    and the summary hold the serial run's records, events and message counts."""
    path = tmp_path / "swarm8.json"
    path.write_text(json.dumps(swarm(8).resolved()), encoding="utf-8")
    out = tmp_path / "runs"
    status = launcher.main(["--scenario", str(path), "--steps", "9", "--set", "graph.rounds=4",
                            "--transport", "inproc", "--workers", "2", "--out", str(out)])
    assert status == 0 and "transport inproc" in capsys.readouterr().out
    serial = sim.simulate(scenario.load(path, steps=9).with_values({"graph.rounds": 4}))
    run_dir = next(p for p in out.iterdir() if not p.is_symlink())
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    log = read_run(run_dir)
    _same_run(serial, log.records, log.events, summary["messages"])
    assert serial.messages["gossip"] > 8 * 4 and len(log.records) == 9 * 8


@pytest.mark.core
@pytest.mark.parametrize("argv, says", [
    (["--workers", "0"], "--workers: must be >= 1, got 0"),
    (["--workers", "two"], "--workers: must be an integer, got 'two'"),
    (["--workers", "2"], "--workers 2: only with --transport inproc --clock lockstep"),
    (["--workers", "2", "--clock", "virtual"], "not --transport inproc --clock virtual"),
])
def test_a_bad_workers_value_exits_2_naming_it(argv, says, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        launcher.main([*argv, "--out", str(tmp_path)])
    assert exit_.value.code == EXIT_USAGE
    err = capsys.readouterr().err
    assert says in err and len(err.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


@pytest.mark.core
def test_the_python_api_refuses_workers_beside_zenoh(tmp_path):
    with pytest.raises(ValueError, match="--workers 2: only with --transport inproc"):
        agents.run("case_study", workers=2, out=tmp_path)
    assert not any(tmp_path.iterdir())


@pytest.mark.zenoh
def test_a_killed_worker_is_a_clear_error():
    """SIGKILL to the worker of agents 3..4 after step 1: the next phase raises, naming it."""
    sc = scenario.load("case_study", steps=6)
    with pool.Pool(sc, Setup.of(sc), 2) as p:
        victim = p.pids[1]

        def kill_after_1(t, records):
            if t == 1:
                os.kill(victim, signal.SIGKILL)

        with pytest.raises(pool.PoolError, match=rf"pool worker 1 \(agents 3\.\.4, pid {victim}\) "
                                                 r"was killed by SIGKILL in phase start"):
            p.run(on_step=kill_after_1)


@pytest.mark.zenoh
def test_a_workers_exception_is_a_clear_error():
    """A phase out of turn (finish before the outputs were delivered) fails inside worker 0; the
    parent raises its error, naming the worker, and the workers end."""
    sc = scenario.load("case_study", steps=3)
    with pool.Pool(sc, Setup.of(sc), 2) as p:
        pids = p.pids
        p.phase("start", {0: (), 1: ()})
        with pytest.raises(pool.PoolError, match=r"pool worker 0 \(agents 1\.\.2, pid \d+\) failed in phase "
                                                 r"finish: RuntimeError: step 0: agent 1 is still waiting for \[4\]"):
            p.phase("finish", {0: ()})
    assert not any(os.path.exists(f"/proc/{pid}") for pid in pids)   # stopped and reaped
