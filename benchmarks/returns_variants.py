"""returns.py's variants: a cell's variant is the algorithm's own constructor keywords, ``"KEY=VALUE[,KEY=VALUE...]"``.

A variant such as ``backbone=td3,partners_in_batch=true,quality_weight=0`` names constructor arguments as the
constructor spells them, with YAML-like scalar values (``true`` / ``false``, ``null`` / ``none``, integers, floats
such as ``1e-3`` or ``inf``, else a string); a policy keyword is ``policy_kwargs.NAME=VALUE`` (e.g.
``policy_kwargs.test_action=mean``). Each key is checked against the algorithm's table of argument rules
(``algorithm_class(algo).argument_checks()``) and the whole variant against its constructor (built without networks),
so a removed or misspelled argument, a bad value or a setting the chosen parts do not read is refused before any cell
runs. ``"default"`` is the constructor's defaults plus the packaged YAML (what a user gets); ``YAML_OFF`` the
constructor's defaults alone. A CBEAR *variant* cell is the constructor's defaults plus the variant, never the YAML, so
a variant means the same on every dataset.

The rows already in ``returns.csv`` were written in the benchmark's former short keys (``lambda``, ``clone``, ...):
``returns_legacy.py`` reads them, and only them (a row is historical when it has no ``constructor_kwargs``, the
column every new row fills). benchmarks/returns.py re-exports every name.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Iterable
from typing import Any

from .returns_legacy import (
    BEFORE_PACKAGED_YAML,
    EQ7_EXACT,
    FORMER_BEAR_DEFAULTS,
    FORMER_CBEAR_DEFAULTS,
    FORMER_DEFAULTS,
    FORMER_PACKAGED_YAML,
    LEGACY_CBEAR_DEFAULT,
    LEGACY_COST_NEUTRAL_KEYS,
    LEGACY_PACKAGED_CBEAR_YAML,
    PRE_ISSUE13_SNAPSHOTS,
    YAML_OFF,
    legacy_in_todays_arguments,
    legacy_label,
    merge_variant,
)

__all__ = [
    "BEFORE_PACKAGED_YAML", "COST_NEUTRAL_KEYS", "EQ7_EXACT", "FORMER_BEAR_DEFAULTS", "FORMER_CBEAR_DEFAULTS",
    "FORMER_DEFAULTS", "FORMER_PACKAGED_YAML", "LEGACY_CBEAR_DEFAULT", "LEGACY_PACKAGED_CBEAR_YAML",
    "NOT_VARIANT_ARGUMENTS", "PACKAGED_CBEAR_YAML", "POLICY_PREFIX", "PRE_ISSUE13_SNAPSHOTS", "YAML_OFF",
    "calibration_entry", "calibration_variant", "canonical_variant", "cell_key", "check_variant", "constructor_kwargs",
    "finished_cell_keys", "format_value", "is_historical", "kwargs_json", "merge_variant", "parse_value",
    "row_variant",
    "todays_variant", "variant_key", "variant_kwargs", "variant_name",
]

# CBEAR's packaged per-env YAML where it is not empty, as a variant in canonical spelling
# (benchmarks/tests/test_benchmarks_returns.py checks it against sb3_cbear/hyperparams). On such a dataset, a variant
# cell whose settings are the YAML's is a "default" cell.
PACKAGED_CBEAR_YAML = {
    "halfcheetah": "backbone=td3,partners_in_batch=true,learning_rate=0.001,critic_max_grad_norm=null,"
                   "actor_max_grad_norm=null"}

POLICY_PREFIX = "policy_kwargs."
# Constructor arguments that are not a cell's variant: the cell sets them (seed, device, verbosity, no logs), and
# policy_kwargs is spelled key by key (POLICY_PREFIX)
NOT_VARIANT_ARGUMENTS = frozenset({"seed", "device", "verbose", "tensorboard_log", "policy_kwargs"})
# Arguments that change no operation of a train step, only its numbers (learning rates): no step cost of their own.
COST_NEUTRAL_KEYS = frozenset({"learning_rate", "actor_learning_rate"})


# ------------------------------------------------------------------------------------------------------------------
# today's vocabulary: constructor keywords
# ------------------------------------------------------------------------------------------------------------------
def parse_value(text: str) -> Any:
    """A YAML-like scalar: ``true`` / ``false``, ``null`` / ``none`` (any case), an integer, a float (``1e-3``,
    ``inf``), else the string itself."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("null", "none"):
        return None
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return text


