"""One seed's run of ``sb3-cbear train``: the model built (or loaded), its run folder, logger and callbacks, the
``learn`` call, the final evaluation and what the run writes (model zip, ``results.json``, plot). A single run is
:func:`train_one`; ``--seeds`` (:mod:`sb3_cbear.cli.seeds`) starts and finishes one run per seed around one
member-batched training.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from typing import Any

from sb3_cbear import provenance
from sb3_cbear.cli.arguments import AUTO, DEFAULT_TRAIN_STEPS, EMBEDDED, PARAMS_FLAG, PROG, CLIError, first_message_line
from sb3_cbear.cli.callbacks import make_checkpoint_callback, make_eval_callback, make_ood_callback
from sb3_cbear.cli.output import print_table, to_jsonable
from sb3_cbear.cli.params import build_cli_model
from sb3_cbear.cli.plotting import plot_learning_curve
from sb3_cbear.cli.runs import install_stop_handlers, open_run_folder, restore_signal_handlers, signals_deferred
from sb3_cbear.cli.shared import make_cli_env, resolve_dataset
from sb3_cbear.fileio import atomic_write_text


def _dataset_spec(spec: str) -> str:
    """The dataset as a zip records it: ``embedded``, an existing file as an absolute path, else (a Minari id) as given."""
    if spec == EMBEDDED or not os.path.exists(spec):
        return spec
    return os.path.abspath(spec)


def _load_to_continue(path: str, algo_cls: type, env: Any, dataset: Any, kwargs: dict[str, Any],
                      overrides: dict[str, Any]) -> Any:
    """Load the model of ``train -i`` with ``-params`` (and ``--verbose``, ``--device``, ``--tensorboard-log``) set
    at load; a refused one is a user error naming it."""
    try:
        return algo_cls.load(path, env=env, dataset=dataset, **kwargs)
    except (TypeError, ValueError) as e:
        message = first_message_line(e)
        key = next((k for k in overrides if re.search(rf"\b{re.escape(k)}\b", message)), None)
        if key is not None:
            raise CLIError(f"{PARAMS_FLAG}: key {key}: {message}") from e
        raise CLIError(f"-i {path}: {message}") from e


@dataclasses.dataclass
class Prepared:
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


@dataclasses.dataclass
class TrainingRun:
    """One seed's run of ``train`` under way (see :func:`start_run`)."""

    args: argparse.Namespace  # the command line, with this run's seed as ``args.seed``
    model: Any
    env: Any
    eval_env: Any
    out_dir: str
    tb_dir: str
    history: list[dict]  # the evaluations so far (step, mean, std, normalized score)
    eval_cb: Any
    callbacks: list


