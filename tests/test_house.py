"""The shape of the code itself, as a maintainer relies on it: no import cycles, no module past 600 lines, no
kernel that makes the first run compile more than it needs."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"hilctl": REPO / "hilctl", "hilctl_drivers": REPO / "drivers"}  # import name → folder


def _modules() -> dict[str, Path]:
    return {".".join((package, *p.relative_to(root).with_suffix("").parts)).removesuffix(".__init__"): p
            for package, root in PACKAGES.items() for p in root.rglob("*.py")}


def _runtime_nodes(tree: ast.AST):
    """Every node but those under `if TYPE_CHECKING:` (annotations only: never imported when running)."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            yield from (n for child in node.orelse for n in [child, *_runtime_nodes(child)])
            continue
        yield node
        yield from _runtime_nodes(node)


def import_graph() -> dict[str, set[str]]:
    """Module → the project's modules it imports, at the top or inside a function alike: `import a.b` and
    `from a.b import c` are edges to a.b, or to a.b.c where c is a module. (A package's __init__ that
    imports its own modules is no cycle: Python runs it first, and its modules find it in sys.modules.)"""
    modules = _modules()
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in _runtime_nodes(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: level 1 is this module's package, 2 its parent, …
                    parts = package.split(".")
                    base = ".".join([*parts[: len(parts) - node.level + 1], *([base] if base else [])])
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            edges[name] |= {t for t in targets if t in modules and t != name}
    return edges


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The graph's strongly connected groups of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while (w := stack.pop()) != v:
                group.append(w)
            if group:
                found.append(sorted([v, *group]))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_a_cycle_through_a_lazy_import_and_ignores_type_checking(tmp_path, monkeypatch):
    root = tmp_path / "pkg"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "a.py").write_text("from pkg import b\n")
    (root / "b.py").write_text("def f():\n    from pkg.c import g\n")
    (root / "c.py").write_text("import pkg.a\n")
    (root / "d.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import e\n")
    (root / "e.py").write_text("from . import d\n")
    monkeypatch.setitem(globals(), "PACKAGES", {"pkg": root})
    assert cycles(import_graph()) == [["pkg.a", "pkg.b", "pkg.c"]]


def test_no_import_cycle_lazy_imports_included():
    """hilctl and its drivers: every import, those inside functions too, as an edge. No group of modules
    imports itself round."""
    edges = import_graph()
    assert len(edges) > 60
    assert cycles(edges) == []


@pytest.mark.parametrize("path", sorted(p.relative_to(REPO).as_posix() for root in PACKAGES.values()
                                        for p in root.rglob("*.py")))
def test_no_module_is_over_600_lines(path):
    assert len((REPO / path).read_text().splitlines()) <= 600


def _slice_assignments(path: Path) -> list[str]:
    """`a[i:j] = b` or `a[i:j] += b` (b not a constant: it may be an array) inside a compiled kernel (a
    function decorated `@kernel` or `@jit.kernel`)."""
    found = []
    for fn in ast.walk(ast.parse(path.read_text())):
        if not (isinstance(fn, ast.FunctionDef) and any(
                isinstance(d, ast.Name) and d.id == "kernel" or isinstance(d, ast.Attribute) and d.attr == "kernel"
                for d in fn.decorator_list)):
            continue
        for node in ast.walk(fn):
            if isinstance(node, (ast.Assign, ast.AugAssign)) and not isinstance(node.value, ast.Constant):
                written = node.targets if isinstance(node, ast.Assign) else [node.target]
                targets = [t for target in written
                           for t in (target.elts if isinstance(target, ast.Tuple) else [target])]
                if any(isinstance(t, ast.Subscript) and any(isinstance(s, ast.Slice) for s in ast.walk(t.slice))
                       for t in targets):
                    found.append(f"{path.relative_to(REPO)}:{node.lineno} in {fn.name}")
    return found


def test_no_kernel_assigns_an_array_to_a_slice():
    """Numba compiles, with each slice assignment from an array, the formatting of its shape-mismatch
    error: ≈ 4 s of a first run's compilation once, for a copy a loop does as fast."""
    found = [where for path in _modules().values() for where in _slice_assignments(path)]
    assert found == []
