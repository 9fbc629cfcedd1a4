"""``sb3-cbear train --seeds K1 K2 ...``: one run per seed into ``<out>/seed-<k>/``, then a summary table and
``<out>/seeds.json``. The seeds train together by default, as the members of one member-batched run
(:func:`sb3_cbear.common.stacking.train_together`); ``--sequential`` trains them one after another, each exactly the
``--seed`` run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from typing import Any

from sb3_cbear import provenance
from sb3_cbear.cli.arguments import AUTO, EMBEDDED, PROG, CLIError, first_message_line
from sb3_cbear.cli.runs import (
    RUN_OUTPUTS,
    install_stop_handlers,
    open_logger,
    restore_signal_handlers,
    signals_deferred,
)
from sb3_cbear.cli.training_run import (
    Prepared,
    TrainingRun,
    finish_run,
    print_hyperparameters,
    start_run,
    train_one,
    write_json,
)


def check_seeds_flags(args: argparse.Namespace) -> None:
    """Refuse what ``--seeds`` cannot go with: ``--seed``, ``-i`` and ``--optimize``; a seed given twice; and
    ``--sequential`` without ``--seeds``."""
    if args.seeds is None:
        if args.sequential:
            raise CLIError("--sequential says how --seeds trains its seeds: add --seeds K1 K2 ..., or drop --sequential")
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
        return any(_SEEDS_OUTPUTS.fullmatch(name) or RUN_OUTPUTS.fullmatch(name) for name in os.listdir(folder))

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


def train_cli_seeds(args: argparse.Namespace, prep: Prepared) -> int:
    """``train --seeds K1 K2 ...`` into ``<out>/seed-<k>/`` (each seed's model zip, results, logs and plot); then one
    summary table and ``<out>/seeds.json`` (each seed's results and their mean / std). Together by default
    (:func:`_train_together`), one after another with ``--sequential`` (:func:`_train_sequentially`).

    :return: the exit code (0, or 130 when interrupted)
    """
    base = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{prep.env_id}-seeds")
    base = _seeds_out_dir(base, args.overwrite)
    if args.sequential or len(args.seeds) == 1:
        return _train_sequentially(args, prep, base)
    return _train_together(args, prep, base)


def _seed_args(args: argparse.Namespace, seed: int) -> argparse.Namespace:
    seed_args = argparse.Namespace(**vars(args))
    seed_args.seed = seed
    return seed_args


def _seed_record(seed: int, results_path: str) -> dict[str, Any]:
    """A seed's line of ``seeds.json``, from its ``results.json``."""
    with open(results_path, encoding="utf-8") as f:
        results = json.load(f)
    return {
        "seed": seed,
        "folder": os.path.dirname(results_path),
        "steps_done": results.get("steps_done"),
        "interrupted": results.get("interrupted"),
        "final_mean_return": results.get("final_mean_return"),
        "final_std_return": results.get("final_std_return"),
        "normalized_score": results.get("normalized_score"),
        "train_time_s": results.get("train_time_s"),
    }


def _train_sequentially(args: argparse.Namespace, prep: Prepared, base: str) -> int:
    """The single-seed run (:func:`train_one`) once per seed, one after another. An interrupted seed ends the
    command (exit code 130) after the summary of the seeds run so far."""
    runs: list[dict[str, Any]] = []
    code, error = 0, None
    print(f"Training {len(args.seeds)} seeds one after another ({', '.join(map(str, args.seeds))}) into {base}",
          flush=True)
    try:
        for seed in args.seeds:
            code, results_path = train_one(_seed_args(args, seed), prep, os.path.join(base, f"seed-{seed}"))
            runs.append(_seed_record(seed, results_path))
            if code != 0:
                break
    except BaseException as e:  # a failed seed: the seeds done so far are still summarized, then the error goes on
        error = f"{type(e).__name__}: {first_message_line(e)}"
        raise
    finally:
        if runs and _write_seeds_summary(args, prep, base, runs, complete=code == 0 and error is None
                                         and len(runs) == len(args.seeds), error=error, trained="one after another"):
            code = 130  # a signal during the summary's write
    return code


def _segment_steps(args: argparse.Namespace, eval_freq: int) -> int:
    """Gradient steps between the members' callbacks: every evaluation and checkpoint falls on a segment's end, where
    each member's model is its own (the gcd of the periods that are set). The group's log rows need no segment end:
    the stacked run writes them at every ``--log-interval`` step itself."""
    periods = [p for p in (eval_freq, args.save_freq) if p > 0]
    return math.gcd(*periods) if periods else args.steps


def _train_together(args: argparse.Namespace, prep: Prepared, base: str) -> int:
    """The seeds as the members of one member-batched run: each seed's model, run folder, evaluations, checkpoints and
    training values (losses, Q, classifier accuracy: its ``progress.csv``) are its own, as in its ``--seed`` run; the
    members' means of the training values go to ``<out>/progress.csv``. Member k equals its ``--seed`` run within
    float32 rounding (its random stream exactly). Ctrl-C stops every seed at the same step; each is saved."""
    from sb3_cbear.common.stacking import train_together

    seeds = list(args.seeds)
    runs: list[TrainingRun] = []
    try:
        for seed in seeds:
            runs.append(start_run(_seed_args(args, seed), prep, os.path.join(base, f"seed-{seed}"), member=True))
    except BaseException:
        for run in runs:
            run.env.close()
            run.eval_env.close()
        raise
    group_logger, tb_dir = open_logger(base, args.verbose, runs[0].model.tensorboard_log)
    models = [run.model for run in runs]
    segment = _segment_steps(args, prep.eval_freq)
    print(f"Training {len(seeds)} seeds together as one member-batched run ({', '.join(map(str, seeds))}) into {base}"
          f" for {args.steps} gradient steps each (dataset: {prep.dataset_label}, evaluation every {prep.eval_freq} "
          "steps)", flush=True)
    print_hyperparameters(prep.hyperparams, prep.overrides)
    interrupted, open_runs = False, list(runs)
    previous_handlers = install_stop_handlers()
    t0 = time.time()
    try:
        try:
            train_together(models, args.steps, log_interval=args.log_interval, progress_bar=args.progress_bar,
                           callbacks=[run.callbacks for run in runs], callback_every=segment, logger=group_logger,
                           member_loggers=[model.logger for model in models])
        except KeyboardInterrupt:
            interrupted = True
            print(f"\n{PROG} train: interrupted at gradient step {models[0].num_timesteps}: saving the {len(seeds)} "
                  "models and their results", file=sys.stderr, flush=True)
        train_time = time.time() - t0
        records = []
        for seed, run in zip(seeds, runs, strict=True):
            open_runs.remove(run)  # its envs are closed by finish_run, whatever happens there
            outcome = finish_run(run, prep, train_time, t0, interrupted, together=seeds)
            # a signal during a seed's save: the seeds after it are saved without their final evaluation
            interrupted = interrupted or outcome.interrupted
            records.append(_seed_record(seed, outcome.results_path))
    finally:
        restore_signal_handlers(previous_handlers)
        group_logger.close()
        for run in open_runs:  # an error: the runs not finished close their envs
            run.env.close()
            run.eval_env.close()
    signalled = _write_seeds_summary(args, prep, base, records, complete=not interrupted, error=None,
                                     trained="together (one member-batched run)", log=os.path.join(base, "progress.csv"),
                                     tensorboard=tb_dir)
    if interrupted or signalled:
        print(f"{PROG} train: interrupted after {models[0].num_timesteps} of {args.steps} gradient steps; "
              f"saved every seed's model.zip and results.json in {base}", file=sys.stderr)
        return 130
    return 0


def _write_seeds_summary(args: argparse.Namespace, prep: Prepared, base: str, runs: list[dict[str, Any]],
                         complete: bool, error: str | None, trained: str, log: str | None = None,
                         tensorboard: str | None = None) -> bool:
    """Write ``<base>/seeds.json`` (a second signal does not cut it short: :func:`signals_deferred`) and print the
    summary table of a ``--seeds`` run.

    :param trained: how the seeds were trained ("one after another", "together (one member-batched run)")
    :param log: the group's log of training values (the members' means; each seed's are in its own folder), when
        trained together
    :param tensorboard: the group log's TensorBoard folder
    :return: whether a signal arrived while ``seeds.json`` was written (the caller exits as interrupted)
    """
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
        "trained": trained,
        "training_log": log,  # trained together: the members' mean training values (each seed's log: its own)
        "training_tensorboard": tensorboard,
        "runs": runs,
        # over the seeds' final evaluations (sample std, ddof 1)
        "final_mean_return": _mean_std([run["final_mean_return"] for run in runs]),
        "normalized_score": _mean_std([run["normalized_score"] for run in runs]),
        **provenance.run_record(PROG),
    }
    path = os.path.join(base, "seeds.json")
    with signals_deferred() as received:
        write_json(path, summary)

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
    if log is not None:
        print(f"logs:    {log} (the members' mean training values; each seed's folder: its own values and evaluations)")
    return bool(received)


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

