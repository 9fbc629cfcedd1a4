"""Readers (and the writers) of the formats an :class:`OfflineDataset` comes from; one function each.

Every reader turns its format into plain arrays plus metadata and hands them to
:meth:`OfflineDataset.from_arrays`, so all validation rules live in one place (``dataset.py``). What is
checked here is what only the format knows: missing keys, unsafe file features, sizes in headers,
corrupt files and Minari episode structure.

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
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_cbear.data.dataset import OPTIONAL_KEYS, REQUIRED_KEYS, OfflineDataset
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
_DATA_KEYS = REQUIRED_KEYS + OPTIONAL_KEYS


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
    """Refuse before reading when the arrays (sizes from the header, in bytes) would not fit in memory."""
    needed = sum(sizes.values())
    available = available_memory_bytes()
    if available is not None and needed > available:
        biggest = max(sizes, key=sizes.get)  # type: ignore[arg-type]
        raise DatasetTooLargeError(
            f"{source}: key '{biggest}': the arrays need {needed / 1e9:.2f} GB once loaded "
            f"('{biggest}' alone {sizes[biggest] / 1e9:.2f} GB), but only {available / 1e9:.2f} GB of memory "
            f"is available; expected a dataset that fits (override with ${MEMORY_ENV_VAR})"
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


def _metadata_to_store(dataset: OfflineDataset) -> dict[str, Any]:
    """Metadata worth writing: everything but ``source`` (the written file is its own source)."""
    return {k: v for k, v in dataset.metadata.items() if k != "source"}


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


def read_hdf5(
    path: str | PathLike, clip_actions: bool = False, action_space: spaces.Space | None = None
) -> OfflineDataset:
    """Read a D4RL-layout HDF5 file: keys ``observations, actions, rewards, terminals``, optional
    ``timeouts, next_observations``; file attributes become metadata.

    :param path: the file
    :param clip_actions: see :meth:`OfflineDataset.from_arrays`
    :param action_space: see :meth:`OfflineDataset.from_arrays`
    :return: the validated dataset
    """
    import h5py

    source = os.fspath(path)
    if not os.path.isfile(source):
        raise DatasetNotFoundError(f"{source}: no such file; expected a D4RL-layout HDF5 file")
    try:
        f = h5py.File(source, "r")
    except OSError as exc:
        raise CorruptFileError(f"{source}: cannot be read as HDF5 ({exc}); expected a D4RL-layout HDF5 file") from exc
    try:
        with f:
            objs = {}
            for key in _DATA_KEYS:
                obj = _hdf5_dataset(f, key, source)
                if obj is None and key in REQUIRED_KEYS:
                    raise MissingKeyError(
                        f"{source}: key '{key}' is missing (found {sorted(f.keys())}); expected "
                        + ", ".join(REQUIRED_KEYS)
                        + " (and optionally timeouts, next_observations)"
                    )
                if obj is not None:
                    objs[key] = obj
            _check_distinct_arrays(objs, source)
            sizes = {key: _loaded_bytes(key, obj.shape, obj.dtype.itemsize) for key, obj in objs.items()}
            if "next_observations" not in objs:
                sizes["next_observations"] = sizes["observations"]  # it will be derived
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
    return OfflineDataset.from_arrays(
        arrays["observations"],
        arrays["actions"],
        arrays["rewards"],
        arrays["terminals"],
        timeouts=arrays.get("timeouts"),
        next_observations=arrays.get("next_observations"),
        metadata=metadata,
        source=source,
        copy=False,  # the arrays were made by this reader: nobody else holds them
        clip_actions=clip_actions,
        action_space=action_space,
    )


def _atomic_target(path: str | PathLike) -> tuple[str, str]:
    """``(final path, temp path in the same folder)``; the same folder keeps ``os.replace`` atomic."""
    final = os.path.abspath(os.fspath(path))
    os.makedirs(os.path.dirname(final), exist_ok=True)
    return final, temporary_sibling(final)


def write_hdf5(dataset: OfflineDataset, path: str | PathLike) -> None:
    """Write ``dataset`` in the D4RL HDF5 layout, atomically (temp file, then ``os.replace``).

    Arrays are chunked by rows and gzip-compressed (level 4, shuffle); metadata become attributes,
    JSON-encoded when HDF5 cannot hold them natively (their names listed in ``_json_keys``).

    :param dataset: what to write
    :param path: destination
    """
    import h5py

    final, tmp = _atomic_target(path)
    try:
        with h5py.File(tmp, "w") as f:
            for key, arr in dataset.arrays().items():
                chunks = (min(len(arr), 16384),) + arr.shape[1:]
                f.create_dataset(key, data=arr, chunks=chunks, compression="gzip", compression_opts=4, shuffle=True)
            json_keys = []
            for key, value in _metadata_to_store(dataset).items():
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


def read_npz(
    path: str | PathLike, clip_actions: bool = False, action_space: spaces.Space | None = None
) -> OfflineDataset:
    """Read an ``.npz`` archive with the D4RL keys, with ``allow_pickle=False``.

    Metadata, if any, is a JSON string under the key ``metadata_json`` (what :func:`write_npz` writes).

    :param path: the file
    :param clip_actions: see :meth:`OfflineDataset.from_arrays`
    :param action_space: see :meth:`OfflineDataset.from_arrays`
    :return: the validated dataset
    """
    source = os.fspath(path)
    if not os.path.isfile(source):
        raise DatasetNotFoundError(f"{source}: no such file; expected an .npz archive")
    try:
        try:
            npz = np.load(source, allow_pickle=False)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise CorruptFileError(f"{source}: cannot be read as npz ({exc}); expected an .npz archive") from exc
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ShapeError(f"{source}: holds a single array; expected an .npz archive with keys " + ", ".join(REQUIRED_KEYS))
        with npz:
            present = set(npz.files)
            for key in REQUIRED_KEYS:
                if key not in present:
                    raise MissingKeyError(
                        f"{source}: key '{key}' is missing (found {sorted(present)}); expected "
                        + ", ".join(REQUIRED_KEYS)
                        + " (and optionally timeouts, next_observations)"
                    )
            sizes = {}
            for key in [k for k in _DATA_KEYS if k in present]:
                shape, dtype = _npz_header(npz, key, source)
                if dtype.hasobject:
                    raise UnsafeFileError(
                        f"{source}: key '{key}' is an object array ({dtype}), which needs pickle to load; refused "
                        "(allow_pickle=False); expected a numeric array"
                    )
                sizes[key] = _loaded_bytes(key, shape, dtype.itemsize)
            if "next_observations" not in sizes:
                sizes["next_observations"] = sizes["observations"]
            _check_memory(source, sizes)
            arrays = {}
            for key in sizes:
                if key not in present:
                    continue
                try:
                    arrays[key] = npz[key]
                except ValueError as exc:
                    if "pickle" in str(exc):
                        raise UnsafeFileError(
                            f"{source}: key '{key}' needs pickle to load; refused (allow_pickle=False)"
                        ) from exc
                    raise CorruptFileError(f"{source}: key '{key}' cannot be read ({exc})") from exc
                except (OSError, EOFError, zipfile.BadZipFile) as exc:
                    raise CorruptFileError(f"{source}: key '{key}' cannot be read ({exc})") from exc
            metadata: dict[str, Any] = {}
            if NPZ_METADATA_KEY in present:
                try:
                    metadata = json.loads(str(npz[NPZ_METADATA_KEY][()]))
                except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
                    raise CorruptFileError(f"{source}: key '{NPZ_METADATA_KEY}' is not valid JSON ({exc})") from exc
    except (MemoryError, DatasetError):
        raise
    except Exception as exc:  # noqa: BLE001
        # A fuzzed archive fails in many ways: unsupported compression method (NotImplementedError), bad deflate
        # stream (zlib.error), a .npy header numpy's parser rejects (ValueError, SyntaxError, tokenize.TokenError) ...
        raise CorruptFileError(
            f"{source}: cannot be read as npz ({type(exc).__name__}: {exc}); expected an .npz archive"
        ) from exc
    return OfflineDataset.from_arrays(
        arrays["observations"],
        arrays["actions"],
        arrays["rewards"],
        arrays["terminals"],
        timeouts=arrays.get("timeouts"),
        next_observations=arrays.get("next_observations"),
        metadata=metadata,
        source=source,
        copy=False,  # the arrays were made by this reader: nobody else holds them
        clip_actions=clip_actions,
        action_space=action_space,
    )


def write_npz(dataset: OfflineDataset, path: str | PathLike) -> None:
    """Write ``dataset`` as an uncompressed ``.npz`` (metadata as JSON under ``metadata_json``), atomically.

    :param dataset: what to write
    :param path: destination (``.npz``)
    """
    final, tmp = _atomic_target(path)
    try:
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                **dataset.arrays(),
                **{NPZ_METADATA_KEY: np.array(json.dumps(_metadata_to_store(dataset), default=str))},
            )
        os.replace(tmp, final)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------------------------- Minari
def read_minari(
    dataset_id: str, clip_actions: bool = False, action_space: spaces.Space | None = None
) -> OfflineDataset:
    """Read a Minari dataset installed locally (``$MINARI_DATASETS_PATH``); never downloads.

    Each episode's ``observations`` must have ``len(actions) + 1`` rows; row ``t`` becomes the
    transition ``(obs[t], action[t], reward[t], obs[t + 1])``, terminations → ``terminals``,
    truncations → ``timeouts``. An episode whose last step has neither flag is kept as truncated, with a
    warning. Minari's ``ref_min_score`` / ``ref_max_score`` become ``random_return`` / ``expert_return``.

    :param dataset_id: e.g. ``"mujoco/halfcheetah/medium-v0"``
    :param clip_actions: see :meth:`OfflineDataset.from_arrays`
    :param action_space: see :meth:`OfflineDataset.from_arrays`
    :return: the validated dataset
    """
    source = f"minari:{dataset_id}"
    try:
        import minari
    except ImportError as exc:  # pragma: no cover
        raise DatasetError(f"{source}: the minari package is not installed ({exc})") from exc
    try:
        ds = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError as exc:
        raise DatasetNotFoundError(
            f"{dataset_id}: no such file, and no local Minari dataset with that id ({exc}); "
            "expected a .hdf5/.npz path or a Minari id installed under $MINARI_DATASETS_PATH "
            "(sb3-cbear never downloads)"
        ) from exc
    except Exception as exc:  # noqa: BLE001 - minari raises many kinds on a broken dataset folder
        raise CorruptFileError(f"{source}: cannot be opened by minari ({type(exc).__name__}: {exc})") from exc

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "act", "rew", "term", "tout")}
    unflagged = []
    try:
        episodes = list(ds.iterate_episodes())
    except Exception as exc:  # noqa: BLE001
        raise CorruptFileError(f"{source}: episodes cannot be read ({type(exc).__name__}: {exc})") from exc
    for ep in episodes:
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
            continue
        term = np.asarray(ep.terminations, bool)
        tout = np.asarray(ep.truncations, bool).copy()
        if not (term[-1] or tout[-1]):
            # Each Minari episode is its own record: without this, it would merge with the next one.
            tout[-1] = True
            unflagged.append(int(ep.id))
        parts["obs"].append(obs[:-1])
        parts["next"].append(obs[1:])
        parts["act"].append(act)
        parts["rew"].append(np.asarray(ep.rewards))
        parts["term"].append(term)
        parts["tout"].append(tout)
    if not parts["obs"]:
        raise ShapeError(f"{source}: key 'observations': no episode with at least one step; expected data")
    if unflagged:
        warnings.warn(
            f"{source}: {len(unflagged)} episodes end with neither termination nor truncation (first: episode "
            f"{unflagged[0]}); keeping them as truncated",
            DatasetWarning,
            stacklevel=2,
        )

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
    return OfflineDataset.from_arrays(
        np.concatenate(parts["obs"]),
        np.concatenate(parts["act"]),
        np.concatenate(parts["rew"]),
        np.concatenate(parts["term"]),
        timeouts=np.concatenate(parts["tout"]),
        next_observations=np.concatenate(parts["next"]),
        metadata=metadata,
        source=source,
        copy=False,  # the arrays were made by this reader: nobody else holds them
        clip_actions=clip_actions,
        action_space=action_space,
    )


# ---------------------------------------------------------------------------------------------- SB3 buffers
def read_replay_buffer(
    buffer: ReplayBuffer,
    action_space: spaces.Space | None = None,
    clip_actions: bool = False,
    source: str | None = None,
) -> OfflineDataset:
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
    :param action_space: the env's action space, to unscale actions
    :param clip_actions: see :meth:`OfflineDataset.from_arrays`
    :param source: name used in messages (default: a description of the buffer)
    :return: the validated dataset
    """
    from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

    source = source or f"{type(buffer).__name__}(buffer_size={getattr(buffer, 'buffer_size', '?')})"
    if isinstance(buffer, DictReplayBuffer) or isinstance(getattr(buffer, "observations", None), dict):
        raise ShapeError(f"{source}: key 'observations': dict observations are not supported; expected a Box")
    if not isinstance(buffer, ReplayBuffer):
        raise DatasetError(f"{source}: expected a stable_baselines3 ReplayBuffer, got {type(buffer).__name__}")
    size, pos = int(buffer.buffer_size), int(buffer.pos)
    optimize = bool(getattr(buffer, "optimize_memory_usage", False))
    if buffer.full:
        order = np.concatenate((np.arange(pos, size), np.arange(0, pos)))
        if optimize:
            order = order[1:]  # that row's observation was overwritten by its predecessor's next obs
    else:
        order = np.arange(pos)
    if len(order) == 0:
        raise ShapeError(f"{source}: key 'observations': the buffer is empty; expected at least one transition")

    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "act", "rew", "term", "tout")}
    n = len(order)
    for env in range(int(buffer.n_envs)):
        obs = buffer.observations[order, env].reshape(n, -1)
        if optimize:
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
        columns["obs"].append(obs)
        columns["next"].append(nxt)
        columns["act"].append(buffer.actions[order, env].reshape(n, -1))
        columns["rew"].append(buffer.rewards[order, env])
        columns["term"].append(term)
        columns["tout"].append(tout)
    actions = np.concatenate(columns["act"]).astype(np.float32)
    metadata: dict[str, Any] = {"format": "sb3-replay-buffer"}
    if action_space is not None:
        from sb3_cbear.data.dataset import _box_bounds

        low, high = _box_bounds(action_space, "action")
        outside = np.flatnonzero(np.abs(actions).max(axis=1) > 1.0 + 1e-5)
        if outside.size:
            i = int(outside[0])
            raise ActionBoundsError(
                f"{source}: key 'actions': row {i} holds {actions[i].tolist()}, outside [-1, 1]; expected actions "
                "scaled to [-1, 1] as SB3 stores them (pass action_space=None if they are in env units)"
            )
        actions = low + (actions.astype(np.float64) + 1.0) * 0.5 * (high - low)
        # Only float rounding can leave [low, high] here; clip so the bounds check below does not trip on it.
        actions = np.clip(actions, low, high).astype(np.float32)
        metadata["actions_unscaled_with"] = {"low": low.tolist(), "high": high.tolist()}
    return OfflineDataset.from_arrays(
        np.concatenate(columns["obs"]),
        actions,
        np.concatenate(columns["rew"]),
        np.concatenate(columns["term"]),
        timeouts=np.concatenate(columns["tout"]),
        next_observations=np.concatenate(columns["next"]),
        metadata=metadata,
        source=source,
        copy=False,  # the arrays were made by this reader: nobody else holds them
        clip_actions=clip_actions,
        action_space=action_space,
    )


