"""A local Minari dataset, made with minari itself, trained on by its id: ``CBEAR(..., dataset="<minari id>")``.

What it shows:

1. pointing ``MINARI_DATASETS_PATH`` at a folder of your choice (here ``OUT/minari-datasets``), so nothing
   is written to ``~/.minari`` and nothing is downloaded;
2. creating a Minari dataset without Minari's ``DataCollector`` (which needs jax): one
   ``minari.data_collector.episode_buffer.EpisodeBuffer`` per recorded Pendulum-v1 episode
   (``observations`` has one more row than ``actions``: the final observation), then
   ``minari.create_dataset_from_buffers(...)`` with ``ref_min_score`` / ``ref_max_score``;
3. ``CBEAR("MlpPolicy", env, dataset="sb3cbear/pendulum/swingup-v0")``: a string that names no file is read
   as a local Minari id (never downloaded); Minari's reference scores become the normalized score's
   random / expert returns;
4. ``learn`` and ``evaluate_policy(..., return_normalized=True)``.

Run it::

    python examples/minari_dataset.py                 # about 1.5 minutes on 2 cores
    python examples/minari_dataset.py --episodes 50 --steps 10000 --out /tmp/minari-example
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor

ENV_ID = "Pendulum-v1"
DATASET_ID = "sb3cbear/pendulum/swingup-v0"  # Minari ids are namespace/name/variant-vN


def swing_up_action(obs: np.ndarray) -> np.ndarray:
    """A hand-written Pendulum controller (energy pumping, then PD balance at the top)."""
    cos_t, sin_t, theta_dot = (float(x) for x in obs)
    theta = np.arctan2(sin_t, cos_t)
    energy = 0.5 * theta_dot**2 + 15.0 * cos_t  # conserved without torque; 15 = at rest on top
    if cos_t > 0.85:
        torque = -(10.0 * theta + 2.0 * theta_dot)
    elif energy < 15.0:
        torque = 2.0 if theta_dot >= 0 else -2.0
    else:
        torque = -0.5 * theta_dot
    return np.clip(np.array([torque], np.float32), -2.0, 2.0)


def record_episode(env: gym.Env, rng: np.random.Generator, epsilon: float | None, seed: int) -> dict[str, list]:
    """One episode, in Minari's layout: ``observations`` has len(actions) + 1 entries.

    :param epsilon: probability of a uniform random action; None: random actions only
    """
    obs, _ = env.reset(seed=seed)
    episode: dict[str, list] = {"observations": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": []}
    done = False
    while not done:
        action = env.action_space.sample() if epsilon is None or rng.random() < epsilon else swing_up_action(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        episode["observations"].append(obs)
        episode["actions"].append(action)
        episode["rewards"].append(float(reward))
        episode["terminations"].append(bool(terminated))
        episode["truncations"].append(bool(truncated))
        done = terminated or truncated
    return episode


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500, help="CBEAR gradient steps")
    parser.add_argument("--episodes", type=int, default=20, help="episodes to record into the Minari dataset")
    parser.add_argument("--episode-length", type=int, default=200, help="steps per recorded episode (Pendulum's limit is 200)")
    parser.add_argument("--epsilon", type=float, default=0.3, help="probability of a uniform random action while recording")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", default=os.path.join("runs", "examples", "minari"),
                        help="folder for MINARI_DATASETS_PATH and the model")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1 is fastest for these small nets on a shared machine)")
    parser.add_argument("--no-progress-bar", dest="progress_bar", action="store_false", help="hide the progress bar")
    args = parser.parse_args(argv)
    for name in ("steps", "episodes", "episode_length", "eval_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    # Minari reads this variable on every call: set it before creating or loading a dataset.
    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(os.path.join(args.out, "minari-datasets"))

    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    from sb3_cbear import CBEAR, evaluate_policy

    # 1. Record episodes, plus the reference scores (10 episodes of random actions / of the clean controller).
    record_env = gym.make(ENV_ID, max_episode_steps=args.episode_length)
    reference_env = gym.make(ENV_ID)
    for e in (record_env, reference_env):
        e.action_space.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    episodes = [record_episode(record_env, rng, args.epsilon, args.seed + i) for i in range(args.episodes)]
    random_score = float(np.mean([sum(record_episode(reference_env, rng, None, 10_000 + i)["rewards"]) for i in range(10)]))
    expert_score = float(np.mean([sum(record_episode(reference_env, rng, 0.0, 20_000 + i)["rewards"]) for i in range(10)]))
    record_env.close()
    reference_env.close()

    # 2. Episode buffers -> a local Minari dataset (replacing the one a previous run left).
    dataset_dir = os.path.join(os.environ["MINARI_DATASETS_PATH"], DATASET_ID)
    if os.path.isdir(dataset_dir):
        shutil.rmtree(dataset_dir)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=np.asarray(ep["observations"], np.float32),
            actions=np.asarray(ep["actions"], np.float32),
            rewards=ep["rewards"],
            terminations=ep["terminations"],
            truncations=ep["truncations"],
        )
        for i, ep in enumerate(episodes)
    ]
    minari.create_dataset_from_buffers(
        dataset_id=DATASET_ID,
        buffer=buffers,
        env=ENV_ID,
        eval_env=ENV_ID,
        algorithm_name=f"swing-up controller, epsilon {args.epsilon}",
        author="sb3-cbear examples",
        author_email="examples@example.invalid",
        code_permalink="https://example.invalid/sb3-cbear/examples/minari_dataset.py",
        ref_min_score=random_score,
        ref_max_score=expert_score,
        description="Pendulum-v1, a swing-up controller with epsilon-random actions (sb3-cbear example)",
    )
    made = minari.load_dataset(DATASET_ID)
    print(f"created Minari dataset {DATASET_ID} in {os.environ['MINARI_DATASETS_PATH']}: "
          f"{made.total_episodes} episodes, {made.total_steps} steps; "
          f"ref scores {random_score:.1f} (random) / {expert_score:.1f} (controller)")

    # 3. Train on it by id.
    env = Monitor(gym.make(ENV_ID))
    model = CBEAR("MlpPolicy", env, dataset=DATASET_ID, seed=args.seed)
    print(model.dataset.summary())
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, progress_bar=args.progress_bar)
    print(f"trained CBEAR for {args.steps} gradient steps in {time.perf_counter() - start:.0f} s")
    model_path = os.path.join(args.out, "cbear-minari-pendulum.zip")
    model.save(model_path)

    # 4. Evaluate.
    mean_return, std_return, score = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, return_normalized=True)
    score_text = "n/a" if score is None else f"{score:.1f}"
    print(f"evaluation: return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes, "
          f"normalized score {score_text}; model saved to {model_path}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
