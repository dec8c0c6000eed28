"""The report of a run: the results table and plots of a run directory (``dpmtl report DIR``),
and the progress bar of a live run.

Everything here reads the run directory (its log and ``summary.json``) or counts steps; nothing
touches a live session.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

from agents.exits import EXIT_FAILED, EXIT_INCOMPLETE, EXIT_OK, EXIT_USAGE
from agents.supervise import PROG, Stopped, err
from dpmtl_core.metrics import percentile
from dpmtl_core.scenario import ScenarioError


class Progress:
    """A progress bar of completed steps on ``stream``.

    On a terminal the line is redrawn in place (``\\r``); otherwise a line is printed each time
    another tenth of the run is done, so logs of batch jobs stay short. Thread-safe (the Zenoh
    recorder reports steps from its own thread).
    """

    WIDTH = 30

    def __init__(self, total: int, stream: Any = None, label: str = "step") -> None:
        self.total = max(int(total), 1)
        self.stream = stream if stream is not None else sys.stderr
        self.label = label
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.start = time.monotonic()
        self.done = 0
        self._next_tenth = 1
        self._drawn = False
        self._last_draw = 0.0
        self._lock = threading.Lock()

    @staticmethod
    def _clock(seconds: float) -> str:
        seconds = int(round(seconds))
        return f"{seconds // 60}:{seconds % 60:02d}"

    def begin(self) -> None:
        """Show the empty bar (on a terminal) before the first step is done."""
        with self._lock:
            self.start = time.monotonic()
            if self.tty and not self._drawn:
                self.stream.write(f"\r[{'-' * self.WIDTH}] 0/{self.total} {self.label}s   0%  starting ")
                self.stream.flush()
                self._drawn = True

    def update(self, done: int) -> None:
        """``done`` steps are complete (smaller or equal counts are ignored)."""
        with self._lock:
            if done <= self.done:
                return
            self.done = min(done, self.total)
            now = time.monotonic()
            elapsed = now - self.start
            pct = 100 * self.done // self.total
            if self.tty:
                if now - self._last_draw < 0.1 and self.done < self.total:
                    return
                self._last_draw = now
                fill = self.WIDTH * self.done // self.total
                eta = elapsed / self.done * (self.total - self.done)
                line = (f"\r[{'#' * fill}{'-' * (self.WIDTH - fill)}] {self.done}/{self.total} "
                        f"{self.label}s {pct:3d}%  {self._clock(elapsed)} elapsed, {self._clock(eta)} left ")
                self.stream.write(line)
                self._drawn = True
            else:
                if pct < 10 * self._next_tenth and self.done < self.total:
                    return
                self._next_tenth = pct // 10 + 1
                self.stream.write(f"{PROG}: {self.done}/{self.total} {self.label}s ({pct}%), "
                                  f"{elapsed:.1f} s\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar's line on a terminal."""
        with self._lock:
            if self.tty and self._drawn:
                self.stream.write("\n")
                self.stream.flush()
                self._drawn = False

# ---------------------------------------------------------------------------------- the table

def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def _yes(x: Any) -> str:
    return "n/a" if x is None else ("yes" if x else "NO")


def _columns(rows: list[list[str]], right: Sequence[bool]) -> list[str]:
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    out = []
    for r in rows:
        cells = [c.rjust(w) if right[k] else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))]
        out.append("  ".join(cells).rstrip())
    return out


def missing_records(n_steps: int, agents: Sequence[int], records: Sequence[Any]) -> dict[int, list[int]]:
    """Agent -> the steps of ``0..n_steps-1`` it has no record of in ``records`` (only the agents
    with some missing)."""
    have = {(r.t, r.agent) for r in records}
    out = {a: [t for t in range(n_steps) if (t, a) not in have] for a in agents}
    return {a: steps for a, steps in out.items() if steps}


def _ranges(steps: Sequence[int]) -> str:
    """``[3, 4, 5, 9]`` -> ``3..5, 9``."""
    parts, k = [], 0
    while k < len(steps):
        j = k
        while j + 1 < len(steps) and steps[j + 1] == steps[j] + 1:
            j += 1
        parts.append(str(steps[k]) if j == k else f"{steps[k]}..{steps[j]}")
        k = j + 1
    return ", ".join(parts)


def missing_text(missing: dict[int, list[int]]) -> str:
    """``records missing: agent 2 (steps 3..5, 9), agent 4 (step 11)``."""
    return "records missing: " + ", ".join(
        f"agent {a} ({'step' if len(st) == 1 else 'steps'} {_ranges(st)})" for a, st in sorted(missing.items()))


