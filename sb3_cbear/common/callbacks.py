"""Monitoring callbacks for the offline algorithms (SB3 ``BaseCallback`` subclasses).

Every callback runs once every ``eval_freq`` gradient steps (one gradient step is one timestep and one
``callback.on_step()`` for the offline algorithms), records its metric through SB3's logger (so it
reaches stdout, CSV and TensorBoard with the next ``dump``) and appends ``{"step": ..., key: value}`` to
``self.history`` for plotting. Metrics are computed under ``torch.no_grad()`` with the policy in eval
mode; the previous training mode is restored afterwards.

Everything is measured in the spaces the networks are trained in: observations as the replay buffer
stores them (z-scored with the policy's statistics) and actions scaled to ``[-1, 1]``.

Randomness: each callback draws its probe from its own ``numpy`` generator seeded with ``seed``, and
the policy samples it needs are drawn inside a forked torch RNG seeded from ``seed``, so adding a
monitoring callback neither changes the training run's random stream nor depends on it.

The metric math lives in plain functions (:func:`classifier_accuracy`, :func:`ood_rate`,
:func:`ood_distance`, :func:`transitivity_rate`) that can be used and tested without a model.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from scipy.spatial import cKDTree
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_cbear.common.evaluation import model_normalized_score

__all__ = [
    "ClassifierAccuracyCallback",
    "OODRateCallback",
    "OfflineEvalCallback",
    "TransitivityCallback",
    "classifier_accuracy",
    "nearest_action_distance",
    "ood_distance",
    "ood_rate",
    "transitivity_rate",
]


# --------------------------------------------------------------------------------------------------
# Metric math (no model needed)
# --------------------------------------------------------------------------------------------------


def _as_numpy(x: Any) -> np.ndarray:
    if isinstance(x, th.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def classifier_accuracy(probs: Any, q1: Any, q2: Any) -> float:
    """Fraction of pairs whose classifier ordering matches the Q ordering.

    A pair counts as correct iff ``sign(probs - 0.5) == sign(q1 - q2)`` with both signs non-zero; pairs
    with ``q1 == q2`` exactly carry no ordering and are left out (``nan`` if every pair is such a tie).
    A classifier output of exactly 0.5 on an ordered pair counts as wrong.

    :param probs: ``C(s, a1, a2)`` per pair, shape ``(B,)``.
    :param q1: ``Q(s, a1)``, shape ``(B,)``.
    :param q2: ``Q(s, a2)``, shape ``(B,)``.
    """
    p = _as_numpy(probs).reshape(-1).astype(np.float64)
    dq = _as_numpy(q1).reshape(-1).astype(np.float64) - _as_numpy(q2).reshape(-1).astype(np.float64)
    if p.shape != dq.shape:
        raise ValueError(f"probs and q1 - q2 must have the same length, got {p.shape} and {dq.shape}")
    ordered = dq != 0.0
    if not ordered.any():
        return float("nan")
    return float(np.mean(np.sign(p[ordered] - 0.5) == np.sign(dq[ordered])))


def _action_arrays(policy_actions: Any, neighbor_actions: Any) -> tuple[np.ndarray, np.ndarray]:
    """Policy actions as (P, act_dim) and neighborhood actions as (P, k, act_dim), float64 (1-D actions allowed)."""
    a = _as_numpy(policy_actions).astype(np.float64)
    nb = _as_numpy(neighbor_actions).astype(np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if nb.ndim == 2:  # (P, k) with act_dim == 1
        nb = nb[:, :, None]
    return a, nb


def nearest_action_distance(policy_actions: Any, neighbor_actions: Any) -> np.ndarray:
    """L2 distance from each policy action to the nearest of its state's neighborhood actions.

    :param policy_actions: shape ``(P, act_dim)``.
    :param neighbor_actions: shape ``(P, k, act_dim)``: the actions of the ``k`` neighborhood rows
        of each of the ``P`` probe states.
    :return: shape ``(P,)``.
    """
    a, nb = _action_arrays(policy_actions, neighbor_actions)
    if nb.ndim != 3 or nb.shape[0] != a.shape[0] or nb.shape[2] != a.shape[1]:
        raise ValueError(
            f"neighbor_actions must have shape (P, k, act_dim) = ({a.shape[0]}, k, {a.shape[1]}), got {nb.shape}"
        )
    return np.linalg.norm(nb - a[:, None, :], axis=-1).min(axis=1)


def ood_rate(policy_actions: Any, neighbor_actions: Any, threshold: float = 0.1) -> float:
    """Fraction of probe states whose policy action is out of distribution (paper Appendix B.3).

    A state's action is OOD iff its L2 distance to the nearest action of the state's neighborhood is
    strictly greater than ``threshold`` (see :func:`nearest_action_distance` for the shapes).
    """
    d = nearest_action_distance(policy_actions, neighbor_actions)
    if d.size == 0:
        return float("nan")
    return float(np.mean(d > threshold))


def ood_distance(policy_actions: Any, neighbor_actions: Any, action_std: Any) -> float:
    """Mean distance from the policy action to the nearest neighborhood action, in dataset action stds.

    A continuous companion of :func:`ood_rate`. With θ = 0.1 in ``[-1, 1]`` units, the rate saturates in
    high-dimensional action spaces: on 6-D MuJoCo actions a policy that stays close to the data is
    already more than 0.1 away from all ten neighborhood actions, so the rate reads 0.88-1.00 for every
    method, an untrained policy included, and cannot rank them. This measure keeps the same probe states
    and neighborhoods but reports *how far* the action is: every action dimension (policy and neighbor
    actions alike) is divided by that dimension's standard deviation over the dataset, then the L2
    distance to the nearest neighborhood action is taken (:func:`nearest_action_distance`) and averaged
    over the probe states. A behavior-cloning-like policy lands well below 1; uniform random actions or
    actions at the bounds land at several standard deviations.

    :param policy_actions: shape ``(P, act_dim)``.
    :param neighbor_actions: shape ``(P, k, act_dim)``, as for :func:`nearest_action_distance`.
    :param action_std: per-dimension standard deviation of the dataset's actions (over all rows, in the
        same units as the actions), shape ``(act_dim,)`` (or a scalar for all dimensions); floored at
        1e-6 so that a constant action dimension does not divide by zero.
    :return: the mean scaled distance (``nan`` for an empty probe).
    """
    a, nb = _action_arrays(policy_actions, neighbor_actions)
    std = np.maximum(_as_numpy(action_std).astype(np.float64).reshape(-1), 1e-6)
    if std.size == 1:
        std = np.full(a.shape[1], std[0])
    if std.shape != (a.shape[1],):
        raise ValueError(f"action_std must have shape ({a.shape[1]},) or be a scalar, got {std.shape}")
    if a.shape[0] == 0:
        return float("nan")
    return float(nearest_action_distance(a / std, nb / std).mean())


def cycle_mask(p12: Any, p23: Any, p31: Any) -> np.ndarray:
    """Boolean mask of the triplets whose pairwise preferences form a cycle.

    ``p12 = C(s, a1, a2)`` is the probability that ``a1`` beats ``a2``, and so on. A triplet cycles iff
    ``a1 > a2 > a3 > a1`` (all three ``> 0.5``) or ``a1 < a2 < a3 < a1`` (all three ``< 0.5``). A pair
    with exactly 0.5 expresses no preference, so a triplet containing one cannot cycle.
    """
    p12, p23, p31 = (_as_numpy(p).reshape(-1) for p in (p12, p23, p31))
    if not (p12.shape == p23.shape == p31.shape):
        raise ValueError(f"p12, p23, p31 must have the same length, got {p12.shape}, {p23.shape}, {p31.shape}")
    forward = (p12 > 0.5) & (p23 > 0.5) & (p31 > 0.5)
    backward = (p12 < 0.5) & (p23 < 0.5) & (p31 < 0.5)
    return forward | backward


def transitivity_rate(p12: Any, p23: Any, p31: Any) -> float:
    """Fraction of consistent (non-cyclic) triplets (paper Appendix B.1); see :func:`cycle_mask`."""
    cycles = cycle_mask(p12, p23, p31)
    if cycles.size == 0:
        return float("nan")
    return float(1.0 - np.mean(cycles))


# --------------------------------------------------------------------------------------------------
# Model helpers
# --------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _isolated_torch_rng(seed: int, device: th.device) -> Iterator[None]:
    """Run a block with torch's RNG seeded to ``seed``, restoring the outer RNG state afterwards."""
    devices: list[int] = []
    if device.type == "cuda" and th.cuda.is_available():
        devices = [device.index if device.index is not None else th.cuda.current_device()]
    with th.random.fork_rng(devices=devices):
        th.manual_seed(int(seed))
        yield


