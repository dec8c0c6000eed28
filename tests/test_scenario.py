"""Tests of dpmtl_core.scenario: shipped scenarios, the loader's validation, with_run/resolved, swarm.

The standard (docs/design.md §5): every bad value is rejected before anything runs with ONE ScenarioError
whose message names the file, the key path and the reason. Every rejection test below asserts all
three, not just that something raised.
"""

from __future__ import annotations

import dataclasses
import json
import math
from importlib import resources
from pathlib import Path

import pytest

from dpmtl_core import mtl
from dpmtl_core.scenario import Scenario, ScenarioError, from_mapping, load, shipped
from dpmtl_core.swarm import swarm

pytestmark = pytest.mark.core

CASE_TEXT = (resources.files("dpmtl_core.scenarios") / "case_study.toml").read_text(encoding="utf-8")


def mutate(text: str, *replacements: tuple[str, str]) -> str:
    """Apply each (old, new) replacement; each ``old`` must occur exactly once (no silent no-op)."""
    for old, new in replacements:
        assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times in the case study"
        text = text.replace(old, new)
    return text


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def assert_rejected(path: Path, key: str, reason: str) -> str:
    """``load(path)`` raises one ScenarioError '<file>: <key>: <reason...>'; returns the message."""
    result = None
    with pytest.raises(ScenarioError) as info:
        result = load(path)
    assert result is None  # nothing partially built is handed back
    msg = str(info.value)
    assert msg.startswith(f"{path}: {key}: "), msg
    assert path.name in msg
    assert reason in msg, msg
    return msg


# ----------------------------------------------------------------------------------------------
# Shipped scenarios


def test_shipped_lists_both_scenarios():
    assert shipped() == ["case_study", "centroid_goal"]


@pytest.mark.parametrize("name", ["case_study", "centroid_goal"])
def test_shipped_loads_by_name_and_by_path(name):
    by_name = load(name)
    assert isinstance(by_name, Scenario)
    assert by_name.name == name
    assert by_name.source == f"{name}.toml"
    path = Path(str(resources.files("dpmtl_core.scenarios") / f"{name}.toml"))
    by_path = load(path)
    by_str = load(str(path))
    assert by_path.source == str(path)
    assert by_path == dataclasses.replace(by_name, source=str(path))
    assert by_path.resolved() == by_name.resolved() == by_str.resolved()


def test_case_study_has_the_papers_values():
    s = load("case_study")
    assert s.n == 4
    assert [a.id for a in s.agents] == [1, 2, 3, 4]
    assert set(s.edges) == {(1, 2), (1, 4), (2, 3), (3, 4)}
    assert [a.initial for a in s.agents] == [(-100.0, -100.0), (100.0, 100.0), (-100.0, 10.0), (100.0, -10.0)]
    for a in s.agents:
        assert (a.a, a.b, a.c) == (0.1, 0.1, 0.1)
        assert a.u_max == 2.0
        assert math.log(6) - 1e-12 <= a.epsilon <= math.log(10) + 1e-12
        assert 0.1 <= a.delta <= 0.4
        assert a.formula.horizon == 15
    eps = [a.epsilon for a in s.agents]
    assert eps == sorted(eps)
    assert eps[0] == pytest.approx(math.log(6), abs=1e-12)
    assert eps[-1] == pytest.approx(math.log(10), abs=1e-12)
    assert [a.delta for a in s.agents] == [0.1, 0.2, 0.3, 0.4]
    assert s.system.horizon == 15
    assert s.horizon == 15
    assert s.r_min == 0.1
    assert s.gamma_min == 0.9
    assert s.steps == 500
    assert s.dim == 2 and s.bound == 100.0
    assert s.mechanism == "classic" and s.consensus_input == "public" and s.gossip == "optimal"
    assert s.regions["R1"] == mtl.Box((-10.0, -10.0), (10.0, 10.0))
    assert s.regions["R2"] == mtl.Box((-50.0, -50.0), (50.0, 50.0))
    # every agent starts inside the quadrant its G part requires
    for a in s.agents:
        quadrant = a.formula_text.split("in(")[-1].rstrip(")")
        assert s.regions[quadrant].signed_distance(a.initial) >= 0
    assert s.neighbours(1) == (2, 4) and s.neighbours(3) == (2, 4)
    adj = s.adjacency
    assert (adj == adj.T).all() and adj.sum() == 8 and adj.trace() == 0


