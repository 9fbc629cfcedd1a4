"""The callbacks of ``train``: periodic evaluation (with the normalized score and a history for the plot), the
OOD-rate monitor and gradient-step checkpoints.

The periodic evaluation is not the package's :class:`~sb3_cbear.common.callbacks.OfflineEvalCallback` (SB3's
``EvalCallback``), which would change what ``train`` writes: ``EvalCallback`` dumps a log row of its own at each
evaluation (no ``time/gradient_steps`` in it, and a second row on the ``--log-interval`` steps, where this one
leaves the dump to ``learn``), logs no ``eval/std_reward`` and keeps no standard deviation for the plot and
``results.json`` (it has the episode returns only with a ``log_path``, i.e. an extra ``evaluations.npz``), offers no
evaluation after ``learn`` (the one ``--eval-freq 0`` logs), and scores with the dataset's ``env_id`` even where
``--allow-env-mismatch`` let a dataset of another task in (whose reference returns must not be used).
"""

from __future__ import annotations

import os
from typing import Any

from sb3_cbear.cli.shared import normalized_or_none


def make_eval_callback(
    eval_env: Any, dataset: Any, env_id: str, eval_freq: int, n_episodes: int, history: list[dict], log_interval: int,
    member: bool = False,
) -> Any:
    """The evaluation of ``train``.

    :param member: the model is a seed trained together with others (``train --seeds``): each evaluation writes its
        own log row (gradient steps, evaluation and monitor values); the stacked run writes the member's training
        values to the same log in rows of their own (it has no model of this seed to dump them from here)
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class PeriodicEval(BaseCallback):
        """Evaluates every ``eval_freq`` gradient steps; logs ``eval/mean_reward``, ``eval/std_reward`` and
        ``eval/normalized_score`` through the model's logger and keeps a history for the plot."""

        def _on_step(self) -> bool:
            if eval_freq > 0 and self.n_calls % eval_freq == 0:
                self.evaluate()
            return True

        def evaluate(self, final: bool = False) -> None:
            """Evaluate, log and keep the result.

            :param final: the evaluation after ``learn``: its log row is always written (``learn`` dumps no more)
            """
            from sb3_cbear import evaluate_policy

            mean, std = evaluate_policy(self.model, eval_env, n_eval_episodes=n_episodes, deterministic=True)
            score = normalized_or_none(float(mean), dataset, env_id)
            self.logger.record("eval/mean_reward", float(mean))
            self.logger.record("eval/std_reward", float(std))
            if score is not None:
                self.logger.record("eval/normalized_score", score)
            history.append(
                {"step": int(self.model.num_timesteps), "mean_reward": float(mean), "std_reward": float(std),
                 "normalized_score": score}
            )
            if member:
                self.logger.record("time/gradient_steps", int(self.model.num_timesteps), exclude="tensorboard")
                self.logger.dump(step=self.model.num_timesteps)
            elif final or not (log_interval and self.model.num_timesteps % log_interval == 0):
                # a full log row now (gradient steps, train means, eval and monitor values); on log_interval
                # steps the learn loop dumps right after this callback, so nothing is done here
                self.model.dump_logs()

    return PeriodicEval()


def make_checkpoint_callback(save_freq: int, out_dir: str, verbose: int) -> Any:
    """SB3's CheckpointCallback, saving ``checkpoint_<gradient steps>.zip`` in the run folder every ``save_freq``
    gradient steps (offline, ``num_timesteps`` counts gradient steps and ``n_calls`` equals it)."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    class GradientStepCheckpoint(CheckpointCallback):
        def _checkpoint_path(self, checkpoint_type: str = "", extension: str = "") -> str:
            return os.path.join(self.save_path, f"{self.name_prefix}_{checkpoint_type}{self.num_timesteps}.{extension}")

    return GradientStepCheckpoint(save_freq, out_dir, name_prefix="checkpoint", verbose=min(verbose, 1))


def make_ood_callback(eval_freq: int) -> Any | None:
    """The package's OOD-rate monitor (``monitor/ood_rate``, paper Appendix B.3), when available."""
    try:
        from sb3_cbear.common.callbacks import OODRateCallback
    except ImportError:
        return None
    return OODRateCallback(probe_size=1024, eval_freq=eval_freq)
