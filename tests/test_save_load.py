"""Save and load, with Stable-Baselines3's own checks (its tests/test_save_load.py), for every algorithm."""

from __future__ import annotations

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from sb3_cbear.bear import BEARPolicy
from sb3_cbear.cbear import CBEARPolicy
from sb3_cbear.hybrid import HybridBEARPolicy
from tests.algo_fixtures import (
    ALGO_IDS,
    ALGOS,
    make_model,
    optimizer_tensors,
    pendulum_dataset,
    policy_state,
    states_equal,
)
from tests.data_fixtures import PENDULUM_ID

POLICIES = {CBEAR: CBEARPolicy, BEAR: BEARPolicy, HybridBEAR: HybridBEARPolicy}
EXPECTED_OPTIMIZERS = {
    CBEAR: {"policy.actor.optimizer", "policy.critic.optimizer", "policy.classifier.optimizer"},
    BEAR: {"policy.actor.optimizer", "policy.critic.optimizer", "policy.vae.optimizer", "alpha_optimizer"},
    HybridBEAR: {
        "policy.actor.optimizer",
        "policy.critic.optimizer",
        "policy.classifier.optimizer",
        "policy.vae.optimizer",
    },
}


def _raw_observations(n: int = 8) -> np.ndarray:
    """Raw (unnormalized) Pendulum observations from the env itself."""
    env = gym.make(PENDULUM_ID)
    obs, _ = env.reset(seed=3)
    rows = [obs]
    for _ in range(n - 1):
        obs, *_ = env.step(env.action_space.sample())
        rows.append(obs)
    return np.asarray(rows, np.float32)


def _extra(algo) -> dict:
    # BEAR: a fast dual step so log alpha visibly leaves 0 within a few steps; warm-up short so Q enters.
    return dict(alpha_learning_rate=0.05, warmup_steps=5) if algo is BEAR else {}


@pytest.fixture(scope="module", params=ALGOS, ids=ALGO_IDS)
def trained(request, tmp_path_factory):
    """A model trained 30 steps on the tiny dataset (with an env), saved once; shared by the tests below."""
    algo = request.param
    env = gym.make(PENDULUM_ID)
    model = make_model(algo, env, **_extra(algo))
    model.learn(30)
    path = tmp_path_factory.mktemp(algo.__name__) / "model.zip"
    model.save(path)
    return algo, model, path


def test_parameter_names_and_bad_names(trained):
    algo, model, _ = trained
    params = model.get_parameters()
    assert set(params) == {"policy", *EXPECTED_OPTIMIZERS[algo]}
    bad = dict(params)
    bad["not_a_module"] = params["policy"]
    with pytest.raises(ValueError, match="invalid object name"):
        model.set_parameters(bad, exact_match=True)
    missing = {k: v for k, v in params.items() if k != "policy.critic.optimizer"}
    with pytest.raises(ValueError, match="do not match"):
        model.set_parameters(missing, exact_match=True)
    # A wrongly named weight inside the policy is refused too (strict load_state_dict).
    wrong_key = dict(params)
    wrong_key["policy"] = {**params["policy"], "actor.not_a_weight": th.zeros(1)}
    with pytest.raises(RuntimeError):
        model.set_parameters(wrong_key, exact_match=True)


def test_every_optimizer_restored(trained):
    algo, model, path = trained
    loaded = algo.load(path)
    original = model.get_parameters()
    for name in EXPECTED_OPTIMIZERS[algo]:
        source = {"alpha_optimizer": lambda m: m.alpha_optimizer}.get(name)
        get = source or (lambda m, n=name: m.policy.optimizers()[n])
        mine, theirs = optimizer_tensors(get(model)), optimizer_tensors(get(loaded))
        assert len(mine) > 0, f"{name} has no state: was it ever stepped?"
        assert len(mine) == len(theirs) and all(th.equal(a, b) for a, b in zip(mine, theirs, strict=True)), name
        assert get(loaded).param_groups[0]["lr"] == pytest.approx(get(model).param_groups[0]["lr"]), name
        # The restored optimizer drives the loaded model's own parameters.
        assert original[name]["param_groups"][0]["params"] == get(loaded).state_dict()["param_groups"][0]["params"]
    owned = {id(p) for p in loaded.policy.actor.parameters()}
    assert {id(p) for g in loaded.policy.actor.optimizer.param_groups for p in g["params"]} == owned


def test_parameters_changed_then_restored(trained):
    algo, model, path = trained
    reference = policy_state(model)
    with th.no_grad():
        for param in model.policy.parameters():
            param.add_(1.0)
    assert not states_equal(policy_state(model), reference)
    model.set_parameters(path, exact_match=True)
    assert states_equal(policy_state(model), reference)


def test_identical_predictions_after_load_on_raw_env(trained):
    algo, model, path = trained
    obs = _raw_observations()
    before, _ = model.predict(obs, deterministic=True)
    loaded = algo.load(path)  # no env, no dataset: everything needed is in the zip
    after, _ = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(before, after)
    # The dataset's z-score statistics travel inside the zip (paper §5.1).
    assert not th.all(model.policy.obs_mean == 0)
    assert not th.all(model.policy.obs_std == 1)
    assert th.equal(loaded.policy.obs_mean, model.policy.obs_mean)
    assert th.equal(loaded.policy.obs_std, model.policy.obs_std)
    expected_mean, expected_std = pendulum_dataset().observation_mean_std()
    np.testing.assert_allclose(loaded.policy.obs_mean.numpy(), expected_mean, rtol=1e-6)
    np.testing.assert_allclose(loaded.policy.obs_std.numpy(), expected_std, rtol=1e-6)
    # predict really normalizes: the same actor on raw observations gives different actions.
    with th.no_grad():
        raw = th.tanh(loaded.policy.actor._mean_log_std(th.as_tensor(obs))[0]).numpy()
    assert not np.allclose(raw, loaded.policy.scale_action(after), atol=1e-4)