def report_text(run_dir: Path) -> tuple[str, list[str]]:
    """The results table of a run directory, from its log (and ``summary.json`` for what the log
    does not hold: message counts and wall time), and notes for stderr (a cut log, ...)."""
    text, notes, _ = _report(run_dir)
    return text, notes


def _report(run_dir: Path) -> tuple[str, list[str], bool]:
    """:func:`report_text`, and whether the run is incomplete: it was neither stopped nor cut,
    and records are missing (the notes say which)."""
    from agents.runlog import SUMMARY_FILE, read_run
    from dpmtl_core import scenario as scenario_mod
    from dpmtl_core.metrics import PAPER_ESTIMATION_ERROR, summarize

    log = read_run(run_dir)
    header = log.header
    try:
        # The run was validated when it started; a smoke run may be shorter than the horizon.
        sc = scenario_mod.from_mapping(header["scenario"], str(run_dir / "scenario.json"), short_run_ok=True)
    except ScenarioError as e:
        raise ValueError(f"the run's scenario cannot be read back: {e}") from None
    stored: dict[str, Any] = {}
    summary_path = run_dir / SUMMARY_FILE
    if summary_path.is_file():
        try:
            stored = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            stored = {}
    s = summarize(sc, log.records, log.events, None, seed=header["seed"])
    steps = s["steps"]
    notes: list[str] = []
    if log.truncated:
        notes.append(f"the run log was cut (no end frame: the run crashed or is still running); "
                     f"the table covers its {steps} whole steps")
    if steps < sc.steps:
        notes.append(f"the run stopped after {steps} of {sc.steps} steps"
                     + (f" ({stored['stopped']})" if stored.get("stopped") else ""))
    missing = missing_records(sc.steps, [a.id for a in sc.agents], log.records)
    incomplete = bool(missing) and not log.truncated and not stored.get("stopped")
    if missing:
        notes.append(missing_text(missing) + ("; the run is incomplete" if incomplete else ""))
    last = steps - 1
    is_case_study = sc.name == "case_study"

    lines = [f"run {run_dir.name}",
             f"scenario {sc.name}: {sc.n} agents, {steps} of {sc.steps} steps, seed {header['seed']}, "
             f"{header['noise']} noise, transport {header['transport']}", ""]

    head = ["agent", "spec phi_i", "min robustness"]
    head += [f"est. error {f'd{d + 1}'}" for d in range(sc.dim)]
    if is_case_study:
        head.append("paper")
    head += ["solve ms median", "p95"]
    rows = [head]
    for a in sc.agents:
        spec = s["agent_spec"].get(str(a.id), {})
        err = s["estimation_error"].get(str(a.id), [None] * sc.dim)
        solve = [r.solve_ms for r in log.records if r.agent == a.id and r.t <= last]
        row = [str(a.id), _yes(spec.get("satisfied")), _fmt(spec.get("min_robustness"), 3)]
        row += [_fmt(e) for e in err]
        if is_case_study:
            row.append(_fmt(PAPER_ESTIMATION_ERROR.get(a.id), 1))
        row += [_fmt(percentile(solve, 50), 1), _fmt(percentile(solve, 95), 1)]
        rows.append(row)
    right = [True, False, True] + [True] * sc.dim + ([True] if is_case_study else []) + [True, True]
    lines += _columns(rows, right)
    lines.append("")
    lines.append("est. error: mean over t = 1..T-1 of |zeta_i,d[t] - eta_d[t]| (state units)")
    if is_case_study:
        lines.append("paper: the estimation error the paper reports for the agent (Sec. VI)")
    if any(s["agent_spec"].get(str(a.id), {}).get("satisfied") is None for a in sc.agents):
        lines.append(f"n/a: a spec is judged on whole windows; {steps} steps are fewer than its horizon")
    lines.append("")

    sys_spec = s["system_spec"]
    if sys_spec.get("satisfied") is None:
        system = f"n/a (needs {sc.system.horizon} steps, the run has {steps})"
    else:
        system = (f"{_yes(sys_spec['satisfied'])}, min robustness {_fmt(sys_spec['min_robustness'], 3)} "
                  f"over {sys_spec['starts']} start times")
    cert_from = s["certified_from_step"]
    certificate = (f"from step {cert_from}" if cert_from is not None else "not certified at the end")
    certificate += f" ({s['certified_steps']} of {steps} steps certified for every agent)"
    messages = stored.get("messages")
    # Over Zenoh the agents report their counts when they finish: a stopped run has some or none.
    finished = (stored.get("recorder") or {}).get("agents_finished")
    if not stored:
        msg = "n/a (no summary.json)"
    elif not isinstance(messages, dict) or not messages or finished == []:
        msg = "n/a (not counted: the run was stopped)"
    else:
        msg = (f"{messages.get('published', 0)} outputs published, {messages.get('gossip', 0)} gossip "
               f"requests, {messages.get('rejected', 0)} rejected")
        if isinstance(finished, list) and len(finished) < sc.n:
            msg += f" (counted by agents {', '.join(map(str, finished))} only: the others did not finish)"
    wall = stored.get("wall_s")
    lost = s["lost_agents"]
    facts = [
        ("system spec phi_s (centroid eta)", system),
        (f"certificate (gamma_min = {sc.gamma_min:g})", certificate),
        ("fallbacks", str(s["fallbacks"])),
        ("gossip given up", str(sum(e.kind == "gossip_failed" for e in log.events))),
        ("messages", msg),
        ("lost agents", ", ".join(f"{x['agent']} (seen by {x['seen_by']} at t = {x['t']})" for x in lost) or "none"),
        ("wall time", f"{wall:.1f} s" if isinstance(wall, (int, float)) else "n/a"),
        ("run directory", f"{run_dir}{os.sep}"),
    ]
    free = stored.get("async")
    if isinstance(free, dict):
        facts[1:2] = async_facts(free)
    width = max(len(k) for k, _ in facts)
    lines += [f"{k.ljust(width)}  {v}" for k, v in facts]
    lines += infeasible_lines(s.get("infeasible") or {}, s.get("feasibility_warnings") or [])
    lines += [""] + privacy_lines(s["privacy"])
    return "\n".join(lines), notes, incomplete


