"""benchmarks/action_rules.py: every rule on the same trained weights, the summary's paired differences."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from bench_modules import REPO, load_benchmark

rules = load_benchmark("action_rules")
ASSETS = os.path.join(REPO, "sb3_cbear", "assets")


def _row(seed, rule, score, dataset="pendulum"):
    return {"dataset": dataset, "algo": "bear", "seed": str(seed), "rule": rule, "normalized_score": str(score)}


def test_summary_pairs_each_rule_with_the_first_by_seed():
    rows = [_row(1, "mean", 80), _row(2, "mean", 60), _row(1, "argmax_q", 50), _row(2, "argmax_q", 40)]
    table = rules.summary(rows)
    lines = table.splitlines()
    assert "| pendulum | bear | mean | 2 | 70.0 ± 10.0 |  |" in lines
    # paired: (50 - 80, 40 - 60) = (-30, -20), mean -25; the bootstrap CI spans the two pairs
    assert "| pendulum | bear | argmax_q | 2 | 45.0 ± 5.0 | -25.0 [-30.0, -20.0] |" in lines


def test_calibrated_steps_are_returns_cells_and_a_missing_entry_is_named():
    steps, ms = rules.calibrated_steps({"ms_per_step": {"bear/pendulum": 193.75}}, "bear", "pendulum", 300.0)
    assert (steps, ms) == (1550, 193.75)  # returns.py's BEAR Pendulum cell at 300 s
    with pytest.raises(SystemExit, match="no entry 'bear/hopper'"):
        rules.calibrated_steps({"ms_per_step": {}}, "bear", "hopper", 300.0)


def test_quick_run_writes_every_rule_of_every_seed(tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_CBEAR_DATASETS", ASSETS)  # the embedded Pendulum dataset
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"ms_per_step": {"bear/pendulum": 100.0}}))
    assert rules.main(["--quick", "--out-dir", str(tmp_path), "--calibration", str(calibration)]) == 0
    rows = rules.common.read_csv(str(tmp_path / "action_rules.csv"))
    assert [(r["seed"], r["rule"]) for r in rows] == [("42", "mean"), ("42", "argmax_q"), ("123", "mean"),
                                                      ("123", "argmax_q")]
    assert all(r["steps"] == "20" and r["seeds_together"] == "42 123" and r["command"].startswith(
        "python -m benchmarks.action_rules --quick") for r in rows)
    assert all(np.isfinite(float(r["mean_return"])) for r in rows)
    md = (tmp_path / "action_rules.md").read_text()
    assert rules.summary(rows) in md


def test_a_rule_the_model_cannot_take_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("SB3_CBEAR_DATASETS", ASSETS)
    calibration = tmp_path / "calibration.json"
    calibration.write_text(json.dumps({"ms_per_step": {"bear/pendulum": 100.0}}))
    with pytest.raises(SystemExit, match="rule 'classifier' needs a classifier; bear has none"):
        rules.main(["--quick", "--out-dir", str(tmp_path), "--calibration", str(calibration), "--rules", "classifier"])


def test_evaluate_rules_is_repeatable_and_leaves_the_policy_s_rule(monkeypatch):
    """The same rule twice gives the same return (same weights, same episodes); the model keeps its own rule."""
    monkeypatch.setenv("SB3_CBEAR_DATASETS", ASSETS)
    model, data, env_id, _, _ = rules.build_model("bear", "pendulum", 0, "default", 10)
    model.learn(10)
    weights = [p.detach().clone() for p in model.policy.parameters()]
    out = rules.evaluate_rules(model, env_id, data, 0, ["argmax_q", "mean", "argmax_q", "mean"], episodes=1)
    assert [r["rule"] for r in out] == ["argmax_q", "mean", "argmax_q", "mean"]
    assert out[0]["mean_return"] == out[2]["mean_return"] and out[1]["mean_return"] == out[3]["mean_return"]
    assert model.policy.test_action == "argmax_q"  # BEAR's own, restored
    assert all(th_equal(a, b) for a, b in zip(weights, model.policy.parameters(), strict=True))


def th_equal(a, b):
    import torch as th

    return th.equal(a, b.detach())
