"""Why CBEAR's cloning actor decays when trained long, and what stops it (issue 13).

Trains only CBEAR's actor (``TanhGaussianActor``, 256-256) by the default objective at λ = 0, i.e. plain
tanh-Gaussian cloning of the dataset actions, L = −log π(a_data|s) + β·log π(a_π|s) with β = 0.01, Adam 3e-4,
batch 256, gradient clipping 0.5 and z-scored states, as ``CBEAR(actor_objective="filtered_bc", quality_weight=0)``
trains it, without the critic and the classifier (which λ = 0 ignores). It evaluates the deterministic policy
tanh(μ(s)) five times during training. Options, as ``key=value`` pairs:

- ``weight_decay=1.0``: decoupled (AdamW) weight decay of the actor, CBEAR's ``actor_weight_decay``;
- ``log_std_min=-5``: a floor on log σ (default −20, SAC's);
- ``boundary=0.01``: the atanh clamp of dataset actions at ±(1 − boundary) (default 1e-4);
- ``mse=1``: the mean fitted by squared error in action space, σ still by the likelihood (the constructor's former
  ``clone_loss="mse"``, which these results ran; today's ``backbone="td3"`` fits the mean by squared error and has no
  σ to fit);
- ``cosine=1``: cosine learning-rate decay to 0; ``lr=1e-4``; ``steps=18300``.

    OMP_NUM_THREADS=1 python -m benchmarks.clone_decay --dataset hopper --option weight_decay=1.0 --seed 42

writes ``benchmarks/results/clone_decay/<dataset>_<options>_<seed>.json`` with the curve, the command, commit and
machine. Datasets are the shared ones (``--data-dir``, default ``../shared/datasets``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import gymnasium as gym
import h5py
import numpy as np
import torch as th

from sb3_cbear.common.networks import TanhGaussianActor, squashed_log_prob, squashed_sample  # noqa: E402

from . import common

ENV_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
OPTIONS = {"weight_decay": 0.0, "log_std_min": -20.0, "boundary": 1e-4, "mse": 0.0, "cosine": 0.0, "lr": 3e-4,
           "steps": 18300.0}


def parse_options(pairs: list[str]) -> dict[str, float]:
    options = dict(OPTIONS)
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in OPTIONS:
            raise SystemExit(f"--option {pair!r}: expected key=value with key one of {', '.join(OPTIONS)}")
        options[key] = float(value)
    return options


def evaluate(actor: TanhGaussianActor, env: gym.Env, mean: np.ndarray, std: np.ndarray, episodes: int) -> float:
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        done, total = False, 0.0
        while not done:
            with th.no_grad():
                mu, _ = actor.mean_log_std(th.as_tensor(((obs - mean) / std)[None], dtype=th.float32))
            obs, reward, terminated, truncated, _ = env.step(th.tanh(mu)[0].numpy())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", choices=sorted(ENV_IDS), required=True)
    parser.add_argument("--option", action="append", default=[], help="key=value (see the module docstring)")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--evaluations", type=int, default=5)
    parser.add_argument("--data-dir", default=None, help="default: $SB3_CBEAR_DATASETS or shared/datasets beside the checkout")
    parser.add_argument("--out-dir", default=os.path.join(common.RESULTS_DIR, "clone_decay"))
    args = parser.parse_args(argv)
    options = parse_options(args.option)
    th.set_num_threads(1)
    data_dir = args.data_dir or common.datasets_dir()  # looked up only when needed: a fresh clone has no shared/
    with h5py.File(os.path.join(data_dir, f"{args.dataset}-medium.hdf5"), "r") as f:
        observations = f["observations"][:].astype(np.float32)
        actions = th.as_tensor(f["actions"][:].astype(np.float32))
    mean, std = observations.mean(0), observations.std(0) + 1e-3
    states = th.as_tensor((observations - mean) / std)
    th.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    actor = TanhGaussianActor(states.shape[1], actions.shape[1], [256, 256], log_std_bounds=(options["log_std_min"], 2.0))
    optimizer = th.optim.Adam(actor.parameters(), lr=options["lr"], weight_decay=options["weight_decay"],
                              decoupled_weight_decay=True)
    steps = int(options["steps"])
    schedule = th.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps) if options["cosine"] else None
    evaluations = set(np.linspace(0, steps, args.evaluations + 1).astype(int)[1:].tolist())
    env = gym.make(ENV_IDS[args.dataset])
    curve, start = [], time.process_time()
    for step in range(1, steps + 1):
        index = th.as_tensor(rng.integers(0, len(states), 256))
        obs, data_actions = states[index], actions[index]
        mu, log_std = actor.mean_log_std(obs)
        if options["mse"]:  # the mean by squared error, σ by the likelihood (the former clone_loss="mse")
            loss = (th.tanh(mu) - data_actions).pow(2).mean(-1).mean() - squashed_log_prob(mu.detach(), log_std,
                                                                                          data_actions).mean()
        else:
            loss = -squashed_log_prob(mu, log_std, data_actions, boundary=options["boundary"]).mean()
        _, _, log_prob = squashed_sample(mu, log_std, th.randn_like(mu))
        loss = loss + 0.01 * log_prob.mean()  # β·(−H), β = 0.01 as CBEAR's entropy_weight
        optimizer.zero_grad()
        loss.backward()
        th.nn.utils.clip_grad_norm_(actor.parameters(), 0.5)
        optimizer.step()
        if schedule is not None:
            schedule.step()
        if step in evaluations:
            ret = evaluate(actor, env, mean, std, args.episodes)
            curve.append({"step": step, "mean_return": ret, "cpu_s": time.process_time() - start})
            print(f"{args.dataset} {args.option} seed {args.seed} step {step}: return {ret:.0f}", flush=True)
    commit, dirty = common.git_commit()
    result = {
        "benchmark": "clone_decay", "dataset": args.dataset, "options": options, "seed": args.seed, "curve": curve,
        "episodes": args.episodes, "command": "python -m benchmarks.clone_decay " + " ".join(argv or sys.argv[1:]),
        "git_commit": commit, "git_dirty": dirty, "machine": common.machine(), "date": common.utc_now(),
        "load_average": os.getloadavg(),
    }
    os.makedirs(args.out_dir, exist_ok=True)
    name = "_".join([args.dataset, *(o.replace("=", "-") for o in args.option)] or [args.dataset]) + f"_{args.seed}"
    with open(os.path.join(args.out_dir, name + ".json"), "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
