"""The command line's second hardening pass: what was accepted silently, what was checked too late, and what gave an
internal error although the user made the mistake. Each case is a one-line error with exit code 2 (before any run or
study folder is made), or works as documented:

- ``evaluate`` / ``enjoy`` compare ``--env`` with the env the model was trained on (``--allow-env-mismatch``);
- ``train -i MODEL --seed S`` restarts the model's random stream from S (without ``--seed`` the saved one goes on) and
  records the seed it ran with;
- ``device: cuda`` in a hyperparameter file or ``-params`` is refused as ``--device cuda`` is;
- a worker joining an Optuna study with other ``-params``, ``--eval-episodes`` or data is refused;
- ``train -i MODEL -params ...`` refuses what the constructor refuses, and a setting the model's parts do not read.
"""

from __future__ import annotations

import json
import shutil

import pytest

from sb3_cbear import cli
from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

COPY_ID = "PendulumCopy-v0"  # the spaces of Pendulum-v1 under another id: a mismatch the shapes cannot reveal
SMALL = ["-params", "batch_size:16", "policy_kwargs:{net_arch: [16], classifier_net_arch: [16]}"]
TINY = ["-n", "4", "--eval-freq", "0", "--eval-episodes", "1", "--no-progress-bar", "--verbose", "0"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory) -> str:
    return write_tiny_pendulum(tmp_path_factory.mktemp("data") / "pendulum.hdf5")


def _train(args: list) -> None:
    """``sb3-cbear train ...`` for a fixture (no capsys there); exit code 0 asserted."""
    code = cli.main([str(a) for a in ["train", *args]])
    assert code == 0


@pytest.fixture(scope="module")
def model_file(data_file, tmp_path_factory) -> str:
    """A tiny CBEAR model trained with --seed 3 on Pendulum-v1."""
    out = tmp_path_factory.mktemp("model") / "run"
    _train(["--dataset", data_file, "--out", out, "--seed", "3", *TINY, *SMALL])
    return str(out / "model.zip")


@pytest.fixture(scope="module")
def td3_model_file(data_file, tmp_path_factory) -> str:
    """A tiny CBEAR model on the "td3" backbone, which reads no entropy_weight."""
    out = tmp_path_factory.mktemp("td3") / "run"
    _train(["--dataset", data_file, "--out", out, *TINY, *SMALL, "backbone:td3"])
    return str(out / "model.zip")


