"""Serving a dataset to SB3: a fixed replay buffer of exactly N transitions, and the ε-neighbor index.

``OfflineReplayBuffer`` is an SB3 ``ReplayBuffer`` (so everything that expects one keeps working), filled
by array assignment from an :class:`~sb3_cbear.data.OfflineDataset`, with a faster sampling path: the
arrays are also held as torch tensors (zero-copy views on CPU) and a batch is five ``index_select``
calls on indices drawn with torch's global RNG (so ``set_random_seed`` makes runs reproducible).

``NeighborIndex`` answers CBEAR's pairing query (paper §4.2.3): for a batch of transition indices, one
partner transition whose z-scored state lies within ε (L2), or -1. It is built once with a k-d tree; a
batch then costs O(batch) tensor ops and no host synchronisation.
"""

from __future__ import annotations

import hashlib
import weakref
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_cbear.data.dataset import OfflineDataset
from sb3_cbear.data.errors import DatasetError, ShapeError
from sb3_cbear.data.validation import box_bounds

# Names of the tensor views; they are dropped from pickles and rebuilt from the numpy arrays.
_TENSOR_ATTR = "_tensors"


class MemberSampler(Protocol):
    """Where the random draws of K models trained together come from, one generator per model, each model's rows a
    contiguous block. :class:`sb3_cbear.common.members.Members` is one; the caller passes it, so that the data layer
    needs nothing of the training code.
    """

    def randint(self, high: int, rows_per_member: int, device: th.device) -> th.Tensor:
        """``rows_per_member`` uniform integers in [0, high) per member, member blocks in order."""
        ...

    def rand(self, shape: Sequence[int], device: th.device, dtype: th.dtype = th.float32) -> th.Tensor:
        """U[0, 1) draws of ``shape``, whose first dimension counts the rows of all members."""
        ...


