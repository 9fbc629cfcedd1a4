"""Saving and loading models safely: a restricted unpickler for the zip's ``data`` entry, RNG state in the zip,
atomic saves.

What SB3 2.9.2 does
-------------------
A model zip (``BaseAlgorithm.save`` → ``save_util.save_to_zip_file``) holds:

- ``data``: a JSON object of the algorithm's attributes. Every attribute JSON cannot hold (the policy class, the
  observation and action spaces, the learning-rate schedule, the episode-info deques, and any ``policy_kwargs``
  holding a class such as ``optimizer_class``) is stored as ``{":type:": ..., ":serialized:": base64(cloudpickle)}``.
  ``save_util.json_to_data`` **unpickles every such entry unconditionally** with ``cloudpickle.loads``, so loading
  a model file from someone else runs whatever code its author put there (SB3#1852, SB3#2281).
- ``<name>.pth``: ``torch.save`` of each state dict (``policy``, the optimizers) and ``pytorch_variables.pth``
  (plain tensors). SB3 reads them with ``th.load(..., weights_only=True)`` (SB3 PR #2264): those cannot run code.
- ``_stable_baselines3_version`` and ``system_info.txt`` (text).

What we do instead (``OfflineAlgorithm.load`` → :func:`load_model`)
-----------------------------------------------------------------
- The ``data`` JSON is decoded here, not by SB3. Serialized entries our algorithms never need (:data:`DROPPED_ENTRIES`:
  the episode-info deques, the cached ``lr_schedule`` — rebuilt from ``learning_rate`` by ``_setup_model`` — and the
  online-rollout leftovers ``_last_obs`` ...) are **dropped without being unpickled**.
- The other serialized entries (``policy_class``, ``observation_space``, ``action_space``, a ``learning_rate``
  schedule, ``policy_kwargs`` ...) go through :class:`RestrictedUnpickler`, which resolves only the globals of an
  allow-list (:func:`is_allowed_global`): builtin containers, ``collections.deque``/``OrderedDict``, numpy array and
  dtype reconstruction and numpy's bit generators (a seeded ``Box`` carries one), gymnasium space classes, policy
  classes defined in ``sb3_cbear``, SB3's schedule classes, ``torch.optim`` optimizer classes, torch activation
  modules and ``torch.device``. Anything else (``os.system``, ``builtins.eval``, cloudpickle's function
  reconstruction used for lambdas and classes defined in ``__main__`` ...) raises :class:`UnsafeModelFileError`
  naming the zip, the entry and the global. ``custom_objects={"entry": value}`` replaces an entry without reading it.
- ``trust_pickle=True`` restores SB3's behaviour (every entry through ``cloudpickle.loads``): only for a file you
  saved yourself or fully trust.
- ``.pth`` entries are read with ``weights_only=True`` as in SB3.
- Every failure to read the zip (not a zip, truncated, bad CRC, broken JSON or base64, a tensor file torch rejects)
  is a :class:`CorruptModelFileError` (a ``ValueError``) naming the file and the entry.

Saving (``OfflineAlgorithm.save`` → :func:`save_model`)
-------------------------------------------------------
SB3's zip is built in memory, an extra entry ``rng_state.json`` is added (:func:`get_rng_state`: torch CPU and CUDA
generators, numpy's legacy global generator, Python's ``random``; JSON and base64, never a pickle), and the bytes are
written atomically: a temporary file in the destination folder, flushed and fsynced, then ``os.replace``. A save
killed half way leaves the previous file untouched (and a stray ``.<name>.*.tmp`` file at worst). ``rng_state.json``
does not end in ``.pth``, so SB3's own ``load``/``set_parameters`` ignore it and still read our files.

At load, after the parameters are in place, the RNG state is restored (``restore_rng_state=True``), so
``learn(N)``, ``save``, ``load``, ``learn(N, reset_num_timesteps=False)`` reproduces ``learn(2N)`` exactly on CPU.
(SB3's own ``load`` already resets the global RNGs to the saved ``seed`` in ``_setup_model``; restoring the saved
state instead is the same kind of side effect, but continues the stream rather than restarting it.)
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import os
import pathlib
import pickle
import random
import warnings
import zipfile
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch as th

from sb3_cbear.fileio import atomic_write_bytes

if TYPE_CHECKING:  # pragma: no cover
    from stable_baselines3.common.type_aliases import GymEnv

    from sb3_cbear.common.offline_algorithm import OfflineAlgorithm

__all__ = [
    "DROPPED_ENTRIES",
    "RNG_STATE_ENTRY",
    "CorruptModelFileError",
    "ModelZip",
    "RestrictedUnpickler",
    "UnsafeModelFileError",
    "atomic_write_bytes",
    "get_rng_state",
    "is_allowed_global",
    "json_to_data_safe",
    "load_model",
    "read_model_zip",
    "restricted_loads",
    "save_model",
    "set_rng_state",
]

#: Name of the zip entry holding the RNG states (JSON).
RNG_STATE_ENTRY = "rng_state.json"

#: Serialized ``data`` entries our algorithms never need: dropped at load, never unpickled.
DROPPED_ENTRIES = frozenset(
    {
        "ep_info_buffer",  # deques of online episode infos: always empty offline, recreated by learn()
        "ep_success_buffer",
        "lr_schedule",  # rebuilt from learning_rate by _setup_model (_setup_lr_schedule)
        "_last_obs",  # online rollout leftovers
        "_last_original_obs",
        "_last_episode_starts",
        "action_noise",
        "env",
        "_vec_normalize_env",
        "replay_buffer",
        "_logger",
        "dataset",
    }
)


class UnsafeModelFileError(ValueError):
    """A model zip's ``data`` entry asks to unpickle a global outside the allow-list (``trust_pickle=False``)."""


