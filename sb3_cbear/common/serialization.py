"""Saving and loading models safely: what a model zip may contain, how much it may make us read or allocate, which
of its values and of ``load``'s arguments are taken, and what is refused, by name.

What SB3 2.9 does
-----------------
A model zip (``BaseAlgorithm.save`` → ``save_util.save_to_zip_file``) holds:

- ``data``: a JSON object of the algorithm's attributes. Every attribute JSON cannot hold (the policy class, the
  observation and action spaces, the learning-rate schedule, the episode-info deques, and any ``policy_kwargs``
  holding a class such as ``optimizer_class``) is stored as ``{":type:": ..., ":serialized:": base64(cloudpickle)}``.
  ``save_util.json_to_data`` **unpickles every such entry unconditionally** with ``cloudpickle.loads``, so loading
  a model file from someone else runs whatever code its author put there (SB3#1852, SB3#2281). Every key becomes an
  attribute of the model, whatever its name or type.
- ``<name>.pth``: ``torch.save`` of each state dict (``policy``, the optimizers) and ``pytorch_variables.pth``
  (plain tensors). SB3 reads them with ``th.load(..., weights_only=True)`` (SB3 PR #2264): those cannot run code.
- ``_stable_baselines3_version`` and ``system_info.txt`` (text).

What we do instead (``OfflineAlgorithm.load`` → :func:`load_model`)
-----------------------------------------------------------------
Every refusal is a :class:`CorruptModelFileError` (a ``ValueError``) naming the zip and the entry, or an
:class:`UnsafeModelFileError` where the file asks for something that could run code or tamper with the process.

1. **The entries** (:class:`ModelArchive`). Names are plain: ``data``, the text entries, ``rng_state.json`` and
   ``<attribute path>.pth``; a name with a folder, ``..``, a drive or an absolute path, an unknown name or a
   duplicated one is refused before anything is read. The ``.pth`` entries must be exactly the model's (one per
   state dict of :meth:`~OfflineAlgorithm._get_torch_save_params`, plus ``pytorch_variables.pth``): a missing or an
   extra one is refused by name, before any is read.
2. **Sizes.** Each entry has a cap on its uncompressed size (:data:`MAX_PARAMETER_ENTRY_BYTES`,
   :data:`MAX_DATA_ENTRY_BYTES`, :data:`MAX_RNG_STATE_ENTRY_BYTES`, :data:`MAX_TEXT_ENTRY_BYTES`): the size the zip
   declares is checked before reading, and the entry is read in chunks and refused as soon as it inflates past the
   cap, whatever its header says. A ``.pth`` must be in torch's zip format with every record stored uncompressed, as
   ``torch.save`` writes it (a compressed record, or the legacy format, would make torch allocate what the file
   declares). The networks the saved configuration describes (widths, spaces, ensemble size) are built on torch's
   ``meta`` device first, which allocates nothing, and refused if their weights need more bytes than ``policy.pth``
   holds, since every one of them must come from it. The caps are module attributes read at each load: raise one
   (``sb3_cbear.common.serialization.MAX_PARAMETER_ENTRY_BYTES = ...``) for a larger model of your own.
3. **The ``data`` entry** (:func:`json_to_data_safe`). Only the attributes the algorithm saves are accepted
   (:func:`saved_attribute_types`: SB3's and ``OfflineAlgorithm``'s own, and every constructor parameter the
   algorithm stores under its name, typed by the constructor's annotation): an unknown key (``predict``, ...) is
   refused unread, a value of the wrong type (``batch_size: "abc"``, ``pairing: "bogus"``) is refused with the key,
   the expected type and the value. Serialized values our algorithms never need (:data:`DROPPED_ENTRIES`: the
   episode-info deques, the cached ``lr_schedule``, online-rollout leftovers) are **dropped without being
   unpickled**; the others go through :class:`RestrictedUnpickler`, which resolves only allow-listed globals
   (:func:`is_allowed_global`), calls only those with a call rule (:data:`_ALLOWED_GLOBALS`: each checks its
   arguments, and what they ask to allocate, against :data:`MAX_UNPICKLED_ALLOCATION_BYTES`; spaces, policies,
   optimizers and activation modules may be referred to but never called, as calling them would build whatever the
   arguments ask), accepts no numpy object or structured dtype, and never sets attributes of a class or function.
   ``custom_objects={"key": value}`` supplies a value without reading the file's (and without these checks; a
   constructor argument's value must still pass the constructor's own rule, as a value given to ``load`` must).
   ``trust_pickle=True`` restores SB3's behavior (every entry through ``cloudpickle.loads``): only for a file you
   saved yourself or fully trust.
4. **Which algorithm.** The policy class is read first: a zip of another sb3_cbear algorithm, or of
   Stable-Baselines3 itself, is a :class:`WrongAlgorithmError` saying which (``this is a BEAR model: use
   BEAR.load``), instead of an error from deep inside the rebuild. The algorithm that saved it is looked up in
   :mod:`sb3_cbear.common.registry`, which the algorithms fill as they are imported: this module names none.
5. **Arguments of load.** ``load(path, learning_rate=..., dataset=..., ...)`` sets attributes before the model is
   built, as in SB3; a name that is not an attribute of the algorithm is a ``TypeError``; one the policy also keeps
   (``actor_learning_rate``, CBEAR's ``actor_weight_decay``) goes into ``policy_kwargs`` too. The optimizers' state
   (Adam's moments and step counts) comes from the file, their settings from the model, so a rate given at load wins
   over the checkpoint's (``learning_rate`` for the critic, the classifier and the VAE, ``actor_learning_rate`` or
   ``learning_rate`` for the actor, BEAR's ``alpha_learning_rate``), see :func:`keep_optimizer_settings`. An argument
   that only acts when the networks are built (:data:`FIXED_AT_BUILD`: ``n_critics`` ...) and disagrees with the saved
   model is a ``ValueError`` naming the argument and both values. Each value (and each of ``custom_objects``) must pass
   the constructor's rule (``argument_checks()``), and a setting the model's parts do not read (``entropy_weight`` on
   CBEAR's ``"td3"`` backbone, see ``settings_not_read()``) is refused, as the constructor refuses it.
6. **Normalization.** A model saved without a dataset holds identity statistics; given a dataset at load, the
   dataset's freshly fitted statistics are the model's (policy and buffer alike), not the file's identity ones. A
   model that was fitted keeps its own statistics.
7. **Random generators.** Loading never touches the process-wide generators (``random``, numpy's global, torch's):
   SB3's ``_setup_model`` reseeds them with the saved ``seed``, and building the networks draws from torch's; both
   are undone. Only what the caller asks changes them: ``seed=...`` (seeded as SB3 does), or
   ``restore_rng_state=True``, which sets the states saved in ``rng_state.json``. The model's own torch stream
   (``OfflineAlgorithm._own_rng``: what training draws from; ``model_torch`` in ``rng_state.json``) is restored by
   every load, so ``learn(N)``, ``save``, ``load``, ``learn(N, reset_num_timesteps=False)`` reproduces ``learn(2N)``
   exactly on CPU, whatever else trained in the process in between; ``seed=...`` restarts it.

Saving (``OfflineAlgorithm.save`` → :func:`save_model`)
-------------------------------------------------------
SB3's zip is built in memory, an extra entry ``rng_state.json`` is added (:func:`get_rng_state`: torch CPU and CUDA
generators, numpy's legacy global generator, Python's ``random``; JSON and base64, never a pickle), and the bytes are
written atomically: a temporary file in the destination folder, flushed and fsynced, then ``os.replace``. A save
killed half way leaves the previous file untouched (and a stray ``.<name>.*.tmp`` file at worst). ``rng_state.json``
does not end in ``.pth``, so SB3's own ``load``/``set_parameters`` ignore it and still read our files.
"""

from __future__ import annotations

import base64
import binascii
import collections
import collections.abc
import contextlib
import functools
import importlib
import inspect
import io
import json
import math
import os
import pathlib
import pickle
import random
import re
import types
import typing
import warnings
import zipfile
from collections.abc import Callable, Collection, Iterator, Mapping
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_cbear.common.registry import algorithm_of_policy, policy_class_of
from sb3_cbear.fileio import atomic_write_bytes

if TYPE_CHECKING:  # pragma: no cover
    from stable_baselines3.common.type_aliases import GymEnv

    from sb3_cbear.common.offline_algorithm import OfflineAlgorithm

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")

__all__ = [
    "ANY_JSON",
    "DROPPED_ENTRIES",
    "FIXED_AT_BUILD",
    "MAX_DATA_ENTRY_BYTES",
    "MAX_PARAMETER_ENTRY_BYTES",
    "MAX_RNG_STATE_ENTRY_BYTES",
    "MAX_TEXT_ENTRY_BYTES",
    "MAX_UNPICKLED_ALLOCATION_BYTES",
    "RNG_STATE_ENTRY",
    "CorruptModelFileError",
    "Expected",
    "ModelArchive",
    "ModelZip",
    "RestrictedUnpickler",
    "UnsafeModelFileError",
    "WrongAlgorithmError",
    "atomic_write_bytes",
    "entry_cap",
    "get_rng_state",
    "is_allowed_global",
    "json_to_data_safe",
    "keep_optimizer_settings",
    "load_model",
    "read_model_zip",
    "restricted_loads",
    "save_model",
    "saved_attribute_types",
    "set_rng_state",
]

