"""``sb3-cbear train``: one training run, one per seed with ``--seeds`` (one after another, each the single-seed
run), or, with ``--optimize``, a tuning study (see :mod:`sb3_cbear.cli.optimize`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from typing import Any

from sb3_cbear import algorithm_class, provenance
from sb3_cbear.cli.arguments import (
    ALGO_NAMES,
    AUTO,
    DEFAULT_ENV,
    EMBEDDED,
    MISMATCH_HELP,
    PARAMS_FLAG,
    PROG,
    CLIError,
    Command,
    _check_device,
    _device,
    _eval_freq,
    _first_line,
    _Given,
    _nonneg_int,
    _positive_int,
    _seed,
    _threads,
)
from sb3_cbear.cli.callbacks import _make_checkpoint_callback, _make_eval_callback, _make_ood_callback
from sb3_cbear.cli.models import _check_model_file, _detect_algo, _saved_data
from sb3_cbear.cli.optimize import _add_tuning_arguments, _cmd_optimize
from sb3_cbear.cli.output import _print_table, _to_jsonable
from sb3_cbear.cli.params import _build_model, _check_hyperparam_keys, _parse_params
from sb3_cbear.cli.plotting import plot_learning_curve
from sb3_cbear.cli.runs import _RUN_OUTPUTS, _install_sigterm_handler, _open_run_folder
from sb3_cbear.cli.shared import _dataset_metadata, _env_mismatch, _load_dataset, _make_env, _resolve_dataset

# Default gradient-step budget of `train`: measured to finish in a few minutes on 2 CPU cores
# (CBEAR on the embedded Pendulum dataset; see the report in the commit that set it).
DEFAULT_TRAIN_STEPS = 5_000


def _dataset_spec(spec: str) -> str:
    """The dataset as a zip records it: ``embedded``, an existing file as an absolute path, else (a Minari id) as given."""
    if spec == EMBEDDED or not os.path.exists(spec):
        return spec
    return os.path.abspath(spec)


def _resume_settings(args: argparse.Namespace) -> str:
    """``train -i MODEL.zip``: take the algorithm, the env and the dataset the zip records, unless typed.

    :return: the model's path
    :raises CLIError: not a model, another algorithm than ``--algo``, no dataset recorded and none given, or
        ``--hyperparams`` (the hyperparameters are the model's)
    """
    path = args.trained_agent
    _check_model_file(path)
    if args.hyperparams != AUTO:
        raise CLIError(f"-i {path}: the hyperparameters are the saved model's; change some with -params, "
                       "not --hyperparams")
    data = _saved_data(path)
    algo = _detect_algo(path)
    if algo is None:
        raise CLIError(f"-i {path}: not a saved sb3-cbear model (no CBEAR, BEAR or HybridBEAR policy in its data)")
    if "algo" in args.given and args.algo != algo:
        raise CLIError(f"-i {path}: a {algo} model cannot be continued as --algo {args.algo}")
    args.algo = algo
    if args.env == AUTO and isinstance(data.get("train_env_id"), str):
        args.env = data["train_env_id"]
    if "dataset" not in args.given:
        recorded = data.get("train_dataset")
        if not isinstance(recorded, str) or not recorded:
            raise CLIError(f"-i {path}: the model records no dataset (it was not saved by sb3-cbear train): "
                           "pass --dataset")
        args.dataset = recorded
    return path


def _load_to_continue(path: str, algo_cls: type, env: Any, dataset: Any, kwargs: dict[str, Any],
                      overrides: dict[str, Any]) -> Any:
    """Load the model of ``train -i`` with ``-params`` (and ``--verbose``, ``--device``, ``--tensorboard-log``) set
    at load; a refused one is a user error naming it."""
    try:
        return algo_cls.load(path, env=env, dataset=dataset, **kwargs)
    except (TypeError, ValueError) as e:
        message = _first_line(e)
        key = next((k for k in overrides if re.search(rf"\b{re.escape(k)}\b", message)), None)
        if key is not None:
            raise CLIError(f"{PARAMS_FLAG}: key {key}: {message}") from e
        raise CLIError(f"-i {path}: {message}") from e


def _check_tuning_flags(args: argparse.Namespace) -> None:
    """Refuse tuning options without ``--optimize`` and single-run options with it (before anything is loaded)."""
    if not args.optimize:
        if args.tuning_given:
            raise CLIError(f"{args.tuning_given[0]} is a tuning option: add --optimize")
        return
    for flag, given in (("--save-freq", args.save_freq > 0), ("--tensorboard-log", args.tensorboard_log is not None),
                        ("--overwrite", args.overwrite), ("-i", args.trained_agent is not None)):
        if given:
            raise CLIError(f"{flag} is not used with --optimize (the trials keep no models or logs)")


@dataclasses.dataclass
class _Prepared:
    """What ``train`` settles before any run: the algorithm, the dataset (loaded once), the env and the
    hyperparameters (see :func:`_prepare`)."""

    algo_cls: type
    dataset_label: str
    dataset: Any
    md: dict[str, Any]
    env_id: str
    score_dataset: Any  # None when --allow-env-mismatch: the dataset's references are another task's
    hp_file: str | None
    hp_source: str | None
    file_hyperparams: dict[str, Any]
    hyperparams: dict[str, Any]
    overrides: dict[str, Any]
    eval_freq: int
    resumed_from: str | None


def _prepare(args: argparse.Namespace) -> _Prepared:
    """Check the command line and load what every run of it shares (nothing is written yet).

    :raises CLIError: a refused option, hyperparameter file or key
    """
    from sb3_cbear.hyperparams import hyperparams_path, load_hyperparams

    resumed_from = _resume_settings(args) if args.trained_agent is not None else None
    if args.device != AUTO:
        _check_device(args.device)
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    algo_cls = algorithm_class(args.algo)
    dataset_label = EMBEDDED + " (pendulum-medium.hdf5)" if args.dataset == EMBEDDED else args.dataset
    dataset = _load_dataset(args.dataset)
    md = _dataset_metadata(dataset)
    env_id = args.env
    if env_id == AUTO:
        env_id = str(md.get("env_id") or DEFAULT_ENV)
    mismatch = _env_mismatch(env_id, dataset, args.dataset, args.allow_env_mismatch)
    hp_file = None if args.hyperparams == AUTO else args.hyperparams
    if resumed_from is not None:  # the hyperparameters are the saved model's (-params may change some)
        hyperparams, hp_source = {}, None
    else:
        try:
            hyperparams = load_hyperparams(env_id, args.algo, hp_file)
        except ValueError as e:  # read_hyperparams_file's refusals (not YAML, not a mapping, unknown section)
            raise CLIError(_first_line(e)) from e
        hp_source = hp_file or hyperparams_path(env_id)
    _check_hyperparam_keys(args.algo, algo_cls, hyperparams, hp_source)
    overrides = _parse_params(args.params)
    _check_hyperparam_keys(args.algo, algo_cls, overrides, PARAMS_FLAG)
    eval_freq = args.eval_freq if args.eval_freq != AUTO else max(1, args.steps // 10)
    return _Prepared(
        algo_cls=algo_cls, dataset_label=dataset_label, dataset=dataset, md=md, env_id=env_id,
        score_dataset=None if mismatch else dataset, hp_file=hp_file, hp_source=hp_source,
        file_hyperparams=hyperparams, hyperparams={**hyperparams, **overrides}, overrides=overrides,
        eval_freq=eval_freq, resumed_from=resumed_from,
    )


def cmd_train(args: argparse.Namespace) -> int:
    _check_seeds_flags(args)
    _check_tuning_flags(args)
    prep = _prepare(args)
    if args.optimize:
        return _cmd_optimize(args, prep.algo_cls, prep.env_id, prep.dataset, prep.file_hyperparams, prep.hp_source,
                             prep.overrides, prep.eval_freq)
    if args.seeds is not None:
        return _train_seeds(args, prep)
    out_dir = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{prep.env_id}-{args.seed}")
    return _train_one(args, prep, out_dir)[0]


def _train_one(args: argparse.Namespace, prep: _Prepared, out_dir: str) -> tuple[int, str]:
    """One training run with ``args.seed`` into ``out_dir`` (numbered when it holds an earlier run): build (or load)
    the model, train, evaluate, write the model zip, the logs, the plot and ``results.json``, print the table.

    :return: the exit code (0, or 130 when interrupted) and the path of ``results.json``
    """
    algo_cls, env_id, dataset, hyperparams, overrides = (prep.algo_cls, prep.env_id, prep.dataset, prep.hyperparams,
                                                          prep.overrides)
    dataset_label, md, hp_file, eval_freq, resumed_from = (prep.dataset_label, prep.md, prep.hp_file, prep.eval_freq,
                                                           prep.resumed_from)
    env = _make_env(env_id, seed=args.seed)
    eval_env = _make_env(env_id, seed=args.seed + 1000)
    kwargs = dict(hyperparams)
    kwargs.setdefault("verbose", args.verbose)
    if args.device != AUTO:
        kwargs["device"] = args.device
    if args.tensorboard_log is not None:
        kwargs["tensorboard_log"] = args.tensorboard_log
    if resumed_from is None:
        model = _build_model(args.algo, algo_cls, env, dataset, args.seed, kwargs, prep.file_hyperparams,
                             prep.hp_source, overrides)
    else:
        model = _load_to_continue(resumed_from, algo_cls, env, dataset, kwargs, overrides)
    # recorded in the zip (and the checkpoints): `evaluate MODEL.zip` and `train -i MODEL.zip` need no --env, --dataset
    model.train_env_id = env_id
    model.train_dataset = _dataset_spec(args.dataset)

    # everything the user gave has been checked: only now is the run folder made
    out_dir, tb_dir = _open_run_folder(model, out_dir, args.verbose, args.overwrite)

    history: list[dict] = []
    eval_cb = _make_eval_callback(
        eval_env, prep.score_dataset, env_id, eval_freq, args.eval_episodes, history, args.log_interval
    )
    callbacks = [eval_cb]
    ood_cb = _make_ood_callback(eval_freq) if eval_freq > 0 else None
    if ood_cb is not None:
        callbacks.insert(0, ood_cb)
    if args.save_freq > 0:
        callbacks.append(_make_checkpoint_callback(args.save_freq, out_dir, args.verbose))

    previous_sigterm = _install_sigterm_handler()
    try:
        t0 = time.time()
        interrupted = _learn(model, args, algo_cls, env_id, dataset_label, eval_freq, out_dir, callbacks,
                             hyperparams, overrides)
        train_time = time.time() - t0
        if not interrupted and not (history and history[-1]["step"] == int(model.num_timesteps)):
            eval_cb.evaluate(final=True)  # logged like the periodic ones, also with --eval-freq 0
        # interrupted: no final evaluation, the last periodic one (if any) stands
        last = history[-1] if history else {}
        mean, std, score = last.get("mean_reward"), last.get("std_reward"), last.get("normalized_score")
        wall = time.time() - t0
        paths = _save_run(model, args, algo_cls, env_id, md, dataset_label, hp_file, hyperparams, overrides, tb_dir,
                          out_dir, history, mean, std, score, train_time, wall, interrupted)
    finally:
        if previous_sigterm is not None:
            import signal

            signal.signal(signal.SIGTERM, previous_sigterm)
    env.close()
    eval_env.close()
    model_path, csv_path, png_path, results_path = paths
    if interrupted:
        print(f"{PROG} train: interrupted after {model.num_timesteps} of {args.steps} gradient steps; "
              f"saved {model_path} and {results_path}", file=sys.stderr)
        return 130, results_path
    _print_table(
        f"{algo_cls.__name__} on {env_id}",
        [
            ("dataset", str(dataset_label if args.dataset == EMBEDDED else args.dataset)),
            ("gradient steps", str(args.steps)),
            ("seed", str(args.seed)),
            (f"return ({args.eval_episodes} episodes)", f"{mean:.1f} ± {std:.1f}"),
            ("normalized score", "n/a" if score is None else f"{score:.1f}"),
            ("wall time", f"{wall:.0f} s"),
        ],
    )
    print(f"model:   {model_path}")
    print(f"logs:    {csv_path} (TensorBoard: tensorboard --logdir {tb_dir})")
    print(f"plot:    {png_path}")
    print(f"results: {results_path}")
    return 0, results_path


def _check_seeds_flags(args: argparse.Namespace) -> None:
    """Refuse what ``--seeds`` cannot go with: ``--seed``, ``-i`` and ``--optimize``; and a seed given twice."""
    if args.seeds is None:
        return
    if "seed" in args.given:
        raise CLIError("--seed and --seeds are exclusive: --seeds K1 K2 ... trains one run per seed "
                       "(give the one seed as --seeds K, or drop --seeds)")
    if args.trained_agent is not None:
        raise CLIError("--seeds is not used with -i/--trained-agent (a saved model continues with its own seed): "
                       "drop --seeds")
    if args.optimize:
        raise CLIError("--seeds is not used with --optimize (every trial trains with --seed): drop --seeds")
    repeated = next((k for i, k in enumerate(args.seeds) if k in args.seeds[:i]), None)
    if repeated is not None:
        raise CLIError(f"--seeds: seed {repeated} is given twice; expected distinct seeds")


# what a `train --seeds` run writes at the top of its folder: a folder holding any of them holds an earlier run
_SEEDS_OUTPUTS = re.compile(r"seeds\.json|seed-\d+(_\d+)?")


def _seeds_out_dir(path: str, overwrite: bool) -> str:
    """The folder of a ``--seeds`` run: ``path``, unless it holds an earlier run (``seeds.json``, ``seed-<k>/`` or a
    single run's files) and ``--overwrite`` is not given: then the first free ``path_1``, ``path_2``, ..."""
    def taken(folder: str) -> bool:
        if not os.path.exists(folder):
            return False
        if not os.path.isdir(folder):
            return True
        return any(_SEEDS_OUTPUTS.fullmatch(name) or _RUN_OUTPUTS.fullmatch(name) for name in os.listdir(folder))

    if overwrite or not taken(path):
        return path
    base = os.path.normpath(path)
    n = 1
    while os.path.exists(f"{base}_{n}"):
        n += 1
    print(f"{path} exists: this run goes to {base}_{n}")
    return f"{base}_{n}"


def _mean_std(values: list[float | None]) -> dict[str, Any]:
    """Mean and sample standard deviation (ddof 1; None for one value) of the values that are not None."""
    import numpy as np

    known = [float(v) for v in values if v is not None]
    return {
        "n": len(known),
        "mean": float(np.mean(known)) if known else None,
        "std": float(np.std(known, ddof=1)) if len(known) > 1 else None,
    }


def _train_seeds(args: argparse.Namespace, prep: _Prepared) -> int:
    """``train --seeds K1 K2 ...``: the single-seed run (:func:`_train_one`) once per seed, one after another, into
    ``<out>/seed-<k>/``; then one summary table and ``<out>/seeds.json`` (each seed's results and their mean / std).
    An interrupted seed ends the command (exit code 130) after the summary of the seeds run so far.

    :return: the exit code
    """
    base = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{prep.env_id}-seeds")
    base = _seeds_out_dir(base, args.overwrite)
    runs: list[dict[str, Any]] = []
    code, error = 0, None
    print(f"Training {len(args.seeds)} seeds one after another ({', '.join(map(str, args.seeds))}) into {base}",
          flush=True)
    try:
        for seed in args.seeds:
            seed_args = argparse.Namespace(**vars(args))
            seed_args.seed = seed
            code, results_path = _train_one(seed_args, prep, os.path.join(base, f"seed-{seed}"))
            with open(results_path, encoding="utf-8") as f:
                results = json.load(f)
            runs.append({
                "seed": seed,
                "folder": os.path.dirname(results_path),
                "steps_done": results.get("steps_done"),
                "interrupted": results.get("interrupted"),
                "final_mean_return": results.get("final_mean_return"),
                "final_std_return": results.get("final_std_return"),
                "normalized_score": results.get("normalized_score"),
                "train_time_s": results.get("train_time_s"),
            })
            if code != 0:
                break
    except BaseException as e:  # a failed seed: the seeds done so far are still summarized, then the error goes on
        error = f"{type(e).__name__}: {_first_line(e)}"
        raise
    finally:
        if runs:
            _write_seeds_summary(args, prep, base, runs, complete=code == 0 and error is None
                                 and len(runs) == len(args.seeds), error=error)
    return code


def _write_seeds_summary(args: argparse.Namespace, prep: _Prepared, base: str, runs: list[dict[str, Any]],
                         complete: bool, error: str | None) -> None:
    """Write ``<base>/seeds.json`` and print the summary table of a ``--seeds`` run."""
    summary = {
        "algo": args.algo,
        "algo_class": prep.algo_cls.__name__,
        "env": prep.env_id,
        "dataset": prep.dataset_label if args.dataset == EMBEDDED else args.dataset,
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "seeds": list(args.seeds),
        "seeds_done": [run["seed"] for run in runs],
        "complete": complete,
        "error": error,
        "trained": "one after another",
        "runs": runs,
        # over the seeds' final evaluations (sample std, ddof 1)
        "final_mean_return": _mean_std([run["final_mean_return"] for run in runs]),
        "normalized_score": _mean_std([run["normalized_score"] for run in runs]),
        **provenance.run_record(PROG),
    }
    path = os.path.join(base, "seeds.json")
    _write_json(path, summary)

    def pm(mean: float | None, std: float | None) -> str:
        if mean is None:
            return "n/a"
        return f"{mean:.1f}" if std is None else f"{mean:.1f} ± {std:.1f}"

    rows = [(str(run["seed"]), pm(run["final_mean_return"], run["final_std_return"]),
             "n/a" if run["normalized_score"] is None else f"{run['normalized_score']:.1f}",
             os.path.relpath(run["folder"], base))
            for run in runs]
    ret, score = summary["final_mean_return"], summary["normalized_score"]
    rows.append((f"{ret['n']} seeds", pm(ret["mean"], ret["std"]), pm(score["mean"], score["std"]), "seeds.json"))
    done = "" if complete else f" ({len(runs)} of {len(args.seeds)} seeds done)"
    _print_seeds_table(f"{prep.algo_cls.__name__} on {prep.env_id}: {len(runs)} seeds{done}",
                       ("seed", f"return ({args.eval_episodes} episodes)", "normalized score", f"folder (in {base})"),
                       rows)
    print(f"seeds:   {path}")


def _print_seeds_table(title: str, header: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    """A table with a column per item of ``header`` (rich when installed, plain text otherwise)."""
    try:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=title, show_header=True, header_style="bold")
        for name in header:
            table.add_column(name, overflow="fold")  # a path is shown whole, folded, not cut with an ellipsis
        for row in rows:
            table.add_row(*row)
        Console().print(table)
    except ImportError:
        widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
        print(title)
        for row in (header, *rows):
            print("  " + "  ".join(f"{v:<{w}}" for v, w in zip(row, widths, strict=True)))


def _learn(model: Any, args: argparse.Namespace, algo_cls: type, env_id: str, dataset_label: str, eval_freq: int,
           out_dir: str, callbacks: list, hyperparams: dict[str, Any], overrides: dict[str, Any]) -> bool:
    """``model.learn`` for ``train``; Ctrl-C (or SIGTERM, see :func:`_install_sigterm_handler`) stops it.

    :return: whether it was interrupted
    """
    try:
        print(
            f"Training {algo_cls.__name__} on {env_id} for {args.steps} gradient steps "
            f"(dataset: {dataset_label}, seed {args.seed}, evaluation every {eval_freq} steps, run folder {out_dir})",
            flush=True,
        )
        if hyperparams:
            print("Hyperparameters: " + ", ".join(f"{k}={v}" for k, v in hyperparams.items())
                  + (f" ({PARAMS_FLAG}: {', '.join(overrides)})" if overrides else ""))
        if args.trained_agent is not None:
            print(f"Continuing {args.trained_agent} from gradient step {model.num_timesteps}", flush=True)
        model.learn(
            total_timesteps=args.steps, callback=callbacks, log_interval=args.log_interval,
            progress_bar=args.progress_bar, reset_num_timesteps=args.trained_agent is None,
        )
    except KeyboardInterrupt:
        print(f"\n{PROG} train: interrupted at gradient step {model.num_timesteps}: saving the model and the results",
              file=sys.stderr, flush=True)
        return True
    return False


def _save_run(model: Any, args: argparse.Namespace, algo_cls: type, env_id: str, md: dict[str, Any],
              dataset_label: str, hp_file: str | None, hyperparams: dict[str, Any], overrides: dict[str, Any],
              tb_dir: str, out_dir: str, history: list[dict], mean: float | None, std: float | None,
              score: float | None, train_time: float, wall: float, interrupted: bool) -> tuple[str, str, str, str]:
    """Write ``model.zip``, ``learning_curve.png`` and ``results.json`` into the run folder.

    :return: the paths of the model, the CSV log, the plot and the results
    """
    from sb3_cbear.hyperparams import hyperparams_path

    model_path = os.path.join(out_dir, "model.zip")
    model.save(model_path)
    csv_path = os.path.join(out_dir, "progress.csv")
    png_path = os.path.join(out_dir, "learning_curve.png")
    plot_learning_curve(csv_path, png_path, history, title=f"{algo_cls.__name__} on {env_id} (seed {args.seed})")
    results = {
        "algo": args.algo,
        "algo_class": algo_cls.__name__,
        "env": env_id,
        "dataset_env_id": md.get("env_id"),
        "dataset": dataset_label if args.dataset == EMBEDDED else args.dataset,
        "dataset_path": _resolve_dataset(args.dataset),
        "steps": args.steps,
        "steps_done": int(model.num_timesteps),
        "interrupted": interrupted,
        "seed": args.seed,
        "eval_episodes": args.eval_episodes,
        "final_mean_return": mean,
        "final_std_return": std,
        "normalized_score": score,
        "random_return": md.get("random_return"),
        "expert_return": md.get("expert_return"),
        "behavior_eval_return": md.get("behavior_eval_return"),
        "eval_history": history,
        "hyperparams": hyperparams,
        "hyperparams_file": None if args.trained_agent else hp_file or hyperparams_path(env_id),
        "hyperparams_overrides": overrides,
        "trained_agent": args.trained_agent,
        "tensorboard_log": tb_dir,
        "train_time_s": train_time,
        "wall_time_s": wall,
        **provenance.run_record(PROG),
    }
    results_path = os.path.join(out_dir, "results.json")
    _write_json(results_path, results)
    return model_path, csv_path, png_path, results_path


def _write_json(path: str, record: dict[str, Any]) -> None:
    """A run's results (``results.json``, ``seeds.json``) as indented JSON."""
    with open(path, "w", encoding="utf-8") as f:
        json.dump(_to_jsonable(record), f, indent=2)


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear train``."""
    p.add_argument("--algo", choices=ALGO_NAMES, default="cbear", action=_Given,
                   help="algorithm (with -i: the model's)")
    p.add_argument("--env", default=AUTO, help=f"Gymnasium env id; auto = the dataset's env_id attribute, else {DEFAULT_ENV} "
                   "(with -i: the env recorded in the model)")
    p.add_argument("--allow-env-mismatch", action="store_true", help=MISMATCH_HELP)
    p.add_argument(
        "--dataset",
        default=EMBEDDED, action=_Given,
        help="D4RL-layout HDF5 / npz file or a Minari dataset id; embedded = the packaged Pendulum-v1 medium dataset "
        "(with -i: the dataset recorded in the model)",
    )
    p.add_argument("-i", "--trained-agent", default=None, metavar="MODEL.zip",
                   help="continue training a saved model (rl-zoo's spelling): its algorithm, hyperparameters, env and "
                   "dataset come from the zip (-params, --env and --dataset replace them); -n more gradient steps are "
                   "counted on from its saved step count")
    p.add_argument("-n", "--n-timesteps", "--steps", dest="steps", type=_positive_int, default=DEFAULT_TRAIN_STEPS,
                   help="gradient steps (-n and --n-timesteps: rl-zoo's spelling)")
    p.add_argument("--seed", type=_seed, default=0, action=_Given, help="random seed")
    p.add_argument("--seeds", type=_seed, nargs="+", default=None, metavar="SEED",
                   help="train one run per SEED, one after another, each as --seed SEED would, into <out>/seed-<SEED>/ "
                   "(its model zip, results, logs and plot), then print a summary table and write <out>/seeds.json "
                   "(each seed's final evaluation, their mean and std); auto --out = runs/<algo>-<env>-seeds; "
                   "not with --seed, -i or --optimize")
    p.add_argument("--out", default=AUTO,
                   help="run folder; auto = runs/<algo>-<env>-<seed> (with --seeds: runs/<algo>-<env>-seeds). "
                   "A folder holding an earlier run (model.zip, "
                   "results.json, progress.csv or checkpoints) is kept: the run goes to <out>_1, <out>_2, ... "
                   "(the first free one)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into --out even when it holds an earlier run (its files are replaced)")
    p.add_argument(
        "--hyperparams",
        default=AUTO,
        help="YAML file with keys cbear/bear/hybrid; auto = the packaged sb3_cbear/hyperparams/<env>.yml",
    )
    p.add_argument(
        PARAMS_FLAG, "--params", dest="params", nargs="+", metavar="KEY:VALUE", default=None,
        help="override hyperparameters of the file (rl-zoo's spelling), each value read as YAML: "
        "-params batch_size:64 learning_rate:1e-4 'policy_kwargs:{net_arch: [64, 64]}'; keys are checked "
        "against the algorithm's constructor",
    )
    p.add_argument("--tensorboard-log", default=None, metavar="DIR",
                   help="TensorBoard folder (a sub-folder per run, named as the run folder); None: the run folder itself")
    p.add_argument("--eval-freq", type=_eval_freq, default=AUTO,
                   help="evaluate every K gradient steps (0: only at the end); auto = steps // 10")
    p.add_argument("--eval-episodes", type=_positive_int, default=10, help="episodes per evaluation")
    p.add_argument("--save-freq", type=_nonneg_int, default=0,
                   help="save checkpoint_<steps>.zip in the run folder every K gradient steps; 0 = only model.zip")
    p.add_argument("--log-interval", type=_positive_int, default=1000, help="dump the logs every K gradient steps")
    p.add_argument("--device", type=_device, default=AUTO, help="torch device: auto, cpu, cuda or cuda:N")
    p.add_argument(
        "--threads",
        type=_threads,
        default=1,
        help="torch CPU threads; 0 = torch's default. 1 is fastest for these small networks and never "
        "oversubscribes shared cores (measured: 24 vs 1.6 gradient steps/s with 2 threads on a busy 2-core machine)",
    )
    p.add_argument("--verbose", type=_nonneg_int, default=1, help="0: quiet, 1: log tables on stdout")
    p.add_argument("--no-progress-bar", dest="progress_bar", action="store_false",
                   help="hide the progress bar (shown by default)")
    _add_tuning_arguments(p)


COMMAND = Command(
    "train",
    help="train an offline agent on a dataset and evaluate it",
    description="""
    Train CBEAR, BEAR or HybridBEAR on an offline dataset (gradient steps only, the env is used for evaluation), with
    periodic evaluation, CSV + TensorBoard logs, the model zip, a learning-curve PNG and a results JSON in --out.
    Ctrl-C (or SIGTERM) stops training, saves model.zip and results.json and exits with code 130.
    """,
    add_arguments=_add_arguments,
    run=cmd_train,
)
add_parser = COMMAND.add_parser
