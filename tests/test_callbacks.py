"""Monitoring callbacks: metric math, the probes' construction (on a stub model) and logging during learn()."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_cbear.common.callbacks import (
    ClassifierAccuracyCallback,
    OfflineEvalCallback,
    OODRateCallback,
    TransitivityCallback,
    classifier_accuracy,
    cycle_mask,
    nearest_action_distance,
    ood_distance,
    ood_rate,
    transitivity_rate,
)

# --------------------------------------------------------------------------------------------------
# Metric functions
# --------------------------------------------------------------------------------------------------


def test_ood_rate_zero_for_dataset_actions_and_one_for_far_actions():
    rng = np.random.default_rng(0)
    neighbors = rng.uniform(-0.5, 0.5, size=(64, 5, 2))
    own = neighbors[:, 3, :]  # the policy reproduces one neighborhood action exactly
    assert ood_rate(own, neighbors, 0.1) == 0.0
    far = np.full((64, 2), 0.95)  # >= 0.45 * sqrt(2) from every neighbor
    assert ood_rate(far, neighbors, 0.1) == 1.0
    assert ood_rate(th.as_tensor(far), th.as_tensor(neighbors), 0.1) == 1.0


def test_ood_rate_threshold_and_nearest_neighbor():
    neighbors = np.array([[[0.0], [0.5]], [[0.0], [0.5]], [[0.0], [0.5]]])  # (P=3, k=2, d=1)
    actions = np.array([[0.05], [0.30], [0.62]])
    np.testing.assert_allclose(nearest_action_distance(actions, neighbors), [0.05, 0.2, 0.12])
    assert ood_rate(actions, neighbors, 0.1) == pytest.approx(2 / 3)
    assert ood_rate(actions, neighbors, 0.2) == pytest.approx(0.0)  # strictly greater than θ is OOD
    with pytest.raises(ValueError, match="neighbor_actions"):
        ood_rate(actions, np.zeros((2, 2, 1)), 0.1)


def test_ood_distance_zero_on_own_action_and_in_action_std_units():
    rng = np.random.default_rng(0)
    neighbors = rng.uniform(-0.5, 0.5, size=(32, 10, 3))
    std = np.array([0.2, 0.5, 1.0])
    assert ood_distance(neighbors[:, 0, :], neighbors, std) == 0.0  # the probe row's own dataset action
    # One neighbor, offset 0.1 along dimension 1 (std 0.5): 0.2 standard deviations.
    one = np.zeros((4, 1, 3))
    assert ood_distance(one[:, 0, :] + [0.0, 0.1, 0.0], one, std) == pytest.approx(0.2)
    assert ood_distance(one[:, 0, :] + [0.1, 0.0, 0.0], one, 0.5) == pytest.approx(0.2)  # scalar std
    # A zero std is floored at 1e-6 instead of dividing by zero.
    assert ood_distance(one[:, 0, :] + [1e-7, 0.0, 0.0], one, [0.0, 1.0, 1.0]) == pytest.approx(0.1)
    assert np.isnan(ood_distance(np.zeros((0, 3)), np.zeros((0, 10, 3)), std))
    with pytest.raises(ValueError, match="action_std"):
        ood_distance(one[:, 0, :], one, [1.0, 1.0])


def test_transitivity_detects_hand_made_cycle():
    # a1 > a2, a2 > a3, a3 > a1: a cycle; and its reverse.
    assert cycle_mask([0.9], [0.8], [0.7]).tolist() == [True]
    assert cycle_mask([0.1], [0.2], [0.3]).tolist() == [True]
    # a1 > a2 > a3 and a1 > a3 (p31 < 0.5): consistent.
    assert cycle_mask([0.9], [0.8], [0.2]).tolist() == [False]
    assert transitivity_rate([0.9, 0.9, 0.1, 0.6], [0.8, 0.8, 0.2, 0.4], [0.7, 0.2, 0.3, 0.5]) == pytest.approx(0.5)
    # A pair without preference (exactly 0.5) cannot close a cycle.
    assert transitivity_rate([0.5], [0.9], [0.9]) == 1.0


def test_antisymmetric_classifier_can_still_cycle():
    """C(a, b) = σ(5 sin(2π (a − b))) is antisymmetric, yet (2/3, 1/3, 0) is a rock-paper-scissors cycle."""

    def prob(a, b):
        return th.sigmoid(5.0 * th.sin(2 * np.pi * (a - b)))

    a1, a2, a3 = th.tensor([2 / 3]), th.tensor([1 / 3]), th.tensor([0.0])
    assert th.allclose(prob(a1, a2) + prob(a2, a1), th.ones(1))
    assert transitivity_rate(prob(a1, a2), prob(a2, a3), prob(a3, a1)) == 0.0


def test_classifier_accuracy_function():
    q1 = np.array([1.0, 2.0, 0.0, 5.0])
    q2 = np.array([0.0, 3.0, 1.0, 5.0])  # last pair is a tie: left out
    good = 1 / (1 + np.exp(-(q1 - q2)))
    assert classifier_accuracy(good, q1, q2) == 1.0
    assert classifier_accuracy(1 - good, q1, q2) == 0.0
    assert classifier_accuracy([0.9, 0.9, 0.9, 0.1], q1, q2) == pytest.approx(1 / 3)
    assert np.isnan(classifier_accuracy([0.7], [1.0], [1.0]))


# --------------------------------------------------------------------------------------------------
# Callbacks on a stub model (checks the probe construction independently of the algorithms)
# --------------------------------------------------------------------------------------------------


class _Recorder:
    def __init__(self):
        self.records = []

    def record(self, key, value, exclude=None):
        self.records.append((key, value))


class _StubBuffer:
    def __init__(self, obs, actions):
        self.obs, self.actions = obs, actions

    def size(self):
        return len(self.obs)

    def get_samples(self, idx):
        return SimpleNamespace(observations=self.obs[idx], actions=self.actions[idx])


class _StubActor:
    def __init__(self, fn):
        self.fn = fn

    def action(self, obs, deterministic=True):
        out = self.fn(obs)
        if not deterministic:
            out = (out + 0.1 * th.randn_like(out)).clamp(-1, 1)
        return out


class _StubPolicy:
    def __init__(self, actor, critic_target=None, classifier=None):
        self.actor, self.critic_target, self.classifier = actor, critic_target, classifier
        self.training = True
        self.modes = []

    def set_training_mode(self, mode):
        self.modes.append(mode)
        self.training = mode

    def test_time_action(self, obs):
        # what OfflinePolicy does with test_action="mean"
        return self.actor.action(obs, deterministic=True)


def _dataset_action(obs):
    return 0.3 * th.tanh(obs[:, :1])


def _stub_model(policy, n=300, obs_dim=3, seed=0):
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, obs_dim, generator=g)
    actions = _dataset_action(obs)
    return SimpleNamespace(
        policy=policy,
        replay_buffer=_StubBuffer(obs, actions),
        ensure_replay_buffer=lambda: None,
        device=th.device("cpu"),
        num_timesteps=0,
        logger=_Recorder(),
        dataset=None,
    )


def _run_stub(callback, model, n_steps):
    callback.init_callback(model)
    callback.on_training_start({}, {})
    for _ in range(n_steps):
        model.num_timesteps += 1
        callback.on_step()


def test_ood_callback_neighborhood_and_rates_on_stub():
    model = _stub_model(_StubPolicy(_StubActor(_dataset_action)))
    cb = OODRateCallback(probe_size=50, eval_freq=5, n_neighbors=4, seed=1)
    _run_stub(cb, model, 10)
    assert [r for r in model.logger.records if r[0] == "monitor/ood_rate"] == [("monitor/ood_rate", 0.0)] * 2
    assert [h["step"] for h in cb.history] == [5, 10]
    assert model.policy.training is True and False in model.policy.modes  # eval mode, then restored

    # The neighborhood is exactly the 4 nearest z-scored states, the probe row itself included.
    obs = model.replay_buffer.obs.numpy().astype(np.float64)
    z = (obs - obs.mean(0)) / obs.std(0)
    for p, nbrs in zip(cb.probe_indices, cb.neighbor_indices, strict=True):
        assert p in nbrs
        d = np.linalg.norm(z - z[p], axis=1)
        assert set(nbrs) == set(np.argsort(d)[:4])

    far = _stub_model(_StubPolicy(_StubActor(lambda o: th.full((o.shape[0], 1), 0.9))))
    cb_far = OODRateCallback(probe_size=50, eval_freq=5, seed=1)
    _run_stub(cb_far, far, 5)
    assert cb_far.history[-1]["value"] == 1.0


def test_ood_callback_logs_distance_beside_the_rate():
    model = _stub_model(_StubPolicy(_StubActor(_dataset_action)))
    cb = OODRateCallback(probe_size=50, eval_freq=5, n_neighbors=4, seed=1)
    assert np.isnan(cb.last_distance)
    _run_stub(cb, model, 10)
    keys = [k for k, _ in model.logger.records]
    assert keys == ["monitor/ood_rate", "monitor/ood_distance"] * 2
    assert cb.last_distance == 0.0 and cb.history[-1] == {"step": 10, "value": 0.0, "ood_distance": 0.0}
    np.testing.assert_allclose(cb.action_std, model.replay_buffer.actions.numpy().std(0), rtol=1e-6)


def test_ood_distance_scales_with_the_data_action_std():
    """Doubling the dataset's action spread halves the distance of a fixed action offset."""

    def run(spread):
        model = _stub_model(_StubPolicy(None))
        model.replay_buffer.actions = spread * model.replay_buffer.actions
        table = (model.replay_buffer.obs, model.replay_buffer.actions)
        model.policy.actor = _StubActor(lambda o: _lookup(table, o) + 0.05)
        cb = OODRateCallback(probe_size=50, eval_freq=1, n_neighbors=1, seed=1)
        _run_stub(cb, model, 1)
        return cb

    narrow, wide = run(1.0), run(2.0)
    np.testing.assert_allclose(wide.action_std, 2 * narrow.action_std, rtol=1e-5)
    assert narrow.last_distance == pytest.approx(0.05 / narrow.action_std[0], rel=1e-4)
    assert wide.last_distance == pytest.approx(narrow.last_distance / 2, rel=1e-4)
    assert narrow.history[-1]["value"] == wide.history[-1]["value"] == 0.0  # 0.05 <= θ: the rate sees nothing


