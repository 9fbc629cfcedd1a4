"""BEAR's policy: actor, Q-ensemble (+ target) and the VAE behavior model (Kumar et al. 2019)."""

from __future__ import annotations

from typing import Any, ClassVar

from sb3_cbear.common.networks import BehaviorVAE
from sb3_cbear.common.policies import OfflinePolicy


def build_vae(policy: OfflinePolicy, obs_dim: int, action_dim: int, lr: float) -> None:
    """BEAR's behavior VAE (750-750, latent 2·|A|; ``vae_net_arch``, ``vae_latent_dim``) and its optimizer on
    ``policy.vae``; HybridBEAR's policy builds it the same way."""
    policy.vae = BehaviorVAE(obs_dim, action_dim, policy.vae_net_arch, policy.vae_latent_dim)
    policy.vae.optimizer = policy._make_optimizer(policy.vae, lr)


class BEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with the behavior VAE (750-750, latent 2·|A|) and no classifier.

    The deterministic (test-time) action is BEAR's own rule by default, ``test_action="argmax_q"``: sample
    ``n_test_samples`` = 10 actions from π and execute the one the critic ensemble rates highest (the authors'
    ``select_action``; rlkit and d3rlpy do the same). ``policy_kwargs=dict(test_action="mean")`` gives tanh of the mean,
    which scores higher early in training: on the same weights after returns.py's 300 s cells (1550 steps), Pendulum
    84.2 against 50.0 normalized and MountainCar 72.8 against 2.2, 5 seeds (``benchmarks/action_rules.py``).
    """

    constraint_networks: ClassVar[tuple[str, ...]] = ("vae",)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("test_action", "argmax_q")
        super().__init__(*args, **kwargs)

    def _build_constraint_networks(self, obs_dim: int, action_dim: int, lr: float) -> None:
        build_vae(self, obs_dim, action_dim, lr)


MlpPolicy = BEARPolicy
