"""``sb3-cbear train``: one training run (:mod:`sb3_cbear.cli.training_run`), one per seed with ``--seeds``
(:mod:`sb3_cbear.cli.seeds`: together as one member-batched run, or one after another), or, with ``--optimize``, a
tuning study (:mod:`sb3_cbear.cli.optimize`)."""

from __future__ import annotations

import argparse
import os

from sb3_cbear import algorithm_class
from sb3_cbear.cli.arguments import (
    ALGO_NAMES,
    AUTO,
    DEFAULT_ENV,
    DEFAULT_TRAIN_STEPS,
    EMBEDDED,
    MISMATCH_HELP,
    PARAMS_FLAG,
    CLIError,
    Command,
    Given,
    check_device,
    check_device_setting,
    device_arg,
    eval_freq_arg,
    first_message_line,
    nonneg_int,
    positive_int,
    seed_arg,
    threads_arg,
)
from sb3_cbear.cli.models import check_model_file, detect_algo, saved_data
from sb3_cbear.cli.optimize import add_tuning_arguments, cmd_optimize
from sb3_cbear.cli.params import check_hyperparam_keys, parse_params
from sb3_cbear.cli.seeds import check_seeds_flags, train_cli_seeds
from sb3_cbear.cli.shared import dataset_metadata, env_mismatch, load_cli_dataset
from sb3_cbear.cli.training_run import Prepared, train_one


def _resume_settings(args: argparse.Namespace) -> str:
    """``train -i MODEL.zip``: take the algorithm, the env, the dataset and the seed the zip records, unless typed
    (a typed ``--seed`` restarts the model's random stream from it, see :func:`sb3_cbear.cli.training_run.start_run`).

    :return: the model's path
    :raises CLIError: not a model, another algorithm than ``--algo``, no dataset recorded and none given, or
        ``--hyperparams`` (the hyperparameters are the model's)
    """
    path = args.trained_agent
    check_model_file(path)
    if args.hyperparams != AUTO:
        raise CLIError(f"-i {path}: the hyperparameters are the saved model's; change some with -params, "
                       "not --hyperparams")
    data = saved_data(path)
    algo = detect_algo(path)
    if algo is None:
        raise CLIError(f"-i {path}: not a saved sb3-cbear model (no CBEAR, BEAR or HybridBEAR policy in its data)")
    if "algo" in args.given and args.algo != algo:
        raise CLIError(f"-i {path}: a {algo} model cannot be continued as --algo {args.algo}")
    args.algo = algo
    if "seed" not in args.given:  # the run goes on with the model's own random stream: record the model's seed
        saved_seed = data.get("seed")
        if isinstance(saved_seed, int) and not isinstance(saved_seed, bool) and 0 <= saved_seed < 2**32:
            args.seed = saved_seed
    if args.env == AUTO and isinstance(data.get("train_env_id"), str):
        args.env = data["train_env_id"]
    if "dataset" not in args.given:
        recorded = data.get("train_dataset")
        if not isinstance(recorded, str) or not recorded:
            raise CLIError(f"-i {path}: the model records no dataset (it was not saved by sb3-cbear train): "
                           "pass --dataset")
        args.dataset = recorded
    return path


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


