"""The pieces of one train step, checked against their formulas (paper Eq. 4–8, BEAR's MMD, SAC's tanh-Gaussian)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch as th
from torch import distributions as D
from torch.nn import functional as F

from sb3_cbear import BEAR, CBEAR, HybridBEAR, OfflineDataset
from sb3_cbear.cbear.pairing import ActionPairs
from sb3_cbear.common.constraints import mmd, soft_labels
from sb3_cbear.common.networks import PairwiseClassifier, QEnsemble, TanhGaussianActor
from tests.algo_fixtures import make_model
from tests.data_fixtures import make_episodes


# ------------------------------------------------------------------------------------------------------------
# the classifier reaches the actor (Eq. 7)
# ------------------------------------------------------------------------------------------------------------
def _actor_loss_gradient(algo, **kwargs) -> list[th.Tensor]:
    """Gradient of the actor loss of the first train step, taken from the loss ``_train_step`` builds."""
    model = make_model(algo, None, seed=1, **kwargs)
    captured: list[list[th.Tensor]] = []
    original = model._update_actor

    def spy(loss):
        captured.append([g.clone() for g in th.autograd.grad(loss, model._actor_params, retain_graph=True)])
        original(loss)

    model._update_actor = spy
    model.train(gradient_steps=1, batch_size=32)
    assert len(captured) == 1
    return captured[0]


def _distance(a: list[th.Tensor], b: list[th.Tensor]) -> float:
    return float(sum((x - y).pow(2).sum() for x, y in zip(a, b, strict=True)).sqrt())


def _norm(a: list[th.Tensor]) -> float:
    return float(sum(x.pow(2).sum() for x in a).sqrt())


@pytest.mark.parametrize(
    "algo,weight,extra",
    [(CBEAR, 1.0, {}), (CBEAR, 1.0, {"actor_objective": "eq7", "q_weight": 1.0}), (HybridBEAR, 0.8, {})],
    ids=["CBEAR-filtered_bc", "CBEAR-eq7+Q", "HybridBEAR"],
)
def test_classifier_reaches_the_actor(algo, weight, extra):
    # λ = 0 is plain cloning under "filtered_bc" (every weight exp(0) = 1) and drops C from Eq. 7 under "eq7".
    without = _actor_loss_gradient(algo, quality_weight=0.0, pairing="policy", **extra)
    again = _actor_loss_gradient(algo, quality_weight=0.0, pairing="policy", **extra)
    with_classifier = _actor_loss_gradient(algo, quality_weight=weight, pairing="policy", **extra)
    assert _distance(without, again) == 0.0  # same seed, same batch, same samples: the comparison is fair
    assert _distance(without, with_classifier) > 1e-3 * _norm(without)


def test_classifier_alone_drives_the_actor():
    # q_weight = 0 and β = 0: Eq. 7 is −λ·C alone, so every actor gradient comes through the classifier.
    eq7 = dict(actor_objective="eq7", q_weight=0.0, entropy_weight=0.0, pairing="policy")
    none = _actor_loss_gradient(CBEAR, quality_weight=0.0, **eq7)
    only_c = _actor_loss_gradient(CBEAR, quality_weight=1.0, **eq7)
    assert _norm(none) == 0.0
    assert _norm(only_c) > 0.0


# ------------------------------------------------------------------------------------------------------------
# classifier: antisymmetry and the soft labels of Eq. 5–6
# ------------------------------------------------------------------------------------------------------------
def test_classifier_is_antisymmetric():
    th.manual_seed(0)
    classifier = PairwiseClassifier(3, 2, [16, 16, 8])
    obs, a1, a2 = th.randn(64, 3), th.rand(64, 2) * 2 - 1, th.rand(64, 2) * 2 - 1
    forward, backward = classifier.prob(obs, a1, a2), classifier.prob(obs, a2, a1)
    np.testing.assert_allclose((forward + backward).detach().numpy(), 1.0, atol=1e-6)
    np.testing.assert_allclose(classifier.prob(obs, a1, a1).detach().numpy(), 0.5, atol=1e-7)
    assert forward.detach().std() > 1e-3  # not trivially 0.5 everywhere


def test_soft_labels_match_eq_5_and_6():
    q1 = th.tensor([1.0, 0.0, -2.0, 3.0])
    q2 = th.tensor([0.0, 0.0, 1.0, 3.5])
    tau, alpha = 0.5, 0.1
    expected = []
    for a, b in zip(q1.tolist(), q2.tolist(), strict=True):
        p = 1.0 / (1.0 + math.exp(-(a - b) / tau))  # Eq. 5
        expected.append((1 - alpha) * p + 0.5 * alpha)  # Eq. 6
    np.testing.assert_allclose(soft_labels(q1, q2, tau, alpha).numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(soft_labels(q1, q2, tau, alpha)[0].item(), 0.9 / (1 + math.exp(-2)) + 0.05, rtol=1e-6)
    # Labels stay inside [α/2, 1 − α/2]: never the hard 0 / 1.
    extreme = soft_labels(th.tensor([1e3, -1e3]), th.tensor([0.0, 0.0]), tau, alpha)
    np.testing.assert_allclose(extreme.numpy(), [1 - alpha / 2, alpha / 2], rtol=1e-6)


def test_classifier_update_uses_the_configured_soft_labels():
    model = make_model(CBEAR, None, pairing="policy", classifier_temperature=0.3, label_smoothing=0.2)
    constraint = model.classifier_constraint
    th.manual_seed(0)
    obs, a1, a2 = th.randn(32, 3), th.rand(32, 1) * 2 - 1, th.rand(32, 1) * 2 - 1
    q1, q2 = th.randn(32), th.randn(32)
    with th.no_grad():
        logits = model.policy.classifier.logits(obs, a1, a2)
    expected_labels = 0.8 * th.sigmoid((q1 - q2) / 0.3) + 0.1
    expected_loss = F.binary_cross_entropy_with_logits(logits, expected_labels)
    stats, step_logits = constraint.update(ActionPairs(obs, a1, a2, q1, q2))
    loss, accuracy = stats["classifier_loss"], stats["classifier_accuracy"]
    th.testing.assert_close(step_logits, logits)  # the step's logits are those before its update
    assert loss.item() == pytest.approx(expected_loss.item(), rel=1e-6)
    assert accuracy.item() == pytest.approx(((logits > 0) == (q1 > q2)).float().mean().item())


def _deterministic_actor(model) -> None:
    """Make π(s) = tanh(mean) in practice (σ = e^-20), so a test can recompute what the algorithm sampled."""
    with th.no_grad():
        action_dim = model.actor.action_dim
        model.actor.head.weight[action_dim:].zero_()
        model.actor.head.bias[action_dim:].fill_(-20.0)


class _FixedPartners:
    """A neighbor index whose partners are given by the test (-1: none), with partial coverage."""

    coverage = 0.5

    def __init__(self, partner_index: th.Tensor) -> None:
        self.partner_index = partner_index

    def partners(self, indices, members):
        return self.partner_index


def _neighbor_pairs(model, indices: th.Tensor, partner_index: th.Tensor):
    """What the pairing hands the classifier for these rows and partners: (batch, partner rows, pairs)."""
    buffer = model.ensure_replay_buffer()
    model._pairs.index = _FixedPartners(partner_index)
    batch = buffer.get_samples(indices)
    partner = buffer.get_samples(partner_index.clamp(min=0))
    pairs = model._pairs.pairs(batch, indices, model._td_target(batch))
    return batch, partner, (pairs.obs, pairs.first, pairs.second, pairs.first_values, pairs.second_values)


def test_neighbor_pairs_follow_eq_4():
    model = make_model(CBEAR, None, pairing="neighbor")
    _deterministic_actor(model)
    indices = th.arange(0, 12)
    partner_index = th.tensor([5, -1, 40, -1, 7, 8, -1, 0, 199, 3, -1, 11])
    batch, partner, (obs, a1, a2, q1, q2) = _neighbor_pairs(model, indices, partner_index)

    def value(samples):  # r + γ (1 − d) min_j Q′_j(s′, π(s′))   (Eq. 4, with the terminal mask)
        with th.no_grad():
            next_q = model.critic_target(samples.next_observations, model.actor.action(samples.next_observations))
        return samples.rewards.squeeze(-1) + model.gamma * (1 - samples.dones.squeeze(-1)) * next_q.min(0).values

    with th.no_grad():
        policy_action = model.actor.action(batch.observations)
        q_data = model.critic_target(batch.observations, batch.actions).min(0).values
        q_policy = model.critic_target(batch.observations, policy_action).min(0).values
    has = partner_index >= 0
    assert th.equal(obs, batch.observations) and th.equal(a1, batch.actions)
    th.testing.assert_close(a2[has], partner.actions[has])
    th.testing.assert_close(a2[~has], policy_action[~has], atol=1e-5, rtol=0)
    th.testing.assert_close(q1[has], value(batch)[has], atol=1e-5, rtol=1e-5)
    th.testing.assert_close(q2[has], value(partner)[has], atol=1e-5, rtol=1e-5)
    th.testing.assert_close(q1[~has], q_data[~has], atol=1e-5, rtol=1e-5)
    th.testing.assert_close(q2[~has], q_policy[~has], atol=1e-5, rtol=1e-5)


SELF_PAIR_CASES = [
    pytest.param({}, id="default-target"),
    pytest.param(dict(n_target_samples=10, target_min_weight=0.75), id="bear-style-target"),
]


@pytest.mark.parametrize("target_kwargs", SELF_PAIR_CASES)
def test_neighbor_pair_of_identical_transitions_is_a_tie(target_kwargs):
    # A transition paired with itself: Eq. 4 gives Q1 = Q2, so the soft label must be exactly 0.5.
    model = make_model(CBEAR, None, pairing="neighbor", **target_kwargs)
    _deterministic_actor(model)
    indices = th.arange(0, 32)
    _, _, (_, _, _, q1, q2) = _neighbor_pairs(model, indices, indices.clone())
    th.testing.assert_close(q1, q2, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------------------------
# MMD (BEAR, paper Eq. 8)
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_mmd_identical_sets_and_separation(kernel):
    th.manual_seed(0)
    x = th.randn(16, 10, 2)
    np.testing.assert_allclose(mmd(x, x.clone(), kernel, 20.0).numpy(), math.sqrt(1e-6), rtol=1e-3)
    values = [mmd(x, x + shift, kernel, 20.0).mean().item() for shift in (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)]
    assert all(b > a for a, b in zip(values, values[1:], strict=False)), values


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_mmd_closed_form(kernel):
    # One sample each, x = 0 and y = d in 1-D: MMD² = 2 − 2·k(0, d) (+1e-6), with BEAR's kernels (σ, not σ²).
    d, sigma = 3.0, 2.0
    k = math.exp(-d / (2 * sigma)) if kernel == "laplacian" else math.exp(-(d**2) / (2 * sigma))
    value = mmd(th.zeros(1, 1, 1), th.full((1, 1, 1), d), kernel, sigma).item()
    assert value == pytest.approx(math.sqrt(2 - 2 * k + 1e-6), rel=1e-6)


def test_bear_mmd_compares_pre_tanh_samples():
    model = make_model(BEAR, None)
    obs = th.randn(8, 3)
    th.manual_seed(5)
    behavior = model.policy.vae.sample_pre_tanh(obs, model.n_mmd_samples)
    policy_samples = th.randn(8, model.n_mmd_samples, 1) * 3
    th.manual_seed(5)
    got = model.mmd_constraint.distance(obs, policy_samples)
    expected = mmd(policy_samples, behavior, "laplacian", model.mmd_sigma)
    th.testing.assert_close(got, expected)


# ------------------------------------------------------------------------------------------------------------
# networks
# ------------------------------------------------------------------------------------------------------------
def test_q_ensemble_batched_forward_equals_member_loop():
    th.manual_seed(0)
    n_critics, obs_dim, action_dim = 3, 4, 2
    ensemble = QEnsemble(obs_dim, action_dim, n_critics, [16, 8])
    obs, actions = th.randn(10, obs_dim), th.randn(10, action_dim)
    batched = ensemble(obs, actions)
    assert batched.shape == (n_critics, 10)
    x = th.cat([obs, actions], -1)
    for member in range(n_critics):
        h = x
        for i, layer in enumerate(ensemble.layers):
            h = h @ layer.weight[member] + layer.bias[member]
            if i < len(ensemble.layers) - 1:
                h = th.relu(h)
        th.testing.assert_close(batched[member], h.squeeze(-1), atol=1e-6, rtol=1e-5)
    # Members are independent networks: different outputs, and one member's loss reaches only its weights.
    assert not th.allclose(batched[0], batched[1])
    batched[1].sum().backward()
    for layer in ensemble.layers:
        assert layer.weight.grad[[0, 2]].abs().sum() == 0 and layer.weight.grad[1].abs().sum() > 0
    # The per-member-input path (n_members, B, in) agrees with the shared-input path.
    first = ensemble.layers[0]
    th.testing.assert_close(first(x.expand(n_critics, -1, -1).contiguous()), first(x), atol=1e-6, rtol=1e-5)


def _reference_log_prob(mean: th.Tensor, log_std: th.Tensor, pre_tanh: th.Tensor) -> th.Tensor:
    """torch.distributions' tanh-Gaussian log-density at the sampled pre-tanh value (float64)."""
    dist = D.TransformedDistribution(D.Independent(D.Normal(mean.double(), log_std.double().exp()), 1), [D.TanhTransform()])
    x = pre_tanh.double()
    y = th.tanh(x)
    # TransformedDistribution.log_prob(y) = base.log_prob(x) − log|det J(x)|, with x = atanh(y); given x directly,
    # this stays exact where y rounds to ±1.
    base = dist.base_dist.log_prob(x)
    return base - D.TanhTransform().log_abs_det_jacobian(x, y).sum(-1)


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    th.manual_seed(0)
    actor = TanhGaussianActor(3, 2, [16, 16])
    obs = th.randn(64, 3)
    actions, pre_tanh, log_prob = actor.sample(obs)
    mean, log_std = actor._mean_log_std(obs)
    th.testing.assert_close(log_prob.double(), _reference_log_prob(mean, log_std, pre_tanh), atol=1e-4, rtol=1e-5)
    # Away from the bounds, the library's own log_prob(y) (through atanh) agrees as well.
    dist = D.TransformedDistribution(D.Independent(D.Normal(mean.double(), log_std.double().exp()), 1), [D.TanhTransform()])
    inside = actions.abs().max(-1).values < 0.99
    assert inside.sum() > 10
    th.testing.assert_close(log_prob.double()[inside], dist.log_prob(actions.double())[inside], atol=1e-3, rtol=1e-4)
    # N samples per state: shapes and the same density.
    many, many_pre, many_log_prob = actor.sample(obs, 5)
    assert many.shape == (64, 5, 2) and many_pre.shape == (64, 5, 2) and many_log_prob.shape == (64, 5)
    reference = _reference_log_prob(mean.unsqueeze(1), log_std.unsqueeze(1), many_pre)
    th.testing.assert_close(many_log_prob.double(), reference, atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_tanh_gaussian_log_prob_finite_at_the_bounds(sign):
    actor = TanhGaussianActor(3, 1, [8])
    with th.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.copy_(th.tensor([sign * 12.0, -1.0]))  # mean ±12, σ = e^-1: tanh rounds to ±1 in float32
    obs = th.randn(32, 3)
    actions, pre_tanh, log_prob = actor.sample(obs)
    assert th.all(actions.abs() == 1.0)
    assert th.isfinite(log_prob).all()
    mean, log_std = actor._mean_log_std(obs)
    x = pre_tanh.double()
    # Independent float64 reference: log N(x; μ, σ) − log(1 − tanh²(x)).
    expected = D.Normal(mean.double(), log_std.double().exp()).log_prob(x).sum(-1) - th.log1p(-th.tanh(x) ** 2).sum(-1)
    th.testing.assert_close(log_prob.double(), expected, atol=1e-3, rtol=1e-4)
    # The gradient through the log-density is finite too (the actor's entropy term backpropagates it).
    _, _, log_prob = actor.sample(obs)
    log_prob.mean().backward()
    assert all(th.isfinite(p.grad).all() for p in actor.parameters())


# ------------------------------------------------------------------------------------------------------------
# the TD target: timeouts bootstrap, terminals do not
# ------------------------------------------------------------------------------------------------------------
def _flag_dataset() -> OfflineDataset:
    # Episodes of 4, 3, 5 rows: row 3 terminal, row 6 timeout, row 11 terminal; the rest mid-episode.
    arrays = make_episodes(lengths=(4, 3, 5), ends=("terminal", "timeout", "terminal"), obs_dim=3, act_dim=1, seed=2)
    return OfflineDataset.from_arrays(**arrays, source="flags")


@pytest.mark.parametrize("algo", [CBEAR, BEAR], ids=["CBEAR", "BEAR"])
def test_td_target_bootstraps_timeouts_not_terminals(algo):
    model = make_model(algo, None, dataset=_flag_dataset(), **({"pairing": "policy"} if algo is CBEAR else {}))
    buffer = model.ensure_replay_buffer()
    rows = th.tensor([3, 6, 0, 11, 8])
    batch = buffer.get_samples(rows)
    np.testing.assert_array_equal(batch.dones.squeeze(-1).numpy(), [1.0, 0.0, 0.0, 1.0, 0.0])
    th.manual_seed(7)
    target = model._td_target(batch)
    # Recompute V(s′) from the definition: λ·min_j + (1 − λ)·max_j over the target ensemble, max over samples.
    th.manual_seed(7)
    n, lam = model.n_target_samples, model.target_min_weight
    with th.no_grad():
        if n == 1:
            next_actions = model.actor.action(batch.next_observations, deterministic=False).unsqueeze(1)
        else:
            next_actions, _, _ = model.actor.sample(batch.next_observations, n)
        q = th.stack(
            [model.critic_target(batch.next_observations, next_actions[:, j]) for j in range(next_actions.shape[1])], -1
        )  # (C, B, n)
        value = (lam * q.min(0).values + (1 - lam) * q.max(0).values).max(-1).values
    rewards = batch.rewards.squeeze(-1)
    bootstrap = target - rewards
    assert bootstrap[0].item() == 0.0 and bootstrap[3].item() == 0.0  # terminals: y = r exactly
    assert abs(bootstrap[1].item()) > 1e-6  # the timeout row bootstraps
    th.testing.assert_close(bootstrap[[1, 2, 4]], model.gamma * value[[1, 2, 4]], atol=1e-6, rtol=1e-5)
    if algo is BEAR:
        assert (n, lam) == (10, 0.75)


def test_set_training_mode_covers_every_module():
    model = make_model(HybridBEAR, None)
    policy = model.policy
    modules = [policy.actor, policy.critic, policy.critic_target, policy.classifier, policy.vae]
    policy.set_training_mode(False)
    assert not policy.training and not any(m.training for module in modules for m in module.modules())
    policy.set_training_mode(True)
    assert policy.training and all(m.training for module in modules for m in module.modules())


def test_neighbor_pairing_without_any_partner_trains_on_policy_pairs():
    # ε so small that no state has a partner: CBEAR warns and builds the policy pairs directly (no partner valuation).
    model = make_model(CBEAR, None, pairing="neighbor", neighbor_epsilon=1e-12)
    with pytest.warns(UserWarning, match="no state of the dataset has a neighbor"):
        model.ensure_replay_buffer()
    assert model.neighbor_index.coverage == 0
    indices = th.arange(0, 16)
    batch = model.replay_buffer.get_samples(indices)
    th.manual_seed(0)
    _, _, stats = model._update_classifier(batch, indices, model._td_target(batch))
    assert stats["neighbor_pair_rate"].item() == 0.0
    model.learn(20)
    assert model.num_timesteps == 20


# ------------------------------------------------------------------------------------------------------------
# the "td3" backbone's delayed update of the classifier, the actor and the targets
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone, expected", [("sac", [True] * 6), ("td3", [True, False] * 3)])
def test_td3_backbone_updates_actor_classifier_and_targets_every_second_step(backbone, expected):
    model = make_model(CBEAR, seed=0, backbone=backbone)
    model.ensure_replay_buffer()
    groups = {"actor": model.actor, "classifier": model.policy.classifier, "target": model.critic_target,
              "critic": model.critic}
    moved = {name: [] for name in groups}
    for _ in range(6):
        before = {name: [p.detach().clone() for p in net.parameters()] for name, net in groups.items()}
        model.train(gradient_steps=1, batch_size=16)
        for name, net in groups.items():
            moved[name].append(any(not th.equal(a, b) for a, b in zip(before[name], net.parameters(), strict=True)))
    assert moved["critic"] == [True] * 6
    for name in ("actor", "classifier", "target"):
        assert moved[name] == expected, name


def test_delayed_values_are_logged_as_means_over_the_steps_that_ran_them():
    # "td3": the actor's values come from every second step; each logged value is its mean over the steps that gave it.
    model = make_model(CBEAR, seed=0, backbone="td3")
    model.learn(3, log_interval=0)
    names = model._stats_names
    counts = dict(zip(names, model._stats_count.tolist(), strict=True))
    assert counts["critic_loss"] == 3 and counts["actor_loss"] == 2 and counts["classifier_accuracy"] == 2


# ------------------------------------------------------------------------------------------------------------
# partners_in_batch: the minibatch's second half is the first half's "knn" partners
# ------------------------------------------------------------------------------------------------------------
def test_partners_in_batch_trains_the_classifier_on_row_pairs_valued_by_the_critics_targets():
    model = make_model(CBEAR, None, partners_in_batch=True)
    model.ensure_replay_buffer()
    seen: dict = {}
    train_step, update_classifier = model._train_step, model._update_classifier
    loss_of = model._objective.loss

    def record_step(batch, indices):
        seen["batch"], seen["indices"] = batch, indices
        seen["classifier"] = copy.deepcopy(model.policy.classifier)  # C before this step's update
        return train_step(batch, indices)

    def record_classifier(batch, indices, td_target):
        seen["td_target"] = td_target
        return update_classifier(batch, indices, td_target)

    def record_loss(batch, pairs, logits):
        seen["pairs"], seen["logits"] = pairs, logits
        return loss_of(batch, pairs, logits)

    model._train_step, model._update_classifier, model._objective.loss = record_step, record_classifier, record_loss
    model.train(gradient_steps=1, batch_size=32)
    batch, indices, td_target, pairs = seen["batch"], seen["indices"], seen["td_target"], seen["pairs"]
    assert indices.shape == (32,) and batch.actions.shape[0] == 32 and pairs.in_batch
    # Rows 16..31 are the kNN partners of rows 0..15.
    neighbors = model.neighbor_index.neighbors
    for anchor, partner in zip(indices[:16].tolist(), indices[16:].tolist(), strict=True):
        assert partner in neighbors[anchor].tolist()
    assert th.equal(pairs.obs, batch.observations[:16]) and th.equal(pairs.first, batch.actions[:16])
    assert th.equal(pairs.second, batch.actions[16:])
    # Eq. 4's values of both sides are the critic's own TD targets (no second valuation of the partners).
    assert th.equal(pairs.first_values, td_target[:16]) and th.equal(pairs.second_values, td_target[16:])
    # The cloning weights are the update's own (pre-step) logits: ℓ for a row, −ℓ for its partner.
    with th.no_grad():
        expected = seen["classifier"].logits(pairs.obs, pairs.first, pairs.second)
    th.testing.assert_close(seen["logits"], expected, atol=1e-5, rtol=1e-5)
    weights = model._objective.weights(batch.observations, batch.actions, pairs, seen["logits"])
    both = th.cat([seen["logits"], -seen["logits"]])
    th.testing.assert_close(weights, th.exp(model.quality_weight * both).clamp(max=model.max_filter_weight))


def test_partners_in_batch_changes_the_step_and_survives_save_load(tmp_path):
    a, b = make_model(CBEAR, seed=5), make_model(CBEAR, seed=5, partners_in_batch=True)
    a.learn(4)
    b.learn(4)
    assert any(not th.equal(p, q) for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True))
    b.save(tmp_path / "pib")
    loaded = CBEAR.load(tmp_path / "pib")
    assert loaded.partners_in_batch is True


