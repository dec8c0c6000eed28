"""Shared pieces of the tests that run the launcher: where the checkout is, how long a run may
take, the launcher as a subprocess (:class:`Launched`) and a run's records in comparable form."""

from __future__ import annotations

import json
from pathlib import Path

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
