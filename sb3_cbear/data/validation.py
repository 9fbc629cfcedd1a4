"""The door every dataset goes through: :class:`Columns` (what a reader hands over) and the checks applied to them.

A reader turns its format into :class:`Columns`; :func:`validate_columns` checks and repairs them (rules below);
:meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>` wraps the result. The helpers are
public so that the readers (``formats.py``), the dataset (``dataset.py``) and the buffer (``buffer.py``) share them
without reaching into each other's private names. This module imports nothing else of the data layer but its errors.

Rules applied at the door:

- float64 / integer / bool arrays are cast to float32; 1-D observations or actions become ``(N, 1)``.
- NaN, +-inf or ``|x| > MAX_ABS_VALUE`` in a float array is an error naming the first bad index.
- ``terminals`` / ``timeouts`` must hold only 0/1. No episode end anywhere is an error.
- A row both terminal and timeout is a terminal (the MDP really ended; bootstrapping it would be wrong),
  with a :class:`DatasetWarning`.
- A trailing partial episode (last row neither terminal nor timeout) is kept, its last row marked as a
  timeout, with a warning.
- Without ``next_observations`` they are derived inside episodes only: row ``i`` gets ``obs[i + 1]``.
  A **terminal** row is kept and gets its own observation as a placeholder next observation (its target
  is never bootstrapped, so the value is unused but finite). A **timeout** row is dropped, because its
  true successor was never recorded and ``obs[i + 1]`` belongs to the next episode; the row before it
  (same episode) becomes the episode's last row and inherits the timeout flag.

Arrays already float32 are not copied unless ``copy=True``.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_cbear.data.errors import (
    ActionBoundsError,
    DatasetError,
    DatasetWarning,
    FlagError,
    LengthMismatchError,
    MissingKeyError,
    NonFiniteError,
    ShapeError,
    SpaceMismatchError,
)

if TYPE_CHECKING:  # pragma: no cover
    from gymnasium import spaces

# Values beyond this are treated as corrupt data (d3rlpy#255: 1e30 rewards from a broken logger).
MAX_ABS_VALUE = 1e10
#: Rows per chunk for scans over the arrays, so no full-size temporary is ever allocated.
CHUNK_ROWS = 65536

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
OPTIONAL_KEYS = ("timeouts", "next_observations")
DATA_KEYS = REQUIRED_KEYS + OPTIONAL_KEYS


@dataclasses.dataclass
class Columns:
    """The per-transition arrays of a dataset as a reader found them, before the door (any numeric dtype).

    Field names are the D4RL keys; ``timeouts`` / ``next_observations`` may be None (all False / derived).
    """

    observations: Any
    actions: Any
    rewards: Any
    terminals: Any
    timeouts: Any | None = None
    next_observations: Any | None = None
    metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
    source: str = "arrays"

    @classmethod
    def concatenate(cls, pieces: Sequence[Mapping[str, np.ndarray]], metadata: dict[str, Any], source: str) -> Columns:
        """Join pieces (episodes, env streams) row-wise; every piece holds all six D4RL keys.

        :param pieces: one mapping key → array per piece, in order
        :param metadata: the dataset's metadata
        :param source: the origin, for error messages
        :return: the columns
        """
        joined = {key: np.concatenate([piece[key] for piece in pieces]) for key in DATA_KEYS}
        return cls(**joined, metadata=metadata, source=source)


def fail(error: type[DatasetError], source: str, key: str, message: str) -> DatasetError:
    """Build an error whose message always starts with the source and the key."""
    return error(f"{source}: key '{key}': {message}")


def as_float2d(value: Any, key: str, source: str) -> np.ndarray:
    """Convert to a C-contiguous float32 ``(N, dim)`` array (no copy when already so)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise fail(ShapeError, source, key, f"dtype {arr.dtype} is not numeric; expected float32 values")
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise fail(ShapeError, source, key, f"shape {arr.shape}; expected (N, dim) (flat vectors only)")
    return np.ascontiguousarray(arr, dtype=np.float32)


