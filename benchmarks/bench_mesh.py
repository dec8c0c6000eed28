"""A swarm over a router mesh against the same swarm over one router, side by side (docs/design.md D8).

``swarm(n)`` (one gossip round a step) runs twice over Zenoh, one process per agent, in one
invocation: first with every agent a client of one embedded router, then over ``routers``
embedded routers on loopback ports, each connected to every other (what ``launch.py --hosts``
builds), the agents dealt round-robin, so every edge of the ring joins two routers. Per layout:
wall per step after the first step, the time to the first step (start-up), and whether the two
runs gave the same records. All processes share this machine's cores: the figure is what the
extra router hops cost, not what spreading agents over hosts gains.

    python -m benchmarks.bench_mesh [--n 48] [--routers 3] [--steps 6]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from benchmarks.bench import mesh_lines, mesh_section


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_mesh", description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=48, help="agents (default 48)")
    parser.add_argument("--routers", type=int, default=3, help="routers of the mesh (default 3)")
    parser.add_argument("--steps", type=int, default=6, help="steps of each run (default 6)")
    args = parser.parse_args(argv)
    workdir = Path(tempfile.mkdtemp(prefix="dpmtl-bench-mesh-"))
    try:
        res = mesh_section(args.n, args.routers, args.steps, workdir)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    print("\n".join(mesh_lines(res)))
    print(json.dumps(res))
    return 0 if res["records_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
