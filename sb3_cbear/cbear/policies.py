"""CBEAR's policy: actor, Q-ensemble (+ target) and the pairwise classifier C_φ (paper §4.1)."""

from __future__ import annotations

from typing import Any

from sb3_cbear.common.policies import OfflinePolicy


class CBEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with the classifier (MLP [256, 256, 128], §5.1) and no VAE."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("use_classifier", True)
        super().__init__(*args, **kwargs)


MlpPolicy = CBEARPolicy
