"""``OfflineDataset``: the one validated container every algorithm of the package trains from.

A dataset is one row per transition, in episode order:

- ``observations`` ``(N, obs_dim)`` float32, ``actions`` ``(N, act_dim)`` float32 in the env's own units,
  ``rewards`` ``(N,)`` float32, ``next_observations`` ``(N, obs_dim)`` float32,
- ``terminals`` ``(N,)`` bool (the MDP ended: never bootstrap), ``timeouts`` ``(N,)`` bool (the episode
  was cut by a time limit or by the end of recording: bootstrap),
- ``metadata`` (``env_id``, ``source``, ``random_return`` / ``expert_return`` when known, file attributes).

Rules applied at the door (:meth:`OfflineDataset.from_arrays`, which every reader goes through):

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

Arrays already float32 are not copied: a dataset built from arrays may share memory with them.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from os import PathLike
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
    from stable_baselines3.common.buffers import ReplayBuffer

# Values beyond this are treated as corrupt data (d3rlpy#255: 1e30 rewards from a broken logger).
MAX_ABS_VALUE = 1e10
# Rows per chunk for scans over the arrays, so no full-size temporary is ever allocated.
_CHUNK_ROWS = 65536

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
OPTIONAL_KEYS = ("timeouts", "next_observations")


def _fail(error: type[DatasetError], source: str, key: str, message: str) -> DatasetError:
    """Build an error whose message always starts with the source and the key."""
    return error(f"{source}: key '{key}': {message}")


def _as_float2d(value: Any, key: str, source: str) -> np.ndarray:
    """Convert to a C-contiguous float32 ``(N, dim)`` array (no copy when already so)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise _fail(ShapeError, source, key, f"dtype {arr.dtype} is not numeric; expected float32 values")
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2:
        raise _fail(ShapeError, source, key, f"shape {arr.shape}; expected (N, dim) (flat vectors only)")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _own(arr: np.ndarray, given: Any) -> np.ndarray:
    """``arr``, copied if it still shares memory with the caller's ``given`` (conversion may have copied already)."""
    if isinstance(given, (list, tuple)):
        return arr  # np.asarray of a sequence is always a new array
    return arr.copy() if np.may_share_memory(arr, np.asarray(given)) else arr


def _as_float1d(value: Any, key: str, source: str) -> np.ndarray:
    """Convert to a float32 ``(N,)`` array; ``(N, 1)`` is accepted and flattened."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise _fail(ShapeError, source, key, f"dtype {arr.dtype} is not numeric; expected float32 values")
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise _fail(ShapeError, source, key, f"shape {arr.shape}; expected (N,)")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _as_flags(value: Any, key: str, source: str) -> np.ndarray:
    """Convert 0/1 values to a fresh bool ``(N,)`` array (a copy: the door may edit flags)."""
    arr = np.asarray(value)
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise _fail(ShapeError, source, key, f"shape {arr.shape}; expected (N,)")
    if arr.dtype == np.bool_:
        return arr.copy()
    if arr.dtype.kind not in "biuf":
        raise _fail(FlagError, source, key, f"dtype {arr.dtype}; expected bool or 0/1 values")
    bad = np.flatnonzero((arr != 0) & (arr != 1))
    if bad.size:
        i = int(bad[0])
        raise _fail(FlagError, source, key, f"value {arr[i].item()!r} at index {i}; expected only 0/1 (bool)")
    return arr.astype(bool)


def _check_finite(arr: np.ndarray, key: str, source: str) -> None:
    """Raise :class:`NonFiniteError` at the first NaN / inf / implausibly large value, scanning in chunks."""
    for start in range(0, len(arr), _CHUNK_ROWS):
        chunk = arr[start : start + _CHUNK_ROWS]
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
        raise _fail(
            NonFiniteError,
            source,
            key,
            f"value {value:.7g} at {where}; expected finite values with |x| <= {MAX_ABS_VALUE:g}",
        )


def _episode_starts(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Index of the first row of every episode (rows are in episode order, the last row ends one)."""
    ends = np.flatnonzero(terminals | timeouts)
    return np.concatenate(([0], ends[:-1] + 1)).astype(np.int64) if ends.size else np.zeros(1, np.int64)


