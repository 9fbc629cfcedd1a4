"""Run folders and signals of ``train``: the numbered run folder (rl-zoo's ``_1``, ``_2``), the logger routed into it,
Ctrl-C and SIGTERM stopping training once, and the final save that a second signal does not cut short.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from typing import Any, Callable, Iterator, Mapping

from sb3_cbear.cli.arguments import PROG
from sb3_cbear.cli.files import refuse_own_input


def make_run_dir(path: str) -> str | None:
    """``os.makedirs(path)``, returning the top-most folder it created (None when ``path`` existed), so that a
    failed set-up removes exactly what it made and never a folder the user had.

    :param path: the run folder
    """
    top, probe = None, os.path.abspath(path)
    while not os.path.exists(probe):
        top, probe = probe, os.path.dirname(probe)
    os.makedirs(path, exist_ok=True)
    return top


# what a train run writes: a folder holding any of them holds an earlier run
RUN_OUTPUTS = re.compile(r"model\.zip|results\.json|progress\.csv|learning_curve\.png|checkpoint_\d+\.zip")


def _numbered_run_dir(path: str) -> str:
    """The run folder: ``path`` unless it holds an earlier run (a file train writes, see ``RUN_OUTPUTS``), else
    the first free ``path_1``, ``path_2``, ... (rl-zoo's numbering), so that a run never overwrites an earlier one.
    A folder with other files only (a launcher's own log, say) is used as it is.

    :param path: the ``--out`` folder
    """
    if not os.path.exists(path) or (os.path.isdir(path) and not any(map(RUN_OUTPUTS.fullmatch, os.listdir(path)))):
        return path
    base = os.path.normpath(path)
    n = 1
    while os.path.exists(f"{base}_{n}"):
        n += 1
    return f"{base}_{n}"


def open_logger(out_dir: str, verbose: int, tensorboard_log: str | None) -> tuple[Any, str]:
    """A logger writing CSV (and stdout when ``verbose``) into ``out_dir``, TensorBoard there or in
    ``<tensorboard_log>/<out_dir's name>``.

    :return: the logger and the TensorBoard folder
    """
    from stable_baselines3.common import logger as sb3_logger

    formats = ["stdout", "csv", "tensorboard"] if verbose > 0 else ["csv", "tensorboard"]
    if tensorboard_log:  # --tensorboard-log (or the file's tensorboard_log): one sub-folder per run
        tb_dir = os.path.join(tensorboard_log, os.path.basename(os.path.normpath(out_dir)))
        os.makedirs(tb_dir, exist_ok=True)
        new_logger = sb3_logger.configure(out_dir, [f for f in formats if f != "tensorboard"])
        new_logger.output_formats.append(sb3_logger.make_output_format("tensorboard", tb_dir))
        return new_logger, tb_dir
    return sb3_logger.configure(out_dir, formats), out_dir


def _refuse_run_over_inputs(out_dir: str, inputs: Mapping[str, str | None], checkpoints: bool) -> None:
    """Refuse a run folder where the run would write over one of its inputs (``train -i run/model.zip --out run
    --overwrite``): an earlier run's files there are replaced, the input never is.

    :param out_dir: the run folder
    :param inputs: the run's input files (see :func:`sb3_cbear.cli.files.refuse_own_input`)
    :param checkpoints: the run writes ``checkpoint_<steps>.zip`` files (``--save-freq``)
    """
    if not os.path.isdir(out_dir):
        return
    for name in sorted(os.listdir(out_dir)):
        if RUN_OUTPUTS.fullmatch(name) and (checkpoints or not name.startswith("checkpoint_")):
            refuse_own_input(os.path.join(out_dir, name), inputs, "choose another --out, or drop --overwrite")


def open_run_folder(model: Any, out_dir: str, verbose: int, overwrite: bool = False,
                     inputs: Mapping[str, str | None] | None = None, checkpoints: bool = False) -> tuple[str, str]:
    """Make the run folder (numbered when ``out_dir`` is taken, see :func:`_numbered_run_dir`) and route the
    model's logger to it (:func:`open_logger`). A failed set-up removes the folders it made.

    :param overwrite: ``--overwrite``: write into ``out_dir`` even when it holds an earlier run
    :param inputs: the run's input files (``-i``, the dataset), which the run must not write over
    :param checkpoints: the run writes checkpoints (``--save-freq``)
    :return: the run folder and the TensorBoard folder
    :raises CLIError: the run would write over one of ``inputs``
    """
    numbered = out_dir if overwrite else _numbered_run_dir(out_dir)
    _refuse_run_over_inputs(numbered, inputs or {}, checkpoints)
    if numbered != out_dir:
        print(f"{out_dir} exists: this run goes to {numbered}")
        out_dir = numbered
    created = make_run_dir(out_dir)
    try:
        new_logger, tb_dir = open_logger(out_dir, verbose, model.tensorboard_log)
        model.set_logger(new_logger)
    except BaseException:
        if created is not None:  # a failed set-up leaves nothing behind (a failed training run keeps its logs)
            shutil.rmtree(created, ignore_errors=True)
        raise
    return out_dir, tb_dir


# what a signal that arrives while the run stops or saves prints (os.write, not print: a handler may run inside a
# print to stderr)
_SAVING_NOTE = f"\n{PROG}: saving the run first: the command stops (exit code 130) once its files are written\n"


def _set_stop_signals(handler: Callable[[int, Any], None]) -> dict[int, Any]:
    """Give SIGINT and SIGTERM ``handler``, in the main thread only (elsewhere signals cannot be set). A signal the
    process ignores stays ignored: a job started in the background (``nohup``, ``cmd &``) ignores SIGINT.

    :return: the handlers replaced, for :func:`restore_signal_handlers` (empty where none was)
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}
    for name in ("SIGINT", "SIGTERM"):
        signum = getattr(signal, name, None)
        if signum is not None and signal.getsignal(signum) is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, handler)
    return previous


