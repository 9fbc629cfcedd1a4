"""Unseen-environment benchmark: the DEFAULT CBEAR, run by the CLI, on datasets it was never tuned on.

Issue 13, "Done when": the default CBEAR, run by the CLI on datasets it has never seen, learns
(behavior-level returns within 5000 gradient steps). For each env of ``--envs`` (default
InvertedDoublePendulum-v5, Reacher-v5, Swimmer-v5: MuJoCo tasks with no packaged hyperparameter YAML in
``sb3_cbear/hyperparams/`` and no dataset in ``../shared/datasets``; both are checked and recorded):

1. a dataset is made with the package's own CLI when ``DATA_DIR/<envkey>-medium.hdf5`` is missing
   (an existing file is reused)::

       python -m sb3_cbear collect --env ENV --sac-steps 20000 --steps 100000 \\
           --out DATA_DIR/<envkey>-medium.hdf5 --seed 0 --no-progress-bar

2. the default CBEAR (no YAML, no ``--hyperparams``) is trained exactly as a user would, per seed::

       python -m sb3_cbear train --algo cbear --env ENV --dataset FILE --steps 5000 --seed S \\
           --out DATA_DIR/run-<envkey>-<S> --eval-episodes 10 --no-progress-bar --verbose 0 --threads 1

3. the ``results.json`` each train run writes is read, with the dataset's attributes (written by collect):
   ``dataset_episode_return_mean`` (the behavior level the verdict uses), ``behavior_eval_return`` (the
   behavior checkpoint's deterministic evaluation), ``random_return``, ``expert_return`` (best SAC
   checkpoint). A run "learns" iff its final mean return >= the dataset's episode-return mean; the ratio
   ``(final - random) / (behavior - random)`` is reported beside it (1.0 = behavior level).

Results: ``benchmarks/results/unseen_cli.json`` and ``unseen_cli.md`` (per env and seed: final mean ± std,
best evaluation, behavior level, random return, ratio, verdict; provenance: command line, git commit
(+dirty), machine, date, torch version, load average at start and end). Subprocesses run one at a time
with ``OMP_NUM_THREADS=1`` (at most one CPU-heavy process); their output goes to ``*.log`` files next to
the dataset / in the run folder. A failed subprocess is reported on stderr with its env and command, the
remaining runs go on, and the exit status is 1.

Run::

    OMP_NUM_THREADS=1 python -m benchmarks.unseen                 # full benchmark (3 envs x 2 seeds)
    python -m benchmarks.unseen --envs Reacher-v5 --seeds 0 1 2   # a subset / more seeds
    python -m benchmarks.unseen --quick --out-dir /tmp/unseen_q   # tiny Pendulum-v1 check of the script

Cost (an ESTIMATE, not measured): about 5 min per env for SAC collection + about 2 min per seed for CBEAR
on 1 core, i.e. roughly half an hour for the default 3 envs x 2 seeds; longer on a loaded machine.
Datasets are kept in ``--data-dir`` (default ``/tmp/sb3cbear-unseen``), so a rerun only trains.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Any

from . import common

DEFAULT_ENVS = ("InvertedDoublePendulum-v5", "Reacher-v5", "Swimmer-v5")
DEFAULT_SEEDS = (0, 1)
DEFAULT_DATA_DIR = "/tmp/sb3cbear-unseen"
SHARED_DATASETS = os.path.join(os.path.dirname(common.REPO_ROOT), "shared", "datasets")
RESULTS_NAME = "unseen_cli"
QUICK = dict(envs=["Pendulum-v1"], seeds=[0], sac_steps=300, transitions=2000, steps=50, eval_episodes=1,
             collect_eval_episodes=2)


class RunFailed(Exception):
    """A collect / train subprocess exited non-zero (the message names the env and the command)."""


def env_key(env_id: str) -> str:
    from sb3_cbear.hyperparams import env_key as _key

    return _key(env_id)


def packaged_yaml(env_id: str) -> str | None:
    from sb3_cbear.hyperparams import hyperparams_path

    return hyperparams_path(env_id)


def torch_version() -> str:
    return common.provenance.package_version("torch")


def read_metadata(path: str) -> dict[str, Any]:
    """The dataset's attributes (what collect recorded), through the package's own loader."""
    from sb3_cbear.data import load_dataset

    md = dict(load_dataset(path).metadata or {})
    return {k: _jsonable(v) for k, v in md.items()}


def _jsonable(v: Any) -> Any:
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    return v


def _num(x: Any) -> float:
    return common.to_float(x)


def run_cli(cmd: list[str], env_id: str, what: str, log_path: str) -> float:
    """Run ``cmd`` (one process, OMP_NUM_THREADS=1) with its output in ``log_path``; wall seconds, or RunFailed."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    os.makedirs(os.path.dirname(os.path.abspath(log_path)), exist_ok=True)
    printable = shlex.join(cmd)
    t0 = time.time()
    with open(log_path, "w", encoding="utf-8") as log:
        log.write(f"$ {printable}\n")
        log.flush()
        proc = subprocess.run(cmd, cwd=common.REPO_ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    wall = time.time() - t0
    if proc.returncode != 0:
        with open(log_path, encoding="utf-8", errors="replace") as f:
            tail = [line.rstrip() for line in f.readlines()[1:] if line.strip()][-6:]
        detail = "\n    ".join(tail) if tail else "(no output)"
        raise RunFailed(
            f"{what} failed for env {env_id} (exit {proc.returncode}) after {wall:.0f} s\n"
            f"  command: {printable}\n  log: {log_path}\n  last output:\n    {detail}"
        )
    return wall


def collect_cmd(env_id: str, out: str, args: argparse.Namespace) -> list[str]:
    cmd = [sys.executable, "-m", "sb3_cbear", "collect", "--env", env_id, "--sac-steps", str(args.sac_steps),
           "--steps", str(args.transitions), "--out", out, "--seed", str(args.collect_seed), "--no-progress-bar"]
    if args.collect_eval_episodes is not None:
        cmd += ["--eval-episodes", str(args.collect_eval_episodes)]
    return cmd


def train_cmd(env_id: str, dataset: str, seed: int, out: str, args: argparse.Namespace) -> list[str]:
    return [sys.executable, "-m", "sb3_cbear", "train", "--algo", "cbear", "--env", env_id, "--dataset", dataset,
            "--steps", str(args.steps), "--seed", str(seed), "--out", out, "--eval-episodes", str(args.eval_episodes),
            "--no-progress-bar", "--verbose", "0", "--threads", "1",
            "--overwrite"]  # a rerun writes into its own folder (a taken --out would otherwise become <out>_1)


def verdict(final: float, random_ret: float, behavior: float) -> tuple[str, float]:
    """``("learns" | "below behavior" | "n/a", ratio)``; ratio = (final - random) / (behavior - random)."""
    if not (math.isfinite(final) and math.isfinite(behavior)):
        return "n/a", float("nan")
    span = behavior - random_ret if math.isfinite(random_ret) else float("nan")
    ratio = (final - random_ret) / span if math.isfinite(span) and span != 0 else float("nan")
    return ("learns" if final >= behavior else "below behavior"), ratio


def run_record(env_id: str, seed: int, results: dict[str, Any], md: dict[str, Any], command: list[str],
               wall: float) -> dict[str, Any]:
    hist = results.get("eval_history") or []
    best = max(hist, key=lambda h: _num(h.get("mean_reward"))) if hist else {}
    final, std = _num(results.get("final_mean_return")), _num(results.get("final_std_return"))
    behavior = _num(md.get("dataset_episode_return_mean"))
    rand = _num(md.get("random_return"))
    v, ratio = verdict(final, rand, behavior)
    _, ratio_eval = verdict(final, rand, _num(md.get("behavior_eval_return")))
    return {
        "env": env_id,
        "seed": seed,
        "status": "ok",
        "final_mean_return": final,
        "final_std_return": std,
        "best_eval_return": _num(best.get("mean_reward")),
        "best_eval_step": best.get("step"),
        "dataset_episode_return_mean": behavior,
        "behavior_eval_return": _num(md.get("behavior_eval_return")),
        "random_return": rand,
        "expert_return": _num(md.get("expert_return")),
        "ratio": ratio,
        "ratio_vs_behavior_eval": ratio_eval,
        "verdict": v,
        "normalized_score": results.get("normalized_score"),
        "gradient_steps": results.get("steps"),
        "eval_episodes": results.get("eval_episodes"),
        "hyperparams": results.get("hyperparams"),
        "hyperparams_file": results.get("hyperparams_file"),
        "eval_history": [{"step": h.get("step"), "mean_reward": h.get("mean_reward"), "std_reward": h.get("std_reward")}
                         for h in hist],
        "train_time_s": results.get("train_time_s"),
        "subprocess_wall_s": wall,
        "command": shlex.join(command),
    }


def failed_record(env_id: str, seed: int | None, error: str) -> dict[str, Any]:
    return {"env": env_id, "seed": seed, "status": "failed", "verdict": "failed", "error": error}


def benchmark(args: argparse.Namespace) -> tuple[dict[str, Any], list[str]]:
    commit, dirty = common.git_commit()
    report: dict[str, Any] = {
        "benchmark": "unseen datasets, default CBEAR through the CLI (issue 13)",
        "criterion": "learns iff final mean return >= dataset_episode_return_mean (behavior level); "
        "ratio = (final - random_return) / (dataset_episode_return_mean - random_return)",
        "command": shlex.join(["python", "-m", "benchmarks.unseen", *args.argv]),
        "quick": bool(args.quick),
        "git_commit": commit + ("-dirty" if dirty else ""),
        "git_dirty": dirty,
        "machine": common.machine(),
        "date_start": common.utc_now(),
        "python": sys.version.split()[0],
        "torch": torch_version(),
        "load_average_start": list(os.getloadavg()),
        "settings": {k: getattr(args, k) for k in ("envs", "seeds", "sac_steps", "transitions", "collect_seed",
                                                   "collect_eval_episodes", "steps", "eval_episodes", "data_dir")},
        "datasets": {},
        "runs": [],
    }
    errors: list[str] = []
    for env_id in args.envs:
        key = env_key(env_id) or "env"
        path = os.path.join(args.data_dir, f"{key}-medium.hdf5")
        shared = os.path.join(SHARED_DATASETS, f"{key}-medium.hdf5")
        info: dict[str, Any] = {"file": path, "packaged_yaml": packaged_yaml(env_id),
                                "shared_dataset": shared if os.path.exists(shared) else None}
        if info["packaged_yaml"] or info["shared_dataset"]:
            print(f"warning: {env_id} is not unseen (packaged YAML: {info['packaged_yaml']}, shared dataset: "
                  f"{info['shared_dataset']})", file=sys.stderr)
        report["datasets"][env_id] = info
        try:
            if os.path.exists(path):
                info["collected"] = False
                print(f"[{env_id}] reusing dataset {path}", flush=True)
            else:
                cmd = collect_cmd(env_id, path, args)
                print(f"[{env_id}] collecting: {shlex.join(cmd)}", flush=True)
                info["collected"], info["collect_command"] = True, shlex.join(cmd)
                info["collect_wall_s"] = run_cli(cmd, env_id, "collect", path[: -len(".hdf5")] + ".collect.log")
        except RunFailed as e:
            errors.append(str(e))
            print(f"error: {e}", file=sys.stderr, flush=True)
            report["runs"] += [failed_record(env_id, s, "dataset not collected: " + str(e).splitlines()[0])
                               for s in args.seeds]
            continue
        md: dict[str, Any] | None = None
        for seed in args.seeds:
            out = os.path.join(args.data_dir, f"run-{key}-{seed}")
            cmd = train_cmd(env_id, path, seed, out, args)
            print(f"[{env_id}] seed {seed}: {shlex.join(cmd)}", flush=True)
            try:
                if os.path.exists(os.path.join(out, "results.json")):
                    os.remove(os.path.join(out, "results.json"))  # never read a stale result
                wall = run_cli(cmd, env_id, f"train (seed {seed})", os.path.join(out, "train.log"))
                results_path = os.path.join(out, "results.json")
                if not os.path.isfile(results_path):
                    raise RunFailed(
                        f"train (seed {seed}) for env {env_id} wrote no {results_path}\n  command: {shlex.join(cmd)}"
                    )
                with open(results_path, encoding="utf-8") as f:
                    results = json.load(f)
                if md is None:
                    md = read_metadata(path)
                    info["metadata"] = {k: v for k, v in md.items() if k != "source"}
                    if not info["collected"] and md.get("sac_steps") not in (None, args.sac_steps):
                        print(f"warning: reused {path} was collected with --sac-steps {md.get('sac_steps')}, not "
                              f"{args.sac_steps} (delete it to collect again)", file=sys.stderr, flush=True)
                rec = run_record(env_id, seed, results, md, cmd, wall)
            except RunFailed as e:
                errors.append(str(e))
                print(f"error: {e}", file=sys.stderr, flush=True)
                report["runs"].append(failed_record(env_id, seed, str(e)))
                continue
            report["runs"].append(rec)
            print(f"[{env_id}] seed {seed}: final {common.fmt(rec['final_mean_return'])} ± "
                  f"{common.fmt(rec['final_std_return'])}"
                  f" vs behavior {common.fmt(rec['dataset_episode_return_mean'])} "
                  f"(random {common.fmt(rec['random_return'])}),"
                  f" ratio {common.fmt(rec['ratio'], 2)}: {rec['verdict']} ({wall:.0f} s)", flush=True)
    ok = [r for r in report["runs"] if r["status"] == "ok"]
    report["summary"] = {
        "runs": len(report["runs"]),
        "failed": len(report["runs"]) - len(ok),
        "learns": sum(r["verdict"] == "learns" for r in ok),
        "all_learn": bool(ok) and len(ok) == len(report["runs"]) and all(r["verdict"] == "learns" for r in ok),
    }
    report["date_end"] = common.utc_now()
    report["load_average_end"] = list(os.getloadavg())
    return report, errors


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def markdown(report: dict[str, Any]) -> str:
    f = common.fmt
    s = report["summary"]
    lines = [
        "# Default CBEAR through the CLI on unseen datasets"
        + (" (quick mode: tiny settings, not a result)" if report["quick"] else ""),
        "",
        f"Criterion: {report['criterion']}.",
        "",
        f"**{s['learns']} of {s['runs']} runs learn** ({s['failed']} failed).",
        "",
        "| env | seed | final return (mean ± std) | best eval (step) | behavior: dataset mean | behavior: eval return "
        "| random | ratio | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in report["runs"]:
        if r["status"] != "ok":
            lines.append(f"| {r['env']} | {r['seed']} | failed | | | | | | {r['verdict']} |")
            continue
        lines.append(
            f"| {r['env']} | {r['seed']} | {f(r['final_mean_return'])} ± {f(r['final_std_return'])} | "
            f"{f(r['best_eval_return'])} ({r['best_eval_step']}) | {f(r['dataset_episode_return_mean'])} | "
            f"{f(r['behavior_eval_return'])} | {f(r['random_return'])} | {f(r['ratio'], 2)} | {r['verdict']} |"
        )
    lines += ["", "Datasets (collected by `python -m sb3_cbear collect`):", ""]
    for env_id, info in report["datasets"].items():
        md = info.get("metadata") or {}
        lines.append(
            f"- {env_id}: `{info['file']}` ({'collected now' if info.get('collected') else 'reused'}); packaged YAML: "
            f"{info['packaged_yaml'] or 'none'}; shared dataset: {info['shared_dataset'] or 'none'}; "
            f"SAC steps {md.get('sac_steps', 'n/a')}, behavior checkpoint at step {md.get('behavior_step', 'n/a')} "
            f"(normalized {f(_num(md.get('normalized_behavior_return')), 2)} of random→best), best SAC checkpoint "
            f"{f(_num(md.get('expert_return')))}, {md.get('dataset_episodes', 'n/a')} episodes"
        )
    for r in report["runs"]:
        if r["status"] != "ok":
            lines += ["", f"Failure ({r['env']}, seed {r['seed']}):", "", "```", r["error"], "```"]
    lines += [
        "",
        "Provenance:",
        "",
        f"- command: `{report['command']}`",
        f"- git commit: {report['git_commit']}",
        f"- machine: {report['machine']}",
        f"- date: {report['date_start']} to {report['date_end']}",
        f"- python {report['python']}, torch {report['torch']}",
        f"- load average (1, 5, 15 min): start {', '.join(f(x, 2) for x in report['load_average_start'])}; "
        f"end {', '.join(f(x, 2) for x in report['load_average_end'])}",
        "",
    ]
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--envs", nargs="+", default=None, help=f"env ids (default: {' '.join(DEFAULT_ENVS)}; quick: Pendulum-v1)")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="train seeds (default: 0 1; quick: 0)")
    p.add_argument("--sac-steps", type=int, default=None, help="collect --sac-steps (default 20000; quick 300)")
    p.add_argument("--transitions", type=int, default=None, help="collect --steps (default 100000; quick 2000)")
    p.add_argument("--collect-seed", type=int, default=0, help="collect --seed")
    p.add_argument("--collect-eval-episodes", type=int, default=None,
                   help="collect --eval-episodes (default: collect's own, 10; quick 2)")
    p.add_argument("--steps", type=int, default=None, help="train --steps, gradient steps (default 5000; quick 50)")
    p.add_argument("--eval-episodes", type=int, default=None, help="train --eval-episodes (default 10; quick 1)")
    p.add_argument("--data-dir", default=None,
                   help=f"datasets and run folders (default {DEFAULT_DATA_DIR}; quick: OUT_DIR/data)")
    p.add_argument("--out-dir", default=None,
                   help="where unseen_cli.json/.md go (default benchmarks/results; quick: a new temp dir)")
    p.add_argument("--quick", action="store_true", help="tiny settings to check the script (Pendulum-v1, 1 seed)")
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    full = dict(envs=list(DEFAULT_ENVS), seeds=list(DEFAULT_SEEDS), sac_steps=20_000, transitions=100_000, steps=5000,
                eval_episodes=10, collect_eval_episodes=None)
    for k, v in (QUICK if args.quick else full).items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    if args.out_dir is None:
        args.out_dir = tempfile.mkdtemp(prefix="unseen_quick_") if args.quick else common.RESULTS_DIR
    if args.data_dir is None:
        args.data_dir = os.path.join(args.out_dir, "data") if args.quick else DEFAULT_DATA_DIR
    args.data_dir = os.path.abspath(args.data_dir)
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    os.makedirs(args.out_dir, exist_ok=True)
    os.makedirs(args.data_dir, exist_ok=True)
    report, errors = benchmark(args)
    report = _clean(report)
    json_path = os.path.join(args.out_dir, f"{RESULTS_NAME}.json")
    md_path = os.path.join(args.out_dir, f"{RESULTS_NAME}.md")
    tmp = json_path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(report, f, indent=2)
    os.replace(tmp, json_path)
    with open(md_path, "w", encoding="utf-8") as f:
        f.write(markdown(report))
    s = report["summary"]
    print(f"{s['learns']} of {s['runs']} runs learn ({s['failed']} failed); wrote {json_path} and {md_path}")
    if errors:
        print(f"unseen.py: {len(errors)} subprocess(es) failed:\n" + "\n".join(errors), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
