"""Off-policy evaluation: rank trained models from the dataset alone, without stepping the environment.

Estimators of a model's deterministic policy π (what ``model.predict(obs, deterministic=True)`` executes):

- :class:`FQE`, Fitted Q Evaluation (Le, Voloshin & Yue 2019, "Batch Policy Learning under Constraints", §4; the
  form of d3rlpy's ``FQE``): a fresh Q-ensemble, with its own networks and optimizer, regressed on
  Q(s, a) ← r + γ·(1 − d)·Q′(s′, π(s′)); the estimate is the mean of Q(s₀, π(s₀)) over the dataset's episode-initial
  states. The model is only read, never changed.
- the cheap estimators of d3rlpy's ``d3rlpy.metrics`` (``TDErrorEvaluator``, ``InitialStateValueEstimationEvaluator``,
  ``AverageValueEstimationEvaluator``), computed with the model's own critic: :func:`td_error`,
  :func:`initial_state_value` and :func:`average_value`.

Every estimator takes ``held_out_fraction`` and ``split_seed``: given a fraction, it reports on the episodes that
:func:`split_episodes` holds out with that seed only (FQE also fits on the others), so a model trained on
``split_episodes(dataset, f, seed)[0]`` is judged on episodes it never saw, and every estimator and every call with the
same seed sees the same episodes. Without a fraction the estimators report on the whole dataset.

Spaces and units. FQE's Q-networks read observations z-scored with the statistics of the rows they fit on (their own,
not the model's: any model, normalized or not, gets the same inputs) and actions scaled to [-1, 1] with the model's
action bounds (the units the package's networks use everywhere). Rewards are divided by the return bound
c = max|r| / (1 − γ) while fitting, so that the networks regress values in [-1, 1] whatever the reward scale (an
Adam step moves a weight by about the learning rate, whatever the targets' scale, so targets in the hundreds would take
thousands of steps just to be reached); every value this module returns is multiplied back, in the dataset's reward
units. The cheap estimators use the model's critic in the model's own spaces.

Timeouts bootstrap and terminals do not, as in the algorithms' own TD target (``d = terminal and not timeout``).

π is fixed, so π(s′) at every dataset row and π(s₀) at every initial state are computed once, when the estimator is
built, in batches of the policy's torch forward (of ``predict`` for a policy that is not one of this package's):
an FQE step is then two small forwards and a backward, with no call into the policy.

Divergence. Every discounted return of the dataset's rewards lies in [min r, max r] / (1 − γ); widened to hold 0 (where
an unfitted Q starts, so that a fit still on its way is not mistaken for a broken one), that is the range R of the
values FQE can legitimately give. Values that leave R by more than ``divergence_margin`` times its width (one half by
default), or become NaN, are divergence: :meth:`FQE.estimate` raises :class:`FQEDivergenceError` rather than return a
meaningless number, and :meth:`FQE.fit` stops with the same error at its checks (every ``check_interval`` steps) when
the mean value of a minibatch (a mean, as single values of a fit on its way overshoot at a few state-actions) or the
loss went there. Measured: on the embedded Pendulum data, whose rewards are all ≤ 0, an FQE with Adam 1e-4 and
τ = 0.05 estimated +1049 for one policy, a value no return of these rewards can have, which a bound of several times
max|r| / (1 − γ) would have passed; with FQE's defaults the minibatch means of the four policies of the ranking test
stayed inside R itself.
"""

from __future__ import annotations

import contextlib
import copy
import math
import numbers
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_cbear.common.messages import short_repr
from sb3_cbear.common.networks import QEnsemble, squashed_sample
from sb3_cbear.common.policies import OfflinePolicy
from sb3_cbear.common.utils import soft_update
from sb3_cbear.data import OfflineDataset, load_dataset, scale_actions
from sb3_cbear.data.scores import normalize_return, reference_returns_for

__all__ = [
    "FQE",
    "DeterministicPolicy",
    "FQEDivergenceError",
    "ModelCritic",
    "average_value",
    "initial_state_value",
    "split_episodes",
    "td_error",
]

#: rows per forward when π or the model's critic is evaluated over the dataset
DEFAULT_EVAL_BATCH = 4096
#: states on which a policy's deterministic action is computed twice, to refuse a policy that does not repeat itself
_REPEATABILITY_PROBE = 16


class FQEDivergenceError(RuntimeError):
    """FQE's values became NaN or left the range any discounted return of the dataset's rewards can have (by the
    estimator's ``divergence_margin``; see the module docstring): the estimate would be meaningless, so none is
    returned."""


# --------------------------------------------------------------------------------------------------
# Arguments and data
# --------------------------------------------------------------------------------------------------


def _positive_int(owner: str, name: str, value: Any) -> int:
    """``value`` as an int; refused unless an integer >= 1 (an integral float such as ``3e3`` is accepted)."""
    expected = "an integer >= 1"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{owner}: {name} must be {expected}, got {short_repr(value)}")
    number = float(value)
    if not math.isfinite(number) or number != int(number) or number < 1:
        raise ValueError(f"{owner}: {name} must be {expected}, got {short_repr(value)}")
    return int(number)


