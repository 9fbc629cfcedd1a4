"""Per-environment hyperparameters (rl-zoo style YAML, one file per environment, one key per algorithm).

``load_hyperparams("Hopper-v5", "cbear")`` reads ``hyperparams/hopper.yml`` and returns its ``cbear``
mapping (a copy). A user file given with ``path=`` has the same layout: top-level keys ``cbear``, ``bear``,
``hybrid``. An environment without a file gets ``{}`` (the algorithm's own defaults, which are the papers').
"""

from __future__ import annotations

import os
import re
from typing import Any

from sb3_cbear import ALGORITHMS
from sb3_cbear.common.messages import short_repr
from sb3_cbear.yaml_reader import YAMLReadError, read_yaml_file

ALGOS = tuple(ALGORITHMS)  # the top-level keys of a file
HYPERPARAMS_DIR = os.path.dirname(os.path.abspath(__file__))


def env_key(env_id: str) -> str:
    """File stem for an env id: ``"HalfCheetah-v5"`` -> ``"halfcheetah"``, ``"ns/Pendulum-v1"`` -> ``"pendulum"``."""
    name = env_id.split("/")[-1].split(":")[-1]
    name = re.sub(r"-v\d+$", "", name)
    return re.sub(r"[^a-z0-9]", "", name.lower())


def hyperparams_path(env_id: str) -> str | None:
    """The packaged YAML file for ``env_id``, or None when there is none."""
    path = os.path.join(HYPERPARAMS_DIR, f"{env_key(env_id)}.yml")
    return path if os.path.isfile(path) else None


#: Packaged YAML files that are not an environment's hyperparameters (``train --optimize``'s search spaces).
NOT_ENV_FILES = ("search_spaces.yml",)


def available_envs() -> list[str]:
    """Stems of the packaged per-environment hyperparameter files."""
    return sorted(f[:-4] for f in os.listdir(HYPERPARAMS_DIR) if f.endswith(".yml") and f not in NOT_ENV_FILES)


def read_yaml(path: str, not_found: str, error: type[Exception] = ValueError) -> Any:
    """The YAML document of ``path`` (None when empty), read by the package's one strict reader
    (:func:`sb3_cbear.yaml_reader.read_yaml_file`: YAML 1.2 scalars, repeated keys refused, size caps).

    :param path: the hyperparameter or search-space file
    :param not_found: the FileNotFoundError's message when there is no such file
    :param error: raised with the reader's one-line message (file, line, problem) when the file is refused
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(not_found)
    try:
        return read_yaml_file(path)
    except YAMLReadError as e:
        raise error(str(e)) from None


def read_hyperparams_file(path: str) -> dict[str, Any]:
    """Read and check a hyperparameter YAML file.

    :raises FileNotFoundError: no such file.
    :raises ValueError: refused by the YAML reader, not a mapping, or an unknown top-level key.
    """
    data = read_yaml(path, f"hyperparameter file not found: {path}")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping with keys {', '.join(ALGOS)}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(ALGOS), key=str)  # key=str: YAML keys may be of mixed types (1, true, "x")
    if unknown:
        raise ValueError(f"{path}: unknown top-level key(s) {short_repr(unknown)}; expected some of {list(ALGOS)}")
    for algo, params in data.items():
        if params is None:
            data[algo] = {}
        elif not isinstance(params, dict):
            raise ValueError(f"{path}: '{algo}' must be a mapping of hyperparameters, got {type(params).__name__}")
    return data


def load_hyperparams(env_id: str, algo: str, path: str | None = None) -> dict[str, Any]:
    """Hyperparameters of ``algo`` for ``env_id``: from ``path`` when given, else the packaged file.

    :return: a new dict of constructor keyword arguments (empty when no file exists for the env, or the
        file has no entry for ``algo``).
    """
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {short_repr(algo)}; expected one of {list(ALGOS)}")
    if path is None:
        path = hyperparams_path(env_id)
        if path is None:
            return {}
    data = read_hyperparams_file(path)
    return dict(data.get(algo) or {})
