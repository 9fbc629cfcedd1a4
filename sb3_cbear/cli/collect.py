"""``sb3-cbear collect``: record an offline dataset (the logic is :func:`sb3_cbear.collect.collect`)."""

from __future__ import annotations

import argparse

from sb3_cbear.cli.arguments import (
    AUTO,
    DEFAULT_ENV,
    CLIError,
    Command,
    nonneg_int,
    positive_int,
    probability_arg,
    seed_arg,
)
from sb3_cbear.cli.files import OVERWRITE_HELP, check_output_file

# sb3_cbear.collect.DATASET_KINDS (tests/test_collect_kinds.py checks that they agree), written out here because
# that module imports gymnasium, which the command line imports only once a command runs
DATASET_KINDS = ("medium", "medium-replay", "medium-expert", "expert")
DEFAULT_STEPS = 100_000
DEFAULT_EPSILON = 0.1


def _recording_settings(args: argparse.Namespace) -> tuple[int, float]:
    """``--steps`` and ``--epsilon``, their defaults filled in; refused when given with medium-replay, whose rows
    and actions are the SAC replay buffer's (a setting that would be silently ignored)."""
    given = [flag for flag, name in (("--steps", "steps"), ("--epsilon", "epsilon")) if hasattr(args, name)]
    if args.dataset_kind == "medium-replay" and given:
        raise CLIError(f"{' and '.join(given)} do{'es' if len(given) == 1 else ''} not apply to --dataset-kind "
                       "medium-replay: its rows are the SAC replay buffer's until the medium checkpoint")
    return getattr(args, "steps", DEFAULT_STEPS), getattr(args, "epsilon", DEFAULT_EPSILON)


def cmd_collect(args: argparse.Namespace) -> int:
    from sb3_cbear.collect import check_dataset_kind, collect  # collect checks every input before SAC trains
    from sb3_cbear.hyperparams import env_key

    check_dataset_kind(args.dataset_kind, args.policy, args.medium_mix)  # before the settings it makes moot
    steps, epsilon = _recording_settings(args)
    stem = env_key(args.env)
    quality = {"sac": args.dataset_kind, "random": "random"}.get(args.policy, "policy")
    out = args.out
    if out == AUTO:
        out = f"sb3cbear/{stem}-{quality}-v0" if args.format == "minari" else f"{stem}-{quality}.hdf5"
    if args.format == "minari":
        if args.overwrite:  # collect() refuses an existing id: Minari never replaces a dataset
            raise CLIError("--overwrite applies to --format d4rl files; a Minari dataset is never replaced: "
                           "choose another dataset id or version")
    else:  # before any SAC training is spent
        policy_file = None if args.policy in ("sac", "random") else args.policy
        check_output_file(out, args.overwrite, {"--policy": policy_file}, f"{stem}-{quality}.hdf5")
    collect(
        args.env,
        policy=args.policy,
        steps=steps,
        epsilon=epsilon,
        out=out,
        format=args.format,
        seed=args.seed,
        sac_steps=args.sac_steps,
        progress_bar=args.progress_bar,
        eval_interval=None if args.eval_interval == 0 else args.eval_interval,
        eval_episodes=args.eval_episodes,
        medium_mix=args.medium_mix,
        dataset_kind=args.dataset_kind,
    )
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear collect``."""
    p.add_argument("--env", default=DEFAULT_ENV, help="Gymnasium env id (continuous actions)")
    p.add_argument("--policy", default="sac", help="sac (train SB3 SAC), random, or PATH.zip of a saved SB3 SAC model")
    p.add_argument("--dataset-kind", choices=DATASET_KINDS, default="medium",
                   help="what the SAC run's dataset is (D4RL's constructions): medium, recorded from the medium "
                   "checkpoint; expert, from the best checkpoint; medium-replay, every transition SAC stored in its "
                   "replay buffer until the medium checkpoint; medium-expert, the medium recording followed by an "
                   "expert one of as many transitions. Kinds other than medium need --policy sac")
    # no default in the namespace: a value given with medium-replay is refused rather than ignored
    p.add_argument("--steps", type=positive_int, default=argparse.SUPPRESS,
                   help=f"transitions to record, each part's with medium-expert; not with medium-replay "
                   f"(default: {DEFAULT_STEPS})")
    p.add_argument("--epsilon", type=probability_arg, default=argparse.SUPPRESS,
                   help="probability of a uniform random action at each step; not with medium-replay "
                   f"(default: {DEFAULT_EPSILON})")
    p.add_argument("--out", default=AUTO,
                   help="output file (d4rl) or Minari dataset id; auto = <env>-<quality>.hdf5 or "
                   "sb3cbear/<env>-<quality>-v0, <quality> being the dataset kind (random or policy for those "
                   "policies). An existing file is kept unless --overwrite (a Minari dataset is never replaced); a "
                   "--policy file is never written over")
    p.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP + "; d4rl only")
    p.add_argument("--format", choices=("d4rl", "minari"), default="d4rl", help="output format")
    p.add_argument("--sac-steps", type=positive_int, default=20_000,
                   help="env steps of SAC behavior training (--policy sac)")
    p.add_argument("--eval-interval", type=nonneg_int, default=0,
                   help="env steps between SAC checkpoints; 0 = sac_steps // 20")
    p.add_argument("--eval-episodes", type=positive_int, default=10, help="evaluation episodes per SAC checkpoint")
    p.add_argument(
        "--medium-mix",
        action="store_true",
        help="if no checkpoint lies within 60-80%% of random->best, record an episode mix of the checkpoints around 70%%",
    )
    p.add_argument("--seed", type=seed_arg, default=0, help="random seed")
    p.add_argument("--no-progress-bar", dest="progress_bar", action="store_false",
                   help="hide the progress bars (shown by default)")


COMMAND = Command(
    "collect",
    help="record an offline dataset from a SAC, saved or random behavior policy",
    description="""
    Train SB3 SAC (or load a saved SAC model, or act at random), pick the 'medium' checkpoint (evaluation return
    nearest 70% of the way from random to the best checkpoint) and record transitions with epsilon-random actions.
    --dataset-kind makes D4RL's other sets from the same SAC run: expert (recorded from the best checkpoint),
    medium-replay (SAC's replay buffer until the medium checkpoint) and medium-expert (medium, then expert).
    Writes the D4RL HDF5 layout (gzip), or a local Minari dataset.
    """,
    add_arguments=_add_arguments,
    run=cmd_collect,
)
add_parser = COMMAND.add_parser
