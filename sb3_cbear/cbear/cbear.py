"""Classification-BEAR (Appl. Sci. 2025, 15(22), 12197): BEAR's MMD constraint replaced by a pairwise classifier.

CBEAR is three parts on the classifier layer (``cbear/classifier.py``), each in its own file with only its own
settings:

- the **backbone** (``cbear/backbones.py``): "sac", Algorithm 1's actor-critic, or "td3", TD3's as TD3+BC keeps it;
- the **actor objective** (``cbear/objectives.py``): "filtered_bc", classifier-filtered cloning (the default), or
  "eq7", the paper's Eq. 7;
- the **pairing** (``cbear/pairing.py``): "knn" (the default), "neighbor" (§4.2.3) or "policy" (Appendix A.6) pairs,
  valued by Eq. 4.

The classifier's soft labels and loss (Eq. 5–6) are ``ClassifierConstraint`` in ``common/constraints.py``.

The default departs from the paper: Eq. 7 has no term that keeps π inside the data's support, and on the MuJoCo
datasets it does not learn; "filtered_bc" keeps the classifier doing the work but only ever moves π towards dataset
actions, and "knn" pairs compare two dataset actions, so no label asks Q′ about an action outside the data. The
paper's form is one option away: ``CBEAR(..., actor_objective="eq7", pairing="neighbor")``. The numbers of both are in
the benchmark report (``benchmarks/results/CLAIMS.md``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.cbear.backbones import BACKBONES, SACBackbone, make_backbone
from sb3_cbear.cbear.classifier import ClassifierAlgorithm
from sb3_cbear.cbear.legacy import upgrade_cbear
from sb3_cbear.cbear.objectives import OBJECTIVES, Eq7, FilteredCloning
from sb3_cbear.cbear.policies import CBEARPolicy
from sb3_cbear.common.messages import short_repr
from sb3_cbear.common.validation import OFFLINE_CHECKS, Check, check_arguments, choice, real, resolve_part_settings

#: CBEAR's own arguments and their rules (its parts' settings are ``None`` for "the part's default"); the classifier
#: layer's are ``CLASSIFIER_CHECKS``, the shared ones ``OFFLINE_CHECKS``.
CBEAR_CHECKS: dict[str, Check] = {
    "backbone": choice(*BACKBONES),
    "actor_objective": choice(*OBJECTIVES),
    "quality_weight": real(0.0),
    "entropy_weight": real(0.0, optional=True),
    "max_filter_weight": real(0.0, low_open=True, optional=True),
    "q_weight": real(0.0, optional=True),
    "actor_weight_decay": real(0.0, optional=True),
}


class CBEAR(ClassifierAlgorithm):
    """Classification-BEAR (Algorithm 1): a backbone × an actor objective × a pairing.

    Per gradient step: Q-ensemble update, classifier update on one action pair per state (Eq. 4–6), actor update,
    target soft update (the "td3" backbone runs the last three every second step).

    A setting that the chosen parts do not read is refused with a ``ValueError`` naming it and the parts that read
    it; leaving a part's setting at ``None`` gives that part's default.

    :param policy: "MlpPolicy" or a :class:`CBEARPolicy` subclass
    :param env: the environment (optional for training, needed for evaluation)
    :param dataset: path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``
    :param backbone: "sac" (default; Algorithm 1's: a′ ~ π(·|s′), min-Q, every-step updates, σ fitted) or "td3" (not
        the paper's: TD3's target actor and smoothing 0.2 / 0.5, Q1 actor term, delayed updates 2, deterministic μ;
        needs ``n_target_samples=1`` and ``actor_objective="filtered_bc"``)
    :param actor_objective: "filtered_bc" (default; classifier-weighted cloning of the dataset actions, departs from the
        paper) or "eq7" (the paper's Eq. 7)
    :param quality_weight: λ: with "eq7" the weight of C in Eq. 7 (1.0, §5.1); with "filtered_bc" the inverse
        temperature of the classifier's log-odds in the cloning weight w = min(exp(λ·ℓ), w_max) (0: plain behavior
        cloning)
    :param entropy_weight: "sac" only: β of Eq. 7 (None: 0.01, §5.1); H[π] is estimated by −log π(a|s) of a sample
    :param max_filter_weight: "filtered_bc" only: w_max, the cap of the cloning weight (None: 20, CRR's)
    :param q_weight: the weight of a −Q term in the actor's loss. "filtered_bc": TD3+BC's α on −Q(s, tanh μ(s)) / mean|Q|
        (None: 2.5 with "td3", TD3+BC's; 0 with "sac"), the cloning weights then at batch mean 1. "eq7": −Q(s, a_π)
        (None: 0, Eq. 7 exactly; 1: Appendix A.4's J = E[Q + λ·C])
    :param actor_weight_decay: decoupled (AdamW) weight decay of the actor's optimizer (None: 1.0 for "filtered_bc"
        on "sac", else 0; the paper has none). Not in the paper: without it the cloning actor, trained long, fits each
        dataset action, the ε-random ones included; the decay keeps it smooth
    :param kwargs: the classifier layer's arguments (:class:`~sb3_cbear.cbear.classifier.ClassifierAlgorithm`:
        classifier_temperature τ, label_smoothing α, classifier_max_grad_norm, pairing, neighbor_epsilon ε,
        max_neighbors, partners_in_batch) and the shared ones of :class:`OfflineAlgorithm` (learning_rate 3e-4,
        batch_size 256, tau 0.005, gamma 0.99, n_critics 2, critic_max_grad_norm 1.0, actor_max_grad_norm 0.5: the
        values of §5.1)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": CBEARPolicy}
    policy: CBEARPolicy
    own_checks = CBEAR_CHECKS

    def __init__(
        self,
        policy: str | type[CBEARPolicy],
        env: Any = None,
        dataset: Any = None,
        backbone: str = "sac",
        actor_objective: str = "filtered_bc",
        quality_weight: float = 1.0,
        entropy_weight: float | None = None,
        max_filter_weight: float | None = None,
        q_weight: float | None = None,
        actor_weight_decay: float | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        owner = type(self).__name__
        check_arguments(owner, CBEAR_CHECKS, locals())
        # policy_kwargs is read below, before OfflineAlgorithm checks the shared arguments: check it here.
        check_arguments(owner, {"policy_kwargs": OFFLINE_CHECKS["policy_kwargs"]}, kwargs)
        if backbone == "td3" and actor_objective == "eq7":
            raise ValueError(f"{owner}: actor_objective='eq7' needs backbone='sac' (Eq. 7's entropy term and its sampled "
                             "a_π need the stochastic actor); backbone='td3' trains actor_objective='filtered_bc'")
        if backbone == "td3" and kwargs.get("n_target_samples", 1) != 1:
            raise ValueError(f"{owner}: backbone='td3' values one smoothed action per s′; got "
                             f"n_target_samples={short_repr(kwargs['n_target_samples'])} (pass 1, or backbone='sac')")
        self.backbone, self.actor_objective, self.quality_weight = backbone, actor_objective, quality_weight
        parts = {"backbone": backbone, "actor_objective": actor_objective}
        settings = {"entropy_weight": entropy_weight, "max_filter_weight": max_filter_weight, "q_weight": q_weight,
                    "actor_weight_decay": actor_weight_decay}
        vars(self).update(resolve_part_settings(owner, parts, {"backbone": BACKBONES, "actor_objective": OBJECTIVES},
                                                settings))
        # The actor's optimizer is the policy's: the decay travels in policy_kwargs (and is saved with the policy).
        kwargs["policy_kwargs"] = {"actor_weight_decay": self.actor_weight_decay, **(kwargs.get("policy_kwargs") or {})}
        super().__init__(policy, env, dataset, _init_setup_model=_init_setup_model, **kwargs)

    def _part_choices(self) -> tuple[dict[str, str], dict[str, dict[str, dict[str, Any]]]]:
        parts, tables = super()._part_choices()
        return ({"backbone": self.backbone, "actor_objective": self.actor_objective, **parts},
                {"backbone": BACKBONES, "actor_objective": OBJECTIVES, **tables})

    @classmethod
    def upgrade_saved_data(cls, data: dict[str, Any], source: str) -> dict[str, Any]:
        return upgrade_cbear(data, source)

    def _policy_arguments(self) -> dict[str, Any]:
        arguments = super()._policy_arguments()
        if self.backbone == "td3":
            arguments["use_actor_target"] = True
        return arguments

    def _setup_constraints(self) -> None:
        super()._setup_constraints()
        self._backbone: SACBackbone = make_backbone(self.backbone, self.policy, self._members)
        classifier = self.policy.classifier
        if self.actor_objective == "eq7":
            self._objective: FilteredCloning | Eq7 = Eq7(self._backbone, classifier, self._members, self.quality_weight,
                                                          self.q_weight, self.entropy_weight)
        else:
            self._objective = FilteredCloning(self._backbone, classifier, self._members, self.quality_weight,
                                              self.max_filter_weight, self.q_weight, self.entropy_weight)

    def _constraint_attributes(self) -> list[str]:
        return [*super()._constraint_attributes(), "_backbone", "_objective"]

    def _target_action(self, next_obs: th.Tensor) -> th.Tensor:
        return self._backbone.target_action(next_obs)

    def _update_targets(self) -> None:
        super()._update_targets()
        self._backbone.update_targets(self.tau)

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        # 1. Q-ensemble on the backbone's TD target (Algorithm 1, UpdateQNetwork).
        critic_loss, q_mean, td_target = self._update_critic(batch)
        stats = {"critic_loss": critic_loss, "q_mean": q_mean}
        # TD3's delayed policy update ("td3"; Algorithm 1 updates every network every step): steps 2–4 run on every
        # policy_delay-th step only, and their values are logged as means over the steps that ran them.
        if self._n_updates % self._backbone.policy_delay != 0:
            return stats
        # 2. One action pair per state, valued by Eq. 4 (GenerateActionPairs), and the classifier on their soft
        #    labels, Eq. 5–6 (TrainClassifier).
        pairs, logits, classifier_stats = self._update_classifier(batch, indices, td_target)
        # 3. Policy improvement (UpdatePolicy: the classifier-filtered cloning by default, or Eq. 7).
        actor_loss, actor_stats = self._objective.loss(batch, pairs, logits)
        self._update_actor(actor_loss)
        # 4. Target networks (SoftUpdate; "td3" also moves its target actor).
        self._update_targets()
        return {**stats, "actor_loss": actor_loss.detach(), **actor_stats, **classifier_stats}