def _lookup(table, obs):
    """The dataset action of each row of ``obs`` (probe states are dataset rows)."""
    all_obs, all_actions = table
    return all_actions[th.cdist(obs, all_obs).argmin(dim=1)]


def _six_d_model(n=400, obs_dim=4, act_dim=6, seed=0):
    """Tiny synthetic 6-D-action dataset: a smooth behavior policy plus per-row behavior noise."""
    g = th.Generator().manual_seed(seed)
    obs = th.randn(n, obs_dim, generator=g)
    w = th.randn(obs_dim, act_dim, generator=g)
    actions = (0.5 * th.tanh(obs @ w) + 0.3 * th.randn(n, act_dim, generator=g)).clamp(-1, 1)
    model = _stub_model(_StubPolicy(None))
    model.replay_buffer = _StubBuffer(obs, actions)
    return model


def test_ood_distance_separates_policies_the_saturated_rate_cannot():
    """In 6-D the θ = 0.1 rate is 1.0 for a behavior-cloning-like policy and for random / bound actions alike."""
    data = _six_d_model().replay_buffer
    g = th.Generator().manual_seed(1)
    direction = th.randn(len(data.obs), 6, generator=g)
    offset = 0.15 * direction / direction.norm(dim=1, keepdim=True)  # 0.15 from its own action: > θ

    def bc(o):  # the state's own dataset action plus a small fixed offset (~0.3 action stds)
        row = th.cdist(o, data.obs).argmin(dim=1)
        return data.actions[row] + offset[row]

    def uniform(o):
        return th.rand(o.shape[0], 6, generator=th.Generator().manual_seed(2)) * 2 - 1

    def bound(o):
        return th.ones(o.shape[0], 6)

    results = {}
    for name, fn in (("bc", bc), ("uniform", uniform), ("bound", bound)):
        model = _six_d_model()
        model.policy.actor = _StubActor(fn)
        cb = OODRateCallback(probe_size=200, eval_freq=1, seed=0)  # θ = 0.1, k = 10: the paper's rate
        _run_stub(cb, model, 1)
        results[name] = (cb.history[-1]["value"], cb.last_distance)
    assert all(rate == 1.0 for rate, _ in results.values()), results  # the rate cannot tell them apart
    bc_d = results["bc"][1]
    assert bc_d < 1.0, results
    assert results["uniform"][1] > 4 * bc_d and results["bound"][1] > 4 * bc_d, results


