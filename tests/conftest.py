"""Fixtures every test module gets (issue 12: one definition instead of a copy per file), and the test-run set-up.

The default run is parallel (pytest.ini: ``-n 2``, pytest-xdist, one process per core of the 2-core CI machine), so

- every process computes on one thread: ``OMP_NUM_THREADS=1`` is set here, before torch is imported, for the xdist
  workers and the subprocesses tests start (the CLI, the examples), unless the caller set it; the autouse
  :func:`single_thread` sets torch's intra-op threads to 1 in each test module as well;
- tests write under ``tmp_path`` (one folder per worker and test), never to a fixed path.

``SLOW`` lists the tests moved out of the default run for its time (issue 8), each with what covers its behaviour in
the default run; the tests that are slow by design carry ``@pytest.mark.slow`` in their file. Run them all with
``python -m pytest -m slow``.
"""

from __future__ import annotations

import os
import signal
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before torch is imported: the workers and the subprocesses inherit it

# Ctrl-C as a terminal delivers it, whatever started the run: a shell starts a background job (`cmd &`) with SIGINT
# ignored, every process it execs inherits that, and the package rightly leaves an ignored SIGINT ignored, so the
# tests of Ctrl-C (in-process and in the commands they start) would test nothing there. Python's own handler here;
# the commands the tests exec then start with the default disposition.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

import pytest  # noqa: E402
import torch as th  # noqa: E402

#: node id (a whole test, or one parametrization) -> what covers it in the default run
SLOW: dict[str, str] = {
    # 8.7 s (a training subprocess interrupted after 3 s)
    "tests/test_cli_zoo.py::test_interrupt_saves_model_and_results[SIGINT]":
        "[SIGTERM]: the same save-and-exit-130 path (the CLI's SIGTERM handler raises KeyboardInterrupt, as Ctrl-C does)",
    # test_learn_200_steps: every combo keeps its no-env run; the env run (the env is never stepped) is kept for one
    # combo per algorithm (CBEAR-policy, BEAR-gaussian, HybridBEAR-policy-gaussian)
    "tests/test_run.py::test_learn_200_steps[CBEAR-neighbor-env]": "[CBEAR-neighbor-no-env] and [CBEAR-policy-env]",
    "tests/test_run.py::test_learn_200_steps[BEAR-laplacian-env]": "[BEAR-laplacian-no-env] and [BEAR-gaussian-env]",
    "tests/test_run.py::test_learn_200_steps[HybridBEAR-neighbor-laplacian-env]":
        "[HybridBEAR-neighbor-laplacian-no-env] and [HybridBEAR-policy-gaussian-env]",
    "tests/test_run.py::test_learn_200_steps[HybridBEAR-neighbor-gaussian-env]":
        "[HybridBEAR-neighbor-gaussian-no-env] and [HybridBEAR-policy-gaussian-env]",
    "tests/test_run.py::test_learn_200_steps[HybridBEAR-policy-laplacian-env]":
        "[HybridBEAR-policy-laplacian-no-env] and [HybridBEAR-policy-gaussian-env]",
}


def mark_slow(config: pytest.Config, items: list[pytest.Item], registry: dict[str, str]) -> None:
    """Mark ``slow`` each item a ``registry`` key names (a node id, or a test's id without its parameters).

    A key that names nothing in a file that was collected whole (the test was renamed or removed) is reported as a
    warning, so that the list cannot silently fall out of date."""
    explicit = any("::" in arg for arg in config.args)
    files = {item.nodeid.split("::")[0] for item in items}
    for key, covered_by in registry.items():
        matched = [item for item in items if item.nodeid == key or item.nodeid.startswith(key + "[")]
        for item in matched:
            item.add_marker(pytest.mark.slow(reason=f"covered in the default run by {covered_by}"))
        if not matched and not explicit and key.split("::")[0] in files:
            warnings.warn(pytest.PytestConfigWarning(f"SLOW names {key}, which was not collected: update the list"),
                          stacklevel=1)


@pytest.hookimpl(tryfirst=True)  # before pytest's own hook deselects by -m
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    mark_slow(config, items, SLOW)


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """Tiny nets on shared cores: one intra-op thread is faster and keeps runs bit-reproducible."""
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)