def test_centroid_goal_values():
    s = load("centroid_goal")
    assert s.n == 4 and s.steps == 60 and s.seed == 7 and s.bound == 50.0 and s.horizon == 15
    assert isinstance(s.regions["North"], mtl.HalfPlane)
    assert all(a.epsilon == 1.5 and a.delta == 0.1 and a.a == 1.0 for a in s.agents)
    assert s.prior_variance == 2500.0


# ----------------------------------------------------------------------------------------------
# with_run and resolved


def test_with_run_returns_a_validated_copy_and_leaves_the_original():
    s = load("case_study")
    before = s.resolved()
    t = s.with_run(steps=200, seed=5)
    assert (t.steps, t.seed) == (200, 5)
    assert (s.steps, s.seed) == (500, 2210)
    assert s.resolved() == before
    assert s.raw["run"] == {"steps": 500, "seed": 2210}
    assert t.source == s.source
    # only the run changed
    tr = t.resolved()
    assert tr.pop("run") == {"steps": 200, "seed": 5, "period_s": 1.0}
    assert {k: v for k, v in before.items() if k != "run"} == tr
    assert s.with_run(seed=9).steps == 500
    assert s.with_run() == s


def test_equal_scenarios_hash_alike_and_key_one_dict_entry():
    """A scenario is hashable: equal ones (loaded twice, or rebuilt by with_run) hash alike and
    key one dict entry, and the others here do not collide; a pickled scenario keeps its hash."""
    import pickle

    s = load("case_study")
    assert hash(s) == hash(load("case_study")) == hash(s.with_run())
    cache = {s: 1, load("case_study"): 2, s.with_run(steps=200): 3, swarm(8, "ring"): 4, swarm(8, "ring"): 5}
    assert cache == {s: 2, s.with_run(steps=200): 3, swarm(8, "ring"): 5}
    assert len({hash(k) for k in cache}) == 3
    assert hash(pickle.loads(pickle.dumps(s))) == hash(s)


def test_with_run_allows_a_smoke_run_shorter_than_the_horizon():
    short = load("case_study").with_run(steps=3)
    assert short.steps == 3 and short.horizon == 15


def test_more_gossip_rounds_than_an_output_can_name_are_refused():
    from dpmtl_core.scenario import MAX_ROUNDS
    assert load("case_study").with_values({"graph.rounds": MAX_ROUNDS}).rounds == MAX_ROUNDS
    with pytest.raises(ScenarioError) as info:
        load("case_study").with_values({"graph.rounds": MAX_ROUNDS + 1})
    assert f"graph.rounds: must be <= {MAX_ROUNDS}: a lock-step output names one partner per round, " \
           f"got {MAX_ROUNDS + 1}" in str(info.value)


@pytest.mark.parametrize(
    "kwargs, key, reason",
    [
        ({"steps": 0}, "run.steps", "must be >= 1"),
        ({"seed": -1}, "run.seed", "must be >= 0"),
        ({"steps": 2.5}, "run.steps", "must be an integer"),
        ({"steps": True}, "run.steps", "must be an integer"),
    ],
)
def test_with_run_validates(kwargs, key, reason):
    s = load("case_study")
    with pytest.raises(ScenarioError) as info:
        s.with_run(**kwargs)
    msg = str(info.value)
    assert msg.startswith(f"case_study.toml: {key}: ") and reason in msg, msg
    assert s.steps == 500 and s.seed == 2210


@pytest.mark.parametrize("make", [lambda: load("case_study"), lambda: load("centroid_goal"),
                                  lambda: swarm(9, "grid")], ids=["case_study", "centroid_goal", "swarm"])
def test_resolved_round_trips(make):
    s = make()
    r = s.resolved()
    again = from_mapping(r, s.source)
    assert again.resolved() == r
    assert again == s
    # the resolved mapping survives JSON (inf sides included) and loads as a .json file
    json.loads(json.dumps(r))


