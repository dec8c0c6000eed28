"""The package as a user installs it: a wheel in a fresh virtual environment, outside the checkout.

The wheel is built from a copy of the source tree (nothing left over from an earlier build can
slip in), installed with its dependencies by pip, and run from directories that are not the
checkout: the console script, the Zenoh configs (package data, read with importlib.resources)
and the shipped scenarios must all come from the installed package.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from dpmtl_core import __version__
from tests.support import ROOT, RUN_TIMEOUT_S

#: Building the wheel and installing it with its dependencies (from pip's cache when it has them).
INSTALL_TIMEOUT_S = 900.0
#: What a source tree holds besides the source: never copied into the build.
NOT_SOURCE = shutil.ignore_patterns(".git", ".venv", "build", "dist", "runs", "*.egg-info", "__pycache__",
                                    ".pytest_cache", ".hypothesis")


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 0, f"{cmd} exited with {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    """(bin directory of a fresh venv with the wheel installed, an environment that runs it)."""
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    source = tmp / "source"
    shutil.copytree(ROOT, source, ignore=NOT_SOURCE)
    dist = tmp / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--wheel-dir", str(dist), str(source)], tmp, env,
         INSTALL_TIMEOUT_S)
    (wheel,) = dist.glob("dpmtl-*.whl")
    venv.create(tmp / "venv", with_pip=True)
    bin_dir = tmp / "venv" / "bin"
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    _run([str(bin_dir / "python"), "-m", "pip", "install", str(wheel)], tmp, env, INSTALL_TIMEOUT_S)
    return bin_dir, env


@pytest.mark.zenoh
@pytest.mark.slow
def test_an_installed_wheel_runs_over_zenoh_and_reports_from_anywhere(installed, tmp_path):
    bin_dir, env = installed
    python, dpmtl = str(bin_dir / "python"), str(bin_dir / "dpmtl")
    where = _run([python, "-c", "import agents, dpmtl_core, importlib.resources as r; "
                  "print(agents.__file__); print(dpmtl_core.__file__); "
                  "print(sorted(p.name for p in r.files('agents.broker_config').iterdir() if p.name.endswith('.json5'))); "
                  "print(r.files('agents').joinpath('py.typed').is_file(), r.files('dpmtl_core').joinpath('py.typed').is_file())"],
                 tmp_path, env, 120).stdout.splitlines()
    venv_dir = bin_dir.parent.resolve()
    for line in where[:2]:  # the installed package, not the checkout
        assert Path(line).resolve().is_relative_to(venv_dir), where
    assert where[2] == "['agent.json5', 'router.json5', 'secure_router.json5']", where
    assert where[3] == "True True", where  # typed packages (PEP 561)

    assert _run([dpmtl, "--version"], tmp_path, env, 120).stdout.strip() == f"dpmtl {__version__}"

    work, elsewhere = tmp_path / "work", tmp_path / "elsewhere"
    work.mkdir()
    elsewhere.mkdir()
    done = _run([dpmtl, "--steps", "3"], work, env, RUN_TIMEOUT_S)  # the default transport: Zenoh
    assert "transport zenoh" in done.stdout and "3 of 3 steps" in done.stdout, done.stdout
    (run_dir,) = [d for d in (work / "runs").iterdir() if not d.is_symlink()]
    report = _run([dpmtl, "report", str(run_dir)], elsewhere, env, 120)

    def table(stdout: str) -> list[str]:  # the run directory is named as it was given
        return [line for line in stdout.splitlines() if not line.startswith("run directory")]

    assert table(report.stdout) == table(done.stdout)  # the same table, from the run log alone
    assert (run_dir / "consensus.png").is_file() and list(elsewhere.iterdir()) == []

    # The bench is part of the source checkout, not of the wheel: it says so at once.
    bench = subprocess.run([dpmtl, "bench", "--quick"], cwd=elsewhere, env=env, capture_output=True, text=True,
                           timeout=120, stdin=subprocess.DEVNULL)
    assert bench.returncode == 1 and "source checkout" in bench.stderr and bench.stdout == "", bench.stderr
    installed_names = _run([python, "-c", "import importlib.util as u; print(u.find_spec('benchmarks') is None)"],
                           elsewhere, env, 120).stdout.strip()
    assert installed_names == "True"  # no top-level `benchmarks` in site-packages
