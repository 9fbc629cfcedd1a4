"""BEAR: Bootstrapping Error Accumulation Reduction (Kumar et al., NeurIPS 2019), as the authors built it.

The MMD itself (paper Eq. 8) and the Lagrange multiplier's dual step live in ``common/constraints.py``
(``mmd``, ``MMDConstraint``); the train step below composes them. Defaults and their sources: ``docs/bear-reference.md``.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.bear.policies import BEARPolicy
from sb3_cbear.common.constraints import MMDConstraint
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.common.validation import Check, check_arguments, choice, integer, real

# BEAR's own arguments (the shared ones are checked by OfflineAlgorithm); see sb3_cbear.common.validation.
BEAR_CHECKS: dict[str, Check] = {
    "mmd_kernel": choice("laplacian", "gaussian"),
    "mmd_sigma": real(0.0, low_open=True),
    "n_mmd_samples": integer(1),
    "mmd_threshold": real(0.0),
    "alpha_learning_rate": real(0.0, low_open=True),
    "initial_log_alpha": real(),
    "warmup_steps": integer(0),
}


class BEAR(OfflineAlgorithm):
    """BEAR with a VAE behavior model, per-state MMD on pre-tanh actions and a Lagrange multiplier.

    Per gradient step: critic update (target: ``n_target_samples`` = 10 actions at s′, 0.75·min + 0.25·max over the
    ensemble, max over samples), VAE update, actor update (during ``warmup_steps`` on α·MMD only, then
    −Q + α·(MMD − ε)), dual step on log α, target soft update.

    :param policy: "MlpPolicy" or a :class:`BEARPolicy` subclass
    :param env: the environment (optional for training, needed for evaluation)
    :param dataset: path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``
    :param mmd_kernel: "laplacian" (authors' default) or "gaussian" (their advice for HalfCheetah)
    :param mmd_sigma: kernel bandwidth (20)
    :param n_mmd_samples: policy and VAE samples per state for the MMD (authors' code: 10)
    :param mmd_threshold: ε of the constraint MMD ≤ ε (0.05)
    :param alpha_learning_rate: Adam learning rate of log α (1e-3; d3rlpy wrongly uses the actor's)
    :param initial_log_alpha: log α at the start (0: α = 1, as rlkit)
    :param warmup_steps: gradient steps in which the actor minimizes MMD only (rlkit and d3rlpy: 40K)
    :param actor_learning_rate: the actor's Adam learning rate (1e-4, rlkit and d3rlpy; the critic's is
        ``learning_rate``, 3e-4)
    :param n_target_samples: actions sampled at s′ for the critic target, which takes the max over them (10, the
        authors')
    :param target_min_weight: λ in λ·min + (1 − λ)·max over the critic ensemble in the target (0.75, the authors')
    :param critic_max_grad_norm: gradient clipping of the critic (None: off, as in all three sources)
    :param actor_max_grad_norm: gradient clipping of the actor (None: off, as in all three sources)
    :param kwargs: the other shared arguments of :class:`OfflineAlgorithm`. The five above are shared too; BEAR's
        defaults differ from CBEAR's where the sources do (``docs/bear-reference.md``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": BEARPolicy}
    policy: BEARPolicy
    own_checks = BEAR_CHECKS

    def __init__(
        self,
        policy: str | type[BEARPolicy],
        env: Any = None,
        dataset: Any = None,
        mmd_kernel: Literal["laplacian", "gaussian"] = "laplacian",
        mmd_sigma: float = 20.0,
        n_mmd_samples: int = 10,
        mmd_threshold: float = 0.05,
        alpha_learning_rate: float = 1e-3,
        initial_log_alpha: float = 0.0,
        warmup_steps: int = 40_000,
        actor_learning_rate: float | None = 1e-4,
        n_target_samples: int = 10,
        target_min_weight: float = 0.75,
        critic_max_grad_norm: float | None = None,
        actor_max_grad_norm: float | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_arguments(type(self).__name__, BEAR_CHECKS, locals())
        self.mmd_kernel = mmd_kernel
        self.mmd_sigma = mmd_sigma
        self.n_mmd_samples = n_mmd_samples
        self.mmd_threshold = mmd_threshold
        self.alpha_learning_rate = alpha_learning_rate
        self.initial_log_alpha = initial_log_alpha
        self.warmup_steps = warmup_steps
        super().__init__(policy, env, dataset, actor_learning_rate=actor_learning_rate, n_target_samples=n_target_samples,
                         target_min_weight=target_min_weight, critic_max_grad_norm=critic_max_grad_norm,
                         actor_max_grad_norm=actor_max_grad_norm, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_constraints(self) -> None:
        if getattr(self, "log_alpha", None) is None:  # kept when the networks are rebound (members, common/stacking.py)
            self.log_alpha = th.full((1,), float(self.initial_log_alpha), device=self.device, requires_grad=True)
            self.alpha_optimizer = th.optim.Adam([self.log_alpha], lr=self.alpha_learning_rate)
        self.mmd_constraint = MMDConstraint(
            self.policy.vae,
            kernel=self.mmd_kernel,
            sigma=self.mmd_sigma,
            n_samples=self.n_mmd_samples,
            threshold=self.mmd_threshold,
            log_alpha=self.log_alpha,
            alpha_optimizer=self.alpha_optimizer,
            members=self._members,
        )

    def _member_tensors(self) -> dict[str, str | None]:
        return {"log_alpha": "alpha_optimizer"}

    def _constraint_attributes(self) -> list[str]:
        return ["mmd_constraint"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "alpha_optimizer"], [*variables, "log_alpha"]

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        obs = batch.observations
        # 1. Critic ensemble on BEAR's soft-clipped, max-over-samples target.
        critic_loss, q_mean, _ = self._update_critic(batch)
        # 2. Behavior model β̂ (VAE) on the dataset actions.
        vae_loss = self.mmd_constraint.update_behavior_model(obs, batch.actions)
        # 3. Actor: N samples per state; the first one is scored by the critic, all N enter the MMD.
        actions, pre_tanh, _ = self.actor.sample(obs, self.n_mmd_samples)
        mmd_value = self.mmd_constraint.distance(obs, pre_tanh)  # (B,)
        alpha_before_step = self.mmd_constraint.alpha.detach()
        alpha = self._members.per_row(alpha_before_step, obs.shape[0])  # each row's own run's α (K stacked members)
        if self._n_updates < self.warmup_steps:
            # Warm-up: match the behavior's support first, ignoring Q (authors, rlkit, d3rlpy).
            actor_loss = self._members.member_means(alpha * mmd_value)
        else:
            # Lagrangian −Q + α·(MMD − ε); the constant −α·ε has no gradient for the actor and is left out.
            q = self.critic(obs, actions[:, 0]).min(0).values
            actor_loss = self._members.member_means(-q + alpha * mmd_value)
        self._update_actor(actor_loss)
        # 4. Dual ascent on log α, clamped to (−5, 10).
        alpha_loss = self.mmd_constraint.update_multiplier(mmd_value)
        # 5. Target network.
        self._update_targets()
        return {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss.detach(),
            "q_mean": q_mean,
            "vae_loss": vae_loss,
            "mmd": self._members.member_means(mmd_value.detach()),
            "alpha": self._members.per_member(alpha_before_step),
            "alpha_loss": self._members.per_member(alpha_loss),
        }