def _positive_real(owner: str, name: str, value: Any, upper: float | None = None) -> float:
    """``value`` as a float in (0, upper]; refused otherwise (bools included)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{owner}: {name} must be a number, got {short_repr(value)}")
    number = float(value)
    if not math.isfinite(number) or number <= 0.0 or (upper is not None and number > upper):
        bound = f" and <= {upper:g}" if upper is not None else ""
        raise ValueError(f"{owner}: {name} must be > 0{bound}, got {short_repr(value)}")
    return number


def _episode_masks(dataset: OfflineDataset, fraction: float, seed: int, owner: str = "split_episodes"
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Row masks ``(train, held_out)`` of the split by episode that :func:`split_episodes` returns."""
    if isinstance(fraction, (bool, np.bool_)) or not isinstance(fraction, numbers.Real) or not 0.0 < fraction < 1.0:
        raise ValueError(f"{owner}: the held-out fraction must be a number in (0, 1), got {short_repr(fraction)}")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"{owner}: the split seed must be an integer >= 0, got {short_repr(seed)}")
    lengths = dataset.episode_lengths()
    n_episodes = len(lengths)
    if n_episodes < 2:
        raise ValueError(f"{dataset.source}: {owner} splits by episode and needs at least 2 episodes, "
                         f"the dataset has {n_episodes}")
    # At least one episode on each side: a held-out set without episodes would make every estimator empty.
    n_held_out = min(n_episodes - 1, max(1, int(round(float(fraction) * n_episodes))))
    held_out_episodes = np.random.default_rng(int(seed)).permutation(n_episodes)[:n_held_out]
    episode_of_row = np.repeat(np.arange(n_episodes), lengths)
    held_out = np.isin(episode_of_row, held_out_episodes)
    return ~held_out, held_out


def _subset(dataset: OfflineDataset, rows: np.ndarray, source: str) -> OfflineDataset:
    columns = {key: value[rows] for key, value in dataset.arrays().items()}
    return OfflineDataset.from_arrays(**columns, metadata=dict(dataset.metadata), source=source)


def split_episodes(dataset: OfflineDataset, fraction: float = 0.1, seed: int = 0
                   ) -> tuple[OfflineDataset, OfflineDataset]:
    """Split a dataset by whole episodes into ``(train, held_out)``, each in the original row order.

    ``round(fraction · n_episodes)`` episodes (at least one, and at least one left to train on) are held out, chosen
    by a permutation of ``numpy.random.default_rng(seed)``: the same dataset, fraction and seed always give the same
    split, the one every estimator of this module reports on when given the same ``held_out_fraction`` and
    ``split_seed``. Whole episodes, not rows, so that no held-out transition's neighbours were trained on.

    :param dataset: the dataset (at least two episodes)
    :param fraction: the share of episodes held out, in (0, 1)
    :param seed: the seed of the choice
    :return: ``(train, held_out)`` datasets, with the original metadata
    """
    train, held_out = _episode_masks(dataset, fraction, seed)
    n_held_out = int(np.count_nonzero(held_out[dataset.episode_starts()]))
    n_episodes = len(dataset.episode_starts())
    name = f"{dataset.source} ({{}} {{}} of {n_episodes} episodes, split seed {seed})"
    return (_subset(dataset, train, name.format("train:", n_episodes - n_held_out)),
            _subset(dataset, held_out, name.format("held out:", n_held_out)))


def _model_spaces(model: Any, dataset: OfflineDataset) -> tuple[spaces.Box, spaces.Box]:
    """The model's observation and action spaces (the dataset's own, when the model has none)."""
    observation_space = getattr(model, "observation_space", None)
    action_space = getattr(model, "action_space", None)
    if observation_space is None or action_space is None:
        observation_space, action_space = dataset.infer_spaces()
    if not isinstance(action_space, spaces.Box):
        raise TypeError(f"off-policy evaluation needs a Box action space, {type(model).__name__} has {action_space}")
    low, high = np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ValueError(f"off-policy evaluation scales actions to [-1, 1] and needs finite bounds low < high; "
                         f"{type(model).__name__}'s action space is {action_space}")
    return observation_space, action_space


def _resolve_dataset(model: Any, dataset: Any, owner: str) -> tuple[OfflineDataset, spaces.Box, spaces.Box]:
    """The dataset to evaluate on (the model's own when None), checked against the model's spaces.

    :raises SpaceMismatchError: the dataset's observation or action width is not the model's
    :raises ActionBoundsError: dataset actions outside the model's action bounds
    """
    if dataset is None:
        dataset = getattr(model, "dataset", None)
        if dataset is None:
            raise ValueError(f"{owner}: {type(model).__name__} carries no dataset (a loaded model does not): "
                             f"pass the dataset to evaluate on, e.g. {owner}(model, 'path/to/data.hdf5')")
    dataset = load_dataset(dataset)
    observation_space, action_space = _model_spaces(model, dataset)
    # Raises SpaceMismatchError naming both shapes: the estimators would otherwise fail deep inside a matmul.
    dataset = dataset.check_spaces(observation_space, action_space)
    return dataset, observation_space, action_space


def _rows_of(dataset: OfflineDataset, held_out_fraction: float | None, split_seed: int, owner: str
             ) -> tuple[np.ndarray, np.ndarray]:
    """``(fit_rows, report_rows)`` as index arrays: every row twice without a fraction, else the split's two sides."""
    if held_out_fraction is None:
        every_row = np.arange(len(dataset))
        return every_row, every_row
    train, held_out = _episode_masks(dataset, held_out_fraction, split_seed, owner)
    return np.flatnonzero(train), np.flatnonzero(held_out)


