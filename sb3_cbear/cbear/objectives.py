"""CBEAR's actor objective: what the actor minimizes, given the classifier's verdicts on this step's pairs.

- ``"filtered_bc"`` (:class:`FilteredCloning`, the default; departs from the paper): classifier-weighted cloning of
  the dataset actions, L_π = E_D[w · clone(a_data|s)] − β·H[π] with w = min(exp(λ·ℓ), w_max), where
  ℓ = logit C(s, a_data, a₂) is the classifier's log-odds that the dataset action beats its pair's other action. By
  Eq. 5, ℓ estimates (Q(s, a_data) − Q(s, a₂))/τ, so w is AWAC / CRR's exp(A/τ) with the classifier standing in for the
  advantage: λ = 0 is plain behavior cloning, larger λ filters harder. The only term that moves the mean pulls it
  towards dataset actions, so π stays in the data's support (the paper's §3.4 "within the support"); the classifier
  decides which dataset actions to pull towards. Why not Eq. 7: it has no term that keeps π inside the data, and on
  the MuJoCo datasets it does not learn (the benchmark report has the numbers).
- ``"eq7"`` (:class:`Eq7`, the paper's Eq. 7 and Algorithm 1 UpdatePolicy): L_π = −λ·C(s, a_π, a_data) − β·H[π],
  a_π ~ π(·|s); with ``q_weight=1`` it is Appendix A.4's J = E[Q + λ·C].

How the actor clones (log-likelihood for the "sac" backbone, squared error for "td3") and which Q it maximizes are
the backbone's (``cbear/backbones.py``).
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_cbear.cbear.backbones import SACBackbone
from sb3_cbear.cbear.pairing import ActionPairs
from sb3_cbear.common.members import Members
from sb3_cbear.common.networks import PairwiseClassifier, squashed_sample

#: The objectives and the settings each reads, with their defaults (a dict: by backbone). Every objective also reads
#: ``quality_weight`` (λ) and ``actor_weight_decay``.
OBJECTIVES: dict[str, dict[str, Any]] = {
    # TD3+BC's α = 2.5 on the "td3" backbone; the "sac" cloning holds without a Q term. The weight decay holds the
    # "sac" cloning actor smooth (without it, trained long, it fits every dataset action, the ε-random ones included);
    # it also holds back the Q term's improvement, so "td3" has none.
    "filtered_bc": {"max_filter_weight": 20.0, "q_weight": {"sac": 0.0, "td3": 2.5},
                    "actor_weight_decay": {"sac": 1.0, "td3": 0.0}},
    "eq7": {"q_weight": 0.0, "actor_weight_decay": 0.0},  # the paper's: no Q term (Appendix A.4's: 1), no decay
}


class FilteredCloning:
    """Classifier-filtered cloning (the default; not in the paper, see the module docstring)::

        L_π = E_D[w · clone(a_data|s)] − β·H[π]  [− q_weight · Q̂(s, tanh μ(s))],   w = min(exp(λ·ℓ), w_max)

    clone = −log π(a_data|s) ("sac") or ‖tanh μ(s) − a_data‖² ("td3"); H[π] ≈ −log π(a_π|s), a_π ~ π(·|s) ("sac"
    only). The bracketed term only when ``q_weight > 0``: TD3+BC's improvement term, with Q̂ the backbone's actor Q
    divided by the batch's detached mean |Q| (TD3+BC's λ = α / mean|Q|), and the weights then divided by their batch
    mean, so that the classifier only reallocates the cloning among the batch's dataset actions and the clone term's
    total strength beside the Q term stays TD3+BC's (λ = 0 is TD3+BC exactly).

    :param backbone: the actor-critic (its clone loss, its actor Q)
    :param classifier: C_φ, read without gradient: a critic of the cloning, not a path for it
    :param members: the runs the batch rows belong to
    :param quality_weight: λ, the inverse temperature of the classifier's log-odds (0: plain behavior cloning)
    :param max_filter_weight: w_max (20, CRR's). Label smoothing (Eq. 6) bounds a fitted ℓ by ±log((2 − α)/α) (±2.94
        at α = 0.1), so the cap only matters early on
    :param q_weight: TD3+BC's α (0: no Q term)
    :param entropy_weight: β ("sac" backbone; None for "td3", which has no σ)
    """

    def __init__(self, backbone: SACBackbone, classifier: PairwiseClassifier, members: Members, quality_weight: float,
                 max_filter_weight: float, q_weight: float, entropy_weight: float | None) -> None:
        self.backbone, self.classifier, self.members = backbone, classifier, members
        self.quality_weight, self.max_filter_weight, self.q_weight = quality_weight, max_filter_weight, q_weight
        self.entropy_weight = entropy_weight

    @th.no_grad()
    def weights(self, obs: th.Tensor, data_actions: th.Tensor, pairs: ActionPairs, step_logits: th.Tensor) -> th.Tensor:
        """Each dataset action's cloning weight w = min(exp(λ·ℓ), w_max), ℓ = logit C(s, a_data, a₂) of its pair."""
        if pairs.in_batch:
            # The step's own verdicts (before its update): ℓ for a row, −ℓ for its partner (C is antisymmetric; both
            # are judged at the first row's state, the neighbor-state approximation Eq. 4 already makes).
            logits = self.members.rows_cat([step_logits, -step_logits])
        else:
            logits = self.classifier.logits(obs, data_actions, pairs.second)  # after the classifier's step
        weights = th.exp(self.quality_weight * logits).clamp(max=self.max_filter_weight)
        if self.q_weight != 0:
            # Mean 1 over the batch: the clone term keeps the strength it has with λ = 0 (TD3+BC's balance).
            weights = weights / self.members.batch_mean(weights).clamp(min=1e-6)
        return weights

    def loss(self, batch: Any, pairs: ActionPairs, step_logits: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        obs, data_actions = batch.observations, batch.actions
        mean_of = self.members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        weights = self.weights(obs, data_actions, pairs, step_logits)
        mean, log_std = self.backbone.actor.mean_log_std(obs)
        clone, data_log_prob = self.backbone.clone_loss(mean, log_std, data_actions)
        loss = mean_of(weights * clone)
        stats = {"filter_weight_mean": mean_of(weights), "filter_weight_max": self.members.member_max(weights),
                 "bc_log_prob": mean_of(data_log_prob.detach())}
        if self.entropy_weight is not None:
            # One reparameterized sample of the same distribution (the same forward) for the entropy estimate.
            _, _, log_prob = squashed_sample(mean, log_std, self.members.randn_like(mean))
            loss = loss + self.entropy_weight * mean_of(log_prob)
            stats["entropy"] = -mean_of(log_prob.detach())
        if self.q_weight != 0:
            # TD3+BC's improvement term at the action the policy is evaluated with, tanh μ(s): the clone above is the
            # support term that keeps it near the data, the classifier's weight chooses which data to stay near.
            q = self.backbone.actor_q(obs, th.tanh(mean))
            q = q / self.members.batch_mean(q.detach().abs()).clamp(min=1e-6)
            loss = loss - self.q_weight * mean_of(q)
            stats["policy_q"] = mean_of(q.detach())
        return loss, stats


class Eq7:
    """Eq. 7 (Algorithm 1 UpdatePolicy), with Appendix A.4's Q term as an option::

        L_π = −λ·C(s, a_π, a_data) − β·H[π]  [− q_weight·min_j Q_j(s, a_π)],   a_π ~ π(·|s),  H[π] ≈ −log π(a_π|s)

    :param quality_weight: λ of Eq. 7 (1.0, §5.1)
    :param entropy_weight: β of Eq. 7 (0.01, §5.1)
    :param q_weight: 0 (Eq. 7 exactly) or Appendix A.4's 1
    """

    def __init__(self, backbone: SACBackbone, classifier: PairwiseClassifier, members: Members, quality_weight: float,
                 q_weight: float, entropy_weight: float) -> None:
        self.backbone, self.classifier, self.members = backbone, classifier, members
        self.quality_weight, self.q_weight, self.entropy_weight = quality_weight, q_weight, entropy_weight

    def loss(self, batch: Any, pairs: ActionPairs, step_logits: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        obs = batch.observations
        mean_of = self.members.member_means
        actions, _, log_prob = self.backbone.actor.sample(obs)
        quality = self.classifier.prob(obs, actions, batch.actions)  # C(s, a_π, a_data), gradient to a_π
        loss = -self.quality_weight * mean_of(quality) + self.entropy_weight * mean_of(log_prob)
        if self.q_weight != 0:
            loss = loss - self.q_weight * mean_of(self.backbone.actor_q(obs, actions))
        return loss, {"policy_quality": mean_of(quality.detach()), "entropy": -mean_of(log_prob.detach())}