@pytest.mark.parametrize("bad, match", [
    (dict(pairing="neighbor"), "partners_in_batch=True is a setting of pairing='knn'"),
    (dict(batch_size=31), "even batch_size"),
])
def test_partners_in_batch_rejects_what_it_cannot_pair(bad, match):
    with pytest.raises(ValueError, match=match):
        make_model(CBEAR, partners_in_batch=True, **bad)


def test_q_ensemble_member_is_that_critic_of_the_batched_forward():
    critic = QEnsemble(5, 2, n_critics=3, hidden=[16, 16])
    obs, actions = th.randn(7, 5), th.randn(7, 2)
    for index in range(3):
        th.testing.assert_close(critic.member(index, obs, actions), critic(obs, actions)[index])


def test_td3_backbone_maximizes_q1_alone_and_sac_the_ensemble_minimum():
    # TD3 / TD3+BC's actor reads Q1 only: the "td3" backbone's actor Q is critic 0's value, and the other critic's
    # weights get no gradient from it; "sac" reads the ensemble minimum.
    model = make_model(CBEAR, seed=1, backbone="td3")
    obs, actions = th.randn(9, 3), th.rand(9, 1) * 2 - 1
    with th.no_grad():
        q1 = model.critic(obs, actions)[0]
    th.testing.assert_close(model._backbone.actor_q(obs, actions), q1)
    actions.requires_grad_(True)
    model._backbone.actor_q(obs, actions).sum().backward()
    grads = [p.grad for p in model.critic.parameters()]
    assert all(g is not None and g[1].abs().sum() == 0 and g[0].abs().sum() > 0 for g in grads)
    sac = make_model(CBEAR, seed=1)
    with th.no_grad():
        th.testing.assert_close(sac._backbone.actor_q(obs, actions), sac.critic(obs, actions).min(0).values)


