"""The pure core documents itself: every module, public class and public function of
``dpmtl_core`` has a docstring, and every public function is fully type-hinted (the style the
project follows, after python-control); and the README's Python examples run."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parent.parent
CORE = sorted((ROOT / "dpmtl_core").glob("*.py"))


def _public(tree: ast.Module):
    return [n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef)) and not n.name.startswith("_")]


@pytest.mark.parametrize("path", CORE, ids=lambda p: p.name)
def test_core_module_is_documented_and_typed(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    missing = [] if ast.get_docstring(tree) else ["module docstring"]
    for node in _public(tree):
        if not ast.get_docstring(node):
            missing.append(f"{node.name}: docstring")
        if isinstance(node, ast.FunctionDef):
            a = node.args
            missing += [f"{node.name}({x.arg}): type hint" for x in a.posonlyargs + a.args + a.kwonlyargs
                        if x.annotation is None]
            if node.returns is None:
                missing.append(f"{node.name}: return type")
    assert missing == [], f"{path.name}: {missing}"


def test_the_check_sees_every_core_module():
    names = {p.stem for p in CORE}
    assert {"controller", "encoding", "mtl", "scenario", "estimation", "gossip", "privacy"} <= names


def _python_blocks(section: str) -> list[str]:
    """The ```python blocks of the README section headed ``## <section>``."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index(f"\n## {section}\n")
    end = text.find("\n## ", start + 1)
    body = text[start:end if end > 0 else None]
    return re.findall(r"```python\n(.*?)```", body, flags=re.S)


@pytest.mark.core
def test_the_readmes_python_examples_run_as_written(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks("Use from Python")
    assert len(blocks) == 4
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md (Use from Python)", "exec"), {})
    out = capsys.readouterr().out
    assert "post-processing" in out and "estimation error" in out and "case_study-" in out   # agents.run's run_dir


# ------------------------------------------------------------------ the README against the code

def _section(title: str) -> str:
    """The README's section headed ``## <title>``, up to the next ``## `` heading."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def _cells(row: str) -> list[str]:
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", row.strip())[1:-1]]


def _readme_keys() -> dict[str, str]:
    """dotted key -> its default cell, from the README's table of scenario keys (``[[agents]]``
    keys as ``agents.KEY``, the ``[regions]`` rows as ``regions``)."""
    lines = _section("Scenario files").splitlines()
    start = lines.index("| section | key | default | meaning |")
    out: dict[str, str] = {}
    section = None
    for row in lines[start + 2:]:
        if not row.startswith("|"):
            break
        sec, key, default, _ = _cells(row)
        section = sec.strip("`[]") if sec else section
        if section == "regions":
            out.setdefault("regions", default)
            continue
        names = [k for k in re.findall(r"`([^`]+)`", key) if re.fullmatch(r"[a-z_0-9]+", k)]
        if not names:
            assert key.startswith("any key of"), row  # the only row that names no key
            continue
        values = [v.strip() for v in default.split(",")] if len(names) > 1 and "," in default else [default] * len(names)
        for name, value in zip(names, values, strict=True):
            out[f"{section}.{name}"] = value
    return out


def _declared_keys() -> dict[str, object]:
    """dotted key -> its declared default (``_key(...)`` metadata of Scenario and AgentSpec)."""
    from dataclasses import fields

    from dpmtl_core import scenario as S

    out = {}
    for cls in (S.Scenario, S.AgentSpec):
        for f in fields(cls):
            path = f.metadata.get("path")
            if path is None or path == "agents":          # [[agents]]: its keys are AgentSpec's
                continue
            out[path if "." in path or cls is S.Scenario else f"agents.{path}"] = f.metadata["default"]
    return out


def _readme_value(cell: str, declared: set[str]):
    """A default cell as a value: ``required``, ``none`` (empty), a key it falls back to, or TOML."""
    import tomllib

    from dpmtl_core import scenario as S

    text = cell.strip("`")
    if cell == "required":
        return S._REQUIRED
    if cell == "none":
        return "empty"
    if text in declared:
        return ("falls back to", text)
    return tomllib.loads(f"v = {text}")["v"]


