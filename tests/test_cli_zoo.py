"""Issue 11, rl-zoo-level command line: ``-n`` / ``--n-timesteps``, ``-params key:value``, ``--tensorboard-log``,
misspelt options with a suggestion; numbered run folders, ``--save-freq`` checkpoints, Ctrl-C / SIGTERM saving the
model, the final evaluation logged with ``--eval-freq 0``."""

from __future__ import annotations

import json
import os

import pytest

from sb3_cbear import cli
from sb3_cbear.cli.models import saved_data
from sb3_cbear.cli.params import parse_params
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--eval-episodes", "1", "--no-progress-bar", "--verbose", "0", "--eval-freq", "0"]




@pytest.fixture(scope="module")
def pendulum_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("zoo") / "pendulum.hdf5")


SMALL = ["-params", "batch_size:16", "policy_kwargs:{net_arch: [16, 16], classifier_net_arch: [16, 16]}"]


# ------------------------------------------------------------------------------ 1. rl-zoo arguments
@pytest.mark.parametrize("flag", ["-n", "--n-timesteps", "--steps"])
def test_n_timesteps_aliases(flag):
    args = cli.build_parser().parse_args(["train", flag, "7"])
    assert args.steps == 7


def test_params_override_file_and_are_recorded(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, err = run_main(["train", "--dataset", pendulum_file, "-n", "3", "--out", out, *TINY, *SMALL,
                               "learning_rate:1e-3", "n_critics:3"], capsys)
    assert code == 0, err
    results = json.loads((out / "results.json").read_text())
    assert results["steps"] == 3
    hp = results["hyperparams"]
    assert hp["batch_size"] == 16 and hp["n_critics"] == 3
    assert hp["learning_rate"] == pytest.approx(1e-3) and isinstance(hp["learning_rate"], float)
    assert hp["policy_kwargs"]["net_arch"] == [16, 16]
    assert set(results["hyperparams_overrides"]) == {"batch_size", "policy_kwargs", "learning_rate", "n_critics"}
    from sb3_cbear import CBEAR

    model = CBEAR.load(str(out / "model.zip"))
    assert model.batch_size == 16 and model.policy.n_critics == 3


def test_parse_params_yaml_types():
    parsed = parse_params(["a:3", "b:true", "c:[1, 2]", "d:null", "e:1e-4", "f:hello", "g:{x: 1}", "h:-2.5"])
    assert parsed == {"a": 3, "b": True, "c": [1, 2], "d": None, "e": 1e-4, "f": "hello", "g": {"x": 1}, "h": -2.5}


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        (["batch_sise:16"], ["batch_sise", "did you mean batch_size?"]),
        (["seed:3"], ["seed", "--seed"]),
        (["batch_size"], ["key:value"]),
        (["x:[1,"], ["x", "YAML"]),
        (["batch_size:abc"], ["-params", "batch_size"]),
    ],
)
def test_bad_params_one_line_exit_2(params, expected, pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "2", "--out", out, *TINY, "-params", *params],
                         capsys)
    assert code == 2
    line = one_line(err)
    for part in expected:
        assert part in line, line
    assert not out.exists()


def test_misspelt_option_suggests_within_the_command(capsys):
    code, _, err = run_main(["train", "--n-timestep", "5"], capsys)
    assert code == 2
    line = one_line(err)
    assert line.startswith("sb3-cbear train: error:") and "did you mean --n-timesteps?" in line
    code, _, err = run_main(["evaluate", "model.zip", "--episode", "3"], capsys)
    assert code == 2 and "sb3-cbear evaluate: error:" in one_line(err) and "--episodes" in err


def test_tensorboard_log_folder(pendulum_file, tmp_path, capsys):
    out, tb = tmp_path / "run", tmp_path / "tb"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "3", "--out", out, *TINY, *SMALL,
                          "--tensorboard-log", tb], capsys)
    assert code == 0, err
    events = [f for f in os.listdir(tb / "run") if f.startswith("events.out.tfevents")]
    assert events, os.listdir(tb)
    assert not [f for f in os.listdir(out) if f.startswith("events.out")]
    from sb3_cbear import CBEAR

    assert CBEAR.load(str(out / "model.zip")).tensorboard_log == str(tb)