@contextlib.contextmanager
def _eval_mode(policy: Any) -> Iterator[None]:
    """``torch.no_grad()`` with the policy in eval mode; the previous training mode is restored."""
    was_training = bool(getattr(policy, "training", False))
    policy.set_training_mode(False)
    try:
        with th.no_grad():
            yield
    finally:
        policy.set_training_mode(was_training)


def _ensure_buffer(model: Any) -> Any:
    ensure = getattr(model, "ensure_replay_buffer", None)
    if callable(ensure):
        ensure()
    buffer = getattr(model, "replay_buffer", None)
    if buffer is None:
        raise RuntimeError(
            f"{type(model).__name__} has no replay buffer: the monitoring callbacks need the offline dataset"
        )
    return buffer


def _buffer_size(model: Any, buffer: Any) -> int:
    size = getattr(buffer, "size", None)
    n = int(size()) if callable(size) else 0
    if n <= 0:
        dataset = getattr(model, "dataset", None)
        if dataset is not None:
            n = len(dataset.observations)
    if n <= 0:
        raise RuntimeError("the replay buffer is empty: the monitoring callbacks need a non-empty dataset")
    return n


def _gather(model: Any, buffer: Any, idx: np.ndarray, chunk: int = 65536) -> tuple[th.Tensor, th.Tensor]:
    """Observations (normalized) and actions (scaled to [-1, 1]) of buffer rows ``idx`` on the model's device."""
    obs_parts, act_parts = [], []
    for start in range(0, len(idx), chunk):
        indices = th.as_tensor(idx[start : start + chunk], dtype=th.long, device=getattr(buffer, "device", None))
        samples = buffer.get_samples(indices)
        obs_parts.append(samples.observations.to(model.device, dtype=th.float32))
        act_parts.append(samples.actions.to(model.device, dtype=th.float32))
    obs = th.cat(obs_parts).reshape(len(idx), -1)
    actions = th.cat(act_parts).reshape(len(idx), -1)
    return obs, actions


