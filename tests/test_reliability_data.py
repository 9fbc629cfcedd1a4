"""Rows 1-14 of reliability-tests.md: what the data engineer's tests already cover, and the checks added here.

Covered in ``tests/test_data_validation.py`` / ``tests/test_data_formats.py`` / ``tests/test_data_buffer.py``:

====  ==========================================================================================================
row   test
====  ==========================================================================================================
1     test_missing_key_in_hdf5, test_missing_key_in_npz, test_missing_key_in_arrays, test_lengths_differ
2     test_observation_shape_differs_from_env, test_action_shape_differs_from_env, test_space_mismatch_at_buffer_build
3     test_missing_timeouts_is_fine_with_terminals, test_terminal_and_timeout_in_one_row_terminal_wins,
      test_no_episode_end_anywhere
4     test_next_observations_derived_inside_episodes_only, test_next_observations_single_row_timeout_episode_disappears
5     test_timeout_rows_bootstrap_terminal_rows_do_not
6     test_trailing_partial_episode_kept_as_truncated
7     test_minari_episode_with_wrong_observation_count
8     test_non_finite_values (NaN, inf, 1e30 in HDF5 files) — here: 1e30 rewards in npz, and through the algorithm
9     test_actions_outside_bounds_error_and_clip, test_actions_exactly_at_bounds_are_fine, test_asymmetric_action_box
      — here: actions at exactly ±1 give finite log-probs and finite losses; asymmetric bounds train; out-of-bounds
      data refused by the algorithm, or clipped with a warning
10    test_float64_and_int_arrays_are_cast — here: such data trains
11    test_header_larger_than_memory_refused_before_reading
12    test_hdf5_external_link_refused, test_hdf5_external_storage_refused, test_hdf5_virtual_dataset_refused
13    test_corrupt_files_raise_cleanly_in_a_subprocess; the fuzz suite in tests/test_reliability_fuzz.py
14    test_npz_object_array_refused
====  ==========================================================================================================
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_cbear import CBEAR, OfflineDataset
from sb3_cbear.data import ActionBoundsError, DatasetWarning, NonFiniteError, load_dataset
from tests.algo_fixtures import ALGOS, make_model
from tests.data_fixtures import make_episodes, pendulum_arrays, write_raw_npz


class _Recorder:
    """Collects the train-step statistics of every gradient step (finite checks need each, not the means)."""

    def __init__(self, model) -> None:
        self.values: list[dict[str, float]] = []
        original = model._accumulate

        def accumulate(stats):
            self.values.append({k: float(v) for k, v in stats.items()})
            original(stats)

        model._accumulate = accumulate

    def all_finite(self) -> bool:
        return all(np.isfinite(v) for step in self.values for v in step.values())


# ---------------------------------------------------------------------------------------------- row 8
def test_huge_reward_in_npz_names_file_key_and_index(tmp_path: Path) -> None:
    arrays = make_episodes()
    arrays["rewards"][6] = 1e30
    path = write_raw_npz(tmp_path / "huge.npz", arrays)
    with pytest.raises(NonFiniteError, match=r"huge\.npz: key 'rewards': value 1e\+30 at index 6"):
        load_dataset(path)


def test_algorithm_refuses_non_finite_data(tmp_path: Path) -> None:
    arrays = pendulum_arrays(2, 10)
    arrays["observations"][4, 2] = np.nan
    path = write_raw_npz(tmp_path / "nan.npz", arrays)
    with pytest.raises(NonFiniteError, match=r"nan\.npz: key 'observations': value nan at index 4, column 2"):
        CBEAR("MlpPolicy", gym.make("Pendulum-v1"), dataset=str(path))


# ---------------------------------------------------------------------------------------------- row 9
def test_log_prob_finite_when_the_actor_saturates() -> None:
    """Actions exactly at ±1 (tanh saturated in float32): the log-probability stays finite."""
    model = make_model(CBEAR)
    actor = model.policy.actor
    with th.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.zero_()
        actor.head.bias[0] = 60.0  # mean of dim 0 → tanh = +1 exactly
        if actor.action_dim > 1:
            actor.head.bias[1] = -60.0
    obs = th.zeros(8, 3)
    actions, _, log_prob = actor.sample(obs)
    assert th.all(actions.abs() == 1.0)
    assert th.isfinite(log_prob).all()
    actions_n, _, log_prob_n = actor.sample(obs, 4)
    assert th.isfinite(log_prob_n).all()


@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_dataset_actions_exactly_at_the_bounds_train_finite(algo) -> None:
    arrays = pendulum_arrays(3, 20)
    arrays["actions"] = np.where(arrays["actions"] >= 0, 2.0, -2.0).astype(np.float32)  # Pendulum's bounds: ±2
    data = OfflineDataset.from_arrays(**arrays, metadata={"env_id": "Pendulum-v1"})
    model = make_model(algo, gym.make("Pendulum-v1"), data)
    assert set(np.unique(model.ensure_replay_buffer().actions)) == {-1.0, 1.0}
    recorder = _Recorder(model)
    model.learn(20)  # would raise DivergenceError on a NaN/inf loss
    assert len(recorder.values) == 20 and recorder.all_finite()


def test_asymmetric_action_bounds_train() -> None:
    space = gym.spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([3.0, 1.0], np.float32))
    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    arrays = make_episodes(lengths=(20, 20))
    arrays["actions"] = np.stack(
        [np.linspace(-1.0, 3.0, 40), np.linspace(0.0, 1.0, 40)], axis=1
    ).astype(np.float32)  # both ends of both bounds included
    data = OfflineDataset.from_arrays(**arrays, action_space=space)

    class Env(gym.Env):
        observation_space, action_space = obs_space, space

    model = make_model(CBEAR, Env(), data)
    buffer = model.ensure_replay_buffer()
    assert buffer.actions.min() == -1.0 and buffer.actions.max() == 1.0
    recorder = _Recorder(model)
    model.learn(10)
    assert recorder.all_finite()
    action, _ = model.predict(np.zeros(3, np.float32), deterministic=True)
    assert space.contains(action.astype(np.float32))


def test_out_of_bounds_dataset_refused_or_clipped_with_a_warning() -> None:
    arrays = pendulum_arrays(2, 10)
    arrays["actions"][3, 0] = 2.5  # Pendulum's bound is 2
    data = OfflineDataset.from_arrays(**arrays, source="oob")
    env = gym.make("Pendulum-v1")
    with pytest.raises(ActionBoundsError, match=r"oob: key 'actions': 1 values outside.*index 3, column 0: 2\.5"):
        make_model(CBEAR, env, data)
    with pytest.warns(DatasetWarning, match="clipping"):
        model = make_model(CBEAR, env, data, clip_dataset_actions=True)
    model.learn(5)
    assert model.ensure_replay_buffer().actions.max() <= 1.0


# ---------------------------------------------------------------------------------------------- row 10
@pytest.mark.parametrize("algo", ALGOS, ids=lambda a: a.__name__)
def test_float64_and_integer_data_train(algo) -> None:
    arrays = pendulum_arrays(3, 20)
    arrays["observations"] = arrays["observations"].astype(np.float64)
    arrays["next_observations"] = arrays["next_observations"].astype(np.float64)
    arrays["actions"] = np.clip(np.rint(arrays["actions"]), -2, 2).astype(np.int64)
    arrays["rewards"] = np.rint(arrays["rewards"]).astype(np.int32)
    arrays["terminals"] = arrays["terminals"].astype(np.int8)
    arrays["timeouts"] = arrays["timeouts"].astype(np.float64)
    data = OfflineDataset.from_arrays(**arrays, metadata={"env_id": "Pendulum-v1"})
    model = make_model(algo, gym.make("Pendulum-v1"), data)
    buffer = model.ensure_replay_buffer()
    assert buffer.observations.dtype == buffer.actions.dtype == buffer.rewards.dtype == np.float32
    recorder = _Recorder(model)
    model.learn(10)
    assert recorder.all_finite()
