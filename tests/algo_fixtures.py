"""Shared helpers of the algorithm tests: tiny Pendulum-shaped datasets, small models, log capture, env wrappers.

Import what a test module needs; the one-thread autouse fixture lives in ``tests/conftest.py``.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_cbear import BEAR, CBEAR, HybridBEAR, OfflineDataset
from tests.data_fixtures import PENDULUM_ID, pendulum_arrays

ALGOS = (CBEAR, BEAR, HybridBEAR)
ALGO_IDS = tuple(cls.__name__ for cls in ALGOS)

# Small networks everywhere: every algorithm accepts all three (unused ones are ignored by the policy).
SMALL_POLICY_KWARGS: dict[str, Any] = dict(net_arch=[32, 32], classifier_net_arch=[32, 32, 16], vae_net_arch=[32, 32])



@functools.lru_cache(maxsize=8)
def _pendulum_arrays(n_episodes: int, steps: int, seed: int) -> dict[str, np.ndarray]:
    return pendulum_arrays(n_episodes, steps, seed)


def pendulum_dataset(n_episodes: int = 4, steps: int = 50, seed: int = 0, env_id: bool = True) -> OfflineDataset:
    """Real Pendulum-v1 random-action transitions (``n_episodes * steps`` rows), every episode ending in a timeout.

    :param env_id: record ``env_id`` in the metadata (so ``infer_spaces`` returns Pendulum's exact spaces)
    """
    arrays = {k: v.copy() for k, v in _pendulum_arrays(n_episodes, steps, seed).items()}
    metadata = {"env_id": PENDULUM_ID} if env_id else None
    return OfflineDataset.from_arrays(**arrays, metadata=metadata, source="pendulum-tiny")


def small_kwargs(**overrides: Any) -> dict[str, Any]:
    """Constructor arguments of a small, fast model (batch 32, 32-wide nets), with ``overrides`` applied."""
    kwargs: dict[str, Any] = dict(batch_size=32, policy_kwargs=dict(SMALL_POLICY_KWARGS), seed=0, device="cpu")
    policy_kwargs = overrides.pop("policy_kwargs", None)
    if policy_kwargs:
        kwargs["policy_kwargs"].update(policy_kwargs)
    kwargs.update(overrides)
    return kwargs


def make_model(algo, env=None, dataset: Any = "default", **overrides: Any):
    """``algo("MlpPolicy", env, dataset=...)`` with small nets; ``dataset="default"`` is :func:`pendulum_dataset`.

    The one model factory of the tests (the reliability tests included); ``dataset=None`` builds a model without data.
    """
    if isinstance(dataset, str) and dataset == "default":
        dataset = pendulum_dataset()
    return algo("MlpPolicy", env, dataset=dataset, **small_kwargs(**overrides))


class StepCountingWrapper(gym.Wrapper):
    """Counts ``step()`` calls, so a test can assert that training never touched the env."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        self.n_steps += 1
        return super().step(action)


def counting_pendulum(max_episode_steps: int | None = None) -> StepCountingWrapper:
    env = gym.make(PENDULUM_ID, max_episode_steps=max_episode_steps) if max_episode_steps else gym.make(PENDULUM_ID)
    return StepCountingWrapper(env)


class CountingCallback(BaseCallback):
    """Counts ``on_step`` calls and records ``model.num_timesteps`` at each."""

    def __init__(self) -> None:
        super().__init__()
        self.seen_timesteps: list[int] = []

    def _on_step(self) -> bool:
        self.seen_timesteps.append(self.model.num_timesteps)
        return True


class RecordingWriter(KVWriter):
    """An SB3 logger output that keeps every dump as a dict (key → value), in order."""

    def __init__(self) -> None:
        self.dumps: list[dict[str, Any]] = []

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.dumps.append({**key_values, "_step": step})

    def close(self) -> None:
        pass

    def series(self, key: str) -> np.ndarray:
        """The values of ``key`` over the dumps that contain it."""
        return np.array([d[key] for d in self.dumps if key in d], dtype=np.float64)


def record_logs(model) -> RecordingWriter:
    """Route ``model``'s SB3 logger to a :class:`RecordingWriter` (as ``set_logger`` does for any output)."""
    writer = RecordingWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    return writer


def policy_state(model) -> dict[str, th.Tensor]:
    """A detached copy of every tensor of the policy (weights and observation statistics)."""
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def states_equal(a: dict[str, th.Tensor], b: dict[str, th.Tensor]) -> bool:
    return a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)


def optimizer_tensors(optimizer: th.optim.Optimizer) -> list[th.Tensor]:
    """Every tensor of an optimizer's state (Adam: step, exp_avg, exp_avg_sq per parameter), in a fixed order."""
    state = optimizer.state_dict()["state"]
    return [th.as_tensor(state[i][k]).clone() for i in sorted(state) for k in sorted(state[i])]
