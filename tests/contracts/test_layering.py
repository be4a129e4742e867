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
