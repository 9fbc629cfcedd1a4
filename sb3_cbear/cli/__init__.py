"""Command-line interface: ``python -m sb3_cbear {train,collect,evaluate,enjoy,export,info}`` (console script ``sb3-cbear``).

``python -m sb3_cbear train`` with no other argument trains CBEAR on the embedded Pendulum-v1 dataset,
evaluates it, prints a results table and says where the model, the logs and the plot went.

The error contract:

- a user error (a bad argument, file, hyperparameter, a dataset recorded on another env) is one line on
  stderr and exit code 2, never a traceback; train checks everything it can before it makes the run folder,
  and removes the folder it made when the set-up after that fails;
- anything else is a bug in the package: one line on stderr naming the exception and where it was raised,
  exit code 1, and a hint to rerun with ``--debug``;
- ``--debug`` (before or after the command) prints the full traceback of either.

Only the standard library is imported at module level: torch, Stable-Baselines3 and gymnasium are imported
inside the commands, so that ``--help`` and ``--version`` start at once.

The layout (rl-zoo's and d3rlpy's: a thin entry point, one module per command):

- this module: :func:`main`, the parser assembly (:func:`build_parser`) and the error report;
- :mod:`~sb3_cbear.cli.train` (with :mod:`~sb3_cbear.cli.optimize` for ``--optimize``), :mod:`~sb3_cbear.cli.collect`,
  :mod:`~sb3_cbear.cli.evaluate`, :mod:`~sb3_cbear.cli.enjoy`, :mod:`~sb3_cbear.cli.export`, :mod:`~sb3_cbear.cli.info`:
  each command's ``cmd_<name>`` and its ``COMMAND`` (a :class:`~sb3_cbear.cli.arguments.Command`: name, help, options),
  whose ``add_parser`` adds it;
- :mod:`~sb3_cbear.cli.arguments`: the validators, :class:`~sb3_cbear.cli.arguments.CLIError` and the shared constants;
- helpers: :mod:`~sb3_cbear.cli.shared` (env, dataset, score), :mod:`~sb3_cbear.cli.models` (saved models),
  :mod:`~sb3_cbear.cli.params` (hyperparameters), :mod:`~sb3_cbear.cli.runs` (run folders, signals),
  :mod:`~sb3_cbear.cli.callbacks`, :mod:`~sb3_cbear.cli.output` (tables, JSON), :mod:`~sb3_cbear.cli.plotting`;
  provenance (git commit, machine, dates) is :mod:`sb3_cbear.provenance`, shared with the benchmarks.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from typing import Any, Sequence

from sb3_cbear.cli import collect, enjoy, evaluate, export, info, train
from sb3_cbear.cli.arguments import (
    DEBUG_HELP,
    NUMBER_PATTERN,
    PROG,
    CLIError,
    HelpFormatter,
    OneLineErrorParser,
    first_message_line,
)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineErrorParser(
        prog=PROG,
        description="Offline RL with Classification-BEAR, BEAR and HybridBEAR on Stable-Baselines3.",
        formatter_class=HelpFormatter,
        epilog="Run `sb3-cbear COMMAND --help` for the options of a command. "
        "`python -m sb3_cbear train` trains CBEAR on the embedded Pendulum-v1 dataset.",
    )
    from sb3_cbear import __version__  # the package's __init__ is light: no torch

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)

    def add_command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        # allow_abbrev=False: a misspelt option (--n-timestep) is an error with a suggestion, never a silent
        # prefix match that a later option could make ambiguous
        return sub.add_parser(name, formatter_class=HelpFormatter, allow_abbrev=False, **kwargs)

    for module in (train, collect, evaluate, enjoy, export, info):  # the order of the commands in --help
        module.add_parser(add_command)

    for command in sub.choices.values():  # --debug after the command too, listed last in its --help
        # SUPPRESS: the command's parser must not reset a --debug given before the command
        command.add_argument(
            "--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP + " (default: off)"
        )
    return parser


def _is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` is the user's to fix (exit code 2) rather than a bug (exit code 1).

    User errors: :class:`CLIError`; the data layer's :class:`~sb3_cbear.data.DatasetError` (it names the file
    and the key); :class:`~sb3_cbear.collect.CollectError`; an ``OSError`` (a missing file, a full disk, a
    permission); a missing optional dependency. A ``ValueError`` or ``KeyError`` from anywhere else is a bug:
    it is not dressed up as the user's mistake.
    """
    if isinstance(exc, (CLIError, OSError)):
        return True
    if isinstance(exc, ModuleNotFoundError):
        return bool(exc.name) and not str(exc.name).startswith("sb3_cbear")
    # looked up in sys.modules: a module that was never imported cannot have raised its exception, and
    # importing it here would cost the start-up time the lazy imports save
    for module, name in (("sb3_cbear.data", "DatasetError"), ("sb3_cbear.collect", "CollectError"),
                         ("sb3_cbear.tuning", "TuningError")):
        klass = getattr(sys.modules.get(module), name, None)
        if klass is not None and isinstance(exc, klass):
            return True
    return False


