"""The command-line interface: help texts, one-line errors with exit code 2, train / evaluate / info / collect."""

import argparse
import json
import os
import subprocess
import sys

import pytest

import sb3_cbear
from sb3_cbear import cli
from sb3_cbear.hyperparams import ALGOS, available_envs, load_hyperparams, read_hyperparams_file

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUBCOMMANDS = ("train", "collect", "evaluate", "enjoy", "export", "info")


def run_cli(*args, timeout=240):
    """``python -m sb3_cbear ARGS`` in a subprocess (what a user types)."""
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "sb3_cbear", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)


def _algo_classes():
    """``--algo`` name -> class, as the CLI resolves them (``sb3_cbear.ALGORITHMS`` / ``algorithm_class``)."""
    return {name: sb3_cbear.algorithm_class(name) for name in sb3_cbear.ALGORITHMS}


def _subparsers():
    parser = cli.build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


@pytest.mark.parametrize("command", SUBCOMMANDS)
def test_help_lists_every_option_with_default(command, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([command, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    sub = _subparsers()[command]
    for action in sub._actions:
        if action.dest == "help" or not action.option_strings:
            continue
        assert action.option_strings[-1] in text
    # every option line's help ends with its default
    flat = " ".join(text.split())  # help lines wrap
    n_defaults = flat.count("(default: ") + flat.count("(shown by default)")
    n_options = sum(1 for a in sub._actions if a.option_strings and a.dest != "help")
    assert n_defaults >= n_options, text


def test_help_via_module_subprocess():
    res = run_cli("train", "--help")
    assert res.returncode == 0
    assert "--eval-freq" in res.stdout and "(default: cbear)" in res.stdout


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 0
    assert "train" in capsys.readouterr().out


def _assert_one_line_error(res):
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    assert "error" in lines[0]


def test_bad_file_one_line_exit_2(tmp_path):
    _assert_one_line_error(run_cli("info", str(tmp_path / "missing.hdf5")))
    bad = tmp_path / "garbage.hdf5"
    bad.write_bytes(b"this is not an HDF5 file" * 10)
    _assert_one_line_error(run_cli("info", str(bad)))
    _assert_one_line_error(run_cli("train", "--dataset", str(bad), "--steps", "5"))
    _assert_one_line_error(run_cli("evaluate", str(bad), "--env", "Pendulum-v1"))


@pytest.mark.parametrize(
    "args",
    [
        ("train", "--steps", "-3"),
        ("train", "--steps", "many"),
        ("train", "--algo", "sac"),
        ("collect", "--epsilon", "2"),
        ("collect", "--env", "NoSuchEnv-v0", "--policy", "random", "--steps", "5"),
        ("collect", "--policy", "missing_policy.zip", "--steps", "5"),
        ("train", "--no-such-option"),
        ("frobnicate",),
    ],
)
def test_bad_argument_one_line_exit_2(args, capsys):
    # in-process: argparse errors exit 2 through SystemExit, the rest return 2
    try:
        code = cli.main(list(args))
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert len([line for line in err.splitlines() if line.strip()]) == 1, err


def test_bad_hyperparams_file(tmp_path):
    bad = tmp_path / "hp.yml"
    bad.write_text("sac:\n  learning_rate: 1\n")
    with pytest.raises(ValueError):
        read_hyperparams_file(str(bad))
    _assert_one_line_error(run_cli("train", "--hyperparams", str(bad), "--steps", "5"))
    _assert_one_line_error(run_cli("train", "--hyperparams", str(tmp_path / "none.yml"), "--steps", "5"))


def test_packaged_hyperparams_load():
    envs = available_envs()
    assert envs == sorted(["pendulum", "mountaincarcontinuous", "halfcheetah", "hopper", "walker2d"])  # no search_spaces
    for env_id in ("Pendulum-v1", "MountainCarContinuous-v0", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"):
        for algo in ALGOS:
            assert isinstance(load_hyperparams(env_id, algo), dict)
    assert load_hyperparams("CartPole-v1", "cbear") == {}


def test_packaged_hyperparams_match_constructors():
    import inspect

    classes = _algo_classes()
    for env_id in ("Pendulum-v1", "MountainCarContinuous-v0", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"):
        for algo in ALGOS:
            params = set()
            for klass in classes[algo].__mro__:  # kwargs travel up to OfflineAlgorithm
                if "__init__" in vars(klass):
                    params |= set(inspect.signature(klass.__init__).parameters)
            for key in load_hyperparams(env_id, algo):
                assert key in params, f"{env_id} {algo}: {key} is not a {classes[algo].__name__} argument"


def test_packaged_hyperparams_hold_only_what_differs_from_the_defaults(tiny_dataset):
    """Issue 12: a YAML value equal to the constructor's (resolved) default is a copy that can drift: none is kept."""
    import gymnasium as gym

    for env_id in ("Pendulum-v1", "MountainCarContinuous-v0", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"):
        for algo, klass in _algo_classes().items():
            default = klass("MlpPolicy", gym.make("Pendulum-v1"), dataset=tiny_dataset, seed=0)
            for key, value in load_hyperparams(env_id, algo).items():
                assert getattr(default, key) != value, f"{env_id} {algo}: {key}={value!r} is the default"


def test_packaged_pendulum_hyperparams_construct(tiny_dataset):
    import gymnasium as gym

    for algo, klass in _algo_classes().items():
        model = klass("MlpPolicy", gym.make("Pendulum-v1"), dataset=tiny_dataset, seed=0,
                      **load_hyperparams("Pendulum-v1", algo))
        assert model.batch_size == 256


def test_embedded_dataset():
    from sb3_cbear.assets import default_dataset_path
    from sb3_cbear.data import load_dataset

    path = default_dataset_path()
    assert os.path.getsize(path) <= 5 * 1024 * 1024
    ds = load_dataset(path)
    assert len(ds.observations) == 100_000
    md = ds.metadata
    assert md["env_id"] == "Pendulum-v1"
    for key in ("command", "seed", "behavior_eval_return", "random_return", "expert_return", "epsilon"):
        assert key in md


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    from sb3_cbear.collect import collect

    out = str(tmp_path_factory.mktemp("data") / "tiny.hdf5")
    collect("Pendulum-v1", policy="random", steps=600, out=out, seed=0, progress_bar=False, verbose=0)
    return out


def test_info(tiny_dataset, capsys):
    assert cli.main(["info", tiny_dataset]) == 0
    assert capsys.readouterr().out.strip()


def test_collect_command(tmp_path):
    out = tmp_path / "c.hdf5"
    res = run_cli("collect", "--policy", "random", "--steps", "250", "--out", str(out), "--no-progress-bar")
    assert res.returncode == 0, res.stderr
    assert out.is_file()


def test_train_and_evaluate_tiny(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    res = run_cli("train", "--dataset", tiny_dataset, "--steps", "40", "--eval-freq", "20", "--eval-episodes", "1",
                  "--log-interval", "10", "--out", str(out), "--no-progress-bar", "--seed", "1")
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    for name in ("model.zip", "results.json", "progress.csv", "learning_curve.png"):
        assert (out / name).is_file(), name
    results = json.loads((out / "results.json").read_text())
    for key in ("algo", "env", "dataset", "steps", "seed", "final_mean_return", "final_std_return",
                "normalized_score", "wall_time_s", "git_commit", "machine"):
        assert key in results
    assert results["algo"] == "cbear" and results["env"] == "Pendulum-v1" and results["steps"] == 40
    assert len(results["eval_history"]) == 2
    assert str(out / "model.zip") in res.stdout

    res = run_cli("evaluate", str(out / "model.zip"), "--episodes", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "CBEAR" in res.stdout


@pytest.mark.parametrize("algo", ["bear", "hybrid"])
def test_train_other_algos_in_process(algo, tiny_dataset, tmp_path):
    out = tmp_path / algo
    code = cli.main(["train", "--algo", algo, "--dataset", tiny_dataset, "--steps", "10", "--eval-freq", "0",
                     "--eval-episodes", "1", "--out", str(out), "--no-progress-bar", "--verbose", "0"])
    assert code == 0
    assert (out / "model.zip").is_file() and (out / "learning_curve.png").is_file()
    assert cli.main(["evaluate", str(out / "model.zip"), "--episodes", "1"]) == 0


def test_minari_dataset_id(tmp_path, monkeypatch, capsys):
    pytest.importorskip("PIL")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    dataset_id = "sb3cbear/pendulum-cli-v0"
    assert cli.main(["collect", "--policy", "random", "--steps", "400", "--format", "minari", "--out", dataset_id,
                     "--no-progress-bar"]) == 0
    capsys.readouterr()
    assert cli.main(["info", dataset_id]) == 0
    assert "400" in capsys.readouterr().out
    assert cli.main(["info", "sb3cbear/no-such-dataset-v0"]) == 2
    out = tmp_path / "run"
    assert cli.main(["train", "--dataset", dataset_id, "--steps", "5", "--eval-freq", "0", "--eval-episodes", "1",
                     "--out", str(out), "--no-progress-bar", "--verbose", "0"]) == 0
    assert json.loads((out / "results.json").read_text())["env"] == "Pendulum-v1"


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "MountainCarContinuous-v0", "HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"])
def test_benchmark_envs_can_be_made(env_id):
    """Every environment of the packaged hyperparameters builds and steps on a plain install.

    Guards the dependency list: gymnasium's MuJoCo envs import imageio at ``make`` time, which only
    ``gymnasium[mujoco]`` pulls in; without it evaluation on the MuJoCo datasets fails after training.
    """
    import gymnasium as gym

    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    env.close()
