"""Off-policy evaluation (``sb3_cbear.ope``) and its callback: the split, FQE on MDPs whose values are known, the cheap
estimators, bad input, divergence, and ranking Pendulum policies by FQE against their true returns."""

from __future__ import annotations

import math
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from scipy.stats import spearmanr

import sb3_cbear
from sb3_cbear import CBEAR, FQE, FQEDivergenceError, OfflineDataset, OffPolicyEvalCallback, split_episodes
from sb3_cbear.assets import default_dataset_path
from sb3_cbear.common.evaluation import evaluate_policy
from sb3_cbear.data import SpaceMismatchError, load_dataset, scale_actions
from sb3_cbear.ope import DeterministicPolicy, average_value, initial_state_value, td_error
from tests.algo_fixtures import ALGO_IDS, ALGOS, make_model, pendulum_dataset, policy_state, record_logs, states_equal

#: a small FQE, for the tests that check plumbing rather than accuracy
SMALL_FQE = dict(net_arch=[32, 32], batch_size=64)


# --------------------------------------------------------------------------------------------------
# Stand-ins: a known MDP, and policies that are not this package's
# --------------------------------------------------------------------------------------------------


class ConstantPolicy:
    """Anything with ``predict`` (the SB3 interface): always the same env-unit action."""

    def __init__(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box, action: float = 0.0) -> None:
        self.observation_space, self.action_space, self.action = observation_space, action_space, action

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        batch = np.asarray(observation).reshape(-1, self.observation_space.shape[0]).shape[0]
        return np.full((batch, self.action_space.shape[0]), self.action, np.float32), None


