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
    assert len(blocks) == 3
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md (Use from Python)", "exec"), {})
    out = capsys.readouterr().out
    assert "post-processing" in out and "estimation error" in out
