"""Hyperparameters from the file and from ``-params key:value`` (rl-zoo's spelling): parsing, the check of the keys
against the algorithm's constructor, and building the model with errors traced back to the file or flag.
"""

from __future__ import annotations

import re
from typing import Any, Sequence

from sb3_cbear.cli.arguments import PARAMS_FLAG, CLIError, first_message_line
from sb3_cbear.common.messages import short_repr, shorten

# set by the command line, so a hyperparameter file may not set them (the constructor would get them twice)
_COMMAND_LINE_KEYS = {"policy": "fixed to MlpPolicy", "env": "--env", "dataset": "--dataset", "seed": "--seed"}


def check_hyperparam_keys(algo: str, algo_cls: type, hyperparams: dict[str, Any], source: str | None) -> None:
    """Refuse hyperparameter keys the algorithm's constructor does not take, naming the file (or ``-params``),
    the key and the nearest valid name. The values are checked by the constructor itself (see :func:`build_cli_model`).

    :param algo: the file's section (``cbear``, ``bear``, ``hybrid``)
    :param algo_cls: the algorithm class
    :param hyperparams: the section's mapping
    :param source: the YAML file the mapping came from, or :data:`PARAMS_FLAG` for the command line's overrides
    """
    import difflib
    import inspect

    from sb3_cbear.common.offline_algorithm import OfflineAlgorithm

    known: set[str] = set()
    for klass in algo_cls.__mro__:  # keyword arguments travel up the chain to OfflineAlgorithm, not beyond
        if issubclass(klass, OfflineAlgorithm) and "__init__" in vars(klass):
            params = inspect.signature(klass.__init__).parameters.values()
            known |= {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    known = {k for k in known if not k.startswith("_") and k not in _COMMAND_LINE_KEYS and k != "self"}
    where = f"{source}: key {algo}." if source != PARAMS_FLAG else f"{PARAMS_FLAG}: key "
    for key in hyperparams:
        shown = shorten(str(key))  # a key is the user's text too, and may be any length
        if key in _COMMAND_LINE_KEYS:
            place = "a hyperparameter file" if source != PARAMS_FLAG else PARAMS_FLAG
            raise CLIError(f"{where}{shown} is set on the command line ({_COMMAND_LINE_KEYS[key]}), not in {place}")
        if key not in known:
            near = difflib.get_close_matches(shown, sorted(known), n=1)
            hint = f"; did you mean {near[0]}?" if near else ""
            raise CLIError(f"{where}{shown} is not an argument of {algo_cls.__name__}{hint}")


def parse_params(items: Sequence[str] | None) -> dict[str, Any]:
    """``-params key:value ...`` (rl-zoo's spelling) as a mapping; each value is read by the package's one YAML
    reader (:func:`sb3_cbear.yaml_reader.load_yaml_value`), with the YAML 1.2 core schema's types, as in the
    hyperparameter files: ``3`` an int, ``1e-3`` a float, ``true`` a bool, ``[64, 64]`` a list,
    ``{net_arch: [64]}`` a mapping, ``null`` None; ``yes`` and ``1:30`` stay strings.

    :param items: the ``key:value`` strings
    :raises CLIError: an item without a colon or key, a key given twice, a value the reader refuses (not YAML,
        too long, a repeated key inside it, an alias bomb)
    """
    from sb3_cbear.yaml_reader import YAMLReadError, load_yaml_value

    params: dict[str, Any] = {}
    for item in items or ():
        key, colon, text = item.partition(":")
        key = key.strip()
        if not colon or not key:
            raise CLIError(f"{PARAMS_FLAG}: expected key:value, got {short_repr(item)}")
        if key in params:
            raise CLIError(f"{PARAMS_FLAG}: key {shorten(key)} is given twice")
        try:
            params[key] = load_yaml_value(text, f"{PARAMS_FLAG}: key {shorten(key)}")
        except YAMLReadError as e:
            raise CLIError(first_message_line(e)) from None
    return params


def build_cli_model(algo: str, algo_cls: type, env: Any, dataset: Any, seed: int, kwargs: dict[str, Any],
                 hyperparams: dict[str, Any], source: str | None, overrides: dict[str, Any] | None = None) -> Any:
    """Construct the model; a refused argument becomes a user error naming where it came from.

    The constructors check every argument first thing and raise ValueError / TypeError naming it
    (``CBEAR: batch_size must be an integer >= 1, got 'abc'``). Such an error is traced back to the
    hyperparameter file and key, or to ``--device`` / ``--verbose``; one that names none of them is not the
    user's and goes on as an internal error.

    :param algo: ``cbear``, ``bear`` or ``hybrid``
    :param algo_cls: its class
    :param env: the evaluation env the model is built on
    :param dataset: the loaded dataset
    :param seed: ``--seed``
    :param kwargs: the constructor's keyword arguments (hyperparameters plus command-line settings)
    :param hyperparams: the part of ``kwargs`` read from ``source``
    :param source: the hyperparameter file
    :param overrides: the part of ``kwargs`` given with ``-params`` (named first: they replace the file's values)
    """
    from sb3_cbear.data import DatasetError

    try:
        return algo_cls("MlpPolicy", env, dataset=dataset, seed=seed, **kwargs)
    except DatasetError:
        raise  # names the file and the key already
    except (TypeError, ValueError) as e:
        message = first_message_line(e)

        def names(key: str) -> bool:
            return re.search(rf"\b{re.escape(key)}\b", message) is not None

        key = next((k for k in overrides or {} if names(k)), None)
        if key is not None:
            raise CLIError(f"{PARAMS_FLAG}: key {key}: {message}") from e
        key = next((k for k in hyperparams if names(k)), None)
        if key is not None:
            raise CLIError(f"{source}: key {algo}.{key}: {message}") from e
        flags = (("device", "--device"), ("verbose", "--verbose"))
        flag = next((f for k, f in flags if k in kwargs and names(k)), None)
        if flag is not None:
            raise CLIError(f"{flag}: {message}") from e
        raise