@pytest.fixture
def copy_env():
    import gymnasium as gym

    if COPY_ID not in gym.registry:
        gym.register(COPY_ID, entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv", max_episode_steps=200)
    return COPY_ID


# ------------------------------------------------------------------------- --env vs the env the model was trained on
@pytest.mark.parametrize("command", [["evaluate", "--episodes", "1"], ["enjoy", "-n", "1"]])
def test_another_env_than_the_models_is_refused_unless_allowed(command, model_file, copy_env, capsys):
    name, *options = command
    code, _, err = run_main([name, model_file, "--env", copy_env, *options], capsys)
    assert code == 2, err
    line = one_line(err)
    for part in (copy_env, "Pendulum-v1", model_file, "--allow-env-mismatch"):
        assert part in line, line

    code, _, err = run_main([name, model_file, "--env", copy_env, *options, "--allow-env-mismatch"], capsys)
    assert code == 0, err
    assert "warning" in err and copy_env in err and "Pendulum-v1" in err  # still told, on stderr

    code, _, err = run_main([name, model_file, "--env", "Pendulum-v1", *options], capsys)  # the model's own env
    assert code == 0, err
    assert "warning" not in err


def test_enjoy_refused_for_another_env_makes_no_video_folder(model_file, copy_env, tmp_path, capsys):
    videos = tmp_path / "videos"
    code, _, err = run_main(["enjoy", model_file, "--env", copy_env, "-n", "1", "--record-video", videos], capsys)
    assert code == 2 and "--allow-env-mismatch" in one_line(err)
    assert not videos.exists()


def test_model_with_results_json_only_is_compared_too(model_file, copy_env, tmp_path, capsys):
    """A model whose zip records no env (saved before it did) is compared with results.json next to it."""
    from sb3_cbear import CBEAR

    old = tmp_path / "old"
    old.mkdir()
    model = CBEAR.load(model_file)
    del model.train_env_id
    model.save(old / "model.zip")
    (old / "results.json").write_text(json.dumps({"env": "Pendulum-v1"}))
    code, _, err = run_main(["evaluate", old / "model.zip", "--env", copy_env, "--episodes", "1"], capsys)
    assert code == 2 and "Pendulum-v1" in one_line(err)


# ------------------------------------------------------------------------------------------ train -i --seed
def _actor_weights(path) -> list:
    from sb3_cbear import CBEAR

    return [t.clone() for t in CBEAR.load(str(path)).policy.actor.state_dict().values()]


def _same(a: list, b: list) -> bool:
    import torch as th

    return all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def test_resume_seed_is_honoured_and_recorded(model_file, tmp_path, capsys):
    runs = {}
    for name, seed in (("five", ["--seed", "5"]), ("five_again", ["--seed", "5"]), ("six", ["--seed", "6"]),
                       ("saved", []), ("saved_again", [])):
        out = tmp_path / name
        code, _, err = run_main(["train", "-i", model_file, "--out", out, *TINY, "-n", "8", *seed], capsys)
        assert code == 0, err
        runs[name] = (json.loads((out / "results.json").read_text())["seed"], _actor_weights(out / "model.zip"))
    assert runs["five"][0] == 5 and runs["six"][0] == 6
    assert runs["saved"][0] == 3  # the model's own seed, not --seed's default
    assert _same(runs["five"][1], runs["five_again"][1])  # --seed S restarts the model's stream from S
    assert not _same(runs["five"][1], runs["six"][1])  # ... so another S trains otherwise
    assert _same(runs["saved"][1], runs["saved_again"][1])  # without --seed: the saved stream goes on
    assert not _same(runs["saved"][1], runs["five"][1])


# ---------------------------------------------------------------------------------------- device in a file
def _hyperparams_file(tmp_path, text: str) -> str:
    path = tmp_path / "hp.yml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("device", ["cuda", "cuda:7", "tpu", "3"])
def test_device_in_a_file_or_params_is_checked_as_the_flag(device, data_file, model_file, tmp_path, capsys):
    import torch as th

    if device.startswith("cuda") and th.cuda.is_available() and th.cuda.device_count() > int(device[5:] or 0):
        pytest.skip("this machine has that CUDA device")
    out = tmp_path / "run"
    hp = _hyperparams_file(tmp_path, f"cbear:\n  batch_size: 16\n  device: '{device}'\n")
    for args, named in ((["--dataset", data_file, "--hyperparams", hp], "hp.yml: key cbear.device"),
                        (["--dataset", data_file, "-params", f"device:{device}"], "-params: key device"),
                        (["-i", model_file, "-params", f"device:{device}"], "-params: key device")):
        code, _, err = run_main(["train", *args, "--out", out, *TINY], capsys)
        assert code == 2, err
        line = one_line(err)
        assert named in line and device in line, line
        assert not out.exists()
    # a typed --device replaces the file's
    code, _, err = run_main(["train", "--dataset", data_file, "--hyperparams", hp, "--device", "cpu", "--out", out,
                             *TINY], capsys)
    assert code == 0, err


# ------------------------------------------------------------------------------- a study's fixed settings
def _worker(storage: str, dataset, out, params=("batch_size:16",), eval_episodes: int = 1) -> list:
    """A one-trial ``train --optimize`` worker of study "one" in ``storage``."""
    return ["train", "--optimize", "--dataset", dataset, "-n", "4", "--eval-freq", "0", "--eval-episodes",
            eval_episodes, "--verbose", "0", "--no-progress-bar", "--n-trials", "1", "--storage", storage,
            "--study-name", "one", "--out", out, "-params", "policy_kwargs:{net_arch: [16], classifier_net_arch: [16]}",
            *params]


def test_study_refuses_a_worker_with_other_settings(data_file, tmp_path, capsys):
    from sb3_cbear.data import OfflineDataset
    from tests.data_fixtures import pendulum_arrays

    storage = f"sqlite:///{tmp_path / 'study.db'}"
    code, _, err = run_main(_worker(storage, data_file, tmp_path / "first"), capsys)
    assert code == 0, err

    moved = tmp_path / "elsewhere" / "pendulum.hdf5"  # the same data at another path (another machine): joins
    moved.parent.mkdir()
    shutil.copy(data_file, moved)
    code, _, err = run_main(_worker(storage, moved, tmp_path / "moved"), capsys)
    assert code == 0, err

    arrays = pendulum_arrays(n_episodes=2, steps=100, seed=7)
    other_data = str(tmp_path / "other.hdf5")
    OfflineDataset.from_arrays(arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
                               timeouts=arrays["timeouts"], next_observations=arrays["next_observations"],
                               metadata={"env_id": "Pendulum-v1"}, source=other_data).save(other_data)
    out = tmp_path / "refused"
    for worker, named in ((_worker(storage, other_data, out), "--dataset"),
                          (_worker(storage, data_file, out, eval_episodes=2), "--eval-episodes"),
                          (_worker(storage, data_file, out, params=("batch_size:32",)), "batch_size"),
                          (_worker(storage, data_file, out, params=("batch_size:16", "gamma:0.9")), "gamma")):
        code, _, err = run_main(worker, capsys)
        assert code == 2, (worker, err)
        line = one_line(err)
        assert "--study-name one" in line and named in line, line
        assert not out.exists()  # the folder this worker would have made is not left behind


# --------------------------------------------------------------------------------------- train -i -params
@pytest.mark.parametrize(
    ("params", "expected"),
    [
        (["gamma:1.5"], ["-params: key gamma", "1.5"]),
        (["batch_size:0"], ["-params: key batch_size"]),
        (["quality_weight:.nan"], ["-params: key quality_weight", "nan"]),
        (["device:tpu"], ["-params: key device", "tpu"]),
        (["clone_loss:bogus"], ["-params: key clone_loss"]),
        (["tau:[1, 2]"], ["-params: key tau"]),
    ],
)
def test_resume_params_refused_before_the_run_folder(params, expected, model_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "-i", model_file, "--out", out, *TINY, "-params", *params], capsys)
    assert code == 2, err
    line = one_line(err)
    for part in expected:
        assert part in line, line
    assert not out.exists()


