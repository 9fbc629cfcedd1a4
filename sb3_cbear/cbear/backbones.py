"""CBEAR's backbone: the actor-critic CBEAR's classifier and objective sit on.

Two backbones, each a small object that answers the questions the train step asks of its actor-critic:

- ``"sac"`` (:class:`SACBackbone`, Algorithm 1's): the TD target's a′ is sampled from the online stochastic actor,
  the actor's Q term is the ensemble's minimum, every network is updated every step, and the actor is a tanh-Gaussian
  whose σ is fitted (the entropy term β·H[π] of Eq. 7 needs it).
- ``"td3"`` (:class:`TD3Backbone`, not the paper's: TD3's, Fujimoto et al. 2018, as TD3+BC keeps it): a′ from a
  Polyak-averaged target actor with target policy smoothing, a′ = clip(tanh μ′(s′) + clip(ε, ±0.5), ±1),
  ε ~ N(0, 0.2²); the first critic alone in the actor's Q term; classifier, actor and targets updated every second
  step (TD3's delayed policy update, §5.2 of TD3's paper); a deterministic actor tanh μ(s) (no σ, no entropy term),
  which clones by squared error in action space as a behavior-cloning MLP does.
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_cbear.common.members import Members
from sb3_cbear.common.networks import QEnsemble, TanhGaussianActor, squashed_log_prob
from sb3_cbear.common.utils import soft_update

#: The backbones and the settings each one reads, with their defaults (the constructor refuses a setting the chosen
#: backbone does not read): β of Eq. 7 (0.01, §5.1) for the stochastic actor; "td3"'s constants are TD3's own.
BACKBONES: dict[str, dict[str, Any]] = {"sac": {"entropy_weight": 0.01}, "td3": {}}


class SACBackbone:
    """Algorithm 1's actor-critic: a′ ~ π(·|s′), min-Q, every step, σ fitted.

    :param actor: π (a tanh-Gaussian)
    :param critic: the Q-ensemble
    :param members: the runs the batch rows belong to (``common/members.py``)
    """

    #: the classifier, actor and targets are updated once every ``policy_delay`` critic steps
    policy_delay = 1
    #: the actor is a distribution (its samples and likelihood are used), not a point
    stochastic = True

    def __init__(self, actor: TanhGaussianActor, critic: QEnsemble, members: Members) -> None:
        self.actor, self.critic, self.members = actor, critic, members

    def target_action(self, next_obs: th.Tensor) -> th.Tensor:
        """a′ of the TD target r + γ(1 − d)·min_j Q′_j(s′, a′): a sample of the online policy (as SAC and BEAR)."""
        return self.actor.action(next_obs, deterministic=False)

    def actor_q(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q(s, a) as the actor maximizes it: the ensemble's minimum (SAC and BEAR's actors). :return: (B,)"""
        return self.critic(obs, actions).min(0).values

    def clone_loss(self, mean: th.Tensor, log_std: th.Tensor, data_actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """How the actor imitates a dataset action: its negative log-likelihood −log π(a_data|s) (AWAC / CRR).

        :return: (per-row loss, per-row log π(a_data|s)), (B,) each
        """
        data_log_prob = squashed_log_prob(mean, log_std, data_actions)
        return -data_log_prob, data_log_prob

    def update_targets(self, tau: float) -> None:
        """Targets beyond the critic's (none: a′ comes from the online actor, as in Algorithm 1)."""


class TD3Backbone(SACBackbone):
    """TD3's actor-critic (as TD3+BC keeps it): target actor, smoothed a′, Q1 actor term, delay 2, deterministic μ.

    :param actor_target: the Polyak-averaged copy of the actor (``policy.actor_target``)
    """

    policy_delay = 2
    stochastic = False
    #: σ and clip of the target policy smoothing noise, in the [-1, 1] action space (TD3's)
    target_noise, target_noise_clip = 0.2, 0.5

    def __init__(self, actor: TanhGaussianActor, critic: QEnsemble, members: Members,
                 actor_target: TanhGaussianActor) -> None:
        super().__init__(actor, critic, members)
        self.actor_target = actor_target
        self._actor_params, self._actor_target_params = list(actor.parameters()), list(actor_target.parameters())

    def target_action(self, next_obs: th.Tensor) -> th.Tensor:
        """TD3's target policy smoothing: a′ = clip(tanh μ′(s′) + clip(ε, ±c), ±1), ε ~ N(0, σ_t²)."""
        mean = th.tanh(self.actor_target.mean_log_std(next_obs)[0])
        noise = (self.members.randn_like(mean) * self.target_noise).clamp(-self.target_noise_clip,
                                                                           self.target_noise_clip)
        return (mean + noise).clamp(-1.0, 1.0)

    def actor_q(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q1(s, a), the first critic alone, as TD3 and TD3+BC's actor (half the term's forward and backward)."""
        return self.critic.member(0, obs, actions)

    def clone_loss(self, mean: th.Tensor, log_std: th.Tensor, data_actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Squared error of the deterministic action tanh μ(s) in action space, as a behavior-cloning MLP (and TD3+BC)
        fits it. The second value, log π(a_data|s) at the untrained σ, is only logged (``bc_log_prob``).

        :return: (per-row ‖tanh μ(s) − a_data‖² / A, per-row log-likelihood without gradient), (B,) each
        """
        squared_error = (th.tanh(mean) - data_actions).pow(2).mean(-1)
        return squared_error, squashed_log_prob(mean.detach(), log_std, data_actions)

    def update_targets(self, tau: float) -> None:
        soft_update(self._actor_target_params, self._actor_params, tau)


def make_backbone(name: str, policy: Any, members: Members) -> SACBackbone:
    """The backbone object for a backbone's name, on the policy's networks."""
    if name == "td3":
        return TD3Backbone(policy.actor, policy.critic, members, policy.actor_target)
    return SACBackbone(policy.actor, policy.critic, members)
