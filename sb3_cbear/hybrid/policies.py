"""HybridBEAR's policy: CBEAR's classifier and BEAR's VAE side by side (paper §4.5)."""

from __future__ import annotations

from typing import Any

from sb3_cbear.common.policies import OfflinePolicy


class HybridBEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with both the pairwise classifier and the behavior VAE."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("use_classifier", True)
        kwargs.setdefault("use_vae", True)
        super().__init__(*args, **kwargs)


MlpPolicy = HybridBEARPolicy
