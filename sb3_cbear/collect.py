"""Behavior-policy training and recording of offline datasets (SB3 SAC).

``collect(env_id, policy="sac", ...)`` trains Stable-Baselines3 SAC (its defaults, ``MlpPolicy``) with
checkpoints and periodic evaluation, picks the "medium" checkpoint (the one whose evaluation return is
nearest 70% of the way from the random return to the best checkpoint's return, the paper's "60-80% of
expert", §5.1) and records transitions from it: actions sampled stochastically, and with probability
``epsilon`` a uniform random action instead. ``policy="random"`` records uniform random actions and
``policy=PATH.zip`` records a saved SB3 SAC model.

``dataset_kind`` picks what a SAC run's dataset is (D4RL's constructions): ``"medium"`` (the recording above),
``"expert"`` (the same recording from the best checkpoint), ``"medium-replay"`` (every transition SAC stored in its
replay buffer until the medium checkpoint, warm-up random actions included) or ``"medium-expert"`` (the medium
recording followed by an expert recording of the same size, the seam an episode end).

Rows are in episode order: ``terminals`` = terminated (no bootstrap), ``timeouts`` = truncated (bootstrap),
and the last row is always marked as a timeout. Provenance goes into the dataset's metadata; an "expert"
reference that is not above the random return (a SAC run too short to beat random play) is withheld, so that
no normalized score is computed from a reversed pair. Every input is checked before SAC trains
(:class:`CollectError`).
"""

from __future__ import annotations

import inspect
import os
import shlex
import sys
import tempfile
from dataclasses import dataclass
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from sb3_cbear import provenance

MEDIUM_FRACTION = 0.7  # "medium" = nearest 70% of the way from random to best (paper §5.1: 60-80% of expert)
MEDIUM_BAND = (0.6, 0.8)  # a checkpoint outside this band is not "medium": an episode mix is used instead
DATASET_KINDS = ("medium", "medium-replay", "medium-expert", "expert")
# The expert recordings (kind "expert", and the expert part of "medium-expert") are seeded apart from the medium one,
# as D4RL's expert set was collected apart from its medium set: their episodes start from other initial states and
# draw other epsilon-random actions. With ``recording seed + episode`` as each reset's seed, the offset keeps the two
# recordings' reset seeds apart for up to a million episodes.
EXPERT_RECORDING_SEED_OFFSET = 1_000_000


class CollectError(ValueError):
    """A bad input to :func:`collect` (unknown env, discrete actions, unusable policy file or output path).

    Raised before any training or recording starts; the command line reports it as a user error (one line,
    exit code 2), whereas any other exception out of :func:`collect` is a bug.
    """


def _command_line() -> str:
    prog = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "python"
    if prog == "__main__.py":  # python -m sb3_cbear
        prog = "python -m sb3_cbear"
    return " ".join([prog] + [shlex.quote(a) for a in sys.argv[1:]])


def make_box_env(env_id: str) -> gym.Env:
    """``gym.make(env_id)``, refusing unknown ids and non-continuous action spaces.

    :param env_id: a Gymnasium id
    :raises CollectError: no such id, or the action space is not a ``Box`` (SAC and the offline algorithms
        need continuous actions)
    """
    try:
        gym.spec(env_id)
    except Exception as e:  # gymnasium raises several kinds (NameNotFound, VersionNotFound, Error)
        raise CollectError(f"unknown environment id {env_id!r} ({e.__class__.__name__}); expected a Gymnasium id "
                           "such as Pendulum-v1 or Hopper-v5") from None
    env = gym.make(env_id)
    if not isinstance(env.action_space, gym.spaces.Box):
        env.close()
        raise CollectError(f"{env_id}: action space {env.action_space} is not a Box; only continuous actions "
                           "can be collected")
    return env


def _minari_id(out: str) -> str:
    """The Minari dataset id ``collect`` writes for ``out``: the namespace ``sb3cbear/`` is added when none is given."""
    return out if "/" in out else f"sb3cbear/{out}"


def _check_output(out: str, format: str) -> None:
    """Refuse an output that cannot be written, before hours of SAC training are spent.

    :param out: the HDF5 path (``format="d4rl"``) or the Minari dataset id (``format="minari"``)
    :param format: ``"d4rl"`` or ``"minari"``
    :raises CollectError: a malformed or existing Minari id (Minari never overwrites one); an HDF5 path that is
        a folder, below a file, or in a read-only folder
    """
    if format == "minari":
        from minari.dataset.minari_dataset import parse_dataset_id
        from minari.storage.datasets_root_dir import get_dataset_path

        dataset_id = _minari_id(out)
        try:
            parse_dataset_id(dataset_id)
        except ValueError as e:
            raise CollectError(str(e).strip().splitlines()[0]) from None
        if os.path.exists(get_dataset_path(dataset_id)):
            raise CollectError(f"a Minari dataset {dataset_id} already exists at {get_dataset_path(dataset_id)}; "
                               "Minari does not overwrite one: choose another name or version")
        return
    path = os.path.abspath(out)
    if os.path.isdir(path):
        raise CollectError(f"output {out} is a folder; expected an .hdf5 file path")
    parent = os.path.dirname(path)
    while not os.path.exists(parent):  # the folders that collect would create
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise CollectError(f"cannot write {out}: {parent} is a file, not a folder")
    target = path if os.path.exists(path) else parent
    if not os.access(target, os.W_OK):
        raise CollectError(f"cannot write {out}: {target} is not writable")


