"""``sb3-cbear evaluate``: the mean return (and normalized score) of a saved model."""

from __future__ import annotations

import argparse
import time

from sb3_cbear.cli.arguments import (
    ALGO_NAMES,
    AUTO,
    Command,
    check_device,
    device_arg,
    positive_int,
    seed_arg,
)
from sb3_cbear.cli.models import check_model_file, load_cli_model, model_env_mismatch, recorded_env
from sb3_cbear.cli.output import print_table
from sb3_cbear.cli.shared import env_mismatch, load_cli_dataset, make_cli_env, normalized_or_none


def cmd_evaluate(args: argparse.Namespace) -> int:
    check_model_file(args.model)
    device = "cpu" if args.device == AUTO else args.device
    check_device(device)
    env_id = args.env if args.env != AUTO else recorded_env(args.model)
    dataset = None
    if args.dataset is not None:  # loaded and compared with the env before any episode is run
        dataset = load_cli_dataset(args.dataset)
        if env_mismatch(env_id, dataset, args.dataset, args.allow_env_mismatch):
            dataset = None
    env = make_cli_env(env_id, seed=args.seed)
    model, algo = load_cli_model(args.model, args.algo, env, device)
    # after the env's id and spaces were checked (an unknown id, other spaces: those errors say more)
    model_env_mismatch(env_id, args.model, args.allow_env_mismatch)
    from sb3_cbear import evaluate_policy

    t0 = time.time()
    mean, std = evaluate_policy(model, env, n_eval_episodes=args.episodes, deterministic=not args.stochastic)
    rows = [
        ("model", args.model),
        ("algorithm", type(model).__name__),
        ("env", env_id),
        (f"return ({args.episodes} episodes)", f"{float(mean):.1f} ± {float(std):.1f}"),
    ]
    if args.dataset is not None:
        score = normalized_or_none(float(mean), dataset, env_id)
        rows.append(("normalized score", "n/a" if score is None else f"{score:.1f}"))
    rows.append(("time", f"{time.time() - t0:.1f} s"))
    print_table(f"evaluation of {algo}", rows)
    env.close()
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear evaluate``."""
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--env", default=AUTO, help="Gymnasium env id; auto = the env recorded in the zip by train, else "
                   "the env of results.json next to the model")
    p.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes")
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--dataset", default=None, help="dataset whose reference returns give a normalized score (default: none)")
    p.add_argument("--allow-env-mismatch", action="store_true",
                   help="run even though --env differs from the env the model was trained on (recorded in the zip, "
                   "else in results.json next to it) or from the env_id recorded in --dataset (refused otherwise); the "
                   "dataset's reference returns are then not used for the normalized score")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the evaluation env")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--device", type=device_arg, default=AUTO, help="torch device: auto (= cpu), cpu, cuda or cuda:N")


COMMAND = Command(
    "evaluate",
    help="evaluate a saved model",
    description="Load a saved model (the algorithm is detected from the zip unless --algo is given) and run it.",
    add_arguments=_add_arguments,
    run=cmd_evaluate,
)
add_parser = COMMAND.add_parser