class NoisyPolicy(ConstantPolicy):
    """A ``predict`` that samples even when asked for its deterministic action."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        actions, _ = super().predict(observation)
        return actions + np.random.default_rng().uniform(-0.5, 0.5, actions.shape).astype(np.float32), None


def clock_dataset(n_episodes: int, length: int, terminal: bool, reward: float = -1.0, wrap: bool = True
                  ) -> OfflineDataset:
    """Episodes of ``length`` steps with the reward ``reward`` at every step; the observation is (t / length, noise), so
    the time left is observable. Each episode ends in a terminal (``terminal=True``) or a timeout; after a timeout the
    clock goes round (the next observation's t is 0, a state of the data: FQE bootstraps there; with ``wrap=False`` it
    is t = length, a state FQE never fits, so that it bootstraps from its own extrapolation).

    With γ, the value at the start is r·(1 − γ^length)/(1 − γ) when the end is terminal, r/(1 − γ) when it is a
    timeout (the episode is cut, the MDP goes on), whatever the policy does."""
    rng = np.random.default_rng(0)
    t = np.tile(np.arange(length), n_episodes)
    obs = np.stack([t / length, rng.normal(size=t.size)], axis=1).astype(np.float32)
    next_t = (t + 1) % length if wrap else t + 1
    next_obs = np.stack([next_t / length, rng.normal(size=t.size)], axis=1).astype(np.float32)
    ends = t == length - 1
    return OfflineDataset.from_arrays(
        obs, rng.uniform(-1, 1, (t.size, 1)).astype(np.float32), np.full(t.size, reward, np.float32),
        terminals=ends & terminal, timeouts=ends & (not terminal), next_observations=next_obs,
        metadata={"action_low": [-1.0], "action_high": [1.0]}, source="clock",
    )


def clock_policy(dataset: OfflineDataset) -> ConstantPolicy:
    observation_space, action_space = dataset.infer_spaces()
    return ConstantPolicy(observation_space, action_space)


# --------------------------------------------------------------------------------------------------
# The split
# --------------------------------------------------------------------------------------------------


def test_split_episodes_is_by_whole_episodes_fixed_by_seed_and_covers_the_data():
    data = pendulum_dataset(n_episodes=10, steps=20)
    train, held_out = split_episodes(data, fraction=0.3, seed=4)
    assert len(held_out.episode_starts()) == 3 and len(train.episode_starts()) == 7
    assert len(train) + len(held_out) == len(data)
    assert set(held_out.episode_lengths()) == {20} and set(train.episode_lengths()) == {20}
    rows = {tuple(row) for row in data.observations}
    assert {tuple(r) for r in train.observations} | {tuple(r) for r in held_out.observations} == rows
    assert not {tuple(r) for r in train.observations} & {tuple(r) for r in held_out.observations}
    again = split_episodes(data, fraction=0.3, seed=4)[1]
    assert np.array_equal(again.observations, held_out.observations)
    other = split_episodes(data, fraction=0.3, seed=5)[1]
    assert not np.array_equal(other.observations, held_out.observations)
    assert held_out.metadata["env_id"] == data.metadata["env_id"]
    # at least one episode on each side, however small the fraction
    assert len(split_episodes(data, fraction=0.01)[1].episode_starts()) == 1
    assert len(split_episodes(data, fraction=0.99)[0].episode_starts()) == 1


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1, True, "0.1"])
def test_split_episodes_refuses_a_fraction_outside_zero_one(fraction):
    with pytest.raises(ValueError, match="fraction"):
        split_episodes(pendulum_dataset(), fraction=fraction)


def test_split_episodes_needs_two_episodes():
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_episodes(pendulum_dataset(n_episodes=1))


# --------------------------------------------------------------------------------------------------
# FQE on known values
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("terminal", [True, False], ids=["terminal", "timeout"])
def test_fqe_recovers_known_values_terminals_end_timeouts_bootstrap(terminal):
    gamma, length = 0.9, 5
    data = clock_dataset(n_episodes=200, length=length, terminal=terminal)
    fqe = FQE(clock_policy(data), data, gamma=gamma, net_arch=[64, 64], seed=0)
    estimate = fqe.fit(2000).estimate()
    expected = -(1 - gamma**length) / (1 - gamma) if terminal else -1 / (1 - gamma)
    assert estimate == pytest.approx(expected, rel=0.05)
    per_state = fqe.estimate(per_state=True)
    assert per_state.shape == (200,) and np.allclose(per_state, expected, rtol=0.1)
    assert fqe.estimate(per_critic=True).shape == (2,)
    assert fqe.estimate(per_state=True, per_critic=True).shape == (2, 200)
    assert fqe.bellman_error() < 0.05


def test_fqe_normalized_estimate_uses_the_references():
    data = clock_dataset(n_episodes=20, length=5, terminal=False)
    fqe = FQE(clock_policy(data), data, gamma=0.9, **SMALL_FQE).fit(10)
    assert fqe.normalized_estimate() is None  # no reference returns
    referenced = OfflineDataset.from_arrays(**data.arrays(), metadata={**data.metadata, "random_return": -10.0,
                                                                       "expert_return": 0.0})
    fqe = FQE(clock_policy(referenced), referenced, gamma=0.9, **SMALL_FQE).fit(10)
    returned = fqe.estimate() * (1 - 0.9) * 5  # (1 − γ)·V̂ per step, times the episode length
    assert fqe.undiscounted_estimate() == pytest.approx(returned)
    assert fqe.normalized_estimate() == pytest.approx(100 * (returned + 10.0) / 10.0)


# --------------------------------------------------------------------------------------------------
# FQE on this package's models, and on others
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_fqe_leaves_the_model_and_the_random_streams_alone_and_repeats_itself(algo):
    model = make_model(algo)
    model.learn(20)
    before, rng_before = policy_state(model), th.get_rng_state()
    numpy_before = np.random.get_state()[1].copy()
    first = FQE(model, **SMALL_FQE).fit(30)
    assert states_equal(before, policy_state(model))
    assert th.equal(rng_before, th.get_rng_state()) and np.array_equal(numpy_before, np.random.get_state()[1])
    value = first.estimate()
    assert math.isfinite(value) and first.n_steps_fitted == 30
    assert FQE(model, **SMALL_FQE).fit(30).estimate() == value  # same seed, same estimate
    assert FQE(model, seed=1, **SMALL_FQE).fit(30).estimate() != value
    assert first.estimate(per_state=True).shape == (len(model.dataset.episode_starts()),)
    first.fit(5)
    assert first.n_steps_fitted == 35


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_precomputed_actions_are_the_ones_predict_executes(algo):
    """BEAR's "argmax_q" (its default) draws candidates per call: the action of each state alone, batched."""
    model = make_model(algo)
    model.learn(10)
    obs = model.dataset.observations[:12]
    actions = DeterministicPolicy(model, model.action_space)(obs)
    one_by_one = np.concatenate([model.predict(row[None], deterministic=True)[0] for row in obs])
    low, high = model.action_space.low, model.action_space.high
    np.testing.assert_allclose(actions, scale_actions(one_by_one.astype(np.float32), low, high), atol=1e-6)