def test_the_readme_lists_every_scenario_key_with_its_default():
    from dpmtl_core import scenario as S

    readme, declared = _readme_keys(), _declared_keys()
    assert sorted(set(declared) - set(readme)) == [], "declared, but not in the README's table"
    assert sorted(set(readme) - set(declared)) == [], "in the README's table, but not declared"
    wrong = {}
    for key, cell in readme.items():
        want, default = _readme_value(cell, set(declared)), declared[key]
        if want is S._REQUIRED:
            ok = default is S._REQUIRED
        elif want == "empty":
            ok = default is not S._REQUIRED and len(default) == 0
        elif isinstance(want, tuple):
            ok = default is None  # None: the key the README names is used
        else:
            got = S._listed(default)
            ok = got == want and isinstance(got, bool) == isinstance(want, bool)
        if not ok:
            wrong[key] = (cell, default)
    assert wrong == {}


def _parser_of(main, argv: list[str]):
    """The ``argparse`` parser that ``main(argv)`` builds, caught at its ``parse_args`` (nothing runs)."""
    import argparse

    class Caught(Exception):
        pass

    def caught(self, *args, **kwargs):
        raise Caught(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(argparse.ArgumentParser, "parse_args", caught)
        try:
            main(argv)
        except Caught as e:
            return e.args[0]
    raise AssertionError(f"{main.__module__}.{main.__name__}({argv}) built no parser")


def _parsers() -> dict[str, object]:
    """README command -> its parser, as the entry points build them."""
    from agents import __main__ as agent_cli
    from agents import launcher
    from benchmarks import bench

    out = {"python launch.py": _parser_of(launcher.main, []),
           "python launch.py bench": _parser_of(bench.main, []),  # launch.py bench runs this in a new process
           "python -m agents": _parser_of(agent_cli.main, [])}
    for sub in ("report", "audit", "sweep", "export"):
        out[f"python launch.py {sub}"] = _parser_of(launcher.main, [sub])
    out["python launch.py new swarm"] = _parser_of(launcher.main, ["new", "swarm"])
    return out


def _readme_usage() -> dict[str, str]:
    """README command -> its usage text (continuation lines included), from the text blocks of
    "The command line"."""
    out: dict[str, str] = {}
    for block in re.findall(r"```text\n(.*?)```", _section("The command line"), flags=re.S):
        current = None
        for line in block.splitlines():
            m = re.match(r"(python launch\.py|python -m agents)( (?:report|bench|audit|sweep|export|new swarm)\b)?(.*)", line)
            if m:
                current = m[1] + (m[2] or "")
                out[current] = out.get(current, "") + " " + m[3]
            elif current is not None and line.startswith(" "):
                out[current] += " " + line
            else:
                current = None
    return out


def test_the_readmes_usage_shows_every_flag_of_every_parser_and_no_other():
    usage, parsers = _readme_usage(), _parsers()
    assert sorted(usage) == sorted(parsers)
    for command, p in parsers.items():
        flags = {s for a in p._actions for s in a.option_strings if s.startswith("--")} - {"--help"}
        shown = set(re.findall(r"--[a-z][a-z0-9-]*", usage[command]))
        assert sorted(flags - shown) == [], f"{command}: flags missing from the README's usage"
        assert sorted(shown - flags) == [], f"{command}: the README shows flags the parser does not have"
        for a in p._actions:
            if a.choices is None or not a.option_strings:
                continue
            m = re.search(rf"{a.option_strings[-1]}[ =]([\w-]+(?:\|[\w-]+)+)", usage[command])
            if m:
                assert m[1].split("|") == list(a.choices), (command, a.option_strings[-1])


def test_the_readme_states_the_declared_time_outs_and_lease():
    from agents.agent import DEFAULT_BARRIER_TIMEOUT_S
    from agents.zenoh_io import DEFAULT_LEASE_MS

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lease_s = f"{DEFAULT_LEASE_MS / 1000:g} s"
    assert f"`--barrier-timeout` (default {DEFAULT_BARRIER_TIMEOUT_S:g} s)" in text
    assert f"within {DEFAULT_BARRIER_TIMEOUT_S:g} s of each other" in text
    assert f"`--lease-ms` (default {DEFAULT_LEASE_MS})" in text
    assert f"(the lease is {lease_s})" in text and f"the Zenoh lease instead: {lease_s}" in text
    # every "... lease is N s" the README states is the declared lease
    assert set(re.findall(r"lease is (\d+(?:\.\d+)?) s", text)) == {f"{DEFAULT_LEASE_MS / 1000:g}"}
