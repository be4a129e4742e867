"""The package's layers import only downward (DESIGN.md, "Package layout"): :data:`LAYER_ORDER` ranks every
unit of satp and every import of every file (lazy ones inside functions included) must go to a lower rank."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[2] / "satp"


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m.startswith("satp.")}


def test_every_layer_exists():
    assert all((PKG / u / "__init__.py").exists() or (PKG / f"{u}.py").exists() for u in RANK)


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


#: The layers bottom to top (DESIGN.md, "Package layout"): a unit of satp (a sub-package or a module at the
#: package root) imports, at the top of a file or lazily inside a function, only units of a lower rank. Units
#: of one rank are siblings and import neither each other.
LAYER_ORDER: tuple[tuple[str, ...], ...] = (
    ("faults",),  # fault points for the kill tests: no satp import at all
    ("console", "io", "device", "parallel"),  # cross-cutting utilities (io's commits have fault points)
    ("locks", "contracts"),
    ("commit",),  # one journal for every multi-file commit (uses locks, faults, io)
    ("data", "models"),
    ("engine",),
    ("stages",),
    ("eval",),
    ("query",),
    ("report", "online"),
    ("pipeline",),
    ("cli",),
    ("__main__",),
)
#: Modules a lower layer may import although they live in a higher one: pure functions with no satp import
#: (test_pure_modules_import_nothing_of_satp keeps them so). satp.stages scores its baselines with them.
PURE = ("satp.eval.metrics", "satp.eval.uncertainty")
RANK = {u: r for r, units in enumerate(LAYER_ORDER) for u in units}


def _unit(path: Path) -> str:
    rel = path.relative_to(PKG)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _upward(path: Path) -> list[str]:
    """The satp modules ``path`` imports (lazily too) that are not of a lower layer than its own."""
    me = _unit(path)
    bad = []
    for m in sorted(_imports(path)):
        u = m.split(".")[1]
        if u == me or not ((PKG / u).is_dir() or (PKG / f"{u}.py").is_file()):
            continue  # the unit itself, or a name imported from satp/__init__ ("from satp import console" is a unit)
        if RANK[u] >= RANK[me] and not any(m == p or m.startswith(p + ".") for p in PURE):
            bad.append(m)
    return bad


def test_layer_order_names_every_unit_of_the_package():
    units = {p.name for p in PKG.iterdir() if (p / "__init__.py").exists()}
    units |= {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    assert units == set(RANK), f"not in LAYER_ORDER: {sorted(units - set(RANK))}; gone: {sorted(set(RANK) - units)}"


@pytest.mark.parametrize("path", sorted(p for p in PKG.rglob("*.py") if p.parent != PKG or p.stem != "__init__"),
                         ids=lambda p: str(p.relative_to(PKG)))
def test_every_import_goes_down_the_layer_order(path):
    """Lazy imports inside functions count: a function-level ``from satp.data... import`` in a lower layer is
    the same upward dependency as one at the top of the file, only hidden."""
    bad = _upward(path)
    assert not bad, f"{path.relative_to(PKG.parent)} ({_unit(path)}, rank {RANK[_unit(path)]}) imports upward: {bad}"


def test_upward_finds_a_lazy_upward_import(tmp_path, monkeypatch):
    fake = PKG / "locks.py"
    src = "def f():\n    from satp.data.ingest.stage import recover\n    return recover\n"
    monkeypatch.setattr(Path, "read_text", lambda self, *a, **k: src if self == fake else _read(self, *a, **k))
    assert _upward(fake) == ["satp.data.ingest.stage", "satp.data.ingest.stage.recover"]


_read = Path.read_text


@pytest.mark.parametrize("module", PURE)
def test_pure_modules_import_nothing_of_satp(module):
    path = PKG.parent / (module.replace(".", "/") + ".py")
    assert not _imports(path), f"{module} is imported from below its layer, so it must import nothing of satp"


@pytest.mark.parametrize("name", ROOT_UTILITIES)
def test_root_utilities_import_no_layer(name):
    """satp/locks.py (and io, console) sit below every layer: none imports satp.data, satp.pipeline, ..."""
    bad = sorted(m for m in _imports(PKG / name) if (PKG / m.split(".")[1]).is_dir())
    assert not bad, f"satp/{name} imports {bad}"
