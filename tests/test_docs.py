"""The pure core documents itself: every module, public class and public function of
``dpmtl_core`` has a docstring, and every public function is fully type-hinted (the style the
project follows, after python-control)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

CORE = sorted((Path(__file__).resolve().parent.parent / "dpmtl_core").glob("*.py"))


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
