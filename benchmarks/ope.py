"""Off-policy evaluation benchmark: how well does each estimator of ``sb3_cbear.ope`` choose among trained models?

For each dataset of ``--datasets``:

1. a pool of policies: for each algorithm of ``--algos`` and each seed of ``--seeds``, one model trained on the
   dataset and saved after each number of gradient steps in ``--checkpoints`` (one run per algorithm and seed gives
   a policy per checkpoint: ``learn → save → load → learn`` equals a straight run). The defaults give 2 × 2 × 5 = 20
   policies per dataset, from nearly untrained to trained;
2. each policy's true return: ``evaluate_policy`` over ``--eval-episodes`` episodes of the dataset's env, from the
   same seeded starts for every policy;
3. each estimator on each policy, with its cost in CPU seconds (``time.process_time`` of this process, which runs
   every estimator on one thread): ``fqe`` (``FQE(model, dataset).fit(--fqe-steps).estimate()``, FQE's defaults),
   ``td_error`` (lower is better, so its negative is the score), ``initial_state_value``, ``average_value``. A
   diverged FQE scores NaN, ranks last and is counted;
4. per estimator: Spearman's ρ between its scores and the true returns, the top-1 regret (the best true return of
   the pool minus the true return of the policy the estimator ranks first; also as normalized score points where the
   dataset has reference returns) and the CPU seconds (per policy and in all).

Results: ``benchmarks/results/ope.json`` (every policy's true return and every estimate, the summary, provenance:
command line, git commit (+dirty), machine, date, torch version, load average at start and end) and ``ope.md``
(the summary table).

Run::

    OMP_NUM_THREADS=1 python -m benchmarks.ope                               # Pendulum, 20 policies
    python -m benchmarks.ope --datasets pendulum hopper halfcheetah          # shared datasets beside the checkout
    python -m benchmarks.ope --quick --out-dir /tmp/ope_quick                # a tiny pool: checks the script only

Cost (an ESTIMATE from parts measured alone, not a run of the benchmark): per dataset, training (10 000 gradient steps
per algorithm and seed: tens of minutes in all on one core at the algorithms' default widths) plus, per policy, an FQE
fit (3000 steps of FQE's default 256-wide networks: about 25 s on one core) and the evaluation episodes; BEAR's
candidate rule costs about 9 s more per estimator that acts on all 100 000 rows. About an hour for Pendulum on one
core; more for the MuJoCo datasets. Only the quick mode has been run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from typing import Any

import numpy as np

from . import common

RESULTS_NAME = "ope"
ESTIMATORS = ("fqe", "td_error", "initial_state_value", "average_value")
#: estimators whose low values are good: their score is the negative value
LOWER_IS_BETTER = {"td_error"}
DEFAULTS = dict(datasets=["pendulum"], algos=["cbear", "bear"], seeds=[0, 1], checkpoints=[1, 500, 2000, 5000, 10000],
                eval_episodes=10, fqe_steps=3000)
QUICK = dict(datasets=["pendulum"], algos=["cbear"], seeds=[0], checkpoints=[1, 30, 100], eval_episodes=1,
             fqe_steps=100, net_arch=[16, 16], fqe_net_arch=[16, 16], max_episodes=20)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ope", description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", nargs="+", help="'pendulum' (the embedded dataset) or names of the shared "
                        "datasets (<name>-medium.hdf5), or paths")
    parser.add_argument("--algos", nargs="+", choices=["cbear", "bear", "hybrid"])
    parser.add_argument("--seeds", nargs="+", type=int)
    parser.add_argument("--checkpoints", nargs="+", type=int, help="gradient steps at which a policy joins the pool")
    parser.add_argument("--eval-episodes", type=int, help="episodes of each true return")
    parser.add_argument("--fqe-steps", type=int, help="FQE gradient steps per policy")
    parser.add_argument("--net-arch", nargs="+", type=int, help="the policies' hidden widths (default: the algorithms')")
    parser.add_argument("--fqe-net-arch", nargs="+", type=int, help="FQE's hidden widths (default: FQE's)")
    parser.add_argument("--estimators", nargs="+", choices=ESTIMATORS, default=list(ESTIMATORS))
    parser.add_argument("--max-episodes", type=int, help="keep only the first episodes of each dataset (default: all)")
    parser.add_argument("--quick", action="store_true", help="a tiny pool (checks the script, measures nothing)")
    parser.add_argument("--out-dir", default=common.RESULTS_DIR)
    args = parser.parse_args(argv)
    preset = QUICK if args.quick else DEFAULTS
    for key, value in preset.items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    if sorted(set(args.checkpoints)) != args.checkpoints or args.checkpoints[0] < 1:
        parser.error("--checkpoints must be increasing gradient step counts >= 1")
    return args


def dataset_path(name: str) -> str:
    """The embedded Pendulum dataset for "pendulum", a path as given, else the shared ``<name>-medium.hdf5``."""
    if name == "pendulum":
        from sb3_cbear.assets import default_dataset_path

        return default_dataset_path()
    if os.path.isfile(name):
        return name
    return common.dataset_file(name)


def first_episodes(dataset: Any, n_episodes: int) -> Any:
    """The dataset's first ``n_episodes`` episodes, with its metadata."""
    from sb3_cbear import OfflineDataset

    end = int(dataset.episode_starts()[n_episodes])
    columns = {key: value[:end] for key, value in dataset.arrays().items()}
    return OfflineDataset.from_arrays(**columns, metadata=dict(dataset.metadata),
                                      source=f"{dataset.source} (first {n_episodes} episodes)")