def _draw_indices(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """``size`` row indices in ``[0, n)``: without replacement when the dataset is large enough."""
    return rng.choice(n, size=size, replace=size > n).astype(np.int64)


def _require_classifier(model: Any, who: str) -> Any:
    classifier = getattr(model.policy, "classifier", None)
    if classifier is None:
        raise ValueError(
            f"{who} needs a pairwise classifier, but {type(model).__name__}'s policy has none "
            "(only CBEAR and HybridBEAR have one); use OODRateCallback for BEAR"
        )
    return classifier


def _check_at_least(name: str, value: float, minimum: float) -> None:
    """Refuse an argument below its minimum: ``ValueError("<name> must be >= <minimum>, got <value>")``."""
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")


def _batched(fn: Any, n: int, batch_size: int) -> th.Tensor:
    return th.cat([fn(slice(start, min(start + batch_size, n))) for start in range(0, n, batch_size)])


class _MonitorCallback(BaseCallback):
    """Shared plumbing: ``eval_freq`` scheduling, logging and ``history``.

    A subclass computes its main metric (logged under ``key``) in :meth:`_compute`. One that measures
    more from the same computation overrides :meth:`_compute_all` instead, returning every logged key
    with its value (the main ``key`` included); each extra value is also stored in the ``history``
    entry under the key's last path component (``"monitor/ood_distance"`` -> ``"ood_distance"``).
    """

    key: str = ""

    def __init__(self, eval_freq: int, seed: int = 0, batch_size: int = 4096, verbose: int = 0):
        super().__init__(verbose=verbose)
        if eval_freq < 1:
            raise ValueError(f"eval_freq must be >= 1 gradient step, got {eval_freq}")
        self.eval_freq = int(eval_freq)
        self.seed = int(seed)
        self.batch_size = int(batch_size)
        self.history: list[dict[str, float]] = []
        self.last_values: dict[str, float] = {}
        self._n_evals = 0

    def _compute(self) -> float:
        raise NotImplementedError

    def _compute_all(self) -> dict[str, float]:
        """Every value this evaluation logs, by logger key; by default only ``{key: _compute()}``."""
        return {self.key: self._compute()}

    def evaluate(self) -> float:
        """Compute the metric(s) now, log them and append them to ``history``; returns the main metric."""
        with _eval_mode(self.model.policy):
            values = {k: float(v) for k, v in self._compute_all().items()}
        value = values[self.key]
        self._n_evals += 1
        entry: dict[str, float] = {"step": int(self.num_timesteps), "value": value}
        for k, v in values.items():
            self.logger.record(k, v)
            if k != self.key:
                entry[k.rsplit("/", 1)[-1]] = v
        self.history.append(entry)
        self.last_values = values
        if self.verbose >= 1:
            print(" ".join(f"{k}={v:.4f}" for k, v in values.items()) + f" at step {self.num_timesteps}")
        return value

    def _on_step(self) -> bool:
        if self.n_calls % self.eval_freq == 0:
            self.evaluate()
        return True

    def _draw_rows(self, size: int) -> tuple[np.random.Generator, th.Tensor, th.Tensor]:
        """``size`` dataset rows drawn with a generator seeded with ``seed`` (see :func:`_draw_indices`): the
        generator, for what else the probe draws, then the rows' states and scaled dataset actions."""
        buffer = _ensure_buffer(self.model)
        rng = np.random.default_rng(self.seed)
        idx = _draw_indices(rng, _buffer_size(self.model, buffer), size)
        obs, actions = _gather(self.model, buffer, idx)
        return rng, obs, actions


class _ClassifierMonitorCallback(_MonitorCallback):
    """A monitor of the pairwise classifier (CBEAR, HybridBEAR): refused at training start for a model without one."""

    def _init_callback(self) -> None:
        self._classifier()

    def _classifier(self) -> Any:
        return _require_classifier(self.model, type(self).__name__)


# --------------------------------------------------------------------------------------------------
# Callbacks
# --------------------------------------------------------------------------------------------------


class ClassifierAccuracyCallback(_ClassifierMonitorCallback):
    """Classifier accuracy on a fixed probe of action pairs, logged as ``monitor/classifier_accuracy``.

    The probe is drawn once at training start (after the replay buffer is built) and never changes:
    ``probe_size`` dataset rows (without replacement when the dataset is large enough) give the states
    ``s`` and the first actions ``a1`` (the dataset actions). The second action ``a2`` of the first
    ``probe_size // 2`` pairs is uniform in ``[-1, 1]^act_dim``; for the rest it is one sample of the
    policy *at training start* (``actor.action(s, deterministic=False)``). Probe pairs are never fed to
    the training step, unlike the batch accuracy the algorithm logs as ``train/classifier_accuracy``.

    At each evaluation the accuracy is the fraction of pairs where ``sign(C(s, a1, a2) - 0.5)`` equals
    the sign of ``Q'(s, a1) - Q'(s, a2)``, ``Q'`` being the minimum over the target critic ensemble
    (pairs with an exact Q tie are left out; see :func:`classifier_accuracy`). The labels follow the
    current target critic, so the metric tracks whether the classifier keeps up with the critics.

    :param probe_size: number of probe pairs.
    :param eval_freq: evaluate every ``eval_freq`` gradient steps.
    :param seed: seed of the probe draw.
    :raises ValueError: at training start, when the model has no classifier (BEAR).
    """

    key = "monitor/classifier_accuracy"

    def __init__(self, probe_size: int = 1024, eval_freq: int = 1000, seed: int = 0, verbose: int = 0):
        super().__init__(eval_freq=eval_freq, seed=seed, verbose=verbose)
        _check_at_least("probe_size", probe_size, 2)
        self.probe_size = int(probe_size)
        self.probe_obs: th.Tensor | None = None
        self.probe_a1: th.Tensor | None = None
        self.probe_a2: th.Tensor | None = None

    def _on_training_start(self) -> None:
        if self.probe_obs is not None:  # learn() called again: keep the same probe
            return
        model = self.model
        rng, obs, a1 = self._draw_rows(self.probe_size)
        n_random = self.probe_size // 2
        act_dim = a1.shape[1]
        random_actions = th.as_tensor(rng.uniform(-1.0, 1.0, size=(n_random, act_dim)), dtype=th.float32)
        with _eval_mode(model.policy), _isolated_torch_rng(self.seed, model.device):
            policy_actions = model.policy.actor.action(obs[n_random:], deterministic=False)
        self.probe_obs, self.probe_a1 = obs, a1
        self.probe_a2 = th.cat([random_actions.to(model.device), policy_actions.to(th.float32)])

    def _compute(self) -> float:
        assert self.probe_obs is not None and self.probe_a1 is not None and self.probe_a2 is not None
        classifier = self._classifier()
        critic_target = self.model.policy.critic_target
        obs, a1, a2 = self.probe_obs, self.probe_a1, self.probe_a2
        n = obs.shape[0]
        probs = _batched(lambda s: classifier.prob(obs[s], a1[s], a2[s]).reshape(-1), n, self.batch_size)
        q1 = _batched(lambda s: critic_target(obs[s], a1[s]).min(dim=0).values.reshape(-1), n, self.batch_size)
        q2 = _batched(lambda s: critic_target(obs[s], a2[s]).min(dim=0).values.reshape(-1), n, self.batch_size)
        return classifier_accuracy(probs, q1, q2)


class OODRateCallback(_MonitorCallback):
    """Out-of-distribution action rate (paper Appendix B.3), logged as ``monitor/ood_rate``, and the
    scaled nearest-action distance, logged as ``monitor/ood_distance``.

    Probe states are ``probe_size`` dataset rows (drawn once at training start, without replacement
    when the dataset is large enough). The policy's action at a probe state is OOD iff its L2 distance,
    in the ``[-1, 1]``-scaled action units the networks use, to the nearest action of the state's
    neighborhood exceeds ``threshold`` (θ = 0.1 as in the paper).

    Neighborhood, exactly: the ``n_neighbors`` dataset rows whose z-scored states are nearest in L2 to
    the probe's z-scored state, the probe row itself included (so it always holds the probe's own
    dataset action). States are z-scored per dimension with the mean and (population) standard
    deviation of all dataset states as the replay buffer stores them; a dimension with standard
    deviation below 1e-6 is only centred. As the buffer already holds states z-scored with the
    policy's statistics (the default ``normalize_observations=True``), this is the policy's z-scoring.
    The neighbors are found once at training start with ``scipy.spatial.cKDTree`` (exact k-nearest
    neighbors; ties at equal distance broken by the tree); ``n_neighbors`` is capped at the dataset size.

    The rate is the fraction of probe states whose test-time action (``policy.test_time_action``: the tanh of the
    Gaussian mean, or with BEAR's default ``test_action="argmax_q"`` the best of its policy samples by Q, what
    ``predict(deterministic=True)`` executes) is OOD; see :func:`ood_rate`. Works for CBEAR, BEAR and HybridBEAR.

    The rate saturates in high-dimensional action spaces (0.88-1.00 for every method on 6-D MuJoCo
    actions, even for an untrained policy), so each evaluation also measures :func:`ood_distance`: the
    mean over the same probe states of the distance from the same deterministic action to the nearest
    action of the same neighborhood, with every action dimension divided by the dataset's action
    standard deviation (``action_std``: per dimension, population std over all dataset rows in the
    scaled units, stored at training start, floored at 1e-6). :meth:`evaluate` returns the rate, as
    before; the distance of the latest evaluation is :attr:`last_distance` (and ``"ood_distance"`` in
    each ``history`` entry).

    :param probe_size: number of probe states.
    :param eval_freq: evaluate every ``eval_freq`` gradient steps.
    :param threshold: θ, in scaled action units.
    :param n_neighbors: neighborhood size k (k = 1: only the probe row's own action).
    :param seed: seed of the probe draw.
    """

    key = "monitor/ood_rate"
    distance_key = "monitor/ood_distance"

    def __init__(
        self,
        probe_size: int = 1024,
        eval_freq: int = 1000,
        threshold: float = 0.1,
        n_neighbors: int = 10,
        seed: int = 0,
        verbose: int = 0,
    ):
        super().__init__(eval_freq=eval_freq, seed=seed, verbose=verbose)
        _check_at_least("probe_size", probe_size, 1)
        _check_at_least("n_neighbors", n_neighbors, 1)
        _check_at_least("threshold", threshold, 0)
        self.probe_size = int(probe_size)
        self.threshold = float(threshold)
        self.n_neighbors = int(n_neighbors)
        self.probe_obs: th.Tensor | None = None
        self.probe_indices: np.ndarray | None = None
        self.neighbor_indices: np.ndarray | None = None
        self.neighbor_actions: np.ndarray | None = None
        self.action_std: np.ndarray | None = None

    @property
    def last_distance(self) -> float:
        """:func:`ood_distance` of the latest evaluation (``nan`` before the first one)."""
        return float(self.last_values.get(self.distance_key, float("nan")))

    def _on_training_start(self) -> None:
        if self.probe_obs is not None:
            return
        model = self.model
        buffer = _ensure_buffer(model)
        n = _buffer_size(model, buffer)
        all_obs, all_actions = _gather(model, buffer, np.arange(n, dtype=np.int64))
        states = all_obs.cpu().numpy().astype(np.float64)
        actions = all_actions.cpu().numpy().astype(np.float32)
        mean = states.mean(axis=0)
        std = states.std(axis=0)
        std = np.where(std < 1e-6, 1.0, std)
        z = (states - mean) / std
        rng = np.random.default_rng(self.seed)
        probe_idx = _draw_indices(rng, n, self.probe_size)
        k = min(self.n_neighbors, n)
        _, nbr = cKDTree(z).query(z[probe_idx], k=k)
        nbr = np.asarray(nbr, dtype=np.int64).reshape(len(probe_idx), k)
        self.probe_indices = probe_idx
        self.neighbor_indices = nbr
        self.neighbor_actions = actions[nbr]  # (P, k, act_dim)
        self.action_std = np.maximum(actions.astype(np.float64).std(axis=0), 1e-6)
        self.probe_obs = all_obs[th.as_tensor(probe_idx, device=all_obs.device)]

    def _compute_all(self) -> dict[str, float]:
        assert self.probe_obs is not None and self.neighbor_actions is not None and self.action_std is not None
        policy = self.model.policy
        obs = self.probe_obs
        actions = _batched(lambda s: policy.test_time_action(obs[s]), obs.shape[0], self.batch_size)
        actions_np = _as_numpy(actions).reshape(obs.shape[0], -1)
        return {
            self.key: ood_rate(actions_np, self.neighbor_actions, self.threshold),
            self.distance_key: ood_distance(actions_np, self.neighbor_actions, self.action_std),
        }


class TransitivityCallback(_ClassifierMonitorCallback):
    """Preference transitivity of the classifier (paper Appendix B.1), logged as ``monitor/transitivity``.

    ``n_triplets`` dataset states are drawn once at training start (with replacement when the dataset
    is smaller), each with three actions: ``a1`` its dataset action, ``a2`` uniform in ``[-1, 1]^act_dim``
    (both fixed), and ``a3`` a sample of the *current* policy, redrawn at each evaluation from a torch
    RNG seeded with ``seed + evaluation index``. The rate is the fraction of triplets whose three
    pairwise preferences ``C(s, a1, a2)``, ``C(s, a2, a3)``, ``C(s, a3, a1)`` do not form a cycle
    (``a1 > a2 > a3 > a1`` or the reverse); see :func:`transitivity_rate`.

    This is a real test even though the classifier is antisymmetric by construction
    (``C(s, a, b) + C(s, b, a) = 1``): antisymmetry only makes the two orders of one pair agree. The three
    pairs of a triplet are three different inputs of ``f(s, a_i, a_j) - f(s, a_j, a_i)``, and nothing
    makes that difference decompose as ``g(s, a_i) - g(s, a_j)``, so all three can exceed 0.5.

    :param n_triplets: number of triplets (10,000 in the paper).
    :param eval_freq: evaluate every ``eval_freq`` gradient steps.
    :param seed: seed of the triplet draw.
    :raises ValueError: at training start, when the model has no classifier (BEAR).
    """

    key = "monitor/transitivity"

    def __init__(self, n_triplets: int = 10_000, eval_freq: int = 5000, seed: int = 0, verbose: int = 0):
        super().__init__(eval_freq=eval_freq, seed=seed, verbose=verbose)
        _check_at_least("n_triplets", n_triplets, 1)
        self.n_triplets = int(n_triplets)
        self.obs: th.Tensor | None = None
        self.a1: th.Tensor | None = None
        self.a2: th.Tensor | None = None

    def _on_training_start(self) -> None:
        if self.obs is not None:
            return
        rng, self.obs, self.a1 = self._draw_rows(self.n_triplets)
        self.a2 = th.as_tensor(
            rng.uniform(-1.0, 1.0, size=(self.n_triplets, self.a1.shape[1])), dtype=th.float32, device=self.a1.device
        )

    def _compute(self) -> float:
        assert self.obs is not None and self.a1 is not None and self.a2 is not None
        classifier = self._classifier()
        actor = self.model.policy.actor
        obs, a1, a2 = self.obs, self.a1, self.a2
        n = obs.shape[0]
        with _isolated_torch_rng(self.seed + self._n_evals, self.model.device):
            a3 = _batched(lambda s: actor.action(obs[s], deterministic=False), n, self.batch_size).to(th.float32)
        p12 = _batched(lambda s: classifier.prob(obs[s], a1[s], a2[s]).reshape(-1), n, self.batch_size)
        p23 = _batched(lambda s: classifier.prob(obs[s], a2[s], a3[s]).reshape(-1), n, self.batch_size)
        p31 = _batched(lambda s: classifier.prob(obs[s], a3[s], a1[s]).reshape(-1), n, self.batch_size)
        return transitivity_rate(p12, p23, p31)


class _ScoreRecordingLogger:
    """Logger proxy: whenever ``eval/mean_reward`` is recorded, also record ``eval/normalized_score``.

    EvalCallback dumps the logger right after recording its results, so the normalized score has to be
    recorded in the same breath to land in the same row.
    """

    def __init__(self, logger: Any, owner: OfflineEvalCallback):
        self._logger = logger
        self._owner = owner

    def record(self, key: str, value: Any, exclude: Any = None) -> None:
        self._logger.record(key, value, exclude)
        if key == "eval/mean_reward":
            score = self._owner._on_mean_reward(float(value))
            if score is not None:
                self._logger.record("eval/normalized_score", score, exclude)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._logger, name)