def random_return(env_id: str, n_episodes: int = 10, seed: int = 0) -> float:
    """Mean return of uniform random actions over ``n_episodes`` episodes."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for i in range(n_episodes):
        env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += float(r)
            done = term or trunc
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def _eval_return(model: Any, env_id: str, n_episodes: int, seed: int) -> float:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make(env_id))
    env.reset(seed=seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=n_episodes, deterministic=True)
    env.close()
    return float(mean)


@dataclass
class BehaviorRun:
    """Result of training the SAC behavior policy."""

    model: Any
    behavior_step: int
    behavior_eval_return: float
    expert_return: float
    expert_step: int
    checkpoints: list[tuple[int, float]]
    # set when no checkpoint lies within MEDIUM_BAND of the random-to-best range: an episode mix of the
    # nearest checkpoint above the target (``model``) and the nearest below (``low_model``), as the shared
    # MountainCarContinuous set was made
    low_model: Any = None
    low_step: int | None = None
    low_eval_return: float | None = None
    mix_probability: float | None = None  # probability that an episode is driven by ``model``
    expert_model: Any = None  # the best checkpoint (``load_expert=True``)
    # the first ``behavior_step`` transitions of SAC's replay buffer in the D4RL layout (``keep_replay=True``)
    replay: dict[str, np.ndarray] | None = None
    learning_starts: int | None = None  # SAC's warm-up: its first this many actions were uniform random


def train_sac_behavior(
    env_id: str,
    sac_steps: int,
    seed: int = 0,
    eval_interval: int | None = None,
    eval_episodes: int = 10,
    rand_return: float | None = None,
    progress_bar: bool = True,
    sac_kwargs: dict[str, Any] | None = None,
    workdir: str | None = None,
    medium_mix: bool = False,
    keep_replay: bool = False,
    load_expert: bool = False,
) -> BehaviorRun:
    """Train SAC for ``sac_steps`` env steps with checkpoints every ``eval_interval`` steps and return the
    "medium" checkpoint (evaluation return nearest 70% of the way from random to the best checkpoint).

    With ``medium_mix=True`` and no checkpoint within ``MEDIUM_BAND``, the run also carries the nearest
    checkpoint below the target and the per-episode probability of the one above that makes the expected
    evaluation return hit the target (an episode mix, as the shared MountainCarContinuous set was made).

    :param keep_replay: also return the replay buffer's transitions up to the medium checkpoint
        (:attr:`BehaviorRun.replay`, see :func:`replay_transitions`); the buffer is made large enough to hold
        every step of the run, which changes nothing for runs up to SB3's default size (one million steps)
    :param load_expert: also return the best checkpoint's model (:attr:`BehaviorRun.expert_model`)
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if sac_steps < 1:
        raise CollectError(f"sac_steps must be >= 1, got {sac_steps}")
    if eval_interval is None:
        eval_interval = max(1, sac_steps // 20)
    if rand_return is None:
        rand_return = random_return(env_id, seed=seed)
    if workdir is None:  # checkpoints in a temporary folder, removed once the chosen ones are loaded
        with tempfile.TemporaryDirectory(prefix="sb3_cbear_sac_") as tmp:
            return train_sac_behavior(
                env_id, sac_steps, seed=seed, eval_interval=eval_interval, eval_episodes=eval_episodes,
                rand_return=rand_return, progress_bar=progress_bar, sac_kwargs=sac_kwargs, workdir=tmp,
                medium_mix=medium_mix, keep_replay=keep_replay, load_expert=load_expert,
            )
    ckpt_dir = workdir
    checkpoints: list[tuple[int, float, str]] = []

    class _CheckpointEval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_interval == 0 or self.num_timesteps == sac_steps:
                ret = _eval_return(self.model, env_id, eval_episodes, seed + 10_000)
                path = os.path.join(ckpt_dir, f"sac_{self.num_timesteps}.zip")
                self.model.save(path)
                checkpoints.append((self.num_timesteps, ret, path))
                if self.verbose:
                    print(f"  SAC step {self.num_timesteps}: eval return {ret:.1f}")
            return True

    env = gym.make(env_id)
    kwargs = dict(sac_kwargs or {})
    if keep_replay:
        # a buffer smaller than the run would overwrite its first transitions, the start of the medium-replay data
        default_size = inspect.signature(SAC.__init__).parameters["buffer_size"].default
        kwargs["buffer_size"] = max(int(kwargs.get("buffer_size", default_size)), sac_steps)
    model = SAC("MlpPolicy", env, seed=seed, verbose=0, **kwargs)
    model.learn(total_timesteps=sac_steps, callback=_CheckpointEval(), progress_bar=progress_bar)
    env.close()

    best_index = max(range(len(checkpoints)), key=lambda i: checkpoints[i][1])  # the earliest of equal bests
    best_step, best_ret, best_path = checkpoints[best_index]
    hi, lo, p = choose_medium([(st, r) for st, r, _ in checkpoints], rand_return, medium_mix=medium_mix)
    run = BehaviorRun(
        model=SAC.load(checkpoints[hi][2], device="cpu"),
        behavior_step=int(checkpoints[hi][0]),
        behavior_eval_return=float(checkpoints[hi][1]),
        expert_return=float(best_ret),
        expert_step=int(best_step),
        checkpoints=[(int(st), float(r)) for st, r, _ in checkpoints],
    )
    if lo is not None:
        run.low_model = SAC.load(checkpoints[lo][2], device="cpu")
        run.low_step, run.low_eval_return, run.mix_probability = int(checkpoints[lo][0]), float(checkpoints[lo][1]), p
    if load_expert:
        run.expert_model = SAC.load(best_path, device="cpu")
    if keep_replay:
        run.replay = replay_transitions(model, run.behavior_step)
        run.learning_starts = int(model.learning_starts)
    return run


def replay_transitions(model: Any, rows: int) -> dict[str, np.ndarray]:
    """The first ``rows`` transitions an SB3 off-policy model (one env, Box actions) stored in its replay buffer, in
    the D4RL layout of :func:`record`: the rows in the order they were stepped, ``terminals`` = terminated,
    ``timeouts`` = truncated (the buffer's ``TimeLimit.truncated``), ``next_observations`` the true next
    observations (also at episode ends, where SB3 stores the terminal observation), actions in the env's units
    (the buffer holds them scaled to [-1, 1]). The last row is marked as a timeout unless it is terminal: the
    data stop there, cut mid-episode or not.

    :param model: a trained SB3 SAC (or another off-policy model) whose buffer has kept every row since the start
    :param rows: how many rows, from the first; at most the number of steps the model took
    :raises ValueError: a buffer that cannot give them (several envs, rows overwritten or never stored, timeouts
        not kept, next observations not stored apart)
    """
    buffer = model.replay_buffer
    stepped = int(model.num_timesteps)
    if buffer.n_envs != 1:
        raise ValueError(f"replay_transitions reads a one-env buffer, this one has {buffer.n_envs} envs")
    if stepped > buffer.buffer_size:
        raise ValueError(f"the replay buffer holds {buffer.buffer_size} rows, fewer than the {stepped} steps taken: "
                         "its first rows were overwritten")
    if not 1 <= rows <= stepped:
        raise ValueError(f"rows must be in [1, {stepped}] (the steps taken), got {rows}")
    if not buffer.handle_timeout_termination or buffer.optimize_memory_usage:
        raise ValueError("the replay buffer must keep timeouts (handle_timeout_termination=True) and next "
                         "observations apart (optimize_memory_usage=False)")
    timeouts = buffer.timeouts[:rows, 0].astype(bool)
    terminals = buffer.dones[:rows, 0].astype(bool) & ~timeouts  # SB3's done = terminated or truncated
    observations, next_observations = (np.asarray(a[:rows, 0], dtype=np.float32).reshape(rows, -1)
                                       for a in (buffer.observations, buffer.next_observations))
    actions = model.policy.unscale_action(buffer.actions[:rows, 0])  # the very actions the env was stepped with
    if not terminals[-1]:
        timeouts[-1] = True
    return {
        "observations": observations,
        "actions": np.asarray(actions, dtype=np.float32).reshape(rows, -1),
        "rewards": buffer.rewards[:rows, 0].astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
        "next_observations": next_observations,
    }


def choose_medium(
    checkpoints: list[tuple[int, float]], rand_return: float, medium_mix: bool = False
) -> tuple[int, int | None, float | None]:
    """Pick the "medium" behavior among ``(step, eval_return)`` checkpoints.

    :return: ``(index, None, None)``: the checkpoint whose return is nearest ``MEDIUM_FRACTION`` of the way from
        ``rand_return`` to the best (earliest on ties); with ``medium_mix`` and no checkpoint inside
        ``MEDIUM_BAND``: ``(index_above, index_below, p)``, the checkpoints nearest the target from above and
        below, and the per-episode probability ``p`` of the one above that puts the expected return on target.
    """
    best = max(r for _, r in checkpoints)
    target = rand_return + MEDIUM_FRACTION * (best - rand_return)
    idx = min(range(len(checkpoints)), key=lambda i: (abs(checkpoints[i][1] - target), checkpoints[i][0]))
    span = best - rand_return
    frac = (checkpoints[idx][1] - rand_return) / span if span > 0 else 1.0
    above = [i for i, (_, r) in enumerate(checkpoints) if r >= target]
    below = [i for i, (_, r) in enumerate(checkpoints) if r < target]
    if not (medium_mix and span > 0 and not MEDIUM_BAND[0] <= frac <= MEDIUM_BAND[1] and above and below):
        return idx, None, None
    # SAC often learns in one jump (Pendulum between ~3K and ~4K steps): no checkpoint is "medium".
    hi = min(above, key=lambda i: (checkpoints[i][1], checkpoints[i][0]))
    lo = max(below, key=lambda i: (checkpoints[i][1], -checkpoints[i][0]))
    p = (target - checkpoints[lo][1]) / (checkpoints[hi][1] - checkpoints[lo][1])
    return hi, lo, float(p)


def record(
    env_id: str,
    act: _Behavior,
    steps: int,
    epsilon: float = 0.1,
    seed: int = 0,
    progress_bar: bool = True,
) -> dict[str, np.ndarray]:
    """Record ``steps`` transitions. ``act(obs)`` gives the behavior action (None: uniform random); with
    probability ``epsilon`` a uniform random action is taken instead. ``act`` may also be an episode mix,
    a list of ``(probability, act)``: each episode is driven by one of them, drawn at its start."""
    if steps < 1:
        raise CollectError(f"steps must be >= 1, got {steps}")
    if not 0.0 <= epsilon <= 1.0:
        raise CollectError(f"epsilon must be in [0, 1], got {epsilon}")
    env = make_box_env(env_id)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    recorded = {  # the D4RL keys, in their order
        "observations": np.zeros((steps, obs_dim), dtype=np.float32),
        "actions": np.zeros((steps, act_dim), dtype=np.float32),
        "rewards": np.zeros(steps, dtype=np.float32),
        "terminals": np.zeros(steps, dtype=bool),
        "timeouts": np.zeros(steps, dtype=bool),
        "next_observations": np.zeros((steps, obs_dim), dtype=np.float32),
    }
    low, high = env.action_space.low, env.action_space.high

    bar = None
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc=f"recording {env_id}", unit="step")
    mix = act if isinstance(act, list) else None
    if mix is not None:
        probs = np.asarray([p for p, _ in mix], dtype=np.float64)
        if np.any(probs < 0) or not np.isclose(probs.sum(), 1.0):
            raise ValueError(f"episode-mix probabilities must be >= 0 and sum to 1, got {probs.tolist()}")

    def pick() -> Callable[[np.ndarray], np.ndarray] | None:
        return mix[int(rng.choice(len(mix), p=probs))][1] if mix is not None else act  # type: ignore[return-value]

    episode = 0
    current = pick()
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        if current is None or rng.random() < epsilon:
            action = env.action_space.sample()
        else:
            action = np.asarray(current(obs), dtype=np.float32).reshape(env.action_space.shape)
        action = np.clip(action, low, high)
        next_obs, reward, term, trunc, _ = env.step(action)
        for key, value in (("observations", obs), ("next_observations", next_obs), ("actions", action)):
            recorded[key][t] = np.asarray(value, dtype=np.float32).ravel()
        recorded["rewards"][t] = reward
        recorded["terminals"][t] = term
        recorded["timeouts"][t] = trunc and not term
        if term or trunc:
            episode += 1
            current = pick()
            obs, _ = env.reset(seed=seed + episode)
        else:
            obs = next_obs
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    env.close()
    if not recorded["terminals"][-1]:
        recorded["timeouts"][-1] = True  # the recording ends here: cut, bootstrap
    return recorded