def start_run(args: argparse.Namespace, prep: Prepared, out_dir: str, member: bool = False) -> TrainingRun:
    """Build (or load) the model of ``args.seed``, make its run folder (numbered when ``out_dir`` holds an earlier
    run) with its logger, and its callbacks: evaluation, OOD monitor, checkpoints.

    :param member: a seed trained together with others (``--seeds``): its log gets its own training values from the
        stacked run (``train_together(..., member_loggers=)``) and a row per evaluation, and nothing goes to stdout
    """
    algo_cls, env_id, dataset, overrides = prep.algo_cls, prep.env_id, prep.dataset, prep.overrides
    env = make_cli_env(env_id, seed=args.seed)
    eval_env = make_cli_env(env_id, seed=args.seed + 1000)
    kwargs = dict(prep.hyperparams)
    kwargs.setdefault("verbose", args.verbose)
    if args.device != AUTO:
        kwargs["device"] = args.device
    if args.tensorboard_log is not None:
        kwargs["tensorboard_log"] = args.tensorboard_log
    if prep.resumed_from is None:
        model = build_cli_model(args.algo, algo_cls, env, dataset, args.seed, kwargs, prep.file_hyperparams,
                             prep.hp_source, overrides)
    else:
        if "seed" in args.given:  # reseeds the model's own stream (load's seed=...); else the saved stream goes on
            kwargs["seed"] = args.seed
        model = _load_to_continue(prep.resumed_from, algo_cls, env, dataset, kwargs, overrides)
    # recorded in the zip (and the checkpoints): `evaluate MODEL.zip` and `train -i MODEL.zip` need no --env, --dataset
    model.train_env_id = env_id
    model.train_dataset = _dataset_spec(args.dataset)

    # everything the user gave has been checked: only now is the run folder made
    inputs = {"-i": prep.resumed_from, "--dataset": resolve_dataset(args.dataset)}
    out_dir, tb_dir = open_run_folder(model, out_dir, 0 if member else args.verbose, args.overwrite, inputs,
                                       checkpoints=args.save_freq > 0)

    history: list[dict] = []
    eval_cb = make_eval_callback(
        eval_env, prep.score_dataset, env_id, prep.eval_freq, args.eval_episodes, history, args.log_interval,
        member=member,
    )
    callbacks = [eval_cb]
    ood_cb = make_ood_callback(prep.eval_freq) if prep.eval_freq > 0 else None
    if ood_cb is not None:
        callbacks.insert(0, ood_cb)
    if args.save_freq > 0:
        callbacks.append(make_checkpoint_callback(args.save_freq, out_dir, args.verbose))
    return TrainingRun(args=args, model=model, env=env, eval_env=eval_env, out_dir=out_dir, tb_dir=tb_dir, history=history,
                eval_cb=eval_cb, callbacks=callbacks)


@dataclasses.dataclass
class _Outcome:
    """What a finished run wrote and its last evaluation (see :func:`finish_run`)."""

    model_path: str
    csv_path: str
    png_path: str
    results_path: str
    mean: float | None
    std: float | None
    score: float | None
    wall: float
    interrupted: bool  # stopped by a signal: in training, or during the final save (see signals_deferred)


def finish_run(run: TrainingRun, prep: Prepared, train_time: float, t0: float, interrupted: bool,
                together: list[int] | None = None) -> _Outcome:
    """The final evaluation (unless interrupted, or the last periodic one was at the last step), then the model zip,
    the plot and ``results.json``, which a second signal does not cut short (:func:`signals_deferred`); the run's
    envs are closed.

    :param interrupted: training was stopped by a signal
    :param together: the seeds this one was trained with as one member-batched run, or None (trained alone)
    :return: what was written; ``interrupted`` also when a signal arrived during the save
    """
    model, history = run.model, run.history
    try:
        if not interrupted and not (history and history[-1]["step"] == int(model.num_timesteps)):
            run.eval_cb.evaluate(final=True)  # logged like the periodic ones, also with --eval-freq 0
        # interrupted: no final evaluation, the last periodic one (if any) stands
        last = history[-1] if history else {}
        mean, std, score = last.get("mean_reward"), last.get("std_reward"), last.get("normalized_score")
        wall = time.time() - t0
        with signals_deferred() as received:
            paths = _save_run(model, run.args, prep.algo_cls, prep.env_id, prep.md, prep.dataset_label, prep.hp_file,
                              prep.hyperparams, prep.overrides, run.tb_dir, run.out_dir, history, mean, std, score,
                              train_time, wall, interrupted, together)
    finally:
        run.env.close()
        run.eval_env.close()
    return _Outcome(*paths, mean=mean, std=std, score=score, wall=wall, interrupted=interrupted or bool(received))