def test_resolved_loads_as_json_file(tmp_path):
    s = load("case_study")
    p = tmp_path / "case.json"
    p.write_text(json.dumps(s.resolved()), encoding="utf-8")
    assert load(p).resolved() == s.resolved()


def test_from_mapping_does_not_keep_or_change_the_callers_mapping():
    r = load("case_study").resolved()
    s = from_mapping(r, "mine")
    r["run"]["steps"] = 1
    r["agents"][0]["epsilon"] = -5.0
    assert s.steps == 500 and s.raw["run"]["steps"] == 500
    assert s.raw["agents"][0]["epsilon"] == pytest.approx(math.log(6))
    assert s.with_run(seed=1).steps == 500
    bad = load("case_study").resolved()
    bad["run"]["steps"] = 3
    before = json.dumps(bad)
    with pytest.raises(ScenarioError, match=r"^mine: run\.steps: "):
        from_mapping(bad, "mine")
    assert json.dumps(bad) == before  # a failed validation leaves the caller's mapping untouched


# ----------------------------------------------------------------------------------------------
# Malformed scenario files: the case study with one change each.

AGENT1 = ('initial = [-100.0, -100.0]\nformula = "F[5,10) in(R1) & G[0,15) in(Q3)"\n'
          'epsilon = 1.791759469228055   # ln 6\ndelta = 0.1\n')