def _initial_rows(dataset: OfflineDataset, report_rows: np.ndarray) -> np.ndarray:
    """The rows among ``report_rows`` that start an episode."""
    return report_rows[np.isin(report_rows, dataset.episode_starts())]


def _bootstrap_mask(dataset: OfflineDataset) -> np.ndarray:
    """1 − d with d = terminal and not timeout: timeouts bootstrap, terminals do not (the replay buffer's rule)."""
    return 1.0 - (dataset.terminals & ~dataset.timeouts).astype(np.float32)


# --------------------------------------------------------------------------------------------------
# The model's deterministic policy and critic, over many rows at once
# --------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _evaluating(module: Any) -> Iterator[None]:
    """``torch.no_grad()`` with ``module`` (a policy) in eval mode, its previous mode restored afterwards."""
    was_training = bool(getattr(module, "training", False))
    set_mode = getattr(module, "set_training_mode", None)
    if callable(set_mode):
        set_mode(False)
    try:
        with th.no_grad():
            yield
    finally:
        if callable(set_mode):
            set_mode(was_training)


def _policy_of(model: Any) -> Any:
    return getattr(model, "policy", model)


def _device_of(model: Any) -> th.device:
    device = getattr(model, "device", None)
    if device is None:
        device = getattr(_policy_of(model), "device", "cpu")
    return th.device(device)


class DeterministicPolicy:
    """The model's deterministic action, as [-1, 1]-scaled actions for arrays of raw observations.

    - A policy of this package (CBEAR, BEAR, HybridBEAR): its ``test_time_action`` on observations z-scored with its
      own statistics, in batches of ``batch_size`` rows. Its "argmax_q" and "classifier" rules (BEAR's default) draw
      ``n_test_samples`` candidates from a generator seeded afresh on every call, so that a candidate's noise depends
      on the state's place in the batch, and an env's single-state ``predict`` gives every state the same noise, the
      first draws of that generator. That is the policy evaluated here, for all states at once: those first draws for
      every state, the candidates tanh(μ(s) + σ(s)·ε_i) and the policy's own scores of them (``_candidate_scores``,
      the one definition of each rule); equal to one ``predict`` per state up to float rounding, at the cost of one
      batched call instead of one call per state (measured: 45 s for BEAR's 100 000 rows state by state, one core).
    - Anything else with ``predict(observations, deterministic=True)`` (an SB3 model or policy): ``predict`` on
      batches of ``batch_size`` rows; its env-unit actions are scaled to [-1, 1] with the action bounds.

    :param model: the model (or policy) to evaluate
    :param action_space: its Box action space (the scaling's bounds)
    :param batch_size: rows per call
    :raises TypeError: the model has no deterministic policy to call
    :raises ValueError: the policy gave two different actions for the same states
    """

    def __init__(self, model: Any, action_space: spaces.Box, batch_size: int = DEFAULT_EVAL_BATCH) -> None:
        self.model = model
        self.policy = _policy_of(model)
        self.device = _device_of(model)
        self.batch_size = batch_size
        self.low, self.high = np.asarray(action_space.low), np.asarray(action_space.high)
        self.package_policy = isinstance(self.policy, OfflinePolicy)
        if not self.package_policy:
            predict = getattr(model, "predict", None)
            if not callable(predict):
                raise TypeError(
                    f"off-policy evaluation needs a model that acts deterministically, "
                    f"predict(observations, deterministic=True) (a CBEAR, BEAR or HybridBEAR model, an SB3 model or "
                    f"policy); {type(model).__name__} has no predict"
                )
        #: the deterministic rule draws candidate actions (BEAR's "argmax_q", CBEAR's "classifier")
        self.draws_candidates = self.package_policy and getattr(self.policy, "test_action", "mean") != "mean"

    def __call__(self, observations: np.ndarray) -> np.ndarray:
        """:param observations: ``(N, obs_dim)`` raw observations :return: ``(N, act_dim)`` float32 in [-1, 1]"""
        if len(observations) == 0:
            return np.zeros((0, len(self.low)), np.float32)
        if self.package_policy:
            with _evaluating(self.policy):
                parts = [self._package_action(observations[start : start + self.batch_size])
                         for start in range(0, len(observations), self.batch_size)]
            return np.concatenate(parts).astype(np.float32)
        parts = [self._predicted_action(observations[start : start + self.batch_size])
                 for start in range(0, len(observations), self.batch_size)]
        return scale_actions(np.concatenate(parts).astype(np.float32), self.low, self.high).copy()

    def _package_action(self, observations: np.ndarray) -> np.ndarray:
        obs = self.policy.normalize_observation(th.as_tensor(observations, dtype=th.float32, device=self.device))
        if self.draws_candidates:
            return self._best_candidate(obs).cpu().numpy()
        return self.policy.test_time_action(obs).cpu().numpy()

    def _best_candidate(self, obs: th.Tensor) -> th.Tensor:
        """``test_time_action`` of a candidate rule as a single-state call computes it, for a batch of states."""
        policy = self.policy
        n_candidates, action_dim = policy.n_test_samples, len(self.low)
        # What ``actor.sample`` draws in ``test_time_action`` for one state: (1, N, A) normals from a fresh generator.
        generator = th.Generator(device=obs.device).manual_seed(0)
        noise = th.randn((1, n_candidates, action_dim), device=obs.device, dtype=obs.dtype, generator=generator)
        mean, log_std = policy.actor.mean_log_std(obs)
        candidates, _, _ = squashed_sample(mean.unsqueeze(1), log_std.unsqueeze(1), noise)  # (B, N, A)
        best = policy._candidate_scores(obs, candidates).view(len(obs), n_candidates).argmax(dim=1)
        return candidates[th.arange(len(obs), device=obs.device), best]

    def _predicted_action(self, observations: np.ndarray) -> np.ndarray:
        try:
            actions, _ = self.model.predict(observations, deterministic=True)
        except TypeError as error:
            raise TypeError(f"off-policy evaluation calls {type(self.model).__name__}.predict(observations, "
                            f"deterministic=True), which failed: {error}") from error
        actions = np.asarray(actions, np.float32).reshape(len(observations), -1)
        if actions.shape[1] != len(self.low):
            raise ValueError(f"{type(self.model).__name__}.predict gave actions of width {actions.shape[1]}, "
                             f"the action space has {len(self.low)}")
        return np.clip(actions, self.low, self.high)

    def check_repeatable(self, observations: np.ndarray) -> None:
        """Refuse a policy whose "deterministic" action changes between two calls on the same states: FQE evaluates
        one fixed policy, and a sampling policy would be evaluated as some other one.

        :raises ValueError: the two calls disagree
        """
        probe = observations[:_REPEATABILITY_PROBE]
        first, second = self(probe), self(probe)
        if not np.array_equal(first, second):
            raise ValueError(
                f"{type(self.model).__name__}'s policy does not act deterministically: predict(observations, "
                f"deterministic=True) gave different actions for the same states (largest difference "
                f"{float(np.abs(first - second).max()):.3g}); off-policy evaluation estimates one fixed policy"
            )


