"""Your own data: numpy arrays -> ``OfflineDataset`` -> .hdf5 / .npz -> CBEAR trained without an env.

What it shows:

1. recording Pendulum-v1 episodes in plain numpy with a hand-written swing-up controller plus
   epsilon-random actions (no SB3, no training): the arrays any logger of yours would produce;
2. ``OfflineDataset.from_arrays(...)`` with ``terminals`` (the MDP ended: never bootstrap) and ``timeouts``
   (the episode was cut by the time limit: bootstrap), ``next_observations`` and metadata (``env_id`` and
   the reference returns that define the normalized score), then ``summary()``;
3. ``dataset.save("x.hdf5")`` (D4RL layout) and ``dataset.save("x.npz")``, reloaded with ``load_dataset``;
4. ``CBEAR("MlpPolicy", env=None, dataset=...)``: the spaces come from the dataset (its ``env_id``), so
   no env is needed to train; one is made only to evaluate.

Run it::

    python examples/own_dataset_from_arrays.py                 # about 1.5 minutes on 2 cores
    python examples/own_dataset_from_arrays.py --episodes 50 --steps 10000
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor

from sb3_cbear import CBEAR, OfflineDataset, evaluate_policy, load_dataset

ENV_ID = "Pendulum-v1"
REFERENCE_EPISODES = 10  # episodes behind each reference return (random actions, clean controller)


def swing_up_action(obs: np.ndarray) -> np.ndarray:
    """A hand-written Pendulum controller: pump energy until the pole can reach the top, then balance it.

    Pendulum's dynamics are theta'' = 15 sin(theta) + 3 u (theta = 0 upright), so 0.5 theta'^2 + 15 cos(theta)
    is conserved without torque and equals 15 for the pole at rest on top.
    """
    cos_t, sin_t, theta_dot = (float(x) for x in obs)
    theta = np.arctan2(sin_t, cos_t)
    energy = 0.5 * theta_dot**2 + 15.0 * cos_t
    if cos_t > 0.85:  # near the top: PD balance
        torque = -(10.0 * theta + 2.0 * theta_dot)
    elif energy < 15.0:  # too little energy: push along the motion
        torque = 2.0 if theta_dot >= 0 else -2.0
    else:  # enough energy: damp a little and let it swing up
        torque = -0.5 * theta_dot
    return np.clip(np.array([torque], np.float32), -2.0, 2.0)


def record_episodes(
    n_episodes: int, episode_length: int, epsilon: float | None, seed: int
) -> tuple[dict[str, np.ndarray], list[float]]:
    """Roll out the controller (or, with ``epsilon=None``, uniform random actions) and return D4RL-layout arrays.

    :return: (arrays with observations, actions, rewards, next_observations, terminals, timeouts; episode returns)
    """
    env = gym.make(ENV_ID, max_episode_steps=episode_length)
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {
        k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    }
    returns = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        done, total = False, 0.0
        while not done:
            if epsilon is None or rng.random() < epsilon:
                action = env.action_space.sample()
            else:
                action = swing_up_action(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            rows["observations"].append(obs)
            rows["actions"].append(action)
            rows["rewards"].append(reward)
            rows["next_observations"].append(next_obs)
            rows["terminals"].append(terminated)  # Pendulum never terminates ...
            rows["timeouts"].append(truncated and not terminated)  # ... every episode ends by its time limit
            total += float(reward)
            obs, done = next_obs, terminated or truncated
        returns.append(total)
    env.close()
    return {k: np.asarray(v) for k, v in rows.items()}, returns


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500, help="CBEAR gradient steps")
    parser.add_argument("--episodes", type=int, default=20, help="episodes to record for the dataset")
    parser.add_argument("--episode-length", type=int, default=200, help="steps per recorded episode (Pendulum's limit is 200)")
    parser.add_argument("--epsilon", type=float, default=0.3, help="probability of a uniform random action while recording")
    parser.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", default=os.path.join("runs", "examples", "own_dataset"),
                        help="folder for the dataset files and the model")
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

    # 1. Record the data, and the two reference returns of the normalized score (random actions, clean controller).
    arrays, behavior_returns = record_episodes(args.episodes, args.episode_length, args.epsilon, args.seed)
    _, random_returns = record_episodes(REFERENCE_EPISODES, 200, None, args.seed + 10_000)
    _, expert_returns = record_episodes(REFERENCE_EPISODES, 200, 0.0, args.seed + 20_000)
    print(f"recorded {args.episodes} episodes x {args.episode_length} steps (epsilon {args.epsilon}): "
          f"mean return {np.mean(behavior_returns):.1f}")

    # 2. Arrays -> a validated dataset. Flags are 0/1 per row; every episode's last row is a terminal or a timeout.
    dataset = OfflineDataset.from_arrays(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        next_observations=arrays["next_observations"],
        metadata={
            "env_id": ENV_ID,  # lets CBEAR(env=None) take the exact spaces from gymnasium.make(env_id)
            "random_return": float(np.mean(random_returns)),  # 200-step episodes, uniform random actions
            "expert_return": float(np.mean(expert_returns)),  # 200-step episodes, the controller without noise
            "behavior": f"swing-up controller, epsilon {args.epsilon}",
        },
        source="swing-up controller (numpy arrays)",
        action_space=gym.make(ENV_ID).action_space,  # checks the action bounds and records them
    )
    print(dataset.summary())

    # 3. Save in both formats and read them back.
    hdf5_path = os.path.join(args.out, "pendulum-swingup.hdf5")
    npz_path = os.path.join(args.out, "pendulum-swingup.npz")
    dataset.save(hdf5_path)
    dataset.save(npz_path)
    from_hdf5, from_npz = load_dataset(hdf5_path), load_dataset(npz_path)
    for name, loaded in (("hdf5", from_hdf5), ("npz", from_npz)):
        same = all(np.array_equal(a, b) for a, b in zip(dataset.arrays().values(), loaded.arrays().values(), strict=False))
        print(f"reloaded {name}: {loaded.source}: {len(loaded)} transitions, identical arrays: {same}")

    # 4. Train without an env: the spaces come from the dataset.
    model = CBEAR("MlpPolicy", env=None, dataset=from_hdf5, seed=args.seed)
    print(f"spaces from the dataset: observations {model.observation_space}, actions {model.action_space}")
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps, progress_bar=args.progress_bar)
    print(f"trained CBEAR for {args.steps} gradient steps in {time.perf_counter() - start:.0f} s")
    model_path = os.path.join(args.out, "cbear-pendulum-swingup.zip")
    model.save(model_path)

    env = Monitor(gym.make(ENV_ID))
    mean_return, std_return, score = evaluate_policy(model, env, n_eval_episodes=args.eval_episodes, return_normalized=True)
    score_text = "n/a" if score is None else f"{score:.1f}"
    print(f"evaluation: return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes, "
          f"normalized score {score_text} (random {np.mean(random_returns):.1f} = 0, controller "
          f"{np.mean(expert_returns):.1f} = 100; the data's episodes average {np.mean(behavior_returns):.1f})")
    print(f"dataset files and model in {os.path.abspath(args.out)}")
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
