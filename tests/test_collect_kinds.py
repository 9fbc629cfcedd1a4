"""collect's dataset kinds (medium-replay, expert, medium-expert) and info's episode-return distribution.

SAC is kept tiny (a few hundred steps, one evaluation episode per checkpoint); where only the assembling of the rows is
under test, a fake SAC run with constant policies stands in for training.
"""

import os

import gymnasium as gym
import numpy as np
import pytest

import sb3_cbear.collect as collect_module
from sb3_cbear.collect import EXPERT_RECORDING_SEED_OFFSET, BehaviorRun, collect, record
from sb3_cbear.data import OfflineDataset, load_dataset
from tests.cli_helpers import one_line, run_main

WALK_ID = "SB3CbearTestWalk-v0"
WALK_LIMIT = 30  # its time limit
PENDULUM_LEN = 200


class _Walk(gym.Env):
    """A point on a line moved by half the action: the episode terminates once it is more than 2 from the origin,
    else the time limit cuts it, so that a short random run has both terminal and timeout rows. +1 per step."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)  # not [-1, 1]: SAC's buffer holds scaled actions

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x += 0.5 * float(action[0])
        return np.array([self.x], np.float32), 1.0, abs(self.x) > 2.0, False, {}


if WALK_ID not in gym.registry:
    gym.register(WALK_ID, entry_point=_Walk, max_episode_steps=WALK_LIMIT)


class _Constant:
    """A stand-in for a SAC checkpoint: always the same action."""

    def __init__(self, value):
        self.value = value

    def predict(self, obs, deterministic=False):
        return np.full(1, self.value, dtype=np.float32), None


def _fake_run(**overrides):
    """A SAC run without training: medium checkpoint (step 10) pushes +1, the best one (step 20) pushes -1."""
    fields = dict(model=_Constant(1.0), behavior_step=10, behavior_eval_return=-700.0, expert_return=-200.0,
                  expert_step=20, checkpoints=[(10, -700.0), (20, -200.0)], expert_model=_Constant(-1.0))
    fields.update(overrides)
    return BehaviorRun(**fields)


@pytest.fixture
def fake_sac(monkeypatch):
    """``train_sac_behavior`` replaced by :func:`_fake_run`; the keyword arguments of each call are recorded."""
    calls = []

    def train(*args, **kwargs):
        calls.append(kwargs)
        return _fake_run()

    monkeypatch.setattr(collect_module, "random_return", lambda *a, **k: -1200.0)
    monkeypatch.setattr(collect_module, "train_sac_behavior", train)
    return calls


def _episode_ends_are_right(ds):
    """Every episode ends with a terminal or a timeout (never both), the last row included, and inside an episode
    each row's next observation is the next row's observation."""
    ends = ds.terminals | ds.timeouts
    assert ends[-1]
    assert not (ds.terminals & ds.timeouts).any()
    inside = ~ends[:-1]
    np.testing.assert_array_equal(ds.next_observations[:-1][inside], ds.observations[1:][inside])


# ----------------------------------------------------------------------------------------------- medium-replay
def test_medium_replay_is_the_sac_buffer_until_the_medium_checkpoint(tmp_path, monkeypatch):
    from stable_baselines3 import SAC

    trained = []
    learn = SAC.learn

    def learn_and_keep(self, *args, **kwargs):
        trained.append(self)
        return learn(self, *args, **kwargs)

    monkeypatch.setattr(SAC, "learn", learn_and_keep)
    # the second checkpoint (step 160) is "medium", whatever the returns: rows 160 to 240 are left out
    monkeypatch.setattr(collect_module, "choose_medium", lambda ckpts, rand, medium_mix=False: (1, None, None))
    out = str(tmp_path / "walk-medium-replay.hdf5")
    md = collect(WALK_ID, dataset_kind="medium-replay", sac_steps=240, eval_interval=80, eval_episodes=1, out=out,
                 seed=1, progress_bar=False, verbose=0)
    ds = load_dataset(out)
    (model,) = trained
    buffer, rows = model.replay_buffer, 160
    assert model.num_timesteps == 240 and buffer.pos == 240  # the buffer held the whole run
    assert len(ds) == rows

    np.testing.assert_array_equal(ds.observations, buffer.observations[:rows, 0])
    np.testing.assert_array_equal(ds.next_observations, buffer.next_observations[:rows, 0])
    np.testing.assert_array_equal(ds.rewards, buffer.rewards[:rows, 0])
    # the buffer holds actions scaled to [-1, 1]; the data, the env's own (here [-2, 2])
    np.testing.assert_allclose(ds.actions, 2.0 * buffer.actions[:rows, 0], rtol=0, atol=1e-6)
    assert np.abs(ds.actions).max() > 1.0
    timeouts, dones = buffer.timeouts[:rows, 0].astype(bool), buffer.dones[:rows, 0].astype(bool)
    np.testing.assert_array_equal(ds.terminals, dones & ~timeouts)
    np.testing.assert_array_equal(ds.timeouts[:-1], timeouts[:-1])
    # the warm-up's uniform random actions are in the data, as in D4RL's medium-replay
    assert md["sac_learning_starts"] == model.learning_starts == 100

    _episode_ends_are_right(ds)
    assert ds.terminals.any() and ds.timeouts[:-1].any()  # this env has both ends
    lengths, ends = ds.episode_lengths(), np.flatnonzero(ds.terminals | ds.timeouts)
    assert lengths.max() <= WALK_LIMIT
    for end, length in zip(ends[:-1], lengths[:-1], strict=True):  # the last episode is cut where the medium checkpoint was
        if ds.timeouts[end]:
            assert length == WALK_LIMIT  # a timeout inside the data is the time limit's
        else:
            assert abs(ds.next_observations[end, 0]) > 2.0  # the terminal observation, not the next reset's
    if not buffer.dones[rows - 1, 0]:
        assert ds.timeouts[-1]  # cut mid-episode: a timeout (bootstrap)

    meta = ds.metadata
    assert meta["dataset_kind"] == "medium-replay"
    assert int(meta["behavior_step"]) == int(meta["replay_rows"]) == rows
    assert "epsilon" not in meta  # no epsilon-random actions were added to SAC's own
    assert list(meta["checkpoint_steps"]) == [80, 160, 240]


def test_keep_replay_makes_the_buffer_hold_the_whole_run():
    from sb3_cbear.collect import train_sac_behavior

    run = train_sac_behavior(WALK_ID, 120, eval_interval=60, eval_episodes=1, rand_return=0.0, progress_bar=False,
                             sac_kwargs={"buffer_size": 50}, keep_replay=True)
    assert run.replay is not None and len(run.replay["rewards"]) == run.behavior_step


def test_replay_transitions_refuses_an_overwritten_buffer():
    from stable_baselines3 import SAC

    from sb3_cbear.collect import replay_transitions

    model = SAC("MlpPolicy", gym.make(WALK_ID), buffer_size=50, seed=0)
    model.learn(60)  # all warm-up: no gradient step
    with pytest.raises(ValueError, match="overwritten"):
        replay_transitions(model, 40)
    model = SAC("MlpPolicy", gym.make(WALK_ID), seed=0)
    model.learn(40)
    with pytest.raises(ValueError, match="rows"):
        replay_transitions(model, 41)
    assert len(replay_transitions(model, 40)["rewards"]) == 40


# ------------------------------------------------------------------------------------- expert and medium-expert
def test_medium_expert_is_medium_then_expert(tmp_path, fake_sac):
    steps, seed = 250, 4
    paths = {}
    for kind in ("medium", "expert", "medium-expert"):
        paths[kind] = str(tmp_path / f"{kind}.hdf5")
        collect("Pendulum-v1", dataset_kind=kind, steps=steps, epsilon=0.1, out=paths[kind], seed=seed,
                progress_bar=False, verbose=0)
    assert [c["load_expert"] for c in fake_sac] == [False, True, True]
    medium, expert, mixed = (load_dataset(paths[k]) for k in ("medium", "expert", "medium-expert"))
    assert len(mixed) == 2 * steps
    for key, column in mixed.arrays().items():
        np.testing.assert_array_equal(column[:steps], medium.arrays()[key], err_msg=key)
        np.testing.assert_array_equal(column[steps:], expert.arrays()[key], err_msg=key)
    # the medium checkpoint pushes +1 and the best -1: away from the epsilon-random steps, each half is its own
    assert np.mean(mixed.actions[:steps] == 1.0) > 0.8 and np.mean(mixed.actions[steps:] == -1.0) > 0.8
    assert mixed.timeouts[steps - 1]  # the seam is an episode end (250 is not a multiple of Pendulum's 200)
    _episode_ends_are_right(mixed)
    # the expert half is recorded apart from the medium one: other initial states
    assert not np.array_equal(mixed.observations[steps], mixed.observations[0])
    np.testing.assert_array_equal(
        expert.observations, record("Pendulum-v1", lambda o: np.array([-1.0]), steps, epsilon=0.1,
                                    seed=seed + EXPERT_RECORDING_SEED_OFFSET, progress_bar=False)["observations"])

    meta = mixed.metadata
    assert meta["dataset_kind"] == "medium-expert"
    assert (int(meta["behavior_step"]), float(meta["behavior_eval_return"])) == (10, -700.0)  # the medium checkpoint
    assert (int(meta["expert_step"]), float(meta["expert_return"])) == (20, -200.0)  # the best one
    assert float(meta["random_return"]) == -1200.0
    assert int(meta["medium_rows"]) == int(meta["expert_rows"]) == steps
    assert int(meta["expert_recording_seed"]) == seed + EXPERT_RECORDING_SEED_OFFSET
    assert int(meta["medium_episodes"]) + int(meta["expert_episodes"]) == len(mixed.episode_returns())
    expert_meta = expert.metadata
    assert (int(expert_meta["behavior_step"]), float(expert_meta["behavior_eval_return"])) == (20, -200.0)
    assert float(expert_meta["normalized_behavior_return"]) == pytest.approx(1.0)


def test_medium_expert_from_a_tiny_sac_run(tmp_path):
    out = str(tmp_path / "pendulum-medium-expert.hdf5")
    md = collect("Pendulum-v1", dataset_kind="medium-expert", steps=250, sac_steps=160, eval_interval=80,
                 eval_episodes=1, out=out, progress_bar=False, verbose=0)
    ds = load_dataset(out)
    assert len(ds) == 500 and ds.timeouts[249] and ds.timeouts[-1]
    _episode_ends_are_right(ds)
    checkpoints = dict(zip(md["checkpoint_steps"].tolist(), md["checkpoint_returns"].tolist(), strict=True))
    assert checkpoints[int(ds.metadata["behavior_step"])] == pytest.approx(float(ds.metadata["behavior_eval_return"]))
    assert float(ds.metadata["expert_return"]) == max(checkpoints.values())
    assert checkpoints[int(ds.metadata["expert_step"])] == max(checkpoints.values())


def test_medium_expert_with_an_episode_mix_as_medium(tmp_path, monkeypatch):
    run = _fake_run(low_model=_Constant(0.5), low_step=5, low_eval_return=-900.0, mix_probability=0.5)
    monkeypatch.setattr(collect_module, "random_return", lambda *a, **k: -1200.0)
    monkeypatch.setattr(collect_module, "train_sac_behavior", lambda *a, **k: run)
    out = str(tmp_path / "mix-expert.hdf5")
    collect("Pendulum-v1", dataset_kind="medium-expert", steps=4 * PENDULUM_LEN, epsilon=0.0, out=out, medium_mix=True,
            progress_bar=False, verbose=0)
    ds = load_dataset(out)
    medium_actions = ds.actions[: 4 * PENDULUM_LEN].reshape(4, PENDULUM_LEN)
    assert np.all(medium_actions == medium_actions[:, :1]) and set(medium_actions[:, 0]) <= {1.0, 0.5}
    assert np.all(ds.actions[4 * PENDULUM_LEN :] == -1.0)
    assert ds.metadata["behavior"] == "episode mix" and int(ds.metadata["mix_low_step"]) == 5


def test_medium_replay_as_a_minari_dataset(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    pytest.importorskip("PIL")
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rows = record("Pendulum-v1", None, 300, seed=0, progress_bar=False)  # stands for the replay buffer's rows
    run = _fake_run(replay=rows, learning_starts=100, behavior_step=300)
    monkeypatch.setattr(collect_module, "random_return", lambda *a, **k: -1200.0)
    monkeypatch.setattr(collect_module, "train_sac_behavior", lambda *a, **k: run)
    md = collect("Pendulum-v1", dataset_kind="medium-replay", out="pendulum-replay-test-v0", format="minari",
                 progress_bar=False, verbose=0)
    ds = minari.load_dataset(md["out"])
    assert ds.total_steps == 300 and md["out"] == "sb3cbear/pendulum-replay-test-v0"
    algorithm = ds.storage.metadata["algorithm_name"]
    assert "medium-replay" in algorithm and "epsilon" not in algorithm


def test_default_out_names_the_kind(tmp_path, monkeypatch, fake_sac, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(["collect", "--dataset-kind", "expert", "--steps", "50", "--no-progress-bar"], capsys)
    assert code == 0, err
    assert os.path.isfile(tmp_path / "pendulum-expert.hdf5")
    assert load_dataset(str(tmp_path / "pendulum-expert.hdf5")).metadata["dataset_kind"] == "expert"


# ------------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("args, message", [
    (["--dataset-kind", "replay"], "invalid choice"),
    (["--dataset-kind", "medium-replay", "--policy", "random"], "needs policy 'sac'"),
    (["--dataset-kind", "expert", "--policy", "random"], "needs policy 'sac'"),
    (["--dataset-kind", "medium-expert", "--policy", "POLICY"], "needs policy 'sac'"),
    (["--dataset-kind", "medium-replay", "--steps", "500"], "--steps does not apply"),
    (["--dataset-kind", "medium-replay", "--epsilon", "0.2"], "--epsilon does not apply"),
    (["--dataset-kind", "medium-replay", "--medium-mix"], "does not apply to dataset kind medium-replay"),
    (["--dataset-kind", "expert", "--medium-mix"], "does not apply to dataset kind expert"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else "")
def test_bad_kind_input_is_exit_2_before_training(args, message, tmp_path, monkeypatch, capsys):
    def must_not_train(*a, **k):
        raise AssertionError("SAC training started for an input that collect refuses")

    monkeypatch.setattr(collect_module, "train_sac_behavior", must_not_train)
    policy = tmp_path / "sac.zip"
    policy.write_bytes(b"not read: the kind is refused first")
    args = [str(policy) if a == "POLICY" else a for a in args]
    code, _, err = run_main(["collect", *args, "--out", tmp_path / "x.hdf5", "--no-progress-bar"], capsys)
    assert code == 2
    assert message in one_line(err)
    assert not (tmp_path / "x.hdf5").exists()


def test_bad_kind_is_a_collect_error():
    from sb3_cbear.collect import CollectError

    with pytest.raises(CollectError, match="dataset kind"):
        collect("Pendulum-v1", dataset_kind="medium_replay", verbose=0)
    with pytest.raises(CollectError, match="needs policy 'sac'"):
        collect("Pendulum-v1", policy="random", dataset_kind="expert", verbose=0)


def test_command_line_kinds_are_the_library_kinds():
    from sb3_cbear.cli import collect as collect_command

    assert collect_command.DATASET_KINDS == collect_module.DATASET_KINDS


# ------------------------------------------------------------------------------------------- info's distribution
def _two_mode_dataset(path):
    """Twenty 10-step episodes: twelve of return -50 (rewards -5), eight of return -10 (rewards -1)."""
    episodes, length = [-5.0] * 12 + [-1.0] * 8, 10
    n = len(episodes) * length
    rng = np.random.default_rng(0)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[length - 1 :: length] = True
    observations = rng.normal(size=(n + 1, 3)).astype(np.float32)
    OfflineDataset.from_arrays(
        observations[:-1], rng.uniform(-1, 1, (n, 1)).astype(np.float32), np.repeat(episodes, length).astype(np.float32),
        np.zeros(n, dtype=bool), timeouts=timeouts, next_observations=observations[1:],
        metadata=dict(env_id="Pendulum-v1", random_return=-60.0, expert_return=-10.0), source=str(path),
    ).save(str(path))
    return str(path)


def test_info_shows_the_episode_return_distribution(tmp_path, capsys):
    path = _two_mode_dataset(tmp_path / "two-modes.hdf5")
    code, text, _ = run_main(["info", path], capsys)
    assert code == 0
    assert "transitions:       200" in text  # the summary is still there
    assert "return quantiles:  min -50, 10% -50, 50% -50, 90% -10, max -10" in text
    bins = [line.split() for line in text.splitlines() if line.startswith("    [")]
    assert len(bins) == 10
    counts = [int(line[-2]) if line[-1].startswith("#") else int(line[-1]) for line in bins]
    assert counts == [12, 0, 0, 0, 0, 0, 0, 0, 0, 8]  # the two modes, nothing between
    assert "normalized 20..28" in text and "normalized 92..100" in text  # with random -60, expert -10
    assert bins[0][-1] == "#" * 40 and bins[-1][-1] == "#" * round(40 * 8 / 12)


def test_return_distribution_of_equal_returns_and_without_references():
    from sb3_cbear.cli.info import return_distribution

    lines = return_distribution([3.0, 3.0])
    assert "every episode has the same return" in lines[1]
    assert len(lines) == 3 and "normalized" not in lines[2]
    assert return_distribution([]) == []