# ------------------------------------------------------------------------------ 2. run management
def test_existing_run_folder_is_numbered_not_overwritten(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    base = ["train", "--dataset", pendulum_file, "-n", "2", "--out", out, *TINY, *SMALL]
    assert run_main(base, capsys)[0] == 0
    first = (out / "results.json").read_text()
    for n in (1, 2):
        code, stdout, err = run_main(base, capsys)
        assert code == 0, err
        assert f"this run goes to {out}_{n}" in stdout
        assert (tmp_path / f"run_{n}" / "model.zip").is_file()
    assert (out / "results.json").read_text() == first  # the first run was left alone
    # a folder without a run's outputs (empty, or a launcher's log: benchmarks/unseen.py writes train.log first)
    # is used as it is
    for name, files in (("empty", ()), ("launched", ("train.log",))):
        folder = tmp_path / name
        folder.mkdir()
        for f in files:
            (folder / f).write_text("log\n")
        assert run_main(["train", "--dataset", pendulum_file, "-n", "2", "--out", folder, *TINY, *SMALL], capsys)[0] == 0
        assert (folder / "model.zip").is_file() and not (tmp_path / f"{name}_1").exists()
    # --overwrite: the earlier run's files are replaced
    code, stdout, _ = run_main(base + ["--overwrite"], capsys)
    assert code == 0 and "this run goes to" not in stdout
    assert (out / "results.json").read_text() != first and not (tmp_path / "run_3").exists()


def test_save_freq_checkpoints(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "6", "--save-freq", "2", "--out", out, *TINY,
                          *SMALL], capsys)
    assert code == 0, err
    names = sorted(f for f in os.listdir(out) if f.startswith("checkpoint_"))
    assert names == ["checkpoint_2.zip", "checkpoint_4.zip", "checkpoint_6.zip"]
    from sb3_cbear import CBEAR

    assert CBEAR.load(str(out / "checkpoint_4.zip")).num_timesteps == 4


def test_eval_freq_0_logs_the_final_evaluation(pendulum_file, tmp_path, capsys):
    import pandas as pd

    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "3", "--out", out, *TINY, *SMALL], capsys)
    assert code == 0, err
    df = pd.read_csv(out / "progress.csv")
    assert "eval/mean_reward" in df.columns, df.columns
    row = df.dropna(subset=["eval/mean_reward"]).iloc[-1]
    assert row["time/gradient_steps"] == 3
    results = json.loads((out / "results.json").read_text())
    assert row["eval/mean_reward"] == pytest.approx(results["final_mean_return"])
    assert results["interrupted"] is False and results["steps_done"] == 3


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_interrupt_saves_model_and_results(signame, pendulum_file, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1",
               PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "sb3_cbear", "train", "--dataset", pendulum_file, "-n", "1000000", "--out", str(out),
           *TINY, *SMALL]
    # A shell starts background jobs (`.ci/run &`, nohup) with SIGINT ignored, children inherit that, and Python then
    # never turns SIGINT into KeyboardInterrupt: give the child the default disposition, as a terminal's Ctrl-C has.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 120
        line = ""
        while time.time() < deadline and proc.poll() is None:
            line = proc.stdout.readline()
            if line.startswith("Training"):
                break
        assert line.startswith("Training"), line
        time.sleep(3.0)  # into the gradient steps (1 s was not enough beside two benchmark cells on 2 cores)
        proc.send_signal(getattr(signal, signame))
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr and "interrupted" in stderr
    results = json.loads((out / "results.json").read_text())
    assert results["interrupted"] is True and 0 < results["steps_done"] < 1_000_000
    from sb3_cbear import CBEAR

    model = CBEAR.load(str(out / "model.zip"))
    assert model.num_timesteps == results["steps_done"]


# ------------------------------------------------------------------------------ 3. a zip alone: evaluate, -i
def _train(pendulum_file, out, capsys, *extra) -> None:
    code, _, err = run_main(["train", "--dataset", pendulum_file, "-n", "6", "--out", out, *TINY, *SMALL, *extra],
                            capsys)
    assert code == 0, err


