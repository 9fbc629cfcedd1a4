"""The two policy constraints of the paper, as small objects the algorithms compose (§4.5).

BEAR's is a distribution constraint (MMD to a VAE behavior model, with a Lagrange multiplier); CBEAR's is a
quality constraint (a pairwise classifier trained on Q-value orderings). HybridBEAR uses both. Each object owns its
model's training step and returns the term the actor adds to its loss, so no algorithm copies another's code.
The networks and their optimizers live in the policy (so SB3's zip saves them); these objects only hold references.
"""

from __future__ import annotations

from typing import Literal

import torch as th
from torch.nn import functional as F

from sb3_cbear.common.members import SINGLE, Members
from sb3_cbear.common.networks import BehaviorVAE, PairwiseClassifier, QEnsemble, TanhGaussianActor
from sb3_cbear.common.utils import optimizer_step
from sb3_cbear.common.validation import check_one_of


# --------------------------------------------------------------------------------------------------------------
# BEAR: maximum mean discrepancy (paper §4.5, Eq. 8; Kumar et al. 2019)
# --------------------------------------------------------------------------------------------------------------
def mmd(x: th.Tensor, y: th.Tensor, kernel: Literal["laplacian", "gaussian"], sigma: float) -> th.Tensor:
    """MMD between two sets of N samples per state, as BEAR's authors compute it.

    MMD(π(·|s), β(·|s)) = ‖E_π[φ(a)] − E_β[φ(a)]‖_H (paper Eq. 8), estimated per state with the kernel trick:
    sqrt(k(x,x) + k(y,y) − 2 k(x,y) + 1e-6), each k the mean over the N×N sample pairs. Cost O(B·N²·A): linear in
    the batch size B, quadratic only in the per-state sample count N (``docs/bear-reference.md``).
    Laplacian kernel exp(−‖x−y‖₁ / (2σ)); Gaussian exp(−‖x−y‖₂² / (2σ)) (σ, not σ², as the authors wrote it).

    :param x: (B, N, A) policy samples (pre-tanh)
    :param y: (B, N, A) behavior samples (pre-tanh)
    :return: (B,) MMD per state
    """

    def mean_kernel(a: th.Tensor, b: th.Tensor) -> th.Tensor:
        diff = a.unsqueeze(2) - b.unsqueeze(1)  # (B, N, N, A)
        distance = diff.abs().sum(-1) if kernel == "laplacian" else diff.pow(2).sum(-1)
        return th.exp(-distance / (2.0 * sigma)).mean(dim=(1, 2))

    return th.sqrt(mean_kernel(x, x) + mean_kernel(y, y) - 2.0 * mean_kernel(x, y) + 1e-6)


