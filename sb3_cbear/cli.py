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
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import time
import traceback
from typing import Any, Callable, Sequence

PROG = "sb3-cbear"
ALGO_NAMES = ("cbear", "bear", "hybrid")
DEFAULT_ENV = "Pendulum-v1"
# Default gradient-step budget of `train`: measured to finish in a few minutes on 2 CPU cores
# (CBEAR on the embedded Pendulum dataset; see the report in the commit that set it).
DEFAULT_TRAIN_STEPS = 5_000
AUTO = "auto"
EMBEDDED = "embedded"
DEBUG_HELP = "print the full traceback of any error"
MISMATCH_HELP = (
    "run even though --env differs from the env_id recorded in the dataset (refused otherwise); the dataset's "
    "reference returns are then not used for the normalized score"
)


class CLIError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _first_line(exc: BaseException) -> str:
    """The first non-empty line of an exception's message, or its class name when it has none."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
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


# --------------------------------------------------------------------------------------------- helpers
def _algo_classes() -> dict[str, type]:
    from sb3_cbear import BEAR, CBEAR, HybridBEAR

    return {"cbear": CBEAR, "bear": BEAR, "hybrid": HybridBEAR}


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


_positive_int = _integer(1)
_nonneg_int = _integer(0)
_seed = _integer(0, 2**32 - 1)  # numpy's seed range: a larger seed fails inside SB3's set_random_seed
# more threads than cores never helps, and torch.set_num_threads(100000) crashes the interpreter (SIGSEGV)
_threads = _integer(0, os.cpu_count() or 1)


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:  # NaN fails this too
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}")
    return value


def _eval_freq(text: str) -> str | int:
    if text == AUTO:
        return AUTO
    return _nonneg_int(text)


_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def _device(text: str) -> str:
    """An argparse ``type`` for ``--device``: the spelling is checked here without importing torch (torch would
    raise RuntimeError on ``foo`` only once the model is built); availability is :func:`_check_device`'s."""
    if not _DEVICE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"expected auto, cpu, cuda or cuda:N, got {text!r}")
    return text


def _check_device(device: str) -> None:
    """Refuse a CUDA device this machine lacks: SB3 would silently train on the CPU instead.

    :param device: a value :func:`_device` accepted
    """
    if not device.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        raise CLIError(f"--device {device}: CUDA is not available here (torch {torch.__version__}); use cpu or auto")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise CLIError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")


def _make_env(env_id: str, seed: int | None = None) -> Any:
    """A monitored env; an unknown id or a non-continuous action space is refused (``CollectError``, the check
    ``collect`` makes too).

    :param env_id: a Gymnasium id
    :param seed: seed of the first reset and of the action space
    """
    from stable_baselines3.common.monitor import Monitor

    from sb3_cbear.collect import _make_box_env

    env = Monitor(_make_box_env(env_id))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def _resolve_dataset(spec: str) -> str:
    if spec == EMBEDDED:
        from sb3_cbear.assets import default_dataset_path

        return default_dataset_path()
    return spec


def _load_dataset(spec: str) -> Any:
    from sb3_cbear.data import load_dataset

    path = _resolve_dataset(spec)
    looks_like_file = path.lower().endswith((".hdf5", ".h5", ".npz", ".pkl", ".pickle", ".zip"))
    if looks_like_file and not os.path.exists(path):  # anything else may be a Minari id
        raise FileNotFoundError(f"dataset not found: {path}")
    return load_dataset(path)


def _dataset_metadata(dataset: Any) -> dict[str, Any]:
    md = getattr(dataset, "metadata", None)
    return dict(md) if isinstance(md, dict) else {}


def _git_commit() -> str | None:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out = subprocess.run(
            ["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=False
        )
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _machine() -> dict[str, Any]:
    import torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": torch.cuda.is_available(),
    }


def _to_jsonable(value: Any) -> Any:
    import numpy as np

    if isinstance(value, dict):
        return {str(k): _to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, float) and value != value:  # NaN -> null
        return None
    return value


def _reference_problem(refs: tuple[float, float]) -> str | None:
    """Why a ``(random, expert)`` pair cannot define a normalized score, or None when it can.

    :param refs: the reference returns
    """
    low, high = float(refs[0]), float(refs[1])
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"reference returns random {low:.6g}, expert {high:.6g} are not finite"
    if not high > low:  # reversed: the score would rise as the return falls
        return f"expert reference {high:.6g} is not above the random return {low:.6g}"
    return None


def _normalized(mean_return: float, dataset: Any, env_id: str | None = None) -> float | None:
    """Normalized score of a return: the D4RL reference returns for the MuJoCo tasks, else the dataset's own
    ``random_return`` / ``expert_return`` metadata (see :func:`sb3_cbear.common.evaluation.normalized_score`).

    :param mean_return: the return to normalize
    :param dataset: the dataset whose references apply, or None for the D4RL table only
    :param env_id: the env the return was measured on
    :return: the score, or None when no references are known or they cannot define one (reversed, non-finite)
    """
    from sb3_cbear.common.evaluation import normalized_score, reference_returns_for

    refs = reference_returns_for(env_id, dataset)
    if refs is None or _reference_problem(refs) is not None:
        return None
    score = normalized_score(mean_return, env_id=env_id, dataset=dataset)
    return None if score is None else float(score)


