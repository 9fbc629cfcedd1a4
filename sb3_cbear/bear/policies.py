"""BEAR's policy: actor, Q-ensemble (+ target) and the VAE behavior model (Kumar et al. 2019)."""

from __future__ import annotations

from typing import Any

from sb3_cbear.common.policies import OfflinePolicy


class BEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with the behavior VAE (750-750, latent 2·|A|) and no classifier.

    The deterministic (test-time) action is BEAR's own rule by default, ``test_action="argmax_q"``: sample
    ``n_test_samples`` = 10 actions from π and execute the one the critic ensemble rates highest (the authors'
    ``select_action``; rlkit and d3rlpy do the same). ``policy_kwargs=dict(test_action="mean")`` gives tanh of the mean.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("use_vae", True)
        kwargs.setdefault("test_action", "argmax_q")
        super().__init__(*args, **kwargs)


MlpPolicy = BEARPolicy
