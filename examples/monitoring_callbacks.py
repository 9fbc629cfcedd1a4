"""Monitoring CBEAR while it trains: classifier accuracy, OOD rate, transitivity and return, plotted.

What it shows:

- ``ClassifierAccuracyCallback``: how often the pairwise classifier C(s, a1, a2) orders a fixed probe of
  action pairs the way the target critic's Q does (``monitor/classifier_accuracy``);
- ``OODRateCallback``: the fraction of probe states whose policy action is farther than theta = 0.1 (in
  [-1, 1] action units) from every action of the state's 10 nearest dataset neighbors (paper Appendix B.3,
  ``monitor/ood_rate``);
- ``TransitivityCallback``: the fraction of action triplets whose three pairwise preferences do not form a
  cycle (Appendix B.1, ``monitor/transitivity``);
- ``OfflineEvalCallback``: SB3's ``EvalCallback`` counting gradient steps, with the normalized score;
- each callback's ``history`` (a list of ``{"step": ..., ...}`` dicts), plotted with matplotlib into
  ``OUT/monitoring.png`` and written to ``OUT/monitoring.json``. The same values go to SB3's logger
  (stdout here; CSV / TensorBoard with ``configure``).

Run it::

    python examples/monitoring_callbacks.py                  # about 1.5 minutes on 2 cores
    python examples/monitoring_callbacks.py --steps 20000 --eval-freq 2000
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_cbear import CBEAR, OfflineDataset, load_dataset
from sb3_cbear.common.callbacks import (
    ClassifierAccuracyCallback,
    OfflineEvalCallback,
    OODRateCallback,
    TransitivityCallback,
)

ENV_ID = "Pendulum-v1"


def swing_up_action(obs: np.ndarray) -> np.ndarray:
    """A hand-written Pendulum controller (energy pumping, then PD balance at the top)."""
    cos_t, sin_t, theta_dot = (float(x) for x in obs)
    theta = np.arctan2(sin_t, cos_t)
    if cos_t > 0.85:
        torque = -(10.0 * theta + 2.0 * theta_dot)
    elif 0.5 * theta_dot**2 + 15.0 * cos_t < 15.0:
        torque = 2.0 if theta_dot >= 0 else -2.0
    else:
        torque = -0.5 * theta_dot
    return np.clip(np.array([torque], np.float32), -2.0, 2.0)


def fallback_dataset(n_episodes: int = 20, epsilon: float = 0.3, seed: int = 0) -> OfflineDataset:
    """Record a small dataset (controller + epsilon-random actions) when the embedded one is not installed."""
    env = gym.make(ENV_ID)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    obs_l, act_l, rew_l, next_l, term_l, tout_l = [], [], [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            action = env.action_space.sample() if rng.random() < epsilon else swing_up_action(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            obs_l.append(obs), act_l.append(action), rew_l.append(reward), next_l.append(next_obs)
            term_l.append(terminated), tout_l.append(truncated and not terminated)
            obs, done = next_obs, terminated or truncated
    env.close()
    return OfflineDataset.from_arrays(
        obs_l, act_l, rew_l, term_l, timeouts=tout_l, next_observations=next_l,
        metadata={"env_id": ENV_ID}, source=f"swing-up controller, epsilon {epsilon}",
    )


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500, help="CBEAR gradient steps")
    parser.add_argument("--eval-freq", type=int, default=None,
                        help="gradient steps between measurements (default: steps // 10)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per return evaluation")
    parser.add_argument("--dataset", default=None,
                        help="dataset path or Minari id (default: the embedded Pendulum-v1 dataset)")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", default=os.path.join("runs", "examples", "monitoring"),
                        help="folder for monitoring.png / .json")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1 is fastest for these small nets on a shared machine)")
    parser.add_argument("--no-progress-bar", dest="progress_bar", action="store_false", help="hide the progress bar")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.eval_episodes < 1:
        parser.error("--steps and --eval-episodes must be >= 1")
    if args.eval_freq is None:
        args.eval_freq = max(1, args.steps // 10)
    if args.eval_freq < 1:
        parser.error("--eval-freq must be >= 1")
    return args


def get_dataset(spec: str | None) -> OfflineDataset:
    if spec is not None:
        return load_dataset(spec)
    from sb3_cbear.assets import default_dataset_path

    try:
        return load_dataset(default_dataset_path())
    except FileNotFoundError as exc:
        print(f"note: {exc}; recording a small stand-in dataset instead")
        return fallback_dataset()


def plot(histories: dict[str, list[dict]], path: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("classifier accuracy", histories["classifier_accuracy"], "value", (0.0, 1.02)),
        ("OOD rate (theta = 0.1)", histories["ood_rate"], "value", (0.0, 1.02)),
        ("transitivity", histories["transitivity"], "value", (0.0, 1.02)),
        ("evaluation return", histories["eval"], "mean_reward", None),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (label, history, key, ylim) in zip(axes.flat, panels, strict=True):
        steps = [h["step"] for h in history]
        values = [h[key] for h in history]
        ax.plot(steps, values, marker="o")
        ax.set_title(label)
        ax.grid(alpha=0.3)
        if ylim is not None:
            ax.set_ylim(*ylim)
    for ax in axes[1]:
        ax.set_xlabel("gradient steps")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)

    dataset = get_dataset(args.dataset)
    print(f"dataset: {dataset.source}: {len(dataset)} transitions")
    env = Monitor(gym.make(ENV_ID))
    model = CBEAR("MlpPolicy", env, dataset=dataset, seed=args.seed, verbose=0)

    callbacks = {
        "classifier_accuracy": ClassifierAccuracyCallback(probe_size=1024, eval_freq=args.eval_freq, seed=args.seed),
        "ood_rate": OODRateCallback(probe_size=1024, eval_freq=args.eval_freq, threshold=0.1, seed=args.seed),
        "transitivity": TransitivityCallback(n_triplets=2000, eval_freq=args.eval_freq, seed=args.seed),
        "eval": OfflineEvalCallback(
            Monitor(gym.make(ENV_ID)), eval_freq=args.eval_freq, n_eval_episodes=args.eval_episodes, verbose=0
        ),
    }
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=list(callbacks.values()), progress_bar=args.progress_bar)
    print(f"trained CBEAR for {args.steps} gradient steps in {time.perf_counter() - start:.0f} s, "
          f"measuring every {args.eval_freq} steps")

    histories = {name: cb.history for name, cb in callbacks.items()}
    print(f"{'step':>6} {'clf acc':>8} {'OOD':>6} {'transit':>8} {'return':>8} {'normalized':>10}")
    for row in zip(*histories.values(), strict=False):
        acc, ood, trans, ev = row
        norm = ev["normalized_score"]
        print(f"{acc['step']:>6} {acc['value']:>8.3f} {ood['value']:>6.3f} {trans['value']:>8.3f} "
              f"{ev['mean_reward']:>8.1f} {'n/a' if norm is None else f'{norm:.1f}':>10}")

    png = os.path.join(args.out, "monitoring.png")
    plot(histories, png, f"CBEAR on {ENV_ID}: {os.path.basename(dataset.source)}")
    with open(os.path.join(args.out, "monitoring.json"), "w") as f:
        json.dump(histories, f, indent=1)
    print(f"plot written to {os.path.abspath(png)} (values in monitoring.json next to it)")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
