"""Classification-BEAR (Appl. Sci. 2025, 15(22), 12197): BEAR's MMD constraint replaced by a pairwise classifier.

Where each formula lives: Eq. 5–6 (soft labels) and the classifier loss in ``common/constraints.py``
(``soft_labels``, ``ClassifierConstraint.update``); Eq. 4 (pair values) in ``ClassifierConstraint.make_pairs``;
Eq. 7 (the actor's loss) in ``CBEAR._actor_loss`` below, beside the default classifier-filtered cloning objective.

Why the default departs from Eq. 7 (issue 13; numbers in README.md and benchmarks/results/CLAIMS.md): Eq. 7 has no term
that keeps π inside the data's support. On MuJoCo no state has a neighbor within ε, so every pair is a policy pair,
valued by the target critic at the policy's own (extrapolated) action; the classifier then learns a squashed copy of
∂Q/∂a and drives the policy away from the data (HalfCheetah: −346 where BC reaches 4614). ``actor_objective=
"filtered_bc"`` keeps the classifier doing the work but only ever moves π towards dataset actions: it clones each
dataset action with a weight the classifier gives it (CRR / AWAC's advantage-weighted regression, with the classifier's
logit in place of the advantage). ``actor_objective="eq7"`` is the paper's form. The default pairs are "knn" pairs:
two dataset actions of nearby states (the ε of §4.2.3 relaxed to the k nearest), each valued by Eq. 4 at its own
transition, so no label ever asks Q′ about an action outside the data; ``pairing="neighbor"`` is the paper's.

Measured (``benchmarks/results/returns_summary.csv``, written by ``python benchmarks/returns.py --launch --algos cbear
--variants-only --variants default --budget-seconds 1200 ...``; 1200 s calibrated per cell, 5-10 seeds): the default's
final return on hopper / walker2d medium is ≈ 2460 / 1120, against d3rlpy's BC ≈ 890 / 1040 and TD3+BC ≈ 1040 / 860
(5 seeds each, BEAR ≈ 1150 / 920): it beats them on Hopper and is above them on Walker2d by means whose CIs include 0.
On HalfCheetah these defaults end at ≈ 3840, below BC
(≈ 4250); the packaged ``hyperparams/halfcheetah.yml`` therefore trains TD3+BC's actor and critic with the
classifier's weights on the cloning term (``clone_loss="mse", q_weight=2.5, q_normalization="mean_abs",
actor_weight_decay=0, policy_delay=2, actor_max_grad_norm=None, critic_max_grad_norm=None, partners_in_batch=True,
q_term_critic="first", target_action="smoothed", target_actor=True, fit_log_std=False, entropy_weight=0,
filter_normalization="batch_mean"``) at TD3's own learning rate 1e-3 (TD3+BC's is 3e-4), which ends at ≈ 5320 (10
seeds), above BC (≈ 4250), BEAR (≈ 3850) and TD3+BC (≈ 5190, 10 seeds; +1.0 normalized, CI [0.6, 1.4]; at 3e-4 the same form
ends at ≈ 5120, just below it). The gain over TD3+BC is the learning rate, not the classifier: with λ = 0 (every
weight 1) the same form ends higher still, ≈ 5410 against ≈ 5300 on the same 5 seeds (README "Limitations"). On
Hopper a TD3+BC form falls to BC's level.
Appendix A.4's form, the package's default before issue 13, ends at −346 on HalfCheetah. The actor's weight decay
(``actor_weight_decay``) is what holds the Hopper return at that budget (≈ 1350 without it). The paper's form, one
option away: ``CBEAR(..., actor_objective="eq7", pairing="neighbor", max_neighbors=16)`` (add ``q_weight=1`` for
Appendix A.4's objective).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, ClassVar, Literal

import torch as th
from stable_baselines3.common.policies import BasePolicy

from sb3_cbear.cbear.policies import CBEARPolicy
from sb3_cbear.common.constraints import ClassifierConstraint
from sb3_cbear.common.networks import squashed_log_prob, squashed_sample
from sb3_cbear.common.offline_algorithm import OfflineAlgorithm
from sb3_cbear.common.utils import soft_update
from sb3_cbear.common.validation import OFFLINE_CHECKS, Check, check_arguments, choice, flag, integer, real
from sb3_cbear.data import NeighborIndex

# CBEAR's own arguments (the shared ones are checked by OfflineAlgorithm); see sb3_cbear.common.validation.
CBEAR_CHECKS: dict[str, Check] = {
    "actor_objective": choice("filtered_bc", "eq7"),
    "quality_weight": real(0.0),
    "entropy_weight": real(0.0),
    "filter_weight": choice("exp", "binary"),
    "max_filter_weight": real(0.0, low_open=True),
    "filter_normalization": choice("none", "batch_mean"),
    "actor_weight_decay": real(0.0, optional=True),
    "clone_loss": choice("log_prob", "mse"),
    "q_weight": real(0.0),
    "q_normalization": choice("none", "mean_abs"),
    "q_term_critic": choice("min", "first"),
    "bc_weight": real(0.0),
    "classifier_temperature": real(0.0, low_open=True),  # Eq. 5 divides by it
    "label_smoothing": real(0.0, 1.0),  # Eq. 6 mixes with it
    "pairing": choice("knn", "neighbor", "policy"),
    "neighbor_epsilon": real(0.0, allow_inf=True),  # inf: every state is a neighbor (what "knn" uses)
    "max_neighbors": integer(1),
    "classifier_max_grad_norm": real(0.0, low_open=True, optional=True),
    "pair_values": choice("td", "critic", "advantage"),
    "policy_delay": integer(1),
    "partners_in_batch": flag(),
    "target_action": choice("sample", "smoothed"),
    "target_noise": real(0.0),
    "target_noise_clip": real(0.0),
    "target_actor": flag(),
    "fit_log_std": flag(),
}


class CBEAR(OfflineAlgorithm):
    """Classification-BEAR (Algorithm 1).

    Per gradient step: Q-ensemble update, classifier update on one action pair per state (Eq. 4–6), actor update,
    target soft update.

    Actor objectives (``actor_objective``):

    - ``"filtered_bc"`` (default; departs from the paper, see the module docstring): classifier-weighted cloning of
      the dataset actions, L_π = −E_D[w · log π(a_data|s)] − β·H[π] with w = min(exp(λ·ℓ), w_max), where
      ℓ = logit C(s, a_data, a₂) is the classifier's log-odds that the dataset action beats the pair's other action
      (a₂ = a′ ~ π(·|s) for policy pairs, the neighbor's dataset action for neighbor pairs). By Eq. 5, ℓ estimates
      (Q(s, a_data) − Q(s, a₂))/τ, so w is AWAC / CRR's exp(A/τ) with the classifier standing in for the
      advantage: λ = 0 is plain behavior cloning, larger λ filters harder. ``filter_weight="binary"`` uses CRR's
      w = 1[C > ½] instead. ``q_weight > 0`` adds TD3+BC's −q_weight·Q(s, tanh μ(s)) (normalized by mean |Q| with
      ``q_normalization="mean_abs"``).
    - ``"eq7"``: L_π = −λ·C(s, a_π, a_data) − β·H[π] (Eq. 7, Algorithm 1 UpdatePolicy) with two optional extra terms:
      −``q_weight``·Q(s, a_π) (``q_weight=1``: the objective J = E[Q + λ·C] of Appendix A.4, this package's default
      before issue 13) and ``bc_weight``·‖a_π − a_data‖² (TD3+BC's support term; with ``q_weight=2.5,
      q_normalization="mean_abs", bc_weight=1`` it is TD3+BC's actor with the classifier added).
      ``CBEAR(..., actor_objective="eq7")`` is the paper's Eq. 7 exactly.

    :param policy: "MlpPolicy" or a :class:`CBEARPolicy` subclass
    :param env: the environment (optional for training, needed for evaluation)
    :param dataset: path, Minari id, ``OfflineDataset`` or SB3 ``ReplayBuffer``
    :param actor_objective: "filtered_bc" (default, classifier-filtered cloning) or "eq7" (the paper's Eq. 7)
    :param quality_weight: λ: with "eq7" the weight of C in Eq. 7 (1.0, §5.1); with "filtered_bc" the inverse
        temperature of the classifier's log-odds in the cloning weight (0 = plain behavior cloning)
    :param entropy_weight: β of Eq. 7 (0.01, §5.1); H[π] is estimated by −log π(a|s) of the sampled action
    :param filter_weight: "filtered_bc" only: "exp" (w = min(exp(λ·ℓ), max_filter_weight), AWAC / CRR-exp) or
        "binary" (w = 1[ℓ > 0], CRR-binary)
    :param max_filter_weight: cap of the "exp" weight (20, CRR's)
    :param filter_normalization: "filtered_bc" only: "none" (default) or "batch_mean" (not in the paper: divide the
        weights by their batch mean, as the softmax-over-batch forms of AWR / CRR do, so that the classifier only
        reallocates the cloning among the batch's dataset actions and the clone term's total strength beside the
        ``q_weight`` term stays TD3+BC's: saturated logits, ±2.94 at α = 0.1, give weights of 0.05 or 18.9, so without
        it the mean weight, and the clone term's strength, can be far from λ = 0's; on HalfCheetah, in the packaged
        YAML's form, the mean |logit| at 5K steps is ≈ 0.4, so there it changes the weights' mean little)
    :param actor_weight_decay: decoupled (AdamW) weight decay of the actor's optimizer. None (default): 1.0 with
        "filtered_bc", 0 with "eq7" (the paper has none). Not in the paper: without it the cloning actor, trained
        long, fits each dataset action, the ε-random ones included, and its Hopper return falls from ≈ 3300 at 3.6K
        steps to ≈ 1300 at 18K (README "CBEAR's default objective"); the decay keeps it smooth
    :param clone_loss: "filtered_bc" only: "log_prob" (weighted log-likelihood of the dataset action, as AWAC / CRR)
        or "mse" (the mean fitted by weighted squared error in action space, as a behavior-cloning MLP; the
        log-likelihood then only fits σ)
    :param fit_log_std: ``clone_loss="mse"`` only: True (default) fits σ by the dataset actions' likelihood beside the
        mean's squared error; False leaves σ to the entropy term alone (with ``entropy_weight=0`` and
        ``target_action="smoothed"`` σ is then unused: TD3+BC's deterministic actor, not the paper's)
    :param q_weight: weight of a −Q term (0, the default: none). With "eq7" it is −Q(s, a_π) (0: Eq. 7 exactly; 1:
        Appendix A.4's J = E[Q + λ·C]); with "filtered_bc" it is TD3+BC's improvement term −Q(s, tanh μ(s)) beside the
        weighted cloning (not in the paper; use it with ``q_normalization="mean_abs"``). Screened in issue 13 at
        1200 s (README "Limitations"): 10 and 30 did not beat the cloning alone
    :param q_normalization: "none" (faithful: the paper does not scale Q) or "mean_abs" (divide the Q term by the
        batch's detached mean |Q|, as TD3+BC does, so that λ·C or the clone term is not drowned out when returns are
        large)
    :param q_term_critic: which value the ``q_weight`` term maximizes: "min" (default: the ensemble's minimum, as the
        critic's own target and SAC / BEAR's actors use it) or "first" (the first critic alone, as TD3 and TD3+BC's
        actor does, Fujimoto et al. 2018; half the term's forward and backward)
    :param bc_weight: "eq7" only: weight of TD3+BC's ‖a_π − a_data‖² support term (0: off, as in the paper)
    :param classifier_temperature: τ of Eq. 5 (0.5, §5.1)
    :param label_smoothing: α of Eq. 6 (0.1, §5.1)
    :param pairing: "knn" (default; departs from the paper: a partner transition among the ``max_neighbors`` nearest
        states in z-scored space, whatever their distance, valued by Eq. 4 like a neighbor pair, so that every pair
        compares two dataset actions and no label queries Q′ at an action outside the data), "neighbor" (§4.2.3 and
        Algorithm 1: a partner within ε, the policy pair where none exists; on the MuJoCo sets no state has a partner
        within ε = 0.01, so this is policy pairing there) or "policy" (Appendix A.6: a′ ~ π(·|s))
    :param neighbor_epsilon: ε of §4.2.3 (0.01), for ``pairing="neighbor"``
    :param max_neighbors: neighbors kept per state in the pair index (a partner is drawn uniformly among them): the
        k of ``pairing="knn"`` (10)
    :param classifier_max_grad_norm: gradient clipping of the classifier (1.0, §5.1)
    :param pair_values: values of a partner pair: "td" (Eq. 4, each transition's TD target at its own state),
        "critic" (not the paper's: Q′(s, a_data) against Q′(s, a_partner) at the batch state) or "advantage" (not the
        paper's: Eq. 4 minus the state's own value Q′(s_k, μ_π(s_k)), so the pair is ordered by action, not by state)
    :param policy_delay: the classifier, actor and target networks are updated once every ``policy_delay`` critic
        updates (TD3's delayed policy update, Fujimoto et al. 2018 §5.2, which TD3+BC keeps at 2). 1 (default):
        Algorithm 1, every network every step. 2 halves the cost of everything but the critic: the default's step
        then costs ≈ 0.68× (``benchmarks/results/calibration_variants.json``); the HalfCheetah YAML's setting
    :param partners_in_batch: False (default): the minibatch is ``batch_size`` uniform rows and each row's "knn" partner
        is fetched and valued apart (Eq. 4: one more actor and target-critic forward of B rows), the classifier
        compares B pairs, and the cloning weights are a second classifier forward after its step. True (not in the
        paper): the minibatch is B/2 uniform rows followed by their "knn" partners, so the critic's TD targets of the
        second half are the partners' Eq. 4 values (no extra forward), the classifier compares B/2 pairs, and the
        cloning weights are that step's own logits: ℓ for a row, −ℓ for its partner (C is antisymmetric; both are
        judged at the first row's state, the neighbor-state approximation Eq. 4 already makes). It cuts the step's
        FLOPs: with the HalfCheetah YAML's settings the step costs 0.60× the constructor defaults' against 0.74×
        without it, timed together (``benchmarks/results/calibration_variants.json``), at the price of a critic
        minibatch whose halves are neighbors. Needs ``pairing="knn"`` and an even ``batch_size``; with
        ``pair_values="critic"`` both actions are valued by Q′ at the first row's state (one more target-critic forward
        of B rows), with ``"advantage"`` each TD target less its state's value (one more actor and target-critic
        forward of B rows)
    :param target_action: the action a′ at s′ of the critic's TD target (and so of Eq. 4's values): "sample" (default:
        a′ ~ π(·|s′), the stochastic policy as trained, as SAC and BEAR do) or "smoothed" (not in the paper: TD3's
        target policy smoothing, a′ = clip(tanh μ(s′) + clip(ε, ±c), ±1), ε ~ N(0, σ_t²), as TD3+BC uses it, on the
        online actor: the cloned σ of a "filtered_bc" actor is the data's spread, ε-random actions included, which a
        sampled target would value)
    :param target_noise: σ_t of "smoothed" (0.2, TD3's, in the [-1, 1] action space)
    :param target_noise_clip: c of "smoothed" (0.5, TD3's)
    :param target_actor: False (default): a′ comes from the online actor, as in Algorithm 1. True (not in the paper):
        from a Polyak-averaged copy of the actor (``policy.actor_target``, updated with the critic's target at the
        same τ, on the delayed steps), as TD3 and TD3+BC do
    :param kwargs: the shared arguments of :class:`OfflineAlgorithm` (learning_rate 3e-4, batch_size 256, tau 0.005,
        gamma 0.99, n_critics 2, critic_max_grad_norm 1.0, actor_max_grad_norm 0.5: the values of §5.1)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": CBEARPolicy}
    policy: CBEARPolicy

    def __init__(
        self,
        policy: str | type[CBEARPolicy],
        env: Any = None,
        dataset: Any = None,
        actor_objective: Literal["filtered_bc", "eq7"] = "filtered_bc",
        quality_weight: float = 1.0,
        entropy_weight: float = 0.01,
        filter_weight: Literal["exp", "binary"] = "exp",
        max_filter_weight: float = 20.0,
        filter_normalization: Literal["none", "batch_mean"] = "none",
        actor_weight_decay: float | None = None,
        clone_loss: Literal["log_prob", "mse"] = "log_prob",
        q_weight: float = 0.0,
        q_normalization: Literal["none", "mean_abs"] = "none",
        q_term_critic: Literal["min", "first"] = "min",
        bc_weight: float = 0.0,
        classifier_temperature: float = 0.5,
        label_smoothing: float = 0.1,
        pairing: Literal["knn", "neighbor", "policy"] = "knn",
        neighbor_epsilon: float = 0.01,
        max_neighbors: int = 10,
        classifier_max_grad_norm: float | None = 1.0,
        pair_values: Literal["td", "critic", "advantage"] = "td",
        policy_delay: int = 1,
        partners_in_batch: bool = False,
        target_action: Literal["sample", "smoothed"] = "sample",
        target_noise: float = 0.2,
        target_noise_clip: float = 0.5,
        target_actor: bool = False,
        fit_log_std: bool = True,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        check_arguments(type(self).__name__, CBEAR_CHECKS, locals())
        # policy_kwargs is read below, before OfflineAlgorithm checks the shared arguments: check it here.
        check_arguments(type(self).__name__, {"policy_kwargs": OFFLINE_CHECKS["policy_kwargs"]}, kwargs)
        if actor_objective == "filtered_bc" and bc_weight != 0:
            raise ValueError(
                f"{type(self).__name__}: bc_weight={bc_weight!r} is a term of actor_objective='eq7'; "
                "actor_objective='filtered_bc' clones the data already (pass actor_objective='eq7' to use it)"
            )
        if filter_normalization != "none" and actor_objective != "filtered_bc":
            raise ValueError(f"{type(self).__name__}: filter_normalization={filter_normalization!r} scales the cloning "
                             f"weights of actor_objective='filtered_bc', got actor_objective={actor_objective!r}")
        if not fit_log_std and (actor_objective != "filtered_bc" or clone_loss != "mse"):
            raise ValueError(
                f"{type(self).__name__}: fit_log_std=False is a setting of actor_objective='filtered_bc' with "
                f"clone_loss='mse' (the other losses fit σ through the likelihood itself), got "
                f"actor_objective={actor_objective!r}, clone_loss={clone_loss!r}"
            )
        self.actor_objective = actor_objective
        self.quality_weight = quality_weight
        self.entropy_weight = entropy_weight
        self.filter_weight = filter_weight
        self.max_filter_weight = max_filter_weight
        self.filter_normalization = filter_normalization
        self.clone_loss = clone_loss
        self.q_weight = q_weight
        self.q_normalization = q_normalization
        self.q_term_critic = q_term_critic
        self.bc_weight = bc_weight
        self.classifier_temperature = classifier_temperature
        self.label_smoothing = label_smoothing
        self.pairing = pairing
        self.neighbor_epsilon = neighbor_epsilon
        self.max_neighbors = max_neighbors
        self.classifier_max_grad_norm = classifier_max_grad_norm
        self.pair_values = pair_values
        self.policy_delay = policy_delay
        self.partners_in_batch = partners_in_batch
        self.target_action, self.target_noise, self.target_noise_clip = target_action, target_noise, target_noise_clip
        self.target_actor = target_actor
        self.fit_log_std = fit_log_std
        if target_action == "smoothed" and kwargs.get("n_target_samples", 1) != 1:
            raise ValueError(f"{type(self).__name__}: target_action='smoothed' is one action per s′; got "
                             f"n_target_samples={kwargs['n_target_samples']!r} (pass 1, or target_action='sample')")
        if partners_in_batch:
            _check_partners_in_batch(type(self).__name__, pairing, kwargs.get("batch_size", 256))
        self._batch_partner_index: th.Tensor | None = None
        self._pair_logits: th.Tensor | None = None
        self._delayed_stats: dict[str, th.Tensor] = {}
        if actor_weight_decay is None:
            actor_weight_decay = 1.0 if actor_objective == "filtered_bc" else 0.0
        self.actor_weight_decay = actor_weight_decay
        # The actor's optimizer is the policy's: the decay travels in policy_kwargs (and is saved with the policy).
        kwargs["policy_kwargs"] = {"actor_weight_decay": actor_weight_decay, **(kwargs.get("policy_kwargs") or {})}
        self.neighbor_index: NeighborIndex | None = None
        self._pair_partner_actions: th.Tensor | None = None
        super().__init__(policy, env, dataset, _init_setup_model=_init_setup_model, **kwargs)

    def _policy_arguments(self) -> dict[str, Any]:
        arguments = super()._policy_arguments()
        if self.target_actor:
            arguments["use_actor_target"] = True
        return arguments

    def _setup_constraints(self) -> None:
        self._actor_target_params = list(self.policy.actor_target.parameters()) if self.target_actor else []
        self.classifier_constraint = ClassifierConstraint(
            self.policy.classifier,
            self.actor,
            self.critic_target,
            temperature=self.classifier_temperature,
            label_smoothing=self.label_smoothing,
            # "knn" pairs are neighbor pairs (Eq. 4) whose radius is unbounded: the same pairing code.
            pairing="policy" if self.pairing == "policy" else "neighbor",
            gamma=self.gamma,
            max_grad_norm=self.classifier_max_grad_norm,
            pair_values=self.pair_values,
            members=self._members,
        )

    def _constraint_attributes(self) -> list[str]:
        return ["classifier_constraint", "neighbor_index", "_actor_target_params", "_pair_partner_actions", "_delayed_stats",
                "_batch_partner_index", "_pair_logits"]

    def _on_replay_buffer_ready(self) -> None:
        if self.pairing in ("neighbor", "knn"):
            assert self.replay_buffer is not None
            normalized = self.replay_buffer.observations.reshape(self.replay_buffer.buffer_size, -1)
            # "knn": ε relaxed to "the k nearest" (an infinite radius), so every row with another row has partners.
            epsilon = math.inf if self.pairing == "knn" else self.neighbor_epsilon
            # Shared with every model that has the same normalized rows (K seeds on one dataset): built once.
            self.neighbor_index = NeighborIndex.shared(normalized, epsilon, self.max_neighbors, device=self.device)
            if self.pairing == "neighbor" and self.neighbor_index.coverage == 0:
                warnings.warn(
                    f"CBEAR: no state of the dataset has a neighbor within neighbor_epsilon={self.neighbor_epsilon} "
                    "(z-scored L2, §4.2.3), so pairing='neighbor' trains on policy pairs (Appendix A.6) only",
                    stacklevel=2,
                )

    def _minibatch_indices(self, buffer, batch_size: int) -> th.Tensor:
        """``partners_in_batch``: B/2 uniform rows, then each one's "knn" partner (the pairs are rows i and i + B/2)."""
        if not self.partners_in_batch:
            return super()._minibatch_indices(buffer, batch_size)
        if batch_size % 2:
            raise ValueError(f"{type(self).__name__}: partners_in_batch=True needs an even batch_size, got {batch_size}")
        assert self.neighbor_index is not None
        anchors = buffer.sample_indices(batch_size // 2, self._members)
        partners = self.neighbor_index.partners(anchors, self._members)
        self._batch_partner_index = partners
        # A row without any other row (a dataset of one transition) pairs with itself: C(s, a, a) = ½ by construction.
        return self._members.rows_cat([anchors, th.where(partners >= 0, partners, anchors)])

    def _target_action(self, next_obs: th.Tensor) -> th.Tensor:
        """a′ of the TD target: a sample of π, or TD3's smoothed mean clip(tanh μ(s′) + clip(ε, ±c), ±1)."""
        actor = self.policy.actor_target if self.target_actor else self.actor
        if self.target_action == "sample":
            return actor.action(next_obs, deterministic=False)
        mean = th.tanh(actor.mean_log_std(next_obs)[0])
        noise = (self._members.randn_like(mean) * self.target_noise).clamp(-self.target_noise_clip, self.target_noise_clip)
        return (mean + noise).clamp(-1.0, 1.0)

    def _update_targets(self) -> None:
        super()._update_targets()
        if self.target_actor:
            soft_update(self._actor_target_params, self._actor_params, self.tau)

    def _update_classifier_in_batch(self, batch, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """GenerateActionPairs + TrainClassifier when the partners are the minibatch's second half.

        Pair i is (s_i, a_i, a_{i+B/2}) with Eq. 4's values Q1 = y_i, Q2 = y_{i+B/2}, the critic's own TD targets
        (``pair_values="td"``), Q1 = Q′(s_i, a_i), Q2 = Q′(s_i, a_{i+B/2}) (``pair_values="critic"``), or each TD
        target minus its own state's value Q′(s_k, μ_π(s_k)) (``pair_values="advantage"``).
        """
        rows = self._members  # K stacked members: each member's block is its anchors, then their partners
        obs = rows.rows_chunk(batch.observations, 2)[0]
        first, second = rows.rows_chunk(batch.actions, 2)
        if self.pair_values == "critic":
            # Both dataset actions valued at the first row's state by Q′ (one target-critic forward of B rows): the
            # pair then differs by action only, where the TD targets of two neighboring states mostly rank the states.
            with th.no_grad():
                q1, q2 = self.classifier_constraint.values_at(obs, first, second)
        elif self.pair_values == "advantage":
            # Each TD target minus its own state's value V′(s_k) = min_j Q′_j(s_k, μ_π(s_k)) (one actor and one
            # target-critic forward of B rows): the pair is ordered by how much better each action did than π there.
            with th.no_grad():
                q1, q2 = rows.rows_chunk(td_target - self.classifier_constraint.state_values(batch.observations), 2)
        else:
            q1, q2 = rows.rows_chunk(td_target, 2)
        loss, accuracy = self.classifier_constraint.update(obs, first, second, q1, q2)
        logits = self.classifier_constraint.last_logits
        # Antisymmetry: logit C(s, a₂, a₁) = −logit C(s, a₁, a₂), so the partner half's verdicts need no forward.
        self._pair_logits = rows.rows_cat([logits, -logits])
        assert self._batch_partner_index is not None
        return {"classifier_loss": loss, "classifier_accuracy": accuracy,
                "neighbor_pair_rate": rows.member_means((self._batch_partner_index >= 0).float())}

    def _update_classifier(self, batch, indices: th.Tensor, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """GenerateActionPairs + TrainClassifier of Algorithm 1. :return: loss, accuracy (and partner rate).

        The pair's second action is kept in ``self._pair_partner_actions`` for the "filtered_bc" actor, which weighs
        each dataset action by the classifier's verdict on exactly the pair it was trained on.

        :param td_target: the critic's target r + γ(1 − d)·Q′(s′, π(s′)) of the batch rows: Eq. 4's Q1, not recomputed
        """
        if self.partners_in_batch:
            return self._update_classifier_in_batch(batch, td_target)
        partner = partner_index = None
        if self.neighbor_index is not None and self.neighbor_index.coverage > 0:
            assert self.replay_buffer is not None
            partner_index = self.neighbor_index.partners(indices, self._members)
            partner = self.replay_buffer.get_samples(partner_index.clamp(min=0))
        # Without any partner in the dataset (the MuJoCo sets at ε = 0.01) every row would take the policy pair:
        # make_pairs then builds it directly instead of valuing partners that are all thrown away.
        pairs = self.classifier_constraint.make_pairs(
            batch, partner, partner_index, td_target, self._td_target,
            every_row_has_partner=self.neighbor_index is not None and self.neighbor_index.coverage == 1.0,
        )
        loss, accuracy = self.classifier_constraint.update(*pairs)
        self._pair_partner_actions = pairs[2]
        stats = {"classifier_loss": loss, "classifier_accuracy": accuracy}
        if self.pairing in ("neighbor", "knn"):
            stats["neighbor_pair_rate"] = (self._members.member_means((partner_index >= 0).float())
                                           if partner_index is not None else loss * 0.0)
        return stats

    def _q_term(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q(s, π(s)) as the actor maximizes it: ensemble minimum (or Q1), optionally scaled by mean |Q|."""
        if self.q_term_critic == "first":
            q = self.critic.member(0, obs, actions)
        else:
            q = self.critic(obs, actions).min(0).values
        if self.q_normalization == "mean_abs":
            q = q / self._members.batch_mean(q.detach().abs()).clamp(min=1e-6)
        return q

    def _update_constraint_models(self, batch, indices: th.Tensor, td_target: th.Tensor) -> dict[str, th.Tensor]:
        """Train the constraint's model(s) on this batch: here the classifier (HybridBEAR adds BEAR's VAE)."""
        return self._update_classifier(batch, indices, td_target)

    def _actor_loss(self, batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        if self.actor_objective == "filtered_bc":
            return self._filtered_bc_loss(batch)
        return self._eq7_loss(batch)

    def _filter_weights(self, obs: th.Tensor, data_actions: th.Tensor, other_actions: th.Tensor) -> th.Tensor:
        """The cloning weight of each dataset action: w = min(exp(λ·ℓ), w_max), or 1[ℓ > 0] ("binary").

        ℓ = logit C(s, a_data, a₂) = f(s, a_data, a₂) − f(s, a₂, a_data) (``PairwiseClassifier.logits``); by Eq. 5
        a trained C has ℓ ≈ (Q(s, a_data) − Q(s, a₂))/τ, so this is AWAC / CRR's exp(A/τ) weight. Label smoothing
        (Eq. 6) bounds a fitted ℓ by ±log((2 − α)/α) (±2.94 at α = 0.1), so w_max only matters early on. No gradient:
        the classifier is a critic of the cloning, not a path for it.
        """
        with th.no_grad():
            if self.partners_in_batch:  # this step's classifier logits, before its update (see partners_in_batch)
                assert self._pair_logits is not None
                logits = self._pair_logits
            else:
                logits = self.policy.classifier.logits(obs, data_actions, other_actions)
            if self.filter_weight == "binary":
                weights = (logits > 0).float()
            else:
                weights = th.exp(self.quality_weight * logits).clamp(max=self.max_filter_weight)
            if self.filter_normalization == "batch_mean":
                # Mean 1 over the batch: the clone term keeps the strength it has with λ = 0 (TD3+BC's balance).
                weights = weights / self._members.batch_mean(weights).clamp(min=1e-6)
            return weights

    def _filtered_bc_loss(self, batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Classifier-filtered cloning (default; not in the paper, see the class docstring):

        ``clone_loss="log_prob"``:  L_π = −E_D[w · log π(a_data|s)] − β·H[π]  [− q_weight · Q̂(s, tanh μ(s))]
        ``clone_loss="mse"``:       L_π = E_D[w · ‖tanh μ(s) − a_data‖²] − E_D[w · log π_{μ̄}(a_data|s)] − β·H[π]  [...]

        Q̂ = min_j Q_j, divided by the batch's detached mean |Q| with ``q_normalization="mean_abs"`` (TD3+BC's
        λ = α/mean|Q|); the bracketed term only when ``q_weight > 0`` (not the default).

        with H[π] ≈ −log π(a_π|s), a_π ~ π(·|s), and μ̄ the mean without gradient: under "mse" the mean is fitted as
        a behavior-cloning MLP fits it (mean squared error in action space, where the log-likelihood's atanh would
        weigh near-saturated actions most) and the log-likelihood only sets the spread σ. Either way the only term
        that moves the mean pulls it towards dataset actions, so π stays in the data's support (the "within the
        support" of the paper's §3.4); the classifier decides which dataset actions to pull towards.
        """
        obs, data_actions = batch.observations, batch.actions
        mean_of = self._members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        weights = self._filter_weights(obs, data_actions, self._pair_partner_actions)
        mean, log_std = self.actor.mean_log_std(obs)
        if self.clone_loss == "mse":
            squared_error = (th.tanh(mean) - data_actions).pow(2).mean(-1)
            data_log_prob = squashed_log_prob(mean.detach(), log_std, data_actions)
            # The σ fit trains the trunk the mean shares; fit_log_std=False drops it (TD3+BC's actor has no σ).
            clone = mean_of(weights * (squared_error - data_log_prob if self.fit_log_std else squared_error))
        else:
            data_log_prob = squashed_log_prob(mean, log_std, data_actions)
            clone = -mean_of(weights * data_log_prob)
        # One reparameterized sample of the same distribution (the same forward) for the entropy estimate.
        _, _, log_prob = squashed_sample(mean, log_std, self._members.randn_like(mean))
        loss = clone + self.entropy_weight * mean_of(log_prob)
        stats = {
            "filter_weight_mean": mean_of(weights),
            "filter_weight_max": self._members.member_max(weights),
            "bc_log_prob": mean_of(data_log_prob.detach()),
            "entropy": -mean_of(log_prob.detach()),
        }
        if self.q_weight != 0:
            # TD3+BC's improvement term at the action the policy is evaluated with, tanh μ(s): the clone above is the
            # support term that keeps it near the data, the classifier's weight chooses which data to stay near.
            q = self._q_term(obs, th.tanh(mean))
            loss = loss - self.q_weight * mean_of(q)
            stats["policy_q"] = mean_of(q.detach())
        return loss, stats

    def _eq7_loss(self, batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eq. 7, optionally with Appendix A.4's Q term and TD3+BC's support term:

        L_π = −λ·C(s, a_π, a_data) − β·H[π]  [− q_weight·Q(s, a_π)]  [+ bc_weight·‖a_π − a_data‖²],
        a_π ~ π(·|s),   H[π] ≈ −log π(a_π|s).   (q_weight = bc_weight = 0: Eq. 7 / Algorithm 1 exactly.)
        """
        obs = batch.observations
        mean_of = self._members.member_means  # one model: x.mean(); K stacked members: each member's own, (K,)
        actions, _, log_prob = self.actor.sample(obs)
        quality = self.classifier_constraint.score(obs, actions, batch.actions)
        loss = -self.quality_weight * mean_of(quality) + self.entropy_weight * mean_of(log_prob)
        if self.q_weight != 0:
            loss = loss - self.q_weight * mean_of(self._q_term(obs, actions))
        if self.bc_weight != 0:
            # TD3+BC's (π(s) − a)², mean over batch and action dimensions as Fujimoto & Gu write it.
            loss = loss + self.bc_weight * mean_of((actions - batch.actions).pow(2))
        return loss, {"policy_quality": mean_of(quality.detach()), "entropy": -mean_of(log_prob.detach())}

    def _train_step(self, batch, indices: th.Tensor) -> dict[str, th.Tensor]:
        # 1. Q-learning update (Algorithm 1, UpdateQNetwork).
        critic_loss, q_mean, td_target = self._update_critic(batch)
        stats = {"critic_loss": critic_loss, "q_mean": q_mean}
        # With policy_delay > 1 (TD3's delayed update; not Algorithm 1) steps 2–4 run on every policy_delay-th step
        # only; in between the last values of their statistics are logged again, so the logged set stays fixed.
        if self._n_updates % self.policy_delay != 0:
            return {**stats, **self._delayed_stats}
        # 2. Classifier on one pair per state, soft labels of Eq. 5–6 (Algorithm 1, TrainClassifier).
        model_stats = self._update_constraint_models(batch, indices, td_target)
        # 3. Policy improvement (Algorithm 1, UpdatePolicy: Eq. 7, or the classifier-filtered cloning by default).
        actor_loss, actor_stats = self._actor_loss(batch)
        self._update_actor(actor_loss)
        # 4. Target network (Algorithm 1, SoftUpdate).
        self._update_targets()
        self._delayed_stats = {"actor_loss": actor_loss.detach(), **actor_stats, **model_stats}
        return {**stats, **self._delayed_stats}


def _check_partners_in_batch(name: str, pairing: str, batch_size: Any) -> None:
    """``partners_in_batch=True`` builds "knn" pairs, two rows at a time."""
    if pairing != "knn":
        raise ValueError(f"{name}: partners_in_batch=True needs pairing='knn' (the partners are the minibatch's second "
                         f"half, its rows' k nearest states), got pairing={pairing!r}")
    if isinstance(batch_size, int) and batch_size % 2:
        raise ValueError(f"{name}: partners_in_batch=True needs an even batch_size (B/2 rows + their partners), "
                         f"got batch_size={batch_size}")
