"""Readers (and the writers) of the formats an :class:`~sb3_cbear.data.OfflineDataset` comes from; one reader each.

Every reader turns its format into :class:`~sb3_cbear.data.validation.Columns` (plain arrays plus metadata), which
:meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>` takes through the door, so all
validation rules live in one place (``validation.py``). What is checked here is what only the format knows: missing
keys, unsafe file features, sizes in headers, corrupt files and Minari episode structure. This module does not import
``dataset.py``: :func:`sb3_cbear.data.load_dataset` picks the reader and builds the dataset.

Safety rules:

- HDF5: external links, datasets with external storage and virtual datasets are refused (they make a
  file read other files of the machine).
- npz: loaded with ``allow_pickle=False``; an object array is refused with the reason.
- SB3 replay-buffer pickles: refused unless ``trust_pickle=True`` (unpickling runs arbitrary code).
- Before any array is read, its size from the file header is compared with the memory available
  (:func:`available_memory_bytes`); a file that would not fit is refused with the size it needs.
"""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from collections.abc import Mapping
from os import PathLike
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_cbear.data.errors import (
    ActionBoundsError,
    CorruptFileError,
    DatasetError,
    DatasetNotFoundError,
    DatasetTooLargeError,
    DatasetWarning,
    MinariEpisodeError,
    MissingKeyError,
    ShapeError,
    UnsafeFileError,
)
from sb3_cbear.data.validation import DATA_KEYS, REQUIRED_KEYS, Columns, box_bounds
from sb3_cbear.fileio import temporary_sibling

if TYPE_CHECKING:  # pragma: no cover
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

HDF5_SUFFIXES = (".hdf5", ".h5")
NPZ_SUFFIXES = (".npz",)
PICKLE_SUFFIXES = (".pkl", ".pickle")
FILE_SUFFIXES = HDF5_SUFFIXES + NPZ_SUFFIXES + PICKLE_SUFFIXES

#: Environment variable overriding the memory (bytes) a dataset may need; for tests and containers
#: whose /proc/meminfo does not reflect their limit.
MEMORY_ENV_VAR = "SB3_CBEAR_AVAILABLE_MEMORY"
#: Attribute listing the metadata keys stored as JSON strings (decoded again on load).
JSON_KEYS_ATTR = "_json_keys"
#: npz key holding the metadata as a JSON string.
NPZ_METADATA_KEY = "metadata_json"


# ---------------------------------------------------------------------------------------------- memory
def available_memory_bytes() -> int | None:
    """Memory a dataset may use: ``$SB3_CBEAR_AVAILABLE_MEMORY`` if set, else ``MemAvailable`` of
    ``/proc/meminfo``, else psutil's, else None (no check)."""
    override = os.environ.get(MEMORY_ENV_VAR)
    if override:
        return int(float(override))
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:  # pragma: no cover
        return None


def _check_memory(source: str, sizes: dict[str, int]) -> None:
    """Refuse before reading when the arrays (sizes from the header, in bytes) would not fit in memory.

    Without ``next_observations`` in the file, the door derives them: they count as large as ``observations``.
    """
    sizes = dict(sizes)
    sizes.setdefault("next_observations", sizes["observations"])
    needed = sum(sizes.values())
    available = available_memory_bytes()
    if available is not None and needed > available:
        biggest = max(sizes, key=sizes.get)  # type: ignore[arg-type]
        raise DatasetTooLargeError(
            f"{source}: key '{biggest}': the arrays need {needed / 1e9:.2f} GB once loaded "
            f"('{biggest}' alone {sizes[biggest] / 1e9:.2f} GB), but only {available / 1e9:.2f} GB of memory "
            f"is available; expected a dataset that fits (override with ${MEMORY_ENV_VAR})"
        )


def _existing_file(path: str | PathLike, expected: str) -> str:
    """``path`` as a string (the source named in messages); :class:`DatasetNotFoundError` when no file is there."""
    source = os.fspath(path)
    if not os.path.isfile(source):
        raise DatasetNotFoundError(f"{source}: no such file; expected {expected}")
    return source


