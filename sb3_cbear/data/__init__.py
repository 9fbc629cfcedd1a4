"""Offline data layer: load, validate and serve offline datasets.

``load_dataset`` / ``OfflineDataset`` bring data in (D4RL HDF5, Minari, npz, arrays, SB3 buffers) and
validate it at the door; ``OfflineReplayBuffer`` serves it to SB3; ``NeighborIndex`` pairs states within
ε for CBEAR. All validation errors derive from ``DatasetError`` (a ``ValueError``).

Modules, each importing only those above it: ``errors`` → ``validation`` (the door's checks and the
``Columns`` a reader returns) → ``formats`` (one reader / writer per format) → ``dataset``
(``OfflineDataset``) → ``loading`` (``load_dataset``, the dispatcher) and ``buffer``; ``scores`` (the
normalized score and its reference returns) imports none of them, and ``dataset`` uses it.

The data layer is the bottom of the package: it imports nothing of the algorithms, of their shared base
(``sb3_cbear.common``) or of the command line, which all build on it.
"""

from sb3_cbear.data.buffer import NeighborIndex, OfflineReplayBuffer, scale_actions
from sb3_cbear.data.dataset import OfflineDataset
from sb3_cbear.data.errors import (
    ActionBoundsError,
    CorruptFileError,
    DatasetError,
    DatasetNotFoundError,
    DatasetTooLargeError,
    DatasetWarning,
    FlagError,
    LengthMismatchError,
    MinariEpisodeError,
    MissingKeyError,
    NonFiniteError,
    ShapeError,
    SpaceMismatchError,
    UnsafeFileError,
)
from sb3_cbear.data.formats import available_memory_bytes
from sb3_cbear.data.loading import load_dataset
from sb3_cbear.data.validation import MAX_ABS_VALUE

__all__ = [
    "MAX_ABS_VALUE",
    "ActionBoundsError",
    "CorruptFileError",
    "DatasetError",
    "DatasetNotFoundError",
    "DatasetTooLargeError",
    "DatasetWarning",
    "FlagError",
    "LengthMismatchError",
    "MinariEpisodeError",
    "MissingKeyError",
    "NeighborIndex",
    "NonFiniteError",
    "OfflineDataset",
    "OfflineReplayBuffer",
    "ShapeError",
    "SpaceMismatchError",
    "UnsafeFileError",
    "available_memory_bytes",
    "load_dataset",
    "scale_actions",
]
