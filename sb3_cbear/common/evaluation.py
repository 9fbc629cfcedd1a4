"""Policy evaluation with the D4RL-normalized score.

:func:`evaluate_policy` is Stable-Baselines3's ``evaluate_policy`` (same signature, same return values)
with two additions:

- before any episode is run it checks that the environment's observation and action spaces equal the
  model's, and raises a ``ValueError`` naming both spaces (the check SB3 makes in
  ``check_for_correct_spaces`` when an env is attached to a model);
- with ``return_normalized=True`` it also returns the normalized score
  ``100 * (R - R_random) / (R_expert - R_random)`` of the mean return, or ``None`` where no reference
  returns are known for the environment.

Reference returns (:func:`reference_returns_for`)
-------------------------------------------------
1. The D4RL table (``d4rl/infos.py``, ``REF_MIN_SCORE`` / ``REF_MAX_SCORE``) when the environment is one of
   halfcheetah, hopper or walker2d. The D4RL pair is preferred even when the dataset carries its own
   random/expert returns, so that scores on these locomotion tasks are on the scale every published
   D4RL result uses (a dataset's own expert return, e.g. from a locally trained SAC, would make the
   number incomparable with the literature).
2. Otherwise the dataset's metadata (``OfflineDataset.reference_returns()``, from its ``random_return``
   and ``expert_return`` entries).
3. Otherwise ``None``: there is no normalized score.

The environment is matched on its lowercase *base name*: every ``/``-separated part of the id is cut at
its first ``-`` and compared with the table, so ``"HalfCheetah-v5"``, ``"halfcheetah-medium-v2"`` (D4RL)
and ``"mujoco/halfcheetah/medium-v0"`` (Minari) all map to ``"halfcheetah"``.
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

#: D4RL reference returns ``(random, expert)`` per environment (d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE).
D4RL_REFERENCE_RETURNS: dict[str, tuple[float, float]] = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
}


def env_base_name(env_id: str | None) -> str | None:
    """The D4RL table key an environment id maps to, or ``None`` when it maps to none.

    Each ``/``-separated part of ``env_id`` is lowercased and cut at its first ``-``; the first part found
    in :data:`D4RL_REFERENCE_RETURNS` is returned. ``"HalfCheetah-v5"`` → ``"halfcheetah"``,
    ``"hopper-medium-v2"`` → ``"hopper"``, ``"mujoco/walker2d/medium-v0"`` → ``"walker2d"``,
    ``"Pendulum-v1"`` → ``None``.
    """
    if not env_id:
        return None
    for part in str(env_id).lower().split("/"):
        base = part.split("-", 1)[0].strip()
        if base in D4RL_REFERENCE_RETURNS:
            return base
    return None


def _dataset_reference_returns(dataset: Any) -> tuple[float, float] | None:
    if dataset is None:
        return None
    getter = getattr(dataset, "reference_returns", None)
    if getter is None:
        return None
    refs = getter() if callable(getter) else getter
    if refs is None:
        return None
    random_return, expert_return = refs
    if random_return is None or expert_return is None:
        return None
    return float(random_return), float(expert_return)


def reference_returns_for(env_id: str | None, dataset: Any = None) -> tuple[float, float] | None:
    """``(random_return, expert_return)`` used to normalize returns on ``env_id``, or ``None``.

    The D4RL table wins when ``env_id``'s base name is in it (see :func:`env_base_name`); otherwise the
    dataset's own ``reference_returns()`` (metadata ``random_return`` / ``expert_return``); otherwise
    ``None``. When ``env_id`` is ``None`` the dataset's ``env_id`` is used for the table look-up.
    """
    if env_id is None and dataset is not None:
        env_id = getattr(dataset, "env_id", None)
    base = env_base_name(env_id)
    if base is not None:
        return D4RL_REFERENCE_RETURNS[base]
    return _dataset_reference_returns(dataset)


def normalized_score(ret: float, env_id: str | None = None, dataset: Any = None) -> float | None:
    """D4RL-normalized score ``100 * (ret - random) / (expert - random)``, or ``None`` without usable references
    (none known, or the expert reference not above the random one).

    :param ret: an (undiscounted) episode return, or the mean of several.
    :param env_id: environment id, matched against the D4RL table (see :func:`reference_returns_for`).
    :param dataset: an ``OfflineDataset`` whose metadata supplies references for other environments.
    """
    refs = reference_returns_for(env_id, dataset)
    if refs is None:
        return None
    return normalize_return(ret, *refs)


def normalize_return(ret: float, random_return: float, expert_return: float) -> float | None:
    """The normalized score formula, ``100 * (ret - random_return) / (expert_return - random_return)``; ``None``
    unless the expert reference is finitely above the random one.

    :param ret: an (undiscounted) episode return, or the mean of several
    :param random_return: the return that scores 0
    :param expert_return: the return that scores 100
    """
    span = float(expert_return) - float(random_return)
    if not np.isfinite(span) or span <= 0.0:
        return None  # reversed references (an "expert" below "random") would give scores such as 204: no score
    return float(100.0 * (float(ret) - float(random_return)) / span)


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