class OfflineReplayBuffer(ReplayBuffer):
    """A read-only SB3 replay buffer holding a whole offline dataset (``full=True``, ``pos=0``).

    Build it with :meth:`from_dataset`. Contents (``n_envs=1``, ``handle_timeout_termination=True``):

    - ``actions`` scaled to [-1, 1] with the action space bounds (``2 * (a - low) / (high - low) - 1``),
      as SB3 keeps them for its squashed policies;
    - ``observations`` / ``next_observations`` z-scored with ``obs_mean`` / ``obs_std`` when given
      (the algorithm stores the same statistics in its policy and applies them at predict time);
    - ``dones`` = terminals and ``timeouts`` = timeouts, so both SB3's ``sample`` and this class's return
      ``done = terminal and not timeout``: a timeout row bootstraps, a terminal row does not.

    All arrays are float32 (SB3 would use the observation space's dtype, float64 for MuJoCo, doubling
    the memory). Without normalization, observations share memory with the dataset.
    """

    @classmethod
    def from_dataset(
        cls,
        dataset: OfflineDataset,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "cpu",
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
    ) -> OfflineReplayBuffer:
        """Fill a buffer of exactly ``len(dataset)`` transitions from ``dataset``.

        :param dataset: the validated dataset
        :param observation_space: the env's observation space (shape checked against the data)
        :param action_space: the env's Box action space (shape and bounds checked; used for scaling)
        :param device: where the sampling tensors live (CPU: zero-copy views; else a copy on the device)
        :param obs_mean: per-dimension mean for z-scoring observations, or None for raw observations
        :param obs_std: per-dimension std (must be > 0), given together with ``obs_mean``
        :return: the buffer
        """
        dataset.check_spaces(observation_space, action_space)  # raises with both shapes / the bad action
        if (obs_mean is None) != (obs_std is None):
            raise ValueError("obs_mean and obs_std must be given together")
        low, high = box_bounds(action_space, "action")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise DatasetError(
                f"{dataset.source}: key 'actions': the action space {action_space} has infinite or empty bounds; "
                "expected finite low < high to scale actions to [-1, 1]"
            )

        self = cls.__new__(cls)
        # BaseBuffer.__init__ only records sizes and spaces; ReplayBuffer.__init__ would allocate
        # (N, 1, obs_dim) zeros in the space's dtype for every array, which are replaced right away.
        BaseBuffer.__init__(self, len(dataset), observation_space, action_space, device=device, n_envs=1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = True
        n, obs_dim, act_dim = len(dataset), dataset.observation_dim, dataset.action_dim

        if obs_mean is not None:
            mean = np.asarray(obs_mean, np.float32).reshape(obs_dim)
            std = np.asarray(obs_std, np.float32).reshape(obs_dim)
            if not np.all(std > 0) or not np.all(np.isfinite(mean)):
                raise ValueError(f"obs_std must be > 0 and obs_mean finite, got mean={mean}, std={std}")
            self.observations = _zscore(dataset.observations, mean, std).reshape(n, 1, obs_dim)
            self.next_observations = _zscore(dataset.next_observations, mean, std).reshape(n, 1, obs_dim)
            self.obs_mean, self.obs_std = mean, std
        else:
            self.observations = dataset.observations.reshape(n, 1, obs_dim)
            self.next_observations = dataset.next_observations.reshape(n, 1, obs_dim)
            self.obs_mean, self.obs_std = None, None
        self.actions = scale_actions(dataset.actions, low, high).reshape(n, 1, act_dim)
        self.rewards = dataset.rewards.reshape(n, 1)
        self.dones = dataset.terminals.astype(np.float32).reshape(n, 1)
        self.timeouts = dataset.timeouts.astype(np.float32).reshape(n, 1)
        self.pos = 0
        self.full = True
        self._build_tensors()
        return self

    def _build_tensors(self) -> None:
        """Torch views of the arrays for the sampling hot path (copies when the device is not the CPU)."""
        n = self.buffer_size

        def as_tensor(array: np.ndarray) -> th.Tensor:
            tensor = th.from_numpy(np.ascontiguousarray(array.reshape(n, -1)))
            return tensor if self.device.type == "cpu" else tensor.to(self.device)

        # Precomputed once: SB3's sample computes dones * (1 - timeouts) at every call.
        bootstrap_done = (self.dones * (1.0 - self.timeouts)).astype(np.float32)
        setattr(
            self,
            _TENSOR_ATTR,
            (
                as_tensor(self.observations),
                as_tensor(self.actions),
                as_tensor(self.next_observations),
                as_tensor(bootstrap_done),
                as_tensor(self.rewards),
            ),
        )

    # ------------------------------------------------------------------ sampling
    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """Sample ``batch_size`` transitions uniformly (with replacement) using torch's global RNG.

        :param batch_size: number of transitions
        :param env: a ``VecNormalize`` to normalize with; when given, SB3's own (numpy-RNG) path is used
        :return: observations, actions, next_observations, dones (``terminal and not timeout``), rewards;
            each ``(batch_size, dim)`` float32 on the buffer's device
        """
        if env is not None:
            return super().sample(batch_size, env=env)
        return self.get_samples(th.randint(self.buffer_size, (batch_size,), device=self.device))

    def sample_indices(self, batch_size: int, members: MemberSampler | None = None) -> th.Tensor:
        """Uniform transition indices drawn with torch's global RNG (K stacked ``members``: each from its own).

        :param batch_size: number of indices (per member)
        :param members: the generators of K models trained together (None: one model, torch's global generator)
        :return: ``(batch_size,)`` int64 tensor on the buffer's device (``(K·batch_size,)``, member blocks in order)
        """
        if members is None:
            return th.randint(self.buffer_size, (batch_size,), device=self.device)
        return members.randint(self.buffer_size, batch_size, device=self.device)

    def get_samples(self, indices: th.Tensor) -> ReplayBufferSamples:
        """The transitions at ``indices`` (e.g. from :meth:`sample_indices` or a :class:`NeighborIndex`).

        :param indices: int64 tensor of row indices, on the buffer's device
        :return: the batch, as for :meth:`sample`
        """
        obs, act, nxt, done, rew = getattr(self, _TENSOR_ATTR)
        return ReplayBufferSamples(
            th.index_select(obs, 0, indices),
            th.index_select(act, 0, indices),
            th.index_select(nxt, 0, indices),
            th.index_select(done, 0, indices),
            th.index_select(rew, 0, indices),
        )

    # ------------------------------------------------------------------ read-only
    def add(self, *args: Any, **kwargs: Any) -> None:
        """Refused: an offline buffer holds exactly its dataset."""
        raise RuntimeError("OfflineReplayBuffer is read-only: it holds exactly its dataset (build a new one)")

    def extend(self, *args: Any, **kwargs: Any) -> None:
        """Refused, as :meth:`add`."""
        self.add()

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        # The tensor views would be pickled as second copies of the data: drop them, rebuild on load.
        state = self.__dict__.copy()
        state.pop(_TENSOR_ATTR, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._build_tensors()


def scale_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map env-unit actions in ``[low, high]`` to [-1, 1] (SB3's ``policy.scale_action``), float32.

    The result is clipped to [-1, 1]: only float rounding can take an in-bounds action past it.

    :param actions: ``(N, act_dim)``
    :param low: ``(act_dim,)`` lower bounds
    :param high: ``(act_dim,)`` upper bounds
    :return: ``(N, act_dim)`` float32
    """
    low64, high64 = np.asarray(low, np.float64), np.asarray(high, np.float64)
    if np.all(low64 == -1.0) and np.all(high64 == 1.0):
        return actions  # already in [-1, 1]: share the dataset's array
    scale = (2.0 / (high64 - low64)).astype(np.float32)
    offset = (-2.0 * low64 / (high64 - low64) - 1.0).astype(np.float32)
    out = np.empty_like(actions, dtype=np.float32)
    np.multiply(actions, scale, out=out)
    out += offset
    np.clip(out, -1.0, 1.0, out=out)
    return out


def _zscore(array: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``(array - mean) / std`` in float32 into one new array (no float64 temporary)."""
    out = np.empty_like(array, dtype=np.float32)
    np.subtract(array, mean, out=out)
    out /= std
    return out


# NeighborIndex.shared's cache: (observations' digest, shape, dtype, epsilon, max_neighbors, device) -> index
_SHARED_INDEXES: weakref.WeakValueDictionary = weakref.WeakValueDictionary()


class NeighborIndex:
    """For each transition, up to ``max_neighbors`` partners whose z-scored state is within ``epsilon``.

    Built once with ``scipy.spatial.cKDTree.query(x, k=max_neighbors + 1, distance_upper_bound=epsilon)``
    in chunks (bounded memory). The row itself is excluded; another row with an identical state is a
    valid partner. **Truncation:** when more than ``max_neighbors`` rows lie within ε, only the
    ``max_neighbors`` nearest are kept (ties in distance broken by the tree), so partners are drawn
    uniformly among those, not among all ε-neighbors.

    :param normalized_observations: ``(N, obs_dim)`` z-scored observations (the buffer's observations)
    :param epsilon: L2 radius (paper §4.2.3: 0.01)
    :param max_neighbors: neighbors kept per row
    :param device: where the index tensors live
    :param chunk_size: rows queried at a time
    """

    def __init__(
        self,
        normalized_observations: np.ndarray,
        epsilon: float = 0.01,
        max_neighbors: int = 16,
        device: th.device | str = "cpu",
        chunk_size: int = 8192,
    ) -> None:
        from scipy.spatial import cKDTree

        x = np.asarray(normalized_observations, dtype=np.float64)  # cKDTree works in float64 anyway
        if x.ndim == 1:
            x = x.reshape(-1, 1)
        if x.ndim != 2 or len(x) == 0:
            raise ShapeError(f"NeighborIndex: observations of shape {x.shape}; expected (N, obs_dim) with N > 0")
        if not np.all(np.isfinite(x)):
            raise ShapeError("NeighborIndex: observations contain NaN or inf; expected finite values")
        if epsilon <= 0 or max_neighbors < 1:
            raise ValueError(f"NeighborIndex: expected epsilon > 0 and max_neighbors >= 1, got {epsilon}, {max_neighbors}")
        self.epsilon = float(epsilon)
        self.max_neighbors = int(max_neighbors)
        n, k = len(x), int(max_neighbors)
        tree = cKDTree(x)
        neighbors = np.full((n, k), -1, dtype=np.int64)
        counts = np.zeros(n, dtype=np.int64)
        columns = np.arange(k)[None, :]
        for start in range(0, n, chunk_size):
            stop = min(start + chunk_size, n)
            _, idx = tree.query(x[start:stop], k=k + 1, distance_upper_bound=self.epsilon, workers=-1)
            idx = idx.reshape(stop - start, k + 1)
            # Missing neighbors come back as index n. Only the row itself is excluded, so an exact
            # duplicate elsewhere stays a partner (and self may be absent when k+1 duplicates tie).
            valid = (idx < n) & (idx != np.arange(start, stop)[:, None])
            order = np.argsort(~valid, axis=1, kind="stable")  # valid first, distance order kept
            kept = np.take_along_axis(idx, order, axis=1)[:, :k]
            count = np.minimum(valid.sum(axis=1), k)
            kept[columns >= count[:, None]] = -1
            neighbors[start:stop] = kept
            counts[start:stop] = count
        self.device = th.device(device)
        self.neighbors = th.from_numpy(neighbors).to(self.device)
        self.counts = th.from_numpy(counts).to(self.device)
        self.coverage = float((counts > 0).mean())

    def __len__(self) -> int:
        return int(self.counts.shape[0])

    @classmethod
    def shared(cls, normalized_observations: np.ndarray, epsilon: float = 0.01, max_neighbors: int = 16,
               device: th.device | str = "cpu") -> NeighborIndex:
        """The index of these observations, built once while any model holds it.

        An index is a pure function of the z-scored observations, ε and the kept-neighbor count, and nothing writes
        to it after it is built; K seeds of one configuration on one dataset (``train_seeds``, a benchmark cell's
        seeds) would otherwise each spend the k-d tree's queries (minutes on 100K MuJoCo rows) on the same answer.
        Kept in a weak cache: an index no model references any more is freed.
        """
        x = np.ascontiguousarray(normalized_observations)
        key = (hashlib.sha1(x.view(np.uint8).reshape(-1)).hexdigest(), x.shape, str(x.dtype), float(epsilon),
               int(max_neighbors), str(th.device(device)))
        index = _SHARED_INDEXES.get(key)
        if index is None:
            index = cls(x, epsilon, max_neighbors, device)
            _SHARED_INDEXES[key] = index
        return index

    def partners(self, indices: th.Tensor, members: MemberSampler | None = None) -> th.Tensor:
        """One partner per index, uniform among its kept neighbors (torch's global RNG), or -1 if none.

        :param indices: ``(B,)`` int64 row indices on the index's device
        :param members: the generators of K models trained together, whose rows ``indices`` holds in member blocks
            (None: one model, torch's global generator)
        :return: ``(B,)`` int64 partner indices, -1 where a row has no neighbor within ε
        """
        count = th.index_select(self.counts, 0, indices)
        # float64: u * count < count holds exactly for u < 1 (float32 could round up to count).
        # Rows with no neighbor get pick 0 and read column 0, which is -1.
        if members is None:
            uniform = th.rand(tuple(indices.shape), device=self.device, dtype=th.float64)
        else:
            uniform = members.rand(indices.shape, device=self.device, dtype=th.float64)
        pick = (uniform * count).long()
        # One flat gather instead of 2-D advanced indexing (several times faster on CPU).
        return th.take(self.neighbors, indices * self.max_neighbors + pick)