BAD = [
    # (id, replacements, key path, reason substring)
    ("unknown-section", [("[privacy]\n", "[plotting]\ncolour = 1\n\n[privacy]\n")],
     "plotting", "unknown section; known: agents, controller"),
    ("unknown-controller-key", [("[controller]\n", "[controller]\nhorizn = 15\n")],
     "controller.horizn", "unknown key; known: horizon, r_min"),
    ("epsilon-zero", [("epsilon = 1.791759469228055", "epsilon = 0")],
     "agents[0].epsilon", "must be in (0, inf], got 0"),
    ("epsilon-negative", [("epsilon = 2.302585092994046", "epsilon = -1.0")],
     "agents[3].epsilon", "got -1"),
    ("epsilon-string", [("epsilon = 1.791759469228055", 'epsilon = "ln 6"')],
     "agents[0].epsilon", "must be a number, got 'ln 6'"),
    ("epsilon-nan", [("epsilon = 1.791759469228055", "epsilon = nan")],
     "agents[0].epsilon", "must be finite"),
    ("epsilon-huge-int", [("epsilon = 1.791759469228055", "epsilon = " + "9" * 400)],
     "agents[0].epsilon", "too large"),
    ("delta-half-classic", [("delta = 0.2\n", "delta = 0.5\n")],
     "agents[1].delta", "must be in (0, 0.5) for the classic mechanism, got 0.5"),
    ("delta-default-classic", [("delta = 0.1\n", ""), ("nu = 1.0 ", "delta = 0.7\nnu = 1.0 ")],
     "defaults.delta", "for the classic mechanism, got 0.7 (used by agents[0])"),
    ("delta-one-analytic", [('mechanism = "classic"', 'mechanism = "analytic"'), ("delta = 0.1\n", "delta = 1.0\n")],
     "agents[0].delta", "must be in (0, 1), got 1"),
    ("mechanism-unknown", [('mechanism = "classic"', 'mechanism = "gaussian"')],
     "privacy.mechanism", "must be one of 'classic', 'analytic', got 'gaussian'"),
    ("steps-float", [("steps = 500 ", "steps = 500.5 ")], "run.steps", "must be an integer, got 500.5"),
    ("steps-zero", [("steps = 500 ", "steps = 0 ")], "run.steps", "must be >= 1, got 0"),
    ("seed-negative", [("seed = 2210", "seed = -3")], "run.seed", "must be >= 0, got -3"),
    ("r_min-bool", [("r_min = 0.1 ", "r_min = true ")], "controller.r_min", "must be a number, got True"),
    ("gamma_min-one", [("gamma_min = 0.9", "gamma_min = 1.0")], "system.gamma_min", "must be in [0, 1), got 1"),
    ("u_max-zero", [("u_max = 2.0", "u_max = 0.0")], "defaults.u_max", "must be in (0, inf], got 0"),
    ("prior-variance-zero", [("prior_variance = 1.0e4", "prior_variance = 0.0")],
     "estimator.prior_variance", "got 0"),
    ("disconnected", [("edges = [[1, 2], [1, 4], [2, 3], [3, 4]]", "edges = [[1, 2], [2, 3], [1, 3]]")],
     "graph.edges", "the graph is not connected: components {1, 2, 3}; {4}"),
    ("no-edges", [("edges = [[1, 2], [1, 4], [2, 3], [3, 4]]", "edges = []")],
     "graph.edges", "components {1}; {2}; {3}; {4}"),
    ("edge-undefined-agent", [("[3, 4]]", "[3, 4], [4, 5]]")],
     "graph.edges[4]", "agent 5 is not defined (ids are 1..4)"),
    ("edge-zero-agent", [("[[1, 2],", "[[0, 2],")], "graph.edges[0]", "agent 0 is not defined"),
    ("self-loop", [("[3, 4]]", "[3, 4], [2, 2]]")], "graph.edges[4]", "self-loop on agent 2"),
    ("edge-triple", [("[[1, 2],", "[[1, 2, 3],")], "graph.edges[0]", "must be a pair of agent ids"),
    ("edge-float", [("[[1, 2],", "[[1, 2.0],")], "graph.edges[0]", "must be a pair of agent ids"),
    ("edges-missing", [("edges = [[1, 2], [1, 4], [2, 3], [3, 4]]\n", "")], "graph.edges", "is required"),
    ("gossip-random", [('gossip = "optimal"', 'gossip = "random"')],
     "graph.gossip", "must be one of 'optimal', 'uniform', got 'random'"),
    ("ids-out-of-order", [("id = 1\n", "id = 2\n"), ("id = 2\ninitial = [100.0", "id = 1\ninitial = [100.0")],
     "agents[0].id", "agent ids must be 1..n in order; expected 1, got 2"),
    ("ids-duplicated", [("id = 3\n", "id = 2\n")], "agents[2].id", "expected 3, got 2"),
    ("id-float", [("id = 1\n", "id = 1.0\n")], "agents[0].id", "expected 1, got 1.0"),
    ("id-string", [("id = 1\n", 'id = "1"\n')], "agents[0].id", "expected 1, got '1'"),
    ("agent-unknown-key", [("id = 4\n", "id = 4\neps = 1.0\n")], "agents[3].eps", "unknown key"),
    ("initial-missing", [("initial = [-100.0, -100.0]\n", "")], "agents[0].initial", "is required"),
    ("initial-3d", [("initial = [-100.0, -100.0]", "initial = [-100.0, -100.0, 0.0]")],
     "agents[0].initial", "must have 2 coordinates (environment.dim), got 3"),
    ("initial-outside-bound", [("initial = [-100.0, -100.0]", "initial = [-100.5, -100.0]")],
     "agents[0].initial", "is outside the environment bound |s_d| <= 100"),
    ("initial-inf", [("initial = [-100.0, -100.0]", "initial = [-inf, -100.0]")],
     "agents[0].initial", "must be finite"),
    ("initial-huge-int", [("initial = [-100.0, -100.0]", "initial = [" + "9" * 400 + ", -100.0]")],
     "agents[0].initial", "too large"),
    ("initial-string", [("initial = [-100.0, -100.0]", 'initial = "origin"')],
     "agents[0].initial", "must be a non-empty list of numbers"),
    ("formula-syntax", [('"F[5,10) in(R1) & G', '"F[5,10) in(R1) && G')],
     "agents[0].formula", "at column 17"),
    ("formula-unknown-region", [('"F[10,15) in(R1)', '"F[10,15) in(R9)')],
     "agents[1].formula", "unknown region 'R9' (known: "),
    ("formula-not-string", [('formula = "F[0,10) in(R1) & G[0,15) in(Q4)"', "formula = 3")],
     "agents[2].formula", "must be a string, got 3"),
    ("system-formula-syntax", [('formula = "F[0,15) in(R2)"', 'formula = "F[0,15 in(R2)"')],
     "system.formula", "column"),
    ("region-lo-gt-hi", [("R1 = { lo = [-10.0, -10.0], hi = [10.0, 10.0] }", "R1 = { lo = [10.0, -10.0], hi = [-10.0, 10.0] }")],
     "regions.R1", "lo[0] = 10.0 is greater than hi[0] = -10.0"),
    ("region-box-and-halfplane", [("hi = [10.0, 10.0] }", "hi = [10.0, 10.0], a = [1.0, 0.0], b = 1.0 }")],
     "regions.R1", "must have keys lo, hi (box) or a, b (half-plane), got lo, hi, a, b"),
    ("region-wrong-dim", [("R1 = { lo = [-10.0, -10.0], hi = [10.0, 10.0] }", "R1 = { lo = [-10.0, -10.0, -1.0], hi = [10.0, 10.0, 1.0] }")],
     "regions.R1", "has dimension 3, the environment has dim = 2"),
    ("region-lo-hi-lengths", [("hi = [10.0, 10.0] }", "hi = [10.0] }")],
     "regions.R1", "lo has 2 entries but hi has 1"),
    ("halfplane-zero-normal", [("Q1 = {", "Z = { a = [0.0, 0.0], b = 1.0 }\nQ1 = {")],
     "regions.Z", "zero vector"),
    ("region-bad-name", [("Q1 = {", '"Q 1" = { lo = [0.0, 0.0], hi = [1.0, 1.0] }\nQ1 = {')],
     "regions.Q 1", "a region name must be letters, digits and _"),
    ("horizon-short", [("horizon = 15 ", "horizon = 10 ")],
     "controller.horizon", "must be at least the longest formula horizon H(φ) = 15, got 10"),
    ("run-shorter-than-horizon", [("steps = 500 ", "steps = 10 ")],
     "run.steps", "the run (10 steps) is shorter than the horizon H = 15"),
    ("consensus-input-secret", [('consensus_input = "public"', 'consensus_input = "secret"')],
     "estimator.consensus_input", "must be one of 'public', 'true-state', got 'secret'"),
    ("lipschitz-one-entry", [("lipschitz = [1.0, 1.0]", "lipschitz = [1.0]")],
     "estimator.lipschitz", "must be [L1, L2] with both > 0, got [1.0]"),
    ("lipschitz-negative", [("lipschitz = [1.0, 1.0]", "lipschitz = [1.0, -1.0]")],
     "estimator.lipschitz", "both > 0"),
    ("cost-grid-small", [("cost_grid = 33", "cost_grid = 2")], "controller.cost_grid", "must be >= 3, got 2"),
    ("name-missing", [('name = "case_study"\n', "")], "scenario.name", "is required"),
    ("run-array-of-tables", [("[run]\n", "[[run]]\n")], "run", "must be a table, got list"),
]