def test_td3_target_action_is_target_policy_smoothing_of_the_target_actor():
    # a′ = clip(tanh μ′(s′) + clip(ε, ±0.5), ±1), ε ~ N(0, 0.2²) (TD3's), μ′ the target actor, in the TD target.
    model = make_model(CBEAR, None, backbone="td3")
    next_obs = th.randn(64, 3)
    with th.no_grad():
        for p in model.policy.actor_target.parameters():  # the target actor, not the actor, gives a′
            p.add_(0.1 * th.randn_like(p))
    th.manual_seed(3)
    actions = model._target_action(next_obs)
    th.manual_seed(3)
    with th.no_grad():
        mean = th.tanh(model.policy.actor_target.mean_log_std(next_obs)[0])
        noise = (th.randn_like(mean) * 0.2).clamp(-0.5, 0.5)
    th.testing.assert_close(actions, (mean + noise).clamp(-1, 1))
    assert (actions - mean).abs().max() <= 0.5 + 1e-6 and (actions - mean).abs().max() > 0.1
    batch = model.ensure_replay_buffer().get_samples(th.arange(8))
    th.manual_seed(5)
    target = model._td_target(batch)
    th.manual_seed(5)
    with th.no_grad():
        q = model.critic_target(batch.next_observations, model._target_action(batch.next_observations)).min(0).values
    expected = batch.rewards.squeeze(-1) + model.gamma * (1 - batch.dones.squeeze(-1)) * q
    th.testing.assert_close(target, expected)
    with pytest.raises(ValueError, match="n_target_samples"):
        make_model(CBEAR, backbone="td3", n_target_samples=4)


