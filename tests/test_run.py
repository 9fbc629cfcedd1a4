"""Every algorithm runs: the env-free learn loop, SB3 callbacks, logging, schedules and BEAR's warm-up."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from tests.algo_fixtures import (
    ALGO_IDS,
    ALGOS,
    CountingCallback,
    StepCountingWrapper,
    counting_pendulum,
    make_model,
    pendulum_dataset,
    record_logs,
)
from tests.data_fixtures import PENDULUM_ID

# (algorithm, its extra arguments): pairing for the classifier algorithms, kernel for the MMD ones.
COMBOS = [
    (CBEAR, dict(pairing="neighbor")),
    (CBEAR, dict(pairing="policy")),
    (BEAR, dict(mmd_kernel="laplacian")),
    (BEAR, dict(mmd_kernel="gaussian")),
    *[
        (HybridBEAR, dict(pairing=pairing, mmd_kernel=kernel))
        for pairing in ("neighbor", "policy")
        for kernel in ("laplacian", "gaussian")
    ],
]
COMBO_IDS = [f"{cls.__name__}-{'-'.join(kw.values())}" for cls, kw in COMBOS]


def _read_csv(folder: Path) -> list[dict[str, str]]:
    with open(folder / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("with_env", [True, False], ids=["env", "no-env"])
@pytest.mark.parametrize("algo,extra", COMBOS, ids=COMBO_IDS)
def test_learn_200_steps(algo, extra, with_env):
    env = counting_pendulum() if with_env else None
    model = make_model(algo, env, **extra)
    if not with_env:
        # Spaces from the dataset's metadata (env_id): exactly Pendulum's.
        reference = gym.make(PENDULUM_ID)
        assert model.observation_space == reference.observation_space
        assert model.action_space == reference.action_space
    # Mirror the settings the combo asked for (a typo'd kwarg would silently test the default).
    if "pairing" in extra:
        assert model.pairing == extra["pairing"]
        assert type(model._pairs).__name__ == ("PolicyPairs" if extra["pairing"] == "policy" else "NeighborPairs")
    if "mmd_kernel" in extra:
        assert model.mmd_constraint.kernel == extra["mmd_kernel"]
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    callback = CountingCallback()
    model.learn(200, callback=callback)
    assert model.num_timesteps == 200
    assert callback.n_calls == model.num_timesteps
    assert callback.seen_timesteps == list(range(1, 201))  # one on_step per gradient step, after it
    assert model._n_updates == 200
    if with_env:
        assert env.n_steps == 0, "the env was stepped during offline training"
    after = model.policy.state_dict()
    for name in ("actor", "critic.", "critic_target", *(["classifier"] if algo is not BEAR else []),
                 *(["vae"] if algo is not CBEAR else [])):
        keys = [k for k in after if k.startswith(name)]
        assert keys, name
        assert any(not th.equal(before[k], after[k]) for k in keys), f"{name} did not train"
        assert all(th.isfinite(after[k]).all() for k in keys)
    obs = gym.make(PENDULUM_ID).reset(seed=0)[0]
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1,) and model.action_space.contains(action.astype(np.float32))


@pytest.mark.parametrize("with_env", [True, False], ids=["env", "no-env"])
def test_progress_bar(with_env, capsys):
    env = counting_pendulum() if with_env else None
    model = make_model(CBEAR, env, pairing="policy")
    callback = CountingCallback()
    model.learn(30, callback=callback, progress_bar=True)
    assert model.num_timesteps == 30 and callback.n_calls == 30
    if with_env:
        assert env.n_steps == 0
    assert "30/30" in capsys.readouterr().out  # one tick per gradient step, to the end


def test_eval_and_checkpoint_callbacks(tmp_path):
    env = counting_pendulum()
    eval_env = Monitor(gym.make(PENDULUM_ID, max_episode_steps=5))
    model = make_model(CBEAR, env, pairing="policy")
    eval_callback = EvalCallback(eval_env, n_eval_episodes=1, eval_freq=10, log_path=str(tmp_path / "eval"), verbose=0)
    checkpoint = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"), name_prefix="cbear")
    model.learn(20, callback=[eval_callback, checkpoint])
    assert env.n_steps == 0
    assert list(eval_callback.evaluations_timesteps) == [10, 20]
    assert np.asarray(eval_callback.evaluations_results).shape == (2, 1)
    assert (tmp_path / "eval" / "evaluations.npz").exists()
    files = sorted(os.listdir(tmp_path / "ckpt"))
    assert files == ["cbear_10_steps.zip", "cbear_20_steps.zip"]
    loaded = CBEAR.load(tmp_path / "ckpt" / "cbear_20_steps.zip")
    assert loaded.num_timesteps == 20
    obs = eval_env.reset(seed=1)[0]
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_learn_without_dataset_says_how_to_give_one(algo):
    env = counting_pendulum()
    model = make_model(algo, env, dataset=None)
    with pytest.raises(ValueError) as info:
        model.learn(10)
    message = str(info.value)
    for hint in ("dataset=", "load_dataset", "load_replay_buffer", "get_dataset"):
        assert hint in message, (hint, message)
    assert env.n_steps == 0
    # ... and following the advice works.
    model.load_dataset(pendulum_dataset())
    model.learn(5)
    assert model.num_timesteps == 5


def test_no_env_no_dataset_refused():
    with pytest.raises(ValueError, match="env or a dataset"):
        CBEAR("MlpPolicy", None)


class _D4RLStyleEnv(StepCountingWrapper):
    """An env offering D4RL's ``get_dataset()``."""

    def get_dataset(self):
        return pendulum_dataset().arrays()


