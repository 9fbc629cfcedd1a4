"""Normalized scores: ``100 * (R - R_random) / (R_expert - R_random)``, and the reference returns they use.

These are plain arithmetic on returns and a dataset's metadata, needed both by a dataset's own summary
(:meth:`~sb3_cbear.data.OfflineDataset.summary`) and by policy evaluation (:mod:`sb3_cbear.common.evaluation`,
which re-exports every name here), so they live in the data layer, which imports nothing above it. This module
imports nothing of the package.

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

from typing import Any

import numpy as np

__all__ = ["D4RL_REFERENCE_RETURNS", "env_base_name", "normalize_return", "normalized_score", "reference_returns_for"]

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