# ---------------------------------------------------------------------------------------------- limits
#: Most bytes one ``.pth`` entry may inflate to. ``policy.pth`` of the paper's networks ([256, 256], two critics
#: and their targets, classifier, VAE) is about 2.5 MB; this leaves room for networks a hundred times larger.
MAX_PARAMETER_ENTRY_BYTES = 512 * 2**20
#: Most bytes the ``data`` JSON may inflate to (ours: about 6 KB; a Box of 100 000 dimensions pickles to ~1 MB).
MAX_DATA_ENTRY_BYTES = 16 * 2**20
#: Most bytes ``rng_state.json`` may inflate to (ours: about 21 KB, plus a few dozen bytes per CUDA device).
MAX_RNG_STATE_ENTRY_BYTES = 2**20
#: Most bytes ``_stable_baselines3_version`` and ``system_info.txt`` may inflate to (ours: 5 and ~220 bytes).
MAX_TEXT_ENTRY_BYTES = 64 * 2**10
#: Most bytes one call in a pickled ``data`` value may ask to allocate (``bytearray(n)``, an array by its shape,
#: a ``range`` turned into a list ...). A legitimate pickle carries its arrays as bytes, within the ``data`` entry.
MAX_UNPICKLED_ALLOCATION_BYTES = MAX_DATA_ENTRY_BYTES
#: Most entries a model zip may have (ours: 9 or 10).
MAX_ENTRIES = 64
_CHUNK_BYTES = 2**20

# ---------------------------------------------------------------------------------------------- entries
DATA_ENTRY = "data"
#: Name of the zip entry holding the RNG states (JSON).
RNG_STATE_ENTRY = "rng_state.json"
VARIABLES_ENTRY = "pytorch_variables.pth"
POLICY_ENTRY = "policy.pth"
#: Entries SB3 writes for information only; read just for ``print_system_info``.
TEXT_ENTRIES = ("_stable_baselines3_version", "system_info.txt")
#: ``<attribute path>.pth``, as SB3 names a state dict's entry: no folder, no ``..``, nothing absolute.
_TENSOR_ENTRY_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*\.pth")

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

#: Constructor arguments of ``OfflineAlgorithm`` kept inside ``policy_kwargs`` (they shape the policy), not as
#: attributes of their own.
POLICY_ARGUMENTS = ("n_critics", "actor_learning_rate")

#: Arguments of ``load`` that only act when a model is built; the saved model's value is in its weights, so a
#: different one is refused instead of being dropped. (``normalize_observations`` only once statistics were fitted.)
FIXED_AT_BUILD: Mapping[str, str] = types.MappingProxyType(
    {
        "n_critics": "the size of the Q-ensemble is fixed by the weights in policy.pth",
        "initial_log_alpha": "log alpha is the trained value in pytorch_variables.pth, not the initial one",
        "normalize_observations": "the observation statistics it was trained with are in policy.pth",
    }
)


class UnsafeModelFileError(ValueError):
    """A model zip asks for something that could run code or tamper with the process: a global outside the allow-list,
    a call outside the call rules, an allocation past the caps (``trust_pickle=False``).

    :param message: the message, naming the zip, the entry and the key
    :param global_name: the refused ``module.name``, when the refusal is about one
    """

    def __init__(self, message: str, global_name: str | None = None) -> None:
        super().__init__(message)
        self.global_name = global_name


class CorruptModelFileError(ValueError):
    """A model zip cannot be read: not a zip, truncated, bad CRC, broken JSON/base64/tensor data, an unknown or missing
    entry, an entry past its size cap, or contents that do not fit the algorithm."""


class WrongAlgorithmError(CorruptModelFileError):
    """A readable model zip of another algorithm: another sb3_cbear algorithm, or Stable-Baselines3 itself."""


# ---------------------------------------------------------------------------------------------- call rules
class _Refused(Exception):
    """Raised by a call rule: the arguments a pickle gives an allow-listed global that it must not get."""


def _no_allocation(args: tuple, kwargs: dict) -> int:
    return 0


def _bytes_rule(args: tuple, kwargs: dict) -> int:
    # bytes(n) and bytearray(n) allocate n zero bytes.
    first = args[0] if args else None
    return first if isinstance(first, int) and not isinstance(first, bool) else 0


def _plain_dtype(spec: Any) -> np.dtype:
    """``spec`` as a numpy dtype, refused unless it is a plain number or bool type: an object dtype makes numpy rebuild
    objects from the array's state (and numpy segfaults on a malformed object array), and structured, string or void
    dtypes are never in a model zip."""
    numeric_type = isinstance(spec, type) and (spec in (int, float, bool, complex) or issubclass(spec, np.generic))
    if not (isinstance(spec, (str, bytes, np.dtype)) or numeric_type):
        raise _Refused(f"{spec!r} is not a dtype")
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError) as exc:
        raise _Refused(f"{spec!r} is not a valid dtype ({exc})") from None
    if dtype.kind not in "biufc" or dtype.fields is not None or dtype.subdtype is not None:
        raise _Refused(f"dtype {dtype} is not a plain number or bool type")
    return dtype


def _array_bytes(shape: Any, dtype: Any) -> int:
    dims = (shape,) if isinstance(shape, int) else shape
    if not (isinstance(dims, (tuple, list)) and len(dims) <= 64 and all(type(d) is int for d in dims)):
        raise _Refused(f"array shape {shape!r} is not a tuple of at most 64 ints")
    return math.prod(max(d, 0) for d in dims) * _plain_dtype(dtype).itemsize


def _ndarray_rule(args: tuple, kwargs: dict) -> int:
    # ndarray(shape, dtype=float, buffer=None, ...): a view when given a buffer, else a fresh array of that shape.
    names = ("shape", "dtype", "buffer")
    given = {**dict(zip(names, args, strict=False)), **kwargs}
    if given.get("buffer") is not None:
        _plain_dtype(given.get("dtype", float))
        return 0
    return _array_bytes(given.get("shape"), given.get("dtype", float))


def _reconstruct_rule(args: tuple, kwargs: dict) -> int:
    # numpy's _reconstruct(subtype, shape, dtype): ndarray.__new__ of that shape (then __setstate__ fills it).
    if len(args) != 3 or kwargs or args[0] is not np.ndarray:
        raise _Refused("expected (numpy.ndarray, shape, dtype)")
    return _array_bytes(args[1], args[2])


def _dtype_rule(args: tuple, kwargs: dict) -> int:
    _plain_dtype(args[0] if args else kwargs.get("dtype"))
    return 0


def _scalar_rule(args: tuple, kwargs: dict) -> int:
    if not args or not isinstance(args[0], np.dtype):
        raise _Refused("expected (dtype, bytes)")
    _plain_dtype(args[0])
    return 0


def _frombuffer_rule(args: tuple, kwargs: dict) -> int:
    # _frombuffer(buffer, dtype, shape, order): a view of bytes the pickle already holds.
    if len(args) != 4 or not isinstance(args[0], (bytes, bytearray)):
        raise _Refused("expected (bytes, dtype, shape, order)")
    _plain_dtype(args[1])
    return 0


def _bit_generator_ctor_rule(args: tuple, kwargs: dict) -> int:
    # numpy.random._pickle.__bit_generator_ctor(bit_generator) instantiates a class it is given: a BitGenerator only.
    from numpy.random.bit_generator import BitGenerator

    given = args[0] if args else kwargs.get("bit_generator", "MT19937")
    if not (isinstance(given, str) or (isinstance(given, type) and issubclass(given, BitGenerator))):
        raise _Refused(f"{given!r} is not a bit generator")
    return 0


def _generator_ctor_rule(args: tuple, kwargs: dict) -> int:
    # __generator_ctor(bit_generator_name, bit_generator_ctor) calls the ctor it is given: numpy's own only.
    from numpy.random import _pickle as numpy_random_pickle
    from numpy.random.bit_generator import BitGenerator

    names = ("bit_generator_name", "bit_generator_ctor")
    given = {**dict(zip(names, args, strict=False)), **kwargs}
    name = given.get("bit_generator_name", "MT19937")
    ctor = given.get("bit_generator_ctor", getattr(numpy_random_pickle, "__bit_generator_ctor"))
    if not isinstance(name, (str, BitGenerator)) or ctor is not getattr(numpy_random_pickle, "__bit_generator_ctor"):
        raise _Refused("expected a bit generator (name) and numpy's own __bit_generator_ctor")
    return 0


