"""benchmarks/weights_at.py: one BEAR run per commit from a git snapshot, its weight digest and every rule's return."""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import pytest

from bench_modules import REPO, load_benchmark

weights_at = load_benchmark("weights_at")
ASSETS = os.path.join(REPO, "sb3_cbear", "assets")


@pytest.mark.skipif(shutil.which("git") is None or not os.path.isdir(os.path.join(weights_at.common.REPO_ROOT, ".git")),
                    reason="needs this checkout's git history")
def test_two_runs_of_one_commit_train_the_same_weights(tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_CBEAR_DATASETS", ASSETS)  # the embedded Pendulum dataset
    out = tmp_path / "w.json"
    assert weights_at.main(["--commits", "HEAD", "HEAD", "--steps", "10", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    first, second = result["runs"]
    assert result["same_weights"] is True and first["sha256"] == second["sha256"] and first["steps"] == 10
    assert first["sb3_cbear"].startswith(tempfile.gettempdir())  # the snapshot's package, not a checkout's
    assert first["default_rule"] == "argmax_q" and set(first["returns"]) == {"default", "mean", "argmax_q"}
    assert first["returns"]["default"] == first["returns"]["argmax_q"] == second["returns"]["argmax_q"]
    assert result["command"].startswith("python -m benchmarks.weights_at --commits HEAD HEAD")