@pytest.mark.parametrize("rule", ["classifier", "argmax_q"])
def test_candidate_rules_are_the_single_state_actions(rule):
    model = make_model(CBEAR, policy_kwargs=dict(test_action=rule, n_test_samples=4))
    model.learn(10)
    policy = DeterministicPolicy(model, model.action_space)
    assert policy.draws_candidates
    obs = model.dataset.observations[:40]
    expected = np.concatenate([model.predict(row[None], deterministic=True)[0] for row in obs]) / 2.0
    np.testing.assert_allclose(policy(obs), expected, atol=1e-6)


def test_fqe_works_for_an_sb3_model_with_predict():
    from stable_baselines3 import SAC

    data = pendulum_dataset()
    sac = SAC("MlpPolicy", gym.make("Pendulum-v1"), policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    fqe = FQE(sac, data, **SMALL_FQE)
    predicted = np.concatenate([sac.predict(row[None], deterministic=True)[0] for row in data.next_observations[:8]])
    np.testing.assert_allclose(fqe._next_actions[:8].numpy(), predicted / 2.0, atol=1e-6)
    assert math.isfinite(fqe.fit(10).estimate())
    # and the cheap estimators read SAC's critic (its Q-networks come as a tuple)
    assert td_error(sac, data) >= 0.0 and math.isfinite(initial_state_value(sac, data))


# --------------------------------------------------------------------------------------------------
# Held-out episodes
# --------------------------------------------------------------------------------------------------


def test_fqe_with_a_held_out_fraction_fits_on_train_and_reports_on_held_out():
    data = pendulum_dataset(n_episodes=10, steps=20)
    model = make_model(CBEAR, dataset=data)
    fqe = FQE(model, held_out_fraction=0.2, split_seed=3, **SMALL_FQE)
    train, held_out = split_episodes(data, 0.2, seed=3)
    assert np.array_equal(data.observations[fqe.fit_rows], train.observations)
    assert np.array_equal(data.observations[fqe.report_rows], held_out.observations)
    assert np.array_equal(data.observations[fqe.initial_rows], held_out.observations[held_out.episode_starts()])
    assert fqe.fit(10).estimate(per_state=True).shape == (2,)
    assert math.isfinite(fqe.bellman_error())


# --------------------------------------------------------------------------------------------------
# The cheap estimators
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS, ids=ALGO_IDS)
def test_cheap_estimators_are_the_critic_at_the_policy_action(algo):
    model = make_model(algo)
    model.learn(20)
    data = model.dataset
    policy = DeterministicPolicy(model, model.action_space)

    def q(obs, actions):
        with th.no_grad():
            normalized = model.policy.normalize_observation(th.as_tensor(obs))
            return model.policy.critic(normalized, th.as_tensor(actions)).mean(0).double().numpy()

    starts = data.episode_starts()
    np.testing.assert_allclose(initial_state_value(model, per_state=True),
                               q(data.observations[starts], policy(data.observations[starts])), rtol=1e-5)
    assert average_value(model) == pytest.approx(q(data.observations, policy(data.observations)).mean(), rel=1e-5)
    target = data.rewards + model.gamma * (1.0 - data.terminals) * q(data.next_observations,
                                                                      policy(data.next_observations))
    dataset_actions = scale_actions(data.actions, model.action_space.low, model.action_space.high)
    expected = (q(data.observations, dataset_actions) - target) ** 2
    np.testing.assert_allclose(td_error(model, per_state=True), expected, rtol=1e-4, atol=1e-6)
    assert td_error(model) == pytest.approx(expected.mean(), rel=1e-4)