def test_learn_after_load_continues(trained):
    algo, model, path = trained
    env = gym.make(PENDULUM_ID)
    loaded = algo.load(path, env=env, dataset=pendulum_dataset())
    assert loaded.num_timesteps == 30
    mean_before = loaded.policy.obs_mean.clone()
    weights_before = policy_state(loaded)
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.num_timesteps == 40
    assert loaded._n_updates == 40
    assert not states_equal(policy_state(loaded), weights_before)
    # The normalization of a loaded model is kept, not refitted, and the buffer uses that same one.
    assert th.equal(loaded.policy.obs_mean, mean_before)
    np.testing.assert_array_equal(loaded.replay_buffer.obs_mean, mean_before.numpy())


def test_load_without_dataset_then_give_one(trained):
    algo, _, path = trained
    loaded = algo.load(path)
    with pytest.raises(ValueError, match="load_dataset"):
        loaded.learn(5)
    loaded.load_dataset(pendulum_dataset())
    loaded.learn(5)
    assert loaded.num_timesteps == 5


def test_policy_saved_alone(trained, tmp_path):
    algo, model, _ = trained
    path = tmp_path / "policy.pth"
    model.policy.save(path)
    policy = POLICIES[algo].load(path)
    assert type(policy) is POLICIES[algo]
    assert th.equal(policy.obs_mean, model.policy.obs_mean)
    obs = _raw_observations()
    np.testing.assert_array_equal(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert states_equal(policy_state(model), {k: v for k, v in policy.state_dict().items()})


def test_policy_file_of_the_flagged_policy_class_loads(trained, tmp_path):
    """Policy files written when one policy class built the classifier and the VAE behind ``use_classifier`` /
    ``use_vae`` load into today's per-algorithm classes when the flags name that class's networks, and are refused,
    naming the key, when they do not."""
    algo, model, _ = trained
    path = tmp_path / "policy.pth"
    model.policy.save(path)
    saved = th.load(path, weights_only=True)
    networks = POLICIES[algo].constraint_networks
    saved["data"].update(use_classifier="classifier" in networks, use_vae="vae" in networks)
    th.save(saved, tmp_path / "flagged.pth")
    policy = POLICIES[algo].load(tmp_path / "flagged.pth")
    assert states_equal(policy_state(model), {k: v for k, v in policy.state_dict().items()})
    saved["data"]["use_vae"] = "vae" not in networks
    th.save(saved, tmp_path / "wrong.pth")
    expected = r"wrong.pth: key 'data.use_vae' is (True|False), but \w+Policy (builds|has no) the vae"
    with pytest.raises(ValueError, match=expected):
        POLICIES[algo].load(tmp_path / "wrong.pth")


def test_dataset_not_in_zip(tmp_path):
    small = make_model(CBEAR, None, dataset=pendulum_dataset(2, 50))
    big = make_model(CBEAR, None, dataset=pendulum_dataset(40, 500))  # 20 000 rows, ~1.3 MB of float32
    for model in (small, big):
        model.learn(1)  # builds the replay buffer and the neighbor index
    small.save(tmp_path / "small.zip")
    big.save(tmp_path / "big.zip")
    small_size, big_size = (tmp_path / "small.zip").stat().st_size, (tmp_path / "big.zip").stat().st_size
    assert big_size < 200_000, big_size
    assert abs(big_size - small_size) < 5_000, (small_size, big_size)
    with zipfile.ZipFile(tmp_path / "big.zip") as archive:
        data = json.loads(archive.read("data"))
    for key in ("dataset", "replay_buffer", "neighbor_index", "classifier_constraint", "actor", "critic"):
        assert key not in data, key


def test_bear_log_alpha_restored(tmp_path):
    model = make_model(BEAR, None, alpha_learning_rate=0.05, warmup_steps=5)
    model.learn(20)
    assert abs(model.log_alpha.item()) > 1e-3, "log alpha never moved: the check below would be vacuous"
    model.save(tmp_path / "bear.zip")
    loaded = BEAR.load(tmp_path / "bear.zip", dataset=pendulum_dataset())
    assert th.equal(loaded.log_alpha, model.log_alpha)
    # The multiplier the loaded model trains and uses is that restored tensor (not a fresh one at 0).
    assert loaded.mmd_constraint.log_alpha is loaded.log_alpha
    assert loaded.alpha_optimizer.param_groups[0]["params"][0] is loaded.log_alpha
    loaded.learn(1, reset_num_timesteps=False)
    assert not th.equal(loaded.log_alpha, model.log_alpha)  # it keeps being optimized


def test_loaded_model_keeps_the_datasets_reference_returns(tmp_path):
    # The dataset is not saved, but its random/expert returns are, so a loaded model still gets a normalized score.
    data = pendulum_dataset()
    data.metadata.update(random_return=-1200.0, expert_return=-150.0)
    model = make_model(CBEAR, None, dataset=data)
    model.learn(5)
    model.save(tmp_path / "m.zip")
    loaded = CBEAR.load(tmp_path / "m.zip")
    assert loaded.dataset is None
    assert tuple(loaded.dataset_reference_returns) == (-1200.0, -150.0)
    from sb3_cbear.common.evaluation import model_normalized_score

    assert model_normalized_score(loaded, -675.0) == pytest.approx(50.0)