def read_replay_buffer_file(
    path: str | PathLike,
    trust_pickle: bool = False,
    action_space: spaces.Space | None = None,
    clip_actions: bool = False,
) -> OfflineDataset:
    """Read a replay buffer saved by SB3's ``save_replay_buffer`` (a pickle, possibly zipped).

    :param path: the ``.pkl`` file
    :param trust_pickle: unpickling runs code chosen by whoever wrote the file: refused unless True
    :param action_space: see :func:`read_replay_buffer`
    :param clip_actions: see :meth:`OfflineDataset.from_arrays`
    :return: the validated dataset
    """
    source = os.fspath(path)
    if not trust_pickle:
        raise UnsafeFileError(
            f"{source}: refusing to unpickle a replay buffer: loading a pickle runs whatever code its author "
            "put in it. Pass trust_pickle=True only for a file you saved yourself or fully trust "
            "(or convert it once with OfflineDataset.save to HDF5)"
        )
    if not os.path.isfile(source):
        raise DatasetNotFoundError(f"{source}: no such file; expected an SB3 replay-buffer pickle")
    from stable_baselines3.common.save_util import load_from_pkl

    try:
        buffer = load_from_pkl(source)
    except Exception as exc:  # noqa: BLE001 - unpickling can raise anything
        raise CorruptFileError(f"{source}: cannot be unpickled ({type(exc).__name__}: {exc})") from exc
    return read_replay_buffer(buffer, action_space=action_space, clip_actions=clip_actions, source=source)


