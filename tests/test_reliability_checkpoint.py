"""Rows 16, 17, 20 and 21 of reliability-tests.md, issue 3 §4: checkpoints load and continue, a resumed run equals a
straight one (the model's own torch stream is saved and restored by every load, issue 14; ``restore_rng_state=True``
also sets the process's generators, issue 10), and a save killed half way leaves the previous file loadable.

Rows 16 and 17 (round trip: parameters, deterministic actions on the raw env with the normalization statistics
inside ``policy.pth``, ``learn`` after load, the dataset kept out of the zip) are tested in ``tests/test_save_load.py``;
here the same round trip is checked through ``CheckpointCallback`` files.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_cbear import BEAR, CBEAR
from sb3_cbear.common.serialization import RNG_STATE_ENTRY
from tests.algo_fixtures import ALGOS, make_model, pendulum_dataset
from tests.fuzz_helpers import ROOT, assert_same_state, optimizer_steps, state_of

N = 12



def _extra(algo) -> dict:
    # BEAR's dual step and warm-up use _n_updates: a short warm-up makes both phases part of the comparison.
    return {"warmup_steps": N} if algo is BEAR else {}


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_resume_equals_straight_run(algo, tmp_path: Path) -> None:
    """learn(N), save, load, learn(N, reset_num_timesteps=False) == learn(2N): timesteps, optimizer steps, weights."""
    env = gym.make("Pendulum-v1")
    data = pendulum_dataset()
    straight = make_model(algo, env, data, **_extra(algo))
    straight.learn(2 * N)

    first = make_model(algo, env, data, **_extra(algo))
    first.learn(N)
    first.save(tmp_path / "half.zip")
    with zipfile.ZipFile(tmp_path / "half.zip") as archive:
        rng = json.loads(archive.read(RNG_STATE_ENTRY))  # JSON, not a pickle
    assert {"torch", "numpy", "python"} <= rng.keys()
    th.manual_seed(12345)  # whatever happens in between must not matter
    np.random.seed(12345)
    resumed = algo.load(tmp_path / "half.zip", env=env, dataset=data, restore_rng_state=True)
    resumed.learn(N, reset_num_timesteps=False)

    assert resumed.num_timesteps == straight.num_timesteps == 2 * N
    assert resumed._n_updates == straight._n_updates == 2 * N
    assert optimizer_steps(resumed) == optimizer_steps(straight)
    assert all(step == 2 * N for steps in optimizer_steps(resumed).values() for step in steps)
    assert_same_state(state_of(resumed), state_of(straight))
    obs = np.stack([env.observation_space.sample() for _ in range(5)])
    np.testing.assert_array_equal(resumed.predict(obs, deterministic=True)[0], straight.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_resume_equals_straight_run_with_another_model_trained_in_between(algo, tmp_path: Path) -> None:
    """Issue 14: a model's randomness is its own (``OfflineAlgorithm._own_rng``, its torch stream saved in the zip).
    learn(N), save, another model built and trained in the same process, load without restore_rng_state,
    learn(N) == learn(2N); and training a model leaves the process's generator where it was."""
    env = gym.make("Pendulum-v1")
    data = pendulum_dataset()
    straight = make_model(algo, env, data, **_extra(algo))
    straight.learn(2 * N)

    first = make_model(algo, env, data, **_extra(algo))
    first.learn(N)
    first.save(tmp_path / "half.zip")
    other = make_model(algo, env, data, seed=7, **_extra(algo))
    before = th.get_rng_state()
    other.learn(N + 3)
    assert th.equal(th.get_rng_state(), before)  # training drew from the other model's own stream only
    resumed = algo.load(tmp_path / "half.zip", env=env, dataset=data)
    resumed.learn(N, reset_num_timesteps=False)
    assert_same_state(state_of(resumed), state_of(straight))

    # The control: restarting the stream (seed=... at load) gives another run, so the stream is what matched above.
    reseeded = algo.load(tmp_path / "half.zip", env=env, dataset=data, seed=0)
    reseeded.learn(N, reset_num_timesteps=False)
    a, b = state_of(reseeded), state_of(straight)
    assert any(not th.equal(a[k], b[k]) for k in a if isinstance(a[k], th.Tensor))