def _q_of(obs, actions):
    # Best action is +1 everywhere; two ensemble members with an offset.
    q = -((actions - 1.0) ** 2).sum(-1) + 0.1 * obs[:, 0]
    return th.stack([q, q + 1.0])


class _QClassifier:
    """An oracle classifier built from the stub Q (always right), or its opposite."""

    def __init__(self, sign=1.0):
        self.sign = sign

    def prob(self, obs, a1, a2):
        return th.sigmoid(self.sign * 10.0 * (_q_of(obs, a1).min(0).values - _q_of(obs, a2).min(0).values))


def test_classifier_accuracy_callback_on_stub():
    for sign, expected in [(1.0, 1.0), (-1.0, 0.0)]:
        policy = _StubPolicy(_StubActor(_dataset_action), critic_target=_q_of, classifier=_QClassifier(sign))
        model = _stub_model(policy)
        cb = ClassifierAccuracyCallback(probe_size=64, eval_freq=3)
        _run_stub(cb, model, 3)
        assert cb.history == [{"step": 3, "value": expected}]
        assert ("monitor/classifier_accuracy", expected) in model.logger.records
        # Half uniform random second actions, half policy samples.
        assert cb.probe_a2.shape == (64, 1)
        assert th.all(cb.probe_a2.abs() <= 1.0)


