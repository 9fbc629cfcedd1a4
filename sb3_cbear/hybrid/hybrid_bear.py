"""HybridBEAR (paper §4.5, §5.1): CBEAR's quality constraint plus BEAR's MMD, with fixed weights λ1 and λ2."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.cbear.cbear import CBEAR
from sb3_cbear.common.constraints import MMDConstraint
from sb3_cbear.common.validation import Check, check_arguments, choice, integer, real
from sb3_cbear.hybrid.policies import HybridBEARPolicy

# HybridBEAR's own arguments (CBEAR's and the shared ones are checked by CBEAR / OfflineAlgorithm).
HYBRID_CHECKS: dict[str, Check] = {
    "quality_weight": real(0.0),
    "mmd_weight": real(0.0),
    "mmd_kernel": choice("laplacian", "gaussian"),
    "mmd_sigma": real(0.0, low_open=True),
    "n_mmd_samples": integer(1),
}


class HybridBEAR(CBEAR):
    """CBEAR whose actor also pays λ2·MMD to BEAR's behavior VAE.

    Actor loss (§4.5): −Q(s, a_π) − λ1·C(s, a_π, a_data) + λ2·MMD(π(·|s), β̂(·|s)) − β·H[π], with λ1 = 0.8 and
    λ2 = 0.5 (§5.1). The paper gives λ2 as a fixed weight, so there is no Lagrange multiplier here. Critic target,
    classifier and pairing are CBEAR's; VAE and MMD are BEAR's (same code, ``common/constraints.py``).

    :param quality_weight: λ1 (0.8, §5.1)
    :param mmd_weight: λ2 (0.5, §5.1)
    :param mmd_kernel: "laplacian" or "gaussian"
    :param mmd_sigma: kernel bandwidth (20)
    :param n_mmd_samples: samples per state for the MMD (10)
    :param kwargs: :class:`CBEAR`'s arguments; ``q_weight`` defaults to 1 here (the −Q of §4.5) and the actor's loss
        is always the one above (``actor_objective`` is fixed to "eq7"); pairing defaults to the paper's "neighbor"
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": HybridBEARPolicy}
    policy: HybridBEARPolicy

    def __init__(
        self,
        policy: str | type[HybridBEARPolicy],
        env: Any = None,
        dataset: Any = None,
        quality_weight: float = 0.8,
        mmd_weight: float = 0.5,
        mmd_kernel: Literal["laplacian", "gaussian"] = "laplacian",
        mmd_sigma: float = 20.0,
        n_mmd_samples: int = 10,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_arguments(type(self).__name__, HYBRID_CHECKS, locals())
        self.mmd_weight = mmd_weight
        self.mmd_kernel = mmd_kernel
        self.mmd_sigma = mmd_sigma
        self.n_mmd_samples = n_mmd_samples
        if kwargs.setdefault("actor_objective", "eq7") != "eq7":
            raise ValueError(
                f"HybridBEAR: the actor loss is §4.5's; actor_objective must be 'eq7', got {kwargs['actor_objective']!r}"
            )
        kwargs.setdefault("q_weight", 1.0)
        # The paper's pairs (§4.2.3, 16 kept neighbors): HybridBEAR is a baseline, kept as it was specified.
        kwargs.setdefault("pairing", "neighbor")
        kwargs.setdefault("max_neighbors", 16)
        super().__init__(policy, env, dataset, quality_weight=quality_weight, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_constraints(self) -> None:
        super()._setup_constraints()
        self.mmd_constraint = MMDConstraint(
            self.policy.vae, kernel=self.mmd_kernel, sigma=self.mmd_sigma, n_samples=self.n_mmd_samples,
            members=self._members,
        )

    def _constraint_attributes(self) -> list[str]:
        return [*super()._constraint_attributes(), "mmd_constraint"]

    def _update_constraint_models(self, batch, indices: th.Tensor, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """Both constraint models: CBEAR's classifier on its pairs (Eq. 4–6), BEAR's VAE on the dataset actions."""
        stats = super()._update_constraint_models(batch, indices, td_target)
        stats["vae_loss"] = self.mmd_constraint.update_behavior_model(batch.observations, batch.actions)
        return stats

    def _actor_loss(self, batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """§4.5: −Q(s, a_π) − λ1·C(s, a_π, a_data) + λ2·MMD(π(·|s), β̂(·|s)) − β·H[π].

        N samples per state enter the MMD; the first is the one scored by the critic and the classifier.
        """
        obs = batch.observations
        actions, pre_tanh, log_prob = self.actor.sample(obs, self.n_mmd_samples)
        first_action, first_log_prob = actions[:, 0], log_prob[:, 0]
        quality = self.classifier_constraint.score(obs, first_action, batch.actions)
        mmd_value = self.mmd_constraint.distance(obs, pre_tanh)
        mean_of = self._members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        loss = (
            -self.q_weight * mean_of(self._q_term(obs, first_action))
            - self.quality_weight * mean_of(quality)
            + self.mmd_weight * mean_of(mmd_value)
            + self.entropy_weight * mean_of(first_log_prob)
        )
        stats = {
            "policy_quality": mean_of(quality.detach()),
            "entropy": -mean_of(first_log_prob.detach()),
            "mmd": mean_of(mmd_value.detach()),
        }
        return loss, stats
