"""The default CBEAR stays in the data's support; the Q-driven actor of Appendix A.4 does not (issue 13).

The problem that would have caught the MuJoCo failure: 1-D actions, the data's actions cover only [-0.2, 0.2] of
[-1, 1], reward r = 10·a and a terminal every step (so Q(s, a) = 10·a on the data; the scale makes Q differences
between dataset actions large against Eq. 5's τ = 0.5, as MuJoCo's returns do). A critic fitted on that data extrapolates
Q upwards past 0.2, so an actor that climbs Q (Appendix A.4's −Q − λ·C − β·H, the package's default before issue 13)
runs off to the action bound, where there is no data. The default classifier-filtered cloning only ever pulls π
towards dataset actions: it stays inside [-0.2, 0.2] and, with λ > 0, moves to the better (larger) dataset actions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_cbear import CBEAR, OfflineDataset
from tests.algo_fixtures import make_model

SMALL = dict(net_arch=[32, 32], classifier_net_arch=[32, 32, 16])
DATA_HALF_WIDTH = 0.2
STEPS = 400
REWARD_SCALE = 10.0


def _partial_support_dataset(n: int = 1024, n_states: int = 32, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n_states, 3)).astype(np.float32)
    obs = states[rng.integers(n_states, size=n)]
    actions = rng.uniform(-DATA_HALF_WIDTH, DATA_HALF_WIDTH, size=(n, 1)).astype(np.float32)
    return OfflineDataset.from_arrays(
        obs, actions, REWARD_SCALE * actions[:, 0], np.ones(n, bool),
        next_observations=rng.normal(size=(n, 3)).astype(np.float32), source="partial-support",
    )


def _train(seed: int = 0, steps: int = STEPS, **kwargs) -> tuple[CBEAR, np.ndarray]:
    dataset = _partial_support_dataset()
    model = CBEAR("MlpPolicy", None, dataset=dataset, batch_size=64, learning_rate=3e-3, seed=seed,
                  policy_kwargs=SMALL, **kwargs)
    model.learn(steps)
    actions = model.predict(dataset.observations, deterministic=True)[0][:, 0]
    return model, actions


@pytest.fixture(scope="module")
def runs() -> dict[str, np.ndarray]:
    th.set_num_threads(1)
    return {
        "default": _train()[1],
        "lambda0": _train(quality_weight=0.0)[1],
        "appendix_a4": _train(actor_objective="eq7", q_weight=1.0)[1],
    }


def test_q_driven_actor_leaves_the_support(runs):
    # The failure regime exists on this problem: without a support term the actor climbs the extrapolated Q.
    assert np.mean(runs["appendix_a4"]) > 0.5, np.mean(runs["appendix_a4"])


def test_default_stays_in_the_support(runs):
    actions = runs["default"]
    assert np.all(np.abs(actions) <= DATA_HALF_WIDTH + 0.05), (actions.min(), actions.max())


def test_default_lambda_changes_the_outcome(runs):
    # λ = 0 is plain cloning of uniform data actions (mean ≈ 0); λ = 1 weighs the better (larger) ones up.
    assert abs(np.mean(runs["lambda0"])) < 0.05, np.mean(runs["lambda0"])
    assert np.mean(runs["default"]) > np.mean(runs["lambda0"]) + 0.05, (np.mean(runs["default"]), np.mean(runs["lambda0"]))


def test_filtered_cloning_gradient_points_at_the_data():
    """The docstring's claim: the term that moves π's mean pulls it towards the dataset actions, row by row."""
    model, _ = _train(steps=50)
    buffer = model.ensure_replay_buffer()
    indices = buffer.sample_indices(256)
    batch = buffer.get_samples(indices)
    pairs, logits, _ = model._update_classifier(batch, indices, model._td_target(batch))
    mean, _ = model.actor._mean_log_std(batch.observations)
    mean.retain_grad()
    original = model.actor._mean_log_std
    model.actor._mean_log_std = lambda obs: (mean, original(obs)[1])  # the loss sees this very tensor
    loss, _ = model._objective.loss(batch, pairs, logits)
    loss.backward()
    model.actor._mean_log_std = original
    descent = -mean.grad[:, 0]
    toward_data = (batch.actions[:, 0] - th.tanh(mean.detach()[:, 0])).sign()
    agree = float(((descent.sign() == toward_data) | (toward_data == 0)).float().mean())
    assert agree > 0.95, agree


def test_eq7_classifier_pushes_away_from_the_data_in_the_failure_regime():
    """What the benchmark measured, reproduced small: with policy pairs, C learns Q′'s extrapolation, so under Eq. 7 + Q its
    gradient at a_π points the way Q climbs, away from the data (here a_π sits above every dataset action)."""
    model, _ = _train(actor_objective="eq7", q_weight=1.0, pairing="policy")
    buffer = model.ensure_replay_buffer()
    batch = buffer.get_samples(buffer.sample_indices(256))
    obs = batch.observations
    a_pi = model.actor.action(obs, deterministic=True).detach().requires_grad_(True)
    model.classifier_constraint.score(obs, a_pi, batch.actions).sum().backward()
    outside = (a_pi.detach() > DATA_HALF_WIDTH)[:, 0]
    assert outside.float().mean() > 0.5
    toward_data = (batch.actions - a_pi.detach())[:, 0].sign()
    away = float((a_pi.grad[outside, 0].sign() == -toward_data[outside]).float().mean())
    assert away > 0.5, away


def test_bear_predicts_with_argmax_q_and_the_ood_probe_measures_that_action():
    """BEAR's test-time action is the authors' (argmax of Q over 10 policy samples); deterministic predict repeats
    itself, differs from tanh(mean), and is the action the OOD callback measures."""
    from sb3_cbear import BEAR
    from sb3_cbear.common.callbacks import OODRateCallback
    from tests.algo_fixtures import make_model

    model = make_model(BEAR, None, seed=0)
    model.learn(20)
    assert model.policy.test_action == "argmax_q"
    buffer = model.ensure_replay_buffer()
    raw = (buffer.observations[:64, 0] * model.policy.obs_std.numpy() + model.policy.obs_mean.numpy())
    first, again = model.predict(raw, deterministic=True)[0], model.predict(raw, deterministic=True)[0]
    np.testing.assert_array_equal(first, again)
    obs = th.as_tensor(buffer.observations[:64, 0])
    with th.no_grad():
        mean_action = model.policy.actor.action(obs, deterministic=True).numpy()
        executed = model.policy.test_time_action(obs).numpy()
    assert np.abs(executed - mean_action).max() > 1e-3
    low, high = model.action_space.low, model.action_space.high
    np.testing.assert_allclose(first, low + (executed + 1.0) * 0.5 * (high - low), atol=1e-4)
    probe = OODRateCallback(probe_size=16, eval_freq=10**9)
    probe.init_callback(model)
    probe.on_training_start({}, {})
    measured = []
    original = model.policy.test_time_action
    model.policy.test_time_action = lambda o: measured.append(original(o)) or measured[-1]
    probe.evaluate()
    model.policy.test_time_action = original
    assert len(measured) == 1 and measured[0].shape == (16, 1)


def test_classifier_test_action_executes_the_candidate_that_wins_most_pairwise_comparisons():
    """test_action="classifier": of the N candidates (the same ones as argmax_q), the executed action is the one with
    the highest mean C(s, a_i, a_j) over the others, recomputed here one pair at a time; BEAR has no classifier."""
    from sb3_cbear import BEAR

    model = make_model(CBEAR, pairing="policy", policy_kwargs=dict(test_action="classifier", n_test_samples=5), seed=0)
    model.learn(30)
    policy = model.policy
    obs = th.as_tensor(model.ensure_replay_buffer().observations[:8, 0])
    with th.no_grad():
        executed = policy.test_time_action(obs)
        candidates, _, _ = policy.actor.sample(obs, 5, generator=th.Generator().manual_seed(0))
        for row in range(obs.shape[0]):
            state = obs[row : row + 1]
            wins = [
                np.mean([float(policy.classifier.prob(state, candidates[row, i : i + 1], candidates[row, j : j + 1]))
                         for j in range(5)])
                for i in range(5)
            ]
            np.testing.assert_allclose(executed[row].numpy(), candidates[row, int(np.argmax(wins))].numpy(), atol=1e-6)
            assert len(set(np.round(wins, 6))) > 1  # the classifier discriminates: the choice is not a tie-break
    with pytest.raises(ValueError, match="test_action=.classifier. ranks actions with CBEAR.s pairwise classifier, "
                                         "which this policy does not have"):
        make_model(BEAR, None, policy_kwargs=dict(test_action="classifier"))


def test_actor_weight_decay_default_follows_the_objective():
    """filtered_bc's actor decays its weights (AdamW's decoupled decay, 1.0); the paper's eq7 form has none."""
    cloning = make_model(CBEAR, pairing="policy")
    group = cloning.actor.optimizer.param_groups[0]
    assert cloning.actor_weight_decay == 1.0
    assert group["weight_decay"] == 1.0 and group["decoupled_weight_decay"] is True
    assert cloning.critic.optimizer.param_groups[0]["weight_decay"] == 0  # only the actor
    paper = make_model(CBEAR, pairing="policy", actor_objective="eq7")
    assert paper.actor_weight_decay == 0.0 and paper.actor.optimizer.param_groups[0]["weight_decay"] == 0
    explicit = make_model(CBEAR, pairing="policy", actor_weight_decay=0.0)
    assert explicit.actor.optimizer.param_groups[0]["weight_decay"] == 0