def episode_returns(rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Returns of the episodes in row order (an episode ends at a terminal or timeout row)."""
    ends = np.flatnonzero(np.logical_or(terminals, timeouts))
    sums = np.add.reduceat(rewards.astype(np.float64), np.r_[0, ends[:-1] + 1]) if len(ends) else []
    return np.asarray(sums, dtype=np.float64)


def _withhold_reversed_references(metadata: dict[str, Any], verbose: int = 1) -> None:
    """Move an expert reference that is not above the random return out of ``expert_return``.

    A short SAC run (or a poor saved policy) can end below random play. With such a pair the normalized score
    ``100 * (R - random) / (expert - random)`` rises as the return R falls (a dataset "at 204%"), and whatever
    reads ``expert_return`` (``OfflineDataset.summary``, ``normalized_score``, the model's logs, Minari's
    ``ref_max_score``) would use it. So the value is kept as ``withheld_expert_return``, the reason as
    ``reference_returns_note``, and the dataset has no normalized score.

    :param metadata: the dataset's metadata, edited in place
    :param verbose: print the reason as a warning
    """
    expert, rand = metadata.get("expert_return"), float(metadata["random_return"])
    if expert is None or float(expert) > rand:  # NaN is withheld too: it compares False
        return
    expert = float(metadata.pop("expert_return"))
    metadata["withheld_expert_return"] = expert
    if metadata.get("policy") == "sac":
        source, hint = f"best SAC checkpoint, step {metadata.get('expert_step')}", "; more --sac-steps may get above it"
    else:
        source, hint = "evaluation return of the saved policy", ""
    note = (f"expert reference {expert:.6g} ({source}) is not above the random return {rand:.6g}, "
            "so no normalized score is defined")
    metadata["reference_returns_note"] = note
    if verbose:
        print(f"Warning: {note}; expert_return is not written{hint}")


def _save_minari(arrays: dict[str, np.ndarray], env_id: str, dataset_id: str, metadata: dict) -> str:
    """Write a local Minari dataset from episode buffers (no jax / DataCollector needed)."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    ends = np.flatnonzero(np.logical_or(arrays["terminals"], arrays["timeouts"]))
    buffers = []
    start = 0
    for i, end in enumerate(ends):
        sl = slice(start, end + 1)
        obs = np.concatenate([arrays["observations"][sl], arrays["next_observations"][end : end + 1]])
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=arrays["actions"][sl],
                rewards=list(arrays["rewards"][sl].astype(np.float64)),
                terminations=list(arrays["terminals"][sl]),
                truncations=list(arrays["timeouts"][sl]),
            )
        )
        start = end + 1
    # the policy, a kind other than medium, and the epsilon where one was applied (medium-replay applies none)
    settings = [str(metadata.get("policy"))]
    if metadata.get("dataset_kind", "medium") != "medium":
        settings.append(str(metadata["dataset_kind"]))
    if "epsilon" in metadata:
        settings.append(f"epsilon={metadata['epsilon']}")
    env = gym.make(env_id)
    desc = "; ".join(f"{k}={v}" for k, v in metadata.items() if not isinstance(v, np.ndarray))
    refs: dict[str, float] = {}
    if metadata.get("expert_return") is not None and metadata.get("random_return") is not None:
        # Minari's reference scores: both given, so Minari does not roll out policies to estimate them
        refs = dict(ref_min_score=float(metadata["random_return"]), ref_max_score=float(metadata["expert_return"]))
    minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=env,
        eval_env=env_id,
        algorithm_name=f"sb3-cbear collect ({', '.join(settings)})",
        author="sb3-cbear",
        author_email="sb3-cbear@example.invalid",
        code_permalink="https://github.com/sb3-cbear/sb3-cbear",
        description=desc,
        **refs,
    )
    env.close()
    return dataset_id


