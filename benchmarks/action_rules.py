"""Test-time action rules on the same weights: how much of a cell's return is the rule that picks the action.

BEAR's test-time action became the authors' argmax of Q over 10 policy samples in 93a4623 (``test_action=
"argmax_q"``, their ``select_action``); before it, the package executed tanh of the Gaussian mean (``"mean"``). The
classic-control BEAR cells of returns.py dropped after that change (Pendulum 86 -> 47 normalized at 300 s) while
BEAR's training stayed bit for bit the same (one seed checked across the change: the same weights). This script
separates the two: each seed is trained once, as returns.py's cell builds it (``build_model``: the packaged YAML,
BEAR's warm-up 20% of the steps, the step count returns.py's calibration gives the budget), all seeds together as one
member-batched run, and each trained model is then evaluated with every rule of ``--rules`` on the same weights, in
the same episodes (an eval env seeded ``seed + 1000`` afresh for each rule).

Results: ``benchmarks/results/action_rules.csv`` (one row per dataset, algorithm, seed and rule, with the command,
commit, machine, load average and date) and ``action_rules.md`` (per dataset and rule: mean ± std over seeds,
normalized, and the paired difference of each rule from the first with a bootstrap CI of its mean).

Run::

    python -m benchmarks.action_rules                       # BEAR, Pendulum and MountainCar, 5 seeds, 300 s budget
    python -m benchmarks.action_rules --datasets pendulum --seeds 42 123
    python -m benchmarks.action_rules --quick --out-dir /tmp/rules   # 20 steps, 2 seeds, 2 episodes: the script works

Cost: the budget's steps once per dataset for all seeds together (BEAR, 5 seeds, 300 s: about 15 min a dataset on
one core), plus ``len(rules)`` evaluations per seed.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import sys
import time
from typing import Any

import numpy as np

from . import common
from .returns_config import CALIBRATION_JSON, cell_steps
from .returns_model import build_model

RULES = ("mean", "argmax_q", "classifier")
COLUMNS = ["dataset", "env_id", "algo", "seed", "steps", "budget_s", "ms_per_step", "rule", "n_eval_episodes",
           "mean_return", "std_return", "normalized_score", "seeds_together", "git_commit", "git_dirty", "machine",
           "load_average", "torch_threads", "date", "command"]


def calibrated_steps(calibration: dict[str, Any], algo: str, dataset: str, budget_s: float) -> tuple[int, float]:
    """The steps of returns.py's cell at ``budget_s`` (its rounding to whole segments) and the ms/step behind them."""
    key = f"{algo}/{dataset}"
    ms = calibration.get("ms_per_step", {}).get(key)
    if ms is None:
        raise SystemExit(f"action_rules.py: the calibration has no entry {key!r}; run returns.py --calibrate first")
    return cell_steps(budget_s, ms), float(ms)


