"""benchmarks/unseen.py: the quick mode end to end (collect + train through the CLI, tiny settings) and the
error a failed collect / train subprocess gives (names the env and the command, non-zero exit)."""

from __future__ import annotations

import json
import os
import shutil

import pytest

from bench_modules import load_benchmark as _load

unseen = _load("unseen")

RUN_FIELDS = (
    "env", "seed", "status", "final_mean_return", "final_std_return", "best_eval_return", "best_eval_step",
    "dataset_episode_return_mean", "behavior_eval_return", "random_return", "ratio", "verdict", "eval_history", "command",
)


def test_default_envs_are_unseen():
    for env_id in unseen.DEFAULT_ENVS:
        assert unseen.packaged_yaml(env_id) is None, env_id
        assert not os.path.exists(os.path.join(unseen.SHARED_DATASETS, f"{unseen.env_key(env_id)}-medium.hdf5")), env_id


def test_verdict():
    assert unseen.verdict(-100.0, -1000.0, -200.0) == ("learns", pytest.approx(900 / 800))
    v, ratio = unseen.verdict(-500.0, -1000.0, -200.0)
    assert v == "below behavior" and ratio == pytest.approx(500 / 800)
    assert unseen.verdict(float("nan"), 0.0, 1.0)[0] == "n/a"


def test_quick_mode(tmp_path, capsys):
    rc = unseen.main(["--quick", "--out-dir", str(tmp_path)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    with open(tmp_path / "unseen_cli.json", encoding="utf-8") as f:
        report = json.load(f)
    for key in ("command", "git_commit", "git_dirty", "machine", "date_start", "date_end", "torch",
                "load_average_start", "load_average_end", "runs", "datasets", "summary"):
        assert key in report, key
    assert report["quick"] is True and len(report["load_average_start"]) == 3
    assert len(report["runs"]) == 1
    for run in report["runs"]:
        for key in RUN_FIELDS:
            assert key in run, key
        assert run["status"] == "ok" and run["env"] == "Pendulum-v1" and run["seed"] == 0
        assert run["verdict"] in ("learns", "below behavior")
        assert (run["verdict"] == "learns") == (run["final_mean_return"] >= run["dataset_episode_return_mean"])
        assert run["eval_history"] and run["eval_history"][-1]["step"] == 50
        assert "sb3_cbear train --algo cbear --env Pendulum-v1" in run["command"]
    ds = report["datasets"]["Pendulum-v1"]
    assert ds["collected"] is True and os.path.isfile(ds["file"])
    for key in ("dataset_episode_return_mean", "behavior_eval_return", "random_return", "expert_return"):
        assert key in ds["metadata"], key
    md = (tmp_path / "unseen_cli.md").read_text(encoding="utf-8")
    assert "Pendulum-v1" in md and "git commit" in md and "load average" in md


def test_failed_train_names_env_and_command(tmp_path, capsys):
    from sb3_cbear.assets import default_dataset_path

    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(default_dataset_path(), data / "nosuchenv-medium.hdf5")  # collect is skipped; train gets the bad id
    rc = unseen.main(["--quick", "--envs", "NoSuchEnv-v0", "--out-dir", str(tmp_path), "--data-dir", str(data)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "train (seed 0) failed for env NoSuchEnv-v0" in err
    assert "sb3_cbear train --algo cbear --env NoSuchEnv-v0" in err
    # The CLI's own one-line error, from the log: the copied file was recorded on Pendulum-v1, which the CLI checks
    # before it makes the env.
    assert "pass --allow-env-mismatch if you mean it" in err
    with open(tmp_path / "unseen_cli.json", encoding="utf-8") as f:
        report = json.load(f)
    assert [r["verdict"] for r in report["runs"]] == ["failed"]
    assert "NoSuchEnv-v0" in report["runs"][0]["error"]


def test_failed_collect_names_env_and_command(tmp_path, capsys):
    rc = unseen.main(["--quick", "--envs", "NoSuchEnv-v0", "--out-dir", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "collect failed for env NoSuchEnv-v0" in err and "sb3_cbear collect --env NoSuchEnv-v0" in err
    with open(tmp_path / "unseen_cli.json", encoding="utf-8") as f:
        report = json.load(f)
    assert report["runs"][0]["verdict"] == "failed" and report["summary"]["failed"] == 1