def _save_d4rl(arrays: dict[str, np.ndarray], out: str, metadata: dict) -> str:
    from sb3_cbear.data import OfflineDataset

    ds = OfflineDataset.from_arrays(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
        next_observations=arrays["next_observations"],
        metadata=metadata,
        source=out,
    )
    ds.save(out)
    return out


_Policy = Callable[[np.ndarray], np.ndarray]
# what :func:`record` acts with: None (uniform random), one policy, or an episode mix [(probability, policy), ...]
_Behavior = _Policy | None | list[tuple[float, _Policy]]


def _default_out(env_id: str, policy: str, format: str, dataset_kind: str = "medium") -> str:
    """The output of :func:`collect` when none is given: ``<env>-<policy>.hdf5`` (``<env>-<kind>.hdf5`` for a SAC
    run's kind other than medium), or a Minari id."""
    name = env_id.split("-")[0].lower()
    if format == "minari":
        return f"sb3cbear/{name}-{dataset_kind}-v0"
    if dataset_kind != "medium":
        return f"{name}-{dataset_kind}.hdf5"
    return f"{name}-{policy if policy in ('sac', 'random') else 'policy'}.hdf5"


def _sampler(model: Any) -> _Policy:
    """``model``'s stochastic action (the behavior samples its policy, as a data-collecting agent does)."""

    def act_fn(obs: np.ndarray) -> np.ndarray:
        a, _ = model.predict(obs, deterministic=False)  # stochastic sampling of the behavior
        return a

    return act_fn


