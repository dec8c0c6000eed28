"""The runtime: agent processes over Zenoh, the recorder, the launcher, reports and tools.

``agents.run(...)`` runs a scenario from Python (:func:`agents.api.run`); it is imported only
when called, so that ``python -m agents`` stays light.
"""

from __future__ import annotations

import os
from typing import Any

# One BLAS thread per process, set before numpy loads BLAS (docs/design.md D15): an agent's
# algebra is small and a run's parallelism is its processes, and BLAS threads that spin for a
# busy core made the 1,000-agent gossip design 10-20 times slower beside one other busy process.
# A value already set is kept.
for _name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")


def run(*args: Any, **kwargs: Any) -> Any:
    """Run a scenario and return its :class:`agents.api.RunResult` (see :func:`agents.api.run`)."""
    from agents.api import run as _run

    return _run(*args, **kwargs)