class MMDConstraint:
    """BEAR's support constraint: MMD(π, β̂) ≤ ε enforced by dual gradient ascent on log α.

    :param vae: the behavior model β̂ (trained here each step)
    :param kernel: "laplacian" or "gaussian"
    :param sigma: kernel bandwidth σ (authors: laplacian 20; their advice for HalfCheetah: gaussian 20)
    :param n_samples: N policy and N behavior samples per state (authors 10)
    :param threshold: ε, the MMD target of the Lagrangian (0.05)
    :param log_alpha: the Lagrange multiplier's log, a leaf tensor (None: fixed weight, as HybridBEAR uses)
    :param alpha_optimizer: optimizer of log_alpha
    :param log_alpha_bounds: clamp of log α after each dual step ((-5, 10), authors)
    :param max_grad_norm: gradient clipping of the VAE (None: off, as the authors train it)
    :param members: the runs the batch rows belong to (``common/members.py``); K stacked members have K multipliers
    """

    def __init__(
        self,
        vae: BehaviorVAE,
        kernel: Literal["laplacian", "gaussian"] = "laplacian",
        sigma: float = 20.0,
        n_samples: int = 10,
        threshold: float = 0.05,
        log_alpha: th.Tensor | None = None,
        alpha_optimizer: th.optim.Optimizer | None = None,
        log_alpha_bounds: tuple[float, float] = (-5.0, 10.0),
        max_grad_norm: float | None = None,
        members: Members = SINGLE,
    ) -> None:
        check_one_of("mmd_kernel", kernel, ("laplacian", "gaussian"))
        self.vae, self.kernel, self.sigma = vae, kernel, sigma
        self.n_samples, self.threshold = n_samples, threshold
        self.log_alpha, self.alpha_optimizer, self.log_alpha_bounds = log_alpha, alpha_optimizer, log_alpha_bounds
        self.max_grad_norm = max_grad_norm
        self.members = members
        self._vae_params = list(vae.parameters())

    def update_behavior_model(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """One VAE step on the batch's dataset actions. :return: the VAE loss (detached)."""
        loss = self.vae.loss(obs, actions)
        optimizer_step(self.vae.optimizer, loss, self._vae_params, self.max_grad_norm, self.members)
        return loss.detach()

    def distance(self, obs: th.Tensor, policy_pre_tanh: th.Tensor) -> th.Tensor:
        """MMD per state between the policy's pre-tanh samples and fresh behavior-model samples.

        The authors compare raw (pre-tanh) actions "to prevent gradient dying out due to saturation"; the VAE's
        decoder output is also pre-tanh (d3rlpy's 2023+ inverted squash flag compares tanh'd VAE samples with
        pre-tanh policy samples: a bug we do not copy).

        :param policy_pre_tanh: (B, N, A)
        :return: (B,)
        """
        with th.no_grad():
            behavior_pre_tanh = self.vae.sample_pre_tanh(obs, self.n_samples)
        return mmd(policy_pre_tanh, behavior_pre_tanh, self.kernel, self.sigma)

    @property
    def alpha(self) -> th.Tensor:
        """α, (1,) for one model; (K,) for K stacked members."""
        assert self.log_alpha is not None
        return self.log_alpha.exp()

    def update_multiplier(self, mmd_value: th.Tensor) -> th.Tensor:
        """Dual ascent: α grows while E[MMD] > ε and shrinks below it. :return: the dual loss (detached)."""
        assert self.log_alpha is not None and self.alpha_optimizer is not None
        # Minimizing −α·(MMD − ε) over log α is gradient ascent on the Lagrangian's dual (authors' algos.py).
        # K stacked members: the sum of the K members' losses, each with its own α and its own rows' mean MMD.
        loss = -(self.log_alpha.exp() * (self.members.member_means(mmd_value.detach()) - self.threshold))
        self.alpha_optimizer.zero_grad(set_to_none=True)
        self.members.total(loss).backward()
        self.alpha_optimizer.step()
        with th.no_grad():
            self.log_alpha.clamp_(*self.log_alpha_bounds)
        return loss.detach()


# --------------------------------------------------------------------------------------------------------------
# CBEAR: the pairwise action-quality classifier (paper §4.2, Eq. 4–6, Algorithm 1, Appendix A.6)
# --------------------------------------------------------------------------------------------------------------
def soft_labels(q1: th.Tensor, q2: th.Tensor, temperature: float, label_smoothing: float) -> th.Tensor:
    """Eq. 5: p = σ((Q1 − Q2) / τ); Eq. 6: ŷ = (1 − α)·p + 0.5·α."""
    p = th.sigmoid((q1 - q2) / temperature)  # Eq. 5
    return (1.0 - label_smoothing) * p + 0.5 * label_smoothing  # Eq. 6


class ClassifierConstraint:
    """CBEAR's quality constraint: C_φ learns Q-orderings of action pairs, and the actor maximizes C(s, a_π, a_data).

    Pairs (``pairing``), both ways the paper describes:

    - ``"policy"`` (Appendix A.6): for each batch transition (s, a), a′ ~ π(·|s); labels from the target critic,
      Q1 = Q′(s, a), Q2 = Q′(s, a′). Always defined, exactly one pair per state.
    - ``"neighbor"`` (§4.2.3, Eq. 4, Algorithm 1 GenerateActionPairs): a partner transition (s₂, a₂, r₂, s₂′) whose
      z-scored state lies within ε of s; Q_k = r_k + γ·(1 − d_k)·Q′(s_k′, π(s_k′)) (Eq. 4, with the usual terminal
      mask, which the paper's formula omits). Where no partner exists the policy pair is used: the paper requires
      "exactly one valid pair per state" (§4.2.3) but does not say what to do without a partner, and Algorithm 1
      would simply skip the state; we keep the batch whole instead.

    Ensemble reduction: Q′ is the minimum over the target critics (the paper has one Q′; the minimum is the
    ensemble's usual conservative estimate and is what the critic's own target uses).

    :param classifier: C_φ (its optimizer is ``classifier.optimizer``)
    :param actor: π_ψ, used for a′ and π(s′) without gradient
    :param critic_target: Q′
    :param temperature: τ of Eq. 5 (0.5, §5.1)
    :param label_smoothing: α of Eq. 6 (0.1, §5.1)
    :param pairing: "policy" or "neighbor"
    :param gamma: discount of Eq. 4
    :param max_grad_norm: gradient clipping of the classifier (1.0, §5.1)
    :param members: the runs the batch rows belong to (``common/members.py``)
    :param pair_values: how partner pairs are valued: "td" (Eq. 4: each transition's r + γ·(1 − d)·Q′(s′, π(s′)), at
        its own state), "critic" (not in the paper: Q′(s, a_data) and Q′(s, a_partner), both at the batch state) or
        "advantage" (not in the paper: Eq. 4 minus each transition's own state value, A_k = Q_k − Q′(s_k, μ_π(s_k)), so
        a pair of neighboring states is ordered by how much better each action did than π there, not by which state
        is worth more)
    """

    def __init__(
        self,
        classifier: PairwiseClassifier,
        actor: TanhGaussianActor,
        critic_target: QEnsemble,
        temperature: float = 0.5,
        label_smoothing: float = 0.1,
        pairing: Literal["policy", "neighbor"] = "policy",
        gamma: float = 0.99,
        max_grad_norm: float | None = 1.0,
        pair_values: Literal["td", "critic", "advantage"] = "td",
        members: Members = SINGLE,
    ) -> None:
        check_one_of("pair_values", pair_values, ("td", "critic", "advantage"))
        check_one_of("pairing", pairing, ("policy", "neighbor"))
        if temperature <= 0:
            raise ValueError(f"classifier_temperature must be > 0 (Eq. 5 divides by it), got {temperature}")
        if not 0.0 <= label_smoothing <= 1.0:
            raise ValueError(f"label_smoothing must lie in [0, 1] (Eq. 6), got {label_smoothing}")
        self.classifier, self.actor, self.critic_target = classifier, actor, critic_target
        self.temperature, self.label_smoothing = temperature, label_smoothing
        self.pairing, self.gamma, self.max_grad_norm = pairing, gamma, max_grad_norm
        self.pair_values = pair_values
        self.members = members
        self._classifier_params = list(classifier.parameters())
        self.last_logits: th.Tensor | None = None

    @th.no_grad()
    def make_pairs(self, batch, partner=None, partner_index: th.Tensor | None = None, td_target=None, td_target_fn=None,
                   every_row_has_partner: bool = False):
        """One pair per batch state: (s, a1, a2, Q1, Q2).

        :param batch: ReplayBufferSamples (normalized observations, actions in [-1, 1])
        :param partner: ReplayBufferSamples of each row's neighbor (``"neighbor"`` pairing); rows without one arbitrary
        :param partner_index: (B,) partner indices, -1 where none
        :param td_target: r + γ(1 − d)·V′(s′) of the batch rows, already computed by the critic update: Eq. 4's Q1
        :param td_target_fn: the estimator that produced ``td_target``, applied to the partner for Eq. 4's Q2, so both
            sides of a pair are valued the same way (whatever the target's sample count and ensemble mix)
        :param every_row_has_partner: the index gives every dataset row a partner ("knn" pairing), so the policy-pair
            fallback (an actor sample and 2B target-critic rows per step) is never used and is not computed
        """
        obs, data_actions = batch.observations, batch.actions
        if self.pairing == "policy" or partner is None:
            # partner None: "neighbor" pairing on a dataset where no state has a partner within ε (see CBEAR).
            return (obs, data_actions, *self._policy_pair(obs, data_actions))
        assert partner_index is not None and td_target is not None and td_target_fn is not None
        if self.pair_values == "critic":
            # Both actions valued at the batch state s by Q′ (not Eq. 4): the partner's action is a dataset action of a
            # nearby state, so Q′ is asked about an action near the data, and the two values differ by action only.
            a2 = partner.actions
            if not every_row_has_partner:  # only the policy's action is needed: both are valued together below
                a_policy = self.actor.action(obs, deterministic=False)
                a2 = th.where((partner_index >= 0).unsqueeze(-1), a2, a_policy)
            q1, q2 = self.values_at(obs, data_actions, a2)
            return obs, data_actions, a2, q1, q2
        # Eq. 4 for both transitions of the pair.
        a2, q1, q2 = partner.actions, td_target, td_target_fn(partner)
        if self.pair_values == "advantage":
            # Each Eq. 4 value minus its own state's value V′(s_k) = min_j Q′_j(s_k, μ_π(s_k)). Neighboring states still
            # differ in worth by more than their actions do (on MuJoCo the TD-valued pair is mostly a state ranking);
            # the difference of advantages is the action-level signal the filter needs. Q′ is asked only at π's mean,
            # which the cloning actor keeps on the data.
            value1, value2 = self.members.rows_chunk(self.state_values(self.members.rows_cat([obs, partner.observations])), 2)
            q1, q2 = q1 - value1, q2 - value2
        if not every_row_has_partner:
            # The policy pair (Appendix A.6) where no partner exists.
            has_partner = partner_index >= 0
            a_policy, q_data, q_policy = self._policy_pair(obs, data_actions)
            a2 = th.where(has_partner.unsqueeze(-1), a2, a_policy)
            q1, q2 = th.where(has_partner, q1, q_data), th.where(has_partner, q2, q_policy)
        return obs, data_actions, a2, q1, q2

    def _policy_pair(self, obs: th.Tensor, data_actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Appendix A.6: a′ ~ π(·|s), Q1 = Q′(s, a_data), Q2 = Q′(s, a′) (one target-critic forward of 2B rows)."""
        a_policy = self.actor.action(obs, deterministic=False)
        q_data, q_policy = self.values_at(obs, data_actions, a_policy)
        return a_policy, q_data, q_policy

    def values_at(self, obs: th.Tensor, a1: th.Tensor, a2: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """min_j Q′_j(s, a1) and min_j Q′_j(s, a2), both at the same states, in one target-critic forward of 2B rows."""
        rows = self.members
        q1, q2 = rows.rows_chunk(self.critic_target(rows.rows_cat([obs, obs]), rows.rows_cat([a1, a2])).min(0).values, 2)
        return q1, q2

    def state_values(self, obs: th.Tensor) -> th.Tensor:
        """V′(s) = min_j Q′_j(s, μ_π(s)), the states' own values of the "advantage" pair values. :return: (B,)"""
        return self.critic_target(obs, self.actor.action(obs, deterministic=True)).min(0).values

    def update(self, obs, a1, a2, q1, q2) -> tuple[th.Tensor, th.Tensor]:
        """One classifier step on soft labels (Eq. 5–6) with binary cross-entropy (the L_C of §4.2.2).

        :return: (loss, accuracy), detached; accuracy = how often C's ordering matches the Q ordering. The step's
            logits (before the step, detached) are kept in ``last_logits`` for a caller that reuses the verdicts.
        """
        target = soft_labels(q1, q2, self.temperature, self.label_smoothing)
        logits = self.classifier.logits(obs, a1, a2)
        mean_of = self.members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        loss = mean_of(F.binary_cross_entropy_with_logits(logits, target, reduction="none"))  # L_C, §4.2.2
        optimizer_step(self.classifier.optimizer, loss, self._classifier_params, self.max_grad_norm, self.members)
        self.last_logits = logits.detach()
        accuracy = mean_of(((self.last_logits > 0) == (q1 > q2)).float())
        return loss.detach(), accuracy

    def score(self, obs: th.Tensor, policy_actions: th.Tensor, data_actions: th.Tensor) -> th.Tensor:
        """C_φ(s, a_policy, a_data) of Eq. 7 (gradient flows to the policy's action). :return: (B,)"""
        return self.classifier.prob(obs, policy_actions, data_actions)