def _missing_key(source: str, key: str, found: Any) -> MissingKeyError:
    """The error for a required key absent from a file holding the keys ``found``."""
    return MissingKeyError(
        f"{source}: key '{key}' is missing (found {sorted(found)}); expected "
        + ", ".join(REQUIRED_KEYS)
        + " (and optionally timeouts, next_observations)"
    )


def _loaded_bytes(key: str, shape: tuple[int, ...], itemsize: int) -> int:
    """Bytes an array takes once loaded (floats become float32, flags bool)."""
    count = int(np.prod(shape, dtype=np.int64))
    if key in ("terminals", "timeouts"):
        return count * max(itemsize, 1)
    return count * max(itemsize, 4)


# ---------------------------------------------------------------------------------------------- metadata
def _encode_attr(value: Any) -> tuple[Any, bool]:
    """An HDF5-storable value and whether it was JSON-encoded."""
    if isinstance(value, (str, bytes, bool, int, float, np.generic)):
        return value, False
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value, False
    if isinstance(value, np.ndarray):
        value = value.tolist()
    return json.dumps(value, default=str), True


def _decode_attr(value: Any) -> Any:
    """HDF5 attribute → plain Python value (numpy scalars become Python scalars)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind in "SOU":
        return [v.decode() if isinstance(v, bytes) else str(v) for v in value.tolist()]
    return value


def _metadata_to_store(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """Metadata worth writing: everything but ``source`` (the written file is its own source)."""
    return {k: v for k, v in metadata.items() if k != "source"}


# ---------------------------------------------------------------------------------------------- HDF5
def _hdf5_dataset(f: Any, key: str, source: str) -> Any | None:
    """The h5py Dataset under ``key`` after the safety checks, or None when absent."""
    import h5py

    link = f.get(key, getlink=True)
    if link is None:
        return None
    if isinstance(link, h5py.ExternalLink):
        raise UnsafeFileError(
            f"{source}: key '{key}' is an external link to {link.filename}:{link.path}; refused "
            "(external links make a file read other files); expected the data inside the file"
        )
    try:
        obj = f[key]
    except (KeyError, OSError) as exc:
        raise CorruptFileError(f"{source}: key '{key}' cannot be opened ({exc}); expected an array") from exc
    if not isinstance(obj, h5py.Dataset):
        raise ShapeError(f"{source}: key '{key}' is a {type(obj).__name__}; expected an array (HDF5 dataset)")
    if os.path.abspath(obj.file.filename) != os.path.abspath(f.filename):
        raise UnsafeFileError(
            f"{source}: key '{key}' resolves into another file ({obj.file.filename}); refused; "
            "expected the data inside the file"
        )
    if obj.is_virtual:
        raise UnsafeFileError(
            f"{source}: key '{key}' is a virtual dataset (it maps other files); refused; "
            "expected the data stored inside the file"
        )
    if obj.external:
        raise UnsafeFileError(
            f"{source}: key '{key}' uses external storage ({obj.external[0][0]!r}...); refused; "
            "expected the data stored inside the file"
        )
    return obj


def _check_distinct_arrays(objs: dict[str, Any], source: str) -> None:
    """Refuse two data keys that are one stored array (a soft or hard link, e.g. ``observations`` →
    ``next_observations``): the file would pass every check while every transition goes nowhere."""
    seen: dict[Any, str] = {}
    for key, obj in objs.items():
        if obj.id in seen:  # h5py object ids compare equal when they open the same object in the file
            raise UnsafeFileError(
                f"{source}: key '{key}' is the same stored array as key '{seen[obj.id]}' (an HDF5 link); refused; "
                "expected each key to hold its own data"
            )
        seen[obj.id] = key


def read_hdf5(path: str | PathLike) -> Columns:
    """Read a D4RL-layout HDF5 file: keys ``observations, actions, rewards, terminals``, optional
    ``timeouts, next_observations``; file attributes become metadata.

    :param path: the file
    :return: the columns, for :meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>`
    """
    import h5py

    source = _existing_file(path, "a D4RL-layout HDF5 file")
    try:
        f = h5py.File(source, "r")
    except OSError as exc:
        raise CorruptFileError(f"{source}: cannot be read as HDF5 ({exc}); expected a D4RL-layout HDF5 file") from exc
    try:
        with f:
            objs = {}
            for key in DATA_KEYS:
                obj = _hdf5_dataset(f, key, source)
                if obj is None and key in REQUIRED_KEYS:
                    raise _missing_key(source, key, f.keys())
                if obj is not None:
                    objs[key] = obj
            _check_distinct_arrays(objs, source)
            sizes = {key: _loaded_bytes(key, obj.shape, obj.dtype.itemsize) for key, obj in objs.items()}
            _check_memory(source, sizes)
            arrays: dict[str, np.ndarray] = {}
            for key, obj in objs.items():
                try:
                    # Cast while reading, so a float64 file never exists in memory at full precision.
                    if obj.dtype.kind == "f" and obj.dtype != np.float32 and key not in ("terminals", "timeouts"):
                        arrays[key] = obj.astype(np.float32)[()]
                    else:
                        arrays[key] = obj[()]
                except (OSError, ValueError, TypeError) as exc:
                    raise CorruptFileError(f"{source}: key '{key}' cannot be read ({exc}); expected an array") from exc
            try:
                attrs = dict(f.attrs)
            except (OSError, ValueError, TypeError) as exc:
                raise CorruptFileError(f"{source}: file attributes cannot be read ({exc})") from exc
        json_keys: set[str] = set()
        if JSON_KEYS_ATTR in attrs:
            json_keys = set(json.loads(_decode_attr(attrs.pop(JSON_KEYS_ATTR))))
        metadata = {}
        for key, value in attrs.items():
            value = _decode_attr(value)
            metadata[key] = json.loads(value) if key in json_keys else value
    except DatasetError:
        raise
    except (RuntimeError, OSError, ValueError, TypeError, KeyError, AttributeError, NotImplementedError) as exc:
        # h5py reports damaged B-trees, heaps and datatypes (fuzzed files) as RuntimeError & co.
        raise CorruptFileError(
            f"{source}: cannot be read as HDF5 ({type(exc).__name__}: {exc}); expected a D4RL-layout HDF5 file"
        ) from exc
    return Columns(**arrays, metadata=metadata, source=source)


def _atomic_target(path: str | PathLike) -> tuple[str, str]:
    """``(final path, temp path in the same folder)``; the same folder keeps ``os.replace`` atomic."""
    final = os.path.abspath(os.fspath(path))
    os.makedirs(os.path.dirname(final), exist_ok=True)
    return final, temporary_sibling(final)


def write_hdf5(arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any], path: str | PathLike) -> None:
    """Write a dataset's arrays in the D4RL HDF5 layout, atomically (temp file, then ``os.replace``).

    Arrays are chunked by rows and gzip-compressed (level 4, shuffle); metadata become attributes,
    JSON-encoded when HDF5 cannot hold them natively (their names listed in ``_json_keys``).

    :param arrays: the arrays by D4RL key (``OfflineDataset.arrays()``)
    :param metadata: the dataset's metadata (``source`` is not written)
    :param path: destination
    """
    import h5py

    final, tmp = _atomic_target(path)
    try:
        with h5py.File(tmp, "w") as f:
            for key, arr in arrays.items():
                chunks = (min(len(arr), 16384),) + arr.shape[1:]
                f.create_dataset(key, data=arr, chunks=chunks, compression="gzip", compression_opts=4, shuffle=True)
            json_keys = []
            for key, value in _metadata_to_store(metadata).items():
                stored, encoded = _encode_attr(value)
                f.attrs[key] = stored
                if encoded:
                    json_keys.append(key)
            f.attrs[JSON_KEYS_ATTR] = json.dumps(json_keys)
        os.replace(tmp, final)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------- npz
def _npz_header(npz: Any, key: str, source: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of one npz member read from its .npy header only (nothing is loaded)."""
    fmt = np.lib.format
    try:
        with npz.zip.open(key + ".npy") as fh:
            version = fmt.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = fmt.read_array_header_2_0(fh)
            else:  # format 3.0 (or a fuzzed version number, which the reader rejects)
                reader = getattr(fmt, "_read_array_header", None)
                if reader is None:  # numpy >= 2: the private reader moved
                    from numpy.lib import _format_impl

                    reader = _format_impl._read_array_header  # noqa: SLF001
                shape, _, dtype = reader(fh, version)
    except Exception as exc:  # noqa: BLE001 - numpy's header parser raises ValueError, SyntaxError, TokenError ...
        if isinstance(exc, DatasetError):
            raise
        raise CorruptFileError(f"{source}: key '{key}' has an unreadable header ({exc}); expected a .npy array") from exc
    return tuple(shape), np.dtype(dtype)


def _npz_sizes(npz: Any, present: set[str], source: str) -> dict[str, int]:
    """Bytes each data key takes once loaded, from the .npy headers; refuses missing keys and object arrays."""
    for key in REQUIRED_KEYS:
        if key not in present:
            raise _missing_key(source, key, present)
    sizes = {}
    for key in [k for k in DATA_KEYS if k in present]:
        shape, dtype = _npz_header(npz, key, source)
        if dtype.hasobject:
            raise UnsafeFileError(
                f"{source}: key '{key}' is an object array ({dtype}), which needs pickle to load; refused "
                "(allow_pickle=False); expected a numeric array"
            )
        sizes[key] = _loaded_bytes(key, shape, dtype.itemsize)
    return sizes


def _npz_array(npz: Any, key: str, source: str) -> np.ndarray:
    """One member of the archive, loaded without pickle."""
    try:
        return npz[key]
    except ValueError as exc:
        if "pickle" in str(exc):
            raise UnsafeFileError(f"{source}: key '{key}' needs pickle to load; refused (allow_pickle=False)") from exc
        raise CorruptFileError(f"{source}: key '{key}' cannot be read ({exc})") from exc
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise CorruptFileError(f"{source}: key '{key}' cannot be read ({exc})") from exc


def _npz_metadata(npz: Any, present: set[str], source: str) -> dict[str, Any]:
    """The JSON metadata stored under ``metadata_json``, or ``{}``."""
    if NPZ_METADATA_KEY not in present:
        return {}
    try:
        return json.loads(str(npz[NPZ_METADATA_KEY][()]))
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise CorruptFileError(f"{source}: key '{NPZ_METADATA_KEY}' is not valid JSON ({exc})") from exc


def _open_npz(source: str) -> Any:
    """``np.load`` of an archive without pickle; a single ``.npy`` array is refused."""
    try:
        npz = np.load(source, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise CorruptFileError(f"{source}: cannot be read as npz ({exc}); expected an .npz archive") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ShapeError(f"{source}: holds a single array; expected an .npz archive with keys " + ", ".join(REQUIRED_KEYS))
    return npz


def read_npz(path: str | PathLike) -> Columns:
    """Read an ``.npz`` archive with the D4RL keys, with ``allow_pickle=False``.

    Metadata, if any, is a JSON string under the key ``metadata_json`` (what :func:`write_npz` writes).

    :param path: the file
    :return: the columns, for :meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>`
    """
    source = _existing_file(path, "an .npz archive")
    try:
        with _open_npz(source) as npz:
            present = set(npz.files)
            sizes = _npz_sizes(npz, present, source)
            _check_memory(source, sizes)
            arrays = {key: _npz_array(npz, key, source) for key in sizes}
            metadata = _npz_metadata(npz, present, source)
    except (MemoryError, DatasetError):
        raise
    except Exception as exc:  # noqa: BLE001
        # A fuzzed archive fails in many ways: unsupported compression method (NotImplementedError), bad deflate
        # stream (zlib.error), a .npy header numpy's parser rejects (ValueError, SyntaxError, tokenize.TokenError) ...
        raise CorruptFileError(
            f"{source}: cannot be read as npz ({type(exc).__name__}: {exc}); expected an .npz archive"
        ) from exc
    return Columns(**arrays, metadata=metadata, source=source)


def write_npz(arrays: Mapping[str, np.ndarray], metadata: Mapping[str, Any], path: str | PathLike) -> None:
    """Write a dataset's arrays as an uncompressed ``.npz`` (metadata as JSON under ``metadata_json``), atomically.

    :param arrays: the arrays by D4RL key (``OfflineDataset.arrays()``)
    :param metadata: the dataset's metadata (``source`` is not written)
    :param path: destination (``.npz``)
    """
    final, tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                **arrays,
                **{NPZ_METADATA_KEY: np.array(json.dumps(_metadata_to_store(metadata), default=str))},
            )
        os.replace(tmp, final)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------- Minari
def _open_minari(dataset_id: str, source: str) -> Any:
    """``minari.load_dataset(dataset_id, download=False)``, its failures as dataset errors."""
    try:
        import minari
    except ImportError as exc:  # pragma: no cover
        raise DatasetError(f"{source}: the minari package is not installed ({exc})") from exc
    try:
        return minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError as exc:
        raise DatasetNotFoundError(
            f"{dataset_id}: no such file, and no local Minari dataset with that id ({exc}); "
            "expected a .hdf5/.npz path or a Minari id installed under $MINARI_DATASETS_PATH "
            "(sb3-cbear never downloads)"
        ) from exc
    except Exception as exc:  # noqa: BLE001 - minari raises many kinds on a broken dataset folder
        raise CorruptFileError(f"{source}: cannot be opened by minari ({type(exc).__name__}: {exc})") from exc


def _minari_episode(ep: Any, source: str) -> tuple[dict[str, np.ndarray] | None, bool]:
    """One episode as six D4RL columns (None when it has no step), its last row flagged as an episode end; and
    whether that flag had to be added (the episode ends with neither termination nor truncation)."""
    if isinstance(ep.observations, dict) or isinstance(ep.actions, dict):
        raise ShapeError(
            f"{source}: episode {ep.id}: key 'observations': dict observations/actions are not supported; "
            "expected flat Box observations and actions"
        )
    obs = np.asarray(ep.observations)
    act = np.asarray(ep.actions)
    steps = len(act)
    if len(obs) != steps + 1:
        raise MinariEpisodeError(
            f"{source}: episode {ep.id}: key 'observations' has {len(obs)} rows for {steps} actions; "
            f"expected {steps + 1} (len(actions) + 1: the first observation plus one per step)"
        )
    fields = {"rewards": ep.rewards, "terminations": ep.terminations, "truncations": ep.truncations}
    for key, value in fields.items():
        if len(value) != steps:
            raise MinariEpisodeError(
                f"{source}: episode {ep.id}: key '{key}' has {len(value)} rows; expected {steps} (len(actions))"
            )
    if steps == 0:
        return None, False
    term = np.asarray(ep.terminations, bool)
    tout = np.asarray(ep.truncations, bool).copy()
    unflagged = not (term[-1] or tout[-1])
    if unflagged:
        # Each Minari episode is its own record: without this, it would merge with the next one.
        tout[-1] = True
    piece = {
        "observations": obs[:-1],
        "actions": act,
        "rewards": np.asarray(ep.rewards),
        "terminals": term,
        "timeouts": tout,
        "next_observations": obs[1:],
    }
    return piece, unflagged


def _minari_metadata(ds: Any, dataset_id: str) -> dict[str, Any]:
    """``dataset_id``, the env id, the scalar entries of the stored metadata, reference returns when known."""
    metadata: dict[str, Any] = {"dataset_id": dataset_id}
    env_spec = ds.env_spec
    if env_spec is not None:
        metadata["env_id"] = env_spec.id
    try:
        stored = dict(ds.storage.metadata)
    except Exception:  # noqa: BLE001 - metadata is informative only
        stored = {}
    for key, value in stored.items():
        if isinstance(value, (str, int, float, bool)) and key not in metadata:
            metadata[key] = value
    if stored.get("ref_min_score") is not None and stored.get("ref_max_score") is not None:
        metadata["random_return"] = float(stored["ref_min_score"])
        metadata["expert_return"] = float(stored["ref_max_score"])
    return metadata


def read_minari(dataset_id: str) -> Columns:
    """Read a Minari dataset installed locally (``$MINARI_DATASETS_PATH``); never downloads.

    Each episode's ``observations`` must have ``len(actions) + 1`` rows; row ``t`` becomes the
    transition ``(obs[t], action[t], reward[t], obs[t + 1])``, terminations → ``terminals``,
    truncations → ``timeouts``. An episode whose last step has neither flag is kept as truncated, with a
    warning. Minari's ``ref_min_score`` / ``ref_max_score`` become ``random_return`` / ``expert_return``.

    :param dataset_id: e.g. ``"mujoco/halfcheetah/medium-v0"``
    :return: the columns, for :meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>`
    """
    source = f"minari:{dataset_id}"
    ds = _open_minari(dataset_id, source)
    try:
        episodes = list(ds.iterate_episodes())
    except Exception as exc:  # noqa: BLE001
        raise CorruptFileError(f"{source}: episodes cannot be read ({type(exc).__name__}: {exc})") from exc
    pieces = []
    unflagged = []
    for ep in episodes:
        piece, added_end = _minari_episode(ep, source)
        if piece is None:
            continue
        if added_end:
            unflagged.append(int(ep.id))
        pieces.append(piece)
    if not pieces:
        raise ShapeError(f"{source}: key 'observations': no episode with at least one step; expected data")
    if unflagged:
        warnings.warn(
            f"{source}: {len(unflagged)} episodes end with neither termination nor truncation (first: episode "
            f"{unflagged[0]}); keeping them as truncated",
            DatasetWarning,
            stacklevel=2,
        )
    return Columns.concatenate(pieces, _minari_metadata(ds, dataset_id), source)


# ---------------------------------------------------------------------------------------------- SB3 buffers
def _buffer_order(buffer: ReplayBuffer, source: str) -> np.ndarray:
    """Rows of the filled part of an SB3 buffer, oldest first (``pos`` / ``full``; see :func:`read_replay_buffer`)."""
    size, pos = int(buffer.buffer_size), int(buffer.pos)
    if buffer.full:
        order = np.concatenate((np.arange(pos, size), np.arange(0, pos)))
        if getattr(buffer, "optimize_memory_usage", False):
            order = order[1:]  # that row's observation was overwritten by its predecessor's next obs
    else:
        order = np.arange(pos)
    if len(order) == 0:
        raise ShapeError(f"{source}: key 'observations': the buffer is empty; expected at least one transition")
    return order


def _buffer_stream(buffer: ReplayBuffer, order: np.ndarray, env: int) -> dict[str, np.ndarray]:
    """One env's stream of a buffer as six D4RL columns; its last row ends an episode."""
    n, size = len(order), int(buffer.buffer_size)
    obs = buffer.observations[order, env].reshape(n, -1)
    if getattr(buffer, "optimize_memory_usage", False):
        nxt = buffer.observations[(order + 1) % size, env].reshape(n, -1)
    else:
        nxt = buffer.next_observations[order, env].reshape(n, -1)
    dones = buffer.dones[order, env].astype(bool)
    if getattr(buffer, "handle_timeout_termination", True):
        tout = buffer.timeouts[order, env].astype(bool)
    else:
        tout = np.zeros(n, bool)
    term = dones & ~tout
    tout = tout.copy()
    if not term[-1]:
        tout[-1] = True  # recording stopped here: the episode continues beyond the buffer
    return {
        "observations": obs,
        "actions": buffer.actions[order, env].reshape(n, -1),
        "rewards": buffer.rewards[order, env],
        "terminals": term,
        "timeouts": tout,
        "next_observations": nxt,
    }


def _unscaled_actions(actions: np.ndarray, action_space: spaces.Space, source: str) -> tuple[np.ndarray, dict]:
    """SB3's [-1, 1] actions mapped back to the env's units, and the bounds used (for the metadata)."""
    low, high = box_bounds(action_space, "action")
    outside = np.flatnonzero(np.abs(actions).max(axis=1) > 1.0 + 1e-5)
    if outside.size:
        i = int(outside[0])
        raise ActionBoundsError(
            f"{source}: key 'actions': row {i} holds {actions[i].tolist()}, outside [-1, 1]; expected actions "
            "scaled to [-1, 1] as SB3 stores them (pass action_space=None if they are in env units)"
        )
    unscaled = low + (actions.astype(np.float64) + 1.0) * 0.5 * (high - low)
    # Only float rounding can leave [low, high] here; clip so the bounds check at the door does not trip on it.
    return np.clip(unscaled, low, high).astype(np.float32), {"low": low.tolist(), "high": high.tolist()}


def read_replay_buffer(
    buffer: ReplayBuffer, action_space: spaces.Space | None = None, source: str | None = None
) -> Columns:
    """Read an in-memory SB3 ``ReplayBuffer``.

    - Only the filled part is read (``pos`` / ``full``), oldest first; with several envs, each env's
      stream is laid out one after the other so episodes stay contiguous.
    - ``terminals = dones & ~timeouts`` (SB3's ``dones`` include truncations; ``timeouts`` marks them).
      A buffer made with ``handle_timeout_termination=False`` has no timeout record, so its truncations
      come out as terminals.
    - The last transition of each stream (recording stopped mid-episode) is marked as a timeout.
    - ``optimize_memory_usage`` buffers are supported (next observation = following row; the row at
      ``pos`` of a full buffer is invalid and skipped, as SB3's ``sample`` does).
    - SB3's off-policy algorithms store Box actions scaled to [-1, 1]; pass the env's ``action_space``
      to unscale them to the env's units (``low + (a + 1) / 2 * (high - low)``). Without it, actions are
      taken as stored.

    :param buffer: the buffer
    :param action_space: the env's action space, to unscale actions (pass it to the door as well, which then
        checks the bounds and records them)
    :param source: name used in messages (default: a description of the buffer)
    :return: the columns, for :meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>`
    """
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

    source = source or f"{type(buffer).__name__}(buffer_size={getattr(buffer, 'buffer_size', '?')})"
    if isinstance(buffer, DictReplayBuffer) or isinstance(getattr(buffer, "observations", None), dict):
        raise ShapeError(f"{source}: key 'observations': dict observations are not supported; expected a Box")
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"{source}: expected a stable_baselines3 ReplayBuffer, got {type(buffer).__name__}")
    order = _buffer_order(buffer, source)
    pieces = [_buffer_stream(buffer, order, env) for env in range(int(buffer.n_envs))]
    columns = Columns.concatenate(pieces, {"format": "sb3-replay-buffer"}, source)
    columns.actions = columns.actions.astype(np.float32)
    if action_space is not None:
        columns.actions, bounds = _unscaled_actions(columns.actions, action_space, source)
        columns.metadata["actions_unscaled_with"] = bounds
    return columns


def read_replay_buffer_file(
    path: str | PathLike, trust_pickle: bool = False, action_space: spaces.Space | None = None
) -> Columns:
    """Read a replay buffer saved by SB3's ``save_replay_buffer`` (a pickle, possibly zipped).

    :param path: the ``.pkl`` file
    :param trust_pickle: unpickling runs code chosen by whoever wrote the file: refused unless True
    :param action_space: see :func:`read_replay_buffer`
    :return: the columns, for :meth:`OfflineDataset.from_columns <sb3_cbear.data.OfflineDataset.from_columns>`
    """
    source = os.fspath(path)
    if not trust_pickle:
        raise UnsafeFileError(
            f"{source}: refusing to unpickle a replay buffer: loading a pickle runs whatever code its author "
            "put in it. Pass trust_pickle=True only for a file you saved yourself or fully trust "
            "(or convert it once with OfflineDataset.save to HDF5)"
        )
    _existing_file(source, "an SB3 replay-buffer pickle")
    from stable_baselines3.common.save_util import load_from_pkl

    try:
        buffer = load_from_pkl(source)
    except Exception as exc:  # noqa: BLE001 - unpickling can raise anything
        raise CorruptFileError(f"{source}: cannot be unpickled ({type(exc).__name__}: {exc})") from exc
    return read_replay_buffer(buffer, action_space=action_space, source=source)