def train_pool(dataset: Any, args: argparse.Namespace, folder: str) -> list[dict[str, Any]]:
    """Every (algorithm, seed, checkpoint) policy of the pool, saved under ``folder``: its record and its file."""
    from sb3_cbear import algorithm_class

    pool = []
    for algo in args.algos:
        for seed in args.seeds:
            kwargs: dict[str, Any] = dict(dataset=dataset, seed=seed, device="cpu")
            if args.net_arch:
                arch = list(args.net_arch)
                kwargs["policy_kwargs"] = dict(net_arch=arch, classifier_net_arch=arch, vae_net_arch=arch)
            model = algorithm_class(algo)("MlpPolicy", **kwargs)
            done = 0
            for steps in args.checkpoints:
                started = time.process_time()
                model.learn(steps - done, reset_num_timesteps=done == 0)
                done = steps
                path = os.path.join(folder, f"{algo}-{seed}-{steps}.zip")
                model.save(path)
                pool.append(dict(algo=algo, seed=seed, steps=steps, path=path,
                                 train_cpu_seconds=time.process_time() - started))
                print(f"  trained {algo} seed {seed} to {steps} steps", flush=True)
    return pool


def true_return(model: Any, env_id: str, n_episodes: int) -> float:
    """Mean return over ``n_episodes`` episodes, from the same seeded starts for every policy."""
    import gymnasium as gym

    from sb3_cbear import evaluate_policy

    env = gym.make(env_id)
    env.reset(seed=12345)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes, warn=False)
    env.close()
    return float(mean)


def run_estimator(name: str, model: Any, dataset: Any, args: argparse.Namespace) -> tuple[float, float, str | None]:
    """``(value, cpu_seconds, error)``: the estimate (NaN and the error's text where FQE diverged)."""
    from sb3_cbear import ope

    started = time.process_time()
    error = None
    try:
        if name == "fqe":
            kwargs = dict(net_arch=list(args.fqe_net_arch)) if args.fqe_net_arch else {}
            value = ope.FQE(model, dataset, **kwargs).fit(args.fqe_steps).estimate()
        else:
            value = float(getattr(ope, name)(model, dataset))
    except ope.FQEDivergenceError as diverged:
        value, error = float("nan"), str(diverged)
    return float(value), time.process_time() - started, error


def spearman(scores: list[float], returns: list[float]) -> float:
    """Spearman's ρ (scipy) of the scores and the true returns; a NaN score (a diverged FQE) ranks last."""
    from scipy.stats import spearmanr

    finite = [s for s in scores if math.isfinite(s)]
    floor = (min(finite) - 1.0) if finite else 0.0
    ranked = [s if math.isfinite(s) else floor for s in scores]
    if len(set(ranked)) < 2 or len(set(returns)) < 2:
        return float("nan")
    return float(spearmanr(ranked, returns).statistic)


def top1_regret(scores: list[float], returns: list[float]) -> float:
    """The pool's best true return minus the true return of the policy with the highest score (NaN scores never
    chosen; NaN when every score is NaN)."""
    chosen = [i for i, s in enumerate(scores) if math.isfinite(s)]
    if not chosen:
        return float("nan")
    best = max(chosen, key=lambda i: scores[i])
    return float(max(returns) - returns[best])


def summarize(policies: list[dict[str, Any]], estimators: list[str], references: tuple[float, float] | None
              ) -> dict[str, dict[str, Any]]:
    returns = [p["true_return"] for p in policies]
    summary = {}
    for name in estimators:
        sign = -1.0 if name in LOWER_IS_BETTER else 1.0
        scores = [sign * p["estimates"][name] for p in policies]
        regret = top1_regret(scores, returns)
        cpu = [p["cpu_seconds"][name] for p in policies]
        span = None if references is None else references[1] - references[0]
        summary[name] = dict(
            spearman=spearman(scores, returns),
            top1_regret=regret,
            top1_regret_normalized=(100.0 * regret / span) if span and math.isfinite(regret) else None,
            cpu_seconds_per_policy=float(np.mean(cpu)),
            cpu_seconds_total=float(np.sum(cpu)),
            diverged=sum(1 for p in policies if p["errors"].get(name)),
        )
    return summary