def infeasible_lines(section: dict[str, Any], warnings: Sequence[str]) -> list[str]:
    """The block of ``summary["infeasible"]`` under the facts: one row per agent and predicate
    of the agent's first explained infeasible step, then the pre-run warnings
    (``summary["feasibility_warnings"]``); nothing when there is neither."""
    if not section and not warnings:
        return []
    def num(x: Any) -> str:
        return "n/a" if not isinstance(x, (int, float)) else f"{x:.4g}"

    lines = [""]
    if section:
        lines.append("infeasible MILPs (per agent, its first explained step: the predicates that cannot hold, "
                     "and the least shortfall in state units)")
        rows = [["agent", "from step", "steps", "formula", "predicate", "at t", "short by", "robustness", "found by"]]
        for agent, entry in section.items():
            head = [agent, str(entry["first_step"]), str(entry["steps"])]
            leaves = entry.get("leaves") or []
            if not leaves:
                found = entry.get("source") or "not recorded"
                rows.append(head + ["-", "-", "-", "-", "-", found])
                continue
            for k, leaf in enumerate(leaves):
                times, count = leaf["times"], leaf.get("count", len(leaf["times"]))
                at = str(times[0]) if count == 1 else f"{times[0]}..{times[-1]} ({count})"
                short = num(leaf["amounts"][0]) if count == 1 else f"sum {num(leaf.get('sum'))}"
                rob = [r for r in leaf.get("robustness", []) if r is not None]
                rob_text = (num(rob[0]) if count == 1 else f"min {num(min(rob))}") if rob else "n/a"
                found = entry.get("source") or "not recorded"
                if entry.get("exact") is False:
                    found += " (at most)"
                rows.append((head if k == 0 else ["", "", ""])
                            + [leaf["formula"], leaf["text"], at, short, rob_text, found])
        lines += _columns(rows, [True, True, True, False, False, True, True, True, False])
        lines += [f"why: {entry['message']}" for entry in section.values()]
    # a pre-run warning that step 0's explanation repeats is said once, by the explanation
    said = {agent for agent, entry in section.items()
            if entry.get("explained_step") == 0 and entry.get("source") == "initial state"}
    lines += [f"warning: {w}" for w in warnings if not any(w.startswith(f"agent {a}: ") for a in said)]
    return lines