class OfflineEvalCallback(EvalCallback):
    """SB3's ``EvalCallback`` for offline training, also logging ``eval/normalized_score``.

    Identical to ``EvalCallback`` (``eval_freq`` counts gradient steps), except that:

    - the normalized score of each evaluation's mean return (:func:`sb3_cbear.common.evaluation.normalized_score`
      with the model's dataset, see :func:`~sb3_cbear.common.evaluation.model_normalized_score`) is
      recorded as ``eval/normalized_score`` in the same log row as ``eval/mean_reward`` (not recorded
      when no reference returns are known);
    - ``self.history`` holds ``{"step", "mean_reward", "normalized_score"}`` per evaluation;
    - a model trained without an env (offline) does not trip EvalCallback's env-type check.
    """

    def __init__(
        self,
        eval_env: Any,
        eval_freq: int = 10_000,
        n_eval_episodes: int = 10,
        deterministic: bool = True,
        **kwargs: Any,
    ):
        super().__init__(
            eval_env, eval_freq=eval_freq, n_eval_episodes=n_eval_episodes, deterministic=deterministic, **kwargs
        )
        self.history: list[dict[str, float | None]] = []

    @property
    def logger(self) -> Any:  # type: ignore[override]
        return _ScoreRecordingLogger(self.model.logger, self)

    def _init_callback(self) -> None:
        if self.model.get_env() is None:
            # Offline training without an env: EvalCallback's training/eval env type check does not apply.
            if self.best_model_save_path is not None:
                os.makedirs(self.best_model_save_path, exist_ok=True)
            if self.log_path is not None:
                os.makedirs(os.path.dirname(self.log_path), exist_ok=True)
            if self.callback_on_new_best is not None:
                self.callback_on_new_best.init_callback(self.model)
            return
        super()._init_callback()

    def _on_mean_reward(self, mean_reward: float) -> float | None:
        score = model_normalized_score(self.model, mean_reward, self.eval_env)
        self.history.append({"step": int(self.num_timesteps), "mean_reward": mean_reward, "normalized_score": score})
        return score