def _env_mismatch(env_id: str, dataset: Any, spec: str, allow: bool) -> bool:
    """Compare ``--env`` with the ``env_id`` the dataset was recorded on.

    Equal spaces do not prove the same task (HalfCheetah-v5 and Walker2d-v5 both have 17 observations and 6
    actions): training would run, on the wrong hyperparameter file, and be scored with references of a
    task the data never saw.

    :param env_id: the env of the run
    :param dataset: the loaded dataset
    :param spec: the ``--dataset`` value, for the message
    :param allow: ``--allow-env-mismatch``: warn on stderr instead of refusing
    :return: True when the ids differ (and ``allow`` let it pass): the dataset's references must not be used
    """
    recorded = _dataset_metadata(dataset).get("env_id")
    if not recorded or str(recorded) == env_id:
        return False
    text = f"--env {env_id} differs from the env_id {recorded} recorded in {_resolve_dataset(spec)}"
    if not allow:
        raise CLIError(f"{text}; pass --allow-env-mismatch if you mean it")
    print(f"{PROG}: warning: {text} (--allow-env-mismatch): the dataset's reference returns are not used",
          file=sys.stderr)
    return True


# set by the command line, so a hyperparameter file may not set them (the constructor would get them twice)
_COMMAND_LINE_KEYS = {"policy": "fixed to MlpPolicy", "env": "--env", "dataset": "--dataset", "seed": "--seed"}


PARAMS_FLAG = "-params"


def _check_hyperparam_keys(algo: str, algo_cls: type, hyperparams: dict[str, Any], source: str | None) -> None:
    """Refuse hyperparameter keys the algorithm's constructor does not take, naming the file (or ``-params``),
    the key and the nearest valid name. The values are checked by the constructor itself (see :func:`_build_model`).

    :param algo: the file's section (``cbear``, ``bear``, ``hybrid``)
    :param algo_cls: the algorithm class
    :param hyperparams: the section's mapping
    :param source: the YAML file the mapping came from, or :data:`PARAMS_FLAG` for the command line's overrides
    """
    import difflib
    import inspect

    from sb3_cbear.common.offline_algorithm import OfflineAlgorithm

    known: set[str] = set()
    for klass in algo_cls.__mro__:  # keyword arguments travel up the chain to OfflineAlgorithm, not beyond
        if issubclass(klass, OfflineAlgorithm) and "__init__" in vars(klass):
            params = inspect.signature(klass.__init__).parameters.values()
            known |= {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    known = {k for k in known if not k.startswith("_") and k not in _COMMAND_LINE_KEYS and k != "self"}
    where = f"{source}: key {algo}." if source != PARAMS_FLAG else f"{PARAMS_FLAG}: key "
    for key in hyperparams:
        if key in _COMMAND_LINE_KEYS:
            place = "a hyperparameter file" if source != PARAMS_FLAG else PARAMS_FLAG
            raise CLIError(f"{where}{key} is set on the command line ({_COMMAND_LINE_KEYS[key]}), not in {place}")
        if key not in known:
            near = difflib.get_close_matches(str(key), sorted(known), n=1)
            hint = f"; did you mean {near[0]}?" if near else ""
            raise CLIError(f"{where}{key} is not an argument of {algo_cls.__name__}{hint}")


_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def _parse_params(items: Sequence[str] | None) -> dict[str, Any]:
    """``-params key:value ...`` (rl-zoo's spelling) as a mapping; each value is read with YAML's types
    (``3`` an int, ``true`` a bool, ``[64, 64]`` a list, ``{net_arch: [64]}`` a mapping, ``null`` None), and
    ``1e-3``, which YAML 1.1 reads as a string, as a float.

    :param items: the ``key:value`` strings
    :raises CLIError: an item without a colon or key, a value YAML cannot read, a key given twice
    """
    import yaml

    params: dict[str, Any] = {}
    for item in items or ():
        key, colon, text = item.partition(":")
        key = key.strip()
        if not colon or not key:
            raise CLIError(f"{PARAMS_FLAG}: expected key:value, got {item!r}")
        if key in params:
            raise CLIError(f"{PARAMS_FLAG}: key {key} is given twice")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise CLIError(f"{PARAMS_FLAG}: key {key}: cannot read {text!r} as a YAML value "
                           f"({_first_line(e)})") from None
        if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
            value = float(value)
        params[key] = value
    return params


def _build_model(algo: str, algo_cls: type, env: Any, dataset: Any, seed: int, kwargs: dict[str, Any],
                 hyperparams: dict[str, Any], source: str | None, overrides: dict[str, Any] | None = None) -> Any:
    """Construct the model; a refused argument becomes a user error naming where it came from.

    The constructors check every argument first thing and raise ValueError / TypeError naming it
    (``CBEAR: batch_size must be an integer >= 1, got 'abc'``). Such an error is traced back to the
    hyperparameter file and key, or to ``--device`` / ``--verbose``; one that names none of them is not the
    user's and goes on as an internal error.

    :param algo: ``cbear``, ``bear`` or ``hybrid``
    :param algo_cls: its class
    :param env: the evaluation env the model is built on
    :param dataset: the loaded dataset
    :param seed: ``--seed``
    :param kwargs: the constructor's keyword arguments (hyperparameters plus command-line settings)
    :param hyperparams: the part of ``kwargs`` read from ``source``
    :param source: the hyperparameter file
    :param overrides: the part of ``kwargs`` given with ``-params`` (named first: they replace the file's values)
    """
    from sb3_cbear.data import DatasetError

    try:
        return algo_cls("MlpPolicy", env, dataset=dataset, seed=seed, **kwargs)
    except DatasetError:
        raise  # names the file and the key already
    except (TypeError, ValueError) as e:
        message = _first_line(e)

        def names(key: str) -> bool:
            return re.search(rf"\b{re.escape(key)}\b", message) is not None

        key = next((k for k in overrides or {} if names(k)), None)
        if key is not None:
            raise CLIError(f"{PARAMS_FLAG}: key {key}: {message}") from e
        key = next((k for k in hyperparams if names(k)), None)
        if key is not None:
            raise CLIError(f"{source}: key {algo}.{key}: {message}") from e
        flags = (("device", "--device"), ("verbose", "--verbose"))
        flag = next((f for k, f in flags if k in kwargs and names(k)), None)
        if flag is not None:
            raise CLIError(f"{flag}: {message}") from e
        raise


def _make_run_dir(path: str) -> str | None:
    """``os.makedirs(path)``, returning the top-most folder it created (None when ``path`` existed), so that a
    failed set-up removes exactly what it made and never a folder the user had.

    :param path: the run folder
    """
    top, probe = None, os.path.abspath(path)
    while not os.path.exists(probe):
        top, probe = probe, os.path.dirname(probe)
    os.makedirs(path, exist_ok=True)
    return top


def _print_table(title: str, rows: list[tuple[str, str]]) -> None:
    try:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=title, show_header=True, header_style="bold")
        table.add_column("item")
        table.add_column("value")
        for k, v in rows:
            table.add_row(k, v)
        Console().print(table)
    except ImportError:
        width = max(len(k) for k, _ in rows)
        print(title)
        for k, v in rows:
            print(f"  {k:<{width}}  {v}")