class ModelCritic:
    """The model's own Q-ensemble as a function of raw observations and [-1, 1]-scaled actions, reduced by the
    ensemble mean (d3rlpy's ``predict_value``, whose default reduction is the mean).

    - A policy of this package: ``policy.critic`` on observations z-scored with the policy's statistics.
    - An SB3 actor-critic with a continuous critic (SAC, TD3): ``policy.critic``, whose Q-networks it returns as a
      tuple.

    :raises TypeError: the model has no critic
    """

    def __init__(self, model: Any, owner: str) -> None:
        self.policy = _policy_of(model)
        self.device = _device_of(model)
        self.critic = getattr(self.policy, "critic", None)
        if not callable(self.critic):
            raise TypeError(f"{owner} reads the model's own critic (policy.critic: CBEAR, BEAR, HybridBEAR, SB3's SAC "
                            f"and TD3); {type(model).__name__} has none. FQE needs no critic of the model")
        self.normalize = self.policy.normalize_observation if isinstance(self.policy, OfflinePolicy) else None

    def values(self, observations: np.ndarray, actions: np.ndarray, batch_size: int = DEFAULT_EVAL_BATCH) -> np.ndarray:
        """:return: ``(N,)`` float64 mean over the ensemble of Q(s, a)"""
        parts = []
        with _evaluating(self.policy):
            for start in range(0, len(observations), batch_size):
                obs = th.as_tensor(observations[start : start + batch_size], dtype=th.float32, device=self.device)
                act = th.as_tensor(actions[start : start + batch_size], dtype=th.float32, device=self.device)
                if self.normalize is not None:
                    obs = self.normalize(obs)
                q = self.critic(obs, act)
                q = th.stack([member.reshape(-1) for member in q]) if isinstance(q, (tuple, list)) else q
                parts.append(q.reshape(-1, len(obs)).mean(0).double().cpu().numpy())
        return np.concatenate(parts) if parts else np.zeros(0)


# --------------------------------------------------------------------------------------------------
# The cheap estimators (d3rlpy.metrics)
# --------------------------------------------------------------------------------------------------


def _cheap_setup(model: Any, dataset: Any, held_out_fraction: float | None, split_seed: int, owner: str
                 ) -> tuple[OfflineDataset, np.ndarray, DeterministicPolicy, ModelCritic]:
    dataset, _, action_space = _resolve_dataset(model, dataset, owner)
    _, report_rows = _rows_of(dataset, held_out_fraction, split_seed, owner)
    critic = ModelCritic(model, owner)
    policy = DeterministicPolicy(model, action_space)
    policy.check_repeatable(dataset.observations)
    return dataset, report_rows, policy, critic


def _mean_or_all(values: np.ndarray, per_state: bool) -> float | np.ndarray:
    return values if per_state else float(values.mean())