def _prepare(args: argparse.Namespace) -> Prepared:
    """Check the command line and load what every run of it shares (nothing is written yet).

    :raises CLIError: a refused option, hyperparameter file or key
    """
    from sb3_cbear.hyperparams import hyperparams_path, load_hyperparams

    resumed_from = _resume_settings(args) if args.trained_agent is not None else None
    if args.device != AUTO:
        check_device(args.device)
    if args.threads > 0:
        import torch

        torch.set_num_threads(args.threads)
    algo_cls = algorithm_class(args.algo)
    dataset_label = EMBEDDED + " (pendulum-medium.hdf5)" if args.dataset == EMBEDDED else args.dataset
    dataset = load_cli_dataset(args.dataset)
    md = dataset_metadata(dataset)
    env_id = args.env
    if env_id == AUTO:
        env_id = str(md.get("env_id") or DEFAULT_ENV)
    mismatch = env_mismatch(env_id, dataset, args.dataset, args.allow_env_mismatch)
    hp_file = None if args.hyperparams == AUTO else args.hyperparams
    if resumed_from is not None:  # the hyperparameters are the saved model's (-params may change some)
        hyperparams, hp_source = {}, None
    else:
        try:
            hyperparams = load_hyperparams(env_id, args.algo, hp_file)
        except ValueError as e:  # read_hyperparams_file's refusals (not YAML, not a mapping, unknown section)
            raise CLIError(first_message_line(e)) from e
        hp_source = hp_file or hyperparams_path(env_id)
    check_hyperparam_keys(args.algo, algo_cls, hyperparams, hp_source)
    overrides = parse_params(args.params)
    check_hyperparam_keys(args.algo, algo_cls, overrides, PARAMS_FLAG)
    if args.device == AUTO:  # a typed --device replaces the file's and -params' device
        if "device" in overrides:
            check_device_setting(overrides["device"], f"{PARAMS_FLAG}: key device")
        elif "device" in hyperparams:
            check_device_setting(hyperparams["device"], f"{hp_source}: key {args.algo}.device")
    eval_freq = args.eval_freq if args.eval_freq != AUTO else max(1, args.steps // 10)
    return Prepared(
        algo_cls=algo_cls, dataset_label=dataset_label, dataset=dataset, md=md, env_id=env_id,
        score_dataset=None if mismatch else dataset, hp_file=hp_file, hp_source=hp_source,
        file_hyperparams=hyperparams, hyperparams={**hyperparams, **overrides}, overrides=overrides,
        eval_freq=eval_freq, resumed_from=resumed_from,
    )


def cmd_train(args: argparse.Namespace) -> int:
    check_seeds_flags(args)
    _check_tuning_flags(args)
    prep = _prepare(args)
    if args.optimize:
        return cmd_optimize(args, prep.algo_cls, prep.env_id, prep.dataset, prep.file_hyperparams, prep.hp_source,
                             prep.overrides, prep.eval_freq)
    if args.seeds is not None:
        return train_cli_seeds(args, prep)
    out_dir = args.out if args.out != AUTO else os.path.join("runs", f"{args.algo}-{prep.env_id}-{args.seed}")
    return train_one(args, prep, out_dir)[0]


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear train``."""
    p.add_argument("--algo", choices=ALGO_NAMES, default="cbear", action=Given,
                   help="algorithm (with -i: the model's)")
    p.add_argument("--env", default=AUTO, help=f"Gymnasium env id; auto = the dataset's env_id attribute, else {DEFAULT_ENV} "
                   "(with -i: the env recorded in the model)")
    p.add_argument("--allow-env-mismatch", action="store_true", help=MISMATCH_HELP)
    p.add_argument(
        "--dataset",
        default=EMBEDDED, action=Given,
        help="D4RL-layout HDF5 / npz file or a Minari dataset id; embedded = the packaged Pendulum-v1 medium dataset "
        "(with -i: the dataset recorded in the model)",
    )
    p.add_argument("-i", "--trained-agent", default=None, metavar="MODEL.zip",
                   help="continue training a saved model (rl-zoo's spelling): its algorithm, hyperparameters, env and "
                   "dataset come from the zip (-params, --env and --dataset replace them); -n more gradient steps are "
                   "counted on from its saved step count")
    p.add_argument("-n", "--n-timesteps", "--steps", dest="steps", type=positive_int, default=DEFAULT_TRAIN_STEPS,
                   help="gradient steps (-n and --n-timesteps: rl-zoo's spelling)")
    p.add_argument("--seed", type=seed_arg, default=0, action=Given,
                   help="random seed (with -i: the model's; a --seed given restarts the model's random stream from it, "
                   "without it the saved stream goes on, as an uninterrupted run would)")
    p.add_argument("--seeds", type=seed_arg, nargs="+", default=None, metavar="SEED",
                   help="train one run per SEED into <out>/seed-<SEED>/ (its model zip, results, training and "
                   "evaluation log and plot), then print a summary table and write <out>/seeds.json (each seed's final "
                   "evaluation, their mean and std); auto --out = runs/<algo>-<env>-seeds; not with --seed, -i or "
                   "--optimize. The seeds train together, as one member-batched run (each seed its --seed run within "
                   "float32 rounding; <out>/progress.csv logs the seeds' mean training values)")
    p.add_argument("--sequential", action="store_true",
                   help="with --seeds: train the seeds one after another instead, each exactly (bit for bit) its "
                   "--seed run")
    p.add_argument("--out", default=AUTO,
                   help="run folder; auto = runs/<algo>-<env>-<seed> (with --seeds: runs/<algo>-<env>-seeds). "
                   "A folder holding an earlier run (model.zip, "
                   "results.json, progress.csv, learning_curve.png or checkpoints) is kept: the run goes to <out>_1, "
                   "<out>_2, ... (the first free one)")
    p.add_argument("--overwrite", action="store_true",
                   help="write into --out even when it holds an earlier run (its files are replaced; never the run's "
                   "own -i model or dataset)")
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
    p.add_argument("--eval-freq", type=eval_freq_arg, default=AUTO,
                   help="evaluate every K gradient steps (0: only at the end); auto = steps // 10")
    p.add_argument("--eval-episodes", type=positive_int, default=10, help="episodes per evaluation")
    p.add_argument("--save-freq", type=nonneg_int, default=0,
                   help="save checkpoint_<steps>.zip in the run folder every K gradient steps; 0 = only model.zip")
    p.add_argument("--log-interval", type=positive_int, default=1000, help="dump the logs every K gradient steps")
    p.add_argument("--device", type=device_arg, default=AUTO, help="torch device: auto, cpu, cuda or cuda:N")
    p.add_argument(
        "--threads",
        type=threads_arg,
        default=1,
        help="torch CPU threads; 0 = torch's default. 1 is fastest for these small networks and never "
        "oversubscribes shared cores (measured: 24 vs 1.6 gradient steps/s with 2 threads on a busy 2-core machine)",
    )
    p.add_argument("--verbose", type=nonneg_int, default=1, help="0: quiet, 1: log tables on stdout")
    p.add_argument("--no-progress-bar", dest="progress_bar", action="store_false",
                   help="hide the progress bar (shown by default)")
    add_tuning_arguments(p)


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
