"""``sb3-cbear evaluate``: the mean return (and normalized score) of a saved model."""

from __future__ import annotations

import argparse
import time

from sb3_cbear.cli.arguments import ALGO_NAMES, AUTO, MISMATCH_HELP, Command, _check_device, _device, _positive_int, _seed
from sb3_cbear.cli.models import _check_model_file, _load_model, _recorded_env
from sb3_cbear.cli.output import _print_table
from sb3_cbear.cli.shared import _env_mismatch, _load_dataset, _make_env, _normalized


def cmd_evaluate(args: argparse.Namespace) -> int:
    _check_model_file(args.model)
    device = "cpu" if args.device == AUTO else args.device
    _check_device(device)
    env_id = args.env if args.env != AUTO else _recorded_env(args.model)
    dataset = None
    if args.dataset is not None:  # loaded and compared with the env before any episode is run
        dataset = _load_dataset(args.dataset)
        if _env_mismatch(env_id, dataset, args.dataset, args.allow_env_mismatch):
            dataset = None
    env = _make_env(env_id, seed=args.seed)
    model, algo = _load_model(args.model, args.algo, env, device)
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
        score = _normalized(float(mean), dataset, env_id)
        rows.append(("normalized score", "n/a" if score is None else f"{score:.1f}"))
    rows.append(("time", f"{time.time() - t0:.1f} s"))
    _print_table(f"evaluation of {algo}", rows)
    env.close()
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sb3-cbear evaluate``."""
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--env", default=AUTO, help="Gymnasium env id; auto = the env recorded in the zip by train, else "
                   "the env of results.json next to the model")
    p.add_argument("--episodes", type=_positive_int, default=10, help="evaluation episodes")
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--dataset", default=None, help="dataset whose reference returns give a normalized score (default: none)")
    p.add_argument("--allow-env-mismatch", action="store_true", help=MISMATCH_HELP)
    p.add_argument("--seed", type=_seed, default=0, help="seed of the evaluation env")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--device", type=_device, default=AUTO, help="torch device: auto (= cpu), cpu, cuda or cuda:N")


COMMAND = Command(
    "evaluate",
    help="evaluate a saved model",
    description="Load a saved model (the algorithm is detected from the zip unless --algo is given) and run it.",
    add_arguments=_add_arguments,
    run=cmd_evaluate,
)
add_parser = COMMAND.add_parser
