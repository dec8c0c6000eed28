"""The fault matrix (``python launch.py bench --faults``, :mod:`benchmarks.faults`), run once as a
user runs it, and each row's invariant checked here from the facts the bench wrote (what is
missing from the records, the exit statuses, how the log reads), not from its own verdict.

The faults already tested in detail elsewhere are not repeated here: when a killed or hung
agent's neighbours notice it and never choose it again (``tests/test_faults.py``), a flooded run's
records against a clean one (``tests/test_hostile.py``), a log cut at every byte of its last frame
(``tests/test_runlog.py``). This checks the one invariant across all faults: nothing is lost
beyond the faulted agent's own steps, and where the run's infrastructure fails the records up to
the fault are readable and the exit status is the documented one.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from agents.exits import EXIT_FAILED, EXIT_INCOMPLETE, EXIT_OK, EXIT_TERMINATED
from benchmarks.faults import AGENTS, VICTIM
from tests.support import ROOT

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


@pytest.fixture(scope="module")
def rows(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], dict]:
    out = tmp_path_factory.mktemp("faults") / "faults.json"
    proc = subprocess.run([sys.executable, "launch.py", "bench", "--faults", "--out", str(out)], cwd=ROOT,
                          capture_output=True, text=True, timeout=900, stdin=subprocess.DEVNULL)
    assert out.is_file(), proc.stderr
    res = json.loads(out.read_text())
    assert "| fault |" in proc.stdout
    return {(r["fault"].split(" (")[0], r["clock"]): r for r in res["rows"]}


def _lost(row: dict) -> dict[int, list[int]]:
    return {int(a): steps for a, steps in row["lost"].items()}


def _own_steps_only(row: dict) -> None:
    lost = _lost(row)
    assert row["log"] in ("whole", "cut"), row
    assert set(lost) <= {VICTIM}, row                                  # nobody else lost a record
    assert all(t > row["after_step"] for t in lost.get(VICTIM, [])), row   # nor its own before the fault


def _up_to_fault(row: dict) -> None:
    lost = _lost(row)
    assert row["log"] in ("whole", "cut") and row["after_step"] >= 0, row
    assert all(t > row["after_step"] for steps in lost.values() for t in steps), row
    assert not row["traceback"], row


@pytest.mark.parametrize("clock", ["lockstep", "wall"])
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGSTOP"])
def test_a_killed_or_stopped_agent_loses_only_its_own_steps(rows, clock, sig):
    row = rows[(f"agent {VICTIM} {sig}", clock)]
    _own_steps_only(row)
    assert _lost(row)[VICTIM], row       # it did lose its steps after the fault
    assert row["status"] == (EXIT_FAILED if sig == "SIGKILL" else EXIT_INCOMPLETE), row


@pytest.mark.parametrize("fault", ["slow agent 2", "wall-clock jump +1 s", "malformed-message flood"])
def test_a_slow_agent_a_clock_jump_and_a_flood_lose_nothing(rows, fault):
    (row,) = [r for (name, _), r in rows.items() if name.startswith(fault)]
    _own_steps_only(row)
    assert _lost(row) == {} and row["status"] == EXIT_OK, row
    assert all(code == EXIT_OK for code in row["agent_status"].values()), row


def test_a_killed_router_keeps_the_records_up_to_it_and_fails(rows):
    row = rows[("router SIGKILL", "lockstep")]
    _up_to_fault(row)
    assert row["status"] == EXIT_FAILED, row


@pytest.mark.parametrize("clock", ["lockstep", "wall"])
def test_a_killed_recorder_keeps_the_records_up_to_it_and_its_agents_elsewhere_stop_with_1(rows, clock):
    """The agents are not the recorder's process's children (``--spawn none``): they stop by themselves."""
    row = rows[("recorder SIGKILL", clock)]
    _up_to_fault(row)
    assert row["log"] == "cut" and row["status"] == -signal.SIGKILL, row
    assert {int(a): c for a, c in row["agent_status"].items()} == {i: EXIT_FAILED for i in range(1, AGENTS + 1)}, row
    assert row["ended_s"] <= row["bound_s"], row   # barrier time-out (lock-step) or loss grace, a lease, a solve


def test_a_killed_launcher_ends_its_agents_with_143_and_keeps_the_records_up_to_it(rows):
    row = rows[("launcher SIGKILL", "lockstep")]
    _up_to_fault(row)
    assert row["log"] == "cut" and row["status"] == -signal.SIGKILL, row
    assert {int(a): c for a, c in row["agent_status"].items()} == {i: EXIT_TERMINATED for i in range(1, AGENTS + 1)}, row
    assert row["ended_s"] <= row["bound_s"], row   # the kernel's SIGTERM at once, handled after a solve


def test_a_full_disk_keeps_the_records_up_to_it_and_fails_in_one_line(rows):
    (row,) = [r for (name, _), r in rows.items() if name.startswith("disk full")]
    if row["log"] == "skipped":
        pytest.skip(row["xfail"])
    _up_to_fault(row)
    assert row["lost"] and row["status"] == EXIT_FAILED, row    # the disk did fill before the end
    assert "No space left on device" in row["note"], row


def test_a_cut_log_reads_to_its_last_whole_record_and_a_corrupted_one_is_one_line(rows):
    cut, bad = rows[("log cut mid-record", "-")], rows[("log corrupted mid-file", "-")]
    assert cut["log"] == "cut" and cut["status"] == EXIT_OK and not cut["traceback"], cut
    assert cut["records"] >= AGENTS * 8 - 1 and "cut" in cut["note"], cut   # all but at most the cut record
    assert bad["log"].startswith("error") and "byte" in bad["log"], bad
    assert bad["status"] == EXIT_FAILED and not bad["traceback"] and "log.msgpack" in bad["note"], bad