def test_classifier_callbacks_refuse_models_without_classifier():
    model = _stub_model(_StubPolicy(_StubActor(_dataset_action), critic_target=_q_of, classifier=None))
    for cb in (ClassifierAccuracyCallback(probe_size=8), TransitivityCallback(n_triplets=8)):
        with pytest.raises(ValueError, match="classifier"):
            cb.init_callback(model)


def test_transitivity_callback_on_stub_and_rng_isolation():
    policy = _StubPolicy(_StubActor(_dataset_action), critic_target=_q_of, classifier=_QClassifier())
    model = _stub_model(policy)
    cb = TransitivityCallback(n_triplets=200, eval_freq=2)
    th.manual_seed(123)
    expected_next = th.rand(1)
    th.manual_seed(123)
    _run_stub(cb, model, 4)
    # A classifier derived from a score function is always transitive.
    assert [h["value"] for h in cb.history] == [1.0, 1.0]
    assert ("monitor/transitivity", 1.0) in model.logger.records
    # Drawing policy samples did not advance the global torch RNG.
    assert th.equal(th.rand(1), expected_next)


# --------------------------------------------------------------------------------------------------
# Callbacks during model.learn() (needs the algorithms)
# --------------------------------------------------------------------------------------------------


class _CollectWriter(KVWriter):
    def __init__(self):
        self.rows = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append(dict(key_values))

    def close(self):
        pass


def _pendulum_dataset(n_episodes=3, seed=0):
    from sb3_cbear.data import OfflineDataset

    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    obs_l, act_l, rew_l, next_l, term_l, tout_l = [], [], [], [], [], []
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            action = rng.uniform(-2.0, 2.0, size=(1,)).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            obs_l.append(obs), act_l.append(action), rew_l.append(reward), next_l.append(next_obs)
            term_l.append(terminated), tout_l.append(truncated)
            obs, done = next_obs, terminated or truncated
    return OfflineDataset.from_arrays(
        np.array(obs_l, np.float32),
        np.array(act_l, np.float32),
        np.array(rew_l, np.float32),
        np.array(term_l),
        timeouts=np.array(tout_l),
        next_observations=np.array(next_l, np.float32),
        metadata={"env_id": "Pendulum-v1", "random_return": -1500.0, "expert_return": -150.0},
    )


@pytest.fixture(scope="module")
def pendulum_dataset():
    return _pendulum_dataset()


_SMALL_NETS = {
    "CBEAR": dict(net_arch=[32, 32], classifier_net_arch=[32, 32]),
    "BEAR": dict(net_arch=[32, 32], vae_net_arch=[32, 32]),
    "HybridBEAR": dict(net_arch=[32, 32], classifier_net_arch=[32, 32], vae_net_arch=[32, 32]),
}
_SMALL_ALGO = {"CBEAR": {}, "BEAR": dict(n_mmd_samples=4), "HybridBEAR": dict(n_mmd_samples=4)}


