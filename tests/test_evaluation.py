"""sb3_cbear.common.evaluation: D4RL reference returns, normalized score and the evaluate_policy wrapper."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_cbear.common.evaluation import (
    D4RL_REFERENCE_RETURNS,
    env_base_name,
    evaluate_policy,
    model_normalized_score,
    normalized_score,
    reference_returns_for,
)


class _Dataset:
    """The part of OfflineDataset the evaluation helper reads."""

    def __init__(self, env_id=None, refs=None):
        self.metadata = {"env_id": env_id}
        self._refs = refs

    @property
    def env_id(self):
        return self.metadata["env_id"]

    def reference_returns(self):
        return self._refs


class _ConstantPolicy:
    """A predict()-able model with spaces, acting with a constant action."""

    def __init__(self, env, dataset=None, value=0.0):
        self.observation_space = env.observation_space
        self.action_space = env.action_space
        self.dataset = dataset
        self.value = value

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        n = len(obs)
        return np.full((n,) + self.action_space.shape, self.value, dtype=np.float32), None


def test_d4rl_table_values():
    assert D4RL_REFERENCE_RETURNS["halfcheetah"] == (-280.178953, 12135.0)
    assert D4RL_REFERENCE_RETURNS["hopper"] == (-20.272305, 3234.3)
    assert D4RL_REFERENCE_RETURNS["walker2d"] == (1.629008, 4592.3)


@pytest.mark.parametrize(
    "env_id, base",
    [
        ("HalfCheetah-v5", "halfcheetah"),
        ("halfcheetah-medium-v2", "halfcheetah"),
        ("Hopper-v4", "hopper"),
        ("walker2d-medium-replay-v2", "walker2d"),
        ("mujoco/walker2d/medium-v0", "walker2d"),
        ("Walker2d-v5", "walker2d"),
        ("Pendulum-v1", None),
        ("", None),
        (None, None),
    ],
)
def test_env_base_name(env_id, base):
    assert env_base_name(env_id) == base


def test_normalized_score_arithmetic():
    for name, (low, high) in D4RL_REFERENCE_RETURNS.items():
        assert normalized_score(low, f"{name}-medium-v2") == pytest.approx(0.0)
        assert normalized_score(high, f"{name}-medium-v2") == pytest.approx(100.0)
        mid = 0.5 * (low + high)
        assert normalized_score(mid, name) == pytest.approx(50.0)
    # hand-computed: halfcheetah 4800 -> 100 * (4800 + 280.178953) / (12135 + 280.178953)
    assert normalized_score(4800.0, "HalfCheetah-v5") == pytest.approx(40.9195, abs=1e-3)
    assert normalized_score(1000.0, "Hopper-v5") == pytest.approx(100 * 1020.272305 / 3254.572305)
    assert normalized_score(3000.0, "Walker2d-v5") == pytest.approx(100 * (3000 - 1.629008) / (4592.3 - 1.629008))


def test_reference_returns_precedence():
    ds = _Dataset("Pendulum-v1", (-1500.0, -150.0))
    assert reference_returns_for("Pendulum-v1", ds) == (-1500.0, -150.0)
    assert reference_returns_for(None, ds) == (-1500.0, -150.0)
    assert normalized_score(-825.0, "Pendulum-v1", ds) == pytest.approx(50.0)
    # The D4RL table wins over the dataset's own references on the locomotion tasks.
    ds_hc = _Dataset("HalfCheetah-v5", (0.0, 1.0))
    assert reference_returns_for("HalfCheetah-v5", ds_hc) == D4RL_REFERENCE_RETURNS["halfcheetah"]
    assert reference_returns_for(None, ds_hc) == D4RL_REFERENCE_RETURNS["halfcheetah"]
    # Nothing known: no score.
    assert reference_returns_for("Pendulum-v1") is None
    assert normalized_score(-200.0, "Pendulum-v1") is None
    assert normalized_score(-200.0, "Pendulum-v1", _Dataset("Pendulum-v1", None)) is None
    # Degenerate references give no score rather than inf.
    assert normalized_score(1.0, "Pendulum-v1", _Dataset("Pendulum-v1", (2.0, 2.0))) is None
    # Reversed references (an "expert" below "random", issue 10: a short collect run) give no score, not 204.
    assert normalized_score(-300.0, "Pendulum-v1", _Dataset("Pendulum-v1", (-200.0, -1300.0))) is None


def test_summary_has_no_score_for_reversed_references():
    from tests.algo_fixtures import pendulum_dataset

    dataset = pendulum_dataset()
    dataset.metadata.update(random_return=-200.0, expert_return=-1300.0)
    summary = dataset.summary()
    assert "normalized score: n/a (the expert reference is not above the random one)" in summary
    assert "normalized score of the data" not in summary


def test_model_normalized_score_falls_back_to_env_id():
    env = gym.make("Pendulum-v1")
    assert model_normalized_score(SimpleNamespace(dataset=None), 1.0, env) is None
    ds = _Dataset(None, (-1500.0, -150.0))
    assert model_normalized_score(SimpleNamespace(dataset=ds), -150.0, env) == pytest.approx(100.0)
    # A dataset-less model (e.g. after load) evaluated on a D4RL env id gets the table.
    fake_env = SimpleNamespace(spec=SimpleNamespace(id="Hopper-v5"))
    assert model_normalized_score(SimpleNamespace(dataset=None), 3234.3, fake_env) == pytest.approx(100.0)


def test_evaluate_policy_matches_sb3():
    env = gym.make("Pendulum-v1")
    model = _ConstantPolicy(env)
    env.reset(seed=0)
    ours = evaluate_policy(model, env, n_eval_episodes=2, warn=False)
    env.reset(seed=0)
    theirs = sb3_evaluate_policy(model, env, n_eval_episodes=2, warn=False)
    assert isinstance(ours, tuple) and len(ours) == 2
    assert ours == pytest.approx(theirs)
    rewards, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True, warn=False)
    assert len(rewards) == 2 and lengths == [200, 200]


def test_evaluate_policy_return_normalized():
    env = gym.make("Pendulum-v1")
    model = _ConstantPolicy(env, dataset=_Dataset("Pendulum-v1", (-2000.0, 0.0)))
    mean, std, score = evaluate_policy(model, env, n_eval_episodes=2, warn=False, return_normalized=True)
    assert score == pytest.approx(100 * (mean + 2000.0) / 2000.0)
    rewards, lengths, score2 = evaluate_policy(
        model, DummyVecEnv([lambda: gym.make("Pendulum-v1")]), n_eval_episodes=2, warn=False,
        return_episode_rewards=True, return_normalized=True,
    )
    assert len(rewards) == 2 and score2 == pytest.approx(100 * (np.mean(rewards) + 2000.0) / 2000.0)
    model.dataset = None
    assert evaluate_policy(model, env, n_eval_episodes=1, warn=False, return_normalized=True)[2] is None


def test_evaluate_policy_space_mismatch():
    env = gym.make("Pendulum-v1")
    model = _ConstantPolicy(env)
    model.observation_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
    with pytest.raises(ValueError, match="Observation spaces do not match") as info:
        evaluate_policy(model, env, n_eval_episodes=1, warn=False)
    assert "(4,)" in str(info.value) and "(3,)" in str(info.value)

    model = _ConstantPolicy(env)
    model.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    with pytest.raises(ValueError, match="Action spaces do not match") as info:
        evaluate_policy(model, DummyVecEnv([lambda: gym.make("Pendulum-v1")]), n_eval_episodes=1)
    assert "(2,)" in str(info.value) and "(1,)" in str(info.value)


def test_evaluate_policy_with_a_model():
    from sb3_cbear import CBEAR, OfflineDataset

    rng = np.random.default_rng(0)
    n = 400
    obs = rng.normal(size=(n, 3)).astype(np.float32)
    dataset = OfflineDataset.from_arrays(
        obs,
        rng.uniform(-2, 2, size=(n, 1)).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        np.zeros(n, bool),
        timeouts=(np.arange(n) % 200 == 199),
        metadata={"env_id": "Pendulum-v1", "random_return": -1500.0, "expert_return": -150.0},
    )
    env = gym.make("Pendulum-v1")
    model = CBEAR("MlpPolicy", env, dataset=dataset, policy_kwargs=dict(net_arch=[16], classifier_net_arch=[16]))
    mean, std = evaluate_policy(model, env, n_eval_episodes=1, warn=False)
    mean2, std2, score = evaluate_policy(model, env, n_eval_episodes=1, warn=False, return_normalized=True)
    assert score == pytest.approx(100 * (mean2 + 1500.0) / 1350.0)
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        evaluate_policy(model, gym.make("MountainCarContinuous-v0"), n_eval_episodes=1, warn=False)


def test_score_names_live_in_the_data_layer_and_stay_importable_from_evaluation():
    import sb3_cbear
    from sb3_cbear.common import evaluation
    from sb3_cbear.data import scores

    for name in scores.__all__:
        assert getattr(evaluation, name) is getattr(scores, name), name
        assert name in evaluation.__all__, name
    assert sb3_cbear.normalized_score is scores.normalized_score


def test_a_dataset_summary_gives_the_normalized_score_of_its_data():
    from sb3_cbear.data import OfflineDataset
    from sb3_cbear.data.scores import normalize_return
    from tests.algo_fixtures import pendulum_dataset

    dataset = pendulum_dataset()
    columns = {name: getattr(dataset, name) for name in
               ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")}
    mean_return = float(dataset.episode_returns().mean())
    low, high = mean_return - 100.0, mean_return + 300.0
    with_refs = OfflineDataset.from_arrays(**columns, metadata={"random_return": low, "expert_return": high})
    assert normalize_return(mean_return, low, high) == pytest.approx(25.0)
    assert "normalized score of the data (mean episode return): 25.0" in with_refs.summary()
    reversed_refs = OfflineDataset.from_arrays(**columns, metadata={"random_return": high, "expert_return": low})
    assert "normalized score: n/a" in reversed_refs.summary()