@pytest.mark.parametrize("repls, key, reason", [c[1:] for c in BAD], ids=[c[0] for c in BAD])
def test_malformed_scenario_is_rejected(tmp_path, repls, key, reason):
    path = write(tmp_path, mutate(CASE_TEXT, *repls))
    msg = assert_rejected(path, key, reason)
    # one error, or both when the change makes two (swapped ids), each "file: key: reason"
    assert msg.count(f"{path}: ") == (2 if repls[0][1] == "id = 2\n" and len(repls) == 2 else 1), msg


def test_every_error_of_a_file_is_reported_together(tmp_path):
    """A file with several errors says them all, one ``file: key: reason`` line each, up to
    MAX_ERRORS (then how many more); each key's checks and those across keys it allows."""
    from dpmtl_core.scenario import MAX_ERRORS

    path = write(tmp_path, mutate(CASE_TEXT, ("gamma_min = 0.9", "gamma_min = 1.5"),
                                  ("cost_grid = 33", "cost_grid = 2"),
                                  ("lipschitz = [1.0, 1.0]", "lipschitz = [1.0]"),
                                  ('gossip = "optimal"', 'gossip = "random"')))
    with pytest.raises(ScenarioError) as info:
        load(path)
    lines = str(info.value).splitlines()
    assert sorted(line.split(": ")[1] for line in lines) == sorted(
        ["system.gamma_min", "graph.gossip", "estimator.lipschitz", "controller.cost_grid"]), lines
    assert all(line.startswith(f"{path}: ") for line in lines)
    assert info.value.errors == tuple(lines)
    # the agents' entries too: every entry, every key of it
    text = CASE_TEXT.replace("id = 1\n", "id = 1\ncolour = 1\n", 1).replace("id = 3\n", "id = 3\nshade = 2\n", 1)
    text = text.replace("initial = [", "initial = [999.0, ", 1)
    with pytest.raises(ScenarioError) as info:
        load(write(tmp_path, text))
    keys = sorted(line.split(": ")[1] for line in str(info.value).splitlines())
    assert keys == ["agents[0].colour", "agents[0].initial", "agents[2].shade"], str(info.value)
    # at most MAX_ERRORS lines, then how many more
    text = CASE_TEXT
    for i in range(1, 12):
        text = text.replace("[run]\n", f"[run]\nbogus{i} = 1\n", 1)
    with pytest.raises(ScenarioError) as info:
        load(write(tmp_path, text))
    lines = str(info.value).splitlines()
    assert len(lines) == MAX_ERRORS + 1 and lines[-1] == f"... and {11 - MAX_ERRORS} more", lines
    assert len(info.value.errors) == 11


