"""Classification-BEAR (Appl. Sci. 2025, 15(22), 12197): BEAR's MMD constraint replaced by a pairwise classifier.

Where each formula lives: Eq. 5–6 (soft labels) and the classifier loss in ``common/constraints.py``
(``soft_labels``, ``ClassifierConstraint.update``); Eq. 4 (pair values) in ``ClassifierConstraint.make_pairs``;
Eq. 7 (the actor's loss) in ``CBEAR._train_step`` below.
"""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.cbear.policies import CBEARPolicy
from sb3_cbear.common.constraints import ClassifierConstraint
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.data import NeighborIndex


class CBEAR(OfflineAlgorithm):
    """Classification-BEAR (Algorithm 1).

    Per gradient step: Q-ensemble update, classifier update on one action pair per state (Eq. 4–6), actor update on
    Eq. 7 plus the Q term of Appendix A.4, target soft update.

    :param policy: "MlpPolicy" or a :class:`CBEARPolicy` subclass
    :param env: the environment (optional for training, needed for evaluation)
    :param dataset: path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``
    :param quality_weight: λ of Eq. 7 (1.0, §5.1)
    :param entropy_weight: β of Eq. 7 (0.01, §5.1); H[π] is estimated by −log π(a|s) of the sampled action
    :param q_weight: weight of the −Q(s, π(s)) term (Appendix A.4's objective J = E[Q + λ·C]); 0 gives Eq. 7 alone
    :param q_normalization: "none" (faithful: the paper does not scale Q) or "mean_abs" (divide the Q term by the
        batch's detached mean |Q|, as TD3+BC does, so that λ·C is not drowned out when returns are in the hundreds)
    :param classifier_temperature: τ of Eq. 5 (0.5, §5.1)
    :param label_smoothing: α of Eq. 6 (0.1, §5.1)
    :param pairing: "neighbor" (§4.2.3 and Algorithm 1: a partner transition within ε in z-scored state space, the
        policy pair where none exists) or "policy" (Appendix A.6: a′ ~ π(·|s)). Default "neighbor", the main text's.
    :param neighbor_epsilon: ε of §4.2.3 (0.01)
    :param max_neighbors: neighbours kept per state in the pair index (a partner is drawn uniformly among them)
    :param classifier_max_grad_norm: gradient clipping of the classifier (1.0, §5.1)
    :param kwargs: the shared arguments of :class:`OfflineAlgorithm` (learning_rate 3e-4, batch_size 256, tau 0.005,
        gamma 0.99, n_critics 2, critic_max_grad_norm 1.0, actor_max_grad_norm 0.5: the values of §5.1)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": CBEARPolicy}
    policy: CBEARPolicy

    def __init__(
        self,
        policy: str | type[CBEARPolicy],
        env: Any = None,
        dataset: Any = None,
        quality_weight: float = 1.0,
        entropy_weight: float = 0.01,
        q_weight: float = 1.0,
        q_normalization: Literal["none", "mean_abs"] = "none",
        classifier_temperature: float = 0.5,
        label_smoothing: float = 0.1,
        pairing: Literal["neighbor", "policy"] = "neighbor",
        neighbor_epsilon: float = 0.01,
        max_neighbors: int = 16,
        classifier_max_grad_norm: float | None = 1.0,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if q_normalization not in ("none", "mean_abs"):
            raise ValueError(f"q_normalization must be 'none' or 'mean_abs', got {q_normalization!r}")
        self.quality_weight = quality_weight
        self.entropy_weight = entropy_weight
        self.q_weight = q_weight
        self.q_normalization = q_normalization
        self.classifier_temperature = classifier_temperature
        self.label_smoothing = label_smoothing
        self.pairing = pairing
        self.neighbor_epsilon = neighbor_epsilon
        self.max_neighbors = max_neighbors
        self.classifier_max_grad_norm = classifier_max_grad_norm
        self.neighbor_index: NeighborIndex | None = None
        super().__init__(policy, env, dataset, _init_setup_model=_init_setup_model, **kwargs)

    def _setup_constraints(self) -> None:
        self.classifier_constraint = ClassifierConstraint(
            self.policy.classifier,
            self.actor,
            self.critic_target,
            temperature=self.classifier_temperature,
            label_smoothing=self.label_smoothing,
            pairing=self.pairing,
            gamma=self.gamma,
            max_grad_norm=self.classifier_max_grad_norm,
        )

    def _constraint_attributes(self) -> list[str]:
        return ["classifier_constraint", "neighbor_index"]

    def _on_replay_buffer_ready(self) -> None:
        if self.pairing == "neighbor":
            assert self.replay_buffer is not None
            normalized = self.replay_buffer.observations.reshape(self.replay_buffer.buffer_size, -1)
            self.neighbor_index = NeighborIndex(normalized, self.neighbor_epsilon, self.max_neighbors, device=self.device)
            if self.neighbor_index.coverage == 0:
                warnings.warn(
                    f"CBEAR: no state of the dataset has a neighbour within neighbor_epsilon={self.neighbor_epsilon} "
                    "(z-scored L2, §4.2.3), so pairing='neighbor' trains on policy pairs (Appendix A.6) only",
                    stacklevel=2,
                )

    def _update_classifier(self, batch, indices: th.Tensor, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """GenerateActionPairs + TrainClassifier of Algorithm 1. :return: loss, accuracy (and partner rate).

        :param td_target: the critic's target r + γ(1 − d)·Q′(s′, π(s′)) of the batch rows: Eq. 4's Q1, not recomputed
        """
        partner = partner_index = None
        if self.neighbor_index is not None and self.neighbor_index.coverage > 0:
            assert self.replay_buffer is not None
            partner_index = self.neighbor_index.partners(indices)
            partner = self.replay_buffer.get_samples(partner_index.clamp(min=0))
        # Without any partner in the dataset (the MuJoCo sets at ε = 0.01) every row would take the policy pair:
        # make_pairs then builds it directly instead of valuing partners that are all thrown away.
        pairs = self.classifier_constraint.make_pairs(batch, partner, partner_index, td_target, self._td_target)
        loss, accuracy = self.classifier_constraint.update(*pairs)
        stats = {"classifier_loss": loss, "classifier_accuracy": accuracy}
        if self.pairing == "neighbor":
            stats["neighbor_pair_rate"] = (partner_index >= 0).float().mean() if partner_index is not None else loss * 0.0
        return stats

    def _q_term(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q(s, π(s)) as the actor maximises it: ensemble minimum, optionally scaled by mean |Q|."""
        q = self.critic(obs, actions).min(0).values
        if self.q_normalization == "mean_abs":
            q = q / q.detach().abs().mean().clamp(min=1e-6)
        return q

    def _update_constraint_models(self, batch, indices: th.Tensor, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """Train the constraint's model(s) on this batch: here the classifier (HybridBEAR adds BEAR's VAE)."""
        return self._update_classifier(batch, indices, td_target)

    def _actor_loss(self, batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eq. 7 with the Q term of Appendix A.4:

        L_π = −q_weight·Q(s, a_π) − λ·C(s, a_π, a_data) − β·H[π],   a_π ~ π(·|s),   H[π] ≈ −log π(a_π|s).
        """
        obs = batch.observations
        actions, _, log_prob = self.actor.sample(obs)
        quality = self.classifier_constraint.score(obs, actions, batch.actions)
        loss = (
            -self.q_weight * self._q_term(obs, actions).mean()
            - self.quality_weight * quality.mean()
            + self.entropy_weight * log_prob.mean()
        )
        return loss, {"policy_quality": quality.detach().mean(), "entropy": -log_prob.detach().mean()}

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        # 1. Q-learning update (Algorithm 1, UpdateQNetwork).
        critic_loss, q_mean, td_target = self._update_critic(batch)
        # 2. Classifier on one pair per state, soft labels of Eq. 5-6 (Algorithm 1, TrainClassifier).
        model_stats = self._update_constraint_models(batch, indices, td_target)
        # 3. Policy improvement (Algorithm 1, UpdatePolicy; Eq. 7).
        actor_loss, actor_stats = self._actor_loss(batch)
        self._update_actor(actor_loss)
        # 4. Target network (Algorithm 1, SoftUpdate).
        self._update_targets()
        return {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss.detach(),
            "q_mean": q_mean,
            **actor_stats,
            **model_stats,
        }
