"""The bench and its baselines: ``python -m benchmarks`` (``python launch.py bench``) and the
single-part benchmarks (``python -m benchmarks.bench_controller``, ``.bench_gossip``,
``.bench_encoding``, ``.baseline_cvxpy``).

This package imports the runtime (:mod:`agents`) and the core (:mod:`dpmtl_core`) and is never
imported by them. It is part of the source checkout, not of the installed wheel.
"""

import agents  # noqa: F401  (first: one BLAS thread per process before numpy loads, docs/design.md D15)