def test_resume_refuses_a_setting_the_models_parts_do_not_read(td3_model_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "-i", td3_model_file, "--out", out, *TINY, "-params", "entropy_weight:0.1"],
                            capsys)
    assert code == 2, err
    line = one_line(err)
    assert "-params: key entropy_weight" in line and "backbone='sac'" in line, line
    assert not out.exists()
    # a setting it reads is taken
    code, _, err = run_main(["train", "-i", td3_model_file, "--out", out, *TINY, "-params", "quality_weight:0.5"],
                            capsys)
    assert code == 0, err


def test_load_checks_settings_the_parts_do_not_read_and_custom_objects(td3_model_file):
    from sb3_cbear import CBEAR

    with pytest.raises(ValueError, match="entropy_weight"):
        CBEAR.load(td3_model_file, entropy_weight=0.1)
    with pytest.raises(ValueError, match="gamma"):
        CBEAR.load(td3_model_file, custom_objects={"gamma": 5.0})
    with pytest.raises(ValueError, match="batch_size"):
        CBEAR.load(td3_model_file, custom_objects={"batch_size": 0})
    with pytest.raises(ValueError, match="entropy_weight"):
        CBEAR.load(td3_model_file, custom_objects={"entropy_weight": 0.1})
    with pytest.raises(ValueError, match="device"):
        CBEAR.load(td3_model_file, device="tpu")
    assert CBEAR.load(td3_model_file, custom_objects={"gamma": 0.5}).gamma == 0.5