def _sac_behavior(run: BehaviorRun, metadata: dict[str, Any], sac_steps: int, eval_episodes: int,
                  verbose: int) -> _Behavior:
    """The medium behavior of a trained SAC run (its medium checkpoint, or the episode mix), the run's metadata
    added (``behavior_*`` name the medium behavior, ``expert_*`` the best checkpoint)."""
    if run.mix_probability is not None:
        metadata.update(
            behavior="episode mix",
            mix_probability=run.mix_probability,
            mix_high_step=run.behavior_step,
            mix_high_eval_return=run.behavior_eval_return,
            mix_low_step=run.low_step,
            mix_low_eval_return=run.low_eval_return,
        )
    metadata.update(
        sac_steps=int(sac_steps),
        checkpoint_eval_episodes=int(eval_episodes),
        behavior_step=run.behavior_step,
        behavior_eval_return=run.behavior_eval_return
        if run.mix_probability is None
        else run.mix_probability * run.behavior_eval_return + (1 - run.mix_probability) * run.low_eval_return,
        expert_return=run.expert_return,
        expert_step=run.expert_step,
        checkpoint_steps=np.array([s for s, _ in run.checkpoints], dtype=np.int64),
        checkpoint_returns=np.array([r for _, r in run.checkpoints], dtype=np.float64),
    )
    if run.mix_probability is None:
        if verbose:
            print(
                f"Behavior: checkpoint at step {run.behavior_step} (eval return "
                f"{run.behavior_eval_return:.1f}); best {run.expert_return:.1f} at step {run.expert_step}"
            )
        return _sampler(run.model)
    if verbose:
        print(
            f"Behavior: no checkpoint within {MEDIUM_BAND[0]:.0%}-{MEDIUM_BAND[1]:.0%} of random->best; "
            "episode mix of "
            f"step {run.behavior_step} (eval {run.behavior_eval_return:.1f}, p={run.mix_probability:.2f}) and step "
            f"{run.low_step} (eval {run.low_eval_return:.1f}); best {run.expert_return:.1f} at step {run.expert_step}"
        )
    return [(run.mix_probability, _sampler(run.model)), (1.0 - run.mix_probability, _sampler(run.low_model))]