def test_formula_syntax_error_shows_the_caret(tmp_path):
    path = write(tmp_path, mutate(CASE_TEXT, ('"F[5,10) in(R1) & G', '"F[5,10) in(R1) && G')))
    msg = assert_rejected(path, "agents[0].formula", "column 17")
    lines = msg.splitlines()
    text_line = next(ln for ln in lines if "F[5,10) in(R1) && G" in ln)
    caret_line = lines[lines.index(text_line) + 1]
    assert caret_line.strip() == "^"
    # the caret sits under the second '&' (column 17 of the formula text)
    assert caret_line.index("^") - text_line.index("F[5,10)") == 16


def test_delta_above_half_is_accepted_with_the_analytic_mechanism(tmp_path):
    text = mutate(CASE_TEXT, ('mechanism = "classic"', 'mechanism = "analytic"'), ("delta = 0.1\n", "delta = 0.7\n"))
    s = load(write(tmp_path, text, "analytic.toml"))
    assert s.mechanism == "analytic"
    assert s.agents[0].delta == 0.7


def test_the_case_study_text_itself_loads_from_tmp(tmp_path):
    # guard for the table above: the unchanged text is valid, so each case fails for its one change
    s = load(write(tmp_path, CASE_TEXT, "copy.toml"))
    assert s.resolved() == load("case_study").resolved()


def test_a_default_delta_overridden_by_every_agent_is_not_an_error(tmp_path):
    s = load(write(tmp_path, mutate(CASE_TEXT, ("nu = 1.0 ", "delta = 0.7\nnu = 1.0 "))))
    assert [a.delta for a in s.agents] == [0.1, 0.2, 0.3, 0.4]


def test_invalid_toml_names_the_file(tmp_path):
    path = write(tmp_path, mutate(CASE_TEXT, ("steps = 500 ", "steps = = 500 ")), "syntax.toml")
    result = None
    with pytest.raises(ScenarioError) as info:
        result = load(path)
    assert result is None
    msg = str(info.value)
    assert msg.startswith(f"{path}: not valid TOML: ") and "line" in msg, msg


def test_invalid_json_names_the_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"scenario": {"name": "x"},\n oops}', encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load(path)
    assert str(info.value).startswith(f"{path}: line 2: ")


def test_json_top_level_must_be_a_table(tmp_path):
    path = tmp_path / "list.json"
    path.write_text("[1, 2]", encoding="utf-8")
    with pytest.raises(ScenarioError, match="must be a table of sections") as info:
        load(path)
    assert str(path) in str(info.value)


