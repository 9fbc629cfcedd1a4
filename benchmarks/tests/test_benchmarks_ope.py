"""benchmarks/ope.py: the quick mode end to end (a tiny pool of policies, every estimator) and the ranking
statistics (Spearman's ρ with diverged estimates ranked last, top-1 regret)."""

from __future__ import annotations

import json
import math

import pytest

from bench_modules import load_benchmark as _load

ope_benchmark = _load("ope")


def test_spearman_ranks_a_diverged_estimate_last():
    returns = [1.0, 2.0, 3.0]
    assert ope_benchmark.spearman([10.0, 20.0, 30.0], returns) == pytest.approx(1.0)
    # the NaN (a diverged FQE) is ranked below every finite score: here, where the worst policy is
    assert ope_benchmark.spearman([float("nan"), 20.0, 30.0], returns) == pytest.approx(1.0)
    assert ope_benchmark.spearman([10.0, float("nan"), 30.0], returns) == pytest.approx(0.5)
    assert math.isnan(ope_benchmark.spearman([1.0, 1.0, 1.0], returns))


def test_top1_regret():
    returns = [-100.0, -50.0, -10.0]
    assert ope_benchmark.top1_regret([0.0, 1.0, 2.0], returns) == 0.0
    assert ope_benchmark.top1_regret([0.0, 3.0, 2.0], returns) == pytest.approx(40.0)
    assert ope_benchmark.top1_regret([0.0, 3.0, float("nan")], returns) == pytest.approx(40.0)
    assert math.isnan(ope_benchmark.top1_regret([float("nan")] * 3, returns))


def test_quick_mode(tmp_path, capsys):
    assert ope_benchmark.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "ope.json").read_text(encoding="utf-8"))
    for key in ("command", "git_commit", "git_dirty", "machine", "date_start", "date_end", "torch",
                "load_average_start", "load_average_end", "quick", "settings", "results"):
        assert key in report, key
    assert report["quick"] is True
    (result,) = report["results"]
    assert result["dataset"] == "pendulum" and len(result["policies"]) == 3
    for policy in result["policies"]:
        assert set(policy["estimates"]) == set(ope_benchmark.ESTIMATORS)
        assert all(seconds >= 0.0 for seconds in policy["cpu_seconds"].values())
    for name in ope_benchmark.ESTIMATORS:
        row = result["summary"][name]
        assert {"spearman", "top1_regret", "top1_regret_normalized", "cpu_seconds_per_policy", "diverged"} <= set(row)
    markdown = (tmp_path / "ope.md").read_text(encoding="utf-8")
    assert "Quick mode" in markdown and "| pendulum | 3 | fqe |" in markdown