def test_checkpoint_callback_files_load_and_continue(tmp_path: Path) -> None:
    env = gym.make("Pendulum-v1")
    data = pendulum_dataset()
    straight = make_model(CBEAR, env, data)
    straight.learn(2 * N)

    model = make_model(CBEAR, env, data)
    model.learn(2 * N, callback=CheckpointCallback(save_freq=N, save_path=str(tmp_path), name_prefix="ckpt"))
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == sorted([f"ckpt_{N}_steps.zip", f"ckpt_{2 * N}_steps.zip"]), files  # no stray temp files
    assert (os.stat(tmp_path / f"ckpt_{N}_steps.zip").st_mode & 0o777) == 0o666 & ~_umask()

    resumed = CBEAR.load(tmp_path / f"ckpt_{N}_steps.zip", env=env, dataset=data, restore_rng_state=True)
    assert resumed.num_timesteps == N
    resumed.learn(N, reset_num_timesteps=False)
    assert resumed.num_timesteps == 2 * N
    assert_same_state(state_of(resumed), state_of(straight))  # the checkpoint carried the RNG state too
    final = CBEAR.load(tmp_path / f"ckpt_{2 * N}_steps.zip")
    assert_same_state(state_of(final), state_of(straight))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ---------------------------------------------------------------------------------------------- row 21
KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time, zipfile, os
    import torch
    torch.set_num_threads(1)
    import gymnasium as gym
    from stable_baselines3.common.base_class import BaseAlgorithm
    from sb3_cbear import CBEAR
    from tests.algo_fixtures import make_model
    path, how = sys.argv[1], sys.argv[2]
    model = make_model(CBEAR, gym.make("Pendulum-v1"))
    model.learn(2)
    model.save(path)
    with torch.no_grad():
        print("first", float(sum(p.sum() for p in model.policy.parameters())), flush=True)
    model.learn(3)  # different weights for the second save
    if how == "fsync":  # the temp file is written, the rename has not happened
        os.fsync = lambda fd: (print("stalled", flush=True), time.sleep(600))
    else:  # stall in the middle of writing the archive (after data and the .pth entries)
        original = zipfile.ZipFile.writestr
        def writestr(self, name, *args, **kwargs):
            if str(getattr(name, "filename", name)) == "_stable_baselines3_version":
                print("stalled", flush=True)
                time.sleep(600)
            return original(self, name, *args, **kwargs)
        zipfile.ZipFile.writestr = writestr
    if how == "sb3":
        BaseAlgorithm.save(model, path)  # SB3's own save writes straight into the file
    else:
        model.save(path)
    print("not killed", flush=True)
    """
)


def _save_and_kill(path: Path, how: str) -> float:
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, str(path), how], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )
    first = None
    try:
        deadline = time.time() + 120
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("first"):
                first = float(line.split()[1])
            if line.startswith("stalled"):
                time.sleep(0.2)
                os.kill(proc.pid, signal.SIGKILL)
                break
            assert time.time() < deadline
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stderr.read() if proc.stderr else "")
    assert first is not None
    return first


def _param_sum(model) -> float:
    with th.no_grad():
        return float(sum(p.sum() for p in model.policy.parameters()))


def test_save_killed_half_way_keeps_the_previous_file(tmp_path: Path) -> None:
    """Killed while the archive is being written, or after the temp file is written but before the rename: the
    previous checkpoint loads. The control: SB3's plain save, killed at the same point, leaves a broken file.
    The three children run side by side."""
    hows = ["mid_archive", "fsync", "sb3"]
    paths = {how: tmp_path / how / "model.zip" for how in hows}
    for path in paths.values():
        path.parent.mkdir()
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        firsts = dict(zip(hows, pool.map(lambda how: _save_and_kill(paths[how], how), hows), strict=True))
    for how in ("mid_archive", "fsync"):
        model = CBEAR.load(paths[how])  # the previous checkpoint, intact
        assert _param_sum(model) == pytest.approx(firsts[how], rel=0, abs=1e-4)
    with pytest.raises(ValueError, match="model.zip"):
        CBEAR.load(paths["sb3"])