def _seed_sequence_rule(args: tuple, kwargs: dict) -> int:
    pool_size = kwargs.get("pool_size", 4)
    if type(pool_size) is not int:
        raise _Refused("pool_size must be an int")
    return 4 * pool_size


def _seed_sequence_unpickle_rule(args: tuple, kwargs: dict) -> int:
    from numpy.random.bit_generator import SeedSequence

    if not args or args[0] is not SeedSequence:
        raise _Refused("expected SeedSequence as the class to rebuild")
    return 0


_Rule = Callable[[tuple, dict], int]
_NUMPY_SCALARS = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32",
                  "uint64", "bool_")
_NUMPY_DTYPE_CLASSES = ("Float32DType", "Float64DType", "Float16DType", "Int8DType", "Int16DType", "Int32DType",
                        "Int64DType", "UInt8DType", "UInt16DType", "UInt32DType", "UInt64DType", "BoolDType")

#: The globals a pickled ``data`` value may name (beyond the import-checked classes of :func:`is_allowed_global`), by
#: module, each with its call rule: what the call may allocate, raising for arguments it must not get. ``range`` and
#: the containers allocate nothing themselves; any ``range`` argument counts as the list it would become
#: (:func:`_range_bytes`).
_ALLOWED_GLOBALS: Mapping[str, Mapping[str, _Rule]] = {
    "builtins": {
        **dict.fromkeys(("dict", "list", "tuple", "set", "frozenset", "str", "int", "float", "bool", "complex",
                         "slice", "range", "NoneType"), _no_allocation),
        "bytes": _bytes_rule,
        "bytearray": _bytes_rule,
    },
    "collections": {"deque": _no_allocation, "OrderedDict": _no_allocation},
    "numpy": {"dtype": _dtype_rule, "ndarray": _ndarray_rule, **dict.fromkeys(_NUMPY_SCALARS, _no_allocation)},
    "numpy._core.numeric": {"_frombuffer": _frombuffer_rule},
    "numpy.core.numeric": {"_frombuffer": _frombuffer_rule},
    "numpy._core.multiarray": {"_reconstruct": _reconstruct_rule, "scalar": _scalar_rule},
    "numpy.core.multiarray": {"_reconstruct": _reconstruct_rule, "scalar": _scalar_rule},
    "numpy.dtypes": dict.fromkeys(_NUMPY_DTYPE_CLASSES, _no_allocation),
    "numpy.random._pickle": {
        "__generator_ctor": _generator_ctor_rule,
        "__randomstate_ctor": _generator_ctor_rule,
        "__bit_generator_ctor": _bit_generator_ctor_rule,
    },
    "numpy.random._pcg64": {"PCG64": _no_allocation, "PCG64DXSM": _no_allocation},
    "numpy.random._mt19937": {"MT19937": _no_allocation},
    "numpy.random._philox": {"Philox": _no_allocation},
    "numpy.random._sfc64": {"SFC64": _no_allocation},
    "numpy.random.bit_generator": {
        "SeedSequence": _seed_sequence_rule,
        "__pyx_unpickle_SeedSequence": _seed_sequence_unpickle_rule,
    },
    "stable_baselines3.common.utils": dict.fromkeys(("FloatSchedule", "ConstantSchedule", "LinearSchedule"),
                                                    _no_allocation),
    "torch": {"device": _no_allocation},
}

#: Classes checked after import, as ``(module prefix, base module, base class)``: they may be referred to (a policy
#: class, an optimizer class, an activation) but never called, and only spaces may be rebuilt from a pickled state.
_CLASS_RULES = (
    ("gymnasium.spaces", "gymnasium.spaces", "Space"),
    ("sb3_cbear", "stable_baselines3.common.policies", "BasePolicy"),
    ("torch.optim", "torch.optim", "Optimizer"),
    ("torch.nn.modules.activation", "torch.nn", "Module"),
)


def _is_subclass(obj: Any, base: type) -> bool:
    return isinstance(obj, type) and issubclass(obj, base)


def is_allowed_global(module: str, name: str) -> bool:
    """Whether the restricted unpickler may resolve ``module.name``.

    Explicit names (:data:`_ALLOWED_GLOBALS`), plus classes checked after import (:data:`_CLASS_RULES`): gymnasium
    spaces, SB3 policy classes defined in ``sb3_cbear.*``, optimizers in ``torch.optim.*``, activation modules in
    ``torch.nn.modules.activation``. Importing these modules runs only code already installed (our package, torch,
    gymnasium), never code from the file.
    """
    if name in _ALLOWED_GLOBALS.get(module, ()):
        return True
    if "." in name or name.startswith("__"):
        return False
    for prefix, base_module, base_name in _CLASS_RULES:
        if module == prefix or module.startswith(prefix + "."):
            try:
                mod = importlib.import_module(module)
                base = getattr(importlib.import_module(base_module), base_name)
            except Exception:  # noqa: BLE001 - an unknown module is simply not allowed
                return False
            obj = getattr(mod, name, None)
            return _is_subclass(obj, base) and str(getattr(obj, "__module__", "")).startswith(prefix)
    return False


@functools.cache
def _call_rules() -> dict[int, tuple[Any, _Rule]]:
    """:data:`_ALLOWED_GLOBALS` by object identity (what ``find_class`` returned: ``id`` → ``(object, rule)``), for
    the modules this numpy has. By identity, because some objects compare equal to others (``np.dtype("f8") ==
    np.float64``)."""
    rules = {}
    for module, names in _ALLOWED_GLOBALS.items():
        try:
            mod = importlib.import_module(module)
        except ImportError:  # numpy.core or numpy._core, depending on numpy's version
            continue
        for name, rule in names.items():
            obj = types.NoneType if (module, name) == ("builtins", "NoneType") else getattr(mod, name, None)
            if obj is not None:
                rules[id(obj)] = (obj, rule)
    return rules


def _call_rule(target: Any) -> _Rule | None:
    found = _call_rules().get(id(target))
    return found[1] if found is not None and found[0] is target else None


def _range_bytes(args: tuple, kwargs: dict) -> int:
    """What the ``range`` arguments of a call become once a list, tuple or array is made of them (8 bytes an item)."""
    total = 0
    for value in (*args, *kwargs.values()):
        if isinstance(value, range):
            try:
                total += 8 * len(value)
            except OverflowError:  # longer than sys.maxsize
                return 2**63
    return total


def _global_name(obj: Any) -> str:
    if isinstance(obj, (type, types.FunctionType, types.BuiltinFunctionType)):
        return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', getattr(obj, '__name__', '?'))}"
    return f"a {type(obj).__module__}.{type(obj).__qualname__} object"


def _check_dtype_state(state: Any) -> None:
    # A pickled dtype's state sets its flags; a plain dtype whose flags claim object pointers would make numpy
    # dereference bytes chosen by the file. The only state a plain number or bool dtype has is this one.
    if not (isinstance(state, tuple) and len(state) == 8 and state[0] == 3 and state[1] in ("<", ">", "|", "=")
            and state[2:] == (None, None, None, -1, -1, 0)):
        raise _Refused(f"dtype state {state!r} is not that of a plain number or bool type")