def td_error(model: Any, dataset: Any = None, *, held_out_fraction: float | None = None, split_seed: int = 0,
             per_state: bool = False) -> float | np.ndarray:
    """Mean squared TD error of the model's own critic, (Q(s, a) − r − γ·(1 − d)·Q(s′, π(s′)))², over the transitions
    (d3rlpy's ``TDErrorEvaluator``: the online critic on both sides, π the deterministic action, γ the model's).

    Lower is better: a critic that is consistent with the data and its own policy. It measures the critic, not the
    policy, and is meaningful on transitions the critic was not trained on (``held_out_fraction``, with a model trained
    on the split's train side).

    :param model: the model (CBEAR, BEAR, HybridBEAR, or an SB3 SAC / TD3)
    :param dataset: the transitions (an ``OfflineDataset`` or anything ``load_dataset`` reads); None: the model's own
    :param held_out_fraction: report on the held-out episodes of :func:`split_episodes` only (None: every row)
    :param split_seed: the seed of that split
    :param per_state: return every transition's squared error instead of their mean
    :return: the mean (or per-transition) squared TD error, in squared reward units
    """
    dataset, rows, policy, critic = _cheap_setup(model, dataset, held_out_fraction, split_seed, "td_error")
    gamma = float(getattr(model, "gamma", 0.99))
    low, high = policy.low, policy.high
    q = critic.values(dataset.observations[rows], scale_actions(dataset.actions[rows], low, high))
    next_observations = dataset.next_observations[rows]
    next_q = critic.values(next_observations, policy(next_observations))
    target = dataset.rewards[rows].astype(np.float64) + gamma * _bootstrap_mask(dataset)[rows] * next_q
    return _mean_or_all((q - target) ** 2, per_state)


def initial_state_value(model: Any, dataset: Any = None, *, held_out_fraction: float | None = None,
                        split_seed: int = 0, per_state: bool = False) -> float | np.ndarray:
    """Mean of the model's own Q(s₀, π(s₀)) over the episode-initial states (d3rlpy's
    ``InitialStateValueEstimationEvaluator``): the critic's own estimate of the policy's discounted return.

    Cheap, and optimistic where the critic over-estimates; higher is better.

    :param model: the model (CBEAR, BEAR, HybridBEAR, or an SB3 SAC / TD3)
    :param dataset: the data whose episode starts are used; None: the model's own
    :param held_out_fraction: the held-out episodes of :func:`split_episodes` only (None: every episode)
    :param split_seed: the seed of that split
    :param per_state: return every initial state's value instead of their mean
    :return: the mean (or per-state) value, in return units
    """
    dataset, rows, policy, critic = _cheap_setup(model, dataset, held_out_fraction, split_seed, "initial_state_value")
    observations = dataset.observations[_initial_rows(dataset, rows)]
    return _mean_or_all(critic.values(observations, policy(observations)), per_state)


def average_value(model: Any, dataset: Any = None, *, held_out_fraction: float | None = None, split_seed: int = 0,
                  per_state: bool = False) -> float | np.ndarray:
    """Mean of the model's own Q(s, π(s)) over every state of the dataset (d3rlpy's
    ``AverageValueEstimationEvaluator``); higher is better, with the caveat of :func:`initial_state_value`.

    :param model: the model (CBEAR, BEAR, HybridBEAR, or an SB3 SAC / TD3)
    :param dataset: the data; None: the model's own
    :param held_out_fraction: the held-out episodes of :func:`split_episodes` only (None: every row)
    :param split_seed: the seed of that split
    :param per_state: return every state's value instead of their mean
    :return: the mean (or per-state) value, in return units
    """
    dataset, rows, policy, critic = _cheap_setup(model, dataset, held_out_fraction, split_seed, "average_value")
    observations = dataset.observations[rows]
    return _mean_or_all(critic.values(observations, policy(observations)), per_state)


# --------------------------------------------------------------------------------------------------
# Fitted Q Evaluation
# --------------------------------------------------------------------------------------------------


