"""Issue 10, the command line: the error contract, env / dataset mismatches, reversed references, start-up time.

The contract (``sb3_cbear/cli/__init__.py``'s docstring): a user error is one line on stderr and exit code 2, checked
before any run folder is made; an unexpected exception is an internal error, exit code 1 with a one-line hint;
``--debug`` prints the full traceback of either.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sb3_cbear.cli.shared import normalized_or_none
from tests.cli_helpers import one_line, run_main

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COPY_ID = "PendulumCopy-v0"  # same spaces as Pendulum-v1 under another id: a mismatch the shapes cannot reveal




def _write_dataset(path, **metadata) -> str:
    from sb3_cbear.data import OfflineDataset
    from tests.data_fixtures import pendulum_arrays

    arrays = pendulum_arrays(n_episodes=3, steps=100)
    OfflineDataset.from_arrays(
        arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
        timeouts=arrays["timeouts"], next_observations=arrays["next_observations"],
        metadata=dict(env_id="Pendulum-v1", **metadata), source=str(path),
    ).save(str(path))
    return str(path)


@pytest.fixture
def pendulum_file(tmp_path) -> str:
    return _write_dataset(tmp_path / "pendulum.hdf5", random_return=-1200.0, expert_return=-150.0)


@pytest.fixture
def copy_env():
    import gymnasium as gym

    if COPY_ID not in gym.registry:
        gym.register(COPY_ID, entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv", max_episode_steps=200)
    return COPY_ID


TINY_TRAIN = ["--steps", "4", "--eval-freq", "0", "--eval-episodes", "1", "--no-progress-bar", "--verbose", "0"]


# ------------------------------------------------------------------------------ 1. --env vs the dataset's env_id
def test_env_mismatch_refused_unless_allowed(pendulum_file, copy_env, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "--env", copy_env, "--out", out, *TINY_TRAIN], capsys)
    assert code == 2
    line = one_line(err)
    for part in ("Pendulum-v1", copy_env, pendulum_file, "--allow-env-mismatch"):
        assert part in line, line
    assert not out.exists()  # refused before the run folder

    code, _, err = run_main(["train", "--dataset", pendulum_file, "--env", copy_env, "--out", out, "--allow-env-mismatch",
                          *TINY_TRAIN], capsys)
    assert code == 0, err
    assert "Pendulum-v1" in err and copy_env in err  # the user is still told, on stderr
    # the dataset's references belong to Pendulum-v1, not to the env the policy was evaluated on: no score
    assert json.loads((out / "results.json").read_text())["normalized_score"] is None

    model = str(out / "model.zip")
    code, _, err = run_main(["evaluate", model, "--env", copy_env, "--episodes", "1", "--dataset", pendulum_file], capsys)
    assert code == 2 and "--allow-env-mismatch" in one_line(err)
    code, out_text, err = run_main(["evaluate", model, "--env", copy_env, "--episodes", "1", "--dataset", pendulum_file,
                                 "--allow-env-mismatch"], capsys)
    assert code == 0, err
    assert "n/a" in out_text


# ------------------------------------------------------------------------ 2. expert reference below the random one
class _ZeroPolicy:
    def predict(self, obs, deterministic=False):
        return np.zeros(1, dtype=np.float32), None


def test_collect_withholds_reversed_references(tmp_path, monkeypatch, capsys):
    import sb3_cbear.collect as collect_module
    from sb3_cbear.data import load_dataset

    # a short SAC run whose best checkpoint (-1400) is still worse than random play (-1200); no SAC is trained here
    run = collect_module.BehaviorRun(model=_ZeroPolicy(), behavior_step=10, behavior_eval_return=-1500.0,
                                      expert_return=-1400.0, expert_step=20, checkpoints=[(10, -1500.0), (20, -1400.0)])
    monkeypatch.setattr(collect_module, "random_return", lambda *a, **k: -1200.0)
    monkeypatch.setattr(collect_module, "train_sac_behavior", lambda *a, **k: run)
    out = str(tmp_path / "reversed.hdf5")
    md = collect_module.collect("Pendulum-v1", policy="sac", steps=200, out=out, progress_bar=False, verbose=1)
    printed = capsys.readouterr().out
    assert "expert" in printed.lower() and "random" in printed.lower()  # the user is told at collection time

    ds = load_dataset(out)
    assert "expert_return" not in ds.metadata and "expert_return" not in md
    assert ds.reference_returns() is None  # nothing downstream can normalize with the reversed pair
    assert float(ds.metadata["withheld_expert_return"]) == -1400.0
    assert "normalized_behavior_return" not in ds.metadata

    code, text, _ = run_main(["info", out], capsys)
    assert code == 0
    assert "normalized score of the data" not in text
    assert "n/a" in text and "-1400" in text and "-1200" in text  # says why


def test_info_and_scores_ignore_reversed_references_of_an_existing_file(tmp_path, capsys):
    from sb3_cbear.data import load_dataset

    path = _write_dataset(tmp_path / "old.hdf5", random_return=-100.0, expert_return=-900.0)  # written before the fix
    code, text, _ = run_main(["info", path], capsys)
    assert code == 0
    assert "normalized score of the data" not in text  # the summary would print 204-style numbers here
    assert "n/a" in text and "-900" in text
    assert normalized_or_none(-500.0, load_dataset(path), "Pendulum-v1") is None


# ---------------------------------------------------------------------------------- 3. the error contract
@pytest.mark.parametrize("value", ["inf", "1e400", "nan", "-inf"])
def test_steps_not_a_finite_integer(value, capsys):
    code, _, err = run_main(["train", f"--steps={value}"], capsys)  # = so that argparse takes -inf as a value
    assert code == 2
    line = one_line(err)
    assert "--steps" in line and value in line


def test_seed_out_of_range(capsys):
    code, _, err = run_main(["train", "--seed", str(2**32)], capsys)
    assert code == 2 and "--seed" in one_line(err)


def test_threads_beyond_the_cores_refused(capsys):
    # torch.set_num_threads(100000) ends the process with SIGSEGV: no message, no exit code 2
    code, _, err = run_main(["train", "--threads", "100000"], capsys)
    assert code == 2 and "--threads" in one_line(err)


@pytest.mark.parametrize("command", ["train", "evaluate"])
def test_bad_device_refused_at_parse_time(command, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--out", out] if command == "train" else ["evaluate", tmp_path / "m.zip"]
    code, _, err = run_main([*args, "--device", "foo"], capsys)
    assert code == 2
    line = one_line(err)
    assert "--device" in line and "'foo'" in line and "cpu" in line
    assert not out.exists()


def test_cuda_device_without_cuda(pendulum_file, tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "--device", "cuda", "--out", out, *TINY_TRAIN], capsys)
    assert code == 2 and "--device" in one_line(err) and "CUDA" in err
    assert not out.exists()


@pytest.mark.parametrize(
    "yaml_text, named",
    [
        ("cbear:\n  batch_size: abc\n", ["batch_size", "'abc'", "integer"]),
        ("cbear:\n  batch_size: 0\n", ["batch_size", "0"]),
        ("cbear:\n  pairing: foo\n", ["pairing", "'foo'"]),
        ("cbear:\n  batch_sise: 256\n", ["batch_sise", "batch_size"]),  # unknown key, with the near miss
        ("cbear:\n  seed: 3\n", ["seed", "--seed"]),
    ],
)
def test_bad_hyperparameter_names_file_and_key_and_leaves_no_run_folder(yaml_text, named, pendulum_file, tmp_path,
                                                                         capsys):
    hp = tmp_path / "hp.yml"
    hp.write_text(yaml_text)
    out = tmp_path / "nested" / "run"
    code, _, err = run_main(["train", "--dataset", pendulum_file, "--hyperparams", hp, "--out", out, *TINY_TRAIN], capsys)
    assert code == 2
    line = one_line(err)
    for part in [str(hp), "cbear.", *named]:
        assert part in line, line
    assert not (tmp_path / "nested").exists()


def test_failed_setup_removes_the_folder_it_created(pendulum_file, tmp_path, monkeypatch, capsys):
    from stable_baselines3.common import logger

    def broken_configure(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "nested" / "run" / "progress.csv"))

    monkeypatch.setattr(logger, "configure", broken_configure)
    code, _, err = run_main(["train", "--dataset", pendulum_file, "--out", tmp_path / "nested" / "run", *TINY_TRAIN],
                         capsys)
    assert code == 2 and "Permission denied" in one_line(err)
    assert not (tmp_path / "nested").exists()
    # a folder that was already there is never removed
    (tmp_path / "mine").mkdir()
    code, _, _ = run_main(["train", "--dataset", pendulum_file, "--out", tmp_path / "mine", *TINY_TRAIN], capsys)
    assert code == 2 and (tmp_path / "mine").is_dir()


def test_internal_error_exit_1_with_hint_and_debug_traceback(pendulum_file, monkeypatch, capsys):
    from sb3_cbear.data import OfflineDataset

    def bug(self):
        raise KeyError("observation_dim")  # a bug in the package, not the user's fault

    monkeypatch.setattr(OfflineDataset, "summary", bug)
    code, _, err = run_main(["info", pendulum_file], capsys)
    assert code == 1
    line = one_line(err)
    assert "internal error" in line and "KeyError" in line and "--debug" in line
    code, _, err = run_main(["--debug", "info", pendulum_file], capsys)
    assert code == 1 and "Traceback" in err and "observation_dim" in err


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback_of_a_user_error(where, tmp_path, capsys):
    missing = str(tmp_path / "missing.hdf5")
    args = ["--debug", "info", missing] if where == "before" else ["info", missing, "--debug"]
    code, _, err = run_main(args, capsys)
    assert code == 2
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("sb3-cbear info: error:")


def test_collect_discrete_env_refused_before_training(tmp_path, monkeypatch, capsys):
    import sb3_cbear.collect as collect_module

    def must_not_train(*args, **kwargs):
        raise AssertionError("SAC training started on an env collect cannot record")

    monkeypatch.setattr(collect_module, "train_sac_behavior", must_not_train)
    code, _, err = run_main(["collect", "--env", "CartPole-v1", "--steps", "5", "--sac-steps", "10",
                          "--out", tmp_path / "c.hdf5", "--no-progress-bar"], capsys)
    assert code == 2
    line = one_line(err)
    assert "CartPole-v1" in line and "Box" in line


def test_collect_unwritable_output_refused_before_training(tmp_path, monkeypatch, capsys):
    import sb3_cbear.collect as collect_module

    monkeypatch.setattr(collect_module, "train_sac_behavior",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("trained before checking --out")))
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    out = blocker / "data.hdf5"
    code, _, err = run_main(["collect", "--steps", "5", "--sac-steps", "10", "--out", out, "--no-progress-bar"], capsys)
    assert code == 2
    assert str(out) in one_line(err)


@pytest.mark.parametrize("dataset_id", ["sb3cbear/taken-v0", "sb3cbear/bad id!"])
def test_collect_minari_id_checked_before_recording(dataset_id, tmp_path, monkeypatch, capsys):
    pytest.importorskip("minari")
    import sb3_cbear.collect as collect_module

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (tmp_path / "minari" / "sb3cbear" / "taken-v0").mkdir(parents=True)  # Minari never overwrites a dataset
    monkeypatch.setattr(collect_module, "record", lambda *a, **k: (_ for _ in ()).throw(AssertionError("recorded")))
    code, _, err = run_main(["collect", "--policy", "random", "--steps", "5", "--format", "minari", "--out", dataset_id,
                          "--no-progress-bar"], capsys)
    assert code == 2 and dataset_id in one_line(err)


def test_collect_bad_policy_zip_is_a_user_error(tmp_path, capsys):
    bad = tmp_path / "policy.zip"
    bad.write_bytes(b"PK not really a zip")
    code, _, err = run_main(["collect", "--policy", bad, "--steps", "5", "--out", tmp_path / "c.hdf5",
                          "--no-progress-bar"], capsys)
    assert code == 2 and str(bad) in one_line(err)


# --------------------------------------------------------------------------------------- 4. start-up time
HEAVY = ("torch", "stable_baselines3", "gymnasium")


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["train", "--help"], ["collect", "--help"],
                                  ["evaluate", "--help"], ["enjoy", "--help"], ["export", "--help"],
                                  ["info", "--help"]], ids=" ".join)
def test_help_and_version_import_no_torch(argv):
    code = (
        "import sys\n"
        "import sb3_cbear.cli as c\n"
        "try:\n"
        f"    c.main({argv!r})\n"
        "except SystemExit as e:\n"
        "    assert e.code == 0, e.code\n"
        f"loaded = [m for m in {HEAVY!r} if m in sys.modules]\n"
        "assert not loaded, loaded\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.strip()


def test_package_exports_are_lazy_but_complete():
    code = (
        "import sys\n"
        "import sb3_cbear\n"
        "assert 'torch' not in sys.modules\n"
        "assert set(sb3_cbear.__all__) <= set(dir(sb3_cbear))\n"
        "from sb3_cbear import CBEAR, evaluate_policy, OfflineDataset\n"
        "assert sb3_cbear.CBEAR is CBEAR and CBEAR.__name__ == 'CBEAR'\n"
        "assert all(getattr(sb3_cbear, name) is not None for name in sb3_cbear.__all__)\n"
        "try:\n"
        "    sb3_cbear.NoSuchThing\n"
        "except AttributeError as e:\n"
        "    assert 'NoSuchThing' in str(e)\n"
        "else:\n"
        "    raise SystemExit('no AttributeError')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]

