"""What BEAR, CBEAR and HybridBEAR share: the dataset, the replay buffer, an env-free learn loop, the critic ensemble's
update and target, observation normalization, logging and the divergence guard.

Each algorithm subclass adds its constraint(s) and writes ``_train_step`` (critic, constraint models, actor, target),
readable top to bottom in its own file.
"""

from __future__ import annotations

import contextlib
import io
import pathlib
import sys
import time
from collections import deque
from collections.abc import Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import configure_logger

from sb3_cbear.common.members import SINGLE, Members
from sb3_cbear.common.policies import OfflinePolicy
from sb3_cbear.common.registry import register_algorithm
from sb3_cbear.common.serialization import keep_optimizer_settings, load_model, read_model_zip, save_model
from sb3_cbear.common.utils import configure_cpu_allocator, optimizer_step, soft_update
from sb3_cbear.common.validation import (
    LEARN_CHECKS,
    OFFLINE_CHECKS,
    Check,
    check_arguments,
    check_network_memory,
    check_policy_kwargs,
    check_spaces,
    check_total_timesteps,
    warn_if_device_unavailable,
)
from sb3_cbear.data import OfflineDataset, OfflineReplayBuffer, load_dataset

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")

DatasetSpec = str | pathlib.Path | OfflineDataset | ReplayBuffer


class DivergenceError(RuntimeError):
    """A loss became NaN or infinite: training stops instead of carrying on with broken weights."""