def _make_model(algo_name, dataset, seed=0):
    import sb3_cbear

    algo = getattr(sb3_cbear, algo_name)
    env = gym.make("Pendulum-v1")
    model = algo(
        "MlpPolicy",
        env,
        dataset=dataset,
        batch_size=32,
        seed=seed,
        policy_kwargs=_SMALL_NETS[algo_name],
        **_SMALL_ALGO[algo_name],
    )
    writer = _CollectWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    return model, writer


def _logged(writer, key):
    return [row[key] for row in writer.rows if key in row]


@pytest.mark.parametrize("algo_name", ["CBEAR", "HybridBEAR"])
def test_callbacks_log_during_learn(algo_name, pendulum_dataset):
    model, writer = _make_model(algo_name, pendulum_dataset)
    callbacks = [
        ClassifierAccuracyCallback(probe_size=64, eval_freq=50),
        OODRateCallback(probe_size=64, eval_freq=50, n_neighbors=5),
        TransitivityCallback(n_triplets=128, eval_freq=100),
    ]
    model.learn(200, callback=callbacks)
    model.logger.dump(model.num_timesteps)
    keys = ["monitor/classifier_accuracy", "monitor/ood_rate", "monitor/transitivity"]
    for cb, key, n in zip(callbacks, keys, [4, 4, 2], strict=True):
        assert [h["step"] for h in cb.history] == [cb.eval_freq * (i + 1) for i in range(n)], key
        assert all(0.0 <= h["value"] <= 1.0 for h in cb.history), key
        assert _logged(writer, key), f"{key} never reached the logger"
    distances = _logged(writer, "monitor/ood_distance")
    assert distances and all(np.isfinite(d) and d >= 0.0 for d in distances)
    assert [h["ood_distance"] for h in callbacks[1].history][-1] == pytest.approx(distances[-1])


def test_ood_rate_callback_works_for_bear(pendulum_dataset):
    model, writer = _make_model("BEAR", pendulum_dataset)
    cb = OODRateCallback(probe_size=32, eval_freq=50)
    model.learn(100, callback=cb)
    model.logger.dump(model.num_timesteps)
    assert len(cb.history) == 2 and _logged(writer, "monitor/ood_rate")
    with pytest.raises(ValueError, match="classifier"):
        model.learn(10, callback=ClassifierAccuracyCallback(probe_size=8))


def test_offline_eval_callback_logs_normalized_score(pendulum_dataset):
    model, writer = _make_model("CBEAR", pendulum_dataset)
    cb = OfflineEvalCallback(gym.make("Pendulum-v1"), eval_freq=50, n_eval_episodes=1, verbose=0, warn=False)
    model.learn(100, callback=cb)
    assert [h["step"] for h in cb.history] == [50, 100]
    rows = [row for row in writer.rows if "eval/mean_reward" in row]
    assert len(rows) == 2
    for row, h in zip(rows, cb.history, strict=True):
        # In the same row as the mean reward, and computed from the dataset's reference returns.
        assert row["eval/normalized_score"] == pytest.approx(100 * (row["eval/mean_reward"] + 1500.0) / 1350.0)
        assert h["normalized_score"] == pytest.approx(row["eval/normalized_score"])


def test_monitoring_does_not_change_training(pendulum_dataset):
    plain, _ = _make_model("CBEAR", pendulum_dataset, seed=3)
    plain.learn(60)
    monitored, _ = _make_model("CBEAR", pendulum_dataset, seed=3)
    monitored.learn(
        60,
        callback=[
            ClassifierAccuracyCallback(probe_size=32, eval_freq=20),
            OODRateCallback(probe_size=32, eval_freq=20),
            TransitivityCallback(n_triplets=32, eval_freq=20),
        ],
    )
    for (name, p), q in zip(plain.policy.state_dict().items(), monitored.policy.state_dict().values(), strict=True):
        assert th.equal(p, q), name


def test_offline_eval_callback_without_training_env(pendulum_dataset):
    """SB3's EvalCallback asserts on model.get_env() is None; the offline one evaluates anyway."""
    from sb3_cbear import CBEAR

    model = CBEAR("MlpPolicy", None, dataset=pendulum_dataset, policy_kwargs=_SMALL_NETS["CBEAR"])
    assert model.get_env() is None
    cb = OfflineEvalCallback(gym.make("Pendulum-v1"), eval_freq=10, n_eval_episodes=1, verbose=0, warn=False)
    model.learn(10, callback=cb)
    assert len(cb.history) == 1 and cb.history[0]["normalized_score"] is not None