def train_one(args: argparse.Namespace, prep: Prepared, out_dir: str) -> tuple[int, str]:
    """One training run with ``args.seed`` into ``out_dir`` (numbered when it holds an earlier run): build (or load)
    the model, train, evaluate, write the model zip, the logs, the plot and ``results.json``, print the table.

    :return: the exit code (0, or 130 when interrupted) and the path of ``results.json``
    """
    run = start_run(args, prep, out_dir)
    model = run.model
    previous_handlers = install_stop_handlers()
    try:
        t0 = time.time()
        interrupted = _learn(model, args, prep.algo_cls, prep.env_id, prep.dataset_label, prep.eval_freq, run.out_dir,
                             run.callbacks, prep.hyperparams, prep.overrides)
        outcome = finish_run(run, prep, time.time() - t0, t0, interrupted)
    finally:
        restore_signal_handlers(previous_handlers)
    if outcome.interrupted:
        print(f"{PROG} train: interrupted after {model.num_timesteps} of {args.steps} gradient steps; "
              f"saved {outcome.model_path} and {outcome.results_path}", file=sys.stderr)
        return 130, outcome.results_path
    print_table(
        f"{prep.algo_cls.__name__} on {prep.env_id}",
        [
            ("dataset", str(prep.dataset_label if args.dataset == EMBEDDED else args.dataset)),
            ("gradient steps", str(args.steps)),
            ("seed", str(args.seed)),
            (f"return ({args.eval_episodes} episodes)", f"{outcome.mean:.1f} ± {outcome.std:.1f}"),
            ("normalized score", "n/a" if outcome.score is None else f"{outcome.score:.1f}"),
            ("wall time", f"{outcome.wall:.0f} s"),
        ],
    )
    print(f"model:   {outcome.model_path}")
    print(f"logs:    {outcome.csv_path} (TensorBoard: tensorboard --logdir {run.tb_dir})")
    print(f"plot:    {outcome.png_path}")
    print(f"results: {outcome.results_path}")
    if args.steps == DEFAULT_TRAIN_STEPS and prep.resumed_from is None:
        print(f"a short first run: train longer with -n (e.g. {PROG} train -n 20000), or go on from this model with "
              f"{PROG} train -i {outcome.model_path} -n 20000")
    return 0, outcome.results_path


def print_hyperparameters(hyperparams: dict[str, Any], overrides: dict[str, Any]) -> None:
    """The run's hyperparameters on one line, naming those ``-params`` set."""
    if hyperparams:
        print("Hyperparameters: " + ", ".join(f"{k}={v}" for k, v in hyperparams.items())
              + (f" ({PARAMS_FLAG}: {', '.join(overrides)})" if overrides else ""))


def _learn(model: Any, args: argparse.Namespace, algo_cls: type, env_id: str, dataset_label: str, eval_freq: int,
           out_dir: str, callbacks: list, hyperparams: dict[str, Any], overrides: dict[str, Any]) -> bool:
    """``model.learn`` for ``train``; Ctrl-C (or SIGTERM, see :func:`install_stop_handlers`) stops it.

    :return: whether it was interrupted
    """
    try:
        print(
            f"Training {algo_cls.__name__} on {env_id} for {args.steps} gradient steps "
            f"(dataset: {dataset_label}, seed {args.seed}, evaluation every {eval_freq} steps, run folder {out_dir})",
            flush=True,
        )
        print_hyperparameters(hyperparams, overrides)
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
              score: float | None, train_time: float, wall: float, interrupted: bool,
              together: list[int] | None = None) -> tuple[str, str, str, str]:
    """Write ``model.zip``, ``learning_curve.png`` and ``results.json`` into the run folder.

    :param together: the seeds trained with this one as one member-batched run (None: trained alone)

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
        "dataset_path": resolve_dataset(args.dataset),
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
        "trained_together_with": together,
        "train_time_s": train_time,
        "wall_time_s": wall,
        **provenance.run_record(PROG),
    }
    results_path = os.path.join(out_dir, "results.json")
    write_json(results_path, results)
    return model_path, csv_path, png_path, results_path


def write_json(path: str, record: dict[str, Any]) -> None:
    """A run's results (``results.json``, ``seeds.json``) as indented JSON, written atomically: a crash or a signal
    leaves the previous file or the new one, never half of it.

    :param path: the file to write
    :param record: the results (made JSON-safe by :func:`to_jsonable`)
    """
    atomic_write_text(path, json.dumps(to_jsonable(record), indent=2))

