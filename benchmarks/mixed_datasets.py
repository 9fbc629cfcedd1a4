"""Mixed-quality datasets, made by the package's own ``collect``: medium-replay and medium-expert (D4RL's constructions)
for HalfCheetah-v5, Hopper-v5 and Walker2d-v5.

The project's other datasets each come from one behavior policy; these hold good and bad actions side by side, the
case a classifier of actions inside the data is meant for. Each set is one ``python -m sb3_cbear collect`` run with the
settings of the project's medium sets: SAC for 120K (HalfCheetah), 210K (Hopper) or 240K (Walker2d) environment steps
with a checkpoint every 10K steps (10 evaluation episodes each), seed 0, and for medium-expert 100K transitions per part
with epsilon = 0.1. (The medium sets' own SAC seeds were not recorded, so these runs are new ones of the same settings,
not byte-for-byte the runs behind the medium files.)

- ``medium-replay``: every transition the SAC run stored in its replay buffer until the medium checkpoint (its warm-up
  random actions included);
- ``medium-expert``: 100K transitions from the medium checkpoint, then 100K from the best one, the seam an episode end.

Run::

    python -m benchmarks.mixed_datasets                                   # the six sets, into the cache folder
    python -m benchmarks.mixed_datasets --env Hopper-v5 --kind medium-replay --out DIR

A set is made on first use: a file already there with the same settings is kept, one with other settings is refused
(remove it, or choose another ``--out``). The files are large (tens of MB each) and never committed: the default
folder is ``$SB3_CBEAR_MIXED_DATASETS``, else ``sb3-cbear/mixed-datasets`` in the user's cache folder
(``$XDG_CACHE_HOME``, else ``~/.cache``). Each file's metadata holds the collect command that made it;
``python -m sb3_cbear info FILE`` shows its episode-return distribution.

Cost: one SAC run per set (the two kinds of an env each train the same seeded run). A Pendulum smoke run took about
30 ms of CPU per SAC step on one core of a 2-core machine, so expect roughly 1 hour per HalfCheetah run, 1.75 per
Hopper run and 2 per Walker2d run: about ten hours for all six (an estimate, not measured on these envs).

``--sac-steps``, ``--steps``, ``--eval-interval`` and ``--eval-episodes`` change the settings (a smoke run:
``--env Pendulum-v1 --sac-steps 2000 --steps 1000``); an env other than the three above needs ``--sac-steps``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from dataclasses import asdict, dataclass

KINDS = ("medium-replay", "medium-expert")
SAC_STEPS = {"HalfCheetah-v5": 120_000, "Hopper-v5": 210_000, "Walker2d-v5": 240_000}  # the medium sets' budgets
STEPS = 100_000  # transitions of each medium-expert part (medium-replay has the buffer's rows)
EPSILON = 0.1
EVAL_INTERVAL = 10_000  # SAC steps between checkpoints
EVAL_EPISODES = 10
SEED = 0
FOLDER_ENV = "SB3_CBEAR_MIXED_DATASETS"


@dataclass(frozen=True)
class Settings:
    """What one set is made with (the arguments of its collect command).

    :param env_id: the Gymnasium id
    :param kind: ``"medium-replay"`` or ``"medium-expert"``
    :param sac_steps: SAC's environment steps
    :param steps: transitions of each medium-expert part (not used by medium-replay)
    :param epsilon: probability of a uniform random action while recording (not used by medium-replay)
    :param eval_interval: SAC steps between checkpoints
    :param eval_episodes: evaluation episodes per checkpoint
    :param seed: collect's seed
    """

    env_id: str
    kind: str
    sac_steps: int
    steps: int = STEPS
    epsilon: float = EPSILON
    eval_interval: int = EVAL_INTERVAL
    eval_episodes: int = EVAL_EPISODES
    seed: int = SEED

    def command(self, out: str) -> list[str]:
        """The collect command line (after the interpreter) that makes this set at ``out``."""
        recording = [] if self.kind == "medium-replay" else ["--steps", str(self.steps), "--epsilon", str(self.epsilon)]
        return ["-m", "sb3_cbear", "collect", "--env", self.env_id, "--dataset-kind", self.kind,
                "--sac-steps", str(self.sac_steps), "--eval-interval", str(self.eval_interval),
                "--eval-episodes", str(self.eval_episodes), "--seed", str(self.seed), *recording,
                "--out", out, "--no-progress-bar"]

    def differences(self, metadata: dict) -> list[str]:
        """The settings a dataset's metadata records otherwise than these (empty: the file is this set)."""
        recorded = {"env_id": self.env_id, "dataset_kind": self.kind, "sac_steps": self.sac_steps, "seed": self.seed,
                    "checkpoint_eval_episodes": self.eval_episodes}
        if self.kind != "medium-replay":
            recorded.update(epsilon=self.epsilon, medium_rows=self.steps)
        wrong = [f"{key} {metadata.get(key)!r} (wanted {value!r})" for key, value in recorded.items()
                 if metadata.get(key) is None or type(value)(metadata[key]) != value]
        steps = metadata.get("checkpoint_steps")
        if steps is not None and len(steps) and int(steps[0]) != min(self.eval_interval, self.sac_steps):
            wrong.append(f"first checkpoint at step {int(steps[0])} (wanted {self.eval_interval})")
        return wrong


