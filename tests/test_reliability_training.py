"""Rows 18, 19 and 22 of reliability-tests.md: evaluation on an env with other spaces, seeded reproducibility, and the
divergence guard (issue 3 §5).

Row 19 is also tested for every algorithm and option in ``tests/test_deterministic.py`` (parameters and actions);
here the per-step losses are compared too.
"""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from sb3_cbear import CBEAR, DivergenceError, OfflineDataset, evaluate_policy
from sb3_cbear.data.validation import Columns
from tests.algo_fixtures import ALGOS, make_model, pendulum_dataset
from tests.fuzz_helpers import assert_same_state, state_of
from tests.test_reliability_data import _Recorder


# ---------------------------------------------------------------------------------------------- row 18
def test_evaluate_and_load_with_an_env_of_other_spaces(tmp_path: Path) -> None:
    model = make_model(CBEAR, gym.make("Pendulum-v1"))
    model.learn(2)
    model.save(tmp_path / "m.zip")
    loaded = CBEAR.load(tmp_path / "m.zip")
    other = gym.make("MountainCarContinuous-v0")
    with pytest.raises(ValueError) as info:
        evaluate_policy(loaded, other, n_eval_episodes=1)
    message = str(info.value)
    assert str(loaded.observation_space) in message and str(other.observation_space) in message, message
    with pytest.raises(ValueError, match="Observation spaces do not match"):
        CBEAR.load(tmp_path / "m.zip", env=other)
    # Same shapes, other bounds: still refused, both action spaces named.
    wide = gym.wrappers.RescaleAction(gym.make("Pendulum-v1"), np.float32(-1.0), np.float32(1.0))
    with pytest.raises(ValueError) as info:
        evaluate_policy(loaded, wide, n_eval_episodes=1)
    assert str(loaded.action_space) in str(info.value) and str(wide.action_space) in str(info.value)


# ---------------------------------------------------------------------------------------------- row 19
@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_two_seeded_runs_are_identical(algo) -> None:
    runs = []
    for _ in range(2):
        model = make_model(algo, gym.make("Pendulum-v1"), seed=7)
        recorder = _Recorder(model)
        model.learn(15)
        obs = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
        runs.append((recorder.values, state_of(model), model.predict(obs, deterministic=True)[0]))
    (losses_a, state_a, act_a), (losses_b, state_b, act_b) = runs
    assert losses_a == losses_b and len(losses_a) == 15
    assert_same_state(state_a, state_b)
    np.testing.assert_array_equal(act_a, act_b)


# ---------------------------------------------------------------------------------------------- row 22
def _poisoned(value: float) -> OfflineDataset:
    """The tiny dataset with every reward replaced by ``value``, bypassing the validation at the door."""
    good = pendulum_dataset()
    return OfflineDataset._trusted(Columns(
        good.observations, good.actions, np.full_like(good.rewards, value), good.terminals, good.timeouts,
        good.next_observations, dict(good.metadata), "poisoned",
    ))


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
@pytest.mark.parametrize("value", [np.nan, np.inf], ids=["nan", "inf"])
def test_non_finite_loss_stops_training_naming_algorithm_step_and_loss(algo, value: float) -> None:
    model = make_model(algo, gym.make("Pendulum-v1"))
    model.learn(7, log_interval=5)  # healthy steps 1..7
    model.load_dataset(_poisoned(value))  # validation switched off: the dataset was built with _trusted
    with pytest.raises(DivergenceError) as info:
        model.learn(20, reset_num_timesteps=False, log_interval=5)
    message = str(info.value)
    assert message.startswith(f"{algo.__name__}:"), message
    assert "critic_loss" in message, message
    # The first poisoned step is gradient step 8; the guard looks at log intervals (step 10) and stops there.
    assert re.search(r"at gradient step 8\b", message), message
    assert model.num_timesteps == 10


def test_divergence_detected_at_the_end_of_learn_without_a_log_interval() -> None:
    model = make_model(CBEAR, gym.make("Pendulum-v1"), dataset=_poisoned(np.nan))
    with pytest.raises(DivergenceError, match=r"CBEAR: .*critic_loss.* at gradient step 1\b"):
        model.learn(3, log_interval=0)