def _saved_behavior(policy: str, env_id: str, eval_episodes: int, seed: int, metadata: dict[str, Any]) -> _Policy:
    """The behavior of a saved SB3 SAC ``.zip``; its evaluated return stands for both behavior and expert."""
    from stable_baselines3 import SAC

    try:
        model = SAC.load(policy, device="cpu")
    except Exception as e:  # a zip of another kind, a corrupt file, another algorithm's model
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CollectError(f"cannot load {policy} as an SB3 SAC model: {first}") from None
    metadata["behavior_eval_return"] = _eval_return(model, env_id, eval_episodes, seed + 10_000)
    # the saved policy is the only reference we have: its return stands for "expert"
    metadata["expert_return"] = metadata["behavior_eval_return"]
    return _sampler(model)


def _add_dataset_returns(metadata: dict[str, Any], rets: np.ndarray, rand_ret: float, warn_band: bool) -> None:
    """The recorded episodes' mean return and count, and the behavior's normalized return where there is a reference;
    ``warn_band``: warn when a SAC checkpoint behavior lies outside the medium band."""
    metadata["dataset_episode_return_mean"] = float(np.mean(rets))
    metadata["dataset_episodes"] = int(len(rets))
    exp = metadata.get("expert_return")
    if exp is not None and np.isfinite(exp) and exp != rand_ret:
        frac = (metadata["behavior_eval_return"] - rand_ret) / (exp - rand_ret)
        metadata["normalized_behavior_return"] = frac
        if warn_band and not MEDIUM_BAND[0] <= frac <= MEDIUM_BAND[1] and "mix_probability" not in metadata:
            print(
                f"Warning: no checkpoint between 60% and 80% of the way from random to best (chosen: {100 * frac:.0f}%); "
                "denser checkpoints (--eval-interval) may find one, or --medium-mix records an episode mix"
            )


def _save(arrays: dict[str, np.ndarray], env_id: str, out: str, format: str, metadata: dict[str, Any]) -> str:
    """Write the dataset (HDF5 file or Minari dataset); returns where it went (a Minari id for ``format="minari"``)."""
    if format == "minari":
        dataset_id = _minari_id(out)
        _save_minari(arrays, env_id, dataset_id, metadata)
        return dataset_id
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    _save_d4rl(arrays, out, metadata)
    return out


def _expert_behavior(run: BehaviorRun, metadata: dict[str, Any], verbose: int) -> _Policy:
    """The best checkpoint of a SAC run as the behavior (dataset kind ``"expert"``): ``behavior_*`` name it."""
    metadata.update(behavior_step=run.expert_step, behavior_eval_return=run.expert_return)
    if verbose:
        print(f"Behavior: the best checkpoint, step {run.expert_step} (eval return {run.expert_return:.1f})")
    return _sampler(run.expert_model)


