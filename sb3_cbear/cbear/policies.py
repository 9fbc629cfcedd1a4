"""CBEAR's policy: actor, Q-ensemble (+ target) and the pairwise classifier C_φ (paper §4.1)."""

from __future__ import annotations

from typing import ClassVar

import torch as th

from sb3_cbear.common.networks import PairwiseClassifier
from sb3_cbear.common.policies import OfflinePolicy


class CBEARPolicy(OfflinePolicy):
    """:class:`OfflinePolicy` with the pairwise classifier C_φ (MLP [256, 256, 128], §5.1; ``classifier_net_arch``).

    ``test_action="classifier"``: of ``n_test_samples`` actions drawn from π, the one that wins most of the
    classifier's pairwise comparisons against the others (the paper's "choose better actions within the support",
    §3.4).
    """

    constraint_networks: ClassVar[tuple[str, ...]] = ("classifier",)

    def _build_constraint_networks(self, obs_dim: int, action_dim: int, lr: float) -> None:
        self._build_classifier(obs_dim, action_dim, lr)

    def _build_classifier(self, obs_dim: int, action_dim: int, lr: float) -> None:
        self.classifier = PairwiseClassifier(obs_dim, action_dim, self.classifier_net_arch)
        self.classifier.optimizer = self._make_optimizer(self.classifier, lr)

    def _candidate_scores(self, obs: th.Tensor, candidates: th.Tensor) -> th.Tensor:
        if self.test_action != "classifier":
            return super()._candidate_scores(obs, candidates)
        return self._classifier_wins(obs, candidates).reshape(-1)

    def _classifier_wins(self, obs: th.Tensor, candidates: th.Tensor) -> th.Tensor:
        """Each candidate's mean C(s, a_i, a_j) over the N candidates j (a Borda count; C(s, a, a) = ½ for all).

        :param candidates: (B, N, A) :return: (B, N)
        """
        batch, n, action_dim = candidates.shape
        first = candidates.unsqueeze(2).expand(batch, n, n, action_dim).reshape(-1, action_dim)
        second = candidates.unsqueeze(1).expand(batch, n, n, action_dim).reshape(-1, action_dim)
        states = obs.repeat_interleave(n * n, 0)
        return self.classifier.prob(states, first, second).view(batch, n, n).mean(2)


MlpPolicy = CBEARPolicy
