"""``load_dataset``: the one dispatcher, from whatever names a dataset to a validated :class:`OfflineDataset`.

It picks the reader of :mod:`sb3_cbear.data.formats` by the suffix (or, for another suffix, by the file's
signature) and takes the reader's columns through the door (:meth:`OfflineDataset.from_columns`).
"""

from __future__ import annotations

import zipfile
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_cbear.data.dataset import OfflineDataset
from sb3_cbear.data.errors import CorruptFileError, DatasetError, DatasetNotFoundError
from sb3_cbear.data.formats import (
    HDF5_SUFFIXES,
    NPZ_SUFFIXES,
    PICKLE_SUFFIXES,
    read_hdf5,
    read_minari,
    read_npz,
    read_replay_buffer,
    read_replay_buffer_file,
)
from sb3_cbear.data.validation import Columns

if TYPE_CHECKING:  # pragma: no cover
    from gymnasium import spaces


def load_dataset(
    spec: Any, action_space: spaces.Space | None = None, clip_actions: bool = False, trust_pickle: bool = False
) -> OfflineDataset:
    """Load a dataset from whatever it is given.

    - an :class:`OfflineDataset`: returned as is, or with ``action_space`` checked against its bounds
      (:meth:`OfflineDataset.check_actions`);
    - an SB3 ``ReplayBuffer``: :func:`~sb3_cbear.data.formats.read_replay_buffer`;
    - a path ending in ``.hdf5`` / ``.h5``: :func:`~sb3_cbear.data.formats.read_hdf5`; ``.npz``:
      :func:`~sb3_cbear.data.formats.read_npz`; ``.pkl`` / ``.pickle``:
      :func:`~sb3_cbear.data.formats.read_replay_buffer_file` (needs ``trust_pickle=True``);
      an existing file with another suffix is sniffed (HDF5 signature, zip);
    - anything else that names no existing file: a local Minari dataset id
      (:func:`~sb3_cbear.data.formats.read_minari`).

    :param spec: see above
    :param action_space: check the actions against its bounds and record them in the metadata; for SB3 buffers,
        also unscale the stored [-1, 1] actions to the env's units
    :param clip_actions: clip out-of-bounds actions (with a warning) instead of raising
        :class:`~sb3_cbear.data.ActionBoundsError`
    :param trust_pickle: allow unpickling an SB3 replay-buffer file (it runs code chosen by whoever wrote it)
    :return: the validated dataset
    """
    from stable_baselines3.common.buffers import ReplayBuffer

    if isinstance(spec, OfflineDataset):
        return spec if action_space is None else spec.check_actions(action_space, clip_actions, _stacklevel=3)
    if isinstance(spec, ReplayBuffer):
        columns = read_replay_buffer(spec, action_space=action_space)
    elif isinstance(spec, (str, PathLike)):
        columns = _read_path(spec, action_space, trust_pickle)
    else:
        raise DatasetError(
            f"cannot load a dataset from a {type(spec).__name__}; expected a path, a Minari id, "
            "an OfflineDataset or an SB3 ReplayBuffer"
        )
    return OfflineDataset.from_columns(columns, clip_actions=clip_actions, action_space=action_space)


def _read_path(spec: str | PathLike, action_space: spaces.Space | None, trust_pickle: bool) -> Columns:
    """The reader a path (or a Minari id) calls for, by suffix, then by signature."""
    path = Path(spec)
    suffix = path.suffix.lower()
    try:
        path.stat()
    except (FileNotFoundError, NotADirectoryError):
        pass  # no such file: a Minari id, or the reader says "no such file"
    except OSError as exc:  # e.g. ENAMETOOLONG, EACCES: pathlib's is_dir() would raise it bare
        shown = str(spec) if len(str(spec)) <= 200 else f"{str(spec)[:200]}... ({len(str(spec))} characters)"
        raise DatasetNotFoundError(
            f"{shown}: cannot be accessed ({exc.strerror}); expected a .hdf5/.npz file or a Minari id"
        ) from exc
    if path.is_dir():
        raise DatasetError(f"{spec}: is a folder; expected a .hdf5/.npz file or a Minari id")
    if suffix in HDF5_SUFFIXES:
        return read_hdf5(path)
    if suffix in NPZ_SUFFIXES:
        return read_npz(path)
    if suffix in PICKLE_SUFFIXES:
        return read_replay_buffer_file(path, trust_pickle=trust_pickle, action_space=action_space)
    if path.is_file():
        import h5py

        if h5py.is_hdf5(path):
            return read_hdf5(path)
        if zipfile.is_zipfile(path):
            return read_npz(path)
        raise CorruptFileError(f"{spec}: unknown format (suffix {suffix!r}); expected .hdf5, .h5, .npz or .pkl")
    return read_minari(str(spec))