def test_zip_records_env_and_dataset(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    _train(pendulum_file, out, capsys, "--save-freq", "3")
    for name in ("model.zip", "checkpoint_3.zip"):
        data = saved_data(str(out / name))
        assert data["train_env_id"] == "Pendulum-v1"
        assert data["train_dataset"] == os.path.abspath(pendulum_file)
    from sb3_cbear import CBEAR

    model = CBEAR.load(str(out / "model.zip"))  # the loader's allow-list takes them
    assert model.train_env_id == "Pendulum-v1" and model.train_dataset == os.path.abspath(pendulum_file)


def _edited_zip(src, dst, **changes) -> str:
    import zipfile

    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            content = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                for key, value in changes.items():
                    if value is None:
                        data.pop(key, None)
                    else:
                        data[key] = value
                content = json.dumps(data).encode()
            zout.writestr(item, content)
    return str(dst)


def test_recorded_attributes_of_the_wrong_type_are_refused(pendulum_file, tmp_path, capsys):
    from sb3_cbear import CBEAR
    from sb3_cbear.common.serialization import CorruptModelFileError

    out = tmp_path / "run"
    _train(pendulum_file, out, capsys)
    for key in ("train_env_id", "train_dataset"):
        bad = _edited_zip(out / "model.zip", tmp_path / f"bad-{key}.zip", **{key: ["not", "a", "string"]})
        with pytest.raises(CorruptModelFileError, match=key):
            CBEAR.load(bad)


def test_evaluate_a_lonely_zip_needs_no_env(pendulum_file, tmp_path, capsys):
    out = tmp_path / "run"
    _train(pendulum_file, out, capsys)
    lonely = tmp_path / "elsewhere"
    lonely.mkdir()
    os.replace(out / "model.zip", lonely / "model.zip")  # no results.json next to it
    code, stdout, err = run_main(["evaluate", lonely / "model.zip", "--episodes", "1"], capsys)
    assert code == 0, err
    assert "Pendulum-v1" in stdout
    # a zip that records no env, without results.json: one line asking for --env
    bare = _edited_zip(lonely / "model.zip", lonely / "bare.zip", train_env_id=None)
    code, _, err = run_main(["evaluate", bare, "--episodes", "1"], capsys)
    assert code == 2 and "--env" in one_line(err)


def test_train_i_continues_from_the_zip(pendulum_file, tmp_path, capsys):
    import torch

    from sb3_cbear import CBEAR

    first, second = tmp_path / "first", tmp_path / "second"
    _train(pendulum_file, first, capsys)
    saved = CBEAR.load(str(first / "model.zip"))
    # no --algo, --env, --dataset: the zip's; -params changes a hyperparameter of the saved model
    code, stdout, err = run_main(["train", "-i", first / "model.zip", "-n", "4", "--out", second, *TINY,
                                  "-params", "learning_rate:1e-3"], capsys)
    assert code == 0, err
    assert "Continuing" in stdout and "from gradient step 6" in stdout
    results = json.loads((second / "results.json").read_text())
    assert results["steps"] == 4 and results["steps_done"] == 10
    assert results["dataset"] == os.path.abspath(pendulum_file) and results["env"] == "Pendulum-v1"
    assert results["trained_agent"] == str(first / "model.zip")
    model = CBEAR.load(str(second / "model.zip"))
    assert model.num_timesteps == 10 and model.learning_rate == pytest.approx(1e-3)
    assert model.batch_size == 16  # the saved model's hyperparameters, not the packaged file's 256
    before, after = saved.policy.actor.state_dict(), model.policy.actor.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it trained on


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--algo", "bear"], ["a cbear model cannot be continued as --algo bear"]),
        (["--hyperparams", "x.yml"], ["-params", "not --hyperparams"]),
        (["-params", "n_critics:5"], ["-params: key n_critics"]),
        (["--optimize"], ["-i is not used with --optimize"]),
    ],
)
def test_train_i_errors(extra, expected, pendulum_file, tmp_path, capsys):
    first = tmp_path / "first"
    _train(pendulum_file, first, capsys)
    code, _, err = run_main(["train", "-i", first / "model.zip", "-n", "2", "--out", tmp_path / "second", *TINY,
                             *extra], capsys)
    assert code == 2, err
    line = one_line(err)
    for part in expected:
        assert part in line, line
    assert not (tmp_path / "second").exists()


def test_train_i_without_a_recorded_dataset(pendulum_file, tmp_path, capsys):
    first = tmp_path / "first"
    _train(pendulum_file, first, capsys)
    bare = _edited_zip(first / "model.zip", tmp_path / "bare.zip", train_dataset=None)
    code, _, err = run_main(["train", "-i", bare, "-n", "2", "--out", tmp_path / "a", *TINY], capsys)
    assert code == 2 and "records no dataset" in one_line(err) and "--dataset" in err
    code, _, err = run_main(["train", "-i", bare, "-n", "2", "--out", tmp_path / "b", "--dataset", pendulum_file, *TINY],
                            capsys)
    assert code == 0, err
