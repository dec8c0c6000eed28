"""``dpmtl audit``: the empirical privacy audit (:mod:`dpmtl_core.audit`) as a command.

It prints a table (one row per audited agent), writes the results as JSON and draws
``audit.png`` beside the JSON: per agent the attacks' empirical trade-off curves against the
boundary of the claimed (ε, δ) region and the Gaussian mechanism's exact curve G_μ.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any, Sequence

from agents.supervise import EXIT_OK, EXIT_USAGE, PROG, StdoutToStderr, err
from dpmtl_core.scenario import ScenarioError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"{PROG} audit",
        description="Audit each agent's (epsilon, delta) claim empirically: two adjacent state "
                    "trajectories of the agent (l2 distance nu), fresh noise per trial, the agent's "
                    "wire computed by the agents' own code, two attackers (the likelihood-ratio test "
                    "and a logistic regression fitted on held-out trials), and a one-sided 95 %% "
                    "lower bound epsilon_lb from Clopper-Pearson intervals. With the public consensus "
                    "input epsilon_lb <= epsilon is expected; with true-state it exceeds it (the leak).")
    p.add_argument("--scenario", default="case_study", metavar="NAME|PATH",
                   help="a shipped scenario name or a scenario file (default: case_study)")
    p.add_argument("--agent", type=int, action="append", metavar="I",
                   help="audit agent I (repeatable; default: every agent)")
    p.add_argument("--trials", type=int, default=20000, metavar="N",
                   help="trials per trajectory of the pair, half to fit the attacks, half to test "
                        "(default: 20000)")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the trials' noise (default: 0)")
    p.add_argument("--consensus-input", choices=("public", "true-state"),
                   help="override the scenario's estimator.consensus_input")
    p.add_argument("--mechanism", choices=("classic", "analytic"),
                   help="override the scenario's privacy.mechanism")
    p.add_argument("--out", type=Path, default=Path("runs") / "audit.json", metavar="FILE",
                   help="where to write the JSON (default: runs/audit.json); audit.png goes beside it")
    return p


def _scenario(args: argparse.Namespace):
    from dpmtl_core import scenario as scenario_mod

    sc = scenario_mod.load(args.scenario)
    if args.consensus_input is None and args.mechanism is None:
        return sc
    raw = sc.resolved()
    if args.consensus_input is not None:
        raw.setdefault("estimator", {})["consensus_input"] = args.consensus_input
    if args.mechanism is not None:
        raw.setdefault("privacy", {})["mechanism"] = args.mechanism
    return scenario_mod.from_mapping(raw, f"{sc.source} (audit overrides)")


def table(results: Sequence[Any]) -> list[str]:
    """The audit table: one row per agent."""
    from agents.report import _columns

    rows = [["agent", "mechanism", "consensus", "epsilon", "delta", "eps_lb LR", "eps_lb logistic",
             "eps_lb / eps", "claim"]]
    for r in results:
        lr, lg = (a.epsilon_lower_bound for a in r.attacks)
        rows.append([str(r.agent), r.mechanism, r.consensus_input, f"{r.epsilon_claimed:.3f}", f"{r.delta:.3f}",
                     f"{lr:.3f}", f"{lg:.3f}", f"{r.epsilon_lower_bound / r.epsilon_claimed:.2f}",
                     "REFUTED" if r.epsilon_lower_bound > r.epsilon_claimed else "not refuted"])
    return _columns(rows, [True, False, False, True, True, True, True, True, False])


def draw(results: Sequence[Any], path: Path) -> Path:
    """``audit.png``: per agent, β against α for each attack, the (ε, δ) region's boundary and G_μ."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from dpmtl_core.audit import gaussian_tradeoff

    fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 3.6), squeeze=False)
    alpha = np.linspace(0, 1, 401)
    for ax, r in zip(axes[0], results):
        boundary = np.maximum.reduce([np.zeros_like(alpha), 1 - r.delta - np.exp(r.epsilon_claimed) * alpha,
                                      np.exp(-r.epsilon_claimed) * (1 - r.delta - alpha)])
        ax.fill_between(alpha, 0, boundary, color="0.85", label=f"excluded by ({r.epsilon_claimed:.2f}, {r.delta:g})")
        ax.plot(alpha, gaussian_tradeoff(r.mu, alpha), "k--", lw=1, label=f"G_mu, mu = {r.mu:.2f}")
        for a in r.attacks:
            ax.plot(*a.curve, lw=1.2, label=f"{a.name}: eps_lb {a.epsilon_lower_bound:.2f}")
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="false positive rate", ylabel="false negative rate",
               title=f"agent {r.agent} ({r.mechanism}, {r.consensus_input})")
        ax.set_aspect("equal")
        ax.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: Sequence[str]) -> int:
    """``dpmtl audit ...``: the exit status."""
    args = _parser().parse_args(argv)
    from dpmtl_core import audit

    try:
        sc = _scenario(args)
    except ScenarioError as e:
        err(f"error: {e}")
        return EXIT_USAGE
    agents = args.agent or [a.id for a in sc.agents]
    bad = [a for a in agents if not 1 <= a <= sc.n]
    if bad:
        err(f"error: --agent {bad[0]}: the scenario's agents are 1..{sc.n}")
        return EXIT_USAGE
    if args.trials < 100:
        err(f"error: --trials {args.trials}: at least 100 trials are needed (half fit, half test)")
        return EXIT_USAGE
    start = time.perf_counter()
    with StdoutToStderr():        # HiGHS' banner: stdout holds the table only
        run = audit.run_for_audit(sc, agents)
    missing = [a for a in agents if audit.adjacent_pair(run, a) is None]
    if missing:
        err(f"error: agent {missing[0]} never exchanges in the {sc.steps} steps: nothing of zeta to audit")
        return EXIT_USAGE
    results = [audit.audit_agent(run, a, args.trials, args.seed) for a in agents]
    wall = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"scenario": sc.name, "seed": args.seed, "run_steps": run.scenario.steps, "wall_s": wall,
           "confidence": 0.95, "results": [r.to_dict() for r in results]}
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    tmp.replace(args.out)
    png = draw(results, args.out.with_name("audit.png"))
    print(f"privacy audit of {sc.name}: {args.trials} trials per trajectory, seed {args.seed}, {wall:.1f} s")
    print("\n".join(table(results)))
    print("eps_lb: one-sided 95 % lower bound on epsilon at the agent's delta (Clopper-Pearson, held-out trials)")
    print(f"results: {args.out}, plot: {png}")
    return EXIT_OK
