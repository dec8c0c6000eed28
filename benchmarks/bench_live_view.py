"""``python -m benchmarks.bench_live_view [--steps N] [--pairs K] [--mcap-steps M]``: what the live
view and the MCAP export cost (README, "Watching a run").

1. The case study over Zenoh (one process per agent, the recorder here), N steps, without the view
   and with it (a Foxglove WebSocket client subscribed to every channel, reading every frame), K
   pairs one after the other in one run: wall per step after the first step, and the ratio
   with / without (the median over the pairs).
2. The case study in process for M steps, exported as MCAP (zstd chunks) with and without
   ``--ros2``: bytes per 1,000 steps, against the run log's.

The same figures are section 7 of ``python launch.py bench`` (:func:`benchmarks.bench.live_view_section`);
the client is :class:`benchmarks.foxglove_client.FoxgloveClient`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Sequence

from benchmarks.bench import live_view_lines, live_view_section


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_live_view", description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=100, help="steps of each run over Zenoh (default 100)")
    p.add_argument("--pairs", type=int, default=3, help="runs without and with the view (default 3)")
    p.add_argument("--mcap-steps", type=int, default=500, help="steps of the exported run (default 500)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="dpmtl-bench-view-") as tmp:
        res = live_view_section(args.steps, args.pairs, args.mcap_steps, Path(tmp))
    print("\n".join(live_view_lines(res)))
    print(json.dumps(res, indent=2), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
