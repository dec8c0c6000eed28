"""Shared pieces of the tests that run the launcher: where the checkout is, how long a run may
take, the launcher as a subprocess (:class:`Launched`) and a run's records in comparable form."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
from collections.abc import Iterable, Iterator
from pathlib import Path

import pytest

from agents.runlog import read_run
from benchmarks.faults import Launched  # noqa: F401  (the launcher as a child process; the fault bench's too)

#: The checkout (``launch.py`` lives here).
ROOT = Path(__file__).resolve().parent.parent
#: Upper bound on one whole launcher run (start-up of four agent processes included).
RUN_TIMEOUT_S = 600.0
#: Steps of the short launcher runs (a smoke run: fewer than the horizon, which the launcher
#: allows), and of the in-process reference run they are compared with (``inproc_records``).
SMOKE_STEPS = 4


def comparable(run_dir: Path) -> list[str]:
    """The records of the run in ``run_dir``, by (t, agent), as JSON text (NaN compares equal)."""
    records = sorted(read_run(run_dir).records, key=lambda r: (r.t, r.agent))
    return [json.dumps(r.comparable(), sort_keys=True) for r in records]


def ip(*args: str) -> None:
    """``ip ARGS`` (iproute2), failing on an error."""
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextlib.contextmanager
def namespaces(hosts: Iterable[str]) -> Iterator[tuple[dict[str, str], str]]:
    """A network namespace per host, removed at the end: ({host: namespace}, the tag that makes
    this process's names unique, for its links). Skips the test, with the reason, where namespaces
    cannot be made (not root, no iproute2)."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`)")
    tag = str(os.getpid())[-6:]
    names = {h: f"dpmtl{h}{tag}" for h in hosts}
    made = []
    try:
        try:
            for n in names.values():
                ip("netns", "add", n)
                made.append(n)
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot create network namespaces here: {exc.stderr.strip()}")
        yield names, tag
    finally:
        for n in made:
            subprocess.run(["ip", "netns", "del", n], capture_output=True)
