"""Helpers that build tiny offline datasets (arrays, D4RL HDF5, npz, Minari) for the tests.

Importable from any test: ``from tests.data_fixtures import make_episodes, write_d4rl_hdf5, ...``.
Nothing here reads ``../shared``; everything is generated from a seed.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

PENDULUM_ID = "Pendulum-v1"


def make_episodes(
    lengths: tuple[int, ...] = (4, 3, 5),
    ends: tuple[str, ...] | None = None,
    obs_dim: int = 3,
    act_dim: int = 2,
    seed: int = 0,
    action_low: float = -1.0,
    action_high: float = 1.0,
) -> dict[str, np.ndarray]:
    """Consecutive episodes of random data in the D4RL layout, with consistent ``next_observations``.

    Each episode of length T has T + 1 observations; row t holds ``(obs[t], obs[t+1])``.

    :param lengths: steps per episode
    :param ends: per episode ``"terminal"``, ``"timeout"`` or ``"none"`` (no flag on its last row);
        default: all ``"timeout"`` but the first, which is ``"terminal"``
    :param obs_dim: observation width
    :param act_dim: action width
    :param seed: RNG seed
    :param action_low: lower bound of the uniform actions
    :param action_high: upper bound of the uniform actions
    :return: dict with observations, actions, rewards, next_observations, terminals, timeouts
    """
    rng = np.random.default_rng(seed)
    if ends is None:
        ends = ("terminal",) + ("timeout",) * (len(lengths) - 1)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "act", "rew", "term", "tout")}
    for length, end in zip(lengths, ends, strict=True):
        states = rng.normal(size=(length + 1, obs_dim)).astype(np.float32)
        term = np.zeros(length, bool)
        tout = np.zeros(length, bool)
        if end == "terminal":
            term[-1] = True
        elif end == "timeout":
            tout[-1] = True
        parts["obs"].append(states[:-1])
        parts["next"].append(states[1:])
        parts["act"].append(rng.uniform(action_low, action_high, size=(length, act_dim)).astype(np.float32))
        parts["rew"].append(rng.normal(size=length).astype(np.float32))
        parts["term"].append(term)
        parts["tout"].append(tout)
    return {
        "observations": np.concatenate(parts["obs"]),
        "actions": np.concatenate(parts["act"]),
        "rewards": np.concatenate(parts["rew"]),
        "next_observations": np.concatenate(parts["next"]),
        "terminals": np.concatenate(parts["term"]),
        "timeouts": np.concatenate(parts["tout"]),
    }


def write_d4rl_hdf5(
    path: str | os.PathLike, arrays: dict[str, np.ndarray], attrs: dict[str, Any] | None = None
) -> Path:
    """Write ``arrays`` (any subset of keys, any dtypes) as a raw D4RL-style HDF5 file with plain h5py.

    :param path: destination
    :param arrays: key → array
    :param attrs: file attributes
    :return: the path
    """
    import h5py

    with h5py.File(path, "w") as f:
        for key, arr in arrays.items():
            f.create_dataset(key, data=arr)
        for key, value in (attrs or {}).items():
            f.attrs[key] = value
    return Path(path)


def write_raw_npz(path: str | os.PathLike, arrays: dict[str, Any]) -> Path:
    """Write ``arrays`` with ``np.savez`` (object arrays allowed, to test the refusal).

    :param path: destination (``.npz``)
    :param arrays: key → array
    :return: the path
    """
    np.savez(path, **arrays)
    return Path(path)


def pendulum_episodes(n_episodes: int = 3, steps: int = 20, seed: int = 0) -> list[dict[str, np.ndarray]]:
    """Real Pendulum-v1 rollouts with uniform random actions, one dict per episode.

    Each dict holds ``observations`` (steps + 1 rows), ``actions``, ``rewards``, ``terminations``,
    ``truncations``; the last step of every episode is marked truncated (a time limit).

    :param n_episodes: number of episodes
    :param steps: steps per episode
    :param seed: seed of the env and of the action space
    :return: the episodes
    """
    import gymnasium as gym

    env = gym.make(PENDULUM_ID)
    env.action_space.seed(seed)
    episodes = []
    for e in range(n_episodes):
        obs, _ = env.reset(seed=seed + e)
        observations, actions, rewards = [obs], [], []
        for _ in range(steps):
            action = env.action_space.sample()
            obs, reward, _, _, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
        truncations = np.zeros(steps, bool)
        truncations[-1] = True
        episodes.append(
            {
                "observations": np.asarray(observations, np.float32),
                "actions": np.asarray(actions, np.float32),
                "rewards": np.asarray(rewards, np.float32),
                "terminations": np.zeros(steps, bool),
                "truncations": truncations,
            }
        )
    env.close()
    return episodes


def pendulum_arrays(n_episodes: int = 3, steps: int = 20, seed: int = 0) -> dict[str, np.ndarray]:
    """:func:`pendulum_episodes` flattened into the D4RL layout (arrays for ``OfflineDataset.from_arrays``)."""
    episodes = pendulum_episodes(n_episodes, steps, seed)
    return {
        "observations": np.concatenate([e["observations"][:-1] for e in episodes]),
        "actions": np.concatenate([e["actions"] for e in episodes]),
        "rewards": np.concatenate([e["rewards"] for e in episodes]),
        "next_observations": np.concatenate([e["observations"][1:] for e in episodes]),
        "terminals": np.concatenate([e["terminations"] for e in episodes]),
        "timeouts": np.concatenate([e["truncations"] for e in episodes]),
    }


def make_minari_dataset(
    dataset_id: str = "sb3cbear/pendulum/tiny-v0", n_episodes: int = 3, steps: int = 20, seed: int = 0
) -> list[dict[str, np.ndarray]]:
    """Create a Minari dataset with minari itself (no jax: ``create_dataset_from_buffers``).

    The caller must point ``MINARI_DATASETS_PATH`` at a temporary folder first (``monkeypatch.setenv``).

    :param dataset_id: the Minari id to create
    :param n_episodes: episodes
    :param steps: steps per episode
    :param seed: rollout seed
    :return: the episodes written (as :func:`pendulum_episodes` returns them)
    """
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    episodes = pendulum_episodes(n_episodes, steps, seed)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=e["observations"],
            actions=e["actions"],
            rewards=list(e["rewards"]),
            terminations=list(e["terminations"]),
            truncations=list(e["truncations"]),
        )
        for i, e in enumerate(episodes)
    ]
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=PENDULUM_ID,
        algorithm_name="random",
        author="sb3-cbear tests",
        author_email="tests@example.invalid",
        code_permalink="https://example.invalid/sb3-cbear",
        ref_min_score=-1500.0,
        ref_max_score=-100.0,
        description="tiny Pendulum-v1 random-action dataset for the sb3-cbear tests",
        eval_env=PENDULUM_ID,
    )
    return episodes