# --------------------------------------------------------------------------------------------------
# Off-policy evaluation, without an env
# --------------------------------------------------------------------------------------------------

#: the offline estimators :class:`OffPolicyEvalCallback` computes, each with whether a higher value is better
OFFLINE_METRICS: dict[str, bool] = {"fqe": True, "td_error": False, "initial_state_value": True, "average_value": True}


class OffPolicyEvalCallback(_MonitorCallback):
    """``OfflineEvalCallback``'s env-free sibling: every ``eval_freq`` gradient steps, off-policy estimates of the model's
    deterministic policy from the dataset (:mod:`sb3_cbear.ope`), logged as ``offline/<metric>``, and, like
    ``EvalCallback``, the best model so far saved as ``best_model.zip`` by one of them.

    Metrics (``metrics``; all four by default):

    - ``"fqe"``: a fresh :class:`~sb3_cbear.ope.FQE` fitted ``fqe_steps`` gradient steps on the current policy, its
      estimate logged as ``offline/fqe``; where the dataset has reference returns, also ``offline/fqe_normalized``
      (:meth:`~sb3_cbear.ope.FQE.normalized_estimate`). ``offline/fqe_diverged`` is 1 when the fit diverged (then
      ``offline/fqe`` is NaN and a warning says so), else 0;
    - ``"td_error"``, ``"initial_state_value"``, ``"average_value"``: the model's own critic
      (:func:`~sb3_cbear.ope.td_error` ...), seconds where FQE takes a fit.

    The FQE fit is the cost: ``fqe_steps`` steps of its own networks at each evaluation, so ``eval_freq`` is best a
    few thousand gradient steps or more. The estimators draw nothing from the training run's random streams (FQE's
    randomness is its own, seeded with ``seed``), so the callback does not change training.

    :param dataset: the data to evaluate on (None: the model's own dataset, read at training start)
    :param eval_freq: evaluate every ``eval_freq`` gradient steps
    :param metrics: which estimators, from ``"fqe"``, ``"td_error"``, ``"initial_state_value"``, ``"average_value"``
    :param best_metric: the metric that chooses the best model (higher is better, lower for ``"td_error"``); one of
        ``metrics``
    :param best_model_save_path: a folder to save ``best_model.zip`` in at each new best (None: not saved)
    :param callback_on_new_best: a callback run at each new best, as ``EvalCallback``'s
    :param fqe_steps: FQE gradient steps per evaluation
    :param fqe_kwargs: further :class:`~sb3_cbear.ope.FQE` arguments (``net_arch``, ``learning_rate`` ...)
    :param held_out_fraction: report on the held-out episodes of :func:`~sb3_cbear.ope.split_episodes` only (None:
        the whole dataset)
    :param split_seed: the seed of that split
    :param seed: the seed of FQE's networks and minibatches
    :param verbose: 1: print each evaluation's values, and each new best
    """

    def __init__(
        self,
        dataset: Any = None,
        eval_freq: int = 10_000,
        metrics: tuple[str, ...] | list[str] = tuple(OFFLINE_METRICS),
        best_metric: str = "fqe",
        best_model_save_path: str | None = None,
        callback_on_new_best: BaseCallback | None = None,
        fqe_steps: int = 3000,
        fqe_kwargs: dict[str, Any] | None = None,
        held_out_fraction: float | None = None,
        split_seed: int = 0,
        seed: int = 0,
        verbose: int = 0,
    ):
        super().__init__(eval_freq=eval_freq, seed=seed, verbose=verbose)
        metrics = tuple(metrics)
        unknown = [name for name in metrics if name not in OFFLINE_METRICS]
        if unknown or not metrics:
            raise ValueError(f"metrics must be a non-empty subset of {list(OFFLINE_METRICS)}, got {list(metrics)}")
        if best_metric not in metrics:
            raise ValueError(f"best_metric must be one of the metrics {list(metrics)}, got {best_metric!r}")
        _check_at_least("fqe_steps", fqe_steps, 1)
        self.dataset = dataset
        self.metrics = metrics
        self.best_metric = best_metric
        self.key = f"offline/{best_metric}"
        self.higher_is_better = OFFLINE_METRICS[best_metric]
        self.best_model_save_path = best_model_save_path
        self.callback_on_new_best = callback_on_new_best
        self.fqe_steps = int(fqe_steps)
        self.fqe_kwargs = dict(fqe_kwargs or {})
        self.held_out_fraction = held_out_fraction
        self.split_seed = int(split_seed)
        #: the best value of ``best_metric`` so far, and the gradient step it was measured at
        self.best_value: float | None = None
        self.best_step: int | None = None
        #: the FQE of the latest evaluation (its per-state values, its Bellman error ...)
        self.last_fqe: Any = None

    def _init_callback(self) -> None:
        if self.best_model_save_path is not None:
            os.makedirs(self.best_model_save_path, exist_ok=True)
        if self.callback_on_new_best is not None:
            self.callback_on_new_best.init_callback(self.model)

    def _on_training_start(self) -> None:
        if self.dataset is None:
            _ensure_buffer(self.model)  # loads the model's dataset if it was given as a path
            self.dataset = getattr(self.model, "dataset", None)

    def _compute_all(self) -> dict[str, float]:
        from sb3_cbear import ope  # the estimators build on this module's layer, not the other way round

        split = dict(held_out_fraction=self.held_out_fraction, split_seed=self.split_seed)
        values: dict[str, float] = {}
        if "fqe" in self.metrics:
            values.update(self._fqe_values(ope, split))
        for name in self.metrics:
            if name != "fqe":
                values[f"offline/{name}"] = float(getattr(ope, name)(self.model, self.dataset, **split))
        return values

    def _fqe_values(self, ope: Any, split: dict[str, Any]) -> dict[str, float]:
        import warnings

        kwargs = dict(seed=self.seed, **split, **self.fqe_kwargs)
        self.last_fqe = fqe = ope.FQE(self.model, self.dataset, **kwargs)
        try:
            estimate = fqe.fit(self.fqe_steps).estimate()
        except ope.FQEDivergenceError as error:
            warnings.warn(f"step {self.num_timesteps}: {error}; offline/fqe is logged as NaN", stacklevel=2)
            return {"offline/fqe": float("nan"), "offline/fqe_diverged": 1.0}
        values = {"offline/fqe": estimate, "offline/fqe_diverged": 0.0}
        normalized = fqe.normalized_estimate()
        if normalized is not None:
            values["offline/fqe_normalized"] = normalized
        return values

    def evaluate(self) -> float:
        """Compute, log and record the metrics now, and keep the model if ``best_metric`` improved; returns
        ``best_metric``'s value (NaN where FQE diverged, which never counts as a best)."""
        value = super().evaluate()
        improved = self.best_value is None or (value > self.best_value if self.higher_is_better else value < self.best_value)
        if np.isfinite(value) and improved:
            self.best_value, self.best_step = value, int(self.num_timesteps)
            if self.verbose >= 1:
                print(f"new best {self.key}={value:.4f} at step {self.num_timesteps}")
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            if self.callback_on_new_best is not None:
                self.callback_on_new_best.on_step()
        return value


__all__ += ["OFFLINE_METRICS", "OffPolicyEvalCallback"]
