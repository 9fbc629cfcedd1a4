"""Issue 3 §6: memory does not grow over a long run (``benchmarks/long_run.py``).

The full run (50K CBEAR steps on ``../shared/datasets/halfcheetah-medium.hdf5``, about 25 min) is ``slow``::

    pytest -m slow tests/test_reliability_long_run.py
    # or directly, writing benchmarks/results/long_run.json:
    OMP_NUM_THREADS=1 python benchmarks/long_run.py

The default run only checks that the script works, on a tiny Pendulum dataset (default 256-wide networks).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch as th

from tests.algo_fixtures import pendulum_dataset
from tests.fuzz_helpers import ROOT

sys.path.insert(0, str(ROOT))
from benchmarks import long_run  # noqa: E402


def test_long_run_script_reports_rss(tmp_path: Path) -> None:
    previous = th.get_num_threads()
    pendulum_dataset().save(tmp_path / "tiny.hdf5")
    try:
        out = tmp_path / "long_run.json"
        status = long_run.main(["--steps", "40", "--sample-every", "20", "--dataset", str(tmp_path / "tiny.hdf5"),
                                "--out", str(out), "--max-growth", "1.0"])
        # The verdict itself can fail: no growth is allowed below -inf, so the same run must be reported as failed.
        strict = long_run.main(["--steps", "40", "--sample-every", "20", "--dataset", str(tmp_path / "tiny.hdf5"),
                                "--out", str(tmp_path / "strict.json"), "--max-growth=-inf"])
    finally:
        th.set_num_threads(previous)
    result = json.loads(out.read_text())
    assert strict == 1 and json.loads((tmp_path / "strict.json").read_text())["passed"] is False
    assert status == 0 and result["passed"]
    assert [s["step"] for s in result["samples"]] == [20, 40]
    assert all(s["rss_mb"] > 0 for s in result["samples"])
    for key in ("git_commit", "machine", "date", "command", "growth"):
        assert key in result


@pytest.mark.slow
@pytest.mark.skipif(not long_run.DEFAULT_DATASET.is_file(), reason="../shared/datasets/halfcheetah-medium.hdf5 missing")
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
