"""The arrows of the layout point one way: entry point -> runtime (``agents``) -> core
(``dpmtl_core``), and the bench (``benchmarks``) -> runtime and core. Imports are read from the
source with ``ast`` (nothing is imported), lazy imports inside functions included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.core

ROOT = Path(__file__).resolve().parent.parent
#: package -> the top-level packages of this project it must never import.
FORBIDDEN = {"dpmtl_core": {"agents", "benchmarks"}, "agents": {"benchmarks"}}
PROJECT = {"dpmtl_core", "agents", "benchmarks"}


def _imports(path: Path) -> set[str]:
    """The top-level names of the absolute imports in ``path`` (relative ones stay in the package)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _sources(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_imports_nothing_above_it(package):
    wrong = {str(p.relative_to(ROOT)): sorted(_imports(p) & FORBIDDEN[package]) for p in _sources(package)}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_bench_uses_the_runtime_and_the_core():
    used = set().union(*(_imports(p) for p in _sources("benchmarks"))) & PROJECT
    assert used == PROJECT  # the check above would be empty if the bench had moved


def test_the_entry_point_is_a_few_lines_over_the_launcher():
    path = ROOT / "launch.py"
    assert len(path.read_text(encoding="utf-8").splitlines()) <= 10
    assert _imports(path) & PROJECT == {"agents"}


def test_no_module_edits_sys_path():
    def edits(path: Path) -> bool:
        return any(isinstance(n, ast.Attribute) and n.attr == "path" and isinstance(n.value, ast.Name)
                   and n.value.id == "sys" for n in ast.walk(ast.parse(path.read_text(encoding="utf-8"))))

    paths = [ROOT / "launch.py", *_sources("agents"), *_sources("dpmtl_core"), *_sources("benchmarks")]
    assert [str(p.relative_to(ROOT)) for p in paths if edits(p)] == []
