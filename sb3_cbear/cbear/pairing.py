"""CBEAR's pairing: which two actions the classifier compares at a state, and the values that order them (Eq. 4).

Three pairings, each a small object with one job: draw the minibatch (``sample_indices``) and turn it into one action
pair per state (``pairs``), the (s, a1, a2, Q1, Q2) the classifier's soft labels (Eq. 5–6) are made of.

- ``"knn"`` (:class:`NeighborPairs` with an unbounded radius; the default, not the paper's): a partner transition
  among the ``max_neighbors`` nearest states in z-scored space, whatever their distance, so that every pair compares
  two *dataset* actions and no label queries Q′ at an action outside the data. With ``in_batch=True`` the partners
  are the minibatch's second half (see :class:`NeighborPairs`).
- ``"neighbor"`` (:class:`NeighborPairs`, §4.2.3 and Algorithm 1 GenerateActionPairs): a partner within ε; where a
  state has none, the policy pair below (the paper asks for "exactly one valid pair per state" and does not say what
  to do without a partner; Algorithm 1 would skip the state, we keep the batch whole).
- ``"policy"`` (:class:`PolicyPairs`, Appendix A.6): the dataset action against a′ ~ π(·|s), both valued by Q′ at s.

Ensemble reduction: Q′ is the minimum over the target critics (the paper has one Q′; the minimum is the ensemble's
usual conservative estimate and what the critic's own target uses).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch as th

from sb3_cbear.common.members import Members
from sb3_cbear.common.networks import QEnsemble, TanhGaussianActor
from sb3_cbear.data import NeighborIndex

#: The pairings and the settings each one reads, with their defaults (the constructors refuse a setting the chosen
#: pairing does not read): k of "knn"; ε of §4.2.3 (0.01) and the neighbors kept per state (16) of "neighbor".
PAIRINGS: dict[str, dict[str, Any]] = {
    "knn": {"max_neighbors": 10, "partners_in_batch": False},
    "neighbor": {"neighbor_epsilon": 0.01, "max_neighbors": 16},
    "policy": {},
}


@dataclass
class ActionPairs:
    """One pair per state for the classifier: C should say ``first`` beats ``second`` at ``obs`` with the soft label
    of (``first_values`` − ``second_values``)/τ (Eq. 5–6).

    :param partner_rate: the share of the rows paired with a dataset partner (each member's own), logged as
        ``neighbor_pair_rate``; None for policy pairs
    :param in_batch: the pairs are rows i and i + B/2 of the minibatch (``first`` is the first half's actions,
        ``second`` the second half's), so the step's own logits judge every row of the batch (C is antisymmetric)
    """

    obs: th.Tensor
    first: th.Tensor
    second: th.Tensor
    first_values: th.Tensor
    second_values: th.Tensor
    partner_rate: th.Tensor | None = None
    in_batch: bool = False


class PolicyPairs:
    """Appendix A.6: (s, a_data) against (s, a′), a′ ~ π(·|s); Q1 = Q′(s, a_data), Q2 = Q′(s, a′).

    :param actor: π, sampled without gradient
    :param critic_target: Q′
    :param members: the runs the batch rows belong to (``common/members.py``)
    """

    def __init__(self, actor: TanhGaussianActor, critic_target: QEnsemble, members: Members) -> None:
        self.actor, self.critic_target, self.members = actor, critic_target, members

    def attach(self, buffer: Any, device: th.device, warn: bool = True) -> None:
        """Build what the pairing needs from the replay buffer (nothing, here)."""

    def sample_indices(self, buffer: Any, batch_size: int) -> th.Tensor:
        """``batch_size`` uniform rows (per member)."""
        return buffer.sample_indices(batch_size, self.members)

    @th.no_grad()
    def pairs(self, batch: Any, indices: th.Tensor, td_target: th.Tensor) -> ActionPairs:
        obs, data_actions = batch.observations, batch.actions
        return ActionPairs(obs, data_actions, *self.policy_pair(obs, data_actions))

    def policy_pair(self, obs: th.Tensor, data_actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """a′ ~ π(·|s), Q′(s, a_data), Q′(s, a′) (one target-critic forward of 2B rows)."""
        a_policy = self.actor.action(obs, deterministic=False)
        rows = self.members
        values = self.critic_target(rows.rows_cat([obs, obs]), rows.rows_cat([data_actions, a_policy])).min(0).values
        q_data, q_policy = rows.rows_chunk(values, 2)
        return a_policy, q_data, q_policy


class NeighborPairs(PolicyPairs):
    """§4.2.3 and Eq. 4: a partner transition (s₂, a₂, r₂, s₂′) among a state's kept neighbors, both sides valued at
    their own transition, Q_k = r_k + γ·(1 − d_k)·V′(s_k′) (Eq. 4, with the usual terminal mask, which the paper's
    formula omits): Q1 is the critic's own TD target of the batch row, Q2 the same estimator applied to the partner.

    :param td_target: the critic's target estimator (``OfflineAlgorithm._td_target``), applied to the partners so
        that both sides of a pair are valued the same way
    :param epsilon: the radius ε of §4.2.3 in z-scored L2 (``math.inf``: the k nearest, the "knn" pairing)
    :param max_neighbors: neighbors kept per state; a partner is drawn uniformly among them
    :param in_batch: "knn" only. False: the minibatch is ``batch_size`` uniform rows and each row's partner is
        fetched and valued apart (one more actor and target-critic forward of B rows). True (not in the paper): the
        minibatch is B/2 uniform rows followed by their partners, so the critic's TD targets of the second half are
        the partners' Eq. 4 values (no extra forward), at the price of a critic minibatch whose halves are neighbors
    """

    def __init__(self, actor: TanhGaussianActor, critic_target: QEnsemble, members: Members,
                 td_target: Callable[[Any], th.Tensor], epsilon: float, max_neighbors: int,
                 in_batch: bool = False) -> None:
        super().__init__(actor, critic_target, members)
        self.td_target, self.epsilon, self.max_neighbors, self.in_batch = td_target, epsilon, max_neighbors, in_batch
        self.index: NeighborIndex | None = None
        self.buffer: Any = None

    def attach(self, buffer: Any, device: th.device, warn: bool = True) -> None:
        """The neighbor index of the buffer's normalized rows, shared with every model that has the same rows (K
        seeds on one dataset build it once).

        :param warn: warn when no state has a partner within ε (once per model: not again when its networks are
            rebound for stacked training)
        """
        self.buffer = buffer
        observations = buffer.observations.reshape(buffer.buffer_size, -1)
        self.index = NeighborIndex.shared(observations, self.epsilon, self.max_neighbors, device=device)
        if warn and math.isfinite(self.epsilon) and self.index.coverage == 0:
            warnings.warn(
                f"pairing='neighbor': no state of the dataset has a neighbor within neighbor_epsilon={self.epsilon} "
                "(z-scored L2, §4.2.3), so pairing='neighbor' trains on policy pairs (Appendix A.6) only",
                stacklevel=4,
            )

    def sample_indices(self, buffer: Any, batch_size: int) -> th.Tensor:
        """``in_batch``: B/2 uniform rows, then each one's partner (pairs are rows i and i + B/2); else uniform rows."""
        if not self.in_batch:
            return super().sample_indices(buffer, batch_size)
        assert self.index is not None
        anchors = buffer.sample_indices(batch_size // 2, self.members)
        partners = self.index.partners(anchors, self.members)
        # A row without any other row (a dataset of one transition) pairs with itself: C(s, a, a) = ½ by construction.
        return self.members.rows_cat([anchors, th.where(partners >= 0, partners, anchors)])

    @th.no_grad()
    def pairs(self, batch: Any, indices: th.Tensor, td_target: th.Tensor) -> ActionPairs:
        assert self.index is not None
        rows = self.members
        if self.in_batch:
            # Pair i is (s_i, a_i, a_{i+B/2}) valued by the two rows' own TD targets: Eq. 4 with no extra forward.
            anchors, partners = rows.rows_chunk(indices, 2)
            first, second = rows.rows_chunk(batch.actions, 2)
            q1, q2 = rows.rows_chunk(td_target, 2)
            # A partner is never its anchor (the index excludes the row itself), but for a one-row dataset.
            rate = rows.member_means((partners != anchors).float())
            return ActionPairs(rows.rows_chunk(batch.observations, 2)[0], first, second, q1, q2, rate, in_batch=True)
        obs, data_actions = batch.observations, batch.actions
        if self.index.coverage == 0:
            # No state has a partner within ε (the MuJoCo sets at ε = 0.01): every row takes the policy pair, built
            # directly instead of valuing partners that are all thrown away.
            return ActionPairs(obs, data_actions, *self.policy_pair(obs, data_actions),
                               partner_rate=rows.member_means(th.zeros(obs.shape[0], device=obs.device)))
        partner_index = self.index.partners(indices, rows)
        partner = self.buffer.get_samples(partner_index.clamp(min=0))
        a2, q1, q2 = partner.actions, td_target, self.td_target(partner)  # Eq. 4 for both transitions
        has_partner = partner_index >= 0
        if self.index.coverage < 1.0:
            # The policy pair (Appendix A.6) where no partner exists ("knn" gives every row one: never computed).
            a_policy, q_data, q_policy = self.policy_pair(obs, data_actions)
            a2 = th.where(has_partner.unsqueeze(-1), a2, a_policy)
            q1, q2 = th.where(has_partner, q1, q_data), th.where(has_partner, q2, q_policy)
        return ActionPairs(obs, data_actions, a2, q1, q2, rows.member_means(has_partner.float()))


def make_pairing(name: str, actor: TanhGaussianActor, critic_target: QEnsemble, members: Members,
                 td_target: Callable[[Any], th.Tensor], neighbor_epsilon: float | None = None,
                 max_neighbors: int | None = None, partners_in_batch: bool | None = None) -> PolicyPairs:
    """The pairing object for a pairing's name and its (resolved) settings."""
    if name == "policy":
        return PolicyPairs(actor, critic_target, members)
    assert max_neighbors is not None
    epsilon = math.inf if name == "knn" else float(neighbor_epsilon)  # type: ignore[arg-type]
    return NeighborPairs(actor, critic_target, members, td_target, epsilon, max_neighbors, bool(partners_in_batch))
