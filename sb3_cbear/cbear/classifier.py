"""The classifier layer CBEAR and HybridBEAR share: C_φ's settings, its pairs and its training step.

:class:`ClassifierAlgorithm` is an :class:`OfflineAlgorithm` that owns the pairwise classifier (Eq. 5–6,
``common/constraints.py``) and a pairing (``cbear/pairing.py``, Eq. 4); CBEAR adds a backbone and an actor objective
(``cbear/cbear.py``), HybridBEAR BEAR's MMD (``hybrid/hybrid_bear.py``). Nothing here knows either of them.
"""

from __future__ import annotations

from typing import Any

import torch as th

from sb3_cbear.cbear.pairing import PAIRINGS, ActionPairs, PolicyPairs, make_pairing
from sb3_cbear.common.constraints import ClassifierConstraint
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.common.validation import (
    Check,
    check_arguments,
    choice,
    flag,
    integer,
    real,
    resolve_part_settings,
    unread_part_settings,
)

#: The classifier layer's arguments and their rules (its pairing's settings are ``None`` for "the pairing's default").
CLASSIFIER_CHECKS: dict[str, Check] = {
    "classifier_temperature": real(0.0, low_open=True),  # Eq. 5 divides by it
    "label_smoothing": real(0.0, 1.0),  # Eq. 6 mixes with it
    "classifier_max_grad_norm": real(0.0, low_open=True, optional=True),
    "pairing": choice(*PAIRINGS),
    "neighbor_epsilon": real(0.0, allow_inf=True, optional=True),
    "max_neighbors": integer(1, optional=True),
    "partners_in_batch": flag(optional=True),
}


class ClassifierAlgorithm(OfflineAlgorithm):
    """An offline algorithm trained with CBEAR's pairwise classifier C_φ on one action pair per state.

    Subclasses call :meth:`_update_classifier` in their train step; the pairing draws the minibatch and makes the
    pairs.

    :param classifier_temperature: τ of Eq. 5 (0.5, §5.1)
    :param label_smoothing: α of Eq. 6 (0.1, §5.1)
    :param classifier_max_grad_norm: gradient clipping of the classifier (1.0, §5.1; None: off)
    :param pairing: "knn", "neighbor" or "policy" (``cbear/pairing.py``)
    :param neighbor_epsilon: "neighbor" only: ε of §4.2.3 (None: 0.01)
    :param max_neighbors: "knn" and "neighbor": neighbors kept per state, a partner drawn uniformly among them (None:
        10 for "knn", 16 for "neighbor")
    :param partners_in_batch: "knn" only: the minibatch is B/2 uniform rows followed by their partners, whose TD
        targets are then the partners' Eq. 4 values (None: False; see :class:`~sb3_cbear.cbear.pairing.NeighborPairs`)
    """

    own_checks = CLASSIFIER_CHECKS

    def __init__(
        self,
        policy: Any,
        env: Any = None,
        dataset: Any = None,
        classifier_temperature: float = 0.5,
        label_smoothing: float = 0.1,
        classifier_max_grad_norm: float | None = 1.0,
        pairing: str = "knn",
        neighbor_epsilon: float | None = None,
        max_neighbors: int | None = None,
        partners_in_batch: bool | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        owner = type(self).__name__
        check_arguments(owner, CLASSIFIER_CHECKS, locals())
        self.classifier_temperature = classifier_temperature
        self.label_smoothing = label_smoothing
        self.classifier_max_grad_norm = classifier_max_grad_norm
        self.pairing = pairing
        # The pairing's settings: None is its default; one the pairing does not read is refused (None is stored).
        settings = {"neighbor_epsilon": neighbor_epsilon, "max_neighbors": max_neighbors,
                    "partners_in_batch": partners_in_batch}
        vars(self).update(resolve_part_settings(owner, {"pairing": pairing}, {"pairing": PAIRINGS}, settings))
        if self.partners_in_batch and kwargs.get("batch_size", 256) % 2:
            raise ValueError(f"{type(self).__name__}: partners_in_batch=True needs an even batch_size (B/2 rows + "
                             f"their partners), got batch_size={kwargs['batch_size']}")
        super().__init__(policy, env, dataset, _init_setup_model=_init_setup_model, **kwargs)

    def _part_choices(self) -> tuple[dict[str, str], dict[str, dict[str, dict[str, Any]]]]:
        """The chosen part of each kind and the kinds' tables (a subclass adds its own kinds)."""
        return {"pairing": self.pairing}, {"pairing": PAIRINGS}

    def settings_not_read(self) -> dict[str, str]:
        """The part settings this model's parts do not read (giving one is refused), each with the parts that would:
        ``{"neighbor_epsilon": "pairing='neighbor'", ...}``. The tuner leaves them out of its search space."""
        return unread_part_settings(*self._part_choices())

    def _setup_constraints(self) -> None:
        self.classifier_constraint = ClassifierConstraint(
            self.policy.classifier,
            temperature=self.classifier_temperature,
            label_smoothing=self.label_smoothing,
            max_grad_norm=self.classifier_max_grad_norm,
            members=self._members,
        )
        self._pairs: PolicyPairs = make_pairing(
            self.pairing, self.actor, self.critic_target, self._members, self._td_target,
            neighbor_epsilon=self.neighbor_epsilon, max_neighbors=self.max_neighbors,
            partners_in_batch=self.partners_in_batch,
        )
        if self.replay_buffer is not None:  # networks rebound (stacked members): the shared index, no second build
            self._pairs.attach(self.replay_buffer, self.device, warn=False)

    def _constraint_attributes(self) -> list[str]:
        return ["classifier_constraint", "_pairs"]

    def _on_replay_buffer_ready(self) -> None:
        assert self.replay_buffer is not None
        self._pairs.attach(self.replay_buffer, self.device)

    @property
    def neighbor_index(self) -> Any:
        """The pairing's neighbor index over the dataset's states (None for policy pairs or before training)."""
        return getattr(self._pairs, "index", None)

    def _minibatch_indices(self, buffer: Any, batch_size: int) -> th.Tensor:
        return self._pairs.sample_indices(buffer, batch_size)

    def _update_classifier(self, batch: Any, indices: th.Tensor,
                           td_target: th.Tensor) -> tuple[ActionPairs, th.Tensor, dict[str, th.Tensor]]:
        """Algorithm 1's GenerateActionPairs and TrainClassifier: one pair per state valued by Eq. 4, one step on
        their soft labels (Eq. 5–6).

        :param td_target: the critic's target r + γ(1 − d)·V′(s′) of the batch rows: Eq. 4's Q1, not recomputed
        :return: the pairs, the step's logits (before its update) and the values to log
        """
        pairs = self._pairs.pairs(batch, indices, td_target)
        stats, logits = self.classifier_constraint.update(pairs)
        if pairs.partner_rate is not None:
            stats["neighbor_pair_rate"] = pairs.partner_rate
        return pairs, logits, stats
