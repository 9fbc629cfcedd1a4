"""HybridBEAR (paper §4.5, §5.1): CBEAR's quality constraint plus BEAR's MMD, with fixed weights λ1 and λ2.

Composed from the two constraints' parts: the classifier layer CBEAR also stands on (``cbear/classifier.py``: the
pairwise classifier, its pairs, Eq. 4–6) and BEAR's behavior VAE and MMD (``common/constraints.py``). The critic is
Algorithm 1's (a′ ~ π(·|s′), min-Q, every-step updates).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.cbear.classifier import ClassifierAlgorithm
from sb3_cbear.cbear.legacy import upgrade_hybrid
from sb3_cbear.common.constraints import MMDConstraint
from sb3_cbear.common.validation import Check, check_arguments, choice, integer, real
from sb3_cbear.hybrid.policies import HybridBEARPolicy

# HybridBEAR's own arguments (the classifier layer's and the shared ones are checked by their classes).
HYBRID_CHECKS: dict[str, Check] = {
    "quality_weight": real(0.0),
    "mmd_weight": real(0.0),
    "mmd_kernel": choice("laplacian", "gaussian"),
    "mmd_sigma": real(0.0, low_open=True),
    "n_mmd_samples": integer(1),
    "entropy_weight": real(0.0),
}


class HybridBEAR(ClassifierAlgorithm):
    """CBEAR's classifier and BEAR's MMD in one actor loss.

    Actor loss (§4.5): −Q(s, a_π) − λ1·C(s, a_π, a_data) + λ2·MMD(π(·|s), β̂(·|s)) − β·H[π], with λ1 = 0.8 and
    λ2 = 0.5 (§5.1). The paper gives λ2 as a fixed weight, so there is no Lagrange multiplier here.

    :param policy: "MlpPolicy" or a :class:`HybridBEARPolicy` subclass
    :param env: the environment (optional for training, needed for evaluation)
    :param dataset: path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``
    :param quality_weight: λ1 (0.8, §5.1)
    :param mmd_weight: λ2 (0.5, §5.1)
    :param mmd_kernel: "laplacian" or "gaussian"
    :param mmd_sigma: kernel bandwidth (20)
    :param n_mmd_samples: samples per state for the MMD (10)
    :param entropy_weight: β (0.01, §5.1)
    :param pairing: the classifier's pairs (default "neighbor", the paper's §4.2.3, 16 kept neighbors: HybridBEAR is a
        baseline, kept as it was specified)
    :param kwargs: the classifier layer's other arguments
        (:class:`~sb3_cbear.cbear.classifier.ClassifierAlgorithm`) and the shared ones of :class:`OfflineAlgorithm`
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": HybridBEARPolicy}
    policy: HybridBEARPolicy
    own_checks = HYBRID_CHECKS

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
        entropy_weight: float = 0.01,
        pairing: str = "neighbor",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_arguments(type(self).__name__, HYBRID_CHECKS, locals())
        self.quality_weight, self.mmd_weight, self.entropy_weight = quality_weight, mmd_weight, entropy_weight
        self.mmd_kernel, self.mmd_sigma, self.n_mmd_samples = mmd_kernel, mmd_sigma, n_mmd_samples
        super().__init__(policy, env, dataset, pairing=pairing, _init_setup_model=_init_setup_model, **kwargs)

    @classmethod
    def upgrade_saved_data(cls, data: dict[str, Any], source: str) -> dict[str, Any]:
        return upgrade_hybrid(data, source)

    def _setup_constraints(self) -> None:
        super()._setup_constraints()
        self.mmd_constraint = MMDConstraint(
            self.policy.vae, kernel=self.mmd_kernel, sigma=self.mmd_sigma, n_samples=self.n_mmd_samples,
            members=self._members,
        )

    def _constraint_attributes(self) -> list[str]:
        return [*super()._constraint_attributes(), "mmd_constraint"]

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        obs = batch.observations
        mean_of = self._members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        # 1. Q-ensemble (Algorithm 1, UpdateQNetwork).
        critic_loss, q_mean, td_target = self._update_critic(batch)
        # 2. Both constraint models: the classifier on one pair per state (Eq. 4–6), BEAR's VAE on the dataset actions.
        _, _, classifier_stats = self._update_classifier(batch, indices, td_target)
        vae_loss = self.mmd_constraint.update_behavior_model(obs, batch.actions)
        # 3. Actor, §4.5: N samples per state enter the MMD; the first is the one scored by the critic and classifier.
        actions, pre_tanh, log_prob = self.actor.sample(obs, self.n_mmd_samples)
        first_action, first_log_prob = actions[:, 0], log_prob[:, 0]
        quality = self.classifier_constraint.score(obs, first_action, batch.actions)
        mmd_value = self.mmd_constraint.distance(obs, pre_tanh)
        actor_loss = (
            -mean_of(self.critic(obs, first_action).min(0).values)
            - self.quality_weight * mean_of(quality)
            + self.mmd_weight * mean_of(mmd_value)
            + self.entropy_weight * mean_of(first_log_prob)
        )
        self._update_actor(actor_loss)
        # 4. Target network (SoftUpdate).
        self._update_targets()
        return {
            "critic_loss": critic_loss, "q_mean": q_mean, "actor_loss": actor_loss.detach(),
            "policy_quality": mean_of(quality.detach()), "entropy": -mean_of(first_log_prob.detach()),
            "mmd": mean_of(mmd_value.detach()), **classifier_stats, "vae_loss": vae_loss,
        }