def test_undecodable_file_is_a_scenario_error(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"# caf\xe9 (latin-1)\n" + CASE_TEXT.encode("utf-8"))
    with pytest.raises(ScenarioError) as info:
        load(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: cannot read the file: ") and "utf-8" in msg, msg


def test_nonexistent_path(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as info:
        load(missing)
    msg = str(info.value)
    assert msg.startswith(f"{missing}: no such scenario file"), msg
    assert "case_study, centroid_goal" in msg


def test_unknown_name_lists_the_shipped_scenarios():
    with pytest.raises(ScenarioError) as info:
        load("case_studdy")
    msg = str(info.value)
    assert msg.startswith("case_studdy: no such scenario file, and not a shipped scenario")
    for name in shipped():
        assert name in msg


def test_a_directory_is_not_a_scenario(tmp_path):
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load(tmp_path)


def test_empty_file_needs_a_name(tmp_path):
    assert_rejected(write(tmp_path, "", "empty.toml"), "scenario.name", "is required")


def test_no_agents(tmp_path):
    path = write(tmp_path, '[scenario]\nname = "x"\n[graph]\nedges = []\n', "noagents.toml")
    assert_rejected(path, "agents", "at least one [[agents]] entry is required")


def test_minimal_file_takes_the_documented_defaults(tmp_path):
    text = ('[scenario]\nname = "mini"\n[graph]\nedges = [[1, 2]]\n'
            '[[agents]]\nid = 1\ninitial = [0.0, 0.0]\nformula = "true"\n'
            '[[agents]]\nid = 2\ninitial = [1.0, 1.0]\nformula = "F[0,3) x <= 5"\n')
    s = load(write(tmp_path, text, "mini.toml"))
    assert (s.steps, s.seed, s.dim, s.bound) == (500, 0, 2, 100.0)
    assert s.horizon == 3  # 0 = the longest formula's
    assert (s.mechanism, s.noise, s.gossip, s.cost, s.others) == ("classic", "seeded", "optimal", "quadratic", "cooperative")
    assert s.lipschitz == (1.0, 1.0) and s.cost_grid == 33 and s.r_min == 0.1 and s.gamma_min == 0.9
    assert all(a.epsilon == 1.0 and a.delta == 0.1 and a.u_max == 1.0 for a in s.agents)
    assert s.system_text == "true"


def test_both_errors_are_reported_once_each(tmp_path):
    # two bad values: the error names both, once each, one line each, and nothing is returned
    text = mutate(CASE_TEXT, ("steps = 500 ", "steps = 0 "), ('gossip = "optimal"', 'gossip = "random"'))
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load(path)
    msg = str(info.value)
    assert msg.count(str(path)) == 2 and len(msg.splitlines()) == 2
    assert msg.count("run.steps") == 1 and msg.count("graph.gossip") == 1


# ----------------------------------------------------------------------------------------------
# swarm


@pytest.mark.parametrize("graph", ["ring", "grid"])
@pytest.mark.parametrize("n", [4, 9, 16])
def test_swarm_validates(n, graph):
    s = swarm(n, graph)
    assert s.n == n and s.name == f"swarm-{graph}-{n}"
    side = int(math.isqrt(n))
    assert len(s.edges) == (n if graph == "ring" else 2 * side * (side - 1))
    for a in s.agents:
        assert len(a.initial) == s.dim
        assert max(abs(x) for x in a.initial) <= s.bound
        assert s.neighbours(a.id)
    assert s.horizon <= s.steps
    # a generated scenario round-trips like a file
    assert from_mapping(s.resolved(), s.source).resolved() == s.resolved()


@pytest.mark.parametrize("n", [2, 3, 5, 8, 10, 15])
def test_swarm_grid_needs_a_square(n):
    with pytest.raises(ValueError, match=f"square number of agents, got {n}"):
        swarm(n, "grid")


def test_swarm_rejects_bad_arguments():
    with pytest.raises(ValueError, match="n must be >= 2"):
        swarm(1)
    with pytest.raises(ValueError, match="graph must be one of 'ring', 'grid'"):
        swarm(4, "star")
    with pytest.raises(ScenarioError, match=r"run\.steps: the run \(5 steps\) is shorter than the horizon"):
        swarm(4, steps=5)


def test_swarm_run_parameters():
    s = swarm(4, steps=80, seed=3)
    assert (s.steps, s.seed) == (80, 3)
    assert swarm(2).edges == ((1, 2),)