class CorruptModelFileError(ValueError):
    """A model zip cannot be read: not a zip, truncated, bad CRC, broken JSON/base64/tensor data, or contents that do
    not fit the algorithm."""


# ---------------------------------------------------------------------------------------------- the allow-list
_EXPLICIT_GLOBALS: dict[str, frozenset[str]] = {
    "builtins": frozenset(
        {"dict", "list", "tuple", "set", "frozenset", "bytearray", "bytes", "str", "int", "float", "bool",
         "complex", "slice", "range", "NoneType"}
    ),
    "collections": frozenset({"deque", "OrderedDict"}),
    "numpy": frozenset({"dtype", "ndarray", "float16", "float32", "float64", "int8", "int16", "int32", "int64",
                        "uint8", "uint16", "uint32", "uint64", "bool_"}),
    "numpy._core.numeric": frozenset({"_frombuffer"}),
    "numpy.core.numeric": frozenset({"_frombuffer"}),
    "numpy._core.multiarray": frozenset({"_reconstruct", "scalar"}),
    "numpy.core.multiarray": frozenset({"_reconstruct", "scalar"}),
    "numpy.dtypes": frozenset({"Float32DType", "Float64DType", "Float16DType", "Int8DType", "Int16DType",
                               "Int32DType", "Int64DType", "UInt8DType", "UInt16DType", "UInt32DType",
                               "UInt64DType", "BoolDType"}),
    "numpy.random._pickle": frozenset({"__generator_ctor", "__bit_generator_ctor", "__randomstate_ctor"}),
    "numpy.random._pcg64": frozenset({"PCG64", "PCG64DXSM"}),
    "numpy.random._mt19937": frozenset({"MT19937"}),
    "numpy.random._philox": frozenset({"Philox"}),
    "numpy.random._sfc64": frozenset({"SFC64"}),
    "numpy.random.bit_generator": frozenset({"SeedSequence", "__pyx_unpickle_SeedSequence"}),
    "stable_baselines3.common.utils": frozenset({"FloatSchedule", "ConstantSchedule", "LinearSchedule"}),
    "torch": frozenset({"device"}),
}


def _is_subclass(obj: Any, base: type) -> bool:
    return isinstance(obj, type) and issubclass(obj, base)


