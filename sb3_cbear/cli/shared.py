"""Helpers of several commands: the evaluation env, the dataset (``--dataset``, ``embedded``), its check against
``--env``, and the normalized score.
"""

from __future__ import annotations

import math
import os
import sys
from typing import Any

from sb3_cbear.cli.arguments import EMBEDDED, PROG, CLIError


def make_cli_env(env_id: str, seed: int | None = None) -> Any:
    """A monitored env; an unknown id or a non-continuous action space is refused (``CollectError``, the check
    ``collect`` makes too).

    :param env_id: a Gymnasium id
    :param seed: seed of the first reset and of the action space
    """
    from stable_baselines3.common.monitor import Monitor

    from sb3_cbear.collect import make_box_env

    env = Monitor(make_box_env(env_id))
    if seed is not None:
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return env


def resolve_dataset(spec: str) -> str:
    if spec == EMBEDDED:
        from sb3_cbear.assets import default_dataset_path

        return default_dataset_path()
    return spec


def load_cli_dataset(spec: str) -> Any:
    from sb3_cbear.data import load_dataset

    path = resolve_dataset(spec)
    looks_like_file = path.lower().endswith((".hdf5", ".h5", ".npz", ".pkl", ".pickle", ".zip"))
    if looks_like_file and not os.path.exists(path):  # anything else may be a Minari id
        raise FileNotFoundError(f"dataset not found: {path}")
    return load_dataset(path)


def dataset_metadata(dataset: Any) -> dict[str, Any]:
    md = getattr(dataset, "metadata", None)
    return dict(md) if isinstance(md, dict) else {}


def reference_problem(refs: tuple[float, float]) -> str | None:
    """Why a ``(random, expert)`` pair cannot define a normalized score, or None when it can.

    :param refs: the reference returns
    """
    low, high = float(refs[0]), float(refs[1])
    if not (math.isfinite(low) and math.isfinite(high)):
        return f"reference returns random {low:.6g}, expert {high:.6g} are not finite"
    if not high > low:  # reversed: the score would rise as the return falls
        return f"expert reference {high:.6g} is not above the random return {low:.6g}"
    return None


def normalized_or_none(mean_return: float, dataset: Any, env_id: str | None = None) -> float | None:
    """Normalized score of a return: the D4RL reference returns for the MuJoCo tasks, else the dataset's own
    ``random_return`` / ``expert_return`` metadata (see :func:`sb3_cbear.common.evaluation.normalized_score`).

    :param mean_return: the return to normalize
    :param dataset: the dataset whose references apply, or None for the D4RL table only
    :param env_id: the env the return was measured on
    :return: the score, or None when no references are known or they cannot define one (reversed, non-finite)
    """
    from sb3_cbear.common.evaluation import normalized_score, reference_returns_for

    refs = reference_returns_for(env_id, dataset)
    if refs is None or reference_problem(refs) is not None:
        return None
    score = normalized_score(mean_return, env_id=env_id, dataset=dataset)
    return None if score is None else float(score)


def env_mismatch(env_id: str, dataset: Any, spec: str, allow: bool) -> bool:
    """Compare ``--env`` with the ``env_id`` the dataset was recorded on.

    Equal spaces do not prove the same task (HalfCheetah-v5 and Walker2d-v5 both have 17 observations and 6
    actions): training would run, on the wrong hyperparameter file, and be scored with references of a
    task the data never saw.

    :param env_id: the env of the run
    :param dataset: the loaded dataset
    :param spec: the ``--dataset`` value, for the message
    :param allow: ``--allow-env-mismatch``: warn on stderr instead of refusing
    :return: True when the ids differ (and ``allow`` let it pass): the dataset's references must not be used
    """
    recorded = dataset_metadata(dataset).get("env_id")
    if not recorded or str(recorded) == env_id:
        return False
    text = f"--env {env_id} differs from the env_id {recorded} recorded in {resolve_dataset(spec)}"
    if not allow:
        raise CLIError(f"{text}; pass --allow-env-mismatch if you mean it")
    print(f"{PROG}: warning: {text} (--allow-env-mismatch): the dataset's reference returns are not used",
          file=sys.stderr)
    return True
