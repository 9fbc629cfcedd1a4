"""Readers and writers: HDF5 / npz round trips, Minari, SB3 buffers, dispatch, corrupt files, shared data."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.save_util import save_to_pkl

from sb3_cbear.data import (
    CorruptFileError,
    DatasetError,
    DatasetNotFoundError,
    MinariEpisodeError,
    OfflineDataset,
    UnsafeFileError,
    load_dataset,
)
from tests.data_fixtures import (
    make_episodes,
    make_minari_dataset,
    pendulum_arrays,
    write_d4rl_hdf5,
    write_raw_npz,
)

SHARED_DATASETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "datasets"
KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
METADATA = {
    "env_id": "Pendulum-v1",
    "random_return": -1316.5,
    "expert_return": -98.7,
    "epsilon": 0.1,
    "behavior_step": 4000,
    "is_mix": False,
    "checkpoints": ["a.zip", "b.zip"],
    "bounds": [-2.0, 2.0],
    "provenance": {"algo": "SAC", "steps": 4000},
    "note": None,
}


def assert_same_arrays(a: OfflineDataset, b: OfflineDataset) -> None:
    for key in KEYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype, key
        np.testing.assert_array_equal(x, y, err_msg=key)


def without_source(metadata: dict) -> dict:
    return {k: v for k, v in metadata.items() if k != "source"}


@pytest.mark.parametrize("suffix", [".hdf5", ".h5", ".npz"])
def test_save_load_round_trip(tmp_path: Path, suffix: str) -> None:
    original = OfflineDataset.from_arrays(**make_episodes(), metadata=METADATA)
    path = tmp_path / f"data{suffix}"
    original.save(path)
    loaded = load_dataset(path)
    assert_same_arrays(original, loaded)
    assert without_source(loaded.metadata) == without_source(original.metadata)
    assert loaded.source == str(path)
    assert loaded.env_id == "Pendulum-v1"
    assert loaded.reference_returns() == (-1316.5, -98.7)
    assert not list(tmp_path.glob(".*.tmp")), "the temp file must be gone after the rename"


def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "data.hdf5"
    first = OfflineDataset.from_arrays(**make_episodes(seed=1))
    first.save(path)

    def killed(*args: object) -> None:
        raise KeyboardInterrupt("killed during save")

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        OfflineDataset.from_arrays(**make_episodes(seed=2)).save(path)
    monkeypatch.undo()
    assert_same_arrays(first, load_dataset(path))  # the previous file is intact
    assert not list(tmp_path.glob(".*.tmp"))


def test_reads_raw_d4rl_file_with_float64_and_attrs(tmp_path: Path) -> None:
    arrays = make_episodes()
    raw = {k: (v.astype(np.float64) if v.dtype == np.float32 else v) for k, v in arrays.items()}
    path = write_d4rl_hdf5(tmp_path / "d4rl.hdf5", raw, attrs={"env_id": "Hopper-v5", "random_return": 15.5})
    ds = load_dataset(str(path))
    for key in ("observations", "actions", "rewards", "next_observations"):
        assert getattr(ds, key).dtype == np.float32
        np.testing.assert_array_equal(getattr(ds, key), arrays[key])
    assert ds.metadata["env_id"] == "Hopper-v5"
    assert ds.metadata["random_return"] == 15.5
    assert ds.reference_returns() is None  # no expert_return


def test_raw_npz_without_metadata(tmp_path: Path) -> None:
    arrays = make_episodes()
    path = write_raw_npz(tmp_path / "raw.npz", arrays)
    ds = OfflineDataset.from_npz(path)
    for key in KEYS:
        np.testing.assert_array_equal(getattr(ds, key), arrays[key])
    assert ds.env_id is None


def test_minari_dataset_loads_identically(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    episodes = make_minari_dataset("sb3cbear/pendulum/tiny-v0", n_episodes=3, steps=20)
    ds = load_dataset("sb3cbear/pendulum/tiny-v0")
    assert len(ds) == 60
    np.testing.assert_array_equal(ds.observations, np.concatenate([e["observations"][:-1] for e in episodes]))
    np.testing.assert_array_equal(ds.next_observations, np.concatenate([e["observations"][1:] for e in episodes]))
    np.testing.assert_array_equal(ds.actions, np.concatenate([e["actions"] for e in episodes]))
    np.testing.assert_array_equal(ds.rewards, np.concatenate([e["rewards"] for e in episodes]))
    np.testing.assert_array_equal(ds.terminals, np.concatenate([e["terminations"] for e in episodes]))
    np.testing.assert_array_equal(ds.timeouts, np.concatenate([e["truncations"] for e in episodes]))
    assert ds.env_id == "Pendulum-v1"
    assert ds.reference_returns() == (-1500.0, -100.0)
    assert len(ds.episode_returns()) == 3
    obs_space, act_space = ds.infer_spaces()
    assert act_space == gym.make("Pendulum-v1").action_space
    assert OfflineDataset.from_minari("sb3cbear/pendulum/tiny-v0").source == "minari:sb3cbear/pendulum/tiny-v0"


def test_minari_episode_with_wrong_observation_count(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    make_minari_dataset("sb3cbear/pendulum/broken-v0", n_episodes=2, steps=10)
    data_file = tmp_path / "minari" / "sb3cbear" / "pendulum" / "broken-v0" / "data" / "main_data.hdf5"
    with h5py.File(data_file, "a") as f:  # the Minari#199 bug: len(actions) observations, not len + 1
        obs = f["episode_1/observations"][()]
        del f["episode_1/observations"]
        f["episode_1/observations"] = obs[:-1]
    with pytest.raises(MinariEpisodeError, match=r"episode 1: key 'observations' has 10 rows .* expected 11"):
        load_dataset("sb3cbear/pendulum/broken-v0")


def test_unknown_minari_id_is_not_downloaded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    with pytest.raises(DatasetNotFoundError, match="never downloads"):
        load_dataset("mujoco/halfcheetah/medium-v0")


def test_missing_file_with_known_suffix(tmp_path: Path) -> None:
    with pytest.raises(DatasetNotFoundError, match="no such file"):
        load_dataset(tmp_path / "nope.hdf5")


def test_load_dataset_passes_datasets_through() -> None:
    ds = OfflineDataset.from_arrays(**make_episodes())
    assert load_dataset(ds) is ds
    with pytest.raises(DatasetError, match="cannot load a dataset from a int"):
        load_dataset(3)


def _filled_sb3_buffer(arrays: dict, buffer_size: int, action_space: gym.spaces.Box, n_add: int) -> ReplayBuffer:
    """An SB3 buffer filled the way SAC fills it: scaled actions, dones = terminal or timeout."""
    env = gym.make("Pendulum-v1")
    buffer = ReplayBuffer(buffer_size, env.observation_space, action_space, device="cpu")
    low, high = action_space.low, action_space.high
    for i in range(n_add):
        scaled = 2.0 * (arrays["actions"][i] - low) / (high - low) - 1.0
        done = arrays["terminals"][i] or arrays["timeouts"][i]
        infos = [{"TimeLimit.truncated": bool(arrays["timeouts"][i])}]
        buffer.add(
            arrays["observations"][i][None],
            arrays["next_observations"][i][None],
            scaled[None],
            np.array([arrays["rewards"][i]]),
            np.array([done]),
            infos,
        )
    return buffer


def test_in_memory_replay_buffer_partial(tmp_path: Path) -> None:
    arrays = pendulum_arrays(n_episodes=3, steps=10)
    arrays["terminals"][4] = True  # one terminal in the middle (dones=1, timeout=0)
    space = gym.make("Pendulum-v1").action_space
    buffer = _filled_sb3_buffer(arrays, buffer_size=100, action_space=space, n_add=25)
    ds = load_dataset(buffer, action_space=space)
    assert len(ds) == 25
    np.testing.assert_array_equal(ds.observations, arrays["observations"][:25])
    np.testing.assert_allclose(ds.actions, arrays["actions"][:25], atol=1e-6)
    np.testing.assert_array_equal(ds.terminals, arrays["terminals"][:25])
    expected_timeouts = arrays["timeouts"][:25].copy()
    expected_timeouts[-1] = True  # recording stopped mid-episode: kept as truncated
    np.testing.assert_array_equal(ds.timeouts, expected_timeouts)
    raw = OfflineDataset.from_replay_buffer(buffer)  # no action_space: actions as stored (scaled)
    np.testing.assert_allclose(raw.actions, arrays["actions"][:25] / 2.0, atol=1e-6)


def test_in_memory_replay_buffer_wrapped() -> None:
    arrays = pendulum_arrays(n_episodes=3, steps=10)
    space = gym.make("Pendulum-v1").action_space
    buffer = _filled_sb3_buffer(arrays, buffer_size=20, action_space=space, n_add=27)  # wrapped: pos=7
    assert buffer.full and buffer.pos == 7
    ds = OfflineDataset.from_replay_buffer(buffer, action_space=space)
    assert len(ds) == 20
    np.testing.assert_array_equal(ds.observations, arrays["observations"][7:27])  # oldest first
    np.testing.assert_array_equal(ds.next_observations, arrays["next_observations"][7:27])


def test_replay_buffer_pickle_needs_trust(tmp_path: Path) -> None:
    arrays = pendulum_arrays(n_episodes=2, steps=10)
    space = gym.make("Pendulum-v1").action_space
    path = tmp_path / "buffer.pkl"
    save_to_pkl(path, _filled_sb3_buffer(arrays, 50, space, 20))
    with pytest.raises(UnsafeFileError, match=r"buffer.pkl: refusing to unpickle.*trust_pickle=True"):
        load_dataset(path)
    ds = load_dataset(path, trust_pickle=True, action_space=space)
    np.testing.assert_array_equal(ds.observations, arrays["observations"][:20])
    assert ds.source == str(path)


def test_corrupt_files_raise_cleanly_in_a_subprocess(tmp_path: Path) -> None:
    """Truncated / fuzzed HDF5 and npz: a DatasetError, never a crash of the interpreter."""
    good = OfflineDataset.from_arrays(**make_episodes(lengths=(50, 50)))
    good.save(tmp_path / "good.hdf5")
    good.save(tmp_path / "good.npz")
    rng = np.random.default_rng(0)
    bad = []
    for name in ("good.hdf5", "good.npz"):
        blob = (tmp_path / name).read_bytes()
        suffix = Path(name).suffix
        for cut in (10, len(blob) // 3, len(blob) - 100):
            path = tmp_path / f"truncated{cut}{suffix}"
            path.write_bytes(blob[:cut])
            bad.append(path)
        for k in range(3):
            fuzzed = bytearray(blob)
            positions = rng.integers(0, len(blob), size=200)
            fuzzed[positions[0] : positions[0] + 1] = b"\x00"
            for p in positions:
                fuzzed[p] = int(rng.integers(0, 256))
            path = tmp_path / f"fuzzed{k}{suffix}"
            path.write_bytes(bytes(fuzzed))
            bad.append(path)
    (tmp_path / "text.hdf5").write_text("not an hdf5 file")
    bad.append(tmp_path / "text.hdf5")
    script = textwrap.dedent(
        """
        import sys
        from sb3_cbear.data import DatasetError, load_dataset
        for path in sys.argv[1:]:
            try:
                load_dataset(path)
                print("LOADED", path)
            except DatasetError as exc:
                print("DatasetError", path, type(exc).__name__)
        """
    )
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [sys.executable, "-c", script, *map(str, bad)], capture_output=True, text=True, cwd=root, timeout=120
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = result.stdout.strip().splitlines()
    assert len(lines) == len(bad), result.stdout + result.stderr[-2000:]
    # Fuzzed bytes may land in padding and leave a valid file; truncations and text never do.
    for line in lines:
        if "truncated" in line or "text" in line:
            assert line.startswith("DatasetError"), line
    with pytest.raises(CorruptFileError, match="text.hdf5: cannot be read as HDF5"):
        load_dataset(tmp_path / "text.hdf5")


@pytest.mark.skipif(not SHARED_DATASETS.is_dir(), reason="../shared/datasets is not available")
@pytest.mark.parametrize(
    "name",
    sorted(p.name for p in SHARED_DATASETS.glob("*.hdf5")) if SHARED_DATASETS.is_dir() else [],
)
def test_shared_datasets_load(name: str) -> None:
    ds = load_dataset(SHARED_DATASETS / name)
    text = ds.summary()
    assert name in text and "episodes" in text
    assert len(ds) > 0 and ds.env_id is not None
    assert ds.reference_returns() is not None
    assert ds.timeouts[-1] or ds.terminals[-1]
    obs_space, act_space = ds.infer_spaces()
    ds.check_spaces(obs_space, act_space)


def test_best_episodes_keeps_the_top_fraction_by_return_in_order():
    from tests.data_fixtures import make_episodes

    arrays = make_episodes(lengths=(3, 4, 2, 5, 3), ends=("terminal", "timeout", "terminal", "timeout", "terminal"),
                           obs_dim=2, act_dim=1, seed=0)
    arrays["rewards"] = np.repeat([1.0, 5.0, 2.0, 4.0, 3.0], [3, 4, 2, 5, 3]).astype(np.float32)
    data = OfflineDataset.from_arrays(**arrays, source="five")
    best = data.best_episodes(0.4)  # 2 of 5 episodes: returns 20 (ep 1) and 20 (ep 3)
    np.testing.assert_array_equal(best.episode_returns(), [20.0, 20.0])
    np.testing.assert_array_equal(best.observations, np.concatenate([arrays["observations"][3:7],
                                                                     arrays["observations"][9:14]]))
    assert len(data.best_episodes(0.01).episode_returns()) >= 1  # never empty
    with pytest.raises(ValueError, match=r"fraction in \(0, 1\]"):
        data.best_episodes(0.0)


def test_concatenate_keeps_every_episode_and_refuses_other_sizes():
    from tests.data_fixtures import make_episodes

    medium = OfflineDataset.from_arrays(**make_episodes(lengths=(3, 2), ends=("terminal", "timeout"), obs_dim=2,
                                                        act_dim=1, seed=1), source="medium")
    expert = OfflineDataset.from_arrays(**make_episodes(lengths=(4,), ends=("timeout",), obs_dim=2, act_dim=1, seed=2),
                                        source="expert")
    both = OfflineDataset.concatenate([medium, expert])
    assert len(both) == 9 and both.source == "medium + expert"
    np.testing.assert_array_equal(both.episode_lengths(), [3, 2, 4])  # the seam is an episode end
    other = OfflineDataset.from_arrays(**make_episodes(lengths=(2,), ends=("timeout",), obs_dim=3, act_dim=1, seed=3),
                                       source="other")
    with pytest.raises(ValueError, match="other: observations and actions of sizes 3"):
        OfflineDataset.concatenate([medium, other])