def is_allowed_global(module: str, name: str) -> bool:
    """Whether the restricted unpickler may resolve ``module.name``.

    Explicit names (:data:`_EXPLICIT_GLOBALS`), plus classes checked after import: gymnasium spaces
    (``gymnasium.spaces.*``, subclasses of ``Space``), SB3 policy classes defined in ``sb3_cbear.*``, optimizers in
    ``torch.optim.*``, activation modules in ``torch.nn.modules.activation``. Importing these modules runs only
    code already installed (our package, torch, gymnasium), never code from the file.
    """
    if name in _EXPLICIT_GLOBALS.get(module, ()):
        return True
    if "." in name or name.startswith("__"):
        return False
    rules = (
        ("gymnasium.spaces", "gymnasium.spaces", "Space"),
        ("sb3_cbear", "stable_baselines3.common.policies", "BasePolicy"),
        ("torch.optim", "torch.optim", "Optimizer"),
        ("torch.nn.modules.activation", "torch.nn", "Module"),
    )
    for prefix, base_module, base_name in rules:
        if module == prefix or module.startswith(prefix + "."):
            import importlib

            try:
                mod = importlib.import_module(module)
                base = getattr(importlib.import_module(base_module), base_name)
            except Exception:  # noqa: BLE001 - an unknown module is simply not allowed
                return False
            obj = getattr(mod, name, None)
            return _is_subclass(obj, base) and str(getattr(obj, "__module__", "")).startswith(prefix)
    return False


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only allow-listed globals (:func:`is_allowed_global`) and no persistent ids.

    :param file: the pickle bytes, as a binary file
    :param source: the zip's path, for error messages
    :param entry: the ``data`` key being read, for error messages
    """

    def __init__(self, file: io.BytesIO, source: str, entry: str) -> None:
        super().__init__(file)
        self.source = source
        self.entry = entry

    def find_class(self, module: str, name: str) -> Any:
        if is_allowed_global(module, name):
            return super().find_class(module, name)
        raise UnsafeModelFileError(
            f"{self.source}: entry 'data', key '{self.entry}': refusing to unpickle the global {module}.{name}, "
            "which is not on the allow-list of safe classes (spaces, numpy arrays, sb3_cbear policies, SB3 "
            "schedules, torch optimizers). Unpickling it could run code chosen by the file's author. Pass "
            "trust_pickle=True to load() only for a file you saved yourself or fully trust, or "
            f"custom_objects={{'{self.entry}': ...}} to supply the value"
        )

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafeModelFileError(
            f"{self.source}: entry 'data', key '{self.entry}': persistent ids are not allowed in a pickled entry"
        )


def restricted_loads(raw: bytes, source: str = "<bytes>", entry: str = "?") -> Any:
    """Unpickle ``raw`` with :class:`RestrictedUnpickler`."""
    return RestrictedUnpickler(io.BytesIO(raw), source, entry).load()


# ---------------------------------------------------------------------------------------------- reading the zip
def json_to_data_safe(
    json_string: str,
    source: str = "<model>",
    custom_objects: dict[str, Any] | None = None,
    trust_pickle: bool = False,
) -> dict[str, Any]:
    """SB3's ``json_to_data`` with the rules of this module (see the module docstring).

    :param json_string: the ``data`` entry
    :param source: the zip's path, for error messages
    :param custom_objects: entries to replace without reading them
    :param trust_pickle: unpickle every serialized entry with cloudpickle (SB3's behaviour)
    :return: the attributes
    """
    if custom_objects is not None and not isinstance(custom_objects, dict):
        raise ValueError("custom_objects argument must be a dict or None")
    try:
        json_dict = json.loads(json_string)
    except ValueError as exc:
        raise CorruptModelFileError(f"{source}: entry 'data' is not valid JSON ({exc})") from exc
    if not isinstance(json_dict, dict):
        raise CorruptModelFileError(f"{source}: entry 'data' is a JSON {type(json_dict).__name__}; expected an object")
    data: dict[str, Any] = {}
    for key, item in json_dict.items():
        if custom_objects is not None and key in custom_objects:
            data[key] = custom_objects[key]
        elif isinstance(item, dict) and ":serialized:" in item:
            if key in DROPPED_ENTRIES and not trust_pickle:
                continue
            encoded = item[":serialized:"]
            if not isinstance(encoded, str):
                raise CorruptModelFileError(f"{source}: entry 'data', key '{key}': ':serialized:' is not a string")
            try:
                raw = base64.b64decode(encoded.encode(), validate=True)
            except (binascii.Error, ValueError) as exc:
                raise CorruptModelFileError(f"{source}: entry 'data', key '{key}': invalid base64 ({exc})") from exc
            if trust_pickle:
                import cloudpickle

                try:
                    data[key] = cloudpickle.loads(raw)
                except (RuntimeError, TypeError, AttributeError) as exc:
                    # As SB3: a warning, and the attribute keeps its constructor default.
                    warnings.warn(f"{source}: could not deserialize '{key}' ({exc}); consider custom_objects")
                except Exception as exc:  # noqa: BLE001 - corrupt pickle data can raise anything
                    raise CorruptModelFileError(
                        f"{source}: entry 'data', key '{key}': cannot be unpickled ({type(exc).__name__}: {exc})"
                    ) from exc
            else:
                try:
                    data[key] = restricted_loads(raw, source, key)
                except UnsafeModelFileError:
                    raise
                except Exception as exc:  # noqa: BLE001 - corrupt pickle data can raise anything
                    raise CorruptModelFileError(
                        f"{source}: entry 'data', key '{key}': cannot be unpickled ({type(exc).__name__}: {exc})"
                    ) from exc
        else:
            data[key] = item
    return data


class ModelZip(NamedTuple):
    """What :func:`read_model_zip` returns."""

    data: dict[str, Any] | None
    params: dict[str, Any]
    pytorch_variables: dict[str, Any] | None
    rng_state: dict[str, Any] | None


def read_model_zip(
    load_path: str | pathlib.Path | io.BufferedIOBase,
    load_data: bool = True,
    custom_objects: dict[str, Any] | None = None,
    device: th.device | str = "auto",
    print_system_info: bool = False,
    trust_pickle: bool = False,
) -> ModelZip:
    """SB3's ``save_util.load_from_zip_file`` with the safe ``data`` decoding of this module and the RNG entry.

    :return: ``(data, params, pytorch_variables, rng_state)``
    """
    from stable_baselines3.common.save_util import open_path
    from stable_baselines3.common.utils import get_device

    source = os.fspath(load_path) if isinstance(load_path, (str, pathlib.Path)) else repr(load_path)
    try:
        file = open_path(load_path, "r", verbose=0, suffix="zip")
    except OSError as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise CorruptModelFileError(f"{source}: cannot be opened ({exc})") from exc
    device = get_device(device=device)
    entry = "<zip directory>"
    try:
        with zipfile.ZipFile(file) as archive:
            namelist = archive.namelist()
            data = pytorch_variables = rng_state = None
            params: dict[str, Any] = {}
            if print_system_info and "system_info.txt" in namelist:
                print("== SAVED MODEL SYSTEM INFO ==")
                print(archive.read("system_info.txt").decode(errors="replace"))
            if "data" in namelist and load_data:
                entry = "data"
                text = archive.read("data").decode()
                data = json_to_data_safe(text, source, custom_objects=custom_objects, trust_pickle=trust_pickle)
            if RNG_STATE_ENTRY in namelist and load_data:
                entry = RNG_STATE_ENTRY
                rng_state = json.loads(archive.read(RNG_STATE_ENTRY).decode())
                if not isinstance(rng_state, dict):
                    raise CorruptModelFileError(f"{source}: entry '{RNG_STATE_ENTRY}' is not a JSON object")
            for name in namelist:
                if os.path.splitext(name)[1] != ".pth":
                    continue
                entry = name
                with archive.open(name, mode="r") as handle:
                    obj = th.load(io.BytesIO(handle.read()), map_location=device, weights_only=True)
                if name in ("pytorch_variables.pth", "tensors.pth"):
                    pytorch_variables = obj
                else:
                    params[os.path.splitext(name)[0]] = obj
    except (UnsafeModelFileError, CorruptModelFileError):
        raise
    except zipfile.BadZipFile as exc:
        raise CorruptModelFileError(f"{source}: entry '{entry}': not a valid zip file ({exc})") from exc
    except Exception as exc:  # noqa: BLE001 - zlib, torch and json errors on corrupt bytes come in many types
        raise CorruptModelFileError(f"{source}: entry '{entry}' cannot be read ({type(exc).__name__}: {exc})") from exc
    finally:
        if isinstance(load_path, (str, pathlib.Path)):
            file.close()
    return ModelZip(data, params, pytorch_variables, rng_state)


# ---------------------------------------------------------------------------------------------- RNG state
def _b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


def get_rng_state() -> dict[str, Any]:
    """The process-wide RNG states (torch CPU and initialized CUDA devices, numpy's legacy global, ``random``), as
    JSON-ready values."""
    keys_name, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)  # type: ignore[misc]
    version, internal, gauss_next = random.getstate()
    state: dict[str, Any] = {
        "torch": _b64(th.get_rng_state().numpy().tobytes()),
        "numpy": [keys_name, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)],
        "python": [version, list(internal), gauss_next],
    }
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["torch_cuda"] = [_b64(s.numpy().tobytes()) for s in th.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: dict[str, Any], source: str = "<rng state>") -> None:
    """Restore what :func:`get_rng_state` returned (missing parts are left alone)."""
    try:
        if "torch" in state:
            th.set_rng_state(th.frombuffer(bytearray(base64.b64decode(state["torch"])), dtype=th.uint8))
        if "numpy" in state:
            name, keys, pos, has_gauss, cached = state["numpy"]
            np.random.set_state((str(name), np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached)))
        if "python" in state:
            version, internal, gauss_next = state["python"]
            random.setstate((int(version), tuple(int(v) for v in internal), None if gauss_next is None else float(gauss_next)))
        cuda = state.get("torch_cuda")
        if cuda and th.cuda.is_available() and len(cuda) == th.cuda.device_count():
            th.cuda.set_rng_state_all([th.frombuffer(bytearray(base64.b64decode(s)), dtype=th.uint8) for s in cuda])
    except Exception as exc:  # noqa: BLE001 - a corrupt entry can fail in many ways
        raise CorruptModelFileError(f"{source}: entry '{RNG_STATE_ENTRY}' is not a valid RNG state ({exc})") from exc


# ---------------------------------------------------------------------------------------------- saving
def _resolve_save_path(path: str | pathlib.Path) -> pathlib.Path:
    """SB3's path rules: add ``.zip`` when there is no suffix, create missing parent folders."""
    target = pathlib.Path(path)
    if target.suffix == "":
        target = pathlib.Path(f"{target}.zip")
    if target.is_dir():
        warnings.warn(f"Path '{target}' is a folder. Will save instead to {target}_2")
        target = pathlib.Path(f"{target}_2")
    target.parent.mkdir(parents=True, exist_ok=True)
    return target


def save_model(
    model: OfflineAlgorithm,
    path: str | pathlib.Path | io.BufferedIOBase,
    exclude: Any = None,
    include: Any = None,
) -> None:
    """SB3's zip plus ``rng_state.json``, written atomically when ``path`` is a path (see the module docstring)."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    buffer = io.BytesIO()
    BaseAlgorithm.save(model, buffer, exclude=exclude, include=include)
    with zipfile.ZipFile(buffer, mode="a") as archive:
        archive.writestr(RNG_STATE_ENTRY, json.dumps(get_rng_state()))
    blob = buffer.getvalue()
    if isinstance(path, (str, pathlib.Path)):
        atomic_write_bytes(_resolve_save_path(path), blob)
    else:
        path.write(blob)


# ---------------------------------------------------------------------------------------------- loading
def load_model(
    cls: type[OfflineAlgorithm],
    path: str | pathlib.Path | io.BufferedIOBase,
    env: GymEnv | None = None,
    device: th.device | str = "auto",
    custom_objects: dict[str, Any] | None = None,
    print_system_info: bool = False,
    force_reset: bool = True,
    trust_pickle: bool = False,
    restore_rng_state: bool = True,
    **kwargs: Any,
) -> OfflineAlgorithm:
    """``BaseAlgorithm.load`` of SB3 2.9.2 (same steps, same checks) on :func:`read_model_zip`, then the RNG state.

    :param trust_pickle: unpickle every serialized ``data`` entry with cloudpickle, as SB3 does
    :param restore_rng_state: restore the RNG states saved in the zip (when present)
    :param kwargs: attributes to set on the model before ``_setup_model`` (e.g. ``dataset=...``)
    """
    from stable_baselines3.common.base_class import _convert_space, check_for_correct_spaces, get_system_info
    from stable_baselines3.common.save_util import recursive_setattr

    source = os.fspath(path) if isinstance(path, (str, pathlib.Path)) else repr(path)
    if print_system_info:
        print("== CURRENT SYSTEM INFO ==")
        get_system_info()
    data, params, pytorch_variables, rng_state = read_model_zip(
        path, device=device, custom_objects=custom_objects, print_system_info=print_system_info,
        trust_pickle=trust_pickle,
    )
    if data is None:
        raise CorruptModelFileError(f"{source}: entry 'data' is missing; expected an SB3 model zip")
    if not params:
        raise CorruptModelFileError(f"{source}: no '.pth' parameter entries; expected an SB3 model zip")
    for key in ("policy_class", "observation_space", "action_space"):
        if key not in data:
            raise CorruptModelFileError(f"{source}: entry 'data' has no '{key}'; cannot rebuild the model")

    if isinstance(data.get("policy_kwargs"), dict):
        data["policy_kwargs"].pop("device", None)
    if "policy_kwargs" in kwargs and kwargs["policy_kwargs"] != data.get("policy_kwargs"):
        raise ValueError(
            f"The specified policy kwargs do not equal the stored policy kwargs."
            f"Stored kwargs: {data.get('policy_kwargs')}, specified kwargs: {kwargs['policy_kwargs']}"
        )
    try:
        for key in ("observation_space", "action_space"):
            data[key] = _convert_space(data[key])
    except Exception as exc:  # noqa: BLE001
        raise CorruptModelFileError(f"{source}: entry 'data': the saved spaces are not gymnasium spaces ({exc})") from exc

    if env is not None:
        env = cls._wrap_env(env, data.get("verbose", 0))
        check_for_correct_spaces(env, data["observation_space"], data["action_space"])  # ValueError naming both
        if force_reset:
            data["_last_obs"] = None
        data["n_envs"] = env.num_envs
    elif "env" in data:
        env = data["env"]

    try:
        model = cls(policy=data["policy_class"], env=env, device=device, _init_setup_model=False)  # type: ignore[call-arg]
        model.__dict__.update(data)
        model.__dict__.update(kwargs)
        model._setup_model()
        model.set_parameters(params, exact_match=True, device=device)
        if pytorch_variables is not None:
            for name in pytorch_variables:
                if pytorch_variables[name] is None:
                    continue
                recursive_setattr(model, f"{name}.data", pytorch_variables[name].data)
    except (CorruptModelFileError, UnsafeModelFileError):
        raise
    except ValueError:
        raise  # e.g. a dataset that does not match the model's spaces: already a clear message
    except Exception as exc:  # noqa: BLE001 - a fuzzed but readable zip can fail anywhere in the rebuild
        raise CorruptModelFileError(
            f"{source}: the saved data do not fit {cls.__name__} ({type(exc).__name__}: {exc})"
        ) from exc
    if restore_rng_state and rng_state is not None:
        set_rng_state(rng_state, source)
    return model
