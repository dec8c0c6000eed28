"""Sweeps (dpmtl_core.sweep, ``launch.py sweep``) and exports (``launch.py export``)."""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys

import msgpack
import numpy as np
import pytest

from agents.runlog import LOG_FILE, read_run
from dpmtl_core import scenario, sweep
from agents.supervise import ORPHAN_POLL_S
from tests.support import ROOT, await_exit, descendants, processes

LAUNCH = [sys.executable, "launch.py"]
TIMEOUT_S = 600
#: How long a process signalled to end may take to be gone, on a loaded 2-core machine.
ORPHAN_EXIT_S = 5.0
#: Seeded runs are pinned to this relative tolerance (the golden run's, tests/test_sim.py).
PINNED_REL_TOL = 1e-7
#: A sweep small enough for a test: 2 points × 2 seeds of 8-step case studies.
SMALL = ["--steps", "8", "--seeds", "2", "--vary", "agents.*.epsilon*=0.5,2", "--jobs", "2"]


def launch(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(LAUNCH + list(args), cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S,
                          stdin=subprocess.DEVNULL)


def _read(path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """Rows without the machine-dependent columns (wall and solve time)."""
    return sorted(({k: v for k, v in r.items() if k not in ("wall_s", "solve_ms_median")} for r in rows),
                  key=lambda r: (int(r["point"]), int(r["seed"])))


# --- the grid -------------------------------------------------------------------------------------


@pytest.mark.core
def test_vary_specs_set_scale_and_name_what_is_wrong():
    base = scenario.load("case_study")
    v = sweep.parse_vary("agents.*.epsilon*=0.5,2")
    assert (v.key, v.values, v.scale, v.column) == ("agents.*.epsilon", (0.5, 2), True, "agents.*.epsilon*")
    points = sweep.grid(base, [v, sweep.parse_vary("privacy.mechanism=classic,analytic"),
                               sweep.parse_vary("agents.2.delta=0.05")], steps=20)
    assert len(points) == 4 and points[3].values == {"agents.*.epsilon*": 2, "privacy.mechanism": "analytic",
                                                      "agents.2.delta": 0.05}
    sc = points[3].scenario
    assert [a.epsilon for a in sc.agents] == [2 * a.epsilon for a in base.agents]
    assert [a.delta for a in sc.agents] == [0.1, 0.05, 0.3, 0.4] and sc.mechanism == "analytic" and sc.steps == 20
    assert sweep.parse_vary("controller.horizon=10,12").values == (10, 12)
    for spec, message in [
        ("controller.horizon", "expected KEY=V1,V2"),
        ("nosuch.key=1", "nosuch.key: expected SECTION.KEY"),
        ("controller.nokey=1", "section [controller] has no key 'nokey'"),
        ("agents.9.epsilon=1", "agents.9.epsilon: no agent with id 9"),
        ("agents.*.colour=1", "agents have no key 'colour'"),
        ("privacy.mechanism*=2", "'classic' is not a number"),
        ("agents.*.epsilon*=a,b", "must be numbers"),
    ]:
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("*", r"\*")):
            sweep.grid(base, [sweep.parse_vary(spec)])
    with pytest.raises(scenario.ScenarioError, match=r"privacy.mechanism='laplace'.*privacy.mechanism: must be one of"):
        sweep.grid(base, [sweep.parse_vary("privacy.mechanism=laplace")])


@pytest.mark.core
def test_run_keys_and_intervals():
    base = scenario.load("case_study")
    a, b = sweep.grid(base, [sweep.parse_vary("controller.r_min=0.1,0.2")])
    assert sweep.run_key(a.scenario, 1) == sweep.run_key(base, 1) != sweep.run_key(base, 2)
    assert sweep.run_key(b.scenario, 1) != sweep.run_key(a.scenario, 1)
    mean, lo, hi = sweep.interval([1.0, 2.0, 3.0])
    # t_{0.975, 2} = 4.302652729911275, s = 1: half-width 4.3027 / sqrt(3)
    assert (mean, hi - mean) == pytest.approx((2.0, 4.302652729911275 / math.sqrt(3)), rel=1e-9)
    assert mean - lo == pytest.approx(hi - mean)
    assert sweep.interval([5.0])[0] == 5.0 and math.isnan(sweep.interval([5.0])[1])
    assert sweep.interval([1.0, math.nan, 3.0])[0] == 2.0


@pytest.mark.core
def test_run_metrics_are_the_runs_summary():
    from dpmtl_core import sim

    sc = scenario.load("case_study", steps=8)
    m = sweep.run_metrics(sc.resolved(), 7)
    result = sim.simulate(sc.with_run(seed=7))
    s = result.summary
    assert m["fallbacks"] == s["fallbacks"] and m["certified_steps"] == s["certified_steps"]
    assert m["est_error_3"] == pytest.approx(np.mean(s["estimation_error"]["3"]))
    assert m["est_error"] == pytest.approx(np.mean([np.mean(v) for v in s["estimation_error"].values()]))
    assert m["energy"] == pytest.approx(sum(float(np.dot(r.u, r.u)) for r in result.records))


@pytest.mark.core
def test_rho_coverage_counts_pairs_from_step_1_with_every_coordinate_inside():
    """Two agents, s_1 = (0, 0), s_2 = (2, 2), so η = (1, 1) at every step. Step 0 is outside and
    must not count; at step 1 agent 1 is on the bound (inside: ≤) and agent 2 outside in one
    coordinate of two; at step 2 agent 1 inside and agent 2 outside in the other: 2 of 4. Counting
    step 0 gives 2/6, a strict < gives 1/4, one coordinate inside being enough gives 4/4."""
    from dpmtl_core.messages import StepRecord
    from dpmtl_core.metrics import rho_coverage, rho_max_ratio

    def rec(t, agent, s, zeta, rho):
        return StepRecord(t=t, agent=agent, s=s, u=(0.0, 0.0), y=s, zeta=zeta, estimate=zeta, active=0,
                          partner=None, rho=rho, certified=False, confidence=0.0, robustness=0.0,
                          milp_status="optimal", fallback=None, objective=0.0)

    s1, s2 = (0.0, 0.0), (2.0, 2.0)
    records = [
        rec(0, 1, s1, (10.0, 10.0), (1.0, 1.0)), rec(0, 2, s2, (10.0, 10.0), (1.0, 1.0)),
        rec(1, 1, s1, (1.5, 1.0), (0.5, 0.5)), rec(1, 2, s2, (1.0, 3.0), (1.0, 1.0)),
        rec(2, 1, s1, (1.0, 1.0), (0.1, 0.1)), rec(2, 2, s2, (0.0, 1.0), (0.5, 5.0)),
    ]
    assert rho_coverage(records, 2) == 0.5
    assert rho_coverage(records[::-1], 2) == 0.5                 # the order of the records is not read
    assert rho_coverage(records[:2], 2) is None                  # no step t >= 1
    assert rho_coverage(records[:4], 2) == 0.5                   # step 1 alone: agent 1 of 2
    # the worst ratio |ζ − η| / ρ is agent 2's at steps 1 and 2 (2 / 1, 1 / 0.5), not step 0's 9
    assert rho_max_ratio(records, 2) == 2.0 and rho_max_ratio(records[:2], 2) is None


@pytest.mark.core
def test_virtual_clock_runs_have_their_own_keys_and_async_metrics():
    base = scenario.load("case_study", steps=12).with_values({"network.loss": 0.1})
    lock, free = sweep.run_key(base, 3), sweep.run_key(base, 3, "virtual")
    assert lock != free and free == sweep.run_key(base, 3, "virtual") != sweep.run_key(base, 4, "virtual")
    assert lock == sweep.run_key(base, 3, "lockstep")
    with pytest.raises(ValueError, match="clock 'wall': must be one of lockstep, virtual"):
        sweep.run_key(base, 3, "wall")
    # Every draw comes from the seed (virtual time, seeded latencies and losses), so the metrics
    # are pinned: counts exactly, floats to the golden run's tolerance (tests/test_sim.py: another
    # numpy or HiGHS build may round a last digit differently). A deliberate change of the
    # free-running core changes them: pin the new values then, as for a golden file.
    m = sweep.run_metrics(base.resolved(), 3, "virtual")
    assert set(sweep.METRICS) <= set(m)
    assert (m["certified_steps"], m["deadline_misses"], m["fallbacks"], m["rho_coverage"]) == (0, 0, 0, 1.0)
    assert (m["rho_max_ratio"], m["data_age_p95"], m["est_error"], m["est_error_3"]) == pytest.approx(
        (0.26802294123895515, 1.45, 8.311697401589386, 14.60975039866021), rel=PINNED_REL_TOL)
    lockstep = sweep.run_metrics(base.resolved(), 3)
    assert (lockstep["certified_steps"], lockstep["fallbacks"], lockstep["rho_coverage"]) == (0, 0, 1.0)
    assert (lockstep["rho_max_ratio"], lockstep["est_error"]) == pytest.approx(
        (0.35033894267257776, 14.922166972402739), rel=PINNED_REL_TOL)
    assert (lockstep["energy"], m["energy"]) == pytest.approx((59.926645804687084,) * 2, rel=PINNED_REL_TOL)
    assert math.isnan(lockstep["deadline_misses"]) and math.isnan(lockstep["data_age_p95"])


# --- the command ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_sweep_writes_results_points_and_plot_and_resumes(tmp_path):
    out = tmp_path / "sw"
    first = launch("sweep", *SMALL, "--out", str(out))
    assert first.returncode == 0, first.stderr
    rows = _read(out / "results.csv")
    assert [(r["point"], r["seed"]) for r in rows] == [("0", "2210"), ("0", "2211"), ("1", "2210"), ("1", "2211")]
    assert {r["agents.*.epsilon*"] for r in rows} == {"0.5", "2"}
    points = _read(out / "points.csv")
    for p in points:
        mine = [float(r["est_error"]) for r in rows if r["point"] == p["point"]]
        assert float(p["est_error"]) == pytest.approx(np.mean(mine))
        assert float(p["est_error_lo"]) < float(p["est_error"]) < float(p["est_error_hi"])
        assert p["runs"] == "2"
    assert (out / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    import pandas as pd

    frame = pd.read_parquet(out / "results.parquet")
    assert len(frame) == 4 and list(frame["seed"]) == [2210, 2211, 2210, 2211]
    # again: nothing to do, the same table
    again = launch("sweep", *SMALL, "--out", str(out))
    assert again.returncode == 0 and "4 already done, 0 to run" in again.stderr
    assert _read(out / "results.csv") == rows
    # a lost run is the only one redone
    sorted((out / "runs").glob("*.json"))[0].unlink()
    third = launch("sweep", *SMALL, "--out", str(out))
    assert "3 already done, 1 to run" in third.stderr
    assert _comparable(_read(out / "results.csv")) == _comparable(rows)


@pytest.mark.slow
def test_a_killed_sweep_loses_only_the_runs_in_flight(tmp_path):
    """SIGKILL once the first run is written; no process of the killed sweep remains (its pool
    worker ends with it: agents.supervise.die_with_parent); the next sweep does the rest, and the
    table equals an uninterrupted sweep's (without the timings)."""
    out = tmp_path / "killed"
    proc = subprocess.Popen(LAUNCH + ["sweep", *SMALL, "--jobs", "1", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        for line in proc.stderr:      # the progress line of the first finished run
            if "run 1/" in line or "1/4" in line:
                break
        workers = descendants(proc.pid)
        proc.kill()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert workers, "the sweep had no worker process"
    # The kernel signals a worker as its parent dies (PR_SET_PDEATHSIG; without it, the watchdog
    # within ORPHAN_POLL_S): the rest of the deadline is only the scheduler's, on a loaded machine.
    left = await_exit(workers, ORPHAN_POLL_S + ORPHAN_EXIT_S)
    assert not left, {pid: processes().get(pid) for pid in left}
    finished = list((out / "runs").glob("*.json"))
    assert 1 <= len(finished) < 4 and not list((out / "runs").glob(".*.tmp"))
    for path in finished:
        json.loads(path.read_text())                 # whole files only
    rest = launch("sweep", *SMALL, "--out", str(out))
    assert rest.returncode == 0 and f"{len(finished)} already done, {4 - len(finished)} to run" in rest.stderr
    fresh = launch("sweep", *SMALL, "--out", str(tmp_path / "fresh"))
    assert fresh.returncode == 0
    assert _comparable(_read(out / "results.csv")) == _comparable(_read(tmp_path / "fresh" / "results.csv"))


@pytest.mark.slow
def test_a_dask_cluster_gives_the_local_pools_results(tmp_path):
    """A real LocalCluster with two worker processes, addressed by --scheduler."""
    from distributed import LocalCluster

    local = launch("sweep", *SMALL, "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        remote = launch("sweep", *SMALL, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "dask"))
    assert remote.returncode == 0, remote.stderr
    assert f"on {cluster.scheduler_address}" in remote.stderr
    assert _comparable(_read(tmp_path / "dask" / "results.csv")) == _comparable(_read(tmp_path / "local" / "results.csv"))


@pytest.mark.slow
def test_a_virtual_clock_sweep_writes_the_clock_and_rho_coverage(tmp_path):
    """2 points × 1 seed of 12 free-running steps, then the same grid lock-step into the same
    directory: the runs do not collide, and each table has only its own clock's rows."""
    out = tmp_path / "free"
    grid = ["--steps", "12", "--seeds", "1", "--vary", "network.loss=0,0.2", "--jobs", "1", "--out", str(out)]
    free = launch("sweep", "--clock", "virtual", *grid)
    assert free.returncode == 0, free.stderr
    assert "virtual clock" in free.stderr
    rows = _read(out / "results.csv")
    assert [(r["point"], r["clock"], r["seed"]) for r in rows] == [("0", "virtual", "2210"), ("1", "virtual", "2210")]
    # seeded, on virtual time: the values are pinned (sweep.run_metrics of the same points, seed 2210)
    pinned = {"0": (1.0, 0.035961461395793023, 1.0, 2.1738626406931396),
              "1": (1.0, 0.03599441030017549, 2.0, 2.369912613629446)}
    for r in rows:
        assert (r["certified_steps"], r["deadline_misses"], r["fallbacks"]) == ("0", "0", "0")
        got = tuple(float(r[k]) for k in ("rho_coverage", "rho_max_ratio", "data_age_p95", "est_error"))
        assert got == pytest.approx(pinned[r["point"]], rel=PINNED_REL_TOL), r
    assert {p["clock"] for p in _read(out / "points.csv")} == {"virtual"}
    free_keys = {p.stem for p in (out / "runs").glob("*.json")}
    assert len(free_keys) == 2
    lock = launch("sweep", *grid)
    assert lock.returncode == 0 and "0 already done, 2 to run" in lock.stderr
    lock_keys = {p.stem for p in (out / "runs").glob("*.json")} - free_keys
    assert len(lock_keys) == 2
    assert {r["clock"] for r in _read(out / "results.csv")} == {"lockstep"}
    assert all(r["deadline_misses"] == "" for r in _read(out / "results.csv"))


@pytest.mark.zenoh
def test_a_bad_vary_is_refused_before_anything_runs(tmp_path):
    bad = launch("sweep", "--vary", "controller.horizon=15,-1", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2
    assert "controller.horizon=-1" in bad.stderr and "controller.horizon: must be" in bad.stderr
    assert not (tmp_path / "bad").exists()


# --- export ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    proc = launch("--transport", "inproc", "--steps", "6", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    (d,) = [p for p in out.iterdir() if not p.is_symlink()]
    return d


@pytest.mark.zenoh
def test_export_is_a_tidy_table_that_pandas_and_polars_read(run_dir, tmp_path):
    import pandas as pd
    import polars as pl

    log = read_run(run_dir)
    assert launch("export", str(run_dir)).returncode == 0
    frame = pd.read_csv(run_dir / "steps.csv")
    assert len(frame) == 24 and list(frame[["t", "agent"]].itertuples(index=False, name=None)) == [
        (t, a) for t in range(6) for a in (1, 2, 3, 4)]
    for r in log.records:
        row = frame[(frame.t == r.t) & (frame.agent == r.agent)].iloc[0]
        assert (row.s_1, row.s_2, row.y_1, row.zeta_2, row.objective) == (r.s[0], r.s[1], r.y[0], r.zeta[1], r.objective)
        assert (None if pd.isna(row.partner) else int(row.partner)) == r.partner
    eta = frame.groupby("t")[["s_1", "s_2"]].mean()
    assert np.allclose(frame.groupby("t")[["eta_1", "eta_2"]].first().to_numpy(), eta.to_numpy(), rtol=0, atol=1e-12)
    out = tmp_path / "x.parquet"
    assert launch("export", str(run_dir), "--format", "parquet", "--out", str(out)).returncode == 0
    table = pl.read_parquet(out)
    assert table.shape == (24, frame.shape[1]) and table["s_1"].to_list() == frame["s_1"].to_list()


@pytest.mark.zenoh
def test_export_of_a_cut_log_keeps_whole_steps_and_says_so(run_dir, tmp_path):
    cut = tmp_path / "cut"
    shutil.copytree(run_dir, cut)
    data = (cut / LOG_FILE).read_bytes()
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(data)
    ends = [(frame.get("t"), frame.get("agent"), unpacker.tell()) for frame in unpacker]
    stop = next(e for t, a, e in ends if (t, a) == (3, 2))   # steps 0..2 whole, step 3 half
    (cut / LOG_FILE).write_bytes(data[:stop])
    proc = launch("export", str(cut))
    assert proc.returncode == 0 and "cut" in proc.stderr and "3 whole steps" in proc.stderr
    assert sorted({r["t"] for r in _read(cut / "steps.csv")}) == ["0", "1", "2"]
    missing = launch("export", str(tmp_path))
    assert missing.returncode == 2 and "not a run directory" in missing.stderr
