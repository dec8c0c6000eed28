"""``dpmtl new swarm``: a generated scenario written to a TOML file that loads back as the same
scenario, takes ``--set`` and runs on the virtual clock; bad arguments are one line, exit 2."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from agents.exits import EXIT_OK, EXIT_USAGE
from agents.launcher import main
from dpmtl_core import scenario, swarm


@pytest.mark.core
@pytest.mark.parametrize(("args", "expected"), [
    (["--n", "9", "--graph", "grid", "--steps", "12", "--seed", "3"], lambda: swarm.swarm(9, "grid", steps=12, seed=3)),
    (["--n", "6", "--graph", "grid", "--rows", "2"], lambda: swarm.swarm(6, "grid", rows=2)),
    (["--n", "5"], lambda: swarm.swarm(5, "ring")),
])
def test_the_file_loads_back_as_the_generated_scenario(tmp_path: Path, args: list[str], expected) -> None:
    out = tmp_path / "sub" / "s.toml"
    assert main(["new", "swarm", *args, "--out", str(out)]) == EXIT_OK
    tomllib.loads(out.read_text())          # valid TOML
    loaded, generated = scenario.load(out), expected()
    assert loaded.resolved() == generated.resolved()
    assert loaded.raw == generated.raw


@pytest.mark.core
def test_the_file_runs_on_the_virtual_clock_with_set(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "s.toml"
    assert main(["new", "swarm", "--n", "5", "--steps", "8", "--seed", "1", "--out", str(out)]) == EXIT_OK
    status = main(["--scenario", str(out), "--clock", "virtual", "--set", "graph.rounds=2",
                   "--out", str(tmp_path / "runs")])
    assert status == EXIT_OK
    (run,) = [p for p in (tmp_path / "runs").iterdir() if not p.is_symlink()]
    summary = json.loads((run / "summary.json").read_text())
    resolved = json.loads((run / "scenario.json").read_text())
    assert summary["complete"] and summary["planned_steps"] == 8
    assert resolved["graph"]["rounds"] == 2 and len(resolved["agents"]) == 5


@pytest.mark.core
@pytest.mark.parametrize(("args", "says"), [
    (["--n", "1"], "--n: must be >= 2, got 1"),
    (["--n", "x"], "--n: must be an integer"),
    (["--n", "15", "--graph", "grid"], "--rows: a grid needs a square number of agents, got 15"),
    (["--n", "12", "--graph", "grid", "--rows", "5"], "--rows: rows must be a positive divisor of n = 12"),
    (["--n", "4", "--rows", "2"], "--rows: only with --graph grid"),
    (["--n", "4", "--graph", "torus"], "--graph: invalid choice"),
    (["--n", "4", "--steps", "0"], "--steps: must be >= 1"),
    (["--n", "4", "--steps", "5"], "--steps: "),
    (["--n", "4", "--out", "s.json"], "--out: the scenario file must end in .toml"),
    (["--n", "4"], "the following arguments are required: --out"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture, args, says) -> None:
    if "required" not in says and "--out" not in args:
        args = [*args, "--out", str(tmp_path / "s.toml")]
    try:
        status = main(["new", "swarm", *args])
    except SystemExit as e:       # argparse's errors leave through sys.exit
        status = e.code
    err = capsys.readouterr().err
    assert status == EXIT_USAGE
    assert len(err.strip().splitlines()) == 1 and says in err and "Traceback" not in err
    assert not (tmp_path / "s.toml").exists()