def format_value(value: Any) -> str:
    """The inverse of :func:`parse_value` for the values a variant holds (a float keeps its point: ``0.0``)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def _algorithm(algo: str) -> type:
    from sb3_cbear import algorithm_class

    return algorithm_class(algo)


def _argument_checks(cls: type) -> dict[str, Any] | None:
    """The class's table of argument rules; None for an sb3_cbear snapshot older than the table (a worker of an old
    snapshot: its constructor checks the arguments itself)."""
    checks = getattr(cls, "argument_checks", None)
    return None if checks is None else checks()


def _policy_parameters(cls: type) -> set[str] | None:
    import inspect

    policy = getattr(cls, "policy_aliases", {}).get("MlpPolicy")
    if policy is None:
        return None
    return {name for klass in policy.__mro__ if "__init__" in vars(klass)
            for name in inspect.signature(klass.__init__).parameters} - {"self", "args", "kwargs"}


def _as_real(check: Any, value: Any) -> Any:
    """An integer given for a real-valued argument, as a float (``quality_weight=0`` is ``quality_weight=0.0``)."""
    types = getattr(check, "types", ())
    if (isinstance(value, numbers.Integral) and not isinstance(value, bool) and numbers.Real in types
            and numbers.Integral not in types):
        return float(value)
    return value


def variant_kwargs(algo: str, variant: str) -> dict[str, Any]:
    """``"backbone=td3,quality_weight=0"`` -> ``{"backbone": "td3", "quality_weight": 0.0}``; ``"default"`` and
    ``YAML_OFF`` -> ``{}``. Each key must be a constructor argument of ``algo``'s class (or ``policy_kwargs.NAME`` with
    NAME a parameter of its policy) and each value pass that argument's rule.

    :raises ValueError: ``unknown variant ...`` naming the key, or the rule a value breaks
    """
    if variant in ("default", YAML_OFF):
        return {}
    cls = _algorithm(algo)
    checks = _argument_checks(cls)
    policy_parameters = _policy_parameters(cls)
    kwargs: dict[str, Any] = {}
    for part in variant.split(","):
        key, sep, text = part.partition("=")
        key = key.strip()
        known = checks is None or (key in checks and key not in NOT_VARIANT_ARGUMENTS)
        if key.startswith(POLICY_PREFIX):
            known = policy_parameters is None or key[len(POLICY_PREFIX):] in policy_parameters
        if not sep or not key or not known:
            names = sorted(set(checks or ()) - NOT_VARIANT_ARGUMENTS)
            raise ValueError(
                f"unknown variant {variant!r} for {algo}: {part!r} is not KEY=VALUE with KEY a constructor argument of "
                f"{cls.__name__} ({', '.join(names)}) or {POLICY_PREFIX}NAME with NAME a parameter of its policy; or "
                f"the variant is 'default' or {YAML_OFF!r}")
        value = parse_value(text)
        if key.startswith(POLICY_PREFIX):
            kwargs.setdefault("policy_kwargs", {})[key[len(POLICY_PREFIX):]] = value
            continue
        if checks is not None:
            value = _as_real(checks[key], value)
            try:
                checks[key](cls.__name__, key, value)
            except (TypeError, ValueError) as error:
                raise ValueError(f"variant {variant!r} for {algo}: {error}") from None
        kwargs[key] = value
    return kwargs


def check_variant(algo: str, variant: str) -> dict[str, Any]:
    """:func:`variant_kwargs`, then the constructor itself on them (no networks built): a setting the chosen parts do
    not read, or a combination the constructor refuses, fails here rather than in a cell. :return: the keywords"""
    kwargs = variant_kwargs(algo, variant)
    if kwargs:
        cls = _algorithm(algo)
        try:
            cls("MlpPolicy", None, None, _init_setup_model=False, **kwargs)
        except (TypeError, ValueError) as error:
            raise ValueError(f"variant {variant!r} for {algo}: {error}") from None
    return kwargs


def _order(algo: str) -> list[str]:
    """Argument names in the order a variant names them: the algorithm's own first (CBEAR: its parts and their
    settings), then its base classes' (the classifier layer's, then the shared ones)."""
    cls = _algorithm(algo)
    names: list[str] = []
    for klass in cls.__mro__:
        names += [n for n in vars(klass).get("own_checks", {}) if n not in names]
    return names


def variant_name(algo: str, kwargs: dict[str, Any]) -> str:
    """The canonical variant of constructor keywords (``"default"`` for none): the arguments in :func:`_order`, policy
    keywords last, each value as :func:`format_value` writes it."""
    order = _order(algo)
    plain = sorted((k for k in kwargs if k != "policy_kwargs"), key=lambda k: (order.index(k) if k in order else 999, k))
    parts = [f"{k}={format_value(kwargs[k])}" for k in plain]
    parts += [f"{POLICY_PREFIX}{k}={format_value(v)}" for k, v in sorted((kwargs.get("policy_kwargs") or {}).items())]
    return ",".join(parts) or "default"


def canonical_variant(algo: str, variant: str) -> str:
    """The variant in canonical order and spelling (``quality_weight=0,backbone=td3`` ->
    ``backbone=td3,quality_weight=0.0``); ``"default"`` and ``YAML_OFF`` stay as they are."""
    if variant in ("default", YAML_OFF):
        return variant
    return variant_name(algo, variant_kwargs(algo, variant))


def constructor_kwargs(model: Any) -> dict[str, Any]:
    """The fully resolved constructor arguments of a built model: every name of its class's argument table, read from
    the model (the arguments the policy carries, ``n_critics`` and ``actor_learning_rate``, from its
    ``policy_kwargs``), ``policy_kwargs`` included; a value JSON cannot hold (a learning-rate schedule, an activation
    class) is left out, a torch device written as its name. An sb3_cbear older than the table: its constructors'
    named parameters instead."""
    import inspect

    cls = type(model)
    checks = _argument_checks(cls)
    if checks is not None:
        names = list(checks)
    else:
        names = [n for klass in reversed(cls.__mro__) if "__init__" in vars(klass)
                 for n in inspect.signature(klass.__init__).parameters
                 if n not in ("self", "policy", "env", "dataset", "args", "kwargs") and not n.startswith("_")]
    policy_kwargs = dict(getattr(model, "policy_kwargs", None) or {})
    out: dict[str, Any] = {}
    for name in dict.fromkeys(names):
        if hasattr(model, name):
            value = getattr(model, name)
        elif name in policy_kwargs:
            value = policy_kwargs[name]
        else:
            continue
        value = _jsonable(value)
        if value is not _SKIP:
            out[name] = value
    return out


_SKIP = object()


def _jsonable(value: Any) -> Any:
    """``value`` as JSON holds it (dicts and lists entry by entry, unholdable entries dropped), or ``_SKIP``."""
    if isinstance(value, dict):
        items = {str(k): _jsonable(v) for k, v in value.items()}
        return {k: v for k, v in items.items() if v is not _SKIP}
    if isinstance(value, list | tuple):
        items = [_jsonable(v) for v in value]
        return _SKIP if any(v is _SKIP for v in items) else items
    if type(value).__name__ == "device" and type(value).__module__.startswith("torch"):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return value  # json writes Infinity / NaN (Python reads them back)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return _SKIP


# ------------------------------------------------------------------------------------------------------------------
# the calibration entry a cell is timed by
# ------------------------------------------------------------------------------------------------------------------
def calibration_variant(algo: str, variant: str, dataset: str) -> str:
    """The variant whose calibration entry a cell uses: the packaged YAML's settings for a "default" CBEAR cell,
    without the arguments that cost nothing (``COST_NEUTRAL_KEYS``: the step with them is the step without them)."""
    if algo == "cbear" and variant == "default" and dataset in PACKAGED_CBEAR_YAML:
        variant = PACKAGED_CBEAR_YAML[dataset]
    if variant in ("default", YAML_OFF):
        return variant
    kept = {k: v for k, v in variant_kwargs(algo, variant).items() if k not in COST_NEUTRAL_KEYS}
    return variant_name(algo, kept)


def variant_key(algo: str, variant: str, dataset: str) -> str:
    """The calibration entry of a variant cell: ``cbear[backbone=td3]/halfcheetah``."""
    return f"{algo}[{variant}]/{dataset}"


def _costly_arguments(algo: str, variant: str) -> dict[str, Any] | None:
    """A calibration entry's variant (today's or, in an older entry, legacy) as today's arguments, without the
    cost-neutral ones; None where neither reads it."""
    try:
        kwargs = variant_kwargs(algo, variant)
    except ValueError:
        kept = ",".join(p for p in variant.split(",") if p.partition("=")[0] not in LEGACY_COST_NEUTRAL_KEYS)
        kwargs = legacy_in_todays_arguments(algo, kept or "default")
    return None if kwargs is None else {k: v for k, v in kwargs.items() if k not in COST_NEUTRAL_KEYS}


def calibration_entry(entries: Iterable[str], algo: str, variant: str, dataset: str) -> str | None:
    """The key of ``entries`` (``calibration_variants.json``'s) that times ``variant`` on ``dataset``: its own, else
    one whose variant, read in today's terms (an entry written in the legacy short keys too), is the same arguments;
    None when there is none (the cell is then timed as the algorithm's anchor, ``algo/dataset``)."""
    entries = list(entries)
    own = variant_key(algo, variant, dataset)
    if own in entries or variant in ("default", YAML_OFF):
        return own if own in entries else None
    wanted = _costly_arguments(algo, variant)
    head, tail = f"{algo}[", f"]/{dataset}"
    for key in entries:
        if wanted is not None and key.startswith(head) and key.endswith(tail):
            if _costly_arguments(algo, key[len(head):-len(tail)]) == wanted:
                return key
    return None


# ------------------------------------------------------------------------------------------------------------------
# rows: a cell's variant as the aggregate names it
# ------------------------------------------------------------------------------------------------------------------
def is_historical(row: dict[str, Any]) -> bool:
    """A row written before variants were constructor keywords: it has no ``constructor_kwargs`` (every new row of
    ours has them); its variant is then in the legacy short keys (``returns_legacy.py``)."""
    return not row.get("constructor_kwargs")


def _is_packaged_yaml(algo: str, dataset: str, kwargs: dict[str, Any] | None) -> bool:
    return (algo == "cbear" and dataset in PACKAGED_CBEAR_YAML and kwargs is not None
            and kwargs == variant_kwargs(algo, PACKAGED_CBEAR_YAML[dataset]))


def row_variant(row: dict[str, Any]) -> str:
    """A row's variant as the aggregate names it. A new row: its variant in canonical spelling, or "default" where it
    is the dataset's packaged CBEAR YAML. A historical row: its legacy label (``returns_legacy.legacy_label``: former
    defaults relabeled), or "default" where that translates into today's packaged YAML."""
    algo, ds = str(row.get("algo")), str(row.get("dataset"))
    if not is_historical(row):
        try:
            variant = canonical_variant(algo, str(row["variant"]))
        except ValueError:  # a cell of a snapshot whose constructor had other arguments: as it was launched
            return str(row["variant"])
        return "default" if _is_packaged_yaml(algo, ds, variant_kwargs(algo, variant)) else variant
    variant = legacy_label(row)
    if variant not in ("default", YAML_OFF) and _is_packaged_yaml(algo, ds, legacy_in_todays_arguments(algo, variant)):
        return "default"
    return variant


def todays_variant(row: dict[str, Any]) -> str | None:
    """A row's variant as a cell launched today would name it (:func:`canonical_variant`), a historical row's where its
    legacy label translates exactly; None where it does not (an option since removed)."""
    variant = row_variant(row)
    if variant in ("default", YAML_OFF):
        return variant
    if not is_historical(row):
        try:
            return canonical_variant(str(row.get("algo")), variant)
        except ValueError:
            return None
    kwargs = legacy_in_todays_arguments(str(row.get("algo")), variant)
    if kwargs is None:
        return None
    return variant_name(str(row.get("algo")), kwargs)


def cell_key(row: dict[str, Any]) -> tuple[str, str, str, int, float]:
    return (str(row["dataset"]), str(row["algo"]), row_variant(row), int(row["seed"]), round(float(row["budget_s"]), 3))


def finished_cell_keys(rows: Iterable[dict[str, Any]]) -> set[tuple]:
    """The keys of the finished cells of ``rows``: each under its aggregate name (:func:`cell_key`) and, where it has
    one, under the name a cell launched today gives the same arguments (:func:`todays_variant`), so a launch does not
    run again a historical cell it repeats (``quality_weight=0.0`` is the old ``lambda=0.0``)."""
    keys: set[tuple] = set()
    for r in rows:
        if r.get("final") != "1":
            continue
        key = cell_key(r)
        keys.add(key)
        today = todays_variant(r)
        if today is not None:
            keys.add((key[0], key[1], today, key[3], key[4]))
    return keys


def kwargs_json(kwargs: dict[str, Any]) -> str:
    """The ``constructor_kwargs`` column: sorted-key JSON."""
    return json.dumps(kwargs, sort_keys=True)

