"""Load a ``benchmarks/<name>.py`` script as a module for the benchmark tests (benchmarks/ is not a package).

Imported by the tests of this folder as ``bench_modules`` (pytest puts ``benchmarks/tests/`` on ``sys.path``: the folder
is no package, so its modules cannot clash with ``tests.*``).
"""

from __future__ import annotations

import importlib.util
import os
import sys

BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
REPO = os.path.dirname(BENCH)


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as module ``bench_<name>``; benchmarks/ goes on sys.path for its own imports."""
    if BENCH not in sys.path:
        sys.path.insert(0, BENCH)
    spec = importlib.util.spec_from_file_location(f"bench_{name}", os.path.join(BENCH, f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