def _report(args: argparse.Namespace, exc: BaseException) -> int:
    """Print ``exc`` as one line on stderr (after its full traceback with ``--debug``) and return the exit code.

    :param args: the parsed command line (``command``, ``debug``)
    :param exc: the exception that ended the command
    :return: 2 for a user error, 1 for a diverged training run or an internal error
    """
    debug = getattr(args, "debug", False)
    if debug:
        traceback.print_exception(type(exc), exc, exc.__traceback__)
    where = f"{PROG} {args.command}"
    if _is_user_error(exc):
        print(f"{where}: error: {first_message_line(exc)}", file=sys.stderr)
        return 2
    if type(exc).__name__ == "DivergenceError":  # not a bug and not a bad argument: the run itself failed
        print(f"{where}: training diverged: {first_message_line(exc)}", file=sys.stderr)
        return 1
    frames = traceback.extract_tb(exc.__traceback__)
    at = f" at {os.path.basename(frames[-1].filename)}:{frames[-1].lineno}" if frames else ""
    hint = "" if debug else "; a bug in sb3-cbear: rerun with --debug for the traceback, and please report it"
    print(f"{where}: internal error: {type(exc).__name__}: {first_message_line(exc)}{at}{hint}", file=sys.stderr)
    return 1


def _unrecognized(parser: argparse.ArgumentParser, args: argparse.Namespace, extras: list[str]) -> None:
    """Exit 2 on arguments no parser took, as the command's own error (``sb3-cbear train: error: ...``), with the
    nearest option of that command for a misspelt one (``--n-timestep``: did you mean --n-timesteps?).

    :param parser: the top-level parser
    :param args: what was parsed (``command`` names the sub-parser)
    :param extras: the arguments left over
    """
    import difflib

    scope = parser
    if getattr(args, "command", None):
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        scope = action.choices[args.command]
    options = [o for a in scope._actions for o in a.option_strings if o not in ("-h",)]
    hints = []
    for extra in extras:
        if extra.startswith("-") and not NUMBER_PATTERN.fullmatch(extra):
            near = difflib.get_close_matches(extra.partition("=")[0], options, n=1, cutoff=0.6)
            if near:
                hints.append(f"{extra}: did you mean {near[0]}?")
    scope.error(f"unrecognized arguments: {' '.join(extras)}" + (f" ({'; '.join(hints)})" if hints else ""))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sb3-cbear`` and ``python -m sb3_cbear``.

    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit code: 0, 2 for a user error, 1 for an internal error or a diverged run, 130 on Ctrl-C
    """
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    if extras:
        _unrecognized(parser, args, extras)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # e.g. `sb3-cbear info X | head`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        return _report(args, e)


if __name__ == "__main__":
    sys.exit(main())
