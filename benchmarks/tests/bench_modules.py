"""Import a benchmark script for the benchmark tests: ``benchmarks/<name>.py`` as the module ``benchmarks.<name>``.

benchmarks/ is a namespace package (no ``__init__.py``) whose scripts import each other relatively and run as
``python -m benchmarks.<name>`` from the repository root; the tests import them the same way. Imported by the tests
of this folder as ``bench_modules`` (pytest puts ``benchmarks/tests/`` on ``sys.path``: the folder is no package, so
its modules cannot clash with ``tests.*``).
"""

from __future__ import annotations

import importlib
import os
import sys

BENCH = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
REPO = ROOT = os.path.dirname(BENCH)


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` (``"peers/protocol"``: ``benchmarks/peers/protocol.py``) as ``benchmarks.<name>``."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    return importlib.import_module("benchmarks." + name.replace("/", "."))