def as_float1d(value: Any, key: str, source: str) -> np.ndarray:
    """Convert to a float32 ``(N,)`` array; ``(N, 1)`` is accepted and flattened."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise fail(ShapeError, source, key, f"dtype {arr.dtype} is not numeric; expected float32 values")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise fail(ShapeError, source, key, f"shape {arr.shape}; expected (N,)")
    return np.ascontiguousarray(arr, dtype=np.float32)


def as_flags(value: Any, key: str, source: str) -> np.ndarray:
    """Convert 0/1 values to a fresh bool ``(N,)`` array (a copy: the door may edit flags)."""
    arr = np.asarray(value)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise fail(ShapeError, source, key, f"shape {arr.shape}; expected (N,)")
    if arr.dtype == np.bool_:
        return arr.copy()
    if arr.dtype.kind not in "biuf":
        raise fail(FlagError, source, key, f"dtype {arr.dtype}; expected bool or 0/1 values")
    bad = np.flatnonzero((arr != 0) & (arr != 1))
    if bad.size:
        i = int(bad[0])
        raise fail(FlagError, source, key, f"value {arr[i].item()!r} at index {i}; expected only 0/1 (bool)")
    return arr.astype(bool)


def own(arr: np.ndarray, given: Any) -> np.ndarray:
    """``arr``, copied if it still shares memory with the caller's ``given`` (conversion may have copied already)."""
    if isinstance(given, (list, tuple)):
        return arr  # np.asarray of a sequence is always a new array
    return arr.copy() if np.may_share_memory(arr, np.asarray(given)) else arr


def check_finite(arr: np.ndarray, key: str, source: str) -> None:
    """Raise :class:`NonFiniteError` at the first NaN / inf / implausibly large value, scanning in chunks."""
    for start in range(0, len(arr), CHUNK_ROWS):
        chunk = arr[start : start + CHUNK_ROWS]
        if chunk.size == 0:
            continue
        lo, hi = chunk.min(), chunk.max()  # NaN propagates, so one comparison catches everything
        if -MAX_ABS_VALUE <= lo and hi <= MAX_ABS_VALUE:
            continue
        bad = ~(np.abs(chunk) <= MAX_ABS_VALUE)
        flat_rows = bad.reshape(len(chunk), -1)
        row = int(np.flatnonzero(flat_rows.any(axis=1))[0])
        col = int(np.flatnonzero(flat_rows[row])[0])
        where = f"index {start + row}" + (f", column {col}" if arr.ndim == 2 else "")
        value = float(chunk.reshape(len(chunk), -1)[row, col])
        raise fail(
            NonFiniteError,
            source,
            key,
            f"value {value:.7g} at {where}; expected finite values with |x| <= {MAX_ABS_VALUE:g}",
        )


