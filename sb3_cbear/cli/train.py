"""``sb3-cbear train``: one training run (or, with ``--optimize``, a tuning study; see :mod:`sb3_cbear.cli.optimize`)."""

from __future__ import annotations

import argparse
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
from sb3_cbear.cli.runs import _install_sigterm_handler, _open_run_folder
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


def cmd_train(args: argparse.Namespace) -> int:
    from sb3_cbear.hyperparams import hyperparams_path, load_hyperparams

    _check_tuning_flags(args)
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
    score_dataset = None if mismatch else dataset  # its references are another task's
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
    file_hyperparams = hyperparams
    hyperparams = {**hyperparams, **overrides}
    eval_freq = args.eval_freq if args.eval_freq != AUTO else max(1, args.steps // 10)
    if args.optimize:
        return _cmd_optimize(args, algo_cls, env_id, dataset, file_hyperparams, hp_source, overrides, eval_freq)
    out_dir = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{env_id}-{args.seed}")

    env = _make_env(env_id, seed=args.seed)
    eval_env = _make_env(env_id, seed=args.seed + 1000)
    kwargs = dict(hyperparams)
    kwargs.setdefault("verbose", args.verbose)
    if args.device != AUTO:
        kwargs["device"] = args.device
    if args.tensorboard_log is not None:
        kwargs["tensorboard_log"] = args.tensorboard_log
    if resumed_from is None:
        model = _build_model(args.algo, algo_cls, env, dataset, args.seed, kwargs, file_hyperparams, hp_source,
                             overrides)
    else:
        model = _load_to_continue(resumed_from, algo_cls, env, dataset, kwargs, overrides)
    # recorded in the zip (and the checkpoints): `evaluate MODEL.zip` and `train -i MODEL.zip` need no --env, --dataset
    model.train_env_id = env_id
    model.train_dataset = _dataset_spec(args.dataset)

    # everything the user gave has been checked: only now is the run folder made
    out_dir, tb_dir = _open_run_folder(model, out_dir, args.verbose, args.overwrite)

    history: list[dict] = []
    eval_cb = _make_eval_callback(
        eval_env, score_dataset, env_id, eval_freq, args.eval_episodes, history, args.log_interval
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
        return 130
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
    return 0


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
        "git_commit": provenance.git_commit(),
        "machine": provenance.machine(),
        "command": provenance.command_line(PROG),
        "date": provenance.local_now(),
    }
    results_path = os.path.join(out_dir, "results.json")
    with open(results_path, "w", encoding="utf-8") as f:
        json.dump(_to_jsonable(results), f, indent=2)
    return model_path, csv_path, png_path, results_path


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
    p.add_argument("--seed", type=_seed, default=0, help="random seed")
    p.add_argument("--out", default=AUTO,
                   help="run folder; auto = runs/<algo>-<env>-<seed>. A folder holding an earlier run (model.zip, "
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