class RestrictedUnpickler(pickle._Unpickler):  # type: ignore[name-defined]  # noqa: SLF001
    """An unpickler that resolves only allow-listed globals (:func:`is_allowed_global`), calls only those with a call
    rule (:data:`_ALLOWED_GLOBALS`) and arguments the rule accepts, allocates at most
    :data:`MAX_UNPICKLED_ALLOCATION_BYTES` per call, never sets attributes of a class, function or module, and takes
    no persistent ids.

    It is pickle's pure-Python unpickler (``pickle._Unpickler``): only that one lets a subclass see each call a pickle
    makes (REDUCE, NEWOBJ, NEWOBJ_EX, INST, OBJ) and each BUILD before it happens; the C unpickler only lets
    ``find_class`` choose the global. ``data`` values are a few kilobytes, so the speed does not matter.

    :param file: the pickle bytes, as a binary file
    :param source: the zip's path, for error messages
    :param entry: the ``data`` key being read, for error messages
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # noqa: SLF001

    def __init__(self, file: io.BytesIO, source: str, entry: str) -> None:
        super().__init__(file)
        self.source = source
        self.entry = entry
        self._named: set[int] = set()  # ids of the globals find_class returned: shared objects, never BUILD targets

    def _refusal(self, what: str, global_name: str | None = None) -> UnsafeModelFileError:
        return UnsafeModelFileError(f"{self.source}: entry 'data', key '{self.entry}': {what}", global_name)

    def find_class(self, module: str, name: str) -> Any:
        if is_allowed_global(module, name):
            found = super().find_class(module, name)
            self._named.add(id(found))
            return found
        raise self._refusal(
            f"refusing to unpickle the global {module}.{name}, which is not on the allow-list of safe classes "
            "(spaces, numpy arrays, sb3_cbear policies, SB3 schedules, torch optimizers). Unpickling it could run code "
            "chosen by the file's author. Pass trust_pickle=True to load() only for a file you saved yourself or fully "
            f"trust, or custom_objects={{'{self.entry}': ...}} to supply the value",
            f"{module}.{name}",
        )

    def persistent_load(self, pid: Any) -> Any:
        raise self._refusal("persistent ids are not allowed in a pickled entry")

    def _construct(self, target: Any, args: tuple, kwargs: dict, new: bool) -> Any:
        """``target(*args, **kwargs)``, or ``target.__new__(target, *args, **kwargs)`` when ``new`` (NEWOBJ), once the
        target's call rule accepts the arguments and what they ask to allocate."""
        name = _global_name(target)
        rule = _call_rule(target)
        if rule is None:
            if new and _is_subclass(target, spaces.Space) and target.__new__ is object.__new__:
                return target.__new__(target)  # a space rebuilt from its state: no constructor runs
            raise self._refusal(
                f"the pickle calls {name}, which a model file may name but not call (calling it would run its "
                "constructor on arguments chosen by the file)", name)
        try:
            requested = rule(args, kwargs) + _range_bytes(args, kwargs)
        except _Refused as exc:
            raise self._refusal(f"refusing the call {name}: {exc}", name) from None
        if requested > MAX_UNPICKLED_ALLOCATION_BYTES:
            raise self._refusal(
                f"the pickle asks {name} to allocate {requested} bytes, more than MAX_UNPICKLED_ALLOCATION_BYTES = "
                f"{MAX_UNPICKLED_ALLOCATION_BYTES}", name)
        return target.__new__(target, *args, **kwargs) if new else target(*args, **kwargs)

    def load_reduce(self) -> None:
        args = self.stack.pop()
        self.stack[-1] = self._construct(self.stack[-1], tuple(args), {}, new=False)

    def load_newobj(self) -> None:
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._construct(cls, tuple(args), {}, new=True))

    def load_newobj_ex(self) -> None:
        kwargs = self.stack.pop()
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._construct(cls, tuple(args), dict(kwargs), new=True))

    def _instantiate(self, klass: Any, args: list) -> None:  # INST and OBJ (protocols 0 and 1)
        self.append(self._construct(klass, tuple(args), {}, new=not args and isinstance(klass, type)))

    def load_build(self) -> None:
        state, target = self.stack[-1], self.stack[-2]
        if id(target) in self._named or isinstance(target, (type, types.FunctionType, types.ModuleType)):
            raise self._refusal(
                f"the pickle sets attributes of {_global_name(target)}, a class or function the whole process "
                "shares", _global_name(target))
        if isinstance(target, np.dtype):
            try:
                _check_dtype_state(state)
            except _Refused as exc:
                raise self._refusal(str(exc), "numpy.dtype") from None
        super().load_build()

    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex
    dispatch[pickle.BUILD[0]] = load_build


def restricted_loads(raw: bytes, source: str = "<bytes>", entry: str = "?") -> Any:
    """Unpickle ``raw`` with :class:`RestrictedUnpickler`."""
    return RestrictedUnpickler(io.BytesIO(raw), source, entry).load()


# ---------------------------------------------------------------------------------------------- attribute types
_SCHEDULE = "a learning-rate schedule"  # markers of Expected.kinds that are not Python types
_CLASS = "a class"


class Expected(NamedTuple):
    """What a ``data`` attribute may hold: a value of one of ``kinds`` (Python types, or the markers "a learning-rate
    schedule": a callable that is not a class, and "a class"), or one of ``values`` (a ``Literal``'s). ``float`` takes
    ints too (JSON writes 1.0 as 1 when it was given as 1); ``int`` and ``float`` never take a bool."""

    kinds: tuple[Any, ...] = ()
    values: tuple[Any, ...] = ()

    def accepts(self, value: Any) -> bool:
        """Whether ``value`` may be this attribute's."""
        if any(type(value) is type(allowed) and value == allowed for allowed in self.values):
            return True
        return any(_is_kind(value, kind) for kind in self.kinds)

    def describe(self) -> str:
        """The expected values, for error messages ("int", "float or None", "one of 'knn', 'policy'" ...)."""
        words = [kind if isinstance(kind, str) else "None" if kind is types.NoneType else kind.__name__
                 for kind in self.kinds]
        if self.values:
            words.insert(0, "one of " + ", ".join(repr(v) for v in self.values))
        return " or ".join(words)


def _is_kind(value: Any, kind: Any) -> bool:
    if kind in (int, float) and isinstance(value, bool):
        return False
    if kind is float:
        return isinstance(value, (int, float))
    if kind is _SCHEDULE:
        return callable(value) and not isinstance(value, type)
    if kind is _CLASS:
        return isinstance(value, type)
    return isinstance(value, kind)


def _e(*kinds: Any) -> Expected:
    return Expected(kinds)


#: Any JSON value: for a constructor parameter whose annotation says nothing this module understands.
ANY_JSON = _e(int, float, bool, str, types.NoneType, list, dict)

#: What SB3's ``BaseAlgorithm.save`` writes of ``OffPolicyAlgorithm``'s attributes, and ``OfflineAlgorithm``'s own
#: attributes that are not constructor parameters, with their types (SB3 2.9; tested against what save writes).
_BASE_ATTRIBUTES: Mapping[str, Expected] = {
    "policy_class": _e(_CLASS),
    "observation_space": _e(spaces.Space),
    "action_space": _e(spaces.Space),
    **dict.fromkeys(("n_envs", "num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_episode_num",
                     "_n_updates", "_stats_window_size", "sde_sample_freq", "buffer_size", "learning_starts",
                     "gradient_steps", "n_steps"), _e(int)),
    **dict.fromkeys(("use_sde", "use_sde_at_warmup", "optimize_memory_usage", "_obs_stats_fitted"), _e(bool)),
    "start_time": _e(float),
    "_current_progress_remaining": _e(float),
    "train_freq": _e(int, list),
    "replay_buffer_kwargs": _e(dict, types.NoneType),
    **dict.fromkeys(("replay_buffer_class", "action_noise", "_last_obs", "_last_episode_starts",
                     "_last_original_obs"), _e(types.NoneType)),
    # Serialized and dropped unread (DROPPED_ENTRIES) unless trust_pickle=True
    "ep_info_buffer": _e(collections.deque, types.NoneType),
    "ep_success_buffer": _e(collections.deque, types.NoneType),
    "lr_schedule": _e(_SCHEDULE),
    # OfflineAlgorithm's
    "dataset_reference_returns": _e(list, types.NoneType),
    "dataset_env_id": _e(str, types.NoneType),
    "_stats_names": _e(list),
    # set by `sb3-cbear train` before it saves: the env the model was trained and evaluated on, and the
    # dataset as the command line named it (an absolute path, a Minari id or "embedded"), so that `evaluate MODEL.zip`
    # and `train -i MODEL.zip` need neither --env nor --dataset again; absent from other models' files
    "train_env_id": _e(str, types.NoneType),
    "train_dataset": _e(str, types.NoneType),
}

#: Constructor parameters that are not saved as attributes of the same name.
_NOT_SAVED_PARAMETERS = frozenset(
    {"self", "policy", "env", "dataset", "device", "_init_setup_model", *POLICY_ARGUMENTS}
)


def _resolve_hint(function: Callable, name: str, annotation: Any) -> Any:
    """One parameter's annotation, evaluated in its function's module (``get_type_hints`` of the whole signature fails
    on names SB3 only imports for type checkers, such as ``VecEnv`` inside ``GymEnv``)."""
    def holder() -> None: ...

    holder.__annotations__ = {name: annotation}
    return typing.get_type_hints(holder, globalns=getattr(function, "__globals__", {}))[name]


def _expected_from_hint(hint: Any) -> Expected:
    """The values a parameter annotated ``hint`` may be saved as (any JSON value for an annotation not understood)."""
    union = typing.get_origin(hint) in (typing.Union, types.UnionType)
    kinds, values = [], []
    for part in typing.get_args(hint) if union else (hint,):
        origin = typing.get_origin(part)
        if origin is typing.Literal:
            values.extend(typing.get_args(part))
        elif part is types.NoneType or part in (int, float, bool, str, list, dict):
            kinds.append(part)
        elif part is tuple or origin in (list, tuple):
            kinds.append(list)  # JSON has no tuples
        elif origin is dict:
            kinds.append(dict)
        elif origin is collections.abc.Callable:
            kinds.append(_SCHEDULE)
        else:
            return ANY_JSON
    return Expected(tuple(kinds), tuple(values))


