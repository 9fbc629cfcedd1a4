"""Issue 12: no import cycle in ``sb3_cbear``, imports inside functions included.

Every ``import`` / ``from ... import`` of every module is read with :mod:`ast` (``ast.walk`` reaches the ones inside
functions and methods), resolved to the package module it names, and the cycles of the graph are its strongly
connected components of more than one module. Imports made by name count too: ``importlib.import_module("pkg.mod")``
with a literal name, and, in a module with a PEP 562 ``__getattr__`` (the package root's lazy exports), every string
constant that names a package module, since that ``__getattr__`` imports the modules its table names. Not counted:
imports under ``if TYPE_CHECKING:`` (never executed) and the implicit import of a parent package (``import a.b.c`` runs
``a/__init__`` and ``a/b/__init__`` first, which is how every package works, not a cycle between modules).

The layers point one way (:data:`FORBIDDEN`): the data layer imports nothing of the algorithms' shared base
(``common/``), of the command line or of an algorithm, and ``common/`` imports no algorithm and not the package root
(whose lazy exports reach every algorithm), function-level imports included.

Cycles that existed before this test are listed in :data:`ALLOWED_CYCLES`; any other cycle fails, and so does a
listed cycle that changed or is gone (remove it from the list, so it cannot come back unnoticed).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# No cycle is allowed anywhere in sb3_cbear (the last one, offline_algorithm <-> serialization, went in issue 12).
ALLOWED_CYCLES: set[frozenset[str]] = set()

PACKAGE_ROOT = "sb3_cbear"
ALGORITHM_PACKAGES = ("sb3_cbear.cbear", "sb3_cbear.bear", "sb3_cbear.hybrid")

#: layer -> the packages none of its modules may import (each with everything under it). The package root itself is
#: forbidden to every layer listed: its lazy exports import every algorithm.
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "sb3_cbear.data": ("sb3_cbear.common", "sb3_cbear.cli", *ALGORITHM_PACKAGES),
    "sb3_cbear.common": ("sb3_cbear.cli", *ALGORITHM_PACKAGES),
}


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


def _imported_by_name(tree: ast.Module, skipped: set[int], modules: dict) -> list[str]:
    """The package modules a module imports from a string: ``importlib.import_module("pkg.mod")``'s literal argument,
    and, when the module defines a PEP 562 ``__getattr__``, every string constant naming a package module (the lazy
    export table that ``__getattr__`` imports from)."""
    lazy = any(isinstance(stmt, ast.FunctionDef) and stmt.name == "__getattr__" for stmt in tree.body)
    found = []
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if lazy and isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in modules:
            found.append(node.value)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            called = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
            if called == "import_module" and node.args[0].value in modules:
                found.append(node.args[0].value)
    return found


def import_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Module → the package modules it imports anywhere in its body (functions included), by dotted name."""
    modules = _modules(root, package)
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, (path, is_package) in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        skipped = _type_checking_only(tree)
        base = name if is_package else name.rpartition(".")[0]
        graph[name].update(target for target in _imported_by_name(tree, skipped, modules) if target != name)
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


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def layer_violations(graph: dict[str, set[str]], rules: dict[str, tuple[str, ...]], root: str) -> list[str]:
    """``"importer -> imported"`` for every import that breaks ``rules`` (or reaches the package ``root``), sorted."""
    broken = []
    for layer, forbidden in rules.items():
        for importer in sorted(m for m in graph if _within(m, layer)):
            for imported in sorted(graph[importer]):
                if imported == root or any(_within(imported, package) for package in forbidden):
                    broken.append(f"{importer} -> {imported}")
    return sorted(broken)


def test_layers_point_one_way() -> None:
    graph = import_graph(ROOT, PACKAGE_ROOT)
    # the root's lazy exports are seen as imports, so that importing the root counts as reaching every algorithm
    assert set(ALGORITHM_PACKAGES) <= graph[PACKAGE_ROOT], graph[PACKAGE_ROOT]
    for layer in FORBIDDEN:
        assert any(_within(m, layer) for m in graph), f"no module under {layer}: the rule would hold vacuously"
    broken = layer_violations(graph, FORBIDDEN, PACKAGE_ROOT)
    assert not broken, "imports against the layers (function-level imports count): " + "; ".join(broken)


def test_layer_rules_catch_root_algorithm_and_function_level_imports(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    for sub in ("data", "common", "algo"):
        (package / sub).mkdir(parents=True)
        (package / sub / "__init__.py").write_text("")
    (package / "__init__.py").write_text(
        "import importlib\n_EXPORTS = {'Algo': 'pkg.algo'}\n\n"
        "def __getattr__(name):\n    return getattr(importlib.import_module(_EXPORTS[name]), name)\n")
    (package / "data" / "table.py").write_text("def late():\n    from pkg.common import base\n")
    (package / "common" / "base.py").write_text("def late():\n    import pkg\n")
    (package / "common" / "named.py").write_text("import importlib\nimportlib.import_module('pkg.algo')\n")
    (package / "common" / "fine.py").write_text("from pkg.data import table\n")
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg"] == {"pkg.algo"}  # the lazy export table counts as an import
    rules = {"pkg.data": ("pkg.common", "pkg.algo"), "pkg.common": ("pkg.algo",)}
    assert layer_violations(graph, rules, "pkg") == [
        "pkg.common.base -> pkg", "pkg.common.named -> pkg.algo", "pkg.data.table -> pkg.common.base"]
    assert cycles(graph) == set()  # (base -> pkg -> algo is no circle: algo imports nothing back)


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
