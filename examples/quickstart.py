"""Quickstart: train CBEAR, BEAR and HybridBEAR on the embedded Pendulum-v1 dataset, save, load, evaluate.

What it shows, in the order a new user needs it:

1. ``gym.make("Pendulum-v1")`` and the embedded default dataset (``sb3_cbear.assets.default_dataset_path()``,
   100K transitions of a medium-quality SAC behavior policy), loaded once with ``load_dataset``;
2. ``CBEAR("MlpPolicy", env, dataset=...)`` and ``learn(steps, progress_bar=True)``: offline, ``steps``
   counts *gradient steps* and the env is never stepped during training;
3. ``model.save(...)`` / ``CBEAR.load(..., env=env)``;
4. ``evaluate_policy`` (the env is only used here) and the normalized score
   ``100 * (R - random_return) / (expert_return - random_return)`` from the dataset's reference returns;
5. the same for ``BEAR`` and ``HybridBEAR`` (``--algos``).

Run it::

    python examples/quickstart.py                      # all three algorithms, about 2 minutes on 2 cores
    python examples/quickstart.py --algos cbear --steps 5000
    python examples/quickstart.py --dataset my-pendulum.hdf5

The default budgets are tiny demonstrations sized to finish in about 2 minutes on 2 CPU cores (BEAR and
HybridBEAR cost about 6 times as much per gradient step as CBEAR); expect real learning from about 20K
gradient steps (``python -m sb3_cbear train`` runs the full job).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium as gym
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_cbear import BEAR, CBEAR, HybridBEAR, evaluate_policy, load_dataset, normalized_score

ALGOS = {"cbear": CBEAR, "bear": BEAR, "hybrid": HybridBEAR}
# Gradient steps per algorithm when --steps is not given: about 30 s each on a loaded 2-core machine.
DEFAULT_STEPS = {"cbear": 800, "bear": 120, "hybrid": 120}
ENV_ID = "Pendulum-v1"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--algos", default="cbear,bear,hybrid", help="comma-separated, from: cbear, bear, hybrid")
    parser.add_argument(
        "--steps", type=int, default=None,
        help="gradient steps per algorithm (default: " + ", ".join(f"{k} {v}" for k, v in DEFAULT_STEPS.items()) + ")",
    )
    parser.add_argument("--dataset", default=None,
                        help="dataset path or Minari id (default: the embedded Pendulum-v1 dataset)")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per algorithm")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", default=os.path.join("runs", "examples", "quickstart"), help="folder for the model zips")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1 is fastest for these small nets on a shared machine)")
    parser.add_argument("--no-progress-bar", dest="progress_bar", action="store_false", help="hide the progress bar")
    args = parser.parse_args(argv)
    args.algos = [a.strip() for a in args.algos.split(",") if a.strip()]
    unknown = [a for a in args.algos if a not in ALGOS]
    if unknown or not args.algos:
        parser.error(f"--algos: unknown {unknown}; choose from {', '.join(ALGOS)}")
    if args.steps is not None and args.steps < 1:
        parser.error("--steps must be >= 1")
    return args


def dataset_path(given: str | None) -> str:
    """The dataset to train on: ``--dataset``, else the embedded one; exit 2 with instructions when it is missing."""
    if given is not None:
        return given
    from sb3_cbear.assets import default_dataset_path

    try:
        return default_dataset_path()
    except FileNotFoundError as exc:
        print(
            f"error: {exc}\n"
            "Make a Pendulum-v1 dataset with the package's own collect command, then pass it with --dataset:\n"
            "  python -m sb3_cbear collect --env Pendulum-v1 --policy sac --steps 100000 --out pendulum-medium.hdf5\n"
            "  python examples/quickstart.py --dataset pendulum-medium.hdf5",
            file=sys.stderr,
        )
        sys.exit(2)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)

    env = Monitor(gym.make(ENV_ID))  # Monitor: evaluate_policy reports the true episode returns
    dataset = load_dataset(dataset_path(args.dataset))  # validated once, shared by the three models
    print(f"dataset: {dataset.source}: {len(dataset)} transitions, {len(dataset.episode_starts())} episodes")

    results = []
    for name in args.algos:
        cls = ALGOS[name]
        steps = args.steps if args.steps is not None else DEFAULT_STEPS[name]
        print(f"\n== {cls.__name__}: {steps} gradient steps on {ENV_ID}")
        start = time.perf_counter()
        model = cls("MlpPolicy", env, dataset=dataset, seed=args.seed)
        model.learn(total_timesteps=steps, progress_bar=args.progress_bar)
        train_s = time.perf_counter() - start

        path = os.path.join(args.out, f"{name}-pendulum.zip")
        model.save(path)
        del model
        model = cls.load(path, env=env)  # a loaded model has no dataset: only the policy and its settings

        mean_return, std_return = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, deterministic=True)
        # The reference returns (random / expert) come from the dataset's metadata (Pendulum is not in D4RL).
        score = normalized_score(mean_return, env_id=ENV_ID, dataset=dataset)
        score_text = "n/a" if score is None else f"{score:.1f}"
        print(f"saved {path}; return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes, "
              f"normalized score {score_text} (train {train_s:.0f} s)")
        results.append((cls.__name__, steps, mean_return, std_return, score_text, train_s))

    print(f"\n{'algorithm':<11} {'steps':>6} {'return':>16} {'normalized':>10} {'train s':>8}")
    for algo, steps, mean_return, std_return, score_text, train_s in results:
        print(f"{algo:<11} {steps:>6} {mean_return:>8.1f} +/- {std_return:<5.1f} {score_text:>10} {train_s:>8.0f}")
    print(f"models in {os.path.abspath(args.out)}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
