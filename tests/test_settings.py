"""Every setting is declared once: the command lines take their choices and defaults from where they
are declared, and the agent's command line has one builder (:func:`agents.launcher.agent_command`).
The Zenoh lease is tests/test_zenoh_io.py's; the README's keys and flags are tests/test_docs.py's."""

from __future__ import annotations

import ast
import logging
import signal
from pathlib import Path

import pytest

from agents import __main__ as agent_cli
from agents import agent, audit, export, launcher, sweep, zenoh_io
from agents.launcher import agent_command
from dpmtl_core import scenario
from dpmtl_core import sweep as core_sweep
from dpmtl_core.controller import STRATEGIES

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parent.parent


def _options(p) -> dict[str, object]:
    return {s: a for a in p._actions for s in a.option_strings}


def test_choices_come_from_their_declarations():
    cli, launch = _options(agent_cli.parser()), _options(launcher._parser())
    assert tuple(cli["--strategy"].choices) == STRATEGIES and cli["--strategy"].default == STRATEGIES[0]
    assert tuple(cli["--setup"].choices) == agent.SETUP_MODES
    assert tuple(cli["--clock"].choices) == agent_cli.CLOCKS
    assert tuple(launch["--clock"].choices) == ("lockstep", "virtual", "wall") == launcher.clocks()
    assert set(launch["--clock"].choices) == set(core_sweep.CLOCKS) | set(agent_cli.CLOCKS)
    assert tuple(launch["--transport"].choices) == launcher.TRANSPORTS
    assert tuple(_options(sweep._parser())["--clock"].choices) == core_sweep.CLOCKS
    audit_options = _options(audit._parser())
    assert tuple(audit_options["--mechanism"].choices) == scenario.choices("privacy.mechanism") == ("classic", "analytic")
    assert tuple(audit_options["--consensus-input"].choices) == scenario.choices("estimator.consensus_input")
    assert export.FORMATS == ("csv", "parquet", "mcap")


def test_a_scenario_keys_choices_are_its_declarations():
    from dataclasses import fields

    declared = {f.metadata["path"]: f.metadata["default"] for f in fields(scenario.Scenario) if "path" in f.metadata}
    for path in ("graph.gossip", "graph.exchange", "privacy.mechanism", "privacy.noise", "estimator.consensus_input",
                 "estimator.bound", "estimator.order", "controller.cost", "controller.others",
                 "controller.encoding"):
        options = scenario.choices(path)
        assert len(options) >= 2 and options[0] == declared[path], path   # the default first
        section, key = path.split(".")
        bad = scenario.load("case_study").resolved()
        bad[section][key] = "no-such-choice"
        with pytest.raises(scenario.ScenarioError, match="must be one of " + ", ".join(repr(o) for o in options)):
            scenario.from_mapping(bad)
    with pytest.raises(ValueError, match="controller.horizon: not a key with a fixed set of values"):
        scenario.choices("controller.horizon")
    with pytest.raises(ValueError, match="no such scenario key"):
        scenario.choices("controller.nope")


def test_no_command_line_spells_out_its_choices():
    """``choices=`` is never a literal list in the runtime: a literal repeats a declaration."""
    literal = []
    for path in sorted((ROOT / "agents").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument":
                for kw in node.keywords:
                    if kw.arg == "choices" and isinstance(kw.value, (ast.Tuple, ast.List, ast.Set)):
                        literal.append(f"{path.name}:{node.lineno} {ast.unparse(node.args[0])}")
    assert literal == []


def test_one_declaration_sets_the_agent_process_defaults(monkeypatch, tmp_path):
    """Change the barrier time-out and the lease where they are declared, and the agent process's
    help, its lock-step agent and its free-running agent (the setup time-out) all follow."""
    from agents import free_agent

    monkeypatch.setattr(agent, "DEFAULT_BARRIER_TIMEOUT_S", 7.5)
    monkeypatch.setattr(zenoh_io, "DEFAULT_LEASE_MS", 1234)
    helps = {a.dest: a.help for a in agent_cli.parser()._actions}
    assert "(default 7.5)" in helps["barrier_timeout"] and "(default 1234)" in helps["lease_ms"]
    calls: dict[str, dict] = {}

    def called(clock: str):
        def run(*args, **kwargs) -> int:
            calls[clock] = kwargs
            return 0
        return run

    monkeypatch.setattr(agent, "run_agent", called("lockstep"))
    monkeypatch.setattr(free_agent, "run_free_agent", called("wall"))
    monkeypatch.setattr(signal, "signal", lambda *a: None)       # main() installs a SIGTERM handler
    monkeypatch.setattr(logging, "basicConfig", lambda **k: None)
    base = agent_command(1, "case_study", "r1", "tcp/127.0.0.1:7447", 20, 3)[3:]   # without python -m agents
    assert agent_cli.main(base) == 0
    assert agent_cli.main(base + ["--clock", "wall", "--start-at", "0", "--plant", str(tmp_path / "p.json")]) == 0
    assert (calls["lockstep"]["barrier_timeout"], calls["lockstep"]["lease_ms"]) == (7.5, 1234)
    assert (calls["wall"]["setup_timeout"], calls["wall"]["lease_ms"]) == (7.5, 1234)
    # the launcher's start-in default for remote agents, and its help, are one constant too
    start_in = _options(launcher._parser())["--start-in"].help
    assert f"{launcher.DEFAULT_REMOTE_START_IN_S:g} when some run elsewhere" in start_in
    assert f"{launcher.LOCAL_START_IN_S:g} + {launcher.PER_AGENT_START_IN_S:g} per agent" in start_in


def test_the_agent_command_line_is_what_the_agent_process_reads(tmp_path):
    plant = tmp_path / "plant-2.json"
    cmd = agent_command(2, "case_study", "r1", "tcp/127.0.0.1:7447", 40, 2210, python="py",
                        credentials=tmp_path / "agent2.cred", wall=(1.7e9 + 0.125, 0.5, plant))
    assert cmd[:3] == ["py", "-m", "agents"]
    args = agent_cli.parser().parse_args(cmd[3:])
    assert (args.id, args.scenario, args.run_id, args.connect, args.steps, args.seed) == (
        2, "case_study", "r1", "tcp/127.0.0.1:7447", 40, 2210)
    assert (args.clock, args.start_at, args.period, args.plant) == ("wall", 1.7e9 + 0.125, 0.5, plant)
    assert args.credentials == tmp_path / "agent2.cred"
    short = agent_cli.parser().parse_args(agent_command(1, "case_study", "r1", "tcp/127.0.0.1:7447")[3:])
    assert (short.steps, short.seed, short.clock, short.credentials) == (None, None, "lockstep", None)


def _builds_the_agent_command(node: ast.AST) -> bool:
    """A list literal with ``"-m", "agents"`` and ``"--id"``: an agent command line spelt out."""
    if not isinstance(node, ast.List):
        return False
    words = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
    return "--id" in words and any(a == "-m" and b == "agents" for a, b in zip(words, words[1:]))


def test_the_agent_command_line_is_built_in_one_place():
    """Only :func:`agents.launcher.agent_command` spells out ``python -m agents --id ...``; the
    launcher, the bench and the tests use it (helpers that run ``python -m agents`` with arbitrary
    arguments, to test bad command lines, are not agent command lines)."""
    found = [(str(path.relative_to(ROOT)), node.lineno)
             for pkg in ("agents", "benchmarks", "tests") for path in sorted((ROOT / pkg).rglob("*.py"))
             for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))) if _builds_the_agent_command(node)]
    assert len(found) == 1 and found[0][0] == "agents/launcher.py", found