def test_cheap_estimators_on_held_out_episodes_only():
    data = pendulum_dataset(n_episodes=10, steps=20)
    model = make_model(CBEAR, dataset=data)
    _, held_out = split_episodes(data, 0.3, seed=1)
    split = dict(held_out_fraction=0.3, split_seed=1)
    assert td_error(model, data, per_state=True, **split).shape == (len(held_out),)
    assert average_value(model, data, **split) == pytest.approx(average_value(model, held_out))
    assert initial_state_value(model, data, per_state=True, **split).shape == (3,)
    assert td_error(model, data, **split) == pytest.approx(td_error(model, held_out))


def test_cheap_estimators_need_the_models_critic():
    data = clock_dataset(n_episodes=3, length=4, terminal=True)
    with pytest.raises(TypeError, match="critic"):
        td_error(clock_policy(data), data)


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------


def test_estimators_refuse_a_dataset_of_other_spaces():
    model = make_model(CBEAR)
    other = clock_dataset(n_episodes=3, length=4, terminal=True)  # observations of width 2, Pendulum's are 3
    for estimator in (FQE, td_error, initial_state_value, average_value):
        with pytest.raises(SpaceMismatchError, match="observation"):
            estimator(model, other)


@pytest.mark.parametrize("steps, error", [(0, ValueError), (-5, ValueError), (1.5, ValueError), (True, TypeError),
                                          ("100", TypeError)])
def test_fqe_refuses_to_fit_no_steps(steps, error):
    data = clock_dataset(n_episodes=3, length=4, terminal=True)
    with pytest.raises(error, match="n_steps must be an integer >= 1"):
        FQE(clock_policy(data), data, **SMALL_FQE).fit(steps)


def test_fqe_refuses_models_that_do_not_act_deterministically():
    data = clock_dataset(n_episodes=3, length=4, terminal=True)
    with pytest.raises(TypeError, match="no predict"):
        FQE(object(), data)
    observation_space, action_space = data.infer_spaces()
    with pytest.raises(ValueError, match="does not act deterministically"):
        FQE(NoisyPolicy(observation_space, action_space), data)


def test_fqe_refuses_bad_settings_and_early_estimates():
    data = clock_dataset(n_episodes=3, length=4, terminal=True)
    policy = clock_policy(data)
    for kwargs in (dict(gamma=1.0), dict(learning_rate=0.0), dict(tau=1.5), dict(batch_size=0), dict(n_critics=0)):
        with pytest.raises(ValueError):
            FQE(policy, data, **kwargs)
    with pytest.raises(RuntimeError, match="before fit"):
        FQE(policy, data, **SMALL_FQE).estimate()
    with pytest.raises(ValueError, match="no dataset"):
        FQE(policy)


def test_a_loaded_model_needs_the_dataset_given(tmp_path):
    model = make_model(CBEAR)
    model.save(tmp_path / "model.zip")
    loaded = CBEAR.load(tmp_path / "model.zip", device="cpu")
    with pytest.raises(ValueError, match="pass the dataset"):
        FQE(loaded)
    assert math.isfinite(FQE(loaded, pendulum_dataset(), **SMALL_FQE).fit(5).estimate())


# --------------------------------------------------------------------------------------------------
# Divergence
# --------------------------------------------------------------------------------------------------


def test_fqe_divergence_is_reported_not_returned():
    data = clock_dataset(n_episodes=10, length=5, terminal=False)
    fqe = FQE(clock_policy(data), data, gamma=0.9, **SMALL_FQE).fit(5)
    with th.no_grad():  # values of 1000 return bounds: far outside what the rewards allow
        fqe.q.layers[-1].bias.fill_(1000.0)
    assert fqe.value_range == pytest.approx((-10.0, 0.0)) and fqe.divergence_bounds == pytest.approx((-15.0, 5.0))
    with pytest.raises(FQEDivergenceError, match=r"outside \[-15, 5\]"):
        fqe.estimate()
    assert fqe.diverged