def async_facts(section: dict[str, Any]) -> list[tuple[str, str]]:
    """The lines of a free-running run's ``summary["async"]`` (in place of the certificate's)."""
    def per_agent(d: dict[str, int]) -> str:
        return ", ".join(f"{i}: {v}" for i, v in d.items())

    age = section["data_age_periods"]
    rejoined = ", ".join(f"{x['agent']} at t = {x['t']}" for x in section["rejoined"]) or "none"
    back = ", ".join(f"{x['agent']} (seen by {x['seen_by']} at t = {x['t']})" for x in section["back"]) or "none"
    return [
        ("certificate", (f"rho_free: {section.get('certified_ticks', 0)} ticks certified" if section.get("certified")
                         else "rho_free: no tick certified")
         + ("; uncertified " + ", ".join(f"{n} ({why})" for why, n in section.get("uncertified", {}).items())
            if section.get("uncertified") else "")),
        (f"free-running ({section['clock']} clock)", f"period {section['period_s']:g} s"),
        ("deadline misses", per_agent(section["deadline_misses"])
         + (f" (not run: {per_agent(section['not_run'])})" if any(section["not_run"].values()) else "")),
        ("data age (periods)", f"median {_fmt(age['median'], 1)}, p95 {_fmt(age['p95'], 1)}, max {_fmt(age['max'], 0)}"),
        ("exchanges applied", per_agent(section["exchanges"])
         + f"; declined {sum(section['declined'].values())}, aborted {sum(section['aborted'].values())}"),
        ("neighbours back", back),
        ("rejoined", rejoined),
    ]


def privacy_lines(section: dict[str, Any]) -> list[str]:
    """The privacy block under the results table: one row per agent, the run's line, warnings."""
    rows = [["agent", "mechanism", "Delta = |c| nu", "sigma", "epsilon", "delta", "covers"]]
    for i, a in section["agents"].items():
        rows.append([i, a["mechanism"], _fmt(a["sensitivity"], 4), _fmt(a["sigma"], 4), _fmt(a["epsilon"], 4),
                     _fmt(a["delta"], 4), "outputs and zeta" if a["holds"] else "outputs only"])
    lines = ["privacy (per agent, over the whole run; adjacency: two state trajectories of the agent "
             "at l2 distance <= nu)"]
    lines += _columns(rows, [True, False, True, True, True, True, False])
    lines.append(f"privacy: {section['run']}")
    lines += [f"warning: {w}" for w in section["warnings"]]
    return lines


def _draw(run_dir: Path) -> list[Path]:
    try:
        from agents import plots

        return plots.draw_all(run_dir)
    except Stopped:
        raise
    except Exception as e:  # a plot must never lose a run: say so and go on
        err(f"could not draw the plots: {type(e).__name__}: {e}")
        return []


def finish(run_dir: Path) -> int:
    """Draw the plots and print the table of a finished (or stopped) run; the exit status:
    :data:`~agents.exits.EXIT_INCOMPLETE` if records are missing from a run that was neither
    stopped nor cut (the notes on stderr say which agents and steps)."""
    paths = _draw(run_dir)
    try:
        table, notes, incomplete = _report(run_dir)
    except Exception as e:
        err(f"cannot read the run back: {e}")
        return EXIT_FAILED
    for note in notes:
        err(note)
    print(table)
    if paths:
        print("plots: " + ", ".join(p.name for p in paths))
    sys.stdout.flush()
    return EXIT_INCOMPLETE if incomplete else EXIT_OK

def report(argv: Sequence[str]) -> int:
    """``dpmtl report DIR``: the table and plots of a recorded run; the exit status."""
    parser = argparse.ArgumentParser(
        prog=f"{PROG} report",
        description="Print the results table of a recorded run and redraw its plots, from its run "
                    "log only (a log cut by a crash is read up to its last whole record).")
    parser.add_argument("run_dir", metavar="DIR", type=Path, help="a run directory (runs/<run-id>/)")
    parser.add_argument("--animate", action="store_true",
                        help="also write paths.gif: the agents, the centroid and each zeta_i with rho moving "
                             "through the regions")
    args = parser.parse_args(argv)
    from agents.runlog import LOG_FILE, RunLogError, read_run

    run_dir: Path = args.run_dir
    if run_dir.is_symlink():  # runs/latest: report the run directory it points to
        run_dir = run_dir.parent / os.readlink(run_dir)
    if not (run_dir / LOG_FILE).is_file():
        err(f"{run_dir}: not a run directory (no {LOG_FILE})")
        return EXIT_USAGE
    try:
        read_run(run_dir)
    except (RunLogError, OSError) as e:
        err(f"cannot read the run log: {e}")
        return EXIT_FAILED
    status = finish(run_dir)
    if args.animate:
        from agents.plots import draw_animation

        try:
            print(f"animation: {draw_animation(run_dir).name}")
        except ValueError as e:
            err(f"no animation: {e}")
    return status
