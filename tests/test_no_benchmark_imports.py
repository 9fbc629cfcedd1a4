"""Issue 7: the library's test suite (``tests/``) imports nothing from ``benchmarks/``.

The benchmark scripts' own tests live in ``benchmarks/tests/`` (marker ``benchmarks``, still in the default run and in
CI). Here every ``tests/*.py`` is read with :mod:`ast` and may not

- import ``benchmarks`` or a benchmark script by its bare name (``import returns_launch`` once ``benchmarks/`` is on
  ``sys.path``, ``from peers.make_venv import ...``), nor the helper that loads them (``bench_modules``);
- name ``benchmarks`` as a path component in a string (``REPO / "benchmarks" / "x.py"``, ``"benchmarks/x.py"``): how
  a module is loaded from there (``spec_from_file_location``, ``sys.path.insert``) or a script of it is run.

Docstrings and comments may mention ``benchmarks/`` (prose, not a load); this file, which names what it looks for, is
not read.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

TESTS = Path(__file__).resolve().parent
BENCHMARKS = TESTS.parent / "benchmarks"


def _benchmark_module_names() -> set[str]:
    """``benchmarks`` and the top-level names its scripts and folders import as once it is on ``sys.path``."""
    names = {"benchmarks", "bench_modules"}
    for path in BENCHMARKS.iterdir():
        if path.suffix == ".py" or (path.is_dir() and any(path.glob("*.py"))):
            names.add(path.stem)
    return names - {"tests"}  # benchmarks/tests/ is not a module the library's tests could import by that name


def _docstrings(tree: ast.AST) -> set[int]:
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                found.add(id(first.value))
    return found


def uses_of_benchmarks(path: Path, modules: set[str]) -> list[str]:
    """``line: what`` for each import of a benchmark module and each string naming a ``benchmarks`` path component."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    docstrings = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            imported = [node.module or ""] if node.level == 0 else []
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if "benchmarks" in re.split(r"[\\/]", node.value):
                found.append((node.lineno, f"{node.lineno}: path {node.value!r}"))
            continue
        else:
            continue
        for name in imported:
            parts = name.split(".")
            if parts[0] in modules or "bench_modules" in parts:
                found.append((node.lineno, f"{node.lineno}: import {name}"))
    return [what for _, what in sorted(found)]


def test_the_checker_finds_each_kind_of_use(tmp_path: Path) -> None:
    sample = tmp_path / "sample.py"
    sample.write_text(
        '"""Docstring naming benchmarks/speed.py: prose."""\n'
        "import benchmarks.long_run\n"
        "from benchmarks import long_run\n"
        "import returns_launch\n"
        "from peers.make_venv import is_ready\n"
        "from tests.bench_modules import load_benchmark\n"
        'BENCH = ROOT / "benchmarks"\n'
        'SCRIPT = "benchmarks/readme_tables.py"\n'
        "# a comment naming benchmarks/unseen.py\n"
        'MESSAGE = "run python benchmarks/peers/make_venv.py first"\n'
        "from sb3_cbear.common import utils\n",
        encoding="utf-8",
    )
    got = [line.split(":")[0] for line in uses_of_benchmarks(sample, {"benchmarks", "returns_launch", "peers"})]
    assert got == ["2", "3", "4", "5", "6", "7", "8"], uses_of_benchmarks(sample, {"benchmarks"})


def test_tests_import_nothing_from_benchmarks() -> None:
    modules = _benchmark_module_names()
    assert {"returns", "common", "peers", "long_run"} <= modules  # the check knows the scripts it looks for
    offenders = {
        str(path.relative_to(TESTS.parent)): uses
        for path in sorted(TESTS.glob("*.py"))
        if path != Path(__file__).resolve() and (uses := uses_of_benchmarks(path, modules))
    }
    assert not offenders, f"tests/ must not load benchmarks/ (put such tests in benchmarks/tests/): {offenders}"