def episode_starts(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Index of the first row of every episode (rows are in episode order, the last row ends one)."""
    ends = np.flatnonzero(terminals | timeouts)
    return np.concatenate(([0], ends[:-1] + 1)).astype(np.int64) if ends.size else np.zeros(1, np.int64)


def box_bounds(space: spaces.Space, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Flat float64 ``(low, high)`` of a Box space; :class:`SpaceMismatchError` for any other space."""
    from gymnasium import spaces as gym_spaces

    if not isinstance(space, gym_spaces.Box):
        raise SpaceMismatchError(f"the {what} space must be a gymnasium Box, got {space}")
    return np.asarray(space.low, np.float64).reshape(-1), np.asarray(space.high, np.float64).reshape(-1)


def _first_out_of_bounds(actions: np.ndarray, low32: np.ndarray, high32: np.ndarray) -> tuple[tuple[int, int] | None, int]:
    """``((row, column) of the first action value outside the bounds or None, how many are outside)``, in chunks."""
    first_bad: tuple[int, int] | None = None
    n_bad = 0
    for start in range(0, len(actions), CHUNK_ROWS):
        chunk = actions[start : start + CHUNK_ROWS]
        bad = (chunk < low32) | (chunk > high32)
        count = int(bad.sum())
        if count and first_bad is None:
            row = int(np.flatnonzero(bad.any(axis=1))[0])
            first_bad = (start + row, int(np.flatnonzero(bad[row])[0]))
        n_bad += count
    return first_bad, n_bad


def check_action_bounds(
    actions: np.ndarray, low: np.ndarray, high: np.ndarray, source: str, clip: bool, stacklevel: int = 2
) -> tuple[np.ndarray, int]:
    """Raise :class:`ActionBoundsError` at the first action outside ``[low, high]``, or clip (with a warning).

    :param actions: ``(N, act_dim)`` float32
    :param low: ``(act_dim,)`` float64 lower bounds (see :func:`box_bounds`)
    :param high: ``(act_dim,)`` float64 upper bounds
    :param source: the origin, for messages
    :param clip: clip out-of-bounds values instead of raising
    :param stacklevel: of the clipping warning, as for ``warnings.warn`` called here (2: this function's caller)
    :return: ``(actions, number of values clipped)``: the same array when nothing was out of bounds
    """
    act_dim = actions.shape[1]
    if low.shape != (act_dim,):
        raise SpaceMismatchError(f"{source}: key 'actions': bounds of shape {low.shape}; expected ({act_dim},)")
    low32, high32 = low.astype(np.float32), high.astype(np.float32)
    first_bad, n_bad = _first_out_of_bounds(actions, low32, high32)
    if first_bad is None:
        return actions, 0
    row, col = first_bad
    where = (
        f"{n_bad} values outside the action bounds, the first at index {row}, column {col}: "
        f"{float(actions[row, col])!r} not in [{float(low[col])!r}, {float(high[col])!r}]"
    )
    if not clip:
        raise ActionBoundsError(
            f"{source}: key 'actions': {where}; expected low <= action <= high "
            "(pass clip_actions=True to clip them, with a warning)"
        )
    warnings.warn(f"{source}: clipping {where}", DatasetWarning, stacklevel=stacklevel)
    return np.clip(actions, low32, high32), n_bad


def derive_next_observations(
    obs: np.ndarray, act: np.ndarray, rew: np.ndarray, term: np.ndarray, tout: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Derive next observations inside episodes (rules in the module docstring).

    :return: the (possibly shortened) arrays and the number of rows dropped
    """
    ends = term | tout
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    # Terminal rows never bootstrap: a finite placeholder (their own observation) is enough.
    nxt[term] = obs[term]
    drop = tout.copy()
    n_drop = int(drop.sum())
    if n_drop == 0:
        return obs, act, rew, nxt, term, tout, 0
    prev = np.flatnonzero(drop) - 1
    # The row before a dropped timeout row is in the same episode unless it ends an episode itself.
    prev = prev[(prev >= 0)]
    prev = prev[~ends[prev]]
    tout = tout.copy()
    tout[prev] = True
    keep = ~drop
    return obs[keep], act[keep], rew[keep], nxt[keep], term[keep], tout[keep], n_drop


# ---------------------------------------------------------------------------------------------- the door
def _converted(columns: Columns, copy: bool) -> Columns:
    """The columns as float32 / bool arrays (shape and dtype checks); copies of the caller's arrays when ``copy``."""
    source = columns.source
    given = {key: getattr(columns, key) for key in REQUIRED_KEYS}
    for key, value in given.items():
        if value is None:
            raise fail(MissingKeyError, source, key, "missing; required keys are " + ", ".join(REQUIRED_KEYS))
    obs = as_float2d(columns.observations, "observations", source)
    act = as_float2d(columns.actions, "actions", source)
    rew = as_float1d(columns.rewards, "rewards", source)
    term = as_flags(columns.terminals, "terminals", source)
    tout = np.zeros(len(term), bool) if columns.timeouts is None else as_flags(columns.timeouts, "timeouts", source)
    given_next = columns.next_observations
    nxt = None if given_next is None else as_float2d(given_next, "next_observations", source)
    if copy:
        obs, act, rew = (own(a, given[k]) for a, k in ((obs, "observations"), (act, "actions"), (rew, "rewards")))
        nxt = None if nxt is None else own(nxt, given_next)
    return Columns(obs, act, rew, term, tout, nxt, columns.metadata, source)


def _check_shapes(c: Columns) -> None:
    """Columns present, rows equal in number, widths consistent, at least one row."""
    source = c.source
    for key, arr in (("observations", c.observations), ("actions", c.actions)):
        if arr.shape[1] == 0:
            raise fail(ShapeError, source, key, f"shape {arr.shape}: no columns; expected at least one per row")
    n = len(c.observations)
    lengths = {"actions": c.actions, "rewards": c.rewards, "terminals": c.terminals, "timeouts": c.timeouts}
    if c.next_observations is not None:
        lengths["next_observations"] = c.next_observations
    for key, arr in lengths.items():
        if len(arr) != n:
            raise fail(LengthMismatchError, source, key, f"has {len(arr)} rows; expected {n} (the length of 'observations')")
    if n == 0:
        raise fail(ShapeError, source, "observations", "the dataset is empty; expected at least one row")
    if c.next_observations is not None and c.next_observations.shape[1] != c.observations.shape[1]:
        raise fail(
            ShapeError,
            source,
            "next_observations",
            f"width {c.next_observations.shape[1]}; expected {c.observations.shape[1]} (the width of 'observations')",
        )


def _repair_flags(term: np.ndarray, tout: np.ndarray, source: str, stacklevel: int) -> None:
    """At least one episode end; terminal wins over timeout in one row; a trailing partial episode becomes truncated.

    ``tout`` is edited in place (it is the door's own copy, see :func:`as_flags`).
    """
    ends = term | tout
    if not ends.any():
        raise fail(
            FlagError,
            source,
            "terminals",
            "no episode end anywhere (terminals and timeouts are all 0); "
            "expected every episode's last row to be marked terminal or timeout",
        )
    both = term & tout
    if both.any():
        warnings.warn(
            f"{source}: {int(both.sum())} rows are both terminal and timeout (first at index "
            f"{int(np.flatnonzero(both)[0])}); treating them as terminal (no bootstrap)",
            DatasetWarning,
            stacklevel=stacklevel,
        )
        tout &= ~both
    if not (term[-1] or tout[-1]):
        last_start = int(np.flatnonzero(ends)[-1]) + 1
        warnings.warn(
            f"{source}: the last episode (rows {last_start}..{len(term) - 1}) has no end flag; "
            "keeping it as truncated (last row marked as timeout)",
            DatasetWarning,
            stacklevel=stacklevel,
        )
        tout[-1] = True


def validate_columns(columns: Columns, copy: bool = True, stacklevel: int = 2) -> Columns:
    """Check and repair columns by the rules of the module docstring.

    :param columns: what a reader (or a caller) has
    :param copy: copy any array that still shares memory with the given ones (see ``OfflineDataset.from_arrays``)
    :param stacklevel: of the repair warnings, as for ``warnings.warn`` called here (2: this function's caller)
    :return: validated columns: float32 arrays, bool flags, ``next_observations`` always present, ``metadata`` a new
        dict holding ``source`` (and ``next_observations_derived`` / ``rows_dropped`` when they were derived)
    """
    c = _converted(columns, copy)
    source = c.source
    _check_shapes(c)
    # Checked before any row is dropped, so reported indices are those of the input.
    for key in ("observations", "actions", "rewards", "next_observations"):
        if getattr(c, key) is not None:
            check_finite(getattr(c, key), key, source)
    _repair_flags(c.terminals, c.timeouts, source, stacklevel + 1)

    meta: dict[str, Any] = dict(c.metadata or {})
    meta["source"] = source
    if c.next_observations is not None:
        return Columns(c.observations, c.actions, c.rewards, c.terminals, c.timeouts, c.next_observations, meta, source)
    obs, act, rew, nxt, term, tout, dropped = derive_next_observations(
        c.observations, c.actions, c.rewards, c.terminals, c.timeouts
    )
    meta["next_observations_derived"] = True
    meta["rows_dropped"] = dropped
    if len(obs) == 0:
        raise fail(
            ShapeError,
            source,
            "next_observations",
            "missing, and every episode is a single timeout row, so no transition "
            "has a known next observation; expected next_observations",
        )
    return Columns(obs, act, rew, term, tout, nxt, meta, source)
