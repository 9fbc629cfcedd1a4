"""The same BEAR run at several commits of sb3_cbear: do the trained weights differ, or only the evaluation?

For each ``--commits`` revision, sb3_cbear is taken from git (returns.py's snapshot, ``git archive``) and one BEAR
model is trained the way returns.py's cell builds it, using only the API every version has: that version's packaged
YAML (``load_hyperparams``), BEAR's warm-up at 20% of the steps, ``--steps`` gradient steps in 5 ``learn`` segments,
seed ``--seed``. Each run reports a digest of the policy's weights (the float64 sum of their absolute values and a
SHA-256 of their bytes) and the return of every test-time rule that version's policy has, on the same weights and
episodes (an eval env seeded ``seed + 1000`` afresh for each rule).

Equal digests mean the versions train identically; a different return then comes from the evaluation alone. Written
to ``benchmarks/results/weights_at.json`` with the command, this checkout's commit, the machine and the date.

Run::

    python -m benchmarks.weights_at --commits f8c22cd HEAD      # BEAR Pendulum seed 42, 1550 steps (the 300 s cell)
    python -m benchmarks.weights_at --commits HEAD --steps 20 --out /tmp/w.json   # a check of the script

Cost: one BEAR run per commit (1550 steps: about 5 min on one core).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys

from . import common
from .returns_launch import make_snapshot

# Run inside the snapshot's interpreter: argv = dataset file, seed, steps. Prints one JSON line.
_RUN = r'''
import hashlib, json, sys
import torch as th
th.set_num_threads(1)
import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv
import sb3_cbear
from sb3_cbear import BEAR, evaluate_policy, load_dataset
from sb3_cbear.hyperparams import load_hyperparams

path, seed, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
data = load_dataset(path)
env_id = str(data.env_id)
kwargs = load_hyperparams(env_id, "bear")
kwargs["warmup_steps"] = int(round(0.2 * steps))
model = BEAR("MlpPolicy", gym.make(env_id), dataset=data, seed=seed, verbose=0, device="cpu", **kwargs)
segment = steps // 5
for k in range(5):
    model.learn(total_timesteps=segment, log_interval=segment, reset_num_timesteps=(k == 0))
weights = th.cat([p.detach().flatten() for p in model.policy.parameters()])
out = {"sb3_cbear": sb3_cbear.__file__, "steps": int(model.num_timesteps), "kwargs": {k: repr(v) for k, v in kwargs.items()},
       "abs_sum": float(weights.double().abs().sum()), "sha256": hashlib.sha256(weights.numpy().tobytes()).hexdigest()}
rules = {"default": None}
if hasattr(model.policy, "test_action"):
    out["default_rule"] = model.policy.test_action
    rules.update({rule: rule for rule in ("mean", "argmax_q")})
returns = {}
for name, rule in rules.items():
    if rule is not None:
        model.policy.test_action = rule
    env = DummyVecEnv([lambda: gym.make(env_id)])
    env.seed(seed + 1000)
    mean, std = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True, warn=False)
    returns[name] = [float(mean), float(std)]
out["returns"] = returns
print(json.dumps(out))
'''


def run_at(rev: str, dataset_file: str, seed: int, steps: int) -> dict:
    commit, folder = make_snapshot(rev)  # returns.py's snapshot of that commit (sb3_cbear and the peer runner)
    env = {**os.environ, "PYTHONPATH": folder, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    # cwd: ``python -c`` puts the working directory first on sys.path, which must be the snapshot, not a checkout
    done = subprocess.run([sys.executable, "-c", _RUN, dataset_file, str(seed), str(steps)], env=env, cwd=folder,
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"weights_at.py: the run at {rev} ({commit}) failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not result["sb3_cbear"].startswith(folder):
        raise SystemExit(f"weights_at.py: the run at {rev} imported {result['sb3_cbear']}, not the snapshot {folder}")
    return {"rev": rev, "commit": commit, **result}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--commits", nargs="+", required=True, help="git revisions of sb3_cbear to train at")
    p.add_argument("--dataset", default="pendulum", help="a shared dataset name (<name>-medium.hdf5)")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--steps", type=int, default=1550, help="gradient steps (returns.py's BEAR Pendulum 300 s cell)")
    p.add_argument("--out", default=os.path.join(common.RESULTS_DIR, "weights_at.json"))
    args = p.parse_args(argv)
    dataset_file = common.dataset_file(args.dataset)
    if not os.path.isfile(dataset_file):
        raise SystemExit(f"weights_at.py: no dataset {dataset_file}")
    runs = [run_at(rev, dataset_file, args.seed, args.steps) for rev in args.commits]
    commit, dirty = common.git_commit()
    result = {"command": " ".join(shlex.quote(a) for a in ["python", "-m", "benchmarks.weights_at", *(argv or sys.argv[1:])]),
              "git_commit": commit, "git_dirty": dirty, "machine": common.machine(), "date": common.utc_now(),
              "dataset": args.dataset, "seed": args.seed, "steps": args.steps,
              "same_weights": len({r["sha256"] for r in runs}) == 1, "runs": runs}
    with open(args.out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    for r in runs:
        print(f"{r['rev']} ({r['commit']}): |w| sum {r['abs_sum']:.6f}, sha256 {r['sha256'][:16]}, returns "
              + ", ".join(f"{k} {v[0]:.1f}" for k, v in r["returns"].items()))
    print(f"same weights: {result['same_weights']}  ->  {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
