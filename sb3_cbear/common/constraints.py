"""The two policy constraints of the paper, as small objects the algorithms compose (§4.5).

BEAR's is a distribution constraint (MMD to a VAE behavior model, with a Lagrange multiplier); CBEAR's is a
quality constraint (a pairwise classifier trained on Q-value orderings). HybridBEAR uses both. Each object owns its
model's training step and returns the term the actor adds to its loss, so no algorithm copies another's code.
The networks and their optimizers live in the policy (so SB3's zip saves them); these objects only hold references.
"""

from __future__ import annotations

from typing import Any, Literal

import torch as th
from torch.nn import functional as F

from sb3_cbear.common.members import SINGLE, Members
from sb3_cbear.common.networks import BehaviorVAE, PairwiseClassifier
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
# CBEAR: the pairwise action-quality classifier (paper §4.2, Eq. 5–6; its pairs, Eq. 4: cbear/pairing.py)
# --------------------------------------------------------------------------------------------------------------
def soft_labels(q1: th.Tensor, q2: th.Tensor, temperature: float, label_smoothing: float) -> th.Tensor:
    """Eq. 5: p = σ((Q1 − Q2) / τ); Eq. 6: ŷ = (1 − α)·p + 0.5·α."""
    p = th.sigmoid((q1 - q2) / temperature)  # Eq. 5
    return (1.0 - label_smoothing) * p + 0.5 * label_smoothing  # Eq. 6


class ClassifierConstraint:
    """CBEAR's quality constraint: C_φ learns the Q-orderings of action pairs (§4.2.2), and the actor reads its verdicts.

    Which pairs, and the values that order them (Eq. 4), is the pairing's business (``cbear/pairing.py``); this object
    turns them into soft labels (Eq. 5–6) and takes the classifier's step.

    :param classifier: C_φ (its optimizer is ``classifier.optimizer``)
    :param temperature: τ of Eq. 5 (0.5, §5.1)
    :param label_smoothing: α of Eq. 6 (0.1, §5.1)
    :param max_grad_norm: gradient clipping of the classifier (1.0, §5.1)
    :param members: the runs the batch rows belong to (``common/members.py``)
    """

    def __init__(
        self,
        classifier: PairwiseClassifier,
        temperature: float = 0.5,
        label_smoothing: float = 0.1,
        max_grad_norm: float | None = 1.0,
        members: Members = SINGLE,
    ) -> None:
        if temperature <= 0:
            raise ValueError(f"classifier_temperature must be > 0 (Eq. 5 divides by it), got {temperature}")
        if not 0.0 <= label_smoothing <= 1.0:
            raise ValueError(f"label_smoothing must lie in [0, 1] (Eq. 6), got {label_smoothing}")
        self.classifier = classifier
        self.temperature, self.label_smoothing, self.max_grad_norm = temperature, label_smoothing, max_grad_norm
        self.members = members
        self._classifier_params = list(classifier.parameters())

    def update(self, pairs: Any) -> tuple[dict[str, th.Tensor], th.Tensor]:
        """One classifier step on soft labels (Eq. 5–6) with binary cross-entropy (the L_C of §4.2.2).

        :param pairs: the step's ``ActionPairs`` (obs, first, second, first_values, second_values)
        :return: (``classifier_loss`` and ``classifier_accuracy``, detached; accuracy = how often C's ordering matches
            the Q ordering), and the step's logits (before the step, detached) for a caller that reuses the verdicts
        """
        target = soft_labels(pairs.first_values, pairs.second_values, self.temperature, self.label_smoothing)
        logits = self.classifier.logits(pairs.obs, pairs.first, pairs.second)
        mean_of = self.members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        loss = mean_of(F.binary_cross_entropy_with_logits(logits, target, reduction="none"))  # L_C, §4.2.2
        optimizer_step(self.classifier.optimizer, loss, self._classifier_params, self.max_grad_norm, self.members)
        logits = logits.detach()
        accuracy = mean_of(((logits > 0) == (pairs.first_values > pairs.second_values)).float())
        return {"classifier_loss": loss.detach(), "classifier_accuracy": accuracy}, logits

    def score(self, obs: th.Tensor, policy_actions: th.Tensor, data_actions: th.Tensor) -> th.Tensor:
        """C_φ(s, a_policy, a_data) of Eq. 7 (gradient flows to the policy's action). :return: (B,)"""
        return self.classifier.prob(obs, policy_actions, data_actions)