def benchmark_dataset(name: str, args: argparse.Namespace) -> dict[str, Any]:
    from sb3_cbear import algorithm_class, load_dataset
    from sb3_cbear.data.scores import reference_returns_for

    dataset = load_dataset(dataset_path(name))
    if args.max_episodes and args.max_episodes < len(dataset.episode_starts()):
        dataset = first_episodes(dataset, args.max_episodes)
    if not dataset.env_id:
        raise ValueError(f"{name}: the dataset records no env_id, so its policies' true returns cannot be measured")
    references = reference_returns_for(dataset.env_id, dataset)
    print(f"{name}: {dataset}", flush=True)
    with tempfile.TemporaryDirectory(prefix="ope-pool-") as folder:
        pool = train_pool(dataset, args, folder)
        for policy in pool:
            model = algorithm_class(policy["algo"]).load(policy["path"], device="cpu")
            policy["true_return"] = true_return(model, dataset.env_id, args.eval_episodes)
            policy["estimates"], policy["cpu_seconds"], policy["errors"] = {}, {}, {}
            for estimator in args.estimators:
                value, seconds, error = run_estimator(estimator, model, dataset, args)
                policy["estimates"][estimator], policy["cpu_seconds"][estimator] = value, seconds
                if error:
                    policy["errors"][estimator] = error
            del policy["path"]
            print(f"  {policy['algo']} seed {policy['seed']} {policy['steps']} steps: return "
                  f"{policy['true_return']:.1f}, " + ", ".join(f"{k} {v:.4g}" for k, v in policy["estimates"].items()),
                  flush=True)
    return dict(dataset=name, env_id=dataset.env_id, transitions=len(dataset), reference_returns=references,
                policies=pool, summary=summarize(pool, args.estimators, references))


def markdown(report: dict[str, Any]) -> str:
    lines = [
        "# Off-policy evaluation: choosing among trained models without the env",
        "",
        f"`{report['command']}` at {report['git_commit']}{' (dirty)' if report['git_dirty'] else ''}, "
        f"{report['machine']}, {report['date_start']}, torch {report['torch']}, load average "
        f"{report['load_average_start']} → {report['load_average_end']}."
        + (" **Quick mode: a tiny pool that checks the script; nothing here is a measurement.**" if report["quick"]
           else ""),
        "",
        "Spearman's ρ of each estimator's scores with the true returns (higher is better), top-1 regret (the best "
        "true return of the pool minus that of the estimator's first choice; lower is better) and CPU seconds per "
        "policy (one thread).",
        "",
        "| dataset | policies | estimator | Spearman ρ | top-1 regret | regret (normalized points) | CPU s / policy "
        "| diverged |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for result in report["results"]:
        for name, row in result["summary"].items():
            normalized = row["top1_regret_normalized"]
            lines.append(
                f"| {result['dataset']} | {len(result['policies'])} | {name} | {common.fmt(row['spearman'], 2)} | "
                f"{common.fmt(row['top1_regret'])} | {'n/a' if normalized is None else common.fmt(normalized)} | "
                f"{common.fmt(row['cpu_seconds_per_policy'], 2)} | {row['diverged']} |"
            )
    return "\n".join(lines) + "\n"


def _jsonable(value: Any) -> Any:
    """NaN and infinities as None (JSON has neither), tuples as lists, numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import torch as th

    th.set_num_threads(1)  # every CPU second measured is one core's
    commit, dirty = common.git_commit()
    report: dict[str, Any] = dict(
        command="python -m benchmarks.ope " + " ".join(sys.argv[1:] if argv is None else argv),
        git_commit=commit, git_dirty=dirty, machine=common.machine(), date_start=common.utc_now(),
        torch=common.provenance.package_version("torch"), load_average_start=list(common.load_average()),
        quick=bool(args.quick),
        settings={key: getattr(args, key) for key in ("algos", "seeds", "checkpoints", "eval_episodes", "fqe_steps",
                                                      "net_arch", "fqe_net_arch", "estimators", "max_episodes")},
        results=[benchmark_dataset(name, args) for name in args.datasets],
    )
    report.update(date_end=common.utc_now(), load_average_end=list(common.load_average()))
    report = _jsonable(report)
    os.makedirs(args.out_dir, exist_ok=True)
    json_path = os.path.join(args.out_dir, f"{RESULTS_NAME}.json")
    md_path = os.path.join(args.out_dir, f"{RESULTS_NAME}.md")
    with open(json_path + ".tmp", "w", encoding="utf-8") as f:
        json.dump(report, f, indent=2)
    os.replace(json_path + ".tmp", json_path)
    with open(md_path, "w", encoding="utf-8") as f:
        f.write(markdown(report))
    print(markdown(report))
    print(f"wrote {json_path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