def _replay_rows(run: BehaviorRun, metadata: dict[str, Any], verbose: int) -> dict[str, np.ndarray]:
    """The rows of a medium-replay set: SAC's replay buffer until the medium checkpoint, its metadata added."""
    assert run.replay is not None, "train_sac_behavior(keep_replay=True) keeps the replay rows"
    # the buffer's actions are SAC's own (uniform random during the warm-up, then sampled from the learning policy):
    # no epsilon was applied
    metadata.pop("epsilon", None)
    rows = len(run.replay["rewards"])
    metadata.update(behavior="SAC replay buffer until the medium checkpoint", replay_rows=rows,
                    sac_learning_starts=run.learning_starts)
    if verbose:
        print(f"Medium-replay: the replay buffer's first {rows} transitions (SAC steps 1-{rows}; the first "
              f"{min(rows, run.learning_starts or 0)} actions uniform random, SAC's warm-up)")
    return run.replay


def _medium_then_expert(env_id: str, medium: _Behavior, expert: _Policy, steps: int, epsilon: float, seed: int,
                        progress_bar: bool, metadata: dict[str, Any]) -> dict[str, np.ndarray]:
    """The rows of a medium-expert set: ``steps`` transitions of the medium behavior, then ``steps`` of the expert
    one, joined by :meth:`OfflineDataset.concatenate` (each recording ends with an episode end, so the seam is one).

    :param medium: the medium behavior, recorded with ``seed``
    :param expert: the best checkpoint, recorded with ``seed + EXPERT_RECORDING_SEED_OFFSET``
    :param metadata: gains each part's row count, episode count and mean episode return, and the expert's seed
    """
    from sb3_cbear.data import OfflineDataset

    expert_seed = seed + EXPERT_RECORDING_SEED_OFFSET
    parts = []
    for part, behavior, recording_seed in (("medium", medium, seed), ("expert", expert, expert_seed)):
        arrays = record(env_id, behavior, steps, epsilon=epsilon, seed=recording_seed, progress_bar=progress_bar)
        returns = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
        metadata.update({f"{part}_rows": steps, f"{part}_episodes": int(len(returns)),
                         f"{part}_episode_return_mean": float(np.mean(returns))})
        parts.append(OfflineDataset.from_arrays(**arrays, source=f"{part} recording"))
    metadata["expert_recording_seed"] = int(expert_seed)
    return OfflineDataset.concatenate(parts).arrays()


def check_dataset_kind(dataset_kind: str, policy: str, medium_mix: bool) -> None:
    """Refuse a dataset kind that the other inputs cannot make (before SAC trains).

    :param dataset_kind: one of :data:`DATASET_KINDS`
    :param policy: the behavior policy (``"sac"``, ``"random"`` or a saved model's path)
    :param medium_mix: whether an episode mix may stand for the medium checkpoint
    :raises CollectError: an unknown kind, a kind other than medium without ``policy="sac"``, or ``medium_mix``
        with a kind that records no medium behavior
    """
    if dataset_kind not in DATASET_KINDS:
        raise CollectError(f"dataset kind must be one of {', '.join(DATASET_KINDS)}; got {dataset_kind!r}")
    if dataset_kind != "medium" and policy != "sac":
        raise CollectError(f"dataset kind {dataset_kind} is made from a SAC training run: it needs policy 'sac', "
                           f"got {policy!r}")
    if medium_mix and dataset_kind in ("medium-replay", "expert"):
        why = ("a replay buffer has one cut-off step, a single checkpoint's" if dataset_kind == "medium-replay"
               else "the expert set records the best checkpoint alone")
        raise CollectError(f"the medium episode mix does not apply to dataset kind {dataset_kind}: {why}")