def test_actor_weight_decay_survives_save_and_load(tmp_path):
    model = make_model(CBEAR, pairing="policy", actor_weight_decay=0.25)
    model.learn(2)
    model.save(tmp_path / "m.zip")
    loaded = CBEAR.load(tmp_path / "m.zip")
    assert loaded.actor.optimizer.param_groups[0]["weight_decay"] == 0.25
    assert loaded.policy.actor_weight_decay == 0.25


def test_filtered_bc_q_term_is_td3bc_normalized_q_at_the_mean_action():
    """q_weight with filtered_bc adds −q_weight · min_j Q_j(s, tanh μ(s)) / mean|Q| (detached) to the cloning loss:
    TD3+BC's term at the action the policy is evaluated with. Checked on the actor's gradient (the term's value is −1 ·
    q_weight whenever every Q has one sign, so only the gradient tells); q_weight = 0 (the default) adds nothing.
    λ = 0, so every cloning weight is 1 and their normalization to batch mean 1 (with a Q term) changes nothing."""
    model = make_model(CBEAR, pairing="policy", q_weight=3.0, quality_weight=0.0)
    assert make_model(CBEAR, pairing="policy").q_weight == 0.0
    model.learn(10)
    with th.no_grad():  # means well away from 0, where tanh μ and μ differ: the test tells which the term uses
        model.actor.head.bias[: model.actor.action_dim] += 1.5
    batch = model.ensure_replay_buffer().sample(model.batch_size)
    weight = model.actor.head.weight

    pairs = model._pairs.pairs(batch, th.arange(model.batch_size), model._td_target(batch))

    def actor_grad(q_weight: float) -> th.Tensor:
        model._objective.q_weight = q_weight
        th.manual_seed(0)
        loss, _ = model._objective.loss(batch, pairs, None)
        return th.autograd.grad(loss, weight)[0]

    obs = batch.observations
    mean, _ = model.actor.mean_log_std(obs)
    q = model.critic(obs, th.tanh(mean)).min(0).values
    expected = th.autograd.grad(-3.0 * (q / q.detach().abs().mean()).mean(), weight)[0]
    assert expected.abs().max() > 1e-4  # the term has a gradient to compare
    th.testing.assert_close(actor_grad(3.0) - actor_grad(0.0), expected, rtol=1e-4, atol=1e-6)
