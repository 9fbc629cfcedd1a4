"""Several seeds of one configuration: :func:`train_seeds` returns one trained model per seed.

Today the seeds are trained one after another, each exactly as a separate ``algo_class(..., seed=k).learn(n)`` run
(issue 14's member-batched engine will later train them together, with the same results).
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.data import OfflineDataset, load_dataset

# numpy's seed range (what ``sb3-cbear train --seed`` accepts): SB3's set_random_seed fails on a larger seed
_MAX_SEED = 2**32 - 1


def _check_seeds(seeds: Any) -> list[int]:
    """``seeds`` as a list of ints; refused unless a non-empty sequence of distinct ints in ``[0, 2**32 - 1]``."""
    expected = f"a non-empty sequence of distinct integers in [0, {_MAX_SEED}], e.g. [0, 1, 2]"
    if isinstance(seeds, np.ndarray):
        if seeds.ndim != 1:
            raise ValueError(f"train_seeds: seeds must be {expected}, got an array of shape {seeds.shape}")
        seeds = seeds.tolist()
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Sequence):
        raise TypeError(f"train_seeds: seeds must be {expected}, got {seeds!r}")
    if len(seeds) == 0:
        raise ValueError(f"train_seeds: seeds must be {expected}, got an empty {type(seeds).__name__}")
    checked: list[int] = []
    for seed in seeds:
        if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
            raise TypeError(f"train_seeds: seeds must be {expected}; {seed!r} is not an integer")
        if not 0 <= int(seed) <= _MAX_SEED:
            raise ValueError(f"train_seeds: seeds must be {expected}; {seed!r} is out of range")
        if int(seed) in checked:
            raise ValueError(f"train_seeds: seeds must be {expected}; {int(seed)} is given twice")
        checked.append(int(seed))
    return checked


def _check_total_timesteps(total_timesteps: Any) -> int:
    """``total_timesteps`` as an int; refused unless an integer >= 1 (an integral float such as ``1e4`` is
    accepted, as ``learn`` accepts it, never rounded)."""
    expected = "an integer >= 1 (gradient steps per seed)"
    if isinstance(total_timesteps, (bool, np.bool_)) or not isinstance(total_timesteps, numbers.Real):
        raise TypeError(f"train_seeds: total_timesteps must be {expected}, got {total_timesteps!r}")
    value = float(total_timesteps)
    if not np.isfinite(value) or value != int(value) or value < 1:
        raise ValueError(f"train_seeds: total_timesteps must be {expected}, got {total_timesteps!r}")
    return int(value)


def train_seeds(algo_class: type[OfflineAlgorithm], seeds: Sequence[int], total_timesteps: int,
                **model_kwargs: Any) -> list[OfflineAlgorithm]:
    """Train one model per seed of the same configuration and return them in the order of ``seeds``.

    Model ``k`` is built as ``algo_class(policy, seed=seeds[k], **model_kwargs)`` and trained with
    ``learn(total_timesteps)``. **Today the seeds are trained one after another** (one model built and trained, then
    the next), not together: issue 14's member-batched engine will later train them in one vectorized run with the
    same results. Each model's randomness is its own (its weights come from its seed, its minibatches and policy
    noise from its own generator), so each returned model equals a separate ``algo_class(..., seed=k).learn(n)``
    run parameter for parameter, whatever else trained in the process, and is an ordinary model: ``save``,
    ``load``, ``predict`` and ``learn`` work on it alone.

    A dataset given as a path, a Minari id or an SB3 ``ReplayBuffer`` is loaded once (:func:`sb3_cbear.load_dataset`)
    and the one :class:`~sb3_cbear.OfflineDataset` is given to every model, which is safe: each model builds its own
    replay buffer (and CBEAR its own neighbor index) from it, and none writes to it (the buffer's rewards are views
    of its arrays, read only). An env given as an id is made per model;
    an env object is shared (the models never step it).

    :param algo_class: the algorithm: :class:`~sb3_cbear.CBEAR`, :class:`~sb3_cbear.BEAR`,
        :class:`~sb3_cbear.HybridBEAR` (any :class:`~sb3_cbear.OfflineAlgorithm` subclass)
    :param seeds: a non-empty sequence of distinct integers in ``[0, 2**32 - 1]`` (numpy's seed range)
    :param total_timesteps: gradient steps per seed, an integer >= 1
    :param model_kwargs: the constructor's other keyword arguments, the same for every seed (``policy``, default
        ``"MlpPolicy"``; ``env``, ``dataset``, hyperparameters, ``device`` ...); not ``seed``
    :return: the trained models, ``models[i]`` trained with ``seeds[i]``
    :raises TypeError: ``algo_class`` is not an algorithm class, or ``seeds`` / ``total_timesteps`` is not of the
        expected type
    :raises ValueError: ``seeds`` is empty, repeats a seed or has one out of range; ``total_timesteps`` < 1 or not
        integral; ``seed`` is among ``model_kwargs``
    """
    if not (isinstance(algo_class, type) and issubclass(algo_class, OfflineAlgorithm)):
        raise TypeError(
            f"train_seeds: algo_class must be an algorithm class such as CBEAR, BEAR or HybridBEAR, got {algo_class!r}"
        )
    seed_list = _check_seeds(seeds)
    steps = _check_total_timesteps(total_timesteps)
    if "seed" in model_kwargs:
        raise ValueError(
            f"train_seeds: seed={model_kwargs['seed']!r} is given in model_kwargs; the seeds come from the seeds "
            "argument only (drop seed=)"
        )
    kwargs = dict(model_kwargs)
    policy = kwargs.pop("policy", "MlpPolicy")
    dataset = kwargs.get("dataset")
    if dataset is not None and not isinstance(dataset, OfflineDataset):
        kwargs["dataset"] = load_dataset(dataset)  # once for every seed (the constructor would load it per model)
    models: list[OfflineAlgorithm] = []
    for seed in seed_list:
        # Built and trained back to back: on CUDA a model draws from the process's CUDA generator, which its
        # constructor seeds, so nothing may run between one model's construction and its training.
        model = algo_class(policy, seed=seed, **kwargs)
        model.learn(steps)
        models.append(model)
    return models