def collect(
    env_id: str,
    policy: str = "sac",
    steps: int = 100_000,
    epsilon: float = 0.1,
    out: str | None = None,
    format: str = "d4rl",
    seed: int = 0,
    sac_steps: int = 20_000,
    progress_bar: bool = True,
    eval_interval: int | None = None,
    eval_episodes: int = 10,
    medium_mix: bool = False,
    verbose: int = 1,
    dataset_kind: str = "medium",
) -> dict[str, Any]:
    """Train (or load) a behavior policy and record an offline dataset.

    :param env_id: Gymnasium id (continuous actions).
    :param policy: ``"sac"`` (train SB3 SAC and record its medium checkpoint), ``"random"`` or a path to a
        saved SB3 SAC ``.zip``.
    :param steps: number of transitions to record (of each part of a medium-expert set; not used by
        medium-replay, whose rows are the replay buffer's).
    :param epsilon: probability of a uniform random action at each step (not used by medium-replay).
    :param out: output file (``format="d4rl"``: HDF5) or Minari dataset id (``format="minari"``,
        e.g. ``"pendulum/medium-v0"``; the namespace ``sb3cbear/`` is added when no ``/`` is given).
    :param format: ``"d4rl"`` or ``"minari"``.
    :param seed: seed of SAC training, of recording and of the random-return estimate (an expert recording
        uses ``seed + EXPERT_RECORDING_SEED_OFFSET``).
    :param sac_steps: env steps of SAC training (``policy="sac"`` only).
    :param progress_bar: show progress bars.
    :param eval_interval: env steps between SAC checkpoints (default ``sac_steps // 20``).
    :param eval_episodes: evaluation episodes per SAC checkpoint (deterministic actions).
    :param medium_mix: when no checkpoint lies within 60-80% of the way from random to best (SAC learning
        in one jump), record an episode mix of the checkpoints just above and just below 70% instead
        (kinds medium and medium-expert).
    :param verbose: print progress lines.
    :param dataset_kind: what a SAC run's dataset is (D4RL's constructions; other kinds than ``"medium"`` need
        ``policy="sac"``): ``"medium"``, ``steps`` transitions recorded from the medium checkpoint;
        ``"expert"``, the same from the best checkpoint; ``"medium-replay"``, every transition SAC stored in its
        replay buffer until the medium checkpoint's step, in order, the warm-up's random actions included;
        ``"medium-expert"``, the medium recording then an expert recording of as many transitions.
    :return: the metadata dict written with the dataset, with ``out`` added.
    """
    if format not in ("d4rl", "minari"):
        raise CollectError(f"format must be 'd4rl' or 'minari', got {format!r}")
    check_dataset_kind(dataset_kind, policy, medium_mix)
    if out is None:
        out = _default_out(env_id, policy, format, dataset_kind)
    # every input is checked before SAC trains, so a bad one costs seconds, not the training run
    if steps < 1:
        raise CollectError(f"steps must be >= 1, got {steps}")
    if not 0.0 <= epsilon <= 1.0:  # NaN fails this too
        raise CollectError(f"epsilon must be in [0, 1], got {epsilon}")
    make_box_env(env_id).close()
    _check_output(out, format)
    if policy not in ("sac", "random") and not os.path.isfile(policy):
        # FileNotFoundError, as open() would raise: an OSError, which the command line also reports in one line
        raise FileNotFoundError(f"policy file not found: {policy} (use sac, random or a saved SB3 SAC .zip)")

    rand_ret = random_return(env_id, seed=seed)
    metadata: dict[str, Any] = dict(
        env_id=env_id,
        command=_command_line(),
        seed=int(seed),
        policy=str(policy),
        epsilon=float(epsilon),
        random_return=rand_ret,
        sb3_cbear_version=provenance.package_version(),
        date=provenance.utc_now(),
    )
    act: _Behavior
    run: BehaviorRun | None = None
    if policy == "random":
        act = None
        metadata["behavior_eval_return"] = rand_ret  # no expert reference: expert_return is left out
    elif policy == "sac":
        metadata["dataset_kind"] = dataset_kind
        if verbose:
            print(f"Training SAC on {env_id} for {sac_steps} env steps (random return {rand_ret:.1f})")
        run = train_sac_behavior(
            env_id,
            sac_steps,
            seed=seed,
            rand_return=rand_ret,
            progress_bar=progress_bar,
            eval_interval=eval_interval,
            eval_episodes=eval_episodes,
            medium_mix=medium_mix,
            keep_replay=dataset_kind == "medium-replay",
            load_expert=dataset_kind in ("expert", "medium-expert"),
        )
        act = _sac_behavior(run, metadata, sac_steps, eval_episodes, verbose and dataset_kind != "expert")
        if dataset_kind == "expert":
            act = _expert_behavior(run, metadata, verbose)
    else:
        act = _saved_behavior(policy, env_id, eval_episodes, seed, metadata)

    _withhold_reversed_references(metadata, verbose)
    if dataset_kind == "medium-replay":
        assert run is not None
        arrays = _replay_rows(run, metadata, verbose)
    elif dataset_kind == "medium-expert":
        assert run is not None
        if verbose and run.mix_probability is None and run.behavior_step == run.expert_step:
            print(f"Warning: the medium checkpoint (step {run.behavior_step}) is the best one: both parts are recorded "
                  "from one policy; a longer or denser SAC run (--sac-steps, --eval-interval) separates them")
        arrays = _medium_then_expert(env_id, act, _sampler(run.expert_model), steps, epsilon, seed, progress_bar,
                                     metadata)
    else:
        recording_seed = seed + EXPERT_RECORDING_SEED_OFFSET if dataset_kind == "expert" else seed
        if dataset_kind == "expert":
            metadata["expert_recording_seed"] = int(recording_seed)
        arrays = record(env_id, act, steps, epsilon=epsilon, seed=recording_seed, progress_bar=progress_bar)
    rets = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
    _add_dataset_returns(metadata, rets, rand_ret,
                         warn_band=policy == "sac" and dataset_kind != "expert" and bool(verbose))
    out = _save(arrays, env_id, out, format, metadata)
    if verbose:
        print(
            f"Wrote {out}: {len(arrays['rewards'])} transitions, {len(rets)} episodes, mean episode return "
            f"{metadata['dataset_episode_return_mean']:.1f}"
        )
    metadata["out"] = out
    return metadata