def test_td3_target_actor_is_a_polyak_copy_moved_on_the_delayed_steps(tmp_path):
    # The "td3" target actor starts as the actor's copy and follows it by τ on the delayed steps only (as the
    # critic's target does); saved and loaded with the policy.
    model = make_model(CBEAR, seed=2, backbone="td3", tau=0.5)
    actor, target = model.actor, model.policy.actor_target
    assert all(th.equal(p, q) for p, q in zip(actor.parameters(), target.parameters(), strict=True))
    assert not any(p.requires_grad for p in target.parameters())
    model.ensure_replay_buffer()
    model.train(gradient_steps=1, batch_size=16)  # step 0: delayed update, target moves half-way
    moved = [p.detach().clone() for p in target.parameters()]
    assert not all(th.equal(p, q) for p, q in zip(actor.parameters(), moved, strict=True))
    model.train(gradient_steps=1, batch_size=16)  # step 1: critic only, the target stays
    assert all(th.equal(p, q) for p, q in zip(moved, target.parameters(), strict=True))
    model.save(tmp_path / "ta")
    loaded = CBEAR.load(tmp_path / "ta")
    assert all(th.equal(p, q) for p, q in zip(target.parameters(), loaded.policy.actor_target.parameters(), strict=True))
    assert loaded._backbone._actor_target_params[0] is next(loaded.policy.actor_target.parameters())
    # The "sac" backbone has no copy (the default's zip is unchanged).
    assert not hasattr(make_model(CBEAR).policy, "actor_target")