def test_fqe_fit_stops_at_the_first_check_past_the_limit():
    data = clock_dataset(n_episodes=10, length=5, terminal=False)
    fqe = FQE(clock_policy(data), data, gamma=0.9, check_interval=4, **SMALL_FQE)
    with th.no_grad():
        fqe.q.layers[-1].bias.fill_(-1000.0)
    with pytest.raises(FQEDivergenceError, match="at gradient step 4 the batch means of its values reached"):
        fqe.fit(100)
    assert fqe.n_steps_fitted == 4 and fqe.diverged


def test_fqe_bootstrapping_from_its_own_extrapolation_at_a_high_rate_is_stopped():
    """A real divergence, not a planted one: the timeouts' next states lie outside the fitted ones, and Adam 1e-3 with
    τ = 0.05 feeds the extrapolation back into the targets (measured: minibatch means at -15 after 250 steps, -119
    after 1500; the value is -10)."""
    data = clock_dataset(n_episodes=200, length=5, terminal=False, wrap=False)
    fqe = FQE(clock_policy(data), data, gamma=0.9, net_arch=[64, 64], learning_rate=1e-3, seed=0)
    with pytest.raises(FQEDivergenceError, match="the batch means of its values reached"):
        fqe.fit(3000)
    assert fqe.diverged and fqe.n_steps_fitted < 3000


def test_fqe_nan_values_are_divergence():
    data = clock_dataset(n_episodes=10, length=5, terminal=False)
    fqe = FQE(clock_policy(data), data, gamma=0.9, **SMALL_FQE).fit(2)
    with th.no_grad():
        fqe.q.layers[0].weight.fill_(float("nan"))
    with pytest.raises(FQEDivergenceError, match="NaN"):
        fqe.estimate()


# --------------------------------------------------------------------------------------------------
# The callback
# --------------------------------------------------------------------------------------------------


def test_off_policy_eval_callback_logs_and_keeps_the_best_model(tmp_path):
    model = make_model(CBEAR, dataset=pendulum_dataset())
    writer = record_logs(model)
    callback = OffPolicyEvalCallback(eval_freq=10, fqe_steps=10, fqe_kwargs=SMALL_FQE,
                                     best_model_save_path=str(tmp_path / "best"))
    model.learn(30, callback=callback, log_interval=10)
    assert [entry["step"] for entry in callback.history] == [10, 20, 30]
    for key in ("offline/fqe", "offline/td_error", "offline/initial_state_value", "offline/average_value",
                "offline/fqe_diverged"):
        assert len(writer.series(key)) == 3, key
    assert "offline/fqe_normalized" not in callback.last_values  # the tiny dataset has no reference returns
    fqe_values = writer.series("offline/fqe")
    assert callback.best_value == fqe_values.max() and callback.best_step == 10 * (int(fqe_values.argmax()) + 1)
    assert os.path.isfile(tmp_path / "best" / "best_model.zip")


def test_off_policy_eval_callback_keeps_the_lowest_td_error_and_logs_normalized_fqe(tmp_path):
    data = load_dataset(default_dataset_path())
    small = split_episodes(data, fraction=0.02, seed=0)[1]  # 10 episodes, with the reference returns
    model = make_model(CBEAR, dataset=small)
    callback = OffPolicyEvalCallback(eval_freq=5, metrics=("td_error", "fqe"), best_metric="td_error", fqe_steps=5,
                                     fqe_kwargs=SMALL_FQE)
    model.learn(15, callback=callback)
    errors = [entry["value"] for entry in callback.history]
    assert callback.best_value == min(errors)
    assert math.isfinite(callback.last_values["offline/fqe_normalized"])


def test_off_policy_eval_callback_reports_divergence_as_nan(monkeypatch):
    def diverge(self, n_steps):
        raise FQEDivergenceError("FQE diverged: a stand-in")

    monkeypatch.setattr(FQE, "fit", diverge)
    model = make_model(CBEAR)
    callback = OffPolicyEvalCallback(eval_freq=5, metrics=("fqe",), fqe_steps=5, fqe_kwargs=SMALL_FQE)
    with pytest.warns(UserWarning, match="FQE diverged"):
        model.learn(10, callback=callback)
    assert all(math.isnan(entry["value"]) and entry["fqe_diverged"] == 1.0 for entry in callback.history)
    assert callback.best_value is None