# ------------------------------------------------------------------------------------ train callbacks
def _make_eval_callback(
    eval_env: Any, dataset: Any, env_id: str, eval_freq: int, n_episodes: int, history: list[dict], log_interval: int
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class PeriodicEval(BaseCallback):
        """Evaluates every ``eval_freq`` gradient steps; logs ``eval/mean_reward``, ``eval/std_reward`` and
        ``eval/normalized_score`` through the model's logger and keeps a history for the plot."""

        def _on_step(self) -> bool:
            if eval_freq > 0 and self.n_calls % eval_freq == 0:
                self.evaluate()
            return True

        def evaluate(self, final: bool = False) -> None:
            """Evaluate, log and keep the result.

            :param final: the evaluation after ``learn``: its log row is always written (``learn`` dumps no more)
            """
            from sb3_cbear import evaluate_policy

            mean, std = evaluate_policy(self.model, eval_env, n_eval_episodes=n_episodes, deterministic=True)
            score = _normalized(float(mean), dataset, env_id)
            self.logger.record("eval/mean_reward", float(mean))
            self.logger.record("eval/std_reward", float(std))
            if score is not None:
                self.logger.record("eval/normalized_score", score)
            history.append(
                {"step": int(self.model.num_timesteps), "mean_reward": float(mean), "std_reward": float(std),
                 "normalized_score": score}
            )
            if final or not (log_interval and self.model.num_timesteps % log_interval == 0):
                # a full log row now (gradient steps, train means, eval and monitor values); on log_interval
                # steps the learn loop dumps right after this callback, so nothing is done here
                self.model.dump_logs()

    return PeriodicEval()


def _make_checkpoint_callback(save_freq: int, out_dir: str, verbose: int) -> Any:
    """SB3's CheckpointCallback, saving ``checkpoint_<gradient steps>.zip`` in the run folder every ``save_freq``
    gradient steps (offline, ``num_timesteps`` counts gradient steps and ``n_calls`` equals it)."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    class GradientStepCheckpoint(CheckpointCallback):
        def _checkpoint_path(self, checkpoint_type: str = "", extension: str = "") -> str:
            return os.path.join(self.save_path, f"{self.name_prefix}_{checkpoint_type}{self.num_timesteps}.{extension}")

    return GradientStepCheckpoint(save_freq, out_dir, name_prefix="checkpoint", verbose=min(verbose, 1))


# what a train run writes: a folder holding any of them holds an earlier run
_RUN_OUTPUTS = re.compile(r"model\.zip|results\.json|progress\.csv|checkpoint_\d+\.zip")


def _numbered_run_dir(path: str) -> str:
    """The run folder: ``path`` unless it holds an earlier run (a file train writes, see ``_RUN_OUTPUTS``), else
    the first free ``path_1``, ``path_2``, ... (rl-zoo's numbering), so that a run never overwrites an earlier one.
    A folder with other files only (a launcher's own log, say) is used as it is.

    :param path: the ``--out`` folder
    """
    if not os.path.exists(path) or (os.path.isdir(path) and not any(map(_RUN_OUTPUTS.fullmatch, os.listdir(path)))):
        return path
    base = os.path.normpath(path)
    n = 1
    while os.path.exists(f"{base}_{n}"):
        n += 1
    return f"{base}_{n}"


def _raise_keyboard_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _install_sigterm_handler() -> Any:
    """Make SIGTERM stop training as Ctrl-C does (the model and the results are saved); returns the handler to
    restore, or None where signals cannot be set (not the main thread, no SIGTERM)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGTERM"):
        return None
    return signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)


def _make_ood_callback(eval_freq: int) -> Any | None:
    """The package's OOD-rate monitor (``monitor/ood_rate``, paper Appendix B.3), when available."""
    try:
        from sb3_cbear.common.callbacks import OODRateCallback
    except ImportError:
        return None
    return OODRateCallback(probe_size=1024, eval_freq=eval_freq)


# ------------------------------------------------------------------------------------------- the plot
def plot_learning_curve(progress_csv: str, out_png: str, eval_history: list[dict] | None = None, title: str = "") -> str:
    """Plot return, classifier accuracy and OOD rate against gradient steps (a panel says n/a when its key
    was never logged). Uses matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.DataFrame()
    if os.path.isfile(progress_csv) and os.path.getsize(progress_csv) > 0:
        try:
            df = pd.read_csv(progress_csv)
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            df = pd.DataFrame()
    xcol = next((c for c in ("time/gradient_steps", "time/total_timesteps", "train/n_updates") if c in df.columns), None)

    def series(key: str) -> tuple[Any, Any] | None:
        if key not in df.columns:
            return None
        sub = df[[key] + ([xcol] if xcol else [])].dropna(subset=[key])
        if sub.empty:
            return None
        x = sub[xcol] if xcol else sub.index
        return x, sub[key]

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    panels = [
        ("eval/mean_reward", "evaluation return"),
        ("train/classifier_accuracy", "classifier accuracy"),
        ("monitor/ood_rate", "OOD rate"),
    ]
    for ax, (key, label) in zip(axes, panels, strict=True):
        ax.set_title(label)
        ax.set_xlabel("gradient steps")
        data = series(key)
        std = None
        if key == "eval/mean_reward" and eval_history:  # exact evaluation steps from the callback
            data = ([h["step"] for h in eval_history], [h["mean_reward"] for h in eval_history])
            std = [h.get("std_reward", 0.0) for h in eval_history]
        if data is None:
            ax.text(0.5, 0.5, f"n/a\n({key} not logged)", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        x, y = data
        ax.plot(list(x), list(y), marker="o" if len(y) < 30 else None)
        if std is not None:
            import numpy as np

            ax.fill_between(list(x), np.asarray(y) - np.asarray(std), np.asarray(y) + np.asarray(std), alpha=0.2)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png


# ------------------------------------------------------------------------------------------ commands
def _dataset_spec(spec: str) -> str:
    """The dataset as a zip records it: ``embedded``, an existing file as an absolute path, else (a Minari id) as given."""
    if spec == EMBEDDED or not os.path.exists(spec):
        return spec
    return os.path.abspath(spec)


def _saved_data(path: str) -> dict[str, Any]:
    """The JSON of a model zip's ``data`` entry, read through the package's capped archive reader (nothing is
    unpickled: the serialized values stay base64 strings); ``{}`` for a file that is not such a zip."""
    from sb3_cbear.common.serialization import ModelArchive

    try:
        with ModelArchive.open(path) as archive:
            data = json.loads(archive.read("data").decode("utf-8"))
    except (ValueError, KeyError, OSError):  # CorruptModelFileError is a ValueError
        return {}
    return data if isinstance(data, dict) else {}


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
    classes = _algo_classes()
    algo_cls = classes[args.algo]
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


def _open_run_folder(model: Any, out_dir: str, verbose: int, overwrite: bool = False) -> tuple[str, str]:
    """Make the run folder (numbered when ``out_dir`` is taken, see :func:`_numbered_run_dir`) and route the
    model's logger to it: CSV (and stdout when ``verbose``) there, TensorBoard there or in
    ``<tensorboard_log>/<run folder name>``. A failed set-up removes the folders it made.

    :return: the run folder and the TensorBoard folder
    """
    from stable_baselines3.common import logger as sb3_logger

    numbered = out_dir if overwrite else _numbered_run_dir(out_dir)
    if numbered != out_dir:
        print(f"{out_dir} exists: this run goes to {numbered}")
        out_dir = numbered
    created = _make_run_dir(out_dir)
    tb_dir = out_dir
    try:
        formats = ["stdout", "csv", "tensorboard"] if verbose > 0 else ["csv", "tensorboard"]
        if model.tensorboard_log:  # --tensorboard-log (or the file's tensorboard_log): one sub-folder per run
            tb_dir = os.path.join(model.tensorboard_log, os.path.basename(os.path.normpath(out_dir)))
            os.makedirs(tb_dir, exist_ok=True)
            new_logger = sb3_logger.configure(out_dir, [f for f in formats if f != "tensorboard"])
            new_logger.output_formats.append(sb3_logger.make_output_format("tensorboard", tb_dir))
        else:
            new_logger = sb3_logger.configure(out_dir, formats)
        model.set_logger(new_logger)
    except BaseException:
        if created is not None:  # a failed set-up leaves nothing behind (a failed training run keeps its logs)
            shutil.rmtree(created, ignore_errors=True)
        raise
    return out_dir, tb_dir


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
        "git_commit": _git_commit(),
        "machine": _machine(),
        "command": " ".join([PROG] + sys.argv[1:]),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    results_path = os.path.join(out_dir, "results.json")
    with open(results_path, "w", encoding="utf-8") as f:
        json.dump(_to_jsonable(results), f, indent=2)
    return model_path, csv_path, png_path, results_path


def _cmd_optimize(args: argparse.Namespace, algo_cls: type, env_id: str, dataset: Any, file_hyperparams: dict[str, Any],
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
    _check_hyperparam_keys(args.algo, algo_cls, space, space_path)
    sampler = tuning.make_sampler(args.sampler, seed=None, n_startup_trials=args.n_startup_trials)
    pruner = tuning.make_pruner(args.pruner, n_startup_trials=args.n_startup_trials, n_warmup_steps=args.steps // 3)
    base = {**file_hyperparams, **overrides}
    model_kwargs: dict[str, Any] = {} if args.device == AUTO else {"device": args.device}
    # the hyperparameters (file and -params) are checked as train checks them, with one model built here
    env = _make_env(env_id, seed=args.seed)
    _build_model(args.algo, algo_cls, env, dataset, args.seed, {**base, "verbose": 0, **model_kwargs}, file_hyperparams,
                 hp_source, overrides)
    env.close()

    created = _make_run_dir(out_dir)
    try:
        storage = tuning.make_storage(storage_url)
    except BaseException:
        if created is not None:
            shutil.rmtree(created, ignore_errors=True)
        raise
    attrs = {"algo": args.algo, "env_id": env_id, "n_timesteps": args.steps}
    notes = {"dataset": os.path.abspath(args.dataset) if os.path.exists(args.dataset) else args.dataset}
    study = tuning.open_study(storage, study_name, sampler, pruner, attrs, notes)
    config = tuning.TuningConfig(
        algo=args.algo, algo_cls=algo_cls, env_id=env_id, dataset=dataset, make_env=_make_env, base_hyperparams=base,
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
    previous_sigterm = _install_sigterm_handler()  # SIGTERM as Ctrl-C: the running trial is marked failed, not left
    try:
        study.optimize(lambda trial: tuning.objective(trial, config), n_trials=args.n_trials, n_jobs=args.n_jobs,
                       gc_after_trial=True)
    except KeyboardInterrupt:  # the running trial is marked failed by Optuna; the finished ones stand
        interrupted = True
        print(f"\n{PROG} train --optimize: interrupted: writing the study's results so far", file=sys.stderr)
    finally:
        if previous_sigterm is not None:
            import signal

            signal.signal(signal.SIGTERM, previous_sigterm)
    return _report_study(args, study, storage_url, out_dir, env_id, time.time() - t0, interrupted)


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
    _print_table(
        f"best trial of {study.study_name!r}: trial {best.number}",
        [("mean return", f"{best.value:.1f}")] + [(k, f"{v:.4g}" if isinstance(v, float) else str(v))
                                                   for k, v in best.params.items()],
    )
    dataset = "" if args.dataset == EMBEDDED else f" --dataset {args.dataset}"
    print(f"best hyperparameters: {best_path}")
    print(f"train with them: {PROG} train --algo {args.algo} --env {env_id}{dataset} -n {args.steps} "
          f"--seed {args.seed} --hyperparams {best_path}")
    return 130 if interrupted else 0


def cmd_collect(args: argparse.Namespace) -> int:
    from sb3_cbear.collect import collect  # checks env, policy and output before training (CollectError)

    out = args.out
    if out == AUTO:
        stem = args.env.split("-v")[0].lower()
        quality = {"sac": "medium", "random": "random"}.get(args.policy, "policy")
        out = f"sb3cbear/{stem}-{quality}-v0" if args.format == "minari" else f"{stem}-{quality}.hdf5"
    collect(
        args.env,
        policy=args.policy,
        steps=args.steps,
        epsilon=args.epsilon,
        out=out,
        format=args.format,
        seed=args.seed,
        sac_steps=args.sac_steps,
        progress_bar=args.progress_bar,
        eval_interval=None if args.eval_interval == 0 else args.eval_interval,
        eval_episodes=args.eval_episodes,
        medium_mix=args.medium_mix,
    )
    return 0


def _detect_algo(path: str) -> str | None:
    """The algorithm of a saved model, from the policy class recorded in the zip's ``data`` entry.

    Read through the package's capped archive reader (an uncapped ``zf.read("data")`` would inflate a zip bomb);
    any unreadable file gives no guess, and ``load`` then reports the error itself.
    """
    data = _saved_data(path)
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    # sb3_cbear.<algo>.policies: the sub-package names the algorithm
    parts = module.split(".")
    package_to_algo = {"cbear": "cbear", "bear": "bear", "hybrid": "hybrid"}
    if len(parts) >= 2 and parts[0] == "sb3_cbear":
        return package_to_algo.get(parts[1])
    return None


def _check_model_file(path: str) -> None:
    import zipfile

    if not os.path.isfile(path):
        raise FileNotFoundError(f"model not found: {path}")
    if not zipfile.is_zipfile(path):
        raise CLIError(f"{path} is not a saved model (.zip)")


def _load_model(path: str, algo: str, env: Any, device: str) -> tuple[Any, str]:
    """Load a saved model as ``algo``, or (``auto``) as the algorithm its zip names, else as each in turn.

    :return: the model and its algorithm's name
    """
    classes = _algo_classes()
    order = [algo] if algo != AUTO else []
    if not order:
        guess = _detect_algo(path)
        # the zip names its policy's sub-package: try only that one; otherwise try each class
        order = [guess] if guess else ["hybrid", "cbear", "bear"]
    errors = []
    for name in order:
        try:
            return classes[name].load(path, env=env, device=device), name
        except Exception as e:  # wrong class: try the next one
            errors.append(f"{name}: {_first_line(e)}")
    raise CLIError(f"cannot load {path} as {'/'.join(order)} ({'; '.join(errors)[:300]})")


def cmd_export(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from sb3_cbear.export import ExportError, export_actor

    _check_model_file(args.model)
    if args.format == "onnx" and importlib.util.find_spec("onnx") is None:  # before loading anything
        raise CLIError("--format onnx needs the onnx package, which is not installed (pip install onnx)")
    model, _ = _load_model(args.model, args.algo, None, "cpu")
    out = args.out
    if out == AUTO:
        out = os.path.join(os.path.dirname(os.path.abspath(args.model)), "actor.pt" if args.format == "torchscript"
                           else "actor.onnx")
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):  # torch's writer would raise a RuntimeError, not an OSError
        raise FileNotFoundError(f"--out {out}: folder {parent} does not exist")
    try:
        module = export_actor(model, out, format=args.format, mean_action=args.mean_action)
    except ExportError as e:
        raise CLIError(str(e)) from e
    # check the file against predict on observations around the dataset's mean
    policy = model.policy
    rng = np.random.default_rng(0)
    mean, std = policy.obs_mean.cpu().numpy(), policy.obs_std.cpu().numpy()
    obs = (mean + std * rng.standard_normal((16, mean.shape[0]))).astype(np.float32)
    exported = torch.jit.load(out) if args.format == "torchscript" else module  # onnx: the module it was made of
    with torch.no_grad():
        actions = exported(torch.as_tensor(obs)).numpy()
    if policy.test_action == "mean":
        reference = model.predict(obs, deterministic=True)[0]
        compared = "model.predict(obs, deterministic=True)"
    else:  # --mean-action on BEAR's argmax_q: compare with the actor's tanh(mean), rescaled
        with torch.no_grad():
            squashed = policy.actor.action(policy.normalize_observation(torch.as_tensor(obs)), deterministic=True)
        reference = policy.unscale_action(squashed.numpy())
        compared = "tanh(mean) of the actor (not BEAR's argmax_q predict)"
    error = float(np.max(np.abs(actions - reference)))
    if not error <= 1e-4:
        raise RuntimeError(f"the exported actor differs from {compared} by {error:.3g}")
    print(f"wrote {out} ({args.format}): raw observations float32 (batch, {mean.shape[0]}) -> actions "
          f"(batch, {actions.shape[1]}) in the env's units; max |difference| from {compared} on 16 observations: "
          f"{error:.2g}")
    return 0


def _recorded_env(model_path: str) -> str:
    """The env of a saved model: the one ``train`` recorded in the zip, else the ``env`` of ``results.json`` next to
    it (a model saved before the zip recorded it).

    :raises CLIError: neither says
    """
    recorded = _saved_data(model_path).get("train_env_id")
    if isinstance(recorded, str) and recorded:
        return recorded
    results = os.path.join(os.path.dirname(os.path.abspath(model_path)), "results.json")
    try:
        with open(results, encoding="utf-8") as f:
            return str(json.load(f)["env"])
    except (OSError, ValueError, KeyError, TypeError):
        raise CLIError("cannot tell the environment of this model (the zip records none and no results.json is next "
                       "to it): pass --env ID") from None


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


def _enjoy_env(env_id: str, video_dir: str | None, max_episode_steps: int | None, prefix: str) -> Any:
    """The env of ``enjoy``: rendering ``rgb_array`` frames into ``video_dir`` through RecordVideo when asked.

    :raises CLIError: --record-video without moviepy, or an env that cannot render here (naming what to install or set)
    """
    import gymnasium as gym

    from sb3_cbear.collect import _make_box_env

    _make_box_env(env_id).close()  # an unknown id or discrete actions: the one-line CollectError
    kwargs: dict[str, Any] = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    if video_dir is None:
        return gym.make(env_id, **kwargs)
    if importlib.util.find_spec("moviepy") is None:
        raise CLIError("--record-video needs moviepy, which is not installed (pip install 'sb3-cbear[video]')")
    env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    try:
        env.reset(seed=0)
        frame = env.render()
    except gym.error.DependencyNotInstalled as e:
        env.close()
        raise CLIError(f"--record-video: {env_id} cannot render: {_first_line(e)} (pip install 'sb3-cbear[video]')"
                       ) from e
    except Exception as e:  # MuJoCo without an OpenGL backend fails in several ways (FatalError, AttributeError)
        env.close()
        raise CLIError(f"--record-video: {env_id} cannot render offscreen here ({type(e).__name__}: {_first_line(e)}); "
                       f"MuJoCo envs need MUJOCO_GL=egl or MUJOCO_GL=osmesa (now {os.environ.get('MUJOCO_GL')})") from e
    if frame is None:
        env.close()
        raise CLIError(f"--record-video: {env_id} renders no rgb_array frames")
    from gymnasium.wrappers import RecordVideo

    return RecordVideo(env, video_folder=video_dir, name_prefix=prefix, episode_trigger=lambda _: True,
                       disable_logger=True)


def cmd_enjoy(args: argparse.Namespace) -> int:
    _check_model_file(args.model)
    if args.deterministic and args.stochastic:
        raise CLIError("--deterministic and --stochastic exclude each other")
    device = "cpu" if args.device == AUTO else args.device
    _check_device(device)
    env_id = args.env if args.env != AUTO else _recorded_env(args.model)
    if args.record_video is not None:
        if os.path.exists(args.record_video) and not os.path.isdir(args.record_video):
            raise CLIError(f"--record-video {args.record_video}: not a folder")
        if not os.environ.get("DISPLAY"):
            if "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules:
                os.environ["MUJOCO_GL"] = "egl"  # offscreen; read when mujoco is imported (by gym.make below)
            # pygame (classic control) draws rgb_array frames on a plain Surface: no video device, and without this
            # SDL prints "error: XDG_RUNTIME_DIR is invalid" on a headless machine
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # pygame's greeting would go into enjoy's output
    algo = args.algo if args.algo != AUTO else (_detect_algo(args.model) or "model")
    prefix = f"{algo}-{env_id.replace('/', '-')}"
    env = _enjoy_env(env_id, args.record_video, args.max_episode_steps, prefix)
    try:
        model, algo = _load_model(args.model, args.algo, None, device)
        from sb3_cbear.common.evaluation import check_env_spaces

        try:
            check_env_spaces(model, env)
        except ValueError as e:
            raise CLIError(f"--env {env_id}: {_first_line(e)}") from e
        deterministic = not args.stochastic
        print(f"{type(model).__name__} ({args.model}) on {env_id}, {args.episodes} episode(s), "
              f"{'deterministic' if deterministic else 'stochastic'} actions", flush=True)
        returns = []
        for episode in range(args.episodes):
            obs, _ = env.reset(seed=args.seed if episode == 0 else None)
            total, length, done = 0.0, 0, False
            while not done:
                action, _ = model.predict(obs, deterministic=deterministic)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                length += 1
                done = terminated or truncated
            returns.append(total)
            print(f"episode {episode + 1}: return {total:.2f}, length {length}", flush=True)
    finally:
        env.close()  # RecordVideo writes the last episode's file here
    import numpy as np

    print(f"mean return over {len(returns)} episode(s): {np.mean(returns):.2f} ± {np.std(returns):.2f}")
    if args.record_video is not None:
        videos = sorted(f for f in os.listdir(args.record_video) if f.startswith(prefix) and f.endswith(".mp4"))
        print(f"videos:  {args.record_video} ({', '.join(videos)})")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    dataset = _load_dataset(args.dataset)
    refs = dataset.reference_returns()
    problem = None if refs is None else _reference_problem(refs)
    shown = dataset
    if problem is not None:
        # a file written before collect withheld such pairs: the summary must not score the data with it
        shown = copy.copy(dataset)
        shown.metadata = {k: v for k, v in dataset.metadata.items() if k != "expert_return"}
    print(shown.summary())
    why = problem or _dataset_metadata(dataset).get("reference_returns_note")
    if why:
        print(f"  normalized score:  n/a ({why})")
    return 0


# ------------------------------------------------------------------------------------------ parser
TUNING_SAMPLERS = ("tpe", "random")  # sb3_cbear.tuning.SAMPLERS / PRUNERS (not imported here: Optuna is heavy)
TUNING_PRUNERS = ("median", "none")


class _Given(argparse._StoreAction):
    """An option stored as usual and noted in ``given`` (its dest), so that a command can tell a value typed on the
    command line from the default (``train -i`` takes the model's algorithm and dataset unless they are typed)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        namespace.given = {*getattr(namespace, "given", ()), self.dest}


class _TuningOption(argparse._StoreAction):
    """A ``--optimize``-only option: stored as usual and noted in ``tuning_given``, so that train can refuse it
    without ``--optimize`` while its help shows the real default."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        super().__call__(parser, namespace, values, option_string)
        namespace.tuning_given = [*getattr(namespace, "tuning_given", ()), option_string or self.dest]


def _add_tuning_arguments(p: argparse.ArgumentParser) -> None:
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
    g.add_argument("--n-trials", type=_positive_int, default=10, action=_TuningOption,
                   help="trials this worker runs (each worker sharing a study runs its own)")
    g.add_argument("--n-jobs", type=_positive_int, default=1, action=_TuningOption,
                   help="trials this worker runs at once (threads; for many cores use several workers instead)")
    g.add_argument("--sampler", choices=TUNING_SAMPLERS, default="tpe", action=_TuningOption,
                   help="Optuna sampler: tpe (multivariate TPE) or random; unseeded, so that workers draw different points")
    g.add_argument("--pruner", choices=TUNING_PRUNERS, default="median", action=_TuningOption,
                   help="median: stop a trial whose evaluation is below the median of the earlier trials at that step "
                   "(after --n-startup-trials trials and the first third of -n); none: never")
    g.add_argument("--n-startup-trials", type=_nonneg_int, default=5, action=_TuningOption,
                   help="trials before TPE models the results and before the median pruner prunes")
    g.add_argument("--storage", default=AUTO, metavar="URL", action=_TuningOption,
                   help="Optuna RDB storage URL (sqlite:///study.db, postgresql://user:password@host/db, "
                   "mysql+pymysql://...); auto = sqlite:///<out>/study.db")
    g.add_argument("--study-name", default=AUTO, action=_TuningOption,
                   help="study to create or join in --storage; auto = <algo>-<env>")
    g.add_argument("--search-space", default=AUTO, metavar="FILE", action=_TuningOption,
                   help="YAML search spaces (keys cbear/bear/hybrid); auto = the packaged "
                   "sb3_cbear/hyperparams/search_spaces.yml")
    p.set_defaults(tuning_given=(), given=frozenset())


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Offline RL with Classification-BEAR, BEAR and HybridBEAR on Stable-Baselines3.",
        formatter_class=_Formatter,
        epilog="Run `sb3-cbear COMMAND --help` for the options of a command. "
        "`python -m sb3_cbear train` trains CBEAR on the embedded Pendulum-v1 dataset.",
    )
    from sb3_cbear import __version__  # the package's __init__ is light: no torch

    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def add_command(name: str, **kwargs: Any) -> argparse.ArgumentParser:
        # allow_abbrev=False: a misspelt option (--n-timestep) is an error with a suggestion, never a silent
        # prefix match that a later option could make ambiguous
        return sub.add_parser(name, formatter_class=_Formatter, allow_abbrev=False, **kwargs)

    p = add_command(
        "train",
        help="train an offline agent on a dataset and evaluate it",
        description="Train CBEAR, BEAR or HybridBEAR on an offline dataset (gradient steps only, the env is "
        "used for evaluation), with periodic evaluation, CSV + TensorBoard logs, the model zip, a "
        "learning-curve PNG and a results JSON in --out. Ctrl-C (or SIGTERM) stops training, saves model.zip and "
        "results.json and exits with code 130.",
    )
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
    p.set_defaults(func=cmd_train)

    p = add_command(
        "collect",
        help="record an offline dataset from a SAC, saved or random behavior policy",
        description="Train SB3 SAC (or load a saved SAC model, or act at random), pick the 'medium' checkpoint "
        "(evaluation return nearest 70%% of the way from random to the best checkpoint) and record transitions "
        "with epsilon-random actions. Writes the D4RL HDF5 layout (gzip), or a local Minari dataset.",
    )
    p.add_argument("--env", default=DEFAULT_ENV, help="Gymnasium env id (continuous actions)")
    p.add_argument("--policy", default="sac", help="sac (train SB3 SAC), random, or PATH.zip of a saved SB3 SAC model")
    p.add_argument("--steps", type=_positive_int, default=100_000, help="transitions to record")
    p.add_argument("--epsilon", type=_probability, default=0.1, help="probability of a uniform random action at each step")
    p.add_argument("--out", default=AUTO,
                   help="output file (d4rl) or Minari dataset id; auto = <env>-<quality>.hdf5 or sb3cbear/<env>-<quality>-v0")
    p.add_argument("--format", choices=("d4rl", "minari"), default="d4rl", help="output format")
    p.add_argument("--sac-steps", type=_positive_int, default=20_000,
                   help="env steps of SAC behavior training (--policy sac)")
    p.add_argument("--eval-interval", type=_nonneg_int, default=0,
                   help="env steps between SAC checkpoints; 0 = sac_steps // 20")
    p.add_argument("--eval-episodes", type=_positive_int, default=10, help="evaluation episodes per SAC checkpoint")
    p.add_argument(
        "--medium-mix",
        action="store_true",
        help="if no checkpoint lies within 60-80%% of random->best, record an episode mix of the checkpoints around 70%%",
    )
    p.add_argument("--seed", type=_seed, default=0, help="random seed")
    p.add_argument("--no-progress-bar", dest="progress_bar", action="store_false",
                   help="hide the progress bars (shown by default)")
    p.set_defaults(func=cmd_collect)

    p = add_command(
        "evaluate",
        help="evaluate a saved model",
        description="Load a saved model (the algorithm is detected from the zip unless --algo is given) and run it.",
    )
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
    p.set_defaults(func=cmd_evaluate)

    p = add_command(
        "enjoy",
        help="run a saved model in its env, print each episode's return, optionally record videos",
        description="Run a saved model in its env (the one recorded in the zip unless --env is given) for -n episodes "
        "and print each episode's return and length (rl-zoo's enjoy.py). --record-video DIR writes one MP4 per "
        "episode through gymnasium's RecordVideo (rgb_array rendering, no display needed; it needs moviepy, and "
        "pygame for the classic-control envs: pip install 'sb3-cbear[video]'). MuJoCo envs render offscreen with "
        "MUJOCO_GL=egl, set when MUJOCO_GL is unset and there is no display (set MUJOCO_GL=osmesa where EGL is missing).",
    )
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--env", default=AUTO, help="Gymnasium env id; auto = the env recorded in the zip by train, else "
                   "the env of results.json next to the model")
    p.add_argument("-n", "--n-episodes", dest="episodes", type=_positive_int, default=5, help="episodes to run")
    p.add_argument("--record-video", default=None, metavar="DIR",
                   help="write <DIR>/<algo>-<env>-episode-<k>.mp4 for every episode (default: no video)")
    p.add_argument("--max-episode-steps", type=_positive_int, default=None,
                   help="end each episode after K steps (default: the env's own time limit)")
    p.add_argument("--deterministic", action="store_true",
                   help="the deterministic policy (what enjoy uses unless --stochastic; kept for rl-zoo's spelling)")
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic policy")
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--seed", type=_seed, default=0, help="seed of the first episode's reset")
    p.add_argument("--device", type=_device, default=AUTO, help="torch device: auto (= cpu), cpu, cuda or cuda:N")
    p.set_defaults(func=cmd_enjoy)

    p = add_command(
        "export",
        help="export a saved model's deterministic actor (TorchScript or ONNX)",
        description="Write the deterministic actor of a saved model as a standalone module: input a batch of raw "
        "observations (float32, shape (batch, obs_dim)), output the actions in the env's units, with the "
        "dataset's observation normalization and the rescaling to the action bounds baked in. For CBEAR and "
        "HybridBEAR it equals model.predict(obs, deterministic=True). BEAR's deterministic action is its argmax-Q "
        "rule (10 sampled actions ranked by the critics), which is not exported: BEAR models are refused unless "
        "--mean-action exports tanh(mean) instead. Load a TorchScript file with torch.jit.load.",
    )
    p.add_argument("model", help="saved model (.zip)")
    p.add_argument("--format", choices=("torchscript", "onnx"), default="torchscript",
                   help="torchscript (torch.jit.script) or onnx (needs the onnx package)")
    p.add_argument("--out", default=AUTO, help="output file; auto = actor.pt (actor.onnx) next to the model")
    p.add_argument("--algo", choices=ALGO_NAMES + (AUTO,), default=AUTO, help="algorithm of the model; auto = detect")
    p.add_argument("--mean-action", action="store_true",
                   help="export tanh(mean) for a model whose deterministic action is BEAR's argmax-Q rule")
    p.set_defaults(func=cmd_export)

    p = add_command(
        "info",
        help="print a dataset's summary",
        description="Load a dataset (HDF5, npz, Minari id, or 'embedded') and print its summary.",
    )
    p.add_argument("dataset", help="dataset file, Minari id, or 'embedded'")
    p.set_defaults(func=cmd_info)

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
        print(f"{where}: error: {_first_line(exc)}", file=sys.stderr)
        return 2
    if type(exc).__name__ == "DivergenceError":  # not a bug and not a bad argument: the run itself failed
        print(f"{where}: training diverged: {_first_line(exc)}", file=sys.stderr)
        return 1
    frames = traceback.extract_tb(exc.__traceback__)
    at = f" at {os.path.basename(frames[-1].filename)}:{frames[-1].lineno}" if frames else ""
    hint = "" if debug else "; a bug in sb3-cbear: rerun with --debug for the traceback, and please report it"
    print(f"{where}: internal error: {type(exc).__name__}: {_first_line(exc)}{at}{hint}", file=sys.stderr)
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
        if extra.startswith("-") and not _NUMBER.fullmatch(extra):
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
