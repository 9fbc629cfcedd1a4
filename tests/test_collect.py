"""sb3_cbear.collect: recording semantics, random / SAC / saved-policy collection, D4RL and Minari output."""

import os

import numpy as np
import pytest

from sb3_cbear.collect import collect, episode_returns, record

PENDULUM_LEN = 200  # Pendulum-v1 time limit


def test_record_flags_and_shapes():
    arrays = record("Pendulum-v1", None, 450, epsilon=0.1, seed=0, progress_bar=False)
    assert arrays["observations"].shape == (450, 3)
    assert arrays["next_observations"].shape == (450, 3)
    assert arrays["actions"].shape == (450, 1)
    assert arrays["actions"].dtype == np.float32
    assert np.all(np.abs(arrays["actions"]) <= 2.0)  # env units, not [-1, 1]
    assert not arrays["terminals"].any()  # Pendulum never terminates
    ends = np.flatnonzero(arrays["timeouts"])
    # two full episodes cut by the time limit, and the last row forced to a timeout
    assert list(ends) == [PENDULUM_LEN - 1, 2 * PENDULUM_LEN - 1, 449]
    # within an episode next_obs[t] == obs[t+1]; across an episode end it is not
    np.testing.assert_array_equal(arrays["next_observations"][:-1][~arrays["timeouts"][:-1]],
                                  arrays["observations"][1:][~arrays["timeouts"][:-1]])
    rets = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
    assert len(rets) == 3
    np.testing.assert_allclose(rets.sum(), arrays["rewards"].astype(np.float64).sum(), rtol=1e-6)


def test_record_epsilon_one_ignores_policy():
    calls = []

    def act(obs):
        calls.append(1)
        return np.zeros(1)

    record("Pendulum-v1", act, 100, epsilon=1.0, seed=0, progress_bar=False)
    assert not calls
    record("Pendulum-v1", act, 100, epsilon=0.0, seed=0, progress_bar=False)
    assert len(calls) == 100


def test_record_terminal_rows_on_terminating_env():
    # MountainCarContinuous with a constant push right reaches the goal: the episode ends by termination
    arrays = record("MountainCarContinuous-v0", lambda o: np.array([1.0 if o[1] >= 0 else -1.0]), 600, epsilon=0.0,
                    seed=0, progress_bar=False)
    assert arrays["terminals"].any()
    assert not np.logical_and(arrays["terminals"], arrays["timeouts"]).any()
    assert arrays["terminals"][-1] or arrays["timeouts"][-1]


def test_record_bad_arguments():
    with pytest.raises(ValueError):
        record("Pendulum-v1", None, 0, progress_bar=False)
    with pytest.raises(ValueError):
        record("Pendulum-v1", None, 10, epsilon=1.5, progress_bar=False)


def test_collect_random_roundtrip(tmp_path):
    from sb3_cbear.data import load_dataset

    out = str(tmp_path / "pend-random.hdf5")
    md = collect("Pendulum-v1", policy="random", steps=450, epsilon=0.1, out=out, seed=3, progress_bar=False, verbose=0)
    assert os.path.isfile(out)
    ds = load_dataset(out)
    assert len(ds.observations) == 450
    assert ds.actions.shape == (450, 1)
    assert bool(ds.timeouts[-1])
    meta = ds.metadata
    assert meta["env_id"] == "Pendulum-v1"
    assert meta["policy"] == "random"
    assert float(meta["epsilon"]) == pytest.approx(0.1)
    assert int(meta["seed"]) == 3
    assert float(meta["dataset_episode_return_mean"]) == pytest.approx(md["dataset_episode_return_mean"])
    assert float(meta["random_return"]) < -500  # Pendulum random play is poor
    assert "command" in meta and "date" in meta and "sb3_cbear_version" in meta
    assert isinstance(ds.summary(), str)


def test_collect_sac_tiny(tmp_path):
    from sb3_cbear.data import load_dataset

    out = str(tmp_path / "pend-sac.hdf5")
    md = collect("Pendulum-v1", policy="sac", steps=300, sac_steps=160, eval_interval=80, eval_episodes=1, out=out,
                 seed=0, progress_bar=False, verbose=0)
    ds = load_dataset(out)
    assert len(ds.observations) == 300
    meta = ds.metadata
    assert int(meta["sac_steps"]) == 160
    assert int(meta["behavior_step"]) in (80, 160)
    assert list(meta["checkpoint_steps"]) == [80, 160]
    assert float(meta["expert_return"]) >= float(meta["behavior_eval_return"])
    assert md["out"] == out


