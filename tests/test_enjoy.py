"""Issue 11, part 4: ``sb3-cbear enjoy MODEL.zip`` runs a saved model in its env (recorded in the zip), prints each
episode's return, and ``--record-video DIR`` writes MP4 files through gymnasium's RecordVideo, headless: Pendulum-v1
renders with pygame, a MuJoCo env offscreen (enjoy sets MUJOCO_GL=egl when it is unset and there is no display).
The video tests need the ``video`` extra (moviepy, pygame) and skip without it."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys

import pytest

from tests.cli_helpers import one_line, run_main, write_tiny_pendulum

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--eval-episodes", "1", "--no-progress-bar", "--verbose", "0", "--eval-freq", "0", "-params", "batch_size:16",
        "policy_kwargs:{net_arch: [16], classifier_net_arch: [16]}"]
needs_video = pytest.mark.skipif(
    importlib.util.find_spec("moviepy") is None or importlib.util.find_spec("pygame") is None,
    reason="the video extra is not installed: pip install -e '.[video]'",
)


@pytest.fixture(scope="module")
def pendulum_model(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("enjoy")
    data = write_tiny_pendulum(root / "pendulum.hdf5")
    from sb3_cbear import cli

    code = cli.main(["train", "--dataset", data, "-n", "4", "--out", str(root / "run"), *TINY])
    assert code == 0
    os.remove(root / "run" / "results.json")  # the env must come from the zip
    return str(root / "run" / "model.zip")


def _episode_returns(stdout: str) -> list[float]:
    return [float(m) for m in re.findall(r"^episode \d+: return (-?[\d.]+), length \d+$", stdout, re.M)]


def test_enjoy_prints_each_episode(pendulum_model, capsys):
    code, stdout, err = run_main(["enjoy", pendulum_model, "-n", "2", "--max-episode-steps", "30"], capsys)
    assert code == 0, err
    returns = _episode_returns(stdout)
    assert len(returns) == 2, stdout
    assert "Pendulum-v1" in stdout and "length 30" in stdout
    mean = float(re.search(r"mean return over 2 episode\(s\): (-?[\d.]+)", stdout).group(1))
    assert mean == pytest.approx(sum(returns) / 2, abs=0.01)
    # the package's own evaluation of the same episode (enjoy's second: its reset follows a reset with seed 0, as
    # evaluate_policy's first does here): the printed return is the episode's sum
    import gymnasium as gym

    from sb3_cbear import CBEAR
    from sb3_cbear.common.evaluation import evaluate_policy

    env = gym.make("Pendulum-v1", max_episode_steps=30)
    env.reset(seed=0)
    rewards, _ = evaluate_policy(CBEAR.load(pendulum_model), env, n_eval_episodes=1, return_episode_rewards=True)
    assert returns[1] == pytest.approx(rewards[0], abs=0.01)


@needs_video
def test_record_video_pendulum_headless(pendulum_model, tmp_path, capfd, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    for name in ("SDL_VIDEODRIVER", "PYGAME_HIDE_SUPPORT_PROMPT"):  # enjoy sets them: start without
        monkeypatch.delenv(name, raising=False)
    videos = tmp_path / "videos"
    # capfd: SDL writes to the process's file descriptor 2, past sys.stderr
    code, stdout, err = run_main(["enjoy", pendulum_model, "-n", "2", "--max-episode-steps", "20",
                                  "--record-video", videos], capfd)
    assert code == 0, err
    assert not err.strip(), err  # no SDL complaint about a missing display
    assert "pygame" not in stdout.lower(), stdout  # nor pygame's greeting
    files = sorted(os.listdir(videos))
    assert files == ["cbear-Pendulum-v1-episode-0.mp4", "cbear-Pendulum-v1-episode-1.mp4"], files
    for name in files:
        with open(videos / name, "rb") as f:
            head = f.read(12)
        assert head[4:8] == b"ftyp" and os.path.getsize(videos / name) > 1000  # an MP4 container with frames
    assert "videos:" in stdout


@needs_video
def test_record_video_mujoco_offscreen(tmp_path):
    """HalfCheetah-v5 rendered offscreen in a process with no display and no MUJOCO_GL (enjoy picks EGL)."""
    if importlib.util.find_spec("mujoco") is None:
        pytest.skip("mujoco is not installed")
    from sb3_cbear.data import OfflineDataset
    from tests.data_fixtures import make_episodes

    arrays = make_episodes(lengths=(50, 50), obs_dim=17, act_dim=6)
    data = str(tmp_path / "cheetah.hdf5")
    OfflineDataset.from_arrays(arrays["observations"], arrays["actions"], arrays["rewards"], arrays["terminals"],
                               timeouts=arrays["timeouts"], next_observations=arrays["next_observations"],
                               metadata={"env_id": "HalfCheetah-v5"}, source=data).save(data)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "sb3_cbear", *args], capture_output=True, text=True, env=env,
                              cwd=REPO, timeout=300)

    res = cli("train", "--dataset", data, "-n", "2", "--out", str(tmp_path / "run"), *TINY)
    assert res.returncode == 0, res.stderr[-3000:]
    videos = tmp_path / "videos"
    res = cli("enjoy", str(tmp_path / "run" / "model.zip"), "-n", "1", "--max-episode-steps", "10",
              "--record-video", str(videos))
    if res.returncode == 2 and "cannot render offscreen" in res.stderr:
        probe = subprocess.run(
            [sys.executable, "-c", "import gymnasium as g; e = g.make('HalfCheetah-v5', render_mode='rgb_array'); "
             "e.reset(seed=0); assert e.render().shape[2] == 3"], capture_output=True, text=True, timeout=120,
            env=dict(env, MUJOCO_GL="egl"))
        assert probe.returncode != 0, f"EGL renders here, but enjoy did not use it: {res.stderr.strip()}"
        pytest.skip(f"no offscreen OpenGL (EGL) here: {res.stderr.strip()}")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "HalfCheetah-v5" in res.stdout and len(_episode_returns(res.stdout)) == 1
    assert os.listdir(videos) == ["cbear-HalfCheetah-v5-episode-0.mp4"]
    assert os.path.getsize(videos / "cbear-HalfCheetah-v5-episode-0.mp4") > 1000


def test_record_video_without_moviepy_is_one_line(pendulum_model, tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "moviepy" else real(name, *a))
    code, _, err = run_main(["enjoy", pendulum_model, "-n", "1", "--record-video", tmp_path / "v"], capsys)
    assert code == 2
    line = one_line(err)
    assert "--record-video" in line and "moviepy" in line and "sb3-cbear[video]" in line
    assert not (tmp_path / "v").exists()


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--env", "HalfCheetah-v5"], ["--env HalfCheetah-v5", "spaces"]),
        (["--env", "NoSuchEnv-v0"], ["unknown environment id"]),
        (["--deterministic", "--stochastic"], ["exclude each other"]),
        (["-n", "0"], ["-n"]),
    ],
)
def test_enjoy_errors_one_line(extra, expected, pendulum_model, capsys):
    code, _, err = run_main(["enjoy", pendulum_model, *extra], capsys)
    assert code == 2, err
    line = one_line(err)
    for part in expected:
        assert part.lower() in line.lower(), line


def test_enjoy_model_without_recorded_env(tmp_path, capsys):
    code, _, err = run_main(["enjoy", tmp_path / "missing.zip"], capsys)
    assert code == 2 and "model not found" in one_line(err)
    bad = tmp_path / "notazip.zip"
    bad.write_text(json.dumps({}))
    code, _, err = run_main(["enjoy", bad], capsys)
    assert code == 2 and "not a saved model" in one_line(err)
