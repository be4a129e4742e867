"""The package's layers import only downward (DESIGN.md, "Package layout")."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "satp"

#: layer -> satp packages it must never import (lazily inside a function included)
FORBIDDEN = {
    "contracts": ("data", "models", "engine", "stages", "eval", "pipeline", "report", "cli", "online"),
    "data": ("models", "engine", "stages", "eval", "pipeline", "report", "cli", "online"),
    "models": ("data", "engine", "stages", "eval", "pipeline", "report", "cli", "online"),
    "engine": ("stages", "eval", "pipeline", "report", "cli", "online"),
    "stages": ("pipeline", "report", "cli", "online"),
    "eval": ("pipeline", "report", "cli", "online"),
    "report": ("pipeline", "cli", "online"),
}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("satp.")}


def _layer_files():
    for layer in FORBIDDEN:
        for p in sorted((PKG / layer).rglob("*.py")):
            yield layer, p


@pytest.mark.parametrize("layer,path", list(_layer_files()), ids=lambda v: str(v.relative_to(PKG)) if isinstance(v, Path) else v)
def test_layer_imports_only_downward(layer, path):
    bad = sorted(m for m in _imports(path) if m.split(".")[1] in FORBIDDEN[layer])
    assert not bad, f"{path.relative_to(PKG.parent)} ({layer}) imports {bad}"


def test_every_layer_exists():
    assert all((PKG / layer / "__init__.py").exists() for layer in FORBIDDEN)


def _module_of(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _local_imports(path: Path, package: str, known: set[str]) -> set[str]:
    """The modules of ``known`` (inside ``package``) that ``path`` imports, at the top or lazily."""
    out = set()
    for m in _imports(path):
        while m and m not in known:
            m = m.rpartition(".")[0]
        if m and m.startswith(package + ".") and m != _module_of(path):
            out.add(m)
    return out


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (module -> modules it imports), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (found := visit(n)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_cycle_finder_finds_a_lazy_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_pipeline_modules_import_each_other_without_a_cycle():
    """config <- stages <- status <- runner: each concept has one owner, so no module of satp/pipeline
    imports one that imports it back (a lazy import inside a function counts: it hides the circle)."""
    files = sorted((PKG / "pipeline").glob("*.py"))
    known = {_module_of(p) for p in files}
    graph = {_module_of(p): _local_imports(p, "satp.pipeline", known) for p in files}
    assert _cycle(graph) is None, f"import cycle in satp/pipeline: {' -> '.join(_cycle(graph))}"


#: modules at the package root that every layer may use: they import no satp subpackage (lazily included)
ROOT_UTILITIES = ("locks.py", "io.py", "console.py")


@pytest.mark.parametrize("name", ROOT_UTILITIES)
def test_root_utilities_import_no_layer(name):
    """satp/locks.py (and io, console) sit below every layer: none imports satp.data, satp.pipeline, ..."""
    bad = sorted(m for m in _imports(PKG / name) if (PKG / m.split(".")[1]).is_dir())
    assert not bad, f"satp/{name} imports {bad}"