def _clone_gradient_of_log_std(model) -> float:
    batch = model.ensure_replay_buffer().get_samples(th.arange(16))
    pairs = model._pairs.pairs(batch, th.arange(16), model._td_target(batch))
    _, logits = model.classifier_constraint.update(pairs)
    loss, _ = model._objective.loss(batch, pairs, logits)
    model.actor.zero_grad()
    loss.backward()
    return model.actor.head.weight.grad[model.actor.action_dim:].abs().sum().item()


def test_td3_clone_leaves_sigma_out_and_sac_fits_it():
    # "td3": the weighted squared error (and TD3+BC's Q term) alone, so the log-std half of the head gets no gradient;
    # "sac": the log-likelihood fits σ.
    assert _clone_gradient_of_log_std(make_model(CBEAR, seed=4, backbone="td3")) == 0
    assert _clone_gradient_of_log_std(make_model(CBEAR, seed=4)) > 0


@pytest.mark.parametrize("given, match", [
    (dict(backbone="td3", entropy_weight=0.01), "entropy_weight=0.01 is a setting of backbone='sac'"),
    (dict(actor_objective="eq7", max_filter_weight=5.0), "max_filter_weight=5.0 is a setting of "
                                                         "actor_objective='filtered_bc'"),
    (dict(neighbor_epsilon=0.1), "neighbor_epsilon=0.1 is a setting of pairing='neighbor'"),
    (dict(pairing="policy", max_neighbors=4), "max_neighbors=4 is a setting of pairing='knn' or pairing='neighbor'"),
    (dict(backbone="td3", actor_objective="eq7"), "actor_objective='eq7' needs backbone='sac'"),
])
def test_a_setting_the_chosen_parts_do_not_read_is_refused(given, match):
    with pytest.raises(ValueError, match=match):
        make_model(CBEAR, **given)