def evaluate_rules(model: Any, env_id: str, data: Any, seed: int, rules: list[str], episodes: int) -> list[dict]:
    """``model`` evaluated with each rule on its own weights, the eval env seeded ``seed + 1000`` for each."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_cbear import evaluate_policy
    from sb3_cbear.common.evaluation import normalized_score

    own = model.policy.test_action
    out = []
    try:
        for rule in rules:
            model.policy.test_action = rule
            env = DummyVecEnv([lambda: gym.make(env_id)])
            env.seed(seed + 1000)
            mean_r, std_r = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, warn=False)
            env.close()
            score = normalized_score(float(mean_r), env_id, data)
            out.append({"rule": rule, "mean_return": float(mean_r), "std_return": float(std_r),
                        "normalized_score": "" if score is None else float(score)})
    finally:
        model.policy.test_action = own
    return out


def run_dataset(algo: str, dataset: str, seeds: list[int], steps: int, rules: list[str], episodes: int) -> list[dict]:
    """Train ``seeds`` together for ``steps`` (one seed: alone), then evaluate every rule on each."""
    from sb3_cbear.common.stacking import train_together

    built = [build_model(algo, dataset, seed, "default", steps) for seed in seeds]
    models = [b[0] for b in built]
    for rule in rules:
        if rule == "classifier" and not models[0].policy.has_classifier:
            raise SystemExit(f"action_rules.py: rule 'classifier' needs a classifier; {algo} has none")
    if len(models) == 1:
        models[0].learn(total_timesteps=steps, log_interval=steps)
    else:
        train_together(models, steps, log_interval=steps)
    rows = []
    for seed, (model, data, env_id, _, _) in zip(seeds, built, strict=True):
        for result in evaluate_rules(model, env_id, data, seed, rules, episodes):
            rows.append({"dataset": dataset, "env_id": env_id, "algo": algo, "seed": seed, "steps": steps, **result})
    return rows


def summary(rows: list[dict]) -> str:
    """Per dataset and rule: normalized mean ± std over seeds; each rule minus the first, paired by seed."""
    lines = ["| dataset | algo | rule | seeds | normalized score (mean ± std) | − first rule, paired (mean, 95% CI) |",
             "|---|---|---|---|---|---|"]
    for dataset in dict.fromkeys(r["dataset"] for r in rows):
        for algo in dict.fromkeys(r["algo"] for r in rows if r["dataset"] == dataset):
            cell = [r for r in rows if r["dataset"] == dataset and r["algo"] == algo]
            rules = list(dict.fromkeys(r["rule"] for r in cell))
            by_rule = {rule: {int(r["seed"]): common.to_float(r["normalized_score"]) for r in cell if r["rule"] == rule}
                       for rule in rules}
            first = by_rule[rules[0]]
            for rule in rules:
                scores = np.array(list(by_rule[rule].values()))
                diff = ""
                if rule != rules[0]:
                    paired = [by_rule[rule][s] - first[s] for s in by_rule[rule] if s in first]
                    lo, hi = common.bootstrap_ci(paired, stat=np.mean)
                    diff = f"{np.mean(paired):+.1f} [{lo:+.1f}, {hi:+.1f}]"
                lines.append(f"| {dataset} | {algo} | {rule} | {len(scores)} | {scores.mean():.1f} ± {scores.std():.1f} "
                             f"| {diff} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", choices=["bear", "hybrid", "cbear"], default="bear")
    p.add_argument("--datasets", nargs="+", default=["pendulum", "mountaincarcontinuous"])
    p.add_argument("--seeds", nargs="+", type=int, default=[42, 123, 456, 789, 1011])
    p.add_argument("--rules", nargs="+", choices=RULES, default=["mean", "argmax_q"],
                   help="test-time rules, each evaluated on the same weights; differences are from the first")
    p.add_argument("--budget-seconds", type=float, default=300.0, help="returns.py's calibrated budget per cell")
    p.add_argument("--calibration", default=CALIBRATION_JSON)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out-dir", default=common.RESULTS_DIR)
    p.add_argument("--quick", action="store_true", help="20 steps, 2 seeds, 2 episodes, Pendulum (a check of the script)")
    args = p.parse_args(argv)
    import torch as th

    th.set_num_threads(1)
    if len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"action_rules.py: --seeds repeats a seed: {args.seeds}")
    with open(args.calibration, encoding="utf-8") as f:
        calibration = json.load(f)
    if args.quick:
        args.datasets, args.seeds, args.episodes = ["pendulum"], args.seeds[:2], 2
    commit, dirty = common.git_commit()
    command = " ".join(shlex.quote(a) for a in ["python", "-m", "benchmarks.action_rules", *(argv or sys.argv[1:])])
    os.makedirs(args.out_dir, exist_ok=True)
    csv_path = os.path.join(args.out_dir, "action_rules.csv")
    for dataset in args.datasets:
        steps, ms = calibrated_steps(calibration, args.algo, dataset, args.budget_seconds)
        if args.quick:
            steps = 20
        t0 = time.time()
        rows = run_dataset(args.algo, dataset, args.seeds, steps, list(args.rules), args.episodes)
        provenance = {"budget_s": args.budget_seconds, "ms_per_step": ms, "n_eval_episodes": args.episodes,
                      "seeds_together": " ".join(map(str, args.seeds)) if len(args.seeds) > 1 else "",
                      "git_commit": commit, "git_dirty": int(dirty), "machine": common.machine(),
                      "load_average": " ".join(f"{x:.2f}" for x in os.getloadavg()),
                      "torch_threads": th.get_num_threads(), "date": common.utc_now(), "command": command}
        new = not os.path.isfile(csv_path)
        with open(csv_path, "a", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            if new:
                writer.writeheader()
            for row in rows:
                writer.writerow({**row, **provenance})
        print(f"{common.utc_now()} {dataset}: {len(args.seeds)} seeds x {steps} steps in {time.time() - t0:.0f} s",
              flush=True)
    all_rows = common.read_csv(csv_path)
    md = ("# Test-time action rules on the same weights\n\n"
          f"Made by `benchmarks/action_rules.py` (rows: `action_rules.csv`, each with its command, commit, machine, "
          f"load average and date). Each seed trained once; every rule evaluated on its weights.\n\n{summary(all_rows)}\n")
    with open(os.path.join(args.out_dir, "action_rules.md"), "w", encoding="utf-8") as f:
        f.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
