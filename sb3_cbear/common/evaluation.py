"""Policy evaluation with the D4RL-normalized score.

:func:`evaluate_policy` is Stable-Baselines3's ``evaluate_policy`` (same signature, same return values)
with two additions:

- before any episode is run it checks that the environment's observation and action spaces equal the
  model's, and raises a ``ValueError`` naming both spaces (the check SB3 makes in
  ``check_for_correct_spaces`` when an env is attached to a model);
- with ``return_normalized=True`` it also returns the normalized score
  ``100 * (R - R_random) / (R_expert - R_random)`` of the mean return, or ``None`` where no reference
  returns are known for the environment.

Reference returns and the score formula (:func:`reference_returns_for`, :func:`normalized_score`,
:func:`normalize_return`) live in :mod:`sb3_cbear.data.scores`, below both a dataset's summary and this module,
and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.env_util import is_wrapped
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv

from sb3_cbear.data.scores import (
    D4RL_REFERENCE_RETURNS,
    env_base_name,
    normalize_return,
    normalized_score,
    reference_returns_for,
)

__all__ = [
    "D4RL_REFERENCE_RETURNS",
    "check_env_spaces",
    "env_base_name",
    "evaluate_policy",
    "model_normalized_score",
    "normalize_return",
    "normalized_score",
    "reference_returns_for",
]


def _env_id_of(env: gym.Env | VecEnv) -> str | None:
    """The gymnasium id of ``env`` (first sub-env of a VecEnv), or ``None`` if it has no spec."""
    spec = None
    if isinstance(env, VecEnv):
        try:
            spec = env.get_attr("spec", indices=0)[0]
        except Exception:  # pragma: no cover - exotic VecEnv without the attribute
            spec = None
    else:
        spec = getattr(env, "spec", None)
        if spec is None and hasattr(env, "unwrapped"):
            spec = getattr(env.unwrapped, "spec", None)
    return getattr(spec, "id", None)


def check_env_spaces(model: Any, env: gym.Env | VecEnv) -> None:
    """Raise ``ValueError`` naming both spaces when ``env``'s spaces differ from ``model``'s.

    Objects without ``observation_space`` / ``action_space`` (any ``predict``-able object SB3 accepts)
    are not checked.
    """
    model_obs = getattr(model, "observation_space", None)
    model_act = getattr(model, "action_space", None)
    if model_obs is not None and model_obs != env.observation_space:
        raise ValueError(
            f"Observation spaces do not match: the model's is {model_obs}, the env's is {env.observation_space}"
        )
    if model_act is not None and model_act != env.action_space:
        raise ValueError(f"Action spaces do not match: the model's is {model_act}, the env's is {env.action_space}")


def evaluate_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    render: bool = False,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    reward_threshold: float | None = None,
    return_episode_rewards: bool = False,
    warn: bool = True,
    return_normalized: bool = False,
) -> tuple[float, float] | tuple[list[float], list[int]] | tuple[Any, Any, float | None]:
    """Stable-Baselines3's ``evaluate_policy`` with a space check and the D4RL-normalized score.

    All arguments but ``return_normalized`` are SB3's and mean the same; the return values are SB3's:
    ``(mean_reward, std_reward)``, or ``(episode_rewards, episode_lengths)`` with
    ``return_episode_rewards=True``.

    :param return_normalized: also return the normalized score of the mean episode return as a third
        element (``None`` where no reference returns are known). The references come from
        :func:`reference_returns_for` with the model's dataset (``model.dataset``, when present) and the
        dataset's ``env_id``, falling back to the evaluation env's gymnasium id.
    :raises ValueError: when ``env``'s observation or action space differs from the model's.
    """
    check_env_spaces(model, env)
    if isinstance(env, gym.Env) and not is_wrapped(env, Monitor):
        # SB3 warns that episode returns may be altered by wrappers unless a Monitor records them; a bare
        # gym.make(...) env (as in the quickstart) gets one here, so the returns are the unwrapped episode sums.
        env = Monitor(env)
    # SB3's own evaluate_policy, every argument forwarded as given
    result = sb3_evaluate_policy(model, env, n_eval_episodes=n_eval_episodes, deterministic=deterministic, render=render,
                                 callback=callback, reward_threshold=reward_threshold,
                                 return_episode_rewards=return_episode_rewards, warn=warn)
    if not return_normalized:
        return result
    first, second = result
    mean_return = float(np.mean(first)) if return_episode_rewards else float(first)
    return first, second, model_normalized_score(model, mean_return, env)


class _SavedReferences:
    """Stands in for a dataset with the reference returns a saved model carries."""

    def __init__(self, references: tuple[float, float], env_id: str | None) -> None:
        self._references, self.env_id = references, env_id

    def reference_returns(self) -> tuple[float, float]:
        return self._references


def model_normalized_score(model: Any, ret: float, env: gym.Env | VecEnv | None = None) -> float | None:
    """Normalized score of ``ret`` for ``model`` (``None`` without reference returns).

    The D4RL table is looked up with the model's dataset ``env_id`` first, then with ``env``'s gymnasium
    id (a loaded model has no dataset); without a table match the dataset's metadata references are used.
    """
    dataset = getattr(model, "dataset", None)
    if dataset is None and getattr(model, "dataset_reference_returns", None) is not None:
        # A loaded model has no dataset, but it saved the dataset's references and env id.
        dataset = _SavedReferences(model.dataset_reference_returns, getattr(model, "dataset_env_id", None))
    candidates = [getattr(dataset, "env_id", None) if dataset is not None else None]
    if env is not None:
        candidates.append(_env_id_of(env))
    for env_id in candidates:
        if env_base_name(env_id) is not None:
            return normalized_score(ret, env_id=env_id, dataset=dataset)
    return normalized_score(ret, env_id=candidates[0], dataset=dataset)
