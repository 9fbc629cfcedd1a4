"""Saved models: the checks before loading one, what its zip records (algorithm, env, dataset), and loading it as its
algorithm.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Any

from sb3_cbear import ALGORITHMS, algorithm_class
from sb3_cbear.cli.arguments import AUTO, PROG, CLIError, first_message_line


def saved_data(path: str) -> dict[str, Any]:
    """The JSON of a model zip's ``data`` entry, read through the package's capped archive reader (nothing is
    unpickled: the serialized values stay base64 strings); ``{}`` for a file that is not such a zip."""
    from sb3_cbear.common.serialization import ModelArchive

    try:
        with ModelArchive.open(path) as archive:
            data = json.loads(archive.read("data").decode("utf-8"))
    except (ValueError, KeyError, OSError):  # CorruptModelFileError is a ValueError
        return {}
    return data if isinstance(data, dict) else {}


def detect_algo(path: str) -> str | None:
    """The algorithm of a saved model, from the policy class recorded in the zip's ``data`` entry.

    Read through the package's capped archive reader (an uncapped ``zf.read("data")`` would inflate a zip bomb);
    any unreadable file gives no guess, and ``load`` then reports the error itself.
    """
    data = saved_data(path)
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    # sb3_cbear.<algo>.policies: the sub-package names the algorithm
    parts = module.split(".")
    if len(parts) >= 2 and parts[0] == "sb3_cbear" and parts[1] in ALGORITHMS:
        return parts[1]
    return None


def check_model_file(path: str) -> None:
    import zipfile

    if not os.path.isfile(path):
        raise FileNotFoundError(f"model not found: {path}")
    if not zipfile.is_zipfile(path):
        raise CLIError(f"{path} is not a saved model (.zip)")


def load_cli_model(path: str, algo: str, env: Any, device: str) -> tuple[Any, str]:
    """Load a saved model as ``algo``, or (``auto``) as the algorithm its zip names, else as each in turn.

    :return: the model and its algorithm's name
    """
    order = [algo] if algo != AUTO else []
    if not order:
        guess = detect_algo(path)
        # the zip names its policy's sub-package: try only that one; otherwise try each class
        order = [guess] if guess else ["hybrid", "cbear", "bear"]
    errors = []
    for name in order:
        try:
            return algorithm_class(name).load(path, env=env, device=device), name
        except Exception as e:  # wrong class: try the next one
            errors.append(f"{name}: {first_message_line(e)}")
    raise CLIError(f"cannot load {path} as {'/'.join(order)} ({'; '.join(errors)[:300]})")


def trained_env(model_path: str) -> str | None:
    """The env a saved model was trained on: the one ``train`` recorded in the zip, else the ``env`` of
    ``results.json`` next to it (a model saved before the zip recorded it); None when neither says."""
    recorded = saved_data(model_path).get("train_env_id")
    if isinstance(recorded, str) and recorded:
        return recorded
    results = os.path.join(os.path.dirname(os.path.abspath(model_path)), "results.json")
    try:
        with open(results, encoding="utf-8") as f:
            env = json.load(f)["env"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return env if isinstance(env, str) and env else None


def recorded_env(model_path: str) -> str:
    """The env of a saved model (see :func:`trained_env`).

    :raises CLIError: neither the zip nor a ``results.json`` next to it says
    """
    env = trained_env(model_path)
    if env is None:
        raise CLIError("cannot tell the environment of this model (the zip records none and no results.json is next "
                       "to it): pass --env ID")
    return env


def model_env_mismatch(env_id: str, model_path: str, allow: bool) -> bool:
    """Compare ``--env`` with the env the model was trained on (:func:`trained_env`).

    Equal spaces do not prove the same task (a HalfCheetah-v5 policy runs on Walker2d-v5: both have 17 observations
    and 6 actions), and its returns there mean nothing.

    :param env_id: the ``--env`` value
    :param model_path: the model zip
    :param allow: ``--allow-env-mismatch``: warn on stderr instead of refusing
    :return: True when they differ (and ``allow`` let it pass); False when they agree or the model records no env
    :raises CLIError: they differ and ``allow`` is False
    """
    recorded = trained_env(model_path)
    if recorded is None or recorded == env_id:
        return False
    text = f"--env {env_id} differs from the env {recorded} the model {model_path} was trained on"
    if not allow:
        raise CLIError(f"{text}; pass --allow-env-mismatch if you mean it")
    print(f"{PROG}: warning: {text} (--allow-env-mismatch)", file=sys.stderr)
    return True
