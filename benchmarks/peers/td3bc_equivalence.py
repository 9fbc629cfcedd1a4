"""Is CBEAR's TD3+BC form the same algorithm as d3rlpy's TD3+BC, step for step? (issue 13's gap on HalfCheetah)

CBEAR with ``TD3BC_FORM`` below (the "td3" backbone: TD3's smoothed target from a Polyak-averaged actor, Q1-only
actor term divided by mean |Q| with α = 2.5, delay 2, deterministic actor cloned by squared error, no σ fit, no entropy
term; λ = 0, so every cloning weight is 1; no clipping) should be Fujimoto & Gu's TD3+BC. This script checks that
from identical weights on identical minibatches:

1. ``--side ours`` (the package's venv): builds that CBEAR on the dataset, writes its initial actor and critic weights,
   its z-score statistics and ``--steps`` minibatches of raw dataset rows, runs those steps and writes the losses and
   final weights;
2. ``--side d3rlpy`` (``benchmarks/.peer-venv``): builds d3rlpy's ``TD3PlusBCConfig`` with the same z-score
   (eps 0), copies the weights in, runs the same rows through ``algo.update`` and prints, per network, the largest
   difference of the final weights relative to their scale, and the losses side by side.

The target smoothing noise is 0 on both sides (its draws cannot be matched: ours is set on the built model's backbone,
TD3's σ = 0.2 being a constant of the "td3" backbone, not a constructor argument); everything else is the algorithms'
arithmetic. Run both, from the repository root, with
``python -m benchmarks.peers.td3bc_equivalence --dataset ../shared/datasets/halfcheetah-medium.hdf5``
(the ours side then starts the peer side in ``benchmarks/.peer-venv``: ``python -m benchmarks.peers.make_venv``).
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

# CBEAR's keywords for TD3+BC (Fujimoto & Gu 2021): the differences left are the networks' code, not the algorithm.
TD3BC_FORM = dict(
    backbone="td3", quality_weight=0.0, actor_max_grad_norm=None, critic_max_grad_norm=None,
    pairing="policy",  # λ = 0: the classifier's verdicts are unused, so skip the k-NN index it would pair from
)
PEER_PYTHON = Path(__file__).resolve().parents[1] / ".peer-venv" / "bin" / "python"


def ours(a: argparse.Namespace) -> None:
    import gymnasium as gym
    import torch as th

    from sb3_cbear import CBEAR
    from sb3_cbear.data import load_dataset

    th.set_num_threads(1)
    data = load_dataset(a.dataset)
    env = gym.make(str(data.metadata["env_id"]))
    model = CBEAR("MlpPolicy", env, dataset=data, seed=a.seed, **TD3BC_FORM)
    model._backbone.target_noise = 0.0  # TD3's σ, a constant of the backbone: 0 on both sides (see the docstring)
    buffer = model.ensure_replay_buffer()
    rng = np.random.default_rng(a.seed)
    batches = [th.as_tensor(rng.integers(0, buffer.buffer_size, 256)) for _ in range(a.steps)]
    rows = [b.numpy() for b in batches]
    policy = model.policy
    dump = {
        "obs_mean": policy.obs_mean.numpy().copy(), "obs_std": policy.obs_std.numpy().copy(),
        "initial": _weights(policy), "rows": rows,
        "raw": {k: getattr(data, k) for k in ("observations", "actions", "rewards", "next_observations", "terminals")},
    }
    losses = []
    queue = iter(batches)
    model._minibatch_indices = lambda _buffer, _size: next(queue)  # the same rows as the peer side, in order
    original_step = model._train_step

    def step(batch, indices):
        stats = original_step(batch, indices)
        # the delayed steps (every second one) have no actor loss, as d3rlpy's metrics of those steps
        losses.append({k: float(stats[k]) if k in stats else float("nan") for k in ("critic_loss", "actor_loss")})
        return stats

    model._train_step = step
    model.train(a.steps, 256)
    dump["final"], dump["losses"] = _weights(policy), losses
    th.save(dump, a.dump)


def _weights(policy) -> dict[str, np.ndarray]:
    """The actor's mean path and both critics as numpy arrays, in d3rlpy's (out, in) layout."""
    out = {}
    trunk = [m for m in policy.actor.trunk if hasattr(m, "weight")]
    for i, layer in enumerate(trunk):
        out[f"actor.{i}.weight"] = layer.weight.detach().numpy().copy()
        out[f"actor.{i}.bias"] = layer.bias.detach().numpy().copy()
    action_dim = policy.actor.action_dim
    out["actor.head.weight"] = policy.actor.head.weight.detach()[:action_dim].numpy().copy()
    out["actor.head.bias"] = policy.actor.head.bias.detach()[:action_dim].numpy().copy()
    for i, layer in enumerate(policy.critic.layers):
        for member in range(layer.n_members):
            out[f"critic{member}.{i}.weight"] = layer.weight.detach()[member].T.numpy().copy()
            out[f"critic{member}.{i}.bias"] = layer.bias.detach()[member, 0].numpy().copy()
    return out


def peer(a: argparse.Namespace) -> None:
    import d3rlpy
    import torch
    from d3rlpy.dataset import TransitionMiniBatch
    from d3rlpy.models.encoders import VectorEncoderFactory

    torch.set_num_threads(1)
    dump = torch.load(a.dump, weights_only=False)
    raw = dump["raw"]
    obs_dim, action_dim = raw["observations"].shape[1], raw["actions"].shape[1]
    scaler = d3rlpy.preprocessing.StandardObservationScaler(mean=dump["obs_mean"], std=dump["obs_std"], eps=0.0)
    cfg = d3rlpy.algos.TD3PlusBCConfig(
        batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4, target_smoothing_sigma=0.0,
        target_smoothing_clip=0.5, alpha=2.5, update_actor_interval=2, observation_scaler=scaler,
        actor_encoder_factory=VectorEncoderFactory([256, 256]), critic_encoder_factory=VectorEncoderFactory([256, 256]),
    )
    algo = cfg.create()
    algo.create_impl((obs_dim,), action_dim)
    modules = algo.impl.modules
    _load(modules.policy, modules.q_funcs, dump["initial"])
    modules.targ_policy.load_state_dict(modules.policy.state_dict())
    modules.targ_q_funcs.load_state_dict(modules.q_funcs.state_dict())
    losses = []
    for rows in dump["rows"]:
        batch = TransitionMiniBatch(
            observations=raw["observations"][rows], actions=raw["actions"][rows],
            rewards=raw["rewards"][rows].reshape(-1, 1).astype(np.float32),
            next_observations=raw["next_observations"][rows], next_actions=raw["actions"][rows],
            terminals=raw["terminals"][rows].reshape(-1, 1).astype(np.float32),
            intervals=np.ones((len(rows), 1), np.float32), transitions=[],
        )
        metrics = algo.update(batch)
        losses.append(metrics)
    final = _dump_d3rlpy(modules.policy, modules.q_funcs)
    print(f"# {a.steps} steps from identical weights on identical rows, {a.dataset}; d3rlpy {d3rlpy.__version__}, torch "
          f"{torch.__version__}, {platform.platform()} | {platform.processor() or platform.machine()}")
    print(f"{'tensor':22s} {'max|Δ| / max|w|':>16s} {'moved / max|w|':>16s}")
    for key, ours_final in dump["final"].items():
        scale = np.abs(ours_final).max()
        diff = np.abs(final[key] - ours_final).max() / scale
        moved = np.abs(ours_final - dump["initial"][key]).max() / scale
        print(f"{key:22s} {diff:16.2e} {moved:16.2e}")
    print("step  critic(ours)  critic(d3rlpy)  actor(ours)  actor(d3rlpy)")
    for i, (o, p) in enumerate(zip(dump["losses"], losses, strict=True)):
        if i % max(1, len(losses) // 10) == 0 or i == len(losses) - 1:
            print(f"{i:4d}  {o['critic_loss']:12.5f}  {p['critic_loss']:14.5f}  {o['actor_loss']:11.5f}  "
                  f"{p.get('actor_loss', float('nan')):13.5f}")


def _linears(module):
    import torch
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def _load(policy, q_funcs, weights) -> None:
    import torch
    with torch.no_grad():
        layers = _linears(policy)
        names = [f"actor.{i}" for i in range(len(layers) - 1)] + ["actor.head"]
        for layer, name in zip(layers, names, strict=True):
            layer.weight.copy_(torch.as_tensor(weights[f"{name}.weight"]))
            layer.bias.copy_(torch.as_tensor(weights[f"{name}.bias"]))
        for member, q in enumerate(q_funcs):
            for i, layer in enumerate(_linears(q)):
                layer.weight.copy_(torch.as_tensor(weights[f"critic{member}.{i}.weight"]))
                layer.bias.copy_(torch.as_tensor(weights[f"critic{member}.{i}.bias"]))


def _dump_d3rlpy(policy, q_funcs) -> dict[str, np.ndarray]:
    out = {}
    layers = _linears(policy)
    names = [f"actor.{i}" for i in range(len(layers) - 1)] + ["actor.head"]
    for layer, name in zip(layers, names, strict=True):
        out[f"{name}.weight"], out[f"{name}.bias"] = layer.weight.detach().numpy(), layer.bias.detach().numpy()
    for member, q in enumerate(q_funcs):
        for i, layer in enumerate(_linears(q)):
            out[f"critic{member}.{i}.weight"] = layer.weight.detach().numpy()
            out[f"critic{member}.{i}.bias"] = layer.bias.detach().numpy()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True, help="D4RL-layout HDF5")
    ap.add_argument("--steps", type=int, default=200, help="gradient steps compared")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dump", default="/tmp/td3bc_equivalence.pt", help="the file the two sides exchange")
    ap.add_argument("--side", choices=["both", "ours", "d3rlpy"], default="both")
    a = ap.parse_args()
    if a.side in ("both", "ours"):
        ours(a)
    if a.side == "both":
        return subprocess.call([str(PEER_PYTHON), __file__, "--side", "d3rlpy", "--dataset", a.dataset,
                                "--steps", str(a.steps), "--seed", str(a.seed), "--dump", a.dump])
    if a.side == "d3rlpy":
        peer(a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
