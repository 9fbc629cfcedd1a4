"""Shared helpers of the benchmark scripts.

- Provenance of a result: :func:`git_commit`, :func:`machine`, :func:`load_average`, :func:`utc_now` (the one place
  for it is ``sb3_cbear/provenance.py``, shared with the command line; these keep the benchmarks' return types).
- Dataset paths: :func:`datasets_dir` / :func:`dataset_file` (``$SB3_CBEAR_DATASETS``, else ``shared/datasets``
  beside the checkout).
- CSV reading, and the statistics of the aggregates: interquartile mean (IQM) with a seeded percentile-bootstrap
  confidence interval, and the normalized trapezoid AUC.

Timing (interleaved blocks, paired ratios) is ``timing.py``; the d3rlpy peer protocol is ``peers/protocol.py``.
"""

from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS_DIR = os.path.join(REPO_ROOT, "benchmarks", "results")
DATASETS_ENV = "SB3_CBEAR_DATASETS"  # directory of the shared <name>-medium.hdf5 files


def _load_provenance() -> Any:
    """The checkout's ``sb3_cbear/provenance.py``, loaded by path: the workers of ``returns.py`` put a snapshot of an
    older ``sb3_cbear`` first on ``sys.path`` (see ``worker_env``), which may predate the module, and the provenance
    is the checkout's anyway (standard library only: nothing else of the package is imported)."""
    path = os.path.join(REPO_ROOT, "sb3_cbear", "provenance.py")
    spec = importlib.util.spec_from_file_location("_sb3_cbear_provenance", path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


provenance = _load_provenance()
cpu_model = provenance.cpu_model
load_average = provenance.load_average
utc_now = provenance.utc_now


def git_commit(repo: str = REPO_ROOT) -> tuple[str, bool]:
    """``(short HEAD commit, working tree dirty?)``; ``("unknown", False)`` outside git."""
    commit = provenance.git_commit(repo, short=True)
    dirty = provenance.git_dirty(repo) if commit is not None else None
    return (commit, dirty) if commit is not None and dirty is not None else ("unknown", False)


def machine() -> str:
    """One-line machine description: platform, CPU model, number of CPUs."""
    return provenance.machine_summary()


def _checkout_roots(repo: str = REPO_ROOT) -> list[str]:
    """This checkout and, when it is a linked git worktree, the main checkout it belongs to."""
    roots = [repo]
    try:
        common_dir = subprocess.run(
            ["git", "rev-parse", "--path-format=absolute", "--git-common-dir"], cwd=repo, capture_output=True, text=True,
            check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return roots
    main = os.path.dirname(common_dir)
    if common_dir and os.path.basename(common_dir) == ".git" and os.path.realpath(main) != os.path.realpath(repo):
        roots.append(main)
    return roots


def datasets_dir() -> str:
    """The directory of the shared datasets (``<name>-medium.hdf5``: pendulum, mountaincarcontinuous, halfcheetah,
    hopper, walker2d): ``$SB3_CBEAR_DATASETS`` when set, else ``shared/datasets`` beside the checkout (or beside the
    main checkout of a git worktree).

    :raises FileNotFoundError: naming ``SB3_CBEAR_DATASETS`` and the directories tried, when there is none
    """
    from_env = os.environ.get(DATASETS_ENV)
    if from_env:
        if not os.path.isdir(from_env):
            raise FileNotFoundError(f"{DATASETS_ENV}={from_env}: no such directory (expected the directory holding "
                                    "<name>-medium.hdf5 for pendulum, mountaincarcontinuous, halfcheetah, hopper, walker2d)")
        return from_env
    tried = [os.path.join(os.path.dirname(root), "shared", "datasets") for root in _checkout_roots()]
    for path in tried:
        if os.path.isdir(path):
            return path
    raise FileNotFoundError(f"no datasets directory: set {DATASETS_ENV} to the directory holding <name>-medium.hdf5 "
                            f"(pendulum, mountaincarcontinuous, halfcheetah, hopper, walker2d); tried {', '.join(tried)}")


def dataset_file(name: str, quality: str = "medium") -> str:
    """``<datasets_dir()>/<name>-<quality>.hdf5`` (the file itself may be missing; the directory may not)."""
    return os.path.join(datasets_dir(), f"{name}-{quality}.hdf5")


def read_csv(path: str) -> list[dict[str, str]]:
    if not os.path.isfile(path):
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def to_float(x: Any) -> float:
    """``float(x)``, or ``nan`` for empty / unparsable values."""
    try:
        if x is None or x == "":
            return float("nan")
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean of the middle 50% (scipy's ``trim_mean(x, 0.25)``)."""
    x = np.sort(np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64))
    if x.size == 0:
        return float("nan")
    cut = int(0.25 * x.size)  # as scipy.stats.trim_mean(x, 0.25) (and rliable's IQM)
    return float(x[cut : x.size - cut].mean())


def bootstrap_ci(
    values: Sequence[float], stat: Any = None, n_resamples: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile-bootstrap CI of ``stat`` (IQM by default), ``n_resamples`` resamples from a seeded RNG."""
    stat = stat or iqm
    x = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size == 1:
        return float(x[0]), float(x[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(n_resamples, x.size))
    if stat is iqm:  # vectorized: sort each resample, trim a quarter from each end
        samples = np.sort(x[idx], axis=1)
        cut = int(0.25 * x.size)
        stats = samples[:, cut : x.size - cut].mean(axis=1)
    else:
        stats = np.array([stat(x[i]) for i in idx])
    lo, hi = np.quantile(stats, [(1 - confidence) / 2, 1 - (1 - confidence) / 2])
    return float(lo), float(hi)


def normalized_auc(times: Iterable[float], values: Iterable[float], horizon: float) -> float:
    """Trapezoid area under ``values`` over ``times`` in ``[0, horizon]``, divided by ``horizon``.

    The result is in the units of ``values`` (a time-averaged return). Points past ``horizon`` are
    dropped; the curve is not extrapolated.
    """
    t = np.asarray(list(times), dtype=np.float64)
    v = np.asarray(list(values), dtype=np.float64)
    keep = np.isfinite(t) & np.isfinite(v) & (t <= horizon * (1 + 1e-9))
    t, v = t[keep], v[keep]
    if t.size < 2 or horizon <= 0:
        return float("nan")
    order = np.argsort(t)
    t, v = t[order], v[order]
    area = float(np.sum((t[1:] - t[:-1]) * (v[1:] + v[:-1]) / 2.0))
    return area / horizon


def fmt(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"
