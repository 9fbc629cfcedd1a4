"""Import a benchmark script for the benchmark tests: ``benchmarks/<name>.py`` as the module ``benchmarks.<name>``.

benchmarks/ is a namespace package (no ``__init__.py``) whose scripts import each other relatively and run as
``python -m benchmarks.<name>`` from the repository root; the tests import them the same way (the root is on
``sys.path`` under pytest's rootdir ``tests`` package).
"""

from __future__ import annotations

import importlib
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks")


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` (``"peers/protocol"``: ``benchmarks/peers/protocol.py``) as ``benchmarks.<name>``."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    return importlib.import_module("benchmarks." + name.replace("/", "."))