class FQE:
    """Fitted Q Evaluation of a model's deterministic policy on a dataset (Le, Voloshin & Yue 2019, §4; d3rlpy's FQE).

    One gradient step: a minibatch of ``batch_size`` transitions (s, a, r, s′, d) of the fit rows, the target
    y = r/c + γ·(1 − d)·mean_j Q′_j(s′, π(s′)) from the target ensemble, and Adam on Σ_j mean (Q_j(s, a) − y)²; then
    the target ensemble follows, by Polyak averaging with ``tau`` every step, or, with ``target_update_interval``, by
    a copy every that many steps (d3rlpy's FQE). c = max|r| / (1 − γ) is the return bound (see the module docstring).

    The target averages the ensemble rather than taking its minimum: FQE evaluates a fixed policy, with no max over
    actions to push its values up, so the clipped double-Q pessimism that the algorithms need would only bias the
    estimate down. The ensemble of ``n_critics`` gives the spread of :meth:`estimate`'s ``per_critic``.

    The estimate (:meth:`estimate`) is the mean of Q(s₀, π(s₀)) over the episode-initial states, an estimate of the
    expected discounted return E[Σ_t γ^t r_t] from the dataset's start distribution (Le et al. 2019, Eq. 4.2).

    The defaults are chosen for a few thousand steps. Each Bellman backup reaches one step further into the future,
    and the target moves on a time scale of about 1/τ steps, so a fit of N steps sees roughly N·τ backups; with
    γ = 0.99 values are made over about a hundred steps. Measured on the embedded Pendulum dataset, four CBEAR
    policies (1, 100, 400, 3000 gradient steps), 3000 FQE steps each: with the algorithms' τ = 0.005 and Adam 1e-4,
    every estimate stayed near −170 whatever the policy (Spearman ρ with the true returns 0.2); τ = 0.05 with Adam
    3e-4 ranked them in order (ρ = 1.0), as did a copy every 50 steps (``target_update_interval=50``); τ = 0.05 with
    Adam 1e-4 let one estimate run to +1049 (ρ = 0.4). A long fit (30 000 steps, τ = 0.005, 64-wide networks) gives
    the same order but for the two nearly untrained policies, whose true returns are within noise of each other.

    Randomness is the estimator's own: its networks are built from ``seed`` inside a forked torch RNG and its
    minibatches are drawn from a generator seeded with ``seed``, so fitting an FQE leaves the process's (and a
    training model's) random streams where they were, and the same arguments give the same estimate.

    :param model: the model to evaluate (CBEAR, BEAR, HybridBEAR, or anything with ``predict(obs, deterministic=True)``)
    :param dataset: the data (an ``OfflineDataset`` or anything ``load_dataset`` reads); None: the model's own
    :param gamma: the discount (None: the model's ``gamma``, else 0.99)
    :param n_critics: Q-networks in the ensemble
    :param net_arch: their hidden widths ([256, 256], d3rlpy's default encoder)
    :param learning_rate: Adam's rate (d3rlpy's FQE: 1e-4; see above for 3e-4)
    :param batch_size: transitions per gradient step
    :param tau: the target's Polyak rate, used unless ``target_update_interval`` is given (see above for 0.05)
    :param target_update_interval: copy the ensemble into the target every this many steps instead (d3rlpy: 100)
    :param held_out_fraction: fit on the train side of :func:`split_episodes` and estimate on the held-out episodes'
        initial states (None: fit and estimate on the whole dataset)
    :param split_seed: the seed of that split
    :param seed: the seed of the networks and the minibatches
    :param divergence_margin: values farther outside the range of legitimate values than this many times its width
        count as divergence (see the module docstring)
    :param check_interval: gradient steps between the divergence checks of :meth:`fit` (each one a host sync)
    :param device: where to fit (None: the model's device)
    :raises SpaceMismatchError: the dataset's widths are not the model's
    :raises TypeError: the model has no deterministic policy to call
    :raises ValueError: the policy's deterministic action is not repeatable, or an argument is out of range
    """

    def __init__(
        self,
        model: Any,
        dataset: Any = None,
        *,
        gamma: float | None = None,
        n_critics: int = 2,
        net_arch: list[int] | tuple[int, ...] = (256, 256),
        learning_rate: float = 3e-4,
        batch_size: int = 256,
        tau: float = 0.05,
        target_update_interval: int | None = None,
        held_out_fraction: float | None = None,
        split_seed: int = 0,
        seed: int = 0,
        divergence_margin: float = 0.5,
        check_interval: int = 250,
        device: th.device | str | None = None,
    ) -> None:
        owner = "FQE"
        self.gamma = float(getattr(model, "gamma", 0.99) if gamma is None else gamma)
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"{owner}: gamma must be in [0, 1), got {short_repr(gamma)}")
        self.n_critics = _positive_int(owner, "n_critics", n_critics)
        self.net_arch = [_positive_int(owner, "net_arch width", width) for width in net_arch]
        self.learning_rate = _positive_real(owner, "learning_rate", learning_rate)
        self.batch_size = _positive_int(owner, "batch_size", batch_size)
        self.tau = _positive_real(owner, "tau", tau, upper=1.0)
        self.target_update_interval = (None if target_update_interval is None
                                       else _positive_int(owner, "target_update_interval", target_update_interval))
        self.divergence_margin = _positive_real(owner, "divergence_margin", divergence_margin)
        self.check_interval = _positive_int(owner, "check_interval", check_interval)
        self.seed = int(seed)
        self.held_out_fraction, self.split_seed = held_out_fraction, split_seed
        self.device = th.device(device) if device is not None else _device_of(model)

        self.model = model
        self.dataset, _, action_space = _resolve_dataset(model, dataset, owner)
        fit_rows, report_rows = _rows_of(self.dataset, held_out_fraction, split_seed, owner)
        self.fit_rows, self.report_rows = fit_rows, report_rows
        self.initial_rows = _initial_rows(self.dataset, report_rows)
        policy = DeterministicPolicy(model, action_space)
        policy.check_repeatable(self.dataset.observations)

        data = self.dataset
        rewards = data.rewards[fit_rows]
        largest_reward = float(np.abs(rewards).max()) if len(rewards) else 0.0
        #: c = max|r| / (1 − γ): no discounted return of these rewards is larger in magnitude
        self.return_bound = (largest_reward if largest_reward > 0.0 else 1.0) / (1.0 - self.gamma)
        #: the range of legitimate values: every discounted return of these rewards, and 0 (see the module docstring)
        self.value_range = (float(rewards.min(initial=0.0)) / (1.0 - self.gamma),
                            float(rewards.max(initial=0.0)) / (1.0 - self.gamma))
        width = max(self.value_range[1] - self.value_range[0], self.return_bound)
        #: an estimate, or a minibatch's mean value during a fit, outside these bounds is divergence
        self.divergence_bounds = (self.value_range[0] - self.divergence_margin * width,
                                  self.value_range[1] + self.divergence_margin * width)
        self.obs_mean, self.obs_std = _mean_std(data.observations[fit_rows])

        def tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.ascontiguousarray(array), dtype=th.float32, device=self.device)

        # π is fixed: its action at every next state and every initial state, once (see the module docstring).
        self._obs = tensor(self._normalize(data.observations[fit_rows]))
        self._actions = tensor(scale_actions(data.actions[fit_rows], policy.low, policy.high))
        self._next_obs = tensor(self._normalize(data.next_observations[fit_rows]))
        self._next_actions = tensor(policy(data.next_observations[fit_rows]))
        self._scaled_rewards = tensor(rewards / self.return_bound)
        self._bootstrap = tensor(_bootstrap_mask(data)[fit_rows])
        self._initial_obs = tensor(self._normalize(data.observations[self.initial_rows]))
        self._initial_actions = tensor(policy(data.observations[self.initial_rows]))
        self._policy = policy

        with th.random.fork_rng(devices=_cuda_devices(self.device)):
            th.manual_seed(self.seed)
            self.q = QEnsemble(data.observation_dim, data.action_dim, self.n_critics, list(self.net_arch)).to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        # The fused kernel updates every tensor in one call (as the package's own optimizers do); same arithmetic.
        self.optimizer = th.optim.Adam(self.q.parameters(), lr=self.learning_rate, fused=True)
        self._generator = th.Generator(device=self.device).manual_seed(self.seed)
        self._params, self._target_params = list(self.q.parameters()), list(self.q_target.parameters())
        #: gradient steps fitted so far
        self.n_steps_fitted = 0
        #: whether a check found the values diverged (the error was raised)
        self.diverged = False
        #: the mean TD loss (in c-scaled units, Σ over the ensemble) of the last ``check_interval`` steps
        self.last_loss: float | None = None

    def _normalize(self, observations: np.ndarray) -> np.ndarray:
        return (observations - self.obs_mean) / self.obs_std

    # ------------------------------------------------------------------ fitting
    def fit(self, n_steps: int) -> FQE:
        """``n_steps`` more gradient steps (a later call goes on from where this one ended).

        :param n_steps: gradient steps, an integer >= 1
        :return: ``self``, so that ``FQE(model, dataset).fit(3000).estimate()`` reads as one line
        :raises FQEDivergenceError: at a check (every ``check_interval`` steps, and at the end), the loss is NaN or the
            batch's values left ``divergence_bounds``
        """
        n_steps = _positive_int("FQE.fit", "n_steps", n_steps)
        n_rows = self._obs.shape[0]
        loss_sum = th.zeros((), device=self.device)
        # The lowest and highest batch mean of the values since the last check (on the device: no host sync per step).
        extremes = th.zeros(2, device=self.device)
        steps_since_check = 0
        self.q.train()
        with th.enable_grad():  # FQE may be fitted inside a caller's no_grad (a callback's evaluation)
            for _ in range(n_steps):
                rows = th.randint(n_rows, (self.batch_size,), device=self.device, generator=self._generator)
                with th.no_grad():
                    next_value = self.q_target(self._next_obs[rows], self._next_actions[rows]).mean(0)
                    target = self._scaled_rewards[rows] + self.gamma * self._bootstrap[rows] * next_value
                q = self.q(self._obs[rows], self._actions[rows])  # (C, B)
                loss = (q - target).pow(2).mean(1).sum()
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                self.n_steps_fitted += 1
                self._update_target()
                loss_sum += loss.detach()
                batch_mean = q.detach().mean()
                extremes = th.stack([th.minimum(extremes[0], batch_mean), th.maximum(extremes[1], batch_mean)])
                steps_since_check += 1
                if steps_since_check == self.check_interval:
                    self._check_fit(loss_sum / steps_since_check, extremes)
                    loss_sum.zero_()
                    extremes.zero_()
                    steps_since_check = 0
        if steps_since_check:
            self._check_fit(loss_sum / steps_since_check, extremes)
        self.q.eval()
        return self

    def _update_target(self) -> None:
        if self.target_update_interval is None:
            soft_update(self._target_params, self._params, self.tau)
        elif self.n_steps_fitted % self.target_update_interval == 0:
            self.q_target.load_state_dict(self.q.state_dict())

    def _check_fit(self, mean_loss: th.Tensor, extremes: th.Tensor) -> None:
        self.last_loss = float(mean_loss)
        low, high = (float(value) * self.return_bound for value in extremes.cpu())
        if not math.isfinite(self.last_loss):
            self._diverged(f"at gradient step {self.n_steps_fitted} its TD loss is {self.last_loss}")
        if not _within(low, high, self.divergence_bounds):
            self._diverged(f"at gradient step {self.n_steps_fitted} the batch means of its values reached "
                           f"[{low:.4g}, {high:.4g}] (mean TD loss {self.last_loss:.4g})", self.divergence_bounds)

    def _diverged(self, what: str, bounds: tuple[float, float] | None = None) -> None:
        self.diverged = True
        low, high = self.value_range
        outside = "" if bounds is None else f", outside [{bounds[0]:.4g}, {bounds[1]:.4g}]"
        raise FQEDivergenceError(
            f"FQE diverged: {what}{outside}; the dataset's rewards give discounted returns in [{low:.4g}, {high:.4g}] "
            f"(γ = {self.gamma:g}). Lower learning_rate, or fit with a slower target (smaller tau, larger "
            f"target_update_interval)"
        )

    # ------------------------------------------------------------------ estimates
    def _values(self, obs: th.Tensor, actions: th.Tensor) -> np.ndarray:
        """(C, N) values of the ensemble in return units, float64."""
        if self.n_steps_fitted == 0:
            raise RuntimeError("FQE: no estimate before fit(n_steps)")
        parts = []
        was_training = self.q.training
        self.q.eval()
        with th.no_grad():
            for start in range(0, obs.shape[0], DEFAULT_EVAL_BATCH):
                stop = start + DEFAULT_EVAL_BATCH
                parts.append(self.q(obs[start:stop], actions[start:stop]).double().cpu().numpy())
        self.q.train(was_training)
        values = (np.concatenate(parts, axis=1) if parts else np.zeros((self.n_critics, 0))) * self.return_bound
        finite = np.isfinite(values)
        if not finite.all():
            self._diverged(f"{int((~finite).sum())} of its {values.size} values are NaN or infinite")
        return values

    def estimate(self, per_state: bool = False, per_critic: bool = False) -> float | np.ndarray:
        """The estimated discounted return of the model's deterministic policy: the mean over the episode-initial states
        (of the held-out episodes, with ``held_out_fraction``) of the ensemble's mean Q(s₀, π(s₀)).

        :param per_state: return each initial state's value, ``(n_initial_states,)`` (the spread of the estimate over
            the start distribution), instead of their mean
        :param per_critic: with ``per_state``, each critic's value, ``(n_critics, n_initial_states)`` (the ensemble's
            disagreement); alone, each critic's mean, ``(n_critics,)``
        :return: the estimate, in the dataset's reward units
        :raises FQEDivergenceError: a value is NaN, or the estimate is outside ``divergence_bounds``
        :raises RuntimeError: before :meth:`fit`
        """
        values = self._values(self._initial_obs, self._initial_actions)
        estimate = float(values.mean())
        if not _within(estimate, estimate, self.divergence_bounds):
            self._diverged(f"its estimate is {estimate:.4g}", self.divergence_bounds)
        if per_critic:
            return values if per_state else values.mean(1)
        mean_over_critics = values.mean(0)
        return mean_over_critics if per_state else float(mean_over_critics.mean())

    @property
    def mean_episode_length(self) -> float:
        """The dataset's mean episode length (rows per episode), used by :meth:`normalized_estimate`."""
        return float(self.dataset.episode_lengths().mean())

    def undiscounted_estimate(self) -> float:
        """The estimate as an episode return: (1 − γ)·V̂ (the average discounted reward per step) times the dataset's
        mean episode length T.

        Exact for a policy whose reward per step is constant, and an approximation otherwise (a policy that pays early
        and then does well is weighted by its early steps); it exists to put the estimate on the scale of the
        reference returns, not to stand for an env evaluation.
        """
        return self.estimate() * (1.0 - self.gamma) * self.mean_episode_length

    def normalized_estimate(self) -> float | None:
        """:meth:`undiscounted_estimate` as a normalized score, ``100·(R − R_random) / (R_expert − R_random)``
        (``sb3_cbear.data.scores``), or None where the dataset has no reference returns."""
        references = reference_returns_for(self.dataset.env_id, self.dataset)
        if references is None:
            return None
        return normalize_return(self.undiscounted_estimate(), *references)

    def bellman_error(self) -> float:
        """FQE's own mean squared TD error, in squared reward units, on the rows it reports on: the held-out
        episodes' transitions with ``held_out_fraction`` (how well its fit generalizes), else every row.

        The target uses the fitted ensemble on both sides, Q(s, a) against r + γ·(1 − d)·Q(s′, π(s′)) (means over
        the ensemble), as :func:`td_error` does for the model's own critic.
        """
        data, rows = self.dataset, self.report_rows
        low, high = self._policy.low, self._policy.high

        def tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(np.ascontiguousarray(array), dtype=th.float32, device=self.device)

        q = self._values(tensor(self._normalize(data.observations[rows])),
                         tensor(scale_actions(data.actions[rows], low, high))).mean(0)
        next_q = self._values(tensor(self._normalize(data.next_observations[rows])),
                              tensor(self._policy(data.next_observations[rows]))).mean(0)
        target = data.rewards[rows].astype(np.float64) + self.gamma * _bootstrap_mask(data)[rows] * next_q
        return float(np.mean((q - target) ** 2))

    def __repr__(self) -> str:
        return (f"FQE(model={type(self.model).__name__}, dataset={self.dataset.source!r}, gamma={self.gamma:g}, "
                f"n_steps_fitted={self.n_steps_fitted})")


def _within(low: float, high: float, bounds: tuple[float, float]) -> bool:
    """Whether [low, high] is finite and inside ``bounds``."""
    return math.isfinite(low) and math.isfinite(high) and bounds[0] <= low and high <= bounds[1]


def _mean_std(observations: np.ndarray, min_std: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std (floored, as ``OfflineDataset.observation_mean_std``), float32."""
    mean = observations.astype(np.float64).mean(axis=0)
    std = np.maximum(observations.astype(np.float64).std(axis=0), min_std)
    return mean.astype(np.float32), std.astype(np.float32)


def _cuda_devices(device: th.device) -> list[int]:
    """The CUDA device whose generator ``fork_rng`` must save, or none."""
    if device.type == "cuda" and th.cuda.is_available():
        return [device.index if device.index is not None else th.cuda.current_device()]
    return []

