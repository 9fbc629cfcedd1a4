"""The command line's shared pieces: the error every command raises for the user's mistakes (:class:`CLIError`, exit
code 2), the parser and help formatter classes, the :class:`Command` each command module declares, the argparse
``type`` validators, and the constants the commands share.

Standard library only (and :mod:`sb3_cbear`'s light ``__init__``): ``--help`` must not import torch.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
from typing import Any, Callable

from sb3_cbear import ALGORITHMS
from sb3_cbear.common.messages import short_repr

PROG = "sb3-cbear"
ALGO_NAMES = tuple(ALGORITHMS)  # the --algo choices: cbear, bear, hybrid
DEFAULT_ENV = "Pendulum-v1"
AUTO = "auto"
EMBEDDED = "embedded"
DEBUG_HELP = "print the full traceback of any error"
MISMATCH_HELP = (
    "run even though --env differs from the env_id recorded in the dataset (refused otherwise); the dataset's "
    "reference returns are then not used for the normalized score"
)
MODEL_MISMATCH_HELP = (
    "run even though --env differs from the env the model was trained on (recorded in the zip by train, else in "
    "results.json next to it; refused otherwise)"
)
PARAMS_FLAG = "-params"  # rl-zoo's spelling of the hyperparameter overrides (train)
NUMBER_PATTERN = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


# Default gradient-step budget of `train`: a first run that finishes in about a minute on 2 CPU cores and still
# trains CBEAR to a score a newcomer can trust on the embedded Pendulum dataset (measured in the commit that set it:
# 61-72 s wall, normalized 89.8-90.9 on seeds 0, 1 and 2).
DEFAULT_TRAIN_STEPS = 2_000

class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def first_message_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, or its class name when it has none."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


class OneLineErrorParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show every option's default, but not for positionals without one or for flags that default to False."""

    def _get_help_string(self, action: argparse.Action) -> str:
        help_str = action.help or ""
        if "%(default)" in help_str or action.default is argparse.SUPPRESS:
            return help_str
        if not action.option_strings and action.default is None:
            return help_str
        if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
            return help_str if "default" in help_str else help_str + " (default: off)"
        return help_str + " (default: %(default)s)"


#: What :func:`sb3_cbear.cli.build_parser` hands each command's ``add_parser``: makes the command's sub-parser.
AddCommand = Callable[..., argparse.ArgumentParser]


@dataclasses.dataclass(frozen=True)
class Command:
    """One ``sb3-cbear`` command as :func:`sb3_cbear.cli.build_parser` adds it.

    :param name: the command's word (``sb3-cbear NAME``)
    :param help: its line in the list of commands of ``sb3-cbear --help``
    :param description: the prose atop its own ``--help``; the help formatter refills it, so its line breaks and
        indentation do not show
    :param add_arguments: adds the command's options to its sub-parser
    :param run: carries the command out (``args.func``): the exit code
    """

    name: str
    help: str
    description: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]

    def add_parser(self, add_command: AddCommand) -> None:
        """Add the command (``add_command`` makes its sub-parser, see :func:`sb3_cbear.cli.build_parser`)."""
        parser = add_command(self.name, help=self.help, description=self.description)
        self.add_arguments(parser)
        parser.set_defaults(func=self.run)


def _integer(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type`` for an integer in ``[low, high]``; ``1e5`` is accepted, ``inf``, ``1e400``, ``nan``
    and ``2.5`` are not (``int(float("inf"))`` would raise OverflowError, which argparse does not catch).

    :param low: the smallest accepted value
    :param high: the largest accepted value, or None for no bound
    """
    expected = f"an integer >= {low}" + ("" if high is None else f" and <= {high}")

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            try:
                number = float(text)  # 1e5-style counts are common in RL scripts
            except ValueError:
                number = math.nan
            if not (math.isfinite(number) and number == int(number)):
                raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
            value = int(number)
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


positive_int = _integer(1)
nonneg_int = _integer(0)
seed_arg = _integer(0, 2**32 - 1)  # numpy's seed range: a larger seed fails inside SB3's set_random_seed
# more threads than cores never helps, and torch.set_num_threads(100000) crashes the interpreter (SIGSEGV)
threads_arg = _integer(0, os.cpu_count() or 1)


def probability_arg(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # NaN fails this too
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def eval_freq_arg(text: str) -> str | int:
    if text == AUTO:
        return AUTO
    return nonneg_int(text)


_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def device_arg(text: str) -> str:
    """An argparse ``type`` for ``--device``: the spelling is checked here without importing torch (torch would
    raise RuntimeError on ``foo`` only once the model is built); availability is :func:`check_device`'s."""
    if not _DEVICE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"expected auto, cpu, cuda or cuda:N, got {text!r}")
    return text


def check_device(device: str, where: str = "--device") -> None:
    """Refuse a CUDA device this machine lacks: SB3 would silently train on the CPU instead.

    :param device: a value :func:`device_arg` accepted
    :param where: what gave it, for the message: ``--device``, or a hyperparameter file's or ``-params``' key
    """
    if not device.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        raise CLIError(f"{where} {device}: CUDA is not available here (torch {torch.__version__}); use cpu or auto")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise CLIError(f"{where} {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def check_device_setting(value: object, where: str) -> None:
    """A ``device`` set in a hyperparameter file or with ``-params``: the same rules as ``--device`` (its spelling,
    then :func:`check_device`), so that ``device: cuda`` on a machine without CUDA is refused rather than trained on
    the CPU after a warning.

    :param value: the value read from YAML
    :param where: the file and key (``FILE: key cbear.device``) or ``-params: key device``
    """
    if not isinstance(value, str) or not _DEVICE.fullmatch(value):
        raise CLIError(f"{where}: expected auto, cpu, cuda or cuda:N, got {short_repr(value)}")
    check_device(value, f"{where}:")


class Given(argparse._StoreAction):
    """An option stored as usual and noted in ``given`` (its dest), so that a command can tell a value typed on the
    command line from the default (``train -i`` takes the model's algorithm and dataset unless they are typed)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


class TuningOption(argparse._StoreAction):
    """A ``--optimize``-only option: stored as usual and noted in ``tuning_given``, so that train can refuse it
    without ``--optimize`` while its help shows the real default."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        namespace.tuning_given = [*getattr(namespace, "tuning_given", ()), option_string or self.dest]
