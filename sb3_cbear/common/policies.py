"""The base of the policies that bundle every network of an offline algorithm, so SB3's zip saves them in one
``policy.pth``.

Here: the actor and the critic ensemble (+ targets) every algorithm has, each with its optimizer hanging off the module
(``policy.actor.optimizer`` ...). Each algorithm's policy module builds its constraint's networks itself
(``cbear/policies.py``: the pairwise classifier; ``bear/policies.py``: the behavior VAE; ``hybrid/policies.py``: both)
in :meth:`OfflinePolicy._build_constraint_networks`. Observation z-score statistics (paper §5.1) are registered
buffers, fitted on the dataset once and then saved with the weights, so ``predict`` on a loaded model normalizes raw
env observations exactly as training did.
"""

from __future__ import annotations

import copy
import io
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import get_device

from sb3_cbear.common.networks import QEnsemble, TanhGaussianActor
from sb3_cbear.common.validation import check_one_of
from sb3_cbear.fileio import atomic_write_bytes

SelfOfflinePolicy = TypeVar("SelfOfflinePolicy", bound="OfflinePolicy")


def _box_to_tensors(space: spaces.Box) -> dict[str, Any]:
    return {"low": th.as_tensor(space.low), "high": th.as_tensor(space.high), "dtype": str(space.dtype)}


def _box_from_tensors(saved: dict[str, Any]) -> spaces.Box:
    return spaces.Box(low=saved["low"].numpy(), high=saved["high"].numpy(), dtype=np.dtype(saved["dtype"]))