def test_off_policy_eval_callback_does_not_change_training():
    plain = make_model(CBEAR, seed=3)
    plain.learn(20)
    monitored = make_model(CBEAR, seed=3)
    monitored.learn(20, callback=OffPolicyEvalCallback(eval_freq=7, fqe_steps=5, fqe_kwargs=SMALL_FQE))
    assert states_equal(policy_state(plain), policy_state(monitored))


def test_off_policy_eval_callback_refuses_unknown_metrics():
    with pytest.raises(ValueError, match="metrics"):
        OffPolicyEvalCallback(metrics=("fqe", "returns"))
    with pytest.raises(ValueError, match="best_metric"):
        OffPolicyEvalCallback(metrics=("td_error",))
    with pytest.raises(ValueError, match="fqe_steps"):
        OffPolicyEvalCallback(fqe_steps=0)


def test_the_package_exports_the_estimators():
    for name in ("FQE", "FQEDivergenceError", "OffPolicyEvalCallback", "split_episodes"):
        assert name in sb3_cbear.__all__ and getattr(sb3_cbear, name) is not None


# --------------------------------------------------------------------------------------------------
# Ranking policies by FQE
# --------------------------------------------------------------------------------------------------

#: the policies' networks: small, so that 3000 CBEAR steps take seconds
RANKING_POLICY_KWARGS = dict(net_arch=[64, 64], classifier_net_arch=[64, 64, 32])


def true_return(model, n_episodes: int = 10) -> float:
    """Mean return over ``n_episodes`` episodes of Pendulum, from the same seeded starts for every model."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=123)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes)
    return float(mean)


def trained_copies(steps: list[int], dataset: OfflineDataset, tmp_path) -> dict[int, CBEAR]:
    """One CBEAR model, saved after each of ``steps`` gradient steps and loaded back: the policies a straight run of
    each length gives (``learn → save → load → learn`` equals a straight run)."""
    model = CBEAR("MlpPolicy", dataset=dataset, seed=0, device="cpu", policy_kwargs=RANKING_POLICY_KWARGS)
    copies, done = {}, 0
    for target in steps:
        model.learn(target - done, reset_num_timesteps=done == 0)
        done = target
        model.save(tmp_path / f"cbear_{target}.zip")
        copies[target] = CBEAR.load(tmp_path / f"cbear_{target}.zip", device="cpu")
    return copies


def test_fqe_ranks_a_trained_policy_above_an_untrained_one(tmp_path):
    """The default run's ranking check: 1 and 400 gradient steps, small FQE networks (the slow test below ranks four
    policies with FQE's defaults)."""
    data = load_dataset(default_dataset_path())
    models = trained_copies([1, 400], data, tmp_path)
    returns = {steps: true_return(model, n_episodes=5) for steps, model in models.items()}
    estimates = {steps: FQE(model, data, net_arch=[64, 64]).fit(1500).estimate() for steps, model in models.items()}
    assert returns[400] > returns[1] + 300  # the premise: training helped
    assert estimates[400] > estimates[1], (returns, estimates)


@pytest.mark.slow
def test_fqe_ranks_four_pendulum_policies_by_their_true_returns(tmp_path):
    """The acceptance check: FQE's defaults, 3000 steps each, on CBEAR policies trained 1, 100, 400 and 3000 steps:
    Spearman's ρ between the estimates and the true returns ≥ 0.8 (one swap of neighbours at most)."""
    data = load_dataset(default_dataset_path())
    steps = [1, 100, 400, 3000]
    models = trained_copies(steps, data, tmp_path)
    returns = [true_return(models[n]) for n in steps]
    estimates = [FQE(models[n], data).fit(3000).estimate() for n in steps]
    rho = spearmanr(returns, estimates).statistic
    print(f"true returns {np.round(returns, 1)}, FQE estimates {np.round(estimates, 1)}, Spearman {rho:.2f}")
    assert rho >= 0.8, (returns, estimates)