@functools.cache
def saved_attribute_types(algorithm: type[OfflineAlgorithm]) -> Mapping[str, Expected]:
    """The ``data`` attributes ``algorithm.load`` accepts, each with what it may hold: :data:`_BASE_ATTRIBUTES`, and
    every parameter of the constructors from ``algorithm`` up to ``OfflineAlgorithm`` that is saved under its own
    name, typed by its annotation.

    :param algorithm: the algorithm class
    :return: attribute name → :class:`Expected`
    """
    accepted = dict(_BASE_ATTRIBUTES)
    for klass in algorithm.__mro__:
        # Up to OfflineAlgorithm: SB3's classes above it are _BASE_ATTRIBUTES' business. Told by module, not by
        # issubclass, so that this module never imports offline_algorithm (which imports it: no cycle).
        if klass is object or str(klass.__module__).split(".")[0] == "stable_baselines3":
            break
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        for name, parameter in inspect.signature(init).parameters.items():
            if name in _NOT_SAVED_PARAMETERS or name in accepted or parameter.kind in (
                    parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
                continue
            try:
                hint = _resolve_hint(init, name, parameter.annotation)
            except Exception:  # noqa: BLE001 - an annotation a subclass only imports for type checkers
                hint = Any
            accepted[name] = _expected_from_hint(hint)
    return types.MappingProxyType(accepted)


def _short_repr(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


# ---------------------------------------------------------------------------------------------- which algorithm
def _check_algorithm(algorithm: type[OfflineAlgorithm], policy_class: Any, source: str) -> None:
    """The zip must hold a model of ``algorithm``: its policy class is (a subclass of) the algorithm's own, and not of
    a more specific sb3_cbear algorithm's (HybridBEAR's policy is neither CBEAR's nor BEAR's).

    The algorithms are those of the registry (:mod:`sb3_cbear.common.registry`, filled as each algorithm is
    imported; reading the policy class has imported the package of the algorithm that saved the file), so this
    module never imports an algorithm."""
    if not isinstance(policy_class, type):
        raise CorruptModelFileError(
            f"{source}: entry 'data', key 'policy_class': expected a policy class, got {_short_repr(policy_class)}")
    owner = algorithm_of_policy(policy_class, also=[algorithm])
    if owner is not None and policy_class_of(owner) is policy_class_of(algorithm):
        return
    if owner is not None:
        raise WrongAlgorithmError(
            f"{source}: this is a {owner.__name__} model (policy class {policy_class.__name__}): use "
            f"{owner.__name__}.load, not {algorithm.__name__}.load")
    raise WrongAlgorithmError(
        f"{source}: the policy class {_global_name(policy_class)} is not a policy of any sb3_cbear algorithm; "
        f"{algorithm.__name__}.load reads models saved by {algorithm.__name__}")


def _not_ours(algorithm: type, source: str, global_name: str) -> WrongAlgorithmError:
    """A Stable-Baselines3 model (its policy class is SB3's): say so, rather than that unpickling it could run code."""
    sb3_algorithm = global_name.split(".")[1].upper() if global_name.count(".") >= 2 else "?"
    return WrongAlgorithmError(
        f"{source}: not an sb3_cbear model: its policy class is {global_name}, so it was saved by Stable-Baselines3 "
        f"({sb3_algorithm}); load it with stable_baselines3's own {sb3_algorithm}.load, not {algorithm.__name__}.load")


# ---------------------------------------------------------------------------------------------- the data entry
def _decode_serialized(key: str, item: dict, source: str, trust_pickle: bool) -> Any:
    encoded = item[":serialized:"]
    if not isinstance(encoded, str):
        raise CorruptModelFileError(f"{source}: entry 'data', key '{key}': ':serialized:' is not a string")
    try:
        raw = base64.b64decode(encoded.encode(), validate=True)
    except (binascii.Error, ValueError) as exc:
        raise CorruptModelFileError(f"{source}: entry 'data', key '{key}': invalid base64 ({exc})") from exc
    try:
        if trust_pickle:
            import cloudpickle

            return cloudpickle.loads(raw)
        return restricted_loads(raw, source, key)
    except UnsafeModelFileError:
        raise
    except Exception as exc:  # noqa: BLE001 - corrupt pickle data can raise anything
        raise CorruptModelFileError(
            f"{source}: entry 'data', key '{key}': cannot be unpickled ({type(exc).__name__}: {exc})") from exc


def json_to_data_safe(
    json_string: str,
    source: str = "<model>",
    custom_objects: dict[str, Any] | None = None,
    trust_pickle: bool = False,
    algorithm: type[OfflineAlgorithm] | None = None,
) -> dict[str, Any]:
    """SB3's ``json_to_data`` with the rules of this module (see the module docstring).

    :param json_string: the ``data`` entry
    :param source: the zip's path, for error messages
    :param custom_objects: entries to replace without reading them (a constructor argument's value is checked by
        the constructor's rule: a ``ValueError`` / ``TypeError`` naming it)
    :param trust_pickle: unpickle every serialized entry with cloudpickle (SB3's behavior)
    :param algorithm: the algorithm loading the file: its policy class is checked first, then every key and value
        against :func:`saved_attribute_types`; None reads any key (no algorithm to check against)
    :return: the attributes
    """
    if custom_objects is not None and not isinstance(custom_objects, dict):
        raise ValueError("custom_objects argument must be a dict or None")
    custom_objects = custom_objects or {}
    _check_custom_objects(algorithm, custom_objects)
    try:
        json_dict = json.loads(json_string)
    except (ValueError, RecursionError) as exc:
        raise CorruptModelFileError(f"{source}: entry 'data' is not valid JSON ({exc})") from exc
    if not isinstance(json_dict, dict):
        raise CorruptModelFileError(f"{source}: entry 'data' is a JSON {type(json_dict).__name__}; expected an object")
    if algorithm is not None:  # a file of an earlier version: its settings in this version's terms
        json_dict = algorithm.upgrade_saved_data(json_dict, source)
    accepted = saved_attribute_types(algorithm) if algorithm is not None else None
    data: dict[str, Any] = {}
    # The policy class first: which algorithm saved the file decides how every other key is read, and the message.
    for key in sorted(json_dict, key=lambda k: k != "policy_class"):
        item = json_dict[key]
        if key in custom_objects:
            data[key] = custom_objects[key]
            continue
        serialized = isinstance(item, dict) and ":serialized:" in item
        if serialized and key in DROPPED_ENTRIES and not trust_pickle:
            continue  # never needed: dropped unread, whatever the key
        if accepted is not None and key not in accepted:
            what = "a pickled value, refused unread" if serialized else f"value {_short_repr(item)}"
            raise CorruptModelFileError(
                f"{source}: entry 'data', key '{key}' ({what}): not an attribute {algorithm.__name__} saves; "
                f"custom_objects={{'{key}': ...}} sets it anyway")
        if serialized:
            try:
                value = _decode_serialized(key, item, source, trust_pickle)
            except UnsafeModelFileError as exc:
                if algorithm is not None and key == "policy_class" and (exc.global_name or "").startswith(
                        "stable_baselines3."):
                    raise _not_ours(algorithm, source, exc.global_name) from exc
                raise
        else:
            value = item
        if accepted is not None and not accepted[key].accepts(value):
            raise CorruptModelFileError(
                f"{source}: entry 'data', key '{key}': expected {accepted[key].describe()}, got {_short_repr(value)} "
                f"({type(value).__name__})")
        if accepted is not None and key == "policy_class":
            _check_algorithm(algorithm, value, source)
        if algorithm is not None:
            _check_saved_value(algorithm, key, value, source)
        data[key] = value
    return data


def _check_custom_objects(algorithm: type[OfflineAlgorithm] | None, custom_objects: Mapping[str, Any]) -> None:
    """A constructor argument supplied in ``custom_objects`` replaces the file's value unread, but is held to the
    constructor's rule all the same (``custom_objects={"gamma": 5}`` is refused as ``CBEAR(gamma=5)`` is).

    :param algorithm: the algorithm loading the file (None: no rules to check against)
    :raises ValueError: a value out of range (``TypeError``: of the wrong type), naming the key
    """
    checks = algorithm.argument_checks() if algorithm is not None else {}
    for key, value in custom_objects.items():
        if key in checks:
            checks[key](f"{algorithm.__name__}.load(custom_objects=...)", key, value)


def _check_saved_value(algorithm: type[OfflineAlgorithm], key: str, value: Any, source: str) -> None:
    """A saved constructor argument must pass the constructor's own check (the algorithm's one table of rules)."""
    check = algorithm.argument_checks().get(key)
    if check is None:
        return
    try:
        check(algorithm.__name__, key, value)
    except (TypeError, ValueError) as exc:
        raise CorruptModelFileError(f"{source}: entry 'data', key '{key}': {exc}") from None


# ---------------------------------------------------------------------------------------------- the archive
def entry_cap(name: str) -> tuple[str, int]:
    """The size cap of entry ``name``: the name of the module constant that sets it, and its current value."""
    if name == DATA_ENTRY:
        constant = "MAX_DATA_ENTRY_BYTES"
    elif name == RNG_STATE_ENTRY:
        constant = "MAX_RNG_STATE_ENTRY_BYTES"
    elif name.endswith(".pth"):
        constant = "MAX_PARAMETER_ENTRY_BYTES"
    else:
        constant = "MAX_TEXT_ENTRY_BYTES"
    return constant, globals()[constant]


def _source_of(path: str | pathlib.Path | io.BufferedIOBase) -> str:
    return os.fspath(path) if isinstance(path, (str, pathlib.Path)) else repr(path)


class ModelArchive:
    """An open model zip whose directory has been checked (:meth:`open`): plain and known entry names, no duplicate,
    at most :data:`MAX_ENTRIES` entries, each declared size under its cap (:func:`entry_cap`). Every read is capped
    too and names the zip and the entry in its errors.

    :param archive: the open zip
    :param source: the zip's path, for error messages
    """

    def __init__(self, archive: zipfile.ZipFile, source: str) -> None:
        self.zip = archive
        self.source = source
        self.entries: dict[str, zipfile.ZipInfo] = {}
        infos = archive.infolist()
        if len(infos) > MAX_ENTRIES:
            raise CorruptModelFileError(f"{source}: {len(infos)} entries, more than a model zip has ({MAX_ENTRIES})")
        for info in infos:
            name = info.filename
            if name not in (DATA_ENTRY, RNG_STATE_ENTRY, *TEXT_ENTRIES) and not _TENSOR_ENTRY_NAME.fullmatch(name):
                raise CorruptModelFileError(
                    f"{source}: entry '{name}' is not an entry of a model zip (data, <name>.pth, {RNG_STATE_ENTRY}, "
                    f"{', '.join(TEXT_ENTRIES)}); names with a folder, '..' or an absolute path are never read")
            if name in self.entries:
                raise CorruptModelFileError(f"{source}: entry '{name}' appears twice")
            constant, cap = entry_cap(name)
            if info.file_size > cap:
                raise CorruptModelFileError(
                    f"{source}: entry '{name}' declares {info.file_size} bytes uncompressed, more than {constant} = "
                    f"{cap}; for a model of your own, raise sb3_cbear.common.serialization.{constant}")
            self.entries[name] = info

    @classmethod
    @contextlib.contextmanager
    def open(cls, load_path: str | pathlib.Path | io.BufferedIOBase) -> Iterator[ModelArchive]:
        """Open and check a model zip (a path, with SB3's ``.zip`` suffix rule, or a binary file).

        :raises FileNotFoundError: no such file
        :raises CorruptModelFileError: not a readable model zip
        """
        from stable_baselines3.common.save_util import open_path

        source = _source_of(load_path)
        try:
            file = open_path(load_path, "r", verbose=0, suffix="zip")
        except FileNotFoundError:
            raise
        except OSError as exc:
            raise CorruptModelFileError(f"{source}: cannot be opened ({exc})") from exc
        try:
            try:
                archive = zipfile.ZipFile(file)
            except Exception as exc:  # noqa: BLE001 - BadZipFile, but also OSError/EOFError on truncated input
                raise CorruptModelFileError(
                    f"{source}: entry '<zip directory>': not a valid zip file ({type(exc).__name__}: {exc})") from exc
            with archive:
                yield cls(archive, source)
        finally:
            if isinstance(load_path, (str, pathlib.Path)):
                file.close()

    @contextlib.contextmanager
    def reading(self, entry: str) -> Iterator[None]:
        """Turn whatever reading ``entry`` raises (zlib, json, torch ...) into a :class:`CorruptModelFileError` naming
        the zip and the entry."""
        try:
            yield
        except (CorruptModelFileError, UnsafeModelFileError):
            raise
        except Exception as exc:  # noqa: BLE001 - errors on corrupt bytes come in many types
            raise CorruptModelFileError(
                f"{self.source}: entry '{entry}' cannot be read ({type(exc).__name__}: {exc})") from exc

    def read(self, name: str) -> bytes:
        """The bytes of entry ``name``, read in chunks and refused as soon as they pass its cap."""
        constant, cap = entry_cap(name)
        chunks, total = [], 0
        with self.reading(name), self.zip.open(self.entries[name]) as handle:
            while chunk := handle.read(_CHUNK_BYTES):
                total += len(chunk)
                if total > cap:
                    raise CorruptModelFileError(
                        f"{self.source}: entry '{name}' inflates past {constant} = {cap} bytes (its header declares "
                        f"{self.entries[name].file_size})")
                chunks.append(chunk)
        return b"".join(chunks)

    def print_system_info(self) -> None:
        """Print ``system_info.txt``, when there is one."""
        if "system_info.txt" in self.entries:
            print("== SAVED MODEL SYSTEM INFO ==")
            print(self.read("system_info.txt").decode(errors="replace"))

    def data(self, algorithm: type[OfflineAlgorithm] | None, custom_objects: dict[str, Any] | None,
             trust_pickle: bool) -> dict[str, Any]:
        """The ``data`` entry, decoded by :func:`json_to_data_safe`."""
        if DATA_ENTRY not in self.entries:
            raise CorruptModelFileError(f"{self.source}: entry 'data' is missing; expected an SB3 model zip")
        raw = self.read(DATA_ENTRY)
        with self.reading(DATA_ENTRY):
            text = raw.decode()
        return json_to_data_safe(text, self.source, custom_objects, trust_pickle, algorithm=algorithm)

    def rng_state(self) -> dict[str, Any]:
        """The RNG states of ``rng_state.json`` (see :func:`set_rng_state`)."""
        if RNG_STATE_ENTRY not in self.entries:
            raise CorruptModelFileError(
                f"{self.source}: entry '{RNG_STATE_ENTRY}' is missing: restore_rng_state=True has no state to restore")
        raw = self.read(RNG_STATE_ENTRY)
        with self.reading(RNG_STATE_ENTRY):
            state = json.loads(raw.decode())
        if not isinstance(state, dict):
            raise CorruptModelFileError(f"{self.source}: entry '{RNG_STATE_ENTRY}' is not a JSON object")
        return state

    def check_tensor_entries(self, state_dicts: Collection[str], exact: bool = True, what: str = "this") -> None:
        """The ``.pth`` entries must be ``<name>.pth`` for the state dicts in ``state_dicts`` (all of them when
        ``exact``), and ``pytorch_variables.pth`` (required when ``exact``): an extra or a missing one is refused by
        name before any is read.

        :param state_dicts: the model's state-dict names (``_get_torch_save_params()[0]``)
        :param exact: every one must be there
        :param what: the model, for messages ("a CBEAR")
        """
        expected = {f"{name}.pth" for name in state_dicts} | {VARIABLES_ENTRY}
        present = {name for name in self.entries if name.endswith(".pth")}
        listing = ", ".join(sorted(expected))
        extra, missing = sorted(present - expected), sorted(expected - present) if exact else []
        if extra:
            raise CorruptModelFileError(
                f"{self.source}: entry '{extra[0]}' is not a tensor file of {what} model ({listing})")
        if missing:
            raise CorruptModelFileError(
                f"{self.source}: entry '{missing[0]}' is missing ({what} model zip holds {listing})")

    def tensors(self, name: str, device: th.device) -> Any:
        """Entry ``name`` through ``torch.load(weights_only=True)``, once it is known to be torch's zip format with
        every record stored: a compressed record (or the legacy format) would make torch allocate what the file
        declares rather than what the entry holds."""
        raw = self.read(name)
        with self.reading(name):
            if not raw.startswith(b"PK\x03\x04"):  # what torch.load itself tests to tell the formats apart
                raise CorruptModelFileError(
                    f"{self.source}: entry '{name}' is not in torch's zip format (torch.save since torch 1.6); the "
                    "legacy format is refused: it allocates every storage at the size its pickle declares")
            with zipfile.ZipFile(io.BytesIO(raw)) as records:
                for record in records.infolist():
                    if record.compress_type != zipfile.ZIP_STORED or record.file_size > len(raw):
                        raise CorruptModelFileError(
                            f"{self.source}: entry '{name}', record '{record.filename}' is compressed; torch.save "
                            "stores every record, and a compressed one could inflate far past the entry's size")
            return th.load(io.BytesIO(raw), map_location=device, weights_only=True)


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
    parameters: Collection[str] | None = None,
    exact: bool = True,
) -> ModelZip:
    """SB3's ``save_util.load_from_zip_file`` with the checks of this module, without building a model (so the
    ``data`` keys are not checked against an algorithm: :func:`load_model` does that).

    :param load_data: read ``data`` and ``rng_state.json`` too
    :param parameters: the state-dict names the zip must hold (see :meth:`ModelArchive.check_tensor_entries`); None
        reads every ``.pth`` entry
    :param exact: with ``parameters``: every one must be there
    :return: ``(data, params, pytorch_variables, rng_state)``
    """
    from stable_baselines3.common.utils import get_device

    device = get_device(device)
    with ModelArchive.open(load_path) as archive:
        if print_system_info:
            archive.print_system_info()
        data = archive.data(None, custom_objects, trust_pickle) if load_data else None
        rng_state = archive.rng_state() if load_data and RNG_STATE_ENTRY in archive.entries else None
        if parameters is not None:
            archive.check_tensor_entries(parameters, exact=exact)
        names = [name for name in archive.entries if name.endswith(".pth") and name != VARIABLES_ENTRY]
        params = {name[: -len(".pth")]: archive.tensors(name, device) for name in names}
        variables = archive.tensors(VARIABLES_ENTRY, device) if VARIABLES_ENTRY in archive.entries else None
    return ModelZip(data, params, variables, rng_state)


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
    """Restore what :func:`get_rng_state` returned (missing parts are left alone). torch, numpy and ``random`` each
    check the state's size and values, and refuse a wrong one."""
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


@contextlib.contextmanager
def _process_rng_untouched() -> Iterator[None]:
    """Whatever the block draws from or seeds, the process-wide generators (``random``, numpy's global, torch's CPU
    generator and the CUDA ones already initialized) end as they started."""
    python, numpy_state, torch_cpu = random.getstate(), np.random.get_state(), th.get_rng_state()
    cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None
    try:
        yield
    finally:
        random.setstate(python)
        np.random.set_state(numpy_state)
        th.set_rng_state(torch_cpu)
        if cuda is not None:
            th.cuda.set_rng_state_all(cuda)


# ---------------------------------------------------------------------------------------------- optimizer settings
def _optimizers(model: OfflineAlgorithm) -> dict[str, th.optim.Optimizer]:
    from stable_baselines3.common.save_util import recursive_getattr

    found = {name: recursive_getattr(model, name) for name in model._get_torch_save_params()[0]}
    return {name: obj for name, obj in found.items() if isinstance(obj, th.optim.Optimizer)}


@contextlib.contextmanager
def keep_optimizer_settings(model: OfflineAlgorithm) -> Iterator[None]:
    """Loading optimizer state dicts inside the block restores their state (Adam's moments and step counts), and
    keeps the settings the model built its optimizers with: ``lr`` (and our ``base_lr``, from which ``train`` scales
    the schedule), ``weight_decay``, ``betas`` ...

    ``Optimizer.load_state_dict`` restores the checkpoint's param groups whole, so a setting given at load
    (``learning_rate=...`` or in ``custom_objects``, ``actor_learning_rate``, CBEAR's ``actor_weight_decay``, BEAR's
    ``alpha_learning_rate``) would be lost for good. SB3 has the same intent for the rate: its ``train`` sets every
    ``lr`` from ``lr_schedule``. Here every optimizer the model saves (the policy's and BEAR's multiplier's) gets back
    the param-group settings of the model itself; an ``initial_lr`` (an LR scheduler's) left by the checkpoint follows
    the model's ``lr``. For settings nobody changed, the two are the same.

    :param model: the model whose optimizers are about to be loaded
    """
    kept = {name: [{key: value for key, value in group.items() if key != "params"} for group in optimizer.param_groups]
            for name, optimizer in _optimizers(model).items()}
    yield
    for name, optimizer in _optimizers(model).items():
        for group, settings in zip(optimizer.param_groups, kept.get(name, ()), strict=False):
            group.update(settings)
            if "initial_lr" in group and "initial_lr" not in settings:
                group["initial_lr"] = settings["lr"]


# ---------------------------------------------------------------------------------------------- saving
def _resolve_save_path(path: str | pathlib.Path) -> pathlib.Path:
    """SB3's path rules: add ``.zip`` when there is no suffix, create missing parent folders."""
    target = pathlib.Path(path)
    if target.suffix == "":
        target = pathlib.Path(f"{target}.zip")
    if target.is_dir():
        warnings.warn(f"Path '{target}' is a folder. Will save instead to {target}_2", stacklevel=2)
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
        state = get_rng_state()
        # the model's own torch stream (OfflineAlgorithm._own_rng), restored by every load
        state["model_torch"] = _b64(model.torch_rng_state().numpy().tobytes())
        archive.writestr(RNG_STATE_ENTRY, json.dumps(state))
    blob = buffer.getvalue()
    if isinstance(path, (str, pathlib.Path)):
        atomic_write_bytes(_resolve_save_path(path), blob)
    else:
        path.write(blob)


# ---------------------------------------------------------------------------------------------- loading
def _apply_load_arguments(cls: type, data: dict[str, Any], kwargs: dict[str, Any], source: str) -> None:
    """Check ``load``'s keyword arguments against the saved model, and write those the policy keeps into its
    ``policy_kwargs`` (``actor_learning_rate``; CBEAR's ``actor_weight_decay``, an attribute as well), so that the
    networks are built with them.

    :raises TypeError: a name that is not an attribute of ``cls`` (it would only set an attribute nothing reads)
    :raises ValueError: a :data:`FIXED_AT_BUILD` argument, or ``policy_kwargs``, that differs from the saved model's
    """
    accepted = saved_attribute_types(cls)
    checks = cls.argument_checks()
    for name, value in kwargs.items():
        if name not in accepted and name not in ("dataset", *POLICY_ARGUMENTS):
            raise TypeError(
                f"{cls.__name__}.load() got an unexpected keyword argument '{name}': not an attribute of "
                f"{cls.__name__} (load sets attributes such as learning_rate=... or dataset=...)")
        if name in checks:  # the constructor's rule, so that load cannot set what the constructor refuses
            checks[name](f"{cls.__name__}.load", name, value)
    saved_policy_kwargs = dict(data.get("policy_kwargs") or {})
    saved_policy_kwargs.pop("device", None)
    if "policy_kwargs" in kwargs and kwargs["policy_kwargs"] != saved_policy_kwargs:
        raise ValueError(
            f"policy_kwargs={kwargs['policy_kwargs']!r} given to {cls.__name__}.load, but the model in {source} was "
            f"saved with policy_kwargs={saved_policy_kwargs!r}: the networks are fixed by the weights in policy.pth")
    for name, why in FIXED_AT_BUILD.items():
        if name not in kwargs or (name == "normalize_observations" and not data.get("_obs_stats_fitted", True)):
            continue  # (statistics never fitted: the dataset given at load is normalized as asked)
        saved = saved_policy_kwargs.get(name) if name in POLICY_ARGUMENTS else data.get(name)
        if kwargs[name] != saved:
            raise ValueError(
                f"{name}={kwargs[name]!r} given to {cls.__name__}.load, but the model in {source} was saved with "
                f"{name}={saved!r}: {why}. Load it without {name}, or build a new model")
    for_policy = {name: value for name, value in kwargs.items()
                  if name in POLICY_ARGUMENTS or name in saved_policy_kwargs}
    for name in POLICY_ARGUMENTS:  # not attributes of the algorithm: only the policy keeps them
        kwargs.pop(name, None)
    if "policy_kwargs" in data or for_policy:
        data["policy_kwargs"] = {**saved_policy_kwargs, **for_policy}


def _check_saved_networks(model: OfflineAlgorithm, archive: ModelArchive) -> tuple[list[str], list[str]]:
    """Build the networks the saved settings describe on torch's ``meta`` device (shapes, no memory), before the real
    ones: refuse them if their weights need more bytes than ``policy.pth`` holds, and check the zip's tensor entries
    against the state dicts they have.

    Every weight of the policy comes from ``policy.pth``, so settings that need more cannot be this file's; without
    this check a few bytes of ``data`` (``net_arch: [100000, 100000]``, an observation space of 10⁹ dimensions) would
    allocate whatever they ask. Checking the entries here also refuses a missing or an extra one before the dataset
    given to ``load`` is read.

    :return: the names of the model's state dicts and tensors (``_get_torch_save_params``)
    """
    model._setup_lr_schedule()
    with archive.reading(DATA_ENTRY), th.device("meta"):
        model.policy = model.policy_class(  # type: ignore[call-arg]  # replaced by _setup_model
            model.observation_space, model.action_space, model.lr_schedule, **model._policy_arguments())
    state_dicts, variables = model._get_torch_save_params()
    archive.check_tensor_entries(state_dicts, what=f"a {type(model).__name__}")
    needed = sum(t.numel() * t.element_size() for t in model.policy.state_dict().values())
    if needed > archive.entries[POLICY_ENTRY].file_size:
        raise CorruptModelFileError(
            f"{archive.source}: entry 'data' describes networks of {needed} bytes, but entry '{POLICY_ENTRY}' holds "
            f"{archive.entries[POLICY_ENTRY].file_size} bytes: the saved settings do not fit the saved weights")
    return state_dicts, variables


def _refuse_non_finite_weights(policy_state: Any, source: str) -> None:
    """A policy whose saved weights hold NaN or infinite values acts NaN (or fails inside torch's distributions, an
    export's check, ...): refuse it at load, naming the tensor, instead of anywhere downstream.

    :param policy_state: the ``policy.pth`` state dict (its structure was checked: its tensors fit the policy)
    :raises CorruptModelFileError: naming the zip, the entry and the first such tensor
    """
    for name, tensor in (policy_state or {}).items():
        if isinstance(tensor, th.Tensor) and tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
            raise CorruptModelFileError(
                f"{source}: entry '{POLICY_ENTRY}', tensor '{name}' holds NaN or infinite values: the saved networks "
                "cannot act (was the model saved after its training diverged?)")


def _set_variables(model: OfflineAlgorithm, variables: Any, names: list[str], source: str) -> None:
    """Put ``pytorch_variables.pth``'s tensors in place: exactly the model's ``names`` (BEAR's ``log_alpha``), each of
    its shape (SB3 would set any attribute path the file names, to a tensor of any shape)."""
    from stable_baselines3.common.save_util import recursive_getattr, recursive_setattr

    if not isinstance(variables, dict) or set(variables) != set(names):
        got = sorted(variables) if isinstance(variables, dict) else type(variables).__name__
        raise CorruptModelFileError(f"{source}: entry '{VARIABLES_ENTRY}' holds {got}; expected the tensors {names}")
    for name in names:
        current = recursive_getattr(model, name)
        if not isinstance(variables[name], th.Tensor) or variables[name].shape != current.shape:
            raise CorruptModelFileError(
                f"{source}: entry '{VARIABLES_ENTRY}', tensor '{name}' is not a tensor of shape {tuple(current.shape)}")
        recursive_setattr(model, f"{name}.data", variables[name].data)


def load_model(
    cls: type[SelfOfflineAlgorithm],
    path: str | pathlib.Path | io.BufferedIOBase,
    env: GymEnv | None = None,
    device: th.device | str = "auto",
    custom_objects: dict[str, Any] | None = None,
    print_system_info: bool = False,
    force_reset: bool = True,
    trust_pickle: bool = False,
    restore_rng_state: bool = False,
    **kwargs: Any,
) -> SelfOfflineAlgorithm:
    """``OfflineAlgorithm.load`` (this function, as a classmethod): load a model zip without running code from it,
    with every entry, size, attribute and argument checked by the rules of this module (module docstring): pickled
    ``data`` entries go through an allow-list unpickler (or are dropped when unused) unless ``trust_pickle=True``.
    The steps and checks are those of ``BaseAlgorithm.load`` of SB3 2.9. Loading leaves the process-wide random
    generators as they were.

    :param cls: the algorithm loading the file
    :param path: the zip
    :param env: the env to attach (its spaces must equal the saved ones)
    :param device: where the model goes: "cpu", "cuda" or "auto"
    :param custom_objects: ``data`` entries to supply instead of the file's (not read; a constructor argument's value
        is checked by the constructor's rule)
    :param print_system_info: print the saved and current system info
    :param force_reset: as in SB3 (no effect offline)
    :param trust_pickle: unpickle every ``data`` entry with cloudpickle, as SB3 does: only for trusted files
    :param restore_rng_state: also set the torch/numpy/random generators to the states saved in the zip, so that
        a resumed ``learn(N, reset_num_timesteps=False)`` continues the saved run exactly (an explicit choice:
        without it, loading never changes them)
    :param kwargs: attributes to set before the model is built, e.g. ``dataset=...`` to continue training or
        ``learning_rate=...`` (every optimizer that follows it gets it); ``seed=...`` also seeds the process-wide
        generators, as SB3 does
    :raises TypeError: an argument that is not an attribute of the algorithm
    :raises ValueError: an argument fixed when the model is built (``n_critics`` ...) that differs from the saved
        model's; a file that cannot or must not be loaded: ``CorruptModelFileError``, ``UnsafeModelFileError``
        (both ``ValueError``, naming the zip and the entry)
    :return: the loaded model
    """
    from stable_baselines3.common.base_class import _convert_space, check_for_correct_spaces, get_system_info
    from stable_baselines3.common.utils import get_device

    from sb3_cbear.data import DatasetError

    if restore_rng_state and "seed" in kwargs:
        raise ValueError("pass seed=... or restore_rng_state=True, not both: each sets the process-wide generators")
    if print_system_info:
        print("== CURRENT SYSTEM INFO ==")
        get_system_info()
    cls.argument_checks()["device"](f"{cls.__name__}.load", "device", device)  # torch's own error names no argument
    device = get_device(device)
    with _process_rng_untouched(), ModelArchive.open(path) as archive:
        source = archive.source
        if print_system_info:
            archive.print_system_info()
        data = archive.data(cls, custom_objects, trust_pickle)
        for key in ("policy_class", "observation_space", "action_space"):
            if key not in data:
                raise CorruptModelFileError(f"{source}: entry 'data' has no '{key}'; cannot rebuild the model")
        _apply_load_arguments(cls, data, kwargs, source)
        try:
            for key in ("observation_space", "action_space"):
                data[key] = _convert_space(data[key])
        except Exception as exc:  # noqa: BLE001
            raise CorruptModelFileError(
                f"{source}: entry 'data': the saved spaces are not gymnasium spaces ({exc})") from exc
        if env is not None:
            env = cls._wrap_env(env, data.get("verbose", 0))
            check_for_correct_spaces(env, data["observation_space"], data["action_space"])  # ValueError naming both
            if force_reset:
                data["_last_obs"] = None
            data["n_envs"] = env.num_envs
        rng_state = archive.rng_state() if restore_rng_state else None
        saved_rng = archive.rng_state() if RNG_STATE_ENTRY in archive.entries else {}

        try:
            model = cls(  # type: ignore[call-arg]
                policy=data["policy_class"], env=env, device=device, _init_setup_model=False)
            model.__dict__.update(data)
            model.__dict__.update(kwargs)
            state_dicts, variable_names = _check_saved_networks(model, archive)
            # _setup_model would reseed the process's generators with the saved seed (SB3's set_random_seed).
            seed, model.seed = model.seed, None
            model._setup_model()
            model.seed = seed
            params = {name: archive.tensors(f"{name}.pth", device) for name in state_dicts}
            _refuse_non_finite_weights(params.get("policy"), source)
            variables = archive.tensors(VARIABLES_ENTRY, device)
            # A model saved before it ever saw a dataset holds identity statistics; a dataset given now has just been
            # fitted, and those statistics are the model's from now on (the buffer is built from the policy's).
            fitted_now = not data.get("_obs_stats_fitted", True) and model._obs_stats_fitted
            statistics = (model.policy.obs_mean.clone(), model.policy.obs_std.clone()) if fitted_now else None
            model.set_parameters(params, exact_match=True, device=device)
            if statistics is not None:
                model.policy.set_observation_statistics(*statistics)
            _set_variables(model, variables, variable_names, source)
        except (CorruptModelFileError, UnsafeModelFileError, DatasetError):
            raise  # a DatasetError is about the dataset given to load, and names it
        except Exception as exc:  # noqa: BLE001 - a fuzzed but readable zip can fail anywhere in the rebuild
            raise CorruptModelFileError(
                f"{source}: the saved data do not fit {cls.__name__} ({type(exc).__name__}: {exc})") from exc
    _refuse_settings_not_read(model, {**(custom_objects or {}), **kwargs}, source)
    _restore_generators(model, saved_rng, kwargs.get("seed"), rng_state, source)
    return model


def _refuse_settings_not_read(model: OfflineAlgorithm, given: Mapping[str, Any], source: str) -> None:
    """Refuse a setting given to ``load`` (or in ``custom_objects``) that the loaded model's parts do not read
    (CBEAR's ``entropy_weight`` on the ``"td3"`` backbone): the constructor refuses it, and at load it would only set
    an attribute nothing reads.

    :param model: the loaded model (an algorithm without parts has no ``settings_not_read``)
    :param given: the names and values given to ``load``
    :raises ValueError: naming the setting and the parts that would read it
    """
    unread = getattr(model, "settings_not_read", dict)()
    for name, value in given.items():
        if name in unread and value is not None:
            raise ValueError(
                f"{type(model).__name__}.load: {name}={_short_repr(value)} is a setting of {unread[name]}, which the "
                f"model in {source} does not use; leave it out (or None)")


def _restore_generators(model: OfflineAlgorithm, saved: dict[str, Any], seed: int | None,
                        process_state: dict[str, Any] | None, source: str) -> None:
    """The model's own torch stream goes on where it was saved (zips from before it existed: the process's state then,
    which was the model's when nothing else trained in between); ``seed`` restarts it (and seeds the process, as SB3
    does) instead; ``process_state`` (restore_rng_state=True) sets the process's generators too."""
    own = saved.get("model_torch", saved.get("torch"))
    if own is not None:
        model._torch_rng_state = _torch_state_from_b64(own, source)
    if seed is not None:
        model.set_random_seed(seed)
    if process_state is not None:
        set_rng_state(process_state, source)


def _torch_state_from_b64(text: Any, source: str) -> th.Tensor:
    """A torch CPU generator state saved by :func:`save_model`, checked by loading it into a scratch generator."""
    try:
        state = th.frombuffer(bytearray(base64.b64decode(text, validate=True)), dtype=th.uint8).clone()
        th.Generator().set_state(state)
    except Exception as exc:  # noqa: BLE001 - a corrupt entry can fail in many ways
        raise CorruptModelFileError(
            f"{source}: entry '{RNG_STATE_ENTRY}' holds no valid torch generator state ({exc})") from exc
    return state