# ---------------------------------------------------------------------------------------------- dispatch
def load_dataset(spec: Any, **kwargs: Any) -> OfflineDataset:
    """Load a dataset from whatever it is given.

    - an :class:`OfflineDataset`: returned as is (``action_space`` / ``clip_actions`` in ``kwargs``
      check it with :meth:`OfflineDataset.check_spaces`-like bounds checking);
    - an SB3 ``ReplayBuffer``: :func:`read_replay_buffer`;
    - a path ending in ``.hdf5`` / ``.h5``: :func:`read_hdf5`; ``.npz``: :func:`read_npz`;
      ``.pkl`` / ``.pickle``: :func:`read_replay_buffer_file` (needs ``trust_pickle=True``);
      an existing file with another suffix is sniffed (HDF5 signature, zip);
    - anything else that names no existing file: a local Minari dataset id (:func:`read_minari`).

    :param spec: see above
    :param kwargs: forwarded to the reader (``clip_actions``, ``action_space``, ``trust_pickle``)
    :return: the validated dataset
    """
    from stable_baselines3.common.buffers import ReplayBuffer

    if isinstance(spec, OfflineDataset):
        action_space = kwargs.get("action_space")
        if action_space is not None:
            from sb3_cbear.data.dataset import _box_bounds

            low, high = _box_bounds(action_space, "action")
            return spec._checked_actions(low, high, bool(kwargs.get("clip_actions", False)))  # noqa: SLF001
        return spec
    if isinstance(spec, ReplayBuffer):
        return read_replay_buffer(spec, **kwargs)
    if not isinstance(spec, (str, PathLike)):
        raise DatasetError(
            f"cannot load a dataset from a {type(spec).__name__}; expected a path, a Minari id, "
            "an OfflineDataset or an SB3 ReplayBuffer"
        )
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
        return read_hdf5(path, **kwargs)
    if suffix in NPZ_SUFFIXES:
        return read_npz(path, **kwargs)
    if suffix in PICKLE_SUFFIXES:
        return read_replay_buffer_file(path, **kwargs)
    if path.is_file():
        import h5py

        if h5py.is_hdf5(path):
            return read_hdf5(path, **kwargs)
        if zipfile.is_zipfile(path):
            return read_npz(path, **kwargs)
        raise CorruptFileError(f"{spec}: unknown format (suffix {suffix!r}); expected .hdf5, .h5, .npz or .pkl")
    return read_minari(str(spec), **kwargs)
