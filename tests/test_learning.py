"""It learns: on a tiny dataset where one side of the action range is always better, CBEAR's classifier learns the
ordering and the policy moves to the better side; BEAR's MMD to the data falls during its warm-up.

The data: 16 distinct states (so that ε-neighbors exist: identical states), 512 rows, 1-D actions uniform in
[-1, 1], terminal every step (so Q = r exactly), and reward r = a·side(s) with side(s) = ±1 by state: in every state
the actions on one side are better, and which side depends on the state (so a constant classifier or policy
cannot pass). Reward linear in a (not a step) so that every pair of distinct actions has a strict Q ordering.
"""

from __future__ import annotations

import numpy as np
import torch as th

from sb3_cbear import BEAR, CBEAR, OfflineDataset
from tests.algo_fixtures import record_logs

SMALL = dict(net_arch=[32, 32], classifier_net_arch=[32, 32, 16], vae_net_arch=[32, 32])


def _better_side_dataset(n: int = 512, n_states: int = 16, seed: int = 0) -> tuple[OfflineDataset, np.ndarray]:
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n_states, 3)).astype(np.float32)
    states[:, 0] = np.where(np.arange(n_states) % 2 == 0, 1.0, -1.0) * (0.5 + np.abs(states[:, 0]))
    obs = states[rng.integers(n_states, size=n)]
    actions = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    side = np.sign(obs[:, 0]).astype(np.float32)
    dataset = OfflineDataset.from_arrays(
        obs,
        actions,
        actions[:, 0] * side,
        np.ones(n, bool),
        next_observations=rng.normal(size=(n, 3)).astype(np.float32),
        source="better-side",
    )
    return dataset, side


def _probe_accuracy(model, dataset: OfflineDataset, side: np.ndarray, n_pairs: int = 2000) -> float:
    """How often C(s, a1, a2) > 0.5 exactly when a1 is the better action, on random same-state pairs of the data."""
    rng = np.random.default_rng(123)
    buffer = model.ensure_replay_buffer()
    first = rng.integers(len(dataset), size=n_pairs)
    second = rng.integers(len(dataset), size=n_pairs)
    obs = th.as_tensor(buffer.observations[first, 0])
    a1 = th.as_tensor(buffer.actions[first, 0])
    a2 = th.as_tensor(buffer.actions[second, 0])  # any data action as the partner, scored at the first state
    better = (a1[:, 0] - a2[:, 0]).numpy() * side[first] > 0
    with th.no_grad():
        predicted = (model.policy.classifier.prob(obs, a1, a2) > 0.5).numpy()
    return float((predicted == better).mean())


def test_cbear_classifier_learns_the_ordering_and_the_policy_follows():
    dataset, side = _better_side_dataset()
    # Eq. 7 alone (q_weight = 0), so the policy can only move through the classifier.
    model = CBEAR(
        "MlpPolicy",
        None,
        dataset=dataset,
        batch_size=64,
        learning_rate=3e-3,
        actor_objective="eq7",
        q_weight=0.0,
        seed=0,
        policy_kwargs=SMALL,
    )
    writer = record_logs(model)
    toward_better_before = float((model.predict(dataset.observations, deterministic=True)[0][:, 0] * side).mean())
    probe_before = _probe_accuracy(model, dataset, side)
    model.learn(300, log_interval=50)
    accuracy = writer.series("train/classifier_accuracy")
    pair_rate = writer.series("train/neighbor_pair_rate")
    probe_after = _probe_accuracy(model, dataset, side)
    toward_better_after = float((model.predict(dataset.observations, deterministic=True)[0][:, 0] * side).mean())

    assert np.all(pair_rate == 1.0)  # every state has ε-neighbors here: the pairs are the paper's neighbor pairs
    assert probe_before < 0.8, probe_before  # an untrained classifier does not know the state-dependent ordering
    assert accuracy[-1] > 0.9, accuracy
    assert probe_after > 0.9, probe_after
    assert abs(toward_better_before) < 0.3, toward_better_before
    assert toward_better_after > 0.6, (toward_better_before, toward_better_after)


def test_bear_mmd_falls_during_warmup():
    dataset, _ = _better_side_dataset()
    model = BEAR(
        "MlpPolicy",
        None,
        dataset=dataset,
        batch_size=64,
        learning_rate=3e-3,
        actor_learning_rate=1e-3,
        warmup_steps=10**6,  # the whole run is warm-up: the actor minimizes α·MMD only
        seed=0,
        policy_kwargs=SMALL,
    )
    writer = record_logs(model)
    model.learn(300, log_interval=50)
    mmd = writer.series("train/mmd")
    assert len(mmd) == 6
    assert mmd[-1] < 0.75 * mmd[0], mmd
    assert mmd[-2:].mean() < mmd[:2].mean(), mmd
