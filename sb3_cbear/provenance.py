"""Provenance of a result: the git commit it was made at, the machine, the command and the date.

One module for what the command line writes into ``results.json`` (``train``) and what the benchmarks write into
their CSV / JSON / Markdown files (``benchmarks/common.py`` wraps these functions in its own return types).

Standard library only, at module level and in every function but :func:`machine` (which asks torch for its
version and threads): the command line imports this module without torch, and the benchmark workers load it by
path next to a snapshot of an older ``sb3_cbear``.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
import time
from typing import Any

#: the folder of the package: its checkout's git commit is the one a result is made at
PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


def _git(repo: str, *args: str) -> str | None:
    """The stripped stdout of ``git args`` run in ``repo``, or None when git is missing, fails or hangs."""
    try:
        out = subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit(repo: str = PACKAGE_DIR, short: bool = False) -> str | None:
    """The HEAD commit of the git checkout holding ``repo``: the full hash, or the short one with ``short``.

    :param repo: a folder inside the checkout (default: the package's)
    :param short: ``git rev-parse --short`` (7+ digits) instead of the full hash
    :return: the hash, or None outside git (an installed wheel, no git on the machine)
    """
    return _git(repo, "rev-parse", *(("--short",) if short else ()), "HEAD") or None


def git_dirty(repo: str = PACKAGE_DIR) -> bool | None:
    """Whether the checkout holding ``repo`` has uncommitted changes to tracked files (untracked files do not count).

    :return: the answer, or None outside git
    """
    status = _git(repo, "status", "--porcelain", "--untracked-files=no")
    return None if status is None else bool(status)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else ``platform.processor()``, else ``"unknown"``."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_summary() -> str:
    """One-line machine description: platform, CPU model, number of CPUs (the benchmarks' ``machine`` column)."""
    return f"{platform.platform()} | {cpu_model()} | nproc={os.cpu_count()}"


def machine() -> dict[str, Any]:
    """The machine and the software a run used, as ``train`` records it in ``results.json`` (imports torch)."""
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


def load_average() -> list[float]:
    """The 1-, 5- and 15-minute load averages (on a shared machine a result records how busy it was)."""
    return [float(x) for x in os.getloadavg()]


def package_version(distribution: str = "sb3-cbear") -> str:
    """The installed version of ``distribution`` (importlib.metadata: no import of the package itself); for this
    package run from a checkout that is not installed, its ``__version__``; "unknown" for anything else missing."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(distribution)
    except PackageNotFoundError:
        if distribution == "sb3-cbear":
            from sb3_cbear import __version__

            return __version__
        return "unknown"


def utc_now() -> str:
    """The time now in UTC, ``2026-12-16T21:43:30Z``."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def local_now() -> str:
    """The local time now with its UTC offset, ``2026-12-16T22:43:30+0100``."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def command_line(prog: str) -> str:
    """The command this process was started with, as the user typed it: ``prog`` and ``sys.argv[1:]``.

    :param prog: the program's name (``sys.argv[0]`` is ``__main__.py`` under ``python -m``)
    """
    return " ".join([prog] + sys.argv[1:])


def run_record(prog: str) -> dict[str, Any]:
    """What a run's result file records of where it came from: commit, machine, command and date."""
    return {"git_commit": git_commit(), "machine": machine(), "command": command_line(prog), "date": local_now()}