def default_folder() -> str:
    """``$SB3_CBEAR_MIXED_DATASETS``, else ``sb3-cbear/mixed-datasets`` in the user's cache folder."""
    if os.environ.get(FOLDER_ENV):
        return os.environ[FOLDER_ENV]
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(cache, "sb3-cbear", "mixed-datasets")


def file_name(settings: Settings) -> str:
    """``<env>-<kind>.hdf5``, as collect names it (``hopper-medium-replay.hdf5``)."""
    from sb3_cbear.hyperparams import env_key

    return f"{env_key(settings.env_id)}-{settings.kind}.hdf5"


def ensure(settings: Settings, folder: str | None = None) -> str:
    """The set's file in ``folder``, made by collect when it is not there yet.

    :param settings: what the set is made with
    :param folder: where it lives (default :func:`default_folder`)
    :return: the file's path
    :raises RuntimeError: the file exists with other settings, or collect failed
    """
    folder = folder or default_folder()
    path = os.path.join(folder, file_name(settings))
    if os.path.exists(path):
        from sb3_cbear.data import load_dataset

        wrong = settings.differences(load_dataset(path).metadata)
        if wrong:
            raise RuntimeError(f"{path} exists with other settings: {'; '.join(wrong)}; remove it or choose another "
                               "--out")
        print(f"kept {path} (made earlier with these settings)", flush=True)
        return path
    os.makedirs(folder, exist_ok=True)
    command = [sys.executable, *settings.command(path)]
    print("running: python " + " ".join(command[1:]), flush=True)
    done = subprocess.run(command, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"collect exited with {done.returncode} making {path}")
    return path


def show(path: str) -> None:
    """Print the set's rows and episodes and its episode-return distribution (as ``info`` does)."""
    from sb3_cbear.cli.info import return_distribution
    from sb3_cbear.data import load_dataset

    dataset = load_dataset(path)
    print(f"{path}: {len(dataset)} transitions, {len(dataset.episode_returns())} episodes")
    for line in return_distribution(dataset.episode_returns(), dataset.reference_returns()):
        print(line)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--env", nargs="+", default=list(SAC_STEPS),
                        help=f"Gymnasium ids (default: {' '.join(SAC_STEPS)})")
    parser.add_argument("--kind", nargs="+", choices=KINDS, default=list(KINDS),
                        help=f"dataset kinds (default: {' '.join(KINDS)})")
    parser.add_argument("--out", default=None, help=f"folder of the sets (default: ${FOLDER_ENV}, else "
                        "sb3-cbear/mixed-datasets in the user's cache folder)")
    parser.add_argument("--sac-steps", type=int, default=None,
                        help="SAC steps (default: " + ", ".join(f"{k} {v}" for k, v in SAC_STEPS.items()) + ")")
    parser.add_argument("--steps", type=int, default=STEPS,
                        help=f"transitions of each medium-expert part (default: {STEPS})")
    parser.add_argument("--eval-interval", type=int, default=EVAL_INTERVAL,
                        help=f"SAC steps between checkpoints (default: {EVAL_INTERVAL})")
    parser.add_argument("--eval-episodes", type=int, default=EVAL_EPISODES,
                        help=f"evaluation episodes per checkpoint (default: {EVAL_EPISODES})")
    parser.add_argument("--seed", type=int, default=SEED, help=f"collect's seed (default: {SEED})")
    args = parser.parse_args(argv)
    unknown = [env for env in args.env if env not in SAC_STEPS]
    if unknown and args.sac_steps is None:
        parser.error(f"no SAC budget for {', '.join(unknown)}: give --sac-steps")
    for env_id in args.env:
        for kind in args.kind:
            settings = Settings(env_id, kind, args.sac_steps or SAC_STEPS[env_id], steps=args.steps,
                                eval_interval=args.eval_interval, eval_episodes=args.eval_episodes, seed=args.seed)
            print(f"{env_id} {kind}: {asdict(settings)}", flush=True)
            try:
                path = ensure(settings, args.out)
            except RuntimeError as error:
                print(f"error: {error}", file=sys.stderr)
                return 1
            show(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
