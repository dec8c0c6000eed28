"""``dpmtl new swarm``: write a generated scenario (:func:`dpmtl_core.swarm.swarm`) to a TOML file.

The file is the scenario in the file's layout (every key the generator sets, the rest left to
the defaults), so a user can edit it; ``--scenario FILE`` runs it and ``--set`` changes it like
any other scenario, and :func:`dpmtl_core.scenario.load` reads it back to the same scenario.
Bad arguments are one line on stderr and exit status 2 (:mod:`agents.exits`).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Sequence

from agents.exits import EXIT_FAILED, EXIT_OK, EXIT_USAGE
from agents.supervise import PROG, int_flag, OneLineParser, err
from dpmtl_core import swarm


def _parser() -> OneLineParser:
    p = OneLineParser(prog=f"{PROG} new swarm",
                description="Write a generated swarm scenario (n agents on a ring or a 2-D grid, each visiting "
                            "its own goal, the centroid visiting the centre) to a TOML file you can edit and run "
                            f"with '{PROG} --scenario FILE'.")
    p.add_argument("--n", type=int_flag(2), required=True, metavar="N", help="number of agents (>= 2)")
    p.add_argument("--graph", choices=swarm.GRAPHS, default=swarm.GRAPHS[0], help="the gossip graph (default: ring)")
    p.add_argument("--rows", type=int_flag(1), metavar="R",
                   help="grid only: R rows of N / R agents (default: a square grid, N a square)")
    p.add_argument("--steps", type=int_flag(1), default=50, metavar="T", help="run.steps (default: 50)")
    p.add_argument("--seed", type=int_flag(0), default=0, metavar="S", help="run.seed (default: 0)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.toml", help="the scenario file to write")
    return p


def main(argv: Sequence[str]) -> int:
    """``dpmtl new swarm ARGS``; the exit status."""
    argv = list(argv)
    if not argv or argv[0] != "swarm":
        err(f"new: error: expected 'new swarm', got {' '.join(['new', *argv[:1]])!r} (see {PROG} new swarm --help)")
        return EXIT_USAGE
    args = _parser().parse_args(argv[1:])
    if args.out.suffix != ".toml":
        err(f"new swarm: error: --out: the scenario file must end in .toml, got {str(args.out)!r}")
        return EXIT_USAGE
    if args.rows is not None and args.graph != "grid":
        err("new swarm: error: --rows: only with --graph grid")
        return EXIT_USAGE
    from dpmtl_core import scenario, swarm

    try:
        sc = swarm.swarm(args.n, args.graph, steps=args.steps, seed=args.seed, rows=args.rows)
    except ValueError as e:
        reason = str(e).splitlines()[0]
        flag = "--rows" if "rows" in reason or "square" in reason else "--steps" if "steps" in reason else "--n"
        err(f"new swarm: error: {flag}: {reason}")
        return EXIT_USAGE
    command = " ".join(["new", "swarm", f"--n {args.n}", f"--graph {args.graph}"]
                       + ([f"--rows {args.rows}"] if args.rows is not None else [])
                       + [f"--steps {args.steps}", f"--seed {args.seed}"])
    text = scenario.to_toml(sc.raw, header=f"written by '{PROG} {command}'\nrun it: {PROG} --scenario {args.out}")
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
    except OSError as e:
        err(f"new swarm: error: --out: cannot write {str(args.out)!r}: {e.strerror or e}")
        return EXIT_FAILED
    print(f"wrote {args.out}: {sc.n} agents, {args.graph}, {sc.steps} steps, seed {sc.seed}", file=sys.stderr)
    return EXIT_OK


__all__ = ["main"]
