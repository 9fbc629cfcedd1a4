"""Train and evaluate d3rlpy 2.8.1's CQL, IQL, TD3+BC or BC on one D4RL-layout HDF5 file (peer cells of returns.py).

Runs with the PEER venv's python (d3rlpy pins gymnasium==1.0.0; see make_venv.py). ``benchmarks/returns.py``
starts it for every peer cell; by hand::

    benchmarks/.peer-venv/bin/python benchmarks/peers/d3rlpy_returns.py --algo td3bc \
        --dataset ../shared/datasets/pendulum-medium.hdf5 --seed 42 --steps 2000 --n-eval-episodes 10

Prints one JSON line per evaluation on stdout (d3rlpy's structlog output goes to stderr)::

    {"eval_index", "step", "train_wall_s", "train_cpu_s", "wall_s", "mean_return", "std_return",
     "probe_actions"}          # probe_actions only with --probe-obs
    ... then {"done": true, "impl", "settings", "torch_threads"}

Evaluations at step 0 and after each of ``--segments`` equal segments of ``--steps`` gradient steps, like our cells:
deterministic actions (``algo.predict``), ``--n-eval-episodes`` episodes, the env reset with ``seed + 1000`` once
before the first evaluation and unseeded after (what SB3's ``evaluate_policy`` does with our seeded DummyVecEnv).
Training is d3rlpy's own ``fit`` iteration, unrolled: ``algo.update(dataset.sample_transition_batch(256))``, after
the scalers are fitted on the dataset exactly as ``fit`` does (``build_scalers_with_transition_picker``).

Hyperparameters: d3rlpy's reproduction scripts (``reproductions/offline/{cql,iql,td3_plus_bc}.py`` in d3rlpy 2.x),
with two changes that the comparison needs: hidden layers [256, 256] everywhere (our networks' size; CQL's script uses
[256, 256, 256]) and a MinMaxActionScaler set to the env's action bounds (Pendulum's actions lie in [-2, 2]; d3rlpy's
tanh policies output [-1, 1]; identity on the other four datasets). IQL's cosine schedule spans this cell's steps,
not the script's 500K, so that the schedule ends where training ends.

BC (behavior cloning; d3rlpy has no ``reproductions/offline/bc.py``): ``BCConfig``'s defaults -- deterministic
policy, MSE to the dataset action, Adam at learning rate 1e-3 -- except batch 256 (not its default 100) and hidden
[256, 256] (as every peer here), with TD3+BC's StandardObservationScaler (``--bc-observation-scaler none`` for
BCConfig's default, no scaler) and the same MinMaxActionScaler as every peer.

``--probe-obs`` (an ``.npy`` of raw observations): the deterministic actions at those states are added to every
evaluation row, rescaled to [-1, 1] with the env's bounds, so that returns.py computes the OOD rate with the same
probe and neighborhoods as for our algorithms (``OODRateCallback``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from d3rlpy_step import settings_of  # noqa: E402  (stdlib-only module: the same settings record as the speed rows)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algo", required=True, choices=["cql", "iql", "td3bc", "bc"])
    ap.add_argument("--dataset", required=True, help="D4RL-layout HDF5 (observations, actions, rewards, terminals, timeouts)")
    ap.add_argument("--env-id", default="", help="gymnasium id; default: the file's env_id attribute")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, required=True, help="gradient steps in all")
    ap.add_argument("--segments", type=int, default=5)
    ap.add_argument("--n-eval-episodes", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--probe-obs", default="", help=".npy of raw observations whose actions every evaluation reports")
    ap.add_argument("--cql-conservative-weight", type=float, default=10.0,
                    help="d3rlpy's CQL script: 10 for *-medium datasets, 5 otherwise")
    ap.add_argument("--bc-learning-rate", type=float, default=1e-3, help="BCConfig's default")
    ap.add_argument("--bc-observation-scaler", default="standard", choices=["standard", "none"],
                    help="standard: TD3+BC's StandardObservationScaler; none: BCConfig's default")
    return ap.parse_args(argv)


def read_hdf5(path: str):
    """The D4RL arrays and the env id; a clear error naming the file and the key when one is missing or misshaped."""
    import h5py
    import numpy as np

    need = ("observations", "actions", "rewards", "terminals", "timeouts")
    with h5py.File(path, "r") as f:
        missing = [k for k in need if k not in f]
        if missing:
            raise SystemExit(f"{path}: missing key(s) {missing}; expected the D4RL layout {list(need)}")
        arrays = {k: np.asarray(f[k][()]) for k in need}
        env_id = f.attrs.get("env_id", "")
    n = len(arrays["observations"])
    for k, v in arrays.items():
        if len(v) != n:
            raise SystemExit(f"{path}: key {k!r} has {len(v)} rows, expected {n} (as observations)")
    if isinstance(env_id, bytes):
        env_id = env_id.decode()
    return arrays, str(env_id)


def make_dataset(arrays):
    import numpy as np
    from d3rlpy.dataset import MDPDataset

    terminals = arrays["terminals"].astype(np.float32).reshape(-1)
    timeouts = arrays["timeouts"].astype(np.float32).reshape(-1)
    if terminals[-1] == 0 and timeouts[-1] == 0:
        # The file ends inside an episode (its trailing partial episode); close it as a time-out so that
        # d3rlpy keeps those rows and bootstraps through the cut, as our buffer does.
        timeouts = timeouts.copy()
        timeouts[-1] = 1.0
    return MDPDataset(
        observations=arrays["observations"].astype(np.float32),
        actions=arrays["actions"].astype(np.float32),
        rewards=arrays["rewards"].astype(np.float32).reshape(-1, 1),
        terminals=terminals,
        timeouts=timeouts,
    )


def make_algo(a, low, high, steps: int):
    import d3rlpy
    from d3rlpy.models.encoders import VectorEncoderFactory

    enc = VectorEncoderFactory(hidden_units=[int(h) for h in a.hidden.split(",")])
    action_scaler = d3rlpy.preprocessing.MinMaxActionScaler(minimum=low, maximum=high)
    common = dict(batch_size=a.batch_size, actor_encoder_factory=enc, critic_encoder_factory=enc,
                  action_scaler=action_scaler)
    if a.algo == "cql":
        cfg = d3rlpy.algos.CQLConfig(
            **common, actor_learning_rate=1e-4, critic_learning_rate=3e-4, temp_learning_rate=1e-4,
            alpha_learning_rate=0.0, n_action_samples=10, conservative_weight=a.cql_conservative_weight,
        )
    elif a.algo == "bc":
        cfg = d3rlpy.algos.BCConfig(
            batch_size=a.batch_size, encoder_factory=enc, action_scaler=action_scaler,
            learning_rate=a.bc_learning_rate, policy_type="deterministic",
            observation_scaler=(d3rlpy.preprocessing.StandardObservationScaler()
                                if a.bc_observation_scaler == "standard" else None),
        )
    elif a.algo == "iql":
        cfg = d3rlpy.algos.IQLConfig(
            **common, value_encoder_factory=enc, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
            actor_optim_factory=d3rlpy.optimizers.AdamFactory(
                lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=max(1, steps))),
            weight_temp=3.0, max_weight=100.0, expectile=0.7,
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
        )
    else:
        cfg = d3rlpy.algos.TD3PlusBCConfig(
            **common, actor_learning_rate=3e-4, critic_learning_rate=3e-4, target_smoothing_sigma=0.2,
            target_smoothing_clip=0.5, alpha=2.5, update_actor_interval=2,
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
        )
    return cfg, cfg.create(device="cpu:0")


def evaluate(algo, env, n_episodes: int, seed: int | None):
    import numpy as np

    returns = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed if i == 0 else None)
        done, total = False, 0.0
        while not done:
            action = algo.predict(np.asarray(obs, dtype=np.float32)[None])[0]
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns)), float(np.std(returns))


def main(argv=None) -> int:
    a = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # d3rlpy's structlog output (and anything else on fd 1) goes to stderr
    sys.stdout = sys.stderr

    def send(obj) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    t_start = time.time()
    import gymnasium as gym
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    import d3rlpy
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    arrays, file_env_id = read_hdf5(a.dataset)
    env_id = a.env_id or file_env_id
    if not env_id:
        raise SystemExit(f"{a.dataset}: no env_id attribute; pass --env-id")
    env = gym.make(env_id)
    low = env.action_space.low.astype(np.float32)
    high = env.action_space.high.astype(np.float32)
    probe = np.load(a.probe_obs).astype(np.float32) if a.probe_obs else None

    d3rlpy.seed(a.seed)
    dataset = make_dataset(arrays)
    cfg, algo = make_algo(a, low, high, a.steps)
    build_scalers_with_transition_picker(algo, dataset)  # what fit() does before building the networks
    algo.build_with_dataset(dataset)

    seg = max(1, a.steps // a.segments)
    train_wall = train_cpu = 0.0
    step = 0
    for k in range(a.segments + 1):
        if k > 0:
            w0, c0 = time.perf_counter(), time.process_time()
            for _ in range(seg):
                algo.update(dataset.sample_transition_batch(cfg.batch_size))
            train_wall += time.perf_counter() - w0
            train_cpu += time.process_time() - c0
            step += seg
        mean_r, std_r = evaluate(algo, env, a.n_eval_episodes, a.seed + 1000 if k == 0 else None)
        row = {"eval_index": k, "step": step, "train_wall_s": train_wall, "train_cpu_s": train_cpu,
               "wall_s": time.time() - t_start, "mean_return": mean_r, "std_return": std_r}
        if probe is not None:
            act = algo.predict(probe)
            row["probe_actions"] = (2.0 * (act - low) / (high - low) - 1.0).round(5).tolist()
        send(row)
    send({"done": True, "impl": "d3rlpy " + d3rlpy.__version__, "settings": settings_of(cfg),
          "torch_threads": torch.get_num_threads(), "env_id": env_id})
    return 0


if __name__ == "__main__":
    sys.exit(main())
