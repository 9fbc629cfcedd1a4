"""Several seeds of one configuration: :func:`train_seeds` returns one trained model per seed.

The seeds train together, as the K members of one member-batched run (``common/stacking.py``): one train step per
gradient step for all K, each member the separate ``algo_class(..., seed=k).learn(n)`` run within float32 rounding.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.common.stacking import train_together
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


def train_seeds(algo_class: type[OfflineAlgorithm], seeds: Sequence[int], total_timesteps: int, *,
                together: bool = True, **model_kwargs: Any) -> list[OfflineAlgorithm]:
    """Train one model per seed of the same configuration and return them in the order of ``seeds``.

    Model ``k`` is built as ``algo_class(policy, seed=seeds[k], **model_kwargs)``. With ``together=True`` (default)
    the K models then train as the members of one member-batched run (:func:`sb3_cbear.common.stacking.
    train_together`): every network holds the K members' weights stacked, so one step's batched GEMMs serve all K
    and the per-operation overhead is paid once. Member k draws its minibatches and noise from model k's own
    generator, with the shapes and in the order the single run does, its losses, batch statistics and gradient
    clipping are its own: each returned model equals the separate ``algo_class(..., seed=k).learn(n)`` run within
    float32 rounding (the random streams exactly), and is an ordinary model: ``save``, ``load``, ``predict`` and
    ``learn`` work on it alone. Logged training values (``models[0]``'s logger) are the members' means
    (:func:`~sb3_cbear.common.stacking.train_together`'s ``member_loggers`` logs each member's own).
    ``together=False`` trains one model after another, each exactly (bit for bit) the separate run.

    A dataset given as a path, a Minari id or an SB3 ``ReplayBuffer`` is loaded once (:func:`sb3_cbear.load_dataset`)
    and the one :class:`~sb3_cbear.OfflineDataset` is given to every model, which is safe: each model builds its own
    replay buffer (and CBEAR its own neighbor index) from it, and none writes to it (the buffer's rewards are views
    of its arrays, read only). An env given as an id is made per model;
    an env object is shared (the models never step it).

    :param algo_class: the algorithm: :class:`~sb3_cbear.CBEAR`, :class:`~sb3_cbear.BEAR`,
        :class:`~sb3_cbear.HybridBEAR` (any :class:`~sb3_cbear.OfflineAlgorithm` subclass)
    :param seeds: a non-empty sequence of distinct integers in ``[0, 2**32 - 1]`` (numpy's seed range)
    :param total_timesteps: gradient steps per seed, an integer >= 1
    :param together: train the seeds as one member-batched run (False: one after another)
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
    if together:
        # Each constructor seeds the process and builds its networks, as the separate run's would; member k's stream
        # is then model k's own (on CUDA, its seed's: see common/stacking.py).
        return train_together([algo_class(policy, seed=seed, **kwargs) for seed in seed_list], steps)
    models: list[OfflineAlgorithm] = []
    for seed in seed_list:
        # Built and trained back to back: on CUDA a model draws from the process's CUDA generator, which its
        # constructor seeds, so nothing may run between one model's construction and its training.
        model = algo_class(policy, seed=seed, **kwargs)
        model.learn(steps)
        models.append(model)
    return models