def restore_signal_handlers(previous: dict[int, Any]) -> None:
    """Put back the handlers :func:`_set_stop_signals` replaced."""
    import signal

    for signum, handler in previous.items():
        # None: a handler set outside Python, which cannot be put back; the default is the nearest
        signal.signal(signum, signal.SIG_DFL if handler is None else handler)


def install_stop_handlers(on_stop: Callable[[int], None] | None = None) -> dict[int, Any]:
    """Make Ctrl-C and SIGTERM stop training once: the first raises ``KeyboardInterrupt`` (training stops, the model
    and the results are saved); a later one is noted on stderr and ignored, so that it cannot cut short the clean-up
    after the first (seeds trained together are written back into their models) or the save.

    :param on_stop: called with the first signal's number before ``KeyboardInterrupt`` is raised (in the main thread
        only): the tuner tells the trials running in other threads to stop
    :return: the handlers to restore with :func:`restore_signal_handlers`
    """
    stopping = False

    def stop_once(signum: int, frame: Any) -> None:
        nonlocal stopping
        if stopping:
            os.write(2, _SAVING_NOTE.encode())
            return
        stopping = True
        if on_stop is not None:
            on_stop(signum)
        raise KeyboardInterrupt

    return _set_stop_signals(stop_once)


@contextlib.contextmanager
def signals_deferred() -> Iterator[list[int]]:
    """Run the block with SIGINT and SIGTERM only recorded, then put the handlers back.

    The final save of a run (model zip, plot, ``results.json``) follows a first Ctrl-C within seconds, and an
    impatient second one would otherwise raise ``KeyboardInterrupt`` half way and lose the results; so would a first
    one during the save of a run that finished. A signal that arrives here is noted on stderr and handed to the
    caller, which treats it as an interruption once the files are written (exit code 130).

    :return: (yields) the signals received during the block, in order
    """
    received: list[int] = []

    def record(signum: int, frame: Any) -> None:
        os.write(2, _SAVING_NOTE.encode())
        received.append(signum)

    previous = _set_stop_signals(record)
    try:
        yield received
    finally:
        restore_signal_handlers(previous)
