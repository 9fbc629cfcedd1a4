"""OfflineReplayBuffer (SB3 semantics, scaling, normalization, pickling) and NeighborIndex (vs brute force)."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_cbear.data import (
    NeighborIndex,
    OfflineDataset,
    OfflineReplayBuffer,
    SpaceMismatchError,
    scale_actions,
)
from tests.data_fixtures import make_episodes, pendulum_arrays


@pytest.fixture(scope="module")
def pendulum() -> gym.Env:
    env = gym.make("Pendulum-v1")
    yield env
    env.close()


@pytest.fixture(scope="module")
def pendulum_dataset() -> OfflineDataset:
    arrays = pendulum_arrays(n_episodes=4, steps=25)
    arrays["terminals"][10] = True  # a terminal row mid-episode, to check done semantics
    return OfflineDataset.from_arrays(**arrays, metadata={"env_id": "Pendulum-v1"})


def test_buffer_layout(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    buffer = OfflineReplayBuffer.from_dataset(pendulum_dataset, pendulum.observation_space, pendulum.action_space)
    n = len(pendulum_dataset)
    assert isinstance(buffer, ReplayBuffer)
    assert buffer.buffer_size == n and buffer.size() == n and buffer.full and buffer.pos == 0
    assert buffer.n_envs == 1 and buffer.handle_timeout_termination and not buffer.optimize_memory_usage
    assert buffer.observations.shape == (n, 1, 3) and buffer.actions.shape == (n, 1, 1)
    assert buffer.rewards.shape == buffer.dones.shape == buffer.timeouts.shape == (n, 1)
    assert buffer.observations.dtype == np.float32  # not the space's float64 for MuJoCo-like spaces


def test_timeout_rows_bootstrap_terminal_rows_do_not(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    buffer = OfflineReplayBuffer.from_dataset(pendulum_dataset, pendulum.observation_space, pendulum.action_space)
    everything = buffer.get_samples(th.arange(len(pendulum_dataset)))
    dones = everything.dones[:, 0].numpy()
    assert dones[10] == 1.0  # terminal
    assert np.all(dones[pendulum_dataset.timeouts] == 0.0)  # timeouts bootstrap
    np.testing.assert_array_equal(dones, pendulum_dataset.terminals.astype(np.float32))
    # SB3's own sampling path (numpy RNG) gives the same done semantics.
    sb3 = ReplayBuffer._get_samples(buffer, np.arange(len(pendulum_dataset)))
    np.testing.assert_array_equal(sb3.dones[:, 0].numpy(), dones)
    np.testing.assert_array_equal(sb3.observations.numpy(), everything.observations.numpy())
    np.testing.assert_array_equal(sb3.actions.numpy(), everything.actions.numpy())


def test_sample_shapes_dtypes_and_reproducibility(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    buffer = OfflineReplayBuffer.from_dataset(pendulum_dataset, pendulum.observation_space, pendulum.action_space)
    th.manual_seed(0)
    a = buffer.sample(256)
    th.manual_seed(0)
    b = buffer.sample(256)
    for name, width in (("observations", 3), ("actions", 1), ("next_observations", 3), ("dones", 1), ("rewards", 1)):
        x = getattr(a, name)
        assert x.shape == (256, width) and x.dtype == th.float32, name
        assert th.equal(x, getattr(b, name)), name
    th.manual_seed(1)
    idx = buffer.sample_indices(64)
    assert idx.dtype == th.int64 and int(idx.min()) >= 0 and int(idx.max()) < len(pendulum_dataset)
    batch = buffer.get_samples(idx)
    np.testing.assert_array_equal(batch.rewards[:, 0].numpy(), pendulum_dataset.rewards[idx.numpy()])


def test_pendulum_actions_scaled_to_unit_box(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    buffer = OfflineReplayBuffer.from_dataset(pendulum_dataset, pendulum.observation_space, pendulum.action_space)
    np.testing.assert_allclose(buffer.actions[:, 0], pendulum_dataset.actions / 2.0, atol=1e-7)
    assert np.abs(buffer.actions).max() <= 1.0


def test_asymmetric_action_box() -> None:
    low, high = np.array([0.0, -1.0], np.float32), np.array([3.0, 5.0], np.float32)
    actions = np.array([[0.0, -1.0], [3.0, 5.0], [1.5, 2.0], [0.75, 0.5]], np.float32)
    np.testing.assert_allclose(scale_actions(actions, low, high), [[-1, -1], [1, 1], [0, 0], [-0.5, -0.5]], atol=1e-6)
    arrays = make_episodes(act_dim=2)
    rng = np.random.default_rng(0)
    arrays["actions"] = (low + rng.uniform(size=arrays["actions"].shape) * (high - low)).astype(np.float32)
    ds = OfflineDataset.from_arrays(**arrays)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
    act_space = gym.spaces.Box(low, high)
    buffer = OfflineReplayBuffer.from_dataset(ds, obs_space, act_space)
    scaled = buffer.actions[:, 0]
    assert scaled.min() >= -1.0 and scaled.max() <= 1.0
    # Unscaling the buffer's actions gives back the env-unit actions.
    np.testing.assert_allclose(low + (scaled + 1.0) * 0.5 * (high - low), ds.actions, atol=1e-5)


def test_observations_z_scored(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    mean, std = pendulum_dataset.observation_mean_std()
    np.testing.assert_allclose(mean, pendulum_dataset.observations.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(std, np.maximum(pendulum_dataset.observations.std(axis=0), 1e-3), rtol=1e-5)
    buffer = OfflineReplayBuffer.from_dataset(
        pendulum_dataset, pendulum.observation_space, pendulum.action_space, obs_mean=mean, obs_std=std
    )
    np.testing.assert_allclose(buffer.observations[:, 0], (pendulum_dataset.observations - mean) / std, atol=1e-5)
    np.testing.assert_allclose(
        buffer.next_observations[:, 0], (pendulum_dataset.next_observations - mean) / std, atol=1e-5
    )
    assert pendulum_dataset.observations.std(axis=0).min() > 0  # the dataset itself was not modified
    np.testing.assert_allclose(buffer.observations[:, 0].mean(axis=0), 0.0, atol=1e-4)


def test_constant_dimension_std_is_floored() -> None:
    arrays = make_episodes()
    arrays["observations"][:, 2] = 5.0
    _, std = OfflineDataset.from_arrays(**arrays).observation_mean_std(min_std=1e-3)
    assert std[2] == pytest.approx(1e-3)


def test_space_mismatch_at_buffer_build(pendulum_dataset: OfflineDataset) -> None:
    with pytest.raises(SpaceMismatchError, match=r"\(N, 3\).*\(17,\)"):
        OfflineReplayBuffer.from_dataset(
            pendulum_dataset, gym.spaces.Box(-np.inf, np.inf, (17,)), gym.spaces.Box(-1, 1, (1,))
        )


def test_buffer_is_read_only(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    buffer = OfflineReplayBuffer.from_dataset(pendulum_dataset, pendulum.observation_space, pendulum.action_space)
    with pytest.raises(RuntimeError, match="read-only"):
        buffer.add(None, None, None, None, None, [])


def test_pickle_drops_tensor_views(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    mean, std = pendulum_dataset.observation_mean_std()
    buffer = OfflineReplayBuffer.from_dataset(
        pendulum_dataset, pendulum.observation_space, pendulum.action_space, obs_mean=mean, obs_std=std
    )
    blob = pickle.dumps(buffer)
    array_bytes = sum(a.nbytes for a in (buffer.observations, buffer.next_observations, buffer.actions,
                                         buffer.rewards, buffer.dones, buffer.timeouts))
    assert len(blob) < 1.3 * array_bytes + 20_000  # no second copy of the data in tensor form
    restored = pickle.loads(blob)
    th.manual_seed(3)
    a = buffer.sample(32)
    th.manual_seed(3)
    b = restored.sample(32)
    assert all(th.equal(x, y) for x, y in zip(a[:5], b[:5], strict=True))


# ------------------------------------------------------------------ NeighborIndex
def brute_force_neighbors(x: np.ndarray, epsilon: float) -> list[np.ndarray]:
    dist = np.sqrt(((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    return [np.flatnonzero(row <= epsilon) for row in dist], dist


@pytest.fixture(scope="module")
def clustered() -> np.ndarray:
    """Small clusters (so neighbors exist), isolated points, and exact duplicates."""
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 4))
    x = centres[rng.integers(0, 40, size=400)] + rng.normal(scale=0.004, size=(400, 4))
    x[10] = x[11] = 100.0  # an exact duplicate pair, far from everything else
    x[20:30] = -100.0  # ten identical states, far from everything else
    x = np.concatenate([x, rng.normal(size=(50, 4)) * 10])  # isolated rows
    return x.astype(np.float32)


def test_neighbor_index_matches_brute_force(clustered: np.ndarray) -> None:
    epsilon, k = 0.01, 8
    index = NeighborIndex(clustered, epsilon=epsilon, max_neighbors=k)
    truth, dist = brute_force_neighbors(clustered, epsilon)
    neighbors, counts = index.neighbors.numpy(), index.counts.numpy()
    assert neighbors.shape == (len(clustered), k) and neighbors.dtype == np.int64
    for i, expected in enumerate(truth):
        got = neighbors[i, : counts[i]]
        assert counts[i] == min(len(expected), k), i
        assert np.all(neighbors[i, counts[i] :] == -1)
        assert i not in got
        if len(expected) <= k:
            assert set(got) == set(expected), i
        else:  # truncated to the k nearest
            assert dist[i, got].max() <= np.sort(dist[i, expected])[k - 1] + 1e-9
    assert index.coverage == pytest.approx(np.mean([len(t) > 0 for t in truth]))
    assert 0 < index.coverage < 1
    assert index.epsilon == epsilon and index.max_neighbors == k


def test_exact_duplicates_are_partners(clustered: np.ndarray) -> None:
    index = NeighborIndex(clustered, epsilon=0.01, max_neighbors=16)
    th.manual_seed(0)
    assert int(index.partners(th.tensor([10]))[0]) == 11
    assert int(index.partners(th.tensor([11]))[0]) == 10
    for row in range(20, 30):
        assert set(index.neighbors[row, : index.counts[row]].tolist()) >= set(range(20, 30)) - {row}


def test_partners_within_epsilon_uniform_and_seeded(clustered: np.ndarray) -> None:
    epsilon = 0.01
    index = NeighborIndex(clustered, epsilon=epsilon, max_neighbors=16)
    indices = th.arange(len(clustered)).repeat(50)
    th.manual_seed(7)
    partners = index.partners(indices)
    th.manual_seed(7)
    assert th.equal(partners, index.partners(indices))
    has = partners >= 0
    assert th.equal(has, index.counts[indices] > 0)  # -1 exactly for rows without neighbors
    i, p = indices[has].numpy(), partners[has].numpy()
    assert np.all(i != p)
    distance = np.linalg.norm(clustered[i].astype(np.float64) - clustered[p], axis=1)
    assert distance.max() <= epsilon + 1e-6
    # Rows 20..29 each have 9 identical partners: every one of them gets drawn.
    drawn = partners[indices == 20].numpy()
    assert set(drawn) == set(range(21, 30))


def test_partners_of_a_buffer_batch(pendulum: gym.Env, pendulum_dataset: OfflineDataset) -> None:
    mean, std = pendulum_dataset.observation_mean_std()
    buffer = OfflineReplayBuffer.from_dataset(
        pendulum_dataset, pendulum.observation_space, pendulum.action_space, obs_mean=mean, obs_std=std
    )
    index = NeighborIndex(buffer.observations[:, 0], epsilon=0.5)
    idx = buffer.sample_indices(128)
    partners = index.partners(idx)
    assert partners.shape == (128,) and partners.dtype == th.int64
    ok = partners >= 0
    if ok.any():
        a = buffer.get_samples(idx[ok]).observations
        b = buffer.get_samples(partners[ok]).observations
        assert th.linalg.norm(a - b, dim=1).max() <= 0.5 + 1e-5


def test_shared_neighbor_index_is_built_once_per_rows_and_settings(clustered: np.ndarray) -> None:
    import gc

    first = NeighborIndex.shared(clustered, epsilon=0.5, max_neighbors=4)
    assert NeighborIndex.shared(clustered.copy(), epsilon=0.5, max_neighbors=4) is first  # same rows, same answer
    assert NeighborIndex.shared(clustered, epsilon=0.25, max_neighbors=4) is not first
    assert NeighborIndex.shared(clustered, epsilon=0.5, max_neighbors=3) is not first
    moved = clustered.copy()
    moved[0, 0] += 1e-3
    assert NeighborIndex.shared(moved, epsilon=0.5, max_neighbors=4) is not first
    fresh = NeighborIndex(clustered, epsilon=0.5, max_neighbors=4)
    assert th.equal(first.neighbors, fresh.neighbors) and th.equal(first.counts, fresh.counts)
    # nothing keeps an index alive but the models that use it
    import weakref

    from sb3_cbear.data import buffer as buffer_module

    alive = weakref.ref(first)
    gc.collect()  # indexes of earlier tests' models that are garbage already leave the cache now, not below
    cached = len(buffer_module._SHARED_INDEXES)
    del first
    gc.collect()
    assert alive() is None and len(buffer_module._SHARED_INDEXES) == cached - 1