def test_dataset_from_env_get_dataset():
    env = _D4RLStyleEnv(gym.make(PENDULUM_ID))
    model = make_model(CBEAR, env, dataset=None, pairing="policy")
    model.learn(5)
    assert model.num_timesteps == 5 and env.n_steps == 0
    assert len(model.dataset) == len(pendulum_dataset())


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_dump_logs_keys(algo, tmp_path):
    model = make_model(algo, None)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    rows = _read_csv(tmp_path)
    assert len(rows) == 2
    expected = {"time/gradient_steps_per_second", "train/critic_loss", "train/actor_loss", "train/learning_rate"}
    if algo in (CBEAR, HybridBEAR):
        expected |= {"train/classifier_accuracy", "train/classifier_loss"}
    if algo in (BEAR, HybridBEAR):
        expected |= {"train/mmd", "train/vae_loss"}
    if algo is BEAR:
        expected |= {"train/alpha"}
    missing = expected - set(rows[0])
    assert not missing, missing
    for row in rows:
        assert float(row["time/gradient_steps_per_second"]) > 0
        for key in expected:
            assert np.isfinite(float(row[key])), key
    assert [int(float(r["time/gradient_steps"])) for r in rows] == [10, 20]
    if algo in (CBEAR, HybridBEAR):
        assert all(0.0 <= float(r["train/classifier_accuracy"]) <= 1.0 for r in rows)


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_linear_schedule_lowers_every_learning_rate(algo):
    initial = 1e-3
    model = make_model(algo, None, learning_rate=lambda progress: initial * progress, actor_learning_rate=5e-4)
    writer = record_logs(model)
    optimizers = model.policy.optimizers()
    assert optimizers["policy.critic.optimizer"].param_groups[0]["lr"] == pytest.approx(initial)
    assert optimizers["policy.actor.optimizer"].param_groups[0]["lr"] == pytest.approx(5e-4)
    model.learn(50, log_interval=10)
    # The last gradient step ran at progress_remaining = 1 - 49/50.
    progress = 1 - 49 / 50
    for name, optimizer in optimizers.items():
        start = 5e-4 if "actor" in name else initial
        assert optimizer.param_groups[0]["lr"] == pytest.approx(start * progress, rel=1e-6), name
    logged = writer.series("train/learning_rate")
    assert len(logged) == 5 and np.all(np.diff(logged) < 0)


def test_bear_warmup_actor_loss_is_alpha_times_mmd():
    warmup = 5
    model = make_model(BEAR, None, warmup_steps=warmup, alpha_learning_rate=1e-2)
    writer = record_logs(model)
    model.learn(2 * warmup, log_interval=1)
    actor_loss = writer.series("train/actor_loss")
    mmd = writer.series("train/mmd")
    alpha = writer.series("train/alpha")
    assert len(actor_loss) == 2 * warmup
    np.testing.assert_allclose(actor_loss[:warmup], (alpha * mmd)[:warmup], rtol=1e-5)
    # After the warm-up the Q term enters: the loss is no longer alpha * MMD.
    assert np.all(np.abs(actor_loss[warmup:] - (alpha * mmd)[warmup:]) > 1e-4)
    # The dual step moved alpha (its own learning rate), so the test above did not rely on alpha == 1.
    assert not np.allclose(alpha, 1.0)


@pytest.mark.parametrize("reset", [True, False], ids=["reset", "continue"])
def test_second_learn_starts_at_the_right_learning_rate(reset):
    initial = 1e-3
    model = make_model(CBEAR, None, pairing="policy", learning_rate=lambda progress: initial * progress)
    rates: list[float] = []
    train_step = model._train_step

    def spy(batch, indices):
        rates.append(model.policy.critic.optimizer.param_groups[0]["lr"])
        return train_step(batch, indices)

    model._train_step = spy
    model.learn(10)
    model.learn(10, reset_num_timesteps=reset)
    assert rates[0] == pytest.approx(initial)
    # The first step of the second run: progress 1 (a fresh run) or 1 - 10/20 (continuing to 20 steps).
    assert rates[10] == pytest.approx(initial if reset else initial * 0.5)