def _box_bounds(space: spaces.Space, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Flat float64 ``(low, high)`` of a Box space."""
    from gymnasium import spaces as gym_spaces

    if not isinstance(space, gym_spaces.Box):
        raise SpaceMismatchError(f"the {what} space must be a gymnasium Box, got {space}")
    return np.asarray(space.low, np.float64).reshape(-1), np.asarray(space.high, np.float64).reshape(-1)


class OfflineDataset:
    """A validated offline RL dataset (see the module docstring for the rules applied at the door).

    Build one with :meth:`from_arrays`, :meth:`from_hdf5`, :meth:`from_npz`, :meth:`from_minari`,
    :meth:`from_replay_buffer`, :meth:`from_replay_buffer_file` or :func:`sb3_cbear.data.load_dataset`.
    The plain constructor validates too, but does no repair (``next_observations`` required, flags final).

    :param observations: ``(N, obs_dim)`` float32
    :param actions: ``(N, act_dim)`` float32, in the env's own units
    :param rewards: ``(N,)`` float32
    :param next_observations: ``(N, obs_dim)`` float32
    :param terminals: ``(N,)`` bool
    :param timeouts: ``(N,)`` bool
    :param metadata: free-form information (``env_id``, reference returns, file attributes)
    :param source: where the data came from; used in every error message
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray,
        metadata: Mapping[str, Any] | None = None,
        source: str = "arrays",
    ) -> None:
        built = type(self).from_arrays(
            observations,
            actions,
            rewards,
            terminals,
            timeouts=timeouts,
            next_observations=next_observations,
            metadata=metadata,
            source=source,
        )
        self.__dict__.update(built.__dict__)

    @classmethod
    def _trusted(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray,
        metadata: dict[str, Any],
        source: str,
    ) -> OfflineDataset:
        """Assemble a dataset from arrays already validated (no checks, no copies)."""
        self = cls.__new__(cls)
        self.observations = observations
        self.actions = actions
        self.rewards = rewards
        self.next_observations = next_observations
        self.terminals = terminals
        self.timeouts = timeouts
        self.metadata = metadata
        self.source = source
        return self

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(
        cls,
        observations: Any,
        actions: Any,
        rewards: Any,
        terminals: Any,
        timeouts: Any | None = None,
        next_observations: Any | None = None,
        metadata: Mapping[str, Any] | None = None,
        source: str = "arrays",
        clip_actions: bool = False,
        action_space: spaces.Space | None = None,
        copy: bool = True,
    ) -> OfflineDataset:
        """Validate and repair arrays into a dataset (the door every reader goes through).

        :param observations: ``(N, obs_dim)`` (or ``(N,)``) numeric array
        :param actions: ``(N, act_dim)`` (or ``(N,)``) numeric array, in the env's own units
        :param rewards: ``(N,)`` or ``(N, 1)``
        :param terminals: ``(N,)`` 0/1 flags: the MDP ended
        :param timeouts: ``(N,)`` 0/1 flags: the episode was truncated; all False when omitted
        :param next_observations: ``(N, obs_dim)``; derived inside episodes when omitted (see module doc)
        :param metadata: stored as given (a copy); ``source`` is added
        :param source: name of the origin, used in every error message
        :param clip_actions: with ``action_space``, clip out-of-bounds actions (with a warning) instead
            of raising :class:`ActionBoundsError`
        :param action_space: when given, actions are checked against its bounds and the bounds are
            recorded in the metadata (``action_low`` / ``action_high``) for :meth:`infer_spaces`
        :param copy: copy any array that still shares memory with what the caller passed, so editing the caller's
            arrays afterwards cannot put NaN or out-of-bounds values into a dataset that passed validation; the
            readers, whose arrays are their own, pass ``False``
        :return: the validated dataset
        """
        source = str(source)
        given = {"observations": observations, "actions": actions, "rewards": rewards, "terminals": terminals}
        for key, value in given.items():
            if value is None:
                raise _fail(MissingKeyError, source, key, "missing; required keys are " + ", ".join(REQUIRED_KEYS))

        obs = _as_float2d(observations, "observations", source)
        act = _as_float2d(actions, "actions", source)
        rew = _as_float1d(rewards, "rewards", source)
        term = _as_flags(terminals, "terminals", source)
        tout = np.zeros(len(term), bool) if timeouts is None else _as_flags(timeouts, "timeouts", source)
        nxt = None if next_observations is None else _as_float2d(next_observations, "next_observations", source)
        if copy:
            obs, act, rew = (_own(a, v) for a, v in ((obs, observations), (act, actions), (rew, rewards)))
            nxt = None if nxt is None else _own(nxt, next_observations)
        for key, arr in (("observations", obs), ("actions", act)):
            if arr.shape[1] == 0:
                raise _fail(ShapeError, source, key, f"shape {arr.shape}: no columns; expected at least one per row")

        n = len(obs)
        lengths = {"actions": act, "rewards": rew, "terminals": term, "timeouts": tout}
        if nxt is not None:
            lengths["next_observations"] = nxt
        for key, arr in lengths.items():
            if len(arr) != n:
                raise _fail(
                    LengthMismatchError,
                    source,
                    key,
                    f"has {len(arr)} rows; expected {n} (the length of 'observations')",
                )
        if n == 0:
            raise _fail(ShapeError, source, "observations", "the dataset is empty; expected at least one row")
        if nxt is not None and nxt.shape[1] != obs.shape[1]:
            raise _fail(
                ShapeError,
                source,
                "next_observations",
                f"width {nxt.shape[1]}; expected {obs.shape[1]} (the width of 'observations')",
            )

        # Checked before any row is dropped, so reported indices are those of the input.
        for key, arr in (("observations", obs), ("actions", act), ("rewards", rew)):
            _check_finite(arr, key, source)
        if nxt is not None:
            _check_finite(nxt, "next_observations", source)

        ends = term | tout
        if not ends.any():
            raise _fail(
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
                stacklevel=2,
            )
            tout &= ~both
        if not (term[-1] or tout[-1]):
            last_start = int(np.flatnonzero(ends)[-1]) + 1
            warnings.warn(
                f"{source}: the last episode (rows {last_start}..{n - 1}) has no end flag; "
                "keeping it as truncated (last row marked as timeout)",
                DatasetWarning,
                stacklevel=2,
            )
            tout[-1] = True

        meta: dict[str, Any] = dict(metadata or {})
        meta["source"] = source
        if nxt is None:
            obs, act, rew, nxt, term, tout, dropped = _derive_next_observations(obs, act, rew, term, tout)
            meta["next_observations_derived"] = True
            meta["rows_dropped"] = dropped
            if len(obs) == 0:
                raise _fail(
                    ShapeError,
                    source,
                    "next_observations",
                    "missing, and every episode is a single timeout row, so no transition "
                    "has a known next observation; expected next_observations",
                )

        dataset = cls._trusted(obs, act, rew, nxt, term, tout, meta, source)
        if action_space is not None:
            low, high = _box_bounds(action_space, "action")
            dataset = dataset._checked_actions(low, high, clip_actions)
            dataset.metadata["action_low"] = low.tolist()
            dataset.metadata["action_high"] = high.tolist()
        return dataset

    @classmethod
    def from_hdf5(cls, path: str | PathLike, **kwargs: Any) -> OfflineDataset:
        """Read a D4RL-layout HDF5 file (see :func:`sb3_cbear.data.formats.read_hdf5`).

        :param path: the file
        :param kwargs: ``clip_actions`` / ``action_space``, forwarded to :meth:`from_arrays`
        :return: the dataset
        """
        from sb3_cbear.data.formats import read_hdf5

        return read_hdf5(path, **kwargs)

    @classmethod
    def from_npz(cls, path: str | PathLike, **kwargs: Any) -> OfflineDataset:
        """Read an ``.npz`` with the D4RL keys, never unpickling (see :func:`sb3_cbear.data.formats.read_npz`).

        :param path: the file
        :param kwargs: ``clip_actions`` / ``action_space``, forwarded to :meth:`from_arrays`
        :return: the dataset
        """
        from sb3_cbear.data.formats import read_npz

        return read_npz(path, **kwargs)

    @classmethod
    def from_minari(cls, dataset_id: str, **kwargs: Any) -> OfflineDataset:
        """Read a locally installed Minari dataset; never downloads (see :func:`sb3_cbear.data.formats.read_minari`).

        :param dataset_id: e.g. ``"mujoco/halfcheetah/medium-v0"``
        :param kwargs: ``clip_actions`` / ``action_space``, forwarded to :meth:`from_arrays`
        :return: the dataset
        """
        from sb3_cbear.data.formats import read_minari

        return read_minari(dataset_id, **kwargs)

    @classmethod
    def from_replay_buffer(
        cls, buffer: ReplayBuffer, action_space: spaces.Space | None = None, **kwargs: Any
    ) -> OfflineDataset:
        """Read an in-memory SB3 ``ReplayBuffer`` (see :func:`sb3_cbear.data.formats.read_replay_buffer`).

        SB3's off-policy algorithms store Box actions scaled to [-1, 1]; pass the env's ``action_space``
        to get them back in the env's units (without it, actions are taken as stored).

        :param buffer: the buffer (``pos`` / ``full`` are respected)
        :param action_space: the env's action space, to unscale actions
        :param kwargs: ``clip_actions``, forwarded to :meth:`from_arrays`
        :return: the dataset
        """
        from sb3_cbear.data.formats import read_replay_buffer

        return read_replay_buffer(buffer, action_space=action_space, **kwargs)

    @classmethod
    def from_replay_buffer_file(
        cls, path: str | PathLike, trust_pickle: bool = False, **kwargs: Any
    ) -> OfflineDataset:
        """Read a replay buffer saved by SB3 (``save_replay_buffer``), which is a pickle.

        Unpickling runs code chosen by whoever wrote the file, so this refuses unless ``trust_pickle=True``.

        :param path: the ``.pkl`` file
        :param trust_pickle: set to True only for files you made yourself or fully trust
        :param kwargs: ``action_space`` / ``clip_actions``, as for :meth:`from_replay_buffer`
        :return: the dataset
        """
        from sb3_cbear.data.formats import read_replay_buffer_file

        return read_replay_buffer_file(path, trust_pickle=trust_pickle, **kwargs)

    # ------------------------------------------------------------------ basic properties
    def __len__(self) -> int:
        return len(self.observations)

    def __repr__(self) -> str:
        return (
            f"OfflineDataset(source={self.source!r}, env_id={self.env_id!r}, n={len(self)}, "
            f"observation_dim={self.observation_dim}, action_dim={self.action_dim})"
        )

    @property
    def observation_dim(self) -> int:
        """Width of an observation row."""
        return int(self.observations.shape[1])

    @property
    def action_dim(self) -> int:
        """Width of an action row."""
        return int(self.actions.shape[1])

    @property
    def env_id(self) -> str | None:
        """The Gymnasium id recorded with the data, or None."""
        env_id = self.metadata.get("env_id")
        return str(env_id) if env_id else None

    # ------------------------------------------------------------------ statistics
    def observation_mean_std(self, min_std: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and standard deviation of ``observations`` (z-score normalization, paper §5.1).

        Accumulated in float64 over chunks (two passes) so that no full-size temporary is made.

        :param min_std: floor on the std, so constant dimensions do not divide by ~0
        :return: ``(mean, std)`` float32 arrays of shape ``(obs_dim,)``
        """
        n = len(self)
        total = np.zeros(self.observation_dim, np.float64)
        for start in range(0, n, _CHUNK_ROWS):
            total += self.observations[start : start + _CHUNK_ROWS].sum(axis=0, dtype=np.float64)
        mean = total / n
        squares = np.zeros(self.observation_dim, np.float64)
        for start in range(0, n, _CHUNK_ROWS):
            centred = self.observations[start : start + _CHUNK_ROWS].astype(np.float64) - mean
            squares += np.einsum("ij,ij->j", centred, centred)
        std = np.maximum(np.sqrt(squares / n), min_std)
        return mean.astype(np.float32), std.astype(np.float32)

    def reference_returns(self) -> tuple[float, float] | None:
        """``(random_return, expert_return)`` from the metadata, or None when either is unknown."""
        low, high = self.metadata.get("random_return"), self.metadata.get("expert_return")
        if low is None or high is None:
            return None
        return float(low), float(high)

    def episode_starts(self) -> np.ndarray:
        """Index of the first row of every episode."""
        return _episode_starts(self.terminals, self.timeouts)

    def episode_lengths(self) -> np.ndarray:
        """Number of rows of every episode, in order."""
        return np.diff(np.append(self.episode_starts(), len(self)))

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return (float64 sum of rewards) of every episode, in order; partial episodes included."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts())

    def summary(self) -> str:
        """A human-readable description: source, env, sizes, episodes, flags, rewards, returns, actions."""
        returns = self.episode_returns()
        lengths = self.episode_lengths()
        rew = self.rewards.astype(np.float64)
        lines = [
            f"OfflineDataset from {self.source}",
            f"  env_id:            {self.env_id or 'unknown'}",
            f"  transitions:       {len(self)}",
            f"  observation_dim:   {self.observation_dim}",
            f"  action_dim:        {self.action_dim}",
            f"  episodes:          {len(returns)} (length min {lengths.min()}, mean {lengths.mean():.1f}, "
            f"max {lengths.max()})",
            f"  terminals:         {int(self.terminals.sum())}",
            f"  timeouts:          {int(self.timeouts.sum())}",
            f"  reward:            mean {rew.mean():.4g}, std {rew.std():.4g}, min {rew.min():.4g}, "
            f"max {rew.max():.4g}",
            f"  episode return:    mean {returns.mean():.4g}, std {returns.std():.4g}, "
            f"min {returns.min():.4g}, max {returns.max():.4g}",
            "  action range:      "
            + f"[{np.array2string(self.actions.min(axis=0), precision=3, separator=', ')}, "
            + f"{np.array2string(self.actions.max(axis=0), precision=3, separator=', ')}]",
        ]
        refs = self.reference_returns()
        if refs is not None:
            low, high = refs
            lines.append(f"  reference returns: random {low:.4g}, expert {high:.4g}")
            if high > low:
                score = 100.0 * (returns.mean() - low) / (high - low)
                lines.append(f"  normalized score of the data (mean episode return): {score:.1f}")
            else:
                lines.append("  normalized score: n/a (the expert reference is not above the random one)")
        else:
            lines.append("  reference returns: unknown")
        if self.metadata.get("next_observations_derived"):
            lines.append(
                f"  next_observations: derived inside episodes ({self.metadata.get('rows_dropped', 0)} "
                "timeout rows dropped)"
            )
        return "\n".join(lines)

    # ------------------------------------------------------------------ spaces
    def check_spaces(
        self, observation_space: spaces.Space, action_space: spaces.Space, clip_actions: bool = False
    ) -> OfflineDataset:
        """Check the data against an env's spaces.

        :param observation_space: the env's observation space (a Box; only its shape is checked)
        :param action_space: the env's action space (a Box; shape and bounds are checked)
        :param clip_actions: clip out-of-bounds actions (returning a clipped copy, with a warning)
            instead of raising :class:`ActionBoundsError`
        :return: ``self`` when everything is in bounds, else a dataset with clipped actions
        """
        obs_shape = tuple(getattr(observation_space, "shape", None) or ())
        if int(np.prod(obs_shape)) != self.observation_dim or len(obs_shape) != 1:
            raise SpaceMismatchError(
                f"{self.source}: key 'observations': the data has shape (N, {self.observation_dim}) "
                f"(observation shape ({self.observation_dim},)), but the env's observation space has shape "
                f"{obs_shape}; expected them to match"
            )
        act_shape = tuple(getattr(action_space, "shape", None) or ())
        if int(np.prod(act_shape)) != self.action_dim or len(act_shape) != 1:
            raise SpaceMismatchError(
                f"{self.source}: key 'actions': the data has shape (N, {self.action_dim}) "
                f"(action shape ({self.action_dim},)), but the env's action space has shape "
                f"{act_shape}; expected them to match"
            )
        low, high = _box_bounds(action_space, "action")
        return self._checked_actions(low, high, clip_actions)

    def _checked_actions(self, low: np.ndarray, high: np.ndarray, clip: bool) -> OfflineDataset:
        """Raise at the first action outside ``[low, high]``, or return a copy with actions clipped."""
        if low.shape != (self.action_dim,):
            raise SpaceMismatchError(
                f"{self.source}: key 'actions': bounds of shape {low.shape}; expected ({self.action_dim},)"
            )
        low32, high32 = low.astype(np.float32), high.astype(np.float32)
        first_bad: tuple[int, int] | None = None
        n_bad = 0
        for start in range(0, len(self), _CHUNK_ROWS):
            chunk = self.actions[start : start + _CHUNK_ROWS]
            bad = (chunk < low32) | (chunk > high32)
            count = int(bad.sum())
            if count and first_bad is None:
                row = int(np.flatnonzero(bad.any(axis=1))[0])
                first_bad = (start + row, int(np.flatnonzero(bad[row])[0]))
            n_bad += count
        if first_bad is None:
            return self
        row, col = first_bad
        where = (
            f"{n_bad} values outside the action bounds, the first at index {row}, column {col}: "
            f"{float(self.actions[row, col])!r} not in [{float(low[col])!r}, {float(high[col])!r}]"
        )
        if not clip:
            raise ActionBoundsError(
                f"{self.source}: key 'actions': {where}; expected low <= action <= high "
                "(pass clip_actions=True to clip them, with a warning)"
            )
        warnings.warn(f"{self.source}: clipping {where}", DatasetWarning, stacklevel=3)
        clipped = np.clip(self.actions, low32, high32)
        meta = dict(self.metadata)
        meta["actions_clipped"] = n_bad
        return self._trusted(
            self.observations, clipped, self.rewards, self.next_observations, self.terminals, self.timeouts,
            meta, self.source,
        )

    def infer_spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """The env's spaces for this data.

        In order: the exact spaces of ``gymnasium.make(env_id)`` when the metadata's ``env_id`` can be
        made (the env is closed right away); else Boxes from bounds stored in the metadata
        (``observation_low/high``, ``action_low/high``); else observation ``Box(-inf, inf)`` and an action
        Box spanning the data's min / max, never narrower than [-1, 1] (so that constant action
        dimensions do not give an empty Box).

        :return: ``(observation_space, action_space)``
        """
        import gymnasium as gym
        from gymnasium import spaces as gym_spaces

        if self.env_id:
            try:
                env = gym.make(self.env_id)
                try:
                    obs_space, act_space = env.observation_space, env.action_space
                finally:
                    env.close()
            except Exception:  # noqa: BLE001 - env not installed / unknown id: fall back to the data
                pass
            else:
                if (
                    isinstance(obs_space, gym_spaces.Box)
                    and isinstance(act_space, gym_spaces.Box)
                    and obs_space.shape == (self.observation_dim,)
                    and act_space.shape == (self.action_dim,)
                ):
                    return obs_space, act_space
                raise SpaceMismatchError(
                    f"{self.source}: env_id {self.env_id!r} has spaces {obs_space} / {act_space}, but the data "
                    f"has observation width {self.observation_dim} and action width {self.action_dim}"
                )
        meta = self.metadata
        if meta.get("observation_low") is not None and meta.get("observation_high") is not None:
            obs_space = gym_spaces.Box(
                np.asarray(meta["observation_low"], np.float32), np.asarray(meta["observation_high"], np.float32)
            )
        else:
            obs_space = gym_spaces.Box(-np.inf, np.inf, (self.observation_dim,), np.float32)
        if meta.get("action_low") is not None and meta.get("action_high") is not None:
            act_space = gym_spaces.Box(
                np.asarray(meta["action_low"], np.float32), np.asarray(meta["action_high"], np.float32)
            )
        else:
            low = np.minimum(self.actions.min(axis=0), -1.0).astype(np.float32)
            high = np.maximum(self.actions.max(axis=0), 1.0).astype(np.float32)
            act_space = gym_spaces.Box(low, high, dtype=np.float32)
        return obs_space, act_space

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | PathLike) -> None:
        """Write the D4RL HDF5 layout (temp file in the same folder, then ``os.replace``).

        Metadata become file attributes; values HDF5 cannot hold natively (None, dicts, lists of mixed
        types) are stored as JSON strings and decoded again on load. ``source`` is not written (the
        file itself is the source when read back).

        A path ending in ``.npz`` is written as an uncompressed npz instead (metadata as JSON under
        ``metadata_json``), which :meth:`from_npz` reads back.

        :param path: destination file (``.hdf5`` / ``.h5``, or ``.npz``)
        """
        from sb3_cbear.data.formats import write_hdf5, write_npz

        if str(path).lower().endswith(".npz"):
            write_npz(self, path)
        else:
            write_hdf5(self, path)

    def arrays(self) -> dict[str, np.ndarray]:
        """The six arrays by their D4RL key."""
        return {
            "observations": self.observations,
            "actions": self.actions,
            "rewards": self.rewards,
            "next_observations": self.next_observations,
            "terminals": self.terminals,
            "timeouts": self.timeouts,
        }


def _derive_next_observations(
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