def test_collect_from_saved_sac(tmp_path):
    import gymnasium as gym
    from stable_baselines3 import SAC

    from sb3_cbear.data import load_dataset

    model = SAC("MlpPolicy", gym.make("Pendulum-v1"), learning_starts=10, seed=0)
    model.learn(20)
    path = str(tmp_path / "sac.zip")
    model.save(path)
    out = str(tmp_path / "pend-saved.hdf5")
    collect("Pendulum-v1", policy=path, steps=200, out=out, eval_episodes=1, progress_bar=False, verbose=0)
    ds = load_dataset(out)
    assert len(ds.observations) == 200
    assert ds.metadata["policy"] == path


def test_collect_bad_inputs(tmp_path):
    with pytest.raises(FileNotFoundError):
        collect("Pendulum-v1", policy=str(tmp_path / "nope.zip"), steps=10, out=str(tmp_path / "x.hdf5"), verbose=0)
    with pytest.raises(ValueError):
        collect("NoSuchEnv-v0", policy="random", steps=10, out=str(tmp_path / "x.hdf5"), verbose=0)
    with pytest.raises(ValueError):
        collect("Pendulum-v1", policy="random", steps=10, format="csv", out=str(tmp_path / "x.csv"), verbose=0)


def test_collect_minari(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    pytest.importorskip("PIL")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    import minari

    dataset_id = "sb3cbear/pendulum-test-v0"
    collect("Pendulum-v1", policy="random", steps=450, out=dataset_id, format="minari", progress_bar=False, verbose=0)
    ds = minari.load_dataset(dataset_id)
    assert ds.total_steps == 450
    episodes = list(ds.iterate_episodes())
    assert len(episodes) == 3
    assert len(episodes[0].observations) == PENDULUM_LEN + 1
    assert episodes[-1].truncations[-1]


def test_record_episode_mix():
    mix = [(0.5, lambda o: np.array([2.0])), (0.5, lambda o: np.array([-2.0]))]
    arrays = record("Pendulum-v1", mix, 10 * PENDULUM_LEN, epsilon=0.0, seed=0, progress_bar=False)
    per_episode = arrays["actions"].reshape(10, PENDULUM_LEN)
    assert np.all(per_episode == per_episode[:, :1])  # one policy drives a whole episode
    assert set(per_episode[:, 0]) == {2.0, -2.0}
    with pytest.raises(ValueError):
        record("Pendulum-v1", [(0.7, mix[0][1])], 10, progress_bar=False)


def test_choose_medium():
    from sb3_cbear.collect import choose_medium

    # random -1000, best -100: target -370
    ckpts = [(1000, -1100.0), (2000, -400.0), (3000, -300.0), (4000, -100.0)]
    assert choose_medium(ckpts, -1000.0) == (1, None, None)
    # one jump: nothing in the 60-80% band
    jump = [(1000, -1100.0), (2000, -950.0), (3000, -130.0), (4000, -100.0)]
    assert choose_medium(jump, -1000.0) == (2, None, None)
    hi, lo, p = choose_medium(jump, -1000.0, medium_mix=True)
    assert (hi, lo) == (2, 1)
    assert p * -130.0 + (1 - p) * -950.0 == pytest.approx(-370.0)


def test_collect_sac_episode_mix(tmp_path, monkeypatch):
    import sb3_cbear.collect as collect_module
    from sb3_cbear.data import load_dataset

    monkeypatch.setattr(collect_module, "choose_medium", lambda ckpts, rand, medium_mix=False: (1, 0, 0.7))
    out = str(tmp_path / "mix.hdf5")
    collect("Pendulum-v1", policy="sac", steps=400, sac_steps=160, eval_interval=80, eval_episodes=1, out=out,
            medium_mix=True, progress_bar=False, verbose=0)
    meta = load_dataset(out).metadata
    assert meta["behavior"] == "episode mix"
    assert float(meta["mix_probability"]) == pytest.approx(0.7)
    assert int(meta["mix_high_step"]) == 160 and int(meta["mix_low_step"]) == 80
    expected = 0.7 * float(meta["mix_high_eval_return"]) + 0.3 * float(meta["mix_low_eval_return"])
    assert float(meta["behavior_eval_return"]) == pytest.approx(expected)
