"""Issue 3 §6: memory does not grow over a long run (``benchmarks/long_run.py``).

The full run (50K CBEAR steps on ``../shared/datasets/halfcheetah-medium.hdf5``, about 25 min) is ``slow``::

    pytest -m slow benchmarks/tests/test_reliability_long_run.py
    # or directly, writing benchmarks/results/long_run.json:
    OMP_NUM_THREADS=1 python benchmarks/long_run.py

The default run checks the script on a tiny Pendulum dataset (default 256-wide networks), at its own 5% threshold:
a run without a leak passes, and the same run with a leak injected into every gradient step fails.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th

from tests.algo_fixtures import pendulum_dataset
from tests.fuzz_helpers import ROOT

sys.path.insert(0, str(ROOT))
from benchmarks import long_run  # noqa: E402


def _run(tmp_path: Path, name: str) -> tuple[int, dict]:
    """``long_run.main`` for 40 steps sampled every 20, on the tiny dataset, at the script's own ``--max-growth``."""
    previous = th.get_num_threads()
    data = tmp_path / "tiny.hdf5"
    if not data.exists():
        pendulum_dataset().save(data)
    out = tmp_path / f"{name}.json"
    try:
        status = long_run.main(["--steps", "40", "--sample-every", "20", "--dataset", str(data), "--out", str(out)])
    finally:
        th.set_num_threads(previous)
    return status, json.loads(out.read_text())


def test_long_run_script_reports_rss(tmp_path: Path) -> None:
    status, result = _run(tmp_path, "long_run")
    # The default threshold (5%) holds on a run without a leak: 20 steps after the first sample barely move RSS.
    assert "<= 5%" in result["claim"]
    assert status == 0 and result["passed"], (result["growth"], result["samples"])
    assert [s["step"] for s in result["samples"]] == [20, 40]
    first, last = (s["rss_mb"] for s in result["samples"])
    assert result["rss_mb_reference"] == first and result["growth"] == pytest.approx((last - first) / first)
    assert all(s["rss_mb"] > 0 for s in result["samples"])
    for key in ("git_commit", "machine", "date", "command", "growth"):
        assert key in result


def test_long_run_script_fails_on_a_leak(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A leak of 1% of the process's memory per gradient step: 20% between the two samples, far over the 5% allowed."""
    from sb3_cbear import CBEAR

    leak_bytes = long_run.rss_bytes() // 100
    kept: list[np.ndarray] = []
    train = CBEAR.train

    def leaky_train(self, *args, **kwargs):
        kept.append(np.ones(leak_bytes // 8))  # written, so resident
        return train(self, *args, **kwargs)

    monkeypatch.setattr(CBEAR, "train", leaky_train)
    status, result = _run(tmp_path, "leak")
    leaked_mb = 20 * leak_bytes / 2**20  # the steps 21..40
    assert status == 1 and result["passed"] is False
    assert result["growth"] > 0.05
    # At least half the leak shows in the peak: the test runs in a pytest-xdist worker that holds other tests' memory,
    # some of which the allocator may hand back while the leak grows (at 0.9 it failed once in a full parallel run).
    assert result["rss_mb_peak_after_reference"] - result["rss_mb_reference"] >= 0.5 * leaked_mb, result["samples"]


@pytest.mark.slow
@pytest.mark.skipif(long_run.default_dataset() is None, reason="../shared/datasets/halfcheetah-medium.hdf5 missing")
def test_long_run_memory_flat(tmp_path: Path) -> None:
    out = tmp_path / "long_run.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "long_run.py"), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
        timeout=3 * 3600,
    )
    result = json.loads(out.read_text())
    assert proc.returncode == 0 and result["passed"], (result["growth"], result["samples"])
    assert result["steps"] == 50_000 and len(result["samples"]) == 10