@pytest.mark.parametrize("retired", ["clone_loss", "q_term_critic", "policy_delay", "target_action", "pair_values",
                                     "filter_weight", "bc_weight", "fit_log_std", "filter_normalization"])
def test_settings_now_given_by_the_parts_are_not_arguments(retired):
    with pytest.raises(TypeError, match=retired):
        make_model(CBEAR, **{retired: None})


def test_filtered_cloning_with_a_q_term_keeps_the_weights_at_batch_mean_one():
    # q_weight > 0 (TD3+BC's balance): the weights are divided by their batch mean; without a Q term they are not.
    model = make_model(CBEAR, seed=3, backbone="td3")
    model.learn(2)
    batch = model.ensure_replay_buffer().get_samples(th.arange(32))
    pairs = ActionPairs(batch.observations, batch.actions, th.flip(batch.actions, [0]), th.zeros(32), th.zeros(32))
    weights = model._objective.weights(batch.observations, batch.actions, pairs, th.zeros(16))
    model._objective.q_weight = 0.0
    raw = model._objective.weights(batch.observations, batch.actions, pairs, th.zeros(16))
    th.testing.assert_close(weights.mean(), th.tensor(1.0))
    th.testing.assert_close(weights, raw / raw.mean())
    assert not th.allclose(raw, th.ones_like(raw))  # the check means something: the raw weights are not all 1
    assert model.q_weight == 2.5 and model.actor_weight_decay == 0.0  # TD3+BC's α, no decay: the "td3" defaults