class OfflineProgressBarCallback(ProgressBarCallback):
    """SB3's progress bar, advancing one tick per gradient step; works with no env attached."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True


class OfflineAlgorithm(OffPolicyAlgorithm):
    """Base of the offline actor-critic algorithms: trains from a fixed dataset, never steps the env.

    ``learn(total_timesteps)`` counts gradient steps: each one is one timestep and one ``callback.on_step()``, so
    EvalCallback, CheckpointCallback and the progress bar behave as in online SB3 (``callback.n_calls ==
    model.num_timesteps``).

    :param policy: policy class or alias ("MlpPolicy")
    :param env: the environment (optional for training; needed by evaluation callbacks). Its spaces must match the
        dataset's; without an env the spaces come from the dataset's metadata.
    :param dataset: a path (.hdf5, .npz), a Minari id, an ``OfflineDataset`` or an SB3 ``ReplayBuffer``; or None and
        given later with ``load_dataset``
    :param learning_rate: learning rate (or schedule) of the critic and the constraint models (3e-4, §5.1)
    :param actor_learning_rate: the actor's (None: ``learning_rate``)
    :param batch_size: minibatch size (256, §5.1)
    :param tau: target soft-update rate τ_target (0.005, §5.1)
    :param gamma: discount γ (0.99, §5.1)
    :param n_critics: Q-ensemble size
    :param n_target_samples: actions sampled at s′ for the target (BEAR: 10, then max over samples)
    :param target_min_weight: λ in λ·min + (1 − λ)·max over the ensemble (BEAR 0.75; 1.0 = clipped double-Q)
    :param critic_max_grad_norm: gradient clipping of the critic (None: off)
    :param actor_max_grad_norm: gradient clipping of the actor (None: off)
    :param normalize_observations: z-score observations with the dataset's statistics (§5.1); saved in the policy
    :param clip_dataset_actions: clip dataset actions outside the action bounds (with a warning) instead of refusing
    :param policy_kwargs: extra policy arguments
    :param tensorboard_log: TensorBoard log folder
    :param verbose: 0 silent, 1 info
    :param seed: random seed
    :param device: "cpu", "cuda" or "auto"
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    policy: OfflinePolicy
    replay_buffer: OfflineReplayBuffer | None
    #: this class's own constructor arguments and their rules; each subclass sets its own table
    own_checks: ClassVar[dict[str, Check]] = OFFLINE_CHECKS

    @classmethod
    def upgrade_saved_data(cls, data: dict[str, Any], source: str) -> dict[str, Any]:
        """A model file's saved attributes (as JSON values) in this version's terms: an algorithm whose settings were
        renamed reads its earlier files here. :raises ValueError: a setting this version no longer has"""
        return data

    @classmethod
    def argument_checks(cls) -> dict[str, Check]:
        """Every constructor argument's rule, from this class up to ``OfflineAlgorithm``: the one table the
        constructors, ``load``'s keyword arguments and a saved model's values are checked against."""
        checks: dict[str, Check] = {}
        for klass in reversed(cls.__mro__):
            checks.update(vars(klass).get("own_checks", {}))
        return checks

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Register every algorithm that declares its own policy (see :mod:`sb3_cbear.common.registry`): loading a
        model zip asks the registry which algorithm saved it, so that this base never names the algorithms built on
        it."""
        super().__init_subclass__(**kwargs)
        if "policy_aliases" in cls.__dict__:
            register_algorithm(cls)

    def __init__(
        self,
        policy: str | type[OfflinePolicy],
        env: GymEnv | str | None = None,
        dataset: DatasetSpec | None = None,
        learning_rate: float | Schedule = 3e-4,
        actor_learning_rate: float | None = None,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        n_critics: int = 2,
        n_target_samples: int = 1,
        target_min_weight: float = 1.0,
        critic_max_grad_norm: float | None = 1.0,
        actor_max_grad_norm: float | None = 0.5,
        normalize_observations: bool = True,
        clip_dataset_actions: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        owner = type(self).__name__
        check_arguments(owner, OFFLINE_CHECKS, locals())
        warn_if_device_unavailable(owner, device)
        if env is not None:
            # Made here (SB3 would make it inside super().__init__) so unsupported spaces are refused with a message,
            # not SB3's bare assert or its "use MultiInputPolicy" (a policy this package does not have).
            env = maybe_make_env(env, verbose)
            check_spaces(owner, env.observation_space, env.action_space, "the env")
        policy_class = self.policy_aliases.get(policy) if isinstance(policy, str) else policy
        if isinstance(policy_class, type):  # (an unknown policy name is SB3's error)
            check_policy_kwargs(owner, policy_class, policy_kwargs or {})
        policy_kwargs = dict(policy_kwargs or {})
        # Network-shape arguments belong to the policy (saved with it, needed to rebuild it at load).
        policy_kwargs.setdefault("n_critics", n_critics)
        policy_kwargs.setdefault("actor_learning_rate", actor_learning_rate)
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate,
            buffer_size=1,  # unused: the buffer is sized to the dataset
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        self.n_target_samples = n_target_samples
        self.target_min_weight = target_min_weight
        self.critic_max_grad_norm = critic_max_grad_norm
        self.actor_max_grad_norm = actor_max_grad_norm
        self.normalize_observations = normalize_observations
        self.clip_dataset_actions = clip_dataset_actions
        self.dataset: OfflineDataset | DatasetSpec | None = dataset
        self._obs_stats_fitted = False
        self.dataset_reference_returns: tuple[float, float] | None = None
        self.dataset_env_id: str | None = None
        self._stats_names: list[str] = []
        if _init_setup_model:
            if self.env is None:
                if dataset is None:
                    raise ValueError(
                        f"{type(self).__name__} needs an env or a dataset to know the observation and action spaces: "
                        f"pass env=..., dataset=..., or both"
                    )
                self.dataset = self._resolve_dataset(dataset)
                self.observation_space, self.action_space = self.dataset.infer_spaces()
                self.n_envs = 1
            self._setup_model()

    # ----------------------------------------------------------------------------------------------------------
    # model and data
    # ----------------------------------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        # before anything is allocated, here and when a saved model is loaded (its batch_size may come from load)
        check_network_memory(type(self).__name__, int(np.prod(self.observation_space.shape)),
                             int(np.prod(self.action_space.shape)), self._policy_arguments(), self.batch_size,
                             self.n_target_samples)
        if self.device.type == "cpu":
            configure_cpu_allocator()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self._policy_arguments()
        ).to(self.device)
        self._members = SINGLE
        self._point_at_networks()
        # The model's own torch stream starts where a straight run's would: right after its networks were built.
        self._torch_rng_state = th.get_rng_state()
        self._owns_rng = False
        self.replay_buffer = None
        self._reset_stats()
        if not hasattr(self, "_logger"):
            # A silent logger so ``train()`` works before any ``learn()`` (learn configures the real one).
            self._logger = Logger(folder=None, output_formats=[])
        if self.dataset is not None:
            self.load_dataset(self.dataset)
        self._setup_constraints()

    def _point_at_networks(self) -> None:
        """The algorithm's short names and cached parameter lists of the policy's networks."""
        self.actor, self.critic, self.critic_target = self.policy.actor, self.policy.critic, self.policy.critic_target
        self._actor_params = list(self.actor.parameters())
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())

    def _bind_networks(self, members: Members) -> None:
        """Train on the policy's networks as they now are: one model's own (``SINGLE``), or K members stacked into
        this model's policy by ``common/stacking.py``; the constraint objects are rebuilt on them."""
        self._members = members
        self._point_at_networks()
        self._setup_constraints()

    def _stacked_network_names(self) -> list[str]:
        """The policy's networks (attribute names) that K members each have their own of."""
        names = ["actor", "critic", "critic_target"]
        return names + [name for name in ("actor_target", "classifier", "vae") if hasattr(self.policy, name)]

    def _member_tensors(self) -> dict[str, str | None]:
        """Leaf tensors outside the policy that each member has its own of (BEAR's log α), by attribute name, with the
        attribute name of the optimizer that trains each (or None)."""
        return {}

    def _policy_arguments(self) -> dict[str, Any]:
        """The policy's keyword arguments: the user's plus what the algorithm fixes (its extra networks)."""
        return dict(self.policy_kwargs)

    def _setup_constraints(self) -> None:
        """Build the algorithm's constraint objects (they reference the policy's networks)."""

    def _resolve_dataset(self, spec: DatasetSpec) -> OfflineDataset:
        dataset = load_dataset(spec)
        if hasattr(self, "observation_space") and hasattr(self, "action_space"):
            dataset = dataset.check_spaces(self.observation_space, self.action_space, clip_actions=self.clip_dataset_actions)
        return dataset

    def load_dataset(self, spec: DatasetSpec) -> OfflineDataset:
        """Attach a dataset (path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``) to train on.

        Observation statistics are fitted on it unless the model already has fitted ones (a loaded or trained model
        keeps the normalization it was trained with).
        """
        dataset = self._resolve_dataset(spec)
        self.dataset = dataset
        # Kept in the zip (the dataset is not) so a loaded model still knows how to normalize its returns.
        references = dataset.reference_returns()
        self.dataset_reference_returns = None if references is None else tuple(float(r) for r in references)
        self.dataset_env_id = dataset.env_id
        if not self._obs_stats_fitted:
            if self.normalize_observations:
                mean, std = dataset.observation_mean_std()
            else:
                mean, std = np.zeros(dataset.observation_dim, np.float32), np.ones(dataset.observation_dim, np.float32)
            self.policy.set_observation_statistics(mean, std)
            self._obs_stats_fitted = True
        self.replay_buffer = None  # rebuilt lazily with this dataset
        return dataset

    def load_replay_buffer(
        self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True, trust_pickle: bool = False
    ) -> None:
        """Load an SB3 replay-buffer pickle as the dataset. Pickles can run code: refused unless ``trust_pickle=True``."""
        self.load_dataset(
            OfflineDataset.from_replay_buffer_file(path, trust_pickle=trust_pickle, action_space=self.action_space)
        )

    def ensure_replay_buffer(self) -> OfflineReplayBuffer:
        """The replay buffer of the attached dataset (normalized observations, actions in [-1, 1]), built once."""
        if self.replay_buffer is None:
            if self.dataset is None:
                self._dataset_from_env()
            assert isinstance(self.dataset, OfflineDataset)
            self.replay_buffer = OfflineReplayBuffer.from_dataset(
                self.dataset,
                self.observation_space,
                self.action_space,
                device=self.device,
                obs_mean=self.policy.obs_mean.cpu().numpy(),
                obs_std=self.policy.obs_std.cpu().numpy(),
            )
            self._on_replay_buffer_ready()
        return self.replay_buffer

    def _on_replay_buffer_ready(self) -> None:
        """Hook for structures built once on the buffer (CBEAR's neighbor index)."""

    def _dataset_from_env(self) -> None:
        env = self.get_env()
        get_dataset = None
        if env is not None:
            get_dataset = getattr(env.unwrapped, "get_dataset", None) if hasattr(env, "unwrapped") else None
            if get_dataset is None:
                try:
                    get_dataset = env.get_attr("get_dataset")[0]
                except AttributeError:
                    get_dataset = None
        if get_dataset is None:
            raise ValueError(
                f"{type(self).__name__} has no dataset to train on. Give one with "
                f"{type(self).__name__}('MlpPolicy', env, dataset='path/to/data.hdf5' or a Minari id), "
                f"model.load_dataset(spec), model.load_replay_buffer(path, trust_pickle=True), "
                f"or use an env that offers D4RL's get_dataset()"
            )
        arrays = get_dataset()
        self.load_dataset(
            OfflineDataset.from_arrays(
                arrays["observations"],
                arrays["actions"],
                arrays["rewards"],
                arrays["terminals"],
                timeouts=arrays.get("timeouts"),
                next_observations=arrays.get("next_observations"),
                source="env.get_dataset()",
            )
        )

    def _excluded_save_params(self) -> list[str]:
        # The dataset is never pickled into the zip; neither are the constraint objects and cached parameter lists,
        # which only reference networks that policy.pth already holds.
        return [
            *super()._excluded_save_params(),
            "dataset",
            "actor",
            "critic",
            "critic_target",
            "_actor_params",
            "_critic_params",
            "_critic_target_params",
            "_stats_sum",
            "_stats_count",
            "_first_nonfinite_step",
            "_torch_rng_state",  # saved in rng_state.json (serialization.save_model), not pickled
            "_owns_rng",
            "_members",
            *self._constraint_attributes(),
        ]

    def _constraint_attributes(self) -> list[str]:
        return []

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *self.policy.optimizers()], []

    # ----------------------------------------------------------------------------------------------------------
    # the learn loop: gradient steps only
    # ----------------------------------------------------------------------------------------------------------
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        # BaseAlgorithm._setup_learn minus the env reset (there is no rollout) and minus the env assertion.
        self.ensure_replay_buffer()
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        # The first step of this learn() follows this run's schedule, not where the previous run left it.
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        if not self._custom_logger:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, tb_log_name, reset_num_timesteps)
        return total_timesteps, self._init_callback(callback, progress_bar)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, OfflineProgressBarCallback()])
        callback.init_callback(self)
        return callback

    def learn(
        self: SelfOfflineAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineAlgorithm:
        """Train for ``total_timesteps`` gradient steps on the dataset.

        :param log_interval: gradient steps between ``dump_logs()`` (and divergence checks)
        """
        owner = type(self).__name__
        total_timesteps = check_total_timesteps(owner, total_timesteps)
        check_arguments(f"{owner}.learn", LEARN_CHECKS, locals())
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        # One swap into the model's own generator for the whole loop (not one per step); see _own_rng.
        with self._own_rng():
            while self.num_timesteps < total_timesteps:
                self.train(gradient_steps=1, batch_size=self.batch_size)
                self.num_timesteps += 1
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
                if log_interval and self.num_timesteps % log_interval == 0:
                    self._check_divergence()
                    self.dump_logs()
        self._check_divergence()
        callback.on_training_end()
        return self

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding of the process-wide generators; the model's own torch stream restarts from the seeded state."""
        super().set_random_seed(seed)
        if seed is not None:
            self._torch_rng_state = th.get_rng_state()

    @contextlib.contextmanager
    def _own_rng(self) -> Iterator[None]:
        """Training draws (minibatch indices, policy noise, partner choice ...) from the model's own torch stream.

        The process's CPU generator is swapped for the model's state on entry and back on exit, so that a model's
        randomness is its own: ``learn → save → load → learn`` equals a straight run even when other models trained
        in the process in between, and training a model leaves the process's generator where it was. (CUDA devices
        keep drawing from the process's CUDA generator.)
        """
        if self._owns_rng:  # nested (train inside learn): already swapped
            yield
            return
        outer = th.get_rng_state()
        th.set_rng_state(self._torch_rng_state)
        self._owns_rng = True
        try:
            yield
        finally:
            self._owns_rng = False
            self._torch_rng_state = th.get_rng_state()
            th.set_rng_state(outer)

    def torch_rng_state(self) -> th.Tensor:
        """The model's own torch stream as it stands (live while training, e.g. for a checkpoint saved by a callback)."""
        return th.get_rng_state() if self._owns_rng else self._torch_rng_state

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """``gradient_steps`` updates on minibatches of the dataset (also usable without ``learn``)."""
        with self._own_rng():
            self._train(gradient_steps, batch_size)

    def _train(self, gradient_steps: int, batch_size: int) -> None:
        buffer = self.ensure_replay_buffer()
        self.policy.set_training_mode(True)
        self._update_learning_rate(list(self.policy.optimizers().values()))
        for _ in range(gradient_steps):
            indices = self._minibatch_indices(buffer, batch_size)
            stats = self._train_step(buffer.get_samples(indices), indices)
            self._n_updates += 1
            self._accumulate(stats)

    def _minibatch_indices(self, buffer, batch_size: int) -> th.Tensor:
        """The dataset rows of one gradient step: ``batch_size`` uniform draws (CBEAR's ``partners_in_batch`` differs);
        K stacked members draw ``batch_size`` each."""
        return buffer.sample_indices(batch_size, self._members)

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        """One gradient step of every network. :return: scalar tensors to log (no host sync here)."""
        raise NotImplementedError

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        # Each optimizer follows the schedule from its own starting rate (the actor's may differ).
        if not isinstance(optimizers, list):
            optimizers = [optimizers]
        scale = self.lr_schedule(self._current_progress_remaining) / max(self.lr_schedule(1.0), 1e-12)
        for optimizer in optimizers:
            for group in optimizer.param_groups:
                group["lr"] = group.get("base_lr", group["lr"]) * scale
        self.logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))

    # ----------------------------------------------------------------------------------------------------------
    # shared pieces of every train step
    # ----------------------------------------------------------------------------------------------------------
    @th.no_grad()
    def _td_target(self, batch) -> th.Tensor:
        """y = r + γ·(1 − d)·V(s′) with V from the target ensemble (Algorithm 1 UpdateQNetwork; BEAR's target).

        V(s′) = max over ``n_target_samples`` actions a′ ~ π(·|s′) of λ·min_j Q′_j(s′, a′) + (1 − λ)·max_j Q′_j(s′, a′).
        With one sample and λ = 1 this is the clipped double-Q target r + γ·min_j Q′_j(s′, a′), a′ ~ π(s′); the paper's
        Algorithm 1 writes Q′(s′, π(s′)) for a single Q′, and we sample π rather than take its mean because the
        policy is stochastic (as in SAC and BEAR). Timeouts bootstrap, terminals do not (``dones`` excludes timeouts).
        """
        next_obs = batch.next_observations
        n = self.n_target_samples
        if n == 1:
            q = self.critic_target(next_obs, self._target_action(next_obs))  # (C, B)
        else:
            next_actions, _, _ = self.actor.sample(next_obs, n)  # (B, n, A)
            q = self.critic_target(next_obs.repeat_interleave(n, 0), next_actions.flatten(0, 1))  # (C, B·n)
        mixed = q.min(0).values if self.target_min_weight == 1.0 else (
            self.target_min_weight * q.min(0).values + (1.0 - self.target_min_weight) * q.max(0).values
        )
        next_value = mixed.view(-1, n).max(1).values
        return batch.rewards.squeeze(-1) + self.gamma * (1.0 - batch.dones.squeeze(-1)) * next_value

    def _target_action(self, next_obs: th.Tensor) -> th.Tensor:
        """The one action a′ at s′ of a single-sample target: a′ ~ π(·|s′) (CBEAR's ``target_action`` differs)."""
        return self.actor.action(next_obs, deterministic=False)

    def _update_critic(self, batch) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """One step of the Q-ensemble on the TD target.

        :return: (loss, mean Q, TD target), detached; CBEAR reuses the target as the Eq. 4 value of the batch rows.
        """
        target = self._td_target(batch)
        q = self.critic(batch.observations, batch.actions)  # (C, B)
        # Sum of each critic's MSE: every critic gets its own, unscaled, TD gradient (per stacked member: (K,)).
        loss = self._members.row_means((q - target).pow(2), 1).sum(0)
        optimizer_step(self.critic.optimizer, loss, self._critic_params, self.critic_max_grad_norm, self._members)
        return loss.detach(), self._members.row_means(q.detach(), 1).mean(0), target

    def _update_actor(self, loss: th.Tensor) -> None:
        optimizer_step(self.actor.optimizer, loss, self._actor_params, self.actor_max_grad_norm, self._members)

    def _update_targets(self) -> None:
        soft_update(self._critic_target_params, self._critic_params, self.tau)

    # ----------------------------------------------------------------------------------------------------------
    # logging and the divergence guard, with no host sync between logging intervals
    # ----------------------------------------------------------------------------------------------------------
    def _reset_stats(self) -> None:
        self._stats_sum: th.Tensor | None = None
        self._stats_count: th.Tensor | None = None  # steps that gave each value since the last dump, (n_values,)
        self._first_nonfinite_step: th.Tensor | None = None

    def _accumulate(self, stats: dict[str, th.Tensor]) -> None:
        """Add one step's values to the sums logged at the next dump: (n_values,) for one model, (n_values, K) for K
        stacked members, each member's own (``Members.member_means``).

        A step may give a subset of the values (CBEAR's "td3" backbone updates its policy every second step only):
        each value is then the mean over the steps that gave it."""
        if self._members.stacked:
            k = self._members.count
            for name, value in stats.items():
                if value.numel() != k:
                    raise ValueError(f"{type(self).__name__}: the logged value {name!r} must hold one value per stacked "
                                     f"member ({k}), got shape {tuple(value.shape)}")
            values = th.stack([value.reshape(k) for value in stats.values()])
        else:
            values = th.stack(list(stats.values()))
        names = list(stats)
        layout = (len(self._stats_names), *values.shape[1:])
        # (Re)start the sums on the first step, or when the layout of values changed (a model that trained stacked
        # and now trains alone starts its own sums); a value not seen before joins them.
        if self._stats_sum is None or self._stats_sum.shape != layout:
            self._stats_names, self._stats_sum = [], values.new_zeros((0, *values.shape[1:]))
            self._first_nonfinite_step = th.full(self._stats_sum.shape, -1, dtype=th.long, device=values.device)
            self._stats_count = th.zeros(0, dtype=th.long, device=values.device)
        if names != self._stats_names:
            new = [name for name in names if name not in self._stats_names]
            if new:
                extra = (len(new), *values.shape[1:])
                self._stats_names = self._stats_names + new
                self._stats_sum = th.cat([self._stats_sum, values.new_zeros(extra)])
                self._first_nonfinite_step = th.cat([self._first_nonfinite_step, th.full(
                    extra, -1, dtype=th.long, device=values.device)])
                self._stats_count = th.cat([self._stats_count, self._stats_count.new_zeros(len(new))])
        if names == self._stats_names:
            self._stats_sum += values
            self._stats_count += 1
            first_bad = self._first_nonfinite_step
        else:
            rows = th.tensor([self._stats_names.index(name) for name in names], device=values.device)
            self._stats_sum.index_add_(0, rows, values)
            self._stats_count.index_add_(0, rows, th.ones_like(rows))
            first_bad = self._first_nonfinite_step.index_select(0, rows)
        # Remember, per logged value, the first step at which it was NaN/inf: checked (one sync) at log intervals.
        newly_bad = ~th.isfinite(values) & (first_bad < 0)
        first_bad = th.where(newly_bad, self._n_updates, first_bad)
        if names == self._stats_names:
            self._first_nonfinite_step = first_bad
        else:
            self._first_nonfinite_step.index_copy_(0, rows, first_bad)

    def has_unlogged_values(self) -> bool:
        """Training values were accumulated since the last ``dump_logs`` (a final row would not be empty)."""
        return self._stats_count is not None and bool((self._stats_count > 0).any())

    def logged_mean(self, name: str) -> float | None:
        """The mean of train value ``name`` since the last ``dump_logs`` (the members' mean when stacked), or None."""
        if name not in self._stats_names or self._stats_sum is None or self._stats_count is None:
            return None
        row = self._stats_names.index(name)
        count = int(self._stats_count[row])
        return float(self._stats_sum[row].mean() / count) if count else None

    def _check_divergence(self) -> None:
        if self._first_nonfinite_step is None:
            return
        steps = self._first_nonfinite_step.cpu().numpy()
        if (steps >= 0).any():
            first = int(steps[steps >= 0].min())
            at_first = steps == first  # (n_values,), or (n_values, K) for stacked members
            names = [name for name, bad in zip(self._stats_names, at_first, strict=True) if bad.any()]
            where = ""
            if self._members.stacked:
                bad = [k for k in range(self._members.count) if at_first[:, k].any()]
                seeds = [self._members.seeds[k] for k in bad]
                which = (f"seed{'s' if len(bad) > 1 else ''} {', '.join(map(str, seeds))}" if None not in seeds
                         else f"member{'s' if len(bad) > 1 else ''} {', '.join(map(str, bad))}")
                where = f" (in {which} of the {self._members.count} seeds trained together)"
            raise DivergenceError(
                f"{type(self).__name__}: {', '.join(names)} became NaN or infinite at gradient step {first}{where}; "
                f"training stopped. Check the dataset for extreme values, lower the learning rate or enable gradient "
                f"clipping."
            )

    def dump_logs(self) -> None:
        """Log the means of the train-step values since the last dump, and gradient steps per second.

        K stacked members: this model's logger gets the members' means; member k's logger (``Members.loggers``), where
        one is given, gets member k's own values, the row its single run would write.
        """
        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        steps = self.num_timesteps - self._num_timesteps_at_start
        means = None
        if self._stats_sum is not None and self._stats_count is not None and self.has_unlogged_values():
            count = self._stats_count.view(-1, *([1] * (self._stats_sum.dim() - 1)))
            # A value no step gave since the last dump (a delayed update's, with log_interval 1) is NaN: not written.
            means = (self._stats_sum / count.clamp(min=1)).masked_fill(count == 0, float("nan")).cpu().numpy()
            self._stats_sum.zero_()
            self._stats_count.zero_()
        # (logger, its values): this model's (one model's own; K members' means), then each member logger's own
        own = means if means is None or means.ndim == 1 else means.mean(1)
        rows = [(self.logger, own), *((logger, None if means is None else means[:, k])
                                      for k, logger in enumerate(self._members.loggers) if logger is not None)]
        for logger, values in rows:
            logger.record("time/gradient_steps", self.num_timesteps, exclude="tensorboard")
            logger.record("time/gradient_steps_per_second", steps / elapsed)
            logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
            logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
            if logger is not self.logger:  # the lead's logger got it from _update_learning_rate
                logger.record("train/learning_rate", self.lr_schedule(self._current_progress_remaining))
            if values is not None:
                for name, value in zip(self._stats_names, values, strict=True):
                    if not np.isnan(value):
                        logger.record(f"train/{name}", float(value))
            logger.dump(step=self.num_timesteps)

    # --- saving and loading (see common/serialization.py) ---
    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Any = None,
        include: Any = None,
    ) -> None:
        """SB3's zip plus the RNG states (``rng_state.json``), written atomically (temp file, then ``os.replace``)."""
        save_model(self, path, exclude=exclude, include=include)

    # Forwarding would restate its signature: load_model is the method itself (signature and docstring).
    load = classmethod(load_model)  # type: ignore[assignment]

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, with a zip read under the checks of ``common/serialization.py`` (its tensor
        entries must be this model's, each under the size caps), and the model's own optimizer settings kept: the
        optimizers' state (Adam's moments and step counts) comes from the parameters, their settings (rates from
        ``learning_rate``, ``actor_learning_rate``, BEAR's ``alpha_learning_rate``; weight decay ...) from the model,
        not from the checkpoint.

        :param load_path_or_dict: a model zip (path or binary file) or a dict of state dicts (``get_parameters()``)
        :param exact_match: every state dict of the model must be given
        :param device: where the tensors are loaded
        """
        params = load_path_or_dict
        if not isinstance(params, dict):
            names = self._get_torch_save_params()[0]
            params = read_model_zip(params, load_data=False, device=device, parameters=names, exact=exact_match).params
        with keep_optimizer_settings(self):
            super().set_parameters(params, exact_match=exact_match, device=device)
