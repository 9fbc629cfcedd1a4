"""The classifier tells good actions from bad ones inside the data, and the default CBEAR follows it.

A tiny two-behaviour dataset: every state s ~ U[-1, 1]² is visited by a good behaviour, a = 0.5 + 0.3·s₀, and a bad
one, a = −0.5 + 0.3·s₀ (each ± N(0, 0.05²)), half the rows each; one-step episodes with r = 1 − (a − a_good(s))².
Behaviour cloning of all of it ends between the two; the default CBEAR (classifier-filtered cloning on "knn" pairs)
must rank the good behaviour's actions above the bad one's and end near the good actions. With the classifier's
weight λ set to 0 (plain cloning) the policy ends in the middle: the test can fail, and it is the classifier that
moves the policy.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch as th

from sb3_cbear import CBEAR, OfflineDataset

STEPS = 500


def good(s: np.ndarray) -> np.ndarray:
    return 0.5 + 0.3 * s[:, :1]


def bad(s: np.ndarray) -> np.ndarray:
    return -0.5 + 0.3 * s[:, :1]


def two_behaviour_dataset(n: int = 2000, seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    states = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    is_good = rng.random(n) < 0.5
    actions = np.where(is_good[:, None], good(states), bad(states)) + 0.05 * rng.standard_normal((n, 1))
    actions = np.clip(actions, -1, 1).astype(np.float32)
    rewards = (1.0 - (actions - good(states))[:, 0] ** 2).astype(np.float32)
    next_states = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    return OfflineDataset.from_arrays(states, actions, rewards, np.ones(n, bool), next_observations=next_states,
                                      source="two-behaviours")


@functools.lru_cache(maxsize=2)
def _trained(quality_weight: float) -> dict[str, float]:
    model = CBEAR("MlpPolicy", None, dataset=two_behaviour_dataset(), seed=0, device="cpu", batch_size=64,
                  quality_weight=quality_weight, policy_kwargs=dict(net_arch=[32, 32], classifier_net_arch=[32, 32, 16]))
    model.learn(STEPS)
    states = np.random.default_rng(1).uniform(-1, 1, (500, 2)).astype(np.float32)
    actions = model.predict(states, deterministic=True)[0]
    with th.no_grad():
        obs = model.policy.normalize_observation(th.as_tensor(states))
        verdict = model.policy.classifier.prob(obs, th.as_tensor(good(states)), th.as_tensor(bad(states))).numpy()
    return {"ranks_good_first": float(np.mean(verdict > 0.5)),
            "to_good": float(np.abs(actions - good(states)).mean()),
            "to_bad": float(np.abs(actions - bad(states)).mean())}


def test_the_classifier_ranks_the_good_behaviours_actions_above_the_bad_ones():
    assert _trained(1.0)["ranks_good_first"] >= 0.9


def test_the_default_cbear_ends_nearer_the_good_actions_than_behaviour_cloning():
    default, cloning = _trained(1.0), _trained(0.0)
    assert default["to_good"] < 0.5 * default["to_bad"], default
    assert default["to_good"] < 0.5 * cloning["to_good"], (default, cloning)


@pytest.mark.parametrize("quality_weight", [0.0])
def test_without_the_classifiers_weight_the_policy_ends_between_the_behaviours(quality_weight):
    cloning = _trained(quality_weight)
    assert cloning["to_good"] > 0.5 * cloning["to_bad"], cloning
