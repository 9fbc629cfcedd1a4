"""Reproducibility: the same seed gives identical parameters and losses; another seed gives different ones."""

from __future__ import annotations

import numpy as np
import pytest

from sb3_cbear import BEAR, CBEAR, HybridBEAR
from tests.algo_fixtures import (
    make_model,
    policy_state,
    record_logs,
    states_equal,
)

CASES = [
    (CBEAR, dict(pairing="neighbor")),
    (BEAR, dict(warmup_steps=50)),  # both phases of BEAR's actor within the 100 steps
    (HybridBEAR, dict(pairing="policy")),
]
CASE_IDS = ["CBEAR-neighbor", "BEAR", "HybridBEAR-policy"]


def _run(algo, extra, seed):
    model = make_model(algo, None, seed=seed, **extra)
    writer = record_logs(model)
    model.learn(100, log_interval=25)
    losses = {k: writer.series(k) for k in writer.dumps[-1] if k.startswith("train/")}
    return model, losses


@pytest.mark.parametrize("algo,extra", CASES, ids=CASE_IDS)
def test_same_seed_same_run_other_seed_other_run(algo, extra):
    first, first_losses = _run(algo, extra, seed=3)
    second, second_losses = _run(algo, extra, seed=3)
    assert states_equal(policy_state(first), policy_state(second))
    for name, optimizer in first.policy.optimizers().items():
        other = second.policy.optimizers()[name]
        state, other_state = optimizer.state_dict()["state"], other.state_dict()["state"]
        assert all(np.array_equal(state[i]["exp_avg"].numpy(), other_state[i]["exp_avg"].numpy()) for i in state), name
    assert first_losses.keys() == second_losses.keys() and len(first_losses) >= 4
    for key in first_losses:
        assert len(first_losses[key]) == 4
        np.testing.assert_array_equal(first_losses[key], second_losses[key], err_msg=key)
    if algo is BEAR:
        assert first.log_alpha.item() == second.log_alpha.item()

    third, third_losses = _run(algo, extra, seed=4)
    third_state, first_state = policy_state(third), policy_state(first)
    differing = [k for k in first_state if "obs_" not in k and not np.array_equal(first_state[k], third_state[k])]
    weights = [k for k in first_state if "obs_" not in k]
    assert differing == weights, "another seed left some weights identical"
    assert not np.array_equal(first_losses["train/critic_loss"], third_losses["train/critic_loss"])
    assert not np.array_equal(first_losses["train/actor_loss"], third_losses["train/actor_loss"])
