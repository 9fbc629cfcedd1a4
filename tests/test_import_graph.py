"""Issue 12: no import cycle in ``sb3_cbear``, imports inside functions included.

Every ``import`` / ``from ... import`` of every module is read with :mod:`ast` (``ast.walk`` reaches the ones inside
functions and methods), resolved to the package module it names, and the cycles of the graph are its strongly
connected components of more than one module. Not counted: imports under ``if TYPE_CHECKING:`` (never executed) and
the implicit import of a parent package (``import a.b.c`` runs ``a/__init__`` and ``a/b/__init__`` first, which is how
every package works, not a cycle between modules).

Cycles that existed before this test are listed in :data:`ALLOWED_CYCLES`; any other cycle fails, and so does a
listed cycle that changed or is gone (remove it from the list, so it cannot come back unnoticed).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# No cycle is allowed anywhere in sb3_cbear (the last one, offline_algorithm <-> serialization, went in issue 12).
ALLOWED_CYCLES: set[frozenset[str]] = set()


def _modules(root: Path, package: str) -> dict[str, tuple[Path, bool]]:
    """Dotted name → (file, is a package ``__init__``) for every module of ``package`` under ``root``."""
    found = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        found[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return found


def _type_checking_only(tree: ast.AST) -> set[int]:
    """Ids of the nodes inside ``if TYPE_CHECKING:`` blocks."""
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                skipped.update(id(sub) for stmt in node.body for sub in ast.walk(stmt))
    return skipped


def _imported(node: ast.Import | ast.ImportFrom, base: str, modules: dict) -> list[str]:
    """The dotted names an import statement reaches (``from pkg import sub`` reaches ``pkg.sub`` when it is a module)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if node.level:
        parent = base
        for _ in range(node.level - 1):
            parent = parent.rpartition(".")[0]
        source = parent + (f".{node.module}" if node.module else "")
    else:
        source = node.module or ""
    return [f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names]


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Module → the package modules it imports anywhere in its body (functions included), by dotted name."""
    modules = _modules(root, package)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, (path, is_package) in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        skipped = _type_checking_only(tree)
        base = name if is_package else name.rpartition(".")[0]
        for node in ast.walk(tree):
            if id(node) in skipped or not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for target in _imported(node, base, modules):
                while target and target not in modules:  # `import pkg.mod.attr`-like names: the module holding it
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> set[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: set[frozenset[str]] = set()
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.add(frozenset(component))
    return found


def _show(found: set[frozenset[str]]) -> str:
    return "; ".join(" <-> ".join(sorted(c)) for c in sorted(found, key=sorted)) or "none"


def test_no_import_cycle_but_the_listed_ones() -> None:
    found = cycles(import_graph(ROOT, "sb3_cbear"))
    new, gone = found - ALLOWED_CYCLES, ALLOWED_CYCLES - found
    assert not new, f"new import cycle(s) (imports inside functions count): {_show(new)}"
    assert not gone, f"listed cycle(s) changed or fixed, update ALLOWED_CYCLES: {_show(gone)}"


def test_data_layer_is_acyclic() -> None:
    graph = import_graph(ROOT, "sb3_cbear")
    assert {"sb3_cbear.data.dataset", "sb3_cbear.data.formats"} <= graph.keys()
    in_data = {c for c in cycles(graph) if any(m.startswith("sb3_cbear.data") for m in c)}
    assert not in_data, _show(in_data)
    # the order the package docstring states: formats never reaches back to dataset
    assert "sb3_cbear.data.dataset" not in graph["sb3_cbear.data.formats"]
    assert "sb3_cbear.data.formats" in graph["sb3_cbear.data.dataset"]


def test_scanner_counts_function_level_and_relative_imports(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text("from pkg.a import A\n")
    (package / "a.py").write_text("import pkg.b\n\nA = 1\n")
    (package / "b.py").write_text("def late():\n    from .a import A\n    return A\n")  # the cycle a -> b -> a
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.sub import d\n"
    )
    (package / "sub" / "d.py").write_text("from .. import sub\nfrom . import c\n")
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.b"] == {"pkg.a"} and graph["pkg.a"] == {"pkg.b"}
    assert graph["pkg.sub.c"] == set()  # TYPE_CHECKING only
    assert graph["pkg.sub.d"] == {"pkg.sub", "pkg.sub.c"}
    assert cycles(graph) == {frozenset({"pkg.a", "pkg.b"})}
