"""BEAR's policy: actor, Q-ensemble (+ target) and the VAE behaviour model (Kumar et al. 2019)."""

from __future__ import annotations

from typing import Any

from sb3_cbear.common.policies import OfflinePolicy


class BEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with the behaviour VAE (750-750, latent 2·|A|) and no classifier."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("use_vae", True)
        super().__init__(*args, **kwargs)


MlpPolicy = BEARPolicy
