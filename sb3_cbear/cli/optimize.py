"""``train --optimize``: Optuna tuning (the options, the study run by this worker and its report). The search itself is
:mod:`sb3_cbear.tuning`'s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from typing import Any

from sb3_cbear.cli.arguments import AUTO, EMBEDDED, PROG, CLIError, TuningOption, nonneg_int, positive_int
from sb3_cbear.cli.files import refuse_own_input
from sb3_cbear.cli.output import print_table
from sb3_cbear.cli.params import build_cli_model, check_hyperparam_keys
from sb3_cbear.cli.runs import install_stop_handlers, make_run_dir, restore_signal_handlers, signals_deferred
from sb3_cbear.cli.shared import make_cli_env

TUNING_SAMPLERS = ("tpe", "random")  # sb3_cbear.tuning.SAMPLERS / PRUNERS (not imported here: Optuna is heavy)
TUNING_PRUNERS = ("median", "none")


def add_tuning_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group(
        "tuning (Optuna, rl-zoo's --optimize)",
        "With --optimize, train runs --n-trials Optuna trials instead of one run: each samples the algorithm's search "
        "space on top of the hyperparameters (file and -params), trains -n gradient steps, evaluates every --eval-freq "
        "steps (the pruner sees each evaluation) and scores the mean return at the end. --out is the study folder "
        "(not numbered: a later --optimize into it continues the study); the best trial's hyperparameters go to "
        "<out>/best_hyperparams.yml, which --hyperparams takes. Workers on several machines share one study "
        "through --storage URL and --study-name.",
    )
    g.add_argument("--optimize", "-optimize", "--optimize-hyperparameters", dest="optimize", action="store_true",
                   help="tune the hyperparameters with Optuna instead of training once")
    g.add_argument("--n-trials", type=positive_int, default=10, action=TuningOption,
                   help="trials this worker runs (each worker sharing a study runs its own)")
    g.add_argument("--n-jobs", type=positive_int, default=1, action=TuningOption,
                   help="trials this worker runs at once (threads; for many cores use several workers instead)")
    g.add_argument("--sampler", choices=TUNING_SAMPLERS, default="tpe", action=TuningOption,
                   help="Optuna sampler: tpe (multivariate TPE) or random; unseeded, so that workers draw different points")
    g.add_argument("--pruner", choices=TUNING_PRUNERS, default="median", action=TuningOption,
                   help="median: stop a trial whose evaluation is below the median of the earlier trials at that step "
                   "(after --n-startup-trials trials and the first third of -n); none: never")
    g.add_argument("--n-startup-trials", type=nonneg_int, default=5, action=TuningOption,
                   help="trials before TPE models the results and before the median pruner prunes")
    g.add_argument("--storage", default=AUTO, metavar="URL", action=TuningOption,
                   help="Optuna RDB storage URL (sqlite:///study.db, postgresql://user:password@host/db, "
                   "mysql+pymysql://...); auto = sqlite:///<out>/study.db")
    g.add_argument("--study-name", default=AUTO, action=TuningOption,
                   help="study to create or join in --storage; auto = <algo>-<env>")
    g.add_argument("--search-space", default=AUTO, metavar="FILE", action=TuningOption,
                   help="YAML search spaces (keys cbear/bear/hybrid); auto = the packaged "
                   "sb3_cbear/hyperparams/search_spaces.yml")
    p.set_defaults(tuning_given=(), given=frozenset())


def cmd_optimize(args: argparse.Namespace, algo_cls: type, env_id: str, dataset: Any, file_hyperparams: dict[str, Any],
                  hp_source: str | None, overrides: dict[str, Any], eval_freq: int) -> int:
    """``train --optimize``: join or create the Optuna study, run this worker's trials, write the best trial's
    hyperparameters (``best_hyperparams.yml``) and the trials table (``trials.csv``) into the study folder.

    Everything the user gave (search space, storage URL, hyperparameters) is checked before the folder is made.
    """
    from sb3_cbear import tuning

    out_dir = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{env_id}-optimize")
    default_storage = args.storage == AUTO
    storage_url = f"sqlite:///{os.path.abspath(os.path.join(out_dir, tuning.STUDY_FILE))}" if default_storage \
        else args.storage
    if not default_storage:
        tuning.check_storage_url(storage_url)
    study_name = args.study_name if args.study_name != AUTO else f"{args.algo}-{env_id}"
    space_path = tuning.SEARCH_SPACES_PATH if args.search_space == AUTO else args.search_space
    space = tuning.load_search_space(args.algo, space_path)
    check_hyperparam_keys(args.algo, algo_cls, space, space_path)
    tuning.check_space_values(space, algo_cls, args.algo, space_path, args.steps)
    sampler = tuning.make_sampler(args.sampler, seed=None, n_startup_trials=args.n_startup_trials)
    pruner = tuning.make_pruner(args.pruner, n_startup_trials=args.n_startup_trials, n_warmup_steps=args.steps // 3)
    base = {**file_hyperparams, **overrides}
    model_kwargs: dict[str, Any] = {} if args.device == AUTO else {"device": args.device}
    # the hyperparameters (file and -params) are checked as train checks them, with one model built here
    env = make_cli_env(env_id, seed=args.seed)
    model = build_cli_model(args.algo, algo_cls, env, dataset, args.seed, {**base, "verbose": 0, **model_kwargs},
                         file_hyperparams, hp_source, overrides)
    env.close()
    # A searched setting the configuration's parts do not read (the packaged space's entropy_weight under CBEAR's
    # "td3" backbone) would fail every trial: left out of the packaged space with a line saying so, refused in a
    # user's file.
    unread = {key: why for key, why in getattr(model, "settings_not_read", dict)().items() if key in space}
    for key, why in unread.items():
        if args.search_space != AUTO:
            raise CLIError(f"{space_path}: key {args.algo}.{key}: a setting of {why}, which this configuration does not "
                           "use; remove it from the search space")
        print(f"search space: {key} left out (a setting of {why}, which this configuration does not use)")
        del space[key]
    # a later --optimize into the study folder rewrites these two; never when they are this run's input
    inputs = {"--hyperparams": None if args.hyperparams == AUTO else args.hyperparams,
              "--search-space": None if args.search_space == AUTO else args.search_space,
              "--dataset": None if args.dataset == EMBEDDED else args.dataset}
    for name in (tuning.BEST_FILE, tuning.TRIALS_FILE):
        refuse_own_input(os.path.join(out_dir, name), inputs, "copy it elsewhere first, or choose another --out")

    # what every trial of the study must share (its returns do not compare otherwise): a worker that differs is refused
    attrs = {"algo": args.algo, "env_id": env_id, "n_timesteps": args.steps, "eval_episodes": args.eval_episodes,
             "dataset_sha256": tuning.dataset_fingerprint(dataset), "hyperparams": tuning.plain(base)}
    notes = {"dataset": os.path.abspath(args.dataset) if os.path.exists(args.dataset) else args.dataset}
    created = make_run_dir(out_dir)
    try:
        storage = tuning.make_storage(storage_url)
        study = tuning.open_study(storage, study_name, sampler, pruner, attrs, notes)
    except BaseException:
        if created is not None:  # refused: the folder this run made goes (a study folder it joined stays)
            shutil.rmtree(created, ignore_errors=True)
        raise
    config = tuning.TuningConfig(
        algo=args.algo, algo_cls=algo_cls, env_id=env_id, dataset=dataset, make_env=make_cli_env, base_hyperparams=base,
        search_space=space, search_space_path=space_path, n_timesteps=args.steps, eval_freq=eval_freq,
        eval_episodes=args.eval_episodes, seed=args.seed, model_kwargs=model_kwargs,
    )
    import optuna

    optuna.logging.set_verbosity(optuna.logging.INFO if args.verbose > 0 else optuna.logging.WARNING)
    tuning.quiet_interrupts()
    print(f"Tuning {algo_cls.__name__} on {env_id}: {args.n_trials} trial(s) of {args.steps} gradient steps in study "
          f"{study_name!r} ({tuning.shown_url(storage_url)}), {args.sampler} sampler, {args.pruner} pruner, "
          f"search space {space_path} ({', '.join(space)})", flush=True)
    interrupted = False
    t0 = time.time()
    # SIGTERM as Ctrl-C: the running trials (every thread's) stop at their next gradient step and are marked failed, not
    # left running; a second signal does not cut that short
    previous_handlers = install_stop_handlers(on_stop=config.stop.set)
    try:
        try:
            study.optimize(lambda trial: tuning.objective(trial, config), n_trials=args.n_trials, n_jobs=args.n_jobs,
                           gc_after_trial=True)
        except KeyboardInterrupt:  # the running trial is marked failed by Optuna; the finished ones stand
            interrupted = True
            print(f"\n{PROG} train --optimize: interrupted: writing the study's results so far", file=sys.stderr)
        with signals_deferred() as received:  # a signal does not cut the report's files short
            code = _report_study(args, study, storage_url, out_dir, env_id, time.time() - t0, interrupted)
    finally:
        restore_signal_handlers(previous_handlers)
    return 130 if received and code == 0 else code


def _report_study(args: argparse.Namespace, study: Any, storage_url: str, out_dir: str, env_id: str, wall: float,
                  interrupted: bool) -> int:
    """Print the study's counts and best trial, write ``trials.csv`` and ``best_hyperparams.yml``.

    :return: 130 when interrupted, 1 when no trial of the study has completed, else 0
    """
    from optuna.trial import TrialState

    from sb3_cbear import tuning

    trials = study.get_trials(deepcopy=False)
    counts = {state: sum(t.state == state for t in trials) for state in TrialState}
    csv_path = os.path.join(out_dir, tuning.TRIALS_FILE)
    tuning.write_trials_csv(study, csv_path)
    best = tuning.best_trial(study)
    print(f"study {study.study_name!r}: {len(trials)} trial(s): {counts[TrialState.COMPLETE]} complete, "
          f"{counts[TrialState.PRUNED]} pruned, {counts[TrialState.FAIL]} failed, {counts[TrialState.RUNNING]} running "
          f"(this worker: {wall:.0f} s)")
    print(f"trials:  {csv_path}")
    if best is None:
        print(f"{PROG} train --optimize: no trial of the study has completed: no {tuning.BEST_FILE} written",
              file=sys.stderr)
        return 130 if interrupted else 1
    best_path = os.path.join(out_dir, tuning.BEST_FILE)
    tuning.write_atomic(best_path, tuning.best_hyperparams_text(study, best, args.algo, storage_url, args.steps))
    print_table(
        f"best trial of {study.study_name!r}: trial {best.number}",
        [("mean return", f"{best.value:.1f}")] + [(k, f"{v:.4g}" if isinstance(v, float) else str(v))
                                                   for k, v in best.params.items()],
    )
    dataset = "" if args.dataset == EMBEDDED else f" --dataset {args.dataset}"
    print(f"best hyperparameters: {best_path}")
    print(f"train with them: {PROG} train --algo {args.algo} --env {env_id}{dataset} -n {args.steps} "
          f"--seed {args.seed} --hyperparams {best_path}")
    return 130 if interrupted else 0