# --------------------------------------------------------------------- the user's mistakes, not internal errors
@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("policy_kwargs:{net_arch: [-5]}", ["policy_kwargs['net_arch']", "[-5]"]),
        ("policy_kwargs:{net_arch: {pi: [4]}}", ["policy_kwargs['net_arch']"]),
        ("policy_kwargs:[]", ["policy_kwargs must be a dict"]),
        ("policy_kwargs:{activation_fn: relu}", ["policy_kwargs['activation_fn']", "not an argument of CBEARPolicy"]),
        ("policy_kwargs:{test_action: foo}", ["policy_kwargs['test_action']", "foo"]),
        ("policy_kwargs:{optimizer_class: Adam}", ["policy_kwargs['optimizer_class']", "Optimizer class"]),
        ("policy_kwargs:{net_arch: [100000, 100000]}", ["-params: key policy_kwargs", "GB", "50%"]),
        ("batch_size:99999999999999999999999", ["-params: key batch_size", "GB", "50%"]),
        ("n_critics:100000000", ["-params: key n_critics", "GB", "50%"]),
    ],
)
def test_malformed_or_oversized_params_are_one_line(value, expected, data_file, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = run_main(["train", "--dataset", data_file, "--out", out, *TINY, "-params", value], capsys)
    assert code == 2, err
    line = one_line(err)
    for part in expected:
        assert part in line, line
    assert not out.exists()


def test_memory_cap_is_a_share_of_the_machines_memory(monkeypatch):
    """The cap is MAX_MEMORY_FRACTION of the machine's memory, refused before anything is allocated (a 4096-wide net
    fits 128 GB, not 1 GB)."""
    import gymnasium as gym

    from sb3_cbear import CBEAR
    from sb3_cbear.common import validation

    env = gym.make("Pendulum-v1")
    wide = {"net_arch": [4096, 4096], "classifier_net_arch": [16]}
    monkeypatch.setattr(validation, "machine_memory_bytes", lambda: 10**9)
    with pytest.raises(ValueError, match=r"policy_kwargs.*GB.*50% of this machine's 1 GB"):
        CBEAR("MlpPolicy", env, policy_kwargs=wide)
    with pytest.raises(ValueError, match=r"batch_size=10000000 .*GB"):
        CBEAR("MlpPolicy", env, batch_size=10**7, policy_kwargs={"net_arch": [16], "classifier_net_arch": [16]})
    parameter_bytes, _ = validation.network_memory(3, 1, wide, 256)
    assert 0.5e9 < parameter_bytes < 128e9 * validation.MAX_MEMORY_FRACTION
    monkeypatch.setattr(validation, "machine_memory_bytes", lambda: 128 * 10**9)
    CBEAR("MlpPolicy", env, policy_kwargs=wide)  # 128 GB: about 0.8 GB of parameters pass


def _optimize(data_file, out, *extra) -> list:
    return ["train", "--optimize", "--dataset", data_file, "-n", "4", "--eval-freq", "0", "--eval-episodes", "1",
            "--verbose", "0", "--no-progress-bar", "--n-trials", "1", "--out", out, *SMALL, *extra]


def test_storage_that_is_no_study_database_is_refused(data_file, tmp_path, capsys):
    out = tmp_path / "study"
    code, _, err = run_main(_optimize(data_file, out, "--storage", "sqlite://"), capsys)
    assert code == 2 and "in-memory" in one_line(err) and "--storage" in one_line(err)
    assert not out.exists()

    copy = tmp_path / "data.hdf5"  # a dataset given as the study's database is read, never written
    shutil.copy(data_file, copy)
    before = copy.read_bytes()
    code, _, err = run_main(_optimize(data_file, out, "--storage", f"sqlite:///{copy}"), capsys)
    assert code == 2 and "not an SQLite database" in one_line(err)
    assert copy.read_bytes() == before and not out.exists()

    code, _, err = run_main(_optimize(data_file, out, "--storage", f"sqlite:///{tmp_path}"), capsys)
    assert code == 2 and "is a folder" in one_line(err)

    broken = tmp_path / "broken.db"  # an SQLite header over garbage: SQLite's own refusal, one line too
    broken.write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 64)
    before = broken.read_bytes()
    code, _, err = run_main(_optimize(data_file, out, "--storage", f"sqlite:///{broken}"), capsys)
    assert code == 2 and "--storage" in one_line(err), err
    assert broken.read_bytes() == before and not out.exists()


@pytest.mark.parametrize(
    ("space", "expected"),
    [
        ("cbear: {gamma: {type: float, low: 0.5, high: 1.5}}", ["cbear.gamma", "high 1.5", "gamma must be"]),
        ("cbear: {batch_size: {type: categorical, choices: [16, 0]}}", ["cbear.batch_size", "choice 0"]),
        ("cbear: {tau: {type: float, low: -1, high: 0.5}}", ["cbear.tau", "low -1"]),
    ],
)
def test_search_space_outside_the_constructors_rules_is_refused(space, expected, data_file, tmp_path, capsys):
    path = tmp_path / "space.yml"
    path.write_text(space + "\n")
    out = tmp_path / "study"
    code, _, err = run_main(_optimize(data_file, out, "--search-space", path), capsys)
    assert code == 2, err
    line = one_line(err)
    for part in ["space.yml", *expected]:
        assert part in line, line
    assert not out.exists()


@pytest.fixture(scope="module")
def nan_model_file(model_file, tmp_path_factory) -> str:
    import torch as th

    from sb3_cbear import CBEAR

    model = CBEAR.load(model_file)
    with th.no_grad():
        next(model.policy.actor.parameters()).fill_(float("nan"))
    path = str(tmp_path_factory.mktemp("nan") / "model.zip")
    model.save(path)
    return path


@pytest.mark.parametrize("command", [["evaluate", "--episodes", "1"], ["enjoy", "-n", "1"], ["export", "--out", "A"],
                                     ["train", "--out", "A", *TINY, "-i"]])
def test_model_with_nan_weights_is_one_line(command, nan_model_file, tmp_path, capsys):
    name, *options = [str(tmp_path / "out") if a == "A" else a for a in command]
    args = [name, *options, nan_model_file] if name == "train" else [name, nan_model_file, *options]
    code, _, err = run_main(args, capsys)
    assert code == 2, err
    line = one_line(err)
    assert "NaN or infinite" in line and "policy.pth" in line, line
    assert not (tmp_path / "out").exists()
