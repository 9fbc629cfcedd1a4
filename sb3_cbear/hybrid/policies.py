"""HybridBEAR's policy: CBEAR's classifier and BEAR's VAE side by side (paper §4.5)."""

from __future__ import annotations

from typing import ClassVar

from sb3_cbear.bear.policies import build_vae
from sb3_cbear.cbear.policies import CBEARPolicy


class HybridBEARPolicy(CBEARPolicy):
    """:class:`~sb3_cbear.CBEARPolicy` (the pairwise classifier) with BEAR's behavior VAE built after it."""

    constraint_networks: ClassVar[tuple[str, ...]] = ("classifier", "vae")

    def _build_constraint_networks(self, obs_dim: int, action_dim: int, lr: float) -> None:
        self._build_classifier(obs_dim, action_dim, lr)
        build_vae(self, obs_dim, action_dim, lr)


MlpPolicy = HybridBEARPolicy