class OfflinePolicy(BasePolicy):
    """Actor + Q-ensemble (+ target), and what the algorithm's policy class adds (classifier, VAE).

    :param observation_space: observation space (a flat Box)
    :param action_space: action space (a Box; actions are handled in [-1, 1] inside)
    :param lr_schedule: learning-rate schedule of the critic, the classifier and the VAE
    :param actor_learning_rate: the actor's initial learning rate (None: the schedule's)
    :param actor_weight_decay: decoupled weight decay of the actor's optimizer (0: none; Adam with
        ``decoupled_weight_decay=True``, i.e. AdamW)
    :param net_arch: hidden widths of actor and critics, a list or {"pi": [...], "qf": [...]} ([256, 256], §5.1)
    :param n_critics: Q-ensemble size
    :param classifier_net_arch: the pairwise classifier's hidden widths ([256, 256, 128], §5.1), for a policy that has
        one (CBEAR, HybridBEAR); accepted and unused by the others, so one ``policy_kwargs`` serves every algorithm
    :param use_actor_target: keep a Polyak-averaged copy of the actor (``actor_target``, no optimizer) for the TD
        target, as TD3 does (CBEAR's ``target_actor``)
    :param vae_net_arch: the behavior VAE's encoder and decoder widths ([750, 750], BEAR authors), for a policy that
        has one (BEAR, HybridBEAR); accepted and unused by the others
    :param vae_latent_dim: the VAE's latent size (None: 2·action_dim, BEAR authors)
    :param test_action: "mean" (tanh of the Gaussian mean), "argmax_q" (BEAR's test-time rule: sample
        ``n_test_samples`` actions and take the one the critic ensemble rates highest; BEAR's default) or
        "classifier" (the same candidates, and the one that wins most of the classifier's pairwise comparisons
        against the others: the paper's "choose better actions within the support", §3.4; a policy with a classifier
        only);
        used when deterministic
    :param n_test_samples: candidates for "argmax_q" and "classifier" (BEAR authors: 10)
    :param optimizer_class: optimizer of every network (Adam, §5.1)
    :param optimizer_kwargs: its extra arguments
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        actor_learning_rate: float | None = None,
        actor_weight_decay: float = 0.0,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        n_critics: int = 2,
        classifier_net_arch: list[int] | None = None,
        use_actor_target: bool = False,
        vae_net_arch: list[int] | None = None,
        vae_latent_dim: int | None = None,
        test_action: Literal["mean", "argmax_q", "classifier"] = "mean",
        n_test_samples: int = 10,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"Offline policies need a flat Box observation space, got {observation_space}")
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"Offline policies need a Box action space, got {action_space}")
        check_one_of("test_action", test_action, ("mean", "argmax_q", "classifier"))
        if test_action == "classifier" and not self.has_classifier:
            raise ValueError(
                f"{type(self).__name__}: test_action='classifier' ranks actions with CBEAR's pairwise classifier, "
                "which this policy does not have (CBEAR's and HybridBEAR's do); use 'mean' or 'argmax_q'"
            )
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        if optimizer_kwargs is None and optimizer_class is th.optim.Adam:
            # The fused Adam kernel updates all of a module's tensors in one call (about 5% of a CBEAR step on CPU
            # against the default per-tensor loop); same arithmetic.
            self.optimizer_kwargs = {"fused": True}
        if net_arch is None:
            net_arch = [256, 256]
        self.net_arch = net_arch
        pi_arch, qf_arch = (net_arch["pi"], net_arch["qf"]) if isinstance(net_arch, dict) else (net_arch, net_arch)
        self.actor_learning_rate = actor_learning_rate
        self.actor_weight_decay = actor_weight_decay
        self.n_critics = n_critics
        self.classifier_net_arch = classifier_net_arch
        self.use_actor_target = use_actor_target
        self.vae_net_arch, self.vae_latent_dim = vae_net_arch, vae_latent_dim
        self.test_action, self.n_test_samples = test_action, n_test_samples

        obs_dim, action_dim = int(observation_space.shape[0]), int(np.prod(action_space.shape))
        self.register_buffer("obs_mean", th.zeros(obs_dim))
        self.register_buffer("obs_std", th.ones(obs_dim))

        initial_lr = lr_schedule(1.0)
        self.actor = TanhGaussianActor(obs_dim, action_dim, pi_arch)
        if use_actor_target:
            # A copy, not a fresh network: no random draw, so the streams of the other networks are unchanged.
            self.actor_target = copy.deepcopy(self.actor)
            self.actor_target.requires_grad_(False)
        self.actor.optimizer = self._make_optimizer(self.actor, actor_learning_rate or initial_lr, actor_weight_decay)
        self.critic = QEnsemble(obs_dim, action_dim, n_critics, qf_arch)
        self.critic_target = QEnsemble(obs_dim, action_dim, n_critics, qf_arch)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic.optimizer = self._make_optimizer(self.critic, initial_lr)
        # Built after the actor and critics, in the order the algorithm's policy class gives: the same random draws,
        # network by network, as when one policy class built everything behind flags.
        self._build_constraint_networks(obs_dim, action_dim, initial_lr)

    constraint_networks: ClassVar[tuple[str, ...]] = ()
    """The networks the algorithm's policy class adds, by attribute name ("classifier", "vae")."""

    @property
    def has_classifier(self) -> bool:
        """Whether the policy has CBEAR's pairwise classifier (``test_action="classifier"`` needs it)."""
        return "classifier" in self.constraint_networks

    def _build_constraint_networks(self, obs_dim: int, action_dim: int, lr: float) -> None:
        """Build the algorithm's own networks (each with its ``optimizer``): nothing here."""

    def _make_optimizer(self, module: th.nn.Module, lr: float, weight_decay: float = 0.0) -> th.optim.Optimizer:
        kwargs = dict(self.optimizer_kwargs)
        if weight_decay:
            if self.optimizer_class is th.optim.Adam:
                # Decoupled (AdamW's) decay: the weights shrink by lr·wd each step, whatever the gradient's scale.
                kwargs.update(weight_decay=weight_decay, decoupled_weight_decay=True)
            elif self.optimizer_class is th.optim.AdamW:
                kwargs.update(weight_decay=weight_decay)
            else:
                raise ValueError(
                    f"actor_weight_decay={weight_decay} needs optimizer_class Adam or AdamW, "
                    f"got {self.optimizer_class.__name__}"
                )
        optimizer = self.optimizer_class(module.parameters(), lr=lr, **kwargs)
        for group in optimizer.param_groups:
            # The schedule scales every optimizer from its own starting rate (the actor may start lower).
            group["base_lr"] = lr
        return optimizer

    def optimizers(self) -> dict[str, th.optim.Optimizer]:
        """Every optimizer of the policy, by the attribute path SB3's zip stores it under."""
        found = {"policy.actor.optimizer": self.actor.optimizer, "policy.critic.optimizer": self.critic.optimizer}
        for name in self.constraint_networks:
            found[f"policy.{name}.optimizer"] = getattr(self, name).optimizer
        return found

    def set_observation_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Store the dataset's per-dimension z-score statistics (paper §5.1)."""
        self.obs_mean.copy_(th.as_tensor(mean, dtype=th.float32))
        self.obs_std.copy_(th.as_tensor(std, dtype=th.float32))

    def normalize_observation(self, obs: th.Tensor) -> th.Tensor:
        """Raw observation → z-scored, with the statistics fitted on the dataset."""
        return (obs - self.obs_mean) / self.obs_std

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            actor_learning_rate=self.actor_learning_rate,
            actor_weight_decay=self.actor_weight_decay,
            net_arch=self.net_arch,
            n_critics=self.n_critics,
            classifier_net_arch=self.classifier_net_arch,
            use_actor_target=self.use_actor_target,
            vae_net_arch=self.vae_net_arch,
            vae_latent_dim=self.vae_latent_dim,
            test_action=self.test_action,
            n_test_samples=self.n_test_samples,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,  # only the shapes matter when a policy is rebuilt alone
        )
        return data

    def save(self, path: str) -> None:
        """Save the policy alone (weights + constructor arguments) in a form ``load`` reads with ``weights_only=True``.

        SB3's ``BasePolicy.save`` pickles the spaces and the optimizer class, so its ``load`` must unpickle with
        ``weights_only=False``, which can run code from the file. Here the spaces are stored as tensors and the
        optimizer class by its name in ``torch.optim``; the write is atomic (temp file, then rename).
        """
        data = self._get_constructor_parameters()
        data.pop("lr_schedule")
        payload = {
            "state_dict": self.state_dict(),
            "data": data,
            "observation_space": _box_to_tensors(data.pop("observation_space")),
            "action_space": _box_to_tensors(data.pop("action_space")),
            "optimizer_class": data.pop("optimizer_class").__name__,
            "policy_class": type(self).__name__,
        }
        blob = io.BytesIO()
        th.save(payload, blob)
        atomic_write_bytes(path, blob.getvalue())

    @classmethod
    def load(cls: type[SelfOfflinePolicy], path: str, device: th.device | str = "auto") -> SelfOfflinePolicy:
        """Load a policy saved by :meth:`save`, with ``weights_only=True`` (no code in the file can run)."""
        device = get_device(device)
        try:
            saved = th.load(path, map_location=device, weights_only=True)
        except Exception as error:
            raise ValueError(f"{path}: not a policy file saved by {cls.__name__}.save ({error})") from error
        optimizer_name = saved.get("optimizer_class")
        optimizer_class = getattr(th.optim, str(optimizer_name), None)
        if not (isinstance(optimizer_class, type) and issubclass(optimizer_class, th.optim.Optimizer)):
            raise ValueError(f"{path}: key 'optimizer_class' must name a torch.optim optimizer, got {optimizer_name!r}")
        data = dict(saved["data"])
        # Written by versions whose one policy class built the classifier and the VAE behind these flags: they must
        # name the networks this class builds.
        for flag, network in (("use_classifier", "classifier"), ("use_vae", "vae")):
            builds = network in cls.constraint_networks
            if flag in data and bool(value := data.pop(flag)) != builds:
                raise ValueError(f"{path}: key 'data.{flag}' is {value!r}, but {cls.__name__} "
                                 f"{'builds' if builds else 'has no'} the {network}")
        model = cls(
            observation_space=_box_from_tensors(saved["observation_space"]),
            action_space=_box_from_tensors(saved["action_space"]),
            lr_schedule=cls._dummy_schedule,
            optimizer_class=optimizer_class,
            **data,
        )
        model.load_state_dict(saved["state_dict"])
        return model.to(device)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        obs = self.normalize_observation(observation.float())  # type: ignore[union-attr]
        return self.test_time_action(obs) if deterministic else self.actor.action(obs, deterministic=False)

    def test_time_action(self, obs: th.Tensor) -> th.Tensor:
        """The deterministic action executed at test time, for z-scored observations (``predict`` normalizes first).

        "mean": tanh of the Gaussian mean; "argmax_q": BEAR's rule, "classifier": the classifier's (below). The OOD
        callbacks measure this action.
        """
        if self.test_action == "mean":
            return self.actor.action(obs, deterministic=True)
        # N candidates per state drawn from π, the best kept. The candidates' noise comes from a generator seeded
        # afresh on every call, so that a deterministic predict is deterministic (the same observation, the same
        # action) and never draws from the training RNG.
        generator = th.Generator(device=obs.device).manual_seed(0)
        candidates, _, _ = self.actor.sample(obs, self.n_test_samples, generator=generator)  # (B, N, A)
        batch, n, action_dim = candidates.shape
        best = self._candidate_scores(obs, candidates).view(batch, n).argmax(dim=1)
        return candidates[th.arange(batch), best]

    def _candidate_scores(self, obs: th.Tensor, candidates: th.Tensor) -> th.Tensor:
        """BEAR's rule ("argmax_q"): each candidate's mean ensemble Q. :param candidates: (B, N, A) :return: (B·N,)"""
        batch, n, action_dim = candidates.shape
        return self.critic(obs.repeat_interleave(n, 0), candidates.reshape(batch * n, action_dim)).mean(0)

    def set_training_mode(self, mode: bool) -> None:
        # nn.Module.train recurses into actor, critics, classifier and VAE alike (SACPolicy only toggles two).
        self.train(mode)
        self.training = mode
