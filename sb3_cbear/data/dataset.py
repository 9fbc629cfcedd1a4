"""``OfflineDataset``: the one validated container every algorithm of the package trains from.

A dataset is one row per transition, in episode order:

- ``observations`` ``(N, obs_dim)`` float32, ``actions`` ``(N, act_dim)`` float32 in the env's own units,
  ``rewards`` ``(N,)`` float32, ``next_observations`` ``(N, obs_dim)`` float32,
- ``terminals`` ``(N,)`` bool (the MDP ended: never bootstrap), ``timeouts`` ``(N,)`` bool (the episode
  was cut by a time limit or by the end of recording: bootstrap),
- ``metadata`` (``env_id``, ``source``, ``random_return`` / ``expert_return`` when known, file attributes).

Every constructor goes through one door, :meth:`OfflineDataset.from_arrays` (readers reach it through
:meth:`OfflineDataset.from_columns`); its rules (casts, finite values, 0/1 flags, repairs, derived next
observations) are listed and applied in :mod:`sb3_cbear.data.validation`.

Through :meth:`OfflineDataset.from_columns` (the readers) arrays already float32 are not copied; ``from_arrays``
copies what still shares memory with the caller's arrays unless ``copy=False``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_cbear.data.errors import SpaceMismatchError
from sb3_cbear.data.formats import (
    read_hdf5,
    read_minari,
    read_npz,
    read_replay_buffer,
    read_replay_buffer_file,
    write_hdf5,
    write_npz,
)
from sb3_cbear.data.scores import normalize_return
from sb3_cbear.data.validation import (
    CHUNK_ROWS,
    Columns,
    box_bounds,
    check_action_bounds,
    episode_starts,
    validate_columns,
)

if TYPE_CHECKING:  # pragma: no cover
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

class OfflineDataset:
    """A validated offline RL dataset (see the module docstring for the rules applied at the door).

    Build one with :func:`sb3_cbear.data.load_dataset` (files, Minari ids, SB3 buffers) or :meth:`from_arrays`;
    :meth:`from_hdf5`, :meth:`from_npz`, :meth:`from_minari`, :meth:`from_replay_buffer` and
    :meth:`from_replay_buffer_file` are shortcuts to one reader each.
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
    def _trusted(cls, columns: Columns) -> OfflineDataset:
        """Assemble a dataset from columns already validated (:func:`validate_columns`: no checks, no copies)."""
        self = cls.__new__(cls)
        self.observations = columns.observations
        self.actions = columns.actions
        self.rewards = columns.rewards
        self.next_observations = columns.next_observations
        self.terminals = columns.terminals
        self.timeouts = columns.timeouts
        self.metadata = columns.metadata
        self.source = columns.source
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
            arrays afterwards cannot put NaN or out-of-bounds values into a dataset that passed validation;
            :meth:`from_columns` (the readers, whose arrays are their own) passes ``False``
        :return: the validated dataset
        """
        columns = Columns(
            observations, actions, rewards, terminals, timeouts, next_observations, dict(metadata or {}), str(source)
        )
        dataset = cls._trusted(validate_columns(columns, copy=copy, stacklevel=3))
        if action_space is not None:
            dataset = dataset.check_actions(action_space, clip_actions, _stacklevel=3)
            low, high = box_bounds(action_space, "action")
            dataset.metadata["action_low"] = low.tolist()
            dataset.metadata["action_high"] = high.tolist()
        return dataset

    @classmethod
    def from_columns(
        cls, columns: Columns, clip_actions: bool = False, action_space: spaces.Space | None = None
    ) -> OfflineDataset:
        """The one step from a reader's columns to a dataset: :meth:`from_arrays` without copies (a reader's arrays
        are its own).

        :param columns: what a reader of :mod:`sb3_cbear.data.formats` returned
        :param clip_actions: see :meth:`from_arrays`
        :param action_space: see :meth:`from_arrays`
        :return: the validated dataset
        """
        return cls.from_arrays(
            columns.observations,
            columns.actions,
            columns.rewards,
            columns.terminals,
            timeouts=columns.timeouts,
            next_observations=columns.next_observations,
            metadata=columns.metadata,
            source=columns.source,
            clip_actions=clip_actions,
            action_space=action_space,
            copy=False,
        )

    # Shortcuts to one reader each; :func:`sb3_cbear.data.load_dataset` picks the reader by itself.
    @classmethod
    def from_hdf5(cls, path: str | PathLike, **kwargs: Any) -> OfflineDataset:
        """:func:`~sb3_cbear.data.formats.read_hdf5` then :meth:`from_columns` (``kwargs``: ``clip_actions``,
        ``action_space``)."""
        return cls.from_columns(read_hdf5(path), **kwargs)

    @classmethod
    def from_npz(cls, path: str | PathLike, **kwargs: Any) -> OfflineDataset:
        """:func:`~sb3_cbear.data.formats.read_npz` (never unpickles) then :meth:`from_columns` (``kwargs``:
        ``clip_actions``, ``action_space``)."""
        return cls.from_columns(read_npz(path), **kwargs)

    @classmethod
    def from_minari(cls, dataset_id: str, **kwargs: Any) -> OfflineDataset:
        """:func:`~sb3_cbear.data.formats.read_minari` (local datasets only, never downloads) then
        :meth:`from_columns` (``kwargs``: ``clip_actions``, ``action_space``)."""
        return cls.from_columns(read_minari(dataset_id), **kwargs)

    @classmethod
    def from_replay_buffer(
        cls, buffer: ReplayBuffer, action_space: spaces.Space | None = None, clip_actions: bool = False
    ) -> OfflineDataset:
        """:func:`~sb3_cbear.data.formats.read_replay_buffer` then :meth:`from_columns`.

        SB3's off-policy algorithms store Box actions scaled to [-1, 1]; pass the env's ``action_space``
        to get them back in the env's units (without it, actions are taken as stored).
        """
        return cls.from_columns(read_replay_buffer(buffer, action_space), clip_actions, action_space)

    @classmethod
    def from_replay_buffer_file(
        cls,
        path: str | PathLike,
        trust_pickle: bool = False,
        action_space: spaces.Space | None = None,
        clip_actions: bool = False,
    ) -> OfflineDataset:
        """:func:`~sb3_cbear.data.formats.read_replay_buffer_file` (an SB3 pickle: refused unless
        ``trust_pickle=True``, since unpickling runs code chosen by whoever wrote the file) then :meth:`from_columns`."""
        return cls.from_columns(read_replay_buffer_file(path, trust_pickle, action_space), clip_actions, action_space)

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
        for start in range(0, n, CHUNK_ROWS):
            total += self.observations[start : start + CHUNK_ROWS].sum(axis=0, dtype=np.float64)
        mean = total / n
        squares = np.zeros(self.observation_dim, np.float64)
        for start in range(0, n, CHUNK_ROWS):
            centred = self.observations[start : start + CHUNK_ROWS].astype(np.float64) - mean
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
        return episode_starts(self.terminals, self.timeouts)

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
            score = normalize_return(returns.mean(), low, high)
            if score is not None:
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
        for key, kind, dim, space in (
            ("observations", "observation", self.observation_dim, observation_space),
            ("actions", "action", self.action_dim, action_space),
        ):
            shape = tuple(getattr(space, "shape", None) or ())
            if int(np.prod(shape)) != dim or len(shape) != 1:
                raise SpaceMismatchError(
                    f"{self.source}: key '{key}': the data has shape (N, {dim}) ({kind} shape ({dim},)), but the env's "
                    f"{kind} space has shape {shape}; expected them to match"
                )
        return self.check_actions(action_space, clip_actions, _stacklevel=3)

    def check_actions(
        self, action_space: spaces.Space, clip_actions: bool = False, _stacklevel: int = 2
    ) -> OfflineDataset:
        """Check the actions against the bounds of a Box action space (its width must match the data's).

        :param action_space: the env's action space
        :param clip_actions: clip out-of-bounds actions (returning a clipped copy, with a warning)
            instead of raising :class:`ActionBoundsError`
        :param _stacklevel: of the clipping warning, as for ``warnings.warn`` called here
        :return: ``self`` when every action is in bounds, else a dataset with clipped actions
            (``actions_clipped`` in its metadata)
        """
        low, high = box_bounds(action_space, "action")
        actions, n_clipped = check_action_bounds(
            self.actions, low, high, self.source, clip_actions, stacklevel=_stacklevel + 1
        )
        if not n_clipped:
            return self
        meta = dict(self.metadata)
        meta["actions_clipped"] = n_clipped
        return self._trusted(Columns(
            self.observations, actions, self.rewards, self.terminals, self.timeouts, self.next_observations, meta,
            self.source,
        ))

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
        if str(path).lower().endswith(".npz"):
            write_npz(self.arrays(), self.metadata, path)
        else:
            write_hdf5(self.arrays(), self.metadata, path)

    def best_episodes(self, fraction: float) -> OfflineDataset:
        """The episodes whose undiscounted return is in the top ``fraction``, their rows in the order they had: the data
        of 10%BC (behavior cloning of the best tenth of the episodes, Chen et al. 2021), the simplest filter that uses
        the returns. At least one episode is kept; ties at the threshold are all kept.

        :param fraction: in (0, 1]
        """
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"{self.source}: best_episodes needs a fraction in (0, 1], got {fraction!r}")
        returns, starts, lengths = self.episode_returns(), self.episode_starts(), self.episode_lengths()
        count = max(1, int(round(fraction * len(returns))))
        threshold = np.sort(returns)[::-1][count - 1]
        rows = np.concatenate([np.arange(start, start + length) for start, length, ret
                               in zip(starts, lengths, returns, strict=True) if ret >= threshold])
        columns = {key: value[rows] for key, value in self.arrays().items()}
        return type(self).from_arrays(**columns, metadata=dict(self.metadata),
                                      source=f"{self.source} (best {fraction:g} of its episodes)")

    @classmethod
    def concatenate(cls, datasets: Sequence[OfflineDataset], source: str | None = None) -> OfflineDataset:
        """One dataset of several of one env, one after another (D4RL's medium-expert: medium, then expert). Every part
        ends with an episode end (the door marks a trailing partial episode as truncated), so no episode crosses a seam.

        :param datasets: two or more datasets with the same observation and action sizes (and env, where recorded)
        :param source: the result's name (default: the parts' names joined by " + ")
        """
        if len(datasets) < 2:
            raise ValueError(f"concatenate needs two or more datasets, got {len(datasets)}")
        first = datasets[0]
        for other in datasets[1:]:
            if (other.observation_dim, other.action_dim) != (first.observation_dim, first.action_dim):
                raise ValueError(f"{other.source}: observations and actions of sizes {other.observation_dim} and "
                                 f"{other.action_dim}; {first.source} has {first.observation_dim} and {first.action_dim}")
            if other.env_id and first.env_id and other.env_id != first.env_id:
                raise ValueError(f"{other.source}: env {other.env_id}; {first.source} is of {first.env_id}")
        columns = {key: np.concatenate([d.arrays()[key] for d in datasets]) for key in first.arrays()}
        return cls.from_arrays(**columns, metadata=dict(first.metadata),
                               source=source or " + ".join(d.source for d in datasets))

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

