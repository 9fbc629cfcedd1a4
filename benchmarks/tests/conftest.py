"""The tests of the benchmark scripts (``benchmarks/*.py``, ``benchmarks/peers/``), kept apart from the library's suite
in ``tests/`` (issue 7: that suite imports nothing from ``benchmarks/``; ``tests/test_no_benchmark_imports.py``).

Every test collected from this folder is marked ``benchmarks``. The folder is in pytest.ini's ``testpaths``, so the
default run and CI run these tests too; ``python -m pytest tests`` (or ``-m "not slow and not benchmarks"``) runs the
library's suite alone.

The folder is no package: pytest puts it on ``sys.path``, and its tests import their helper as ``bench_modules``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import mark_slow, single_thread  # noqa: F401  (single_thread: the one-thread autouse fixture)

HERE = Path(__file__).resolve().parent

# Benchmark tests kept out of the default run, each with what covers it there (see tests/conftest.py's SLOW).
SLOW: dict[str, str] = {}


@pytest.hookimpl(tryfirst=True)  # before pytest's own hook deselects by -m
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    ours = [item for item in items if HERE in item.path.parents]
    for item in ours:
        item.add_marker(pytest.mark.benchmarks)
    mark_slow(config, ours, SLOW)
