"""Validation at the door: one test per failure, each asserting the message names file, key and index."""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import pytest

from sb3_cbear.data import (
    ActionBoundsError,
    DatasetTooLargeError,
    DatasetWarning,
    FlagError,
    LengthMismatchError,
    MissingKeyError,
    NonFiniteError,
    OfflineDataset,
    SpaceMismatchError,
    UnsafeFileError,
    load_dataset,
)
from tests.data_fixtures import make_episodes, write_d4rl_hdf5, write_raw_npz

BOX_OBS = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
BOX_ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


# ------------------------------------------------------------------ keys and lengths
def test_missing_key_in_hdf5(tmp_path: Path) -> None:
    arrays = make_episodes()
    del arrays["rewards"]
    path = write_d4rl_hdf5(tmp_path / "norewards.hdf5", arrays)
    with pytest.raises(MissingKeyError, match=r"norewards\.hdf5: key 'rewards' is missing"):
        load_dataset(path)


def test_missing_key_in_npz(tmp_path: Path) -> None:
    arrays = make_episodes()
    del arrays["terminals"]
    path = write_raw_npz(tmp_path / "noterm.npz", arrays)
    with pytest.raises(MissingKeyError, match=r"noterm\.npz: key 'terminals' is missing"):
        load_dataset(path)


def test_missing_key_in_arrays() -> None:
    arrays = make_episodes()
    arrays["actions"] = None
    with pytest.raises(MissingKeyError, match=r"arrays: key 'actions': missing"):
        OfflineDataset.from_arrays(**arrays)


def test_lengths_differ(tmp_path: Path) -> None:
    arrays = make_episodes()
    arrays["actions"] = arrays["actions"][:-2]
    path = write_d4rl_hdf5(tmp_path / "short.hdf5", arrays)
    with pytest.raises(LengthMismatchError, match=r"short\.hdf5: key 'actions': has 10 rows; expected 12"):
        load_dataset(path)


# ------------------------------------------------------------------ values
@pytest.mark.parametrize(
    ("key", "bad", "row", "text"),
    [
        ("observations", np.nan, 5, "nan"),
        ("rewards", np.inf, 7, "inf"),
        ("actions", 1e30, 3, "1e+30"),
        ("next_observations", -np.inf, 11, "-inf"),
    ],
)
def test_non_finite_values(tmp_path: Path, key: str, bad: float, row: int, text: str) -> None:
    arrays = make_episodes()
    if arrays[key].ndim == 2:
        arrays[key][row, 1] = bad
    else:
        arrays[key][row] = bad
    path = write_d4rl_hdf5(tmp_path / "bad.hdf5", arrays)
    with pytest.raises(NonFiniteError, match=rf"bad\.hdf5: key '{key}': value {re.escape(text)} at index {row}"):
        load_dataset(path)


def test_float64_and_int_arrays_are_cast() -> None:
    arrays = make_episodes()
    arrays["observations"] = arrays["observations"].astype(np.float64)
    arrays["actions"] = np.rint(arrays["actions"]).astype(np.int64)
    arrays["rewards"] = arrays["rewards"].astype(np.float64)[:, None]  # (N, 1) accepted
    arrays["terminals"] = arrays["terminals"].astype(np.int8)
    arrays["timeouts"] = arrays["timeouts"].astype(np.float32)
    ds = OfflineDataset.from_arrays(**arrays)
    assert ds.observations.dtype == ds.actions.dtype == ds.rewards.dtype == np.float32
    assert ds.terminals.dtype == ds.timeouts.dtype == np.bool_
    assert ds.rewards.shape == (12,)
    np.testing.assert_array_equal(ds.actions, arrays["actions"].astype(np.float32))


def test_flags_other_than_0_1() -> None:
    arrays = make_episodes()
    arrays["timeouts"] = arrays["timeouts"].astype(np.int64)
    arrays["timeouts"][6] = 2
    with pytest.raises(FlagError, match=r"arrays: key 'timeouts': value 2 at index 6; expected only 0/1"):
        OfflineDataset.from_arrays(**arrays)


# ------------------------------------------------------------------ episode flags
def test_no_episode_end_anywhere(tmp_path: Path) -> None:
    arrays = make_episodes()
    arrays["terminals"][:] = False
    del arrays["timeouts"]
    path = write_d4rl_hdf5(tmp_path / "noends.hdf5", arrays)
    with pytest.raises(FlagError, match=r"noends\.hdf5: key 'terminals': no episode end anywhere"):
        load_dataset(path)


def test_missing_timeouts_is_fine_with_terminals() -> None:
    arrays = make_episodes(ends=("terminal", "terminal", "terminal"))
    del arrays["timeouts"]
    ds = OfflineDataset.from_arrays(**arrays)
    assert not ds.timeouts.any() and ds.terminals.sum() == 3


def test_terminal_and_timeout_in_one_row_terminal_wins() -> None:
    arrays = make_episodes()
    arrays["timeouts"][3] = True  # row 3 is the first episode's terminal row
    with pytest.warns(DatasetWarning, match=r"both terminal and timeout \(first at index 3\); treating them as terminal"):
        ds = OfflineDataset.from_arrays(**arrays)
    assert ds.terminals[3] and not ds.timeouts[3]


def test_trailing_partial_episode_kept_as_truncated() -> None:
    arrays = make_episodes(ends=("terminal", "timeout", "none"))
    with pytest.warns(DatasetWarning, match=r"last episode \(rows 7..11\) has no end flag; keeping it as truncated"):
        ds = OfflineDataset.from_arrays(**arrays)
    assert len(ds) == 12 and ds.timeouts[-1] and not ds.terminals[-1]


# ------------------------------------------------------------------ next observations
def test_next_observations_derived_inside_episodes_only() -> None:
    # episodes: 4 steps ending terminal, 3 steps ending timeout, 5 steps ending timeout
    arrays = make_episodes(lengths=(4, 3, 5), ends=("terminal", "timeout", "timeout"))
    true_next = arrays.pop("next_observations")
    ds = OfflineDataset.from_arrays(**arrays)
    # The terminal row is kept (never bootstrapped); each timeout row is dropped (successor unknown).
    kept = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10])
    assert len(ds) == len(kept)
    np.testing.assert_array_equal(ds.observations, arrays["observations"][kept])
    # Every derived next observation is the true one, except the terminal row's unused placeholder.
    non_terminal = ~ds.terminals
    np.testing.assert_array_equal(ds.next_observations[non_terminal], true_next[kept][non_terminal])
    np.testing.assert_array_equal(ds.next_observations[3], ds.observations[3])
    # The new last row of each truncated episode inherits the timeout flag.
    np.testing.assert_array_equal(np.flatnonzero(ds.timeouts), [5, 9])
    np.testing.assert_array_equal(np.flatnonzero(ds.terminals), [3])
    assert ds.metadata["next_observations_derived"] and ds.metadata["rows_dropped"] == 2
    np.testing.assert_array_equal(ds.episode_lengths(), [4, 2, 4])


def test_next_observations_single_row_timeout_episode_disappears() -> None:
    arrays = make_episodes(lengths=(3, 1, 2), ends=("timeout", "timeout", "terminal"))
    del arrays["next_observations"]
    ds = OfflineDataset.from_arrays(**arrays)
    np.testing.assert_array_equal(ds.observations, arrays["observations"][[0, 1, 4, 5]])
    np.testing.assert_array_equal(ds.next_observations[0], arrays["observations"][1])
    np.testing.assert_array_equal(ds.next_observations[2], arrays["observations"][5])
    np.testing.assert_array_equal(ds.timeouts, [False, True, False, False])


def test_next_observations_width_must_match() -> None:
    arrays = make_episodes()
    arrays["next_observations"] = arrays["next_observations"][:, :2]
    with pytest.raises(ValueError, match=r"arrays: key 'next_observations': width 2; expected 3"):
        OfflineDataset.from_arrays(**arrays)


# ------------------------------------------------------------------ spaces
def test_observation_shape_differs_from_env(tmp_path: Path) -> None:
    path = tmp_path / "data.hdf5"
    OfflineDataset.from_arrays(**make_episodes(obs_dim=3, act_dim=1)).save(path)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (17,), np.float64)
    with pytest.raises(SpaceMismatchError, match=r"data\.hdf5: key 'observations': the data has shape \(N, 3\).*\(17,\)"):
        load_dataset(path).check_spaces(obs_space, gym.spaces.Box(-1, 1, (1,)))


def test_action_shape_differs_from_env() -> None:
    ds = OfflineDataset.from_arrays(**make_episodes(act_dim=2))
    with pytest.raises(SpaceMismatchError, match=r"arrays: key 'actions': the data has shape \(N, 2\).*\(6,\)"):
        ds.check_spaces(BOX_OBS, gym.spaces.Box(-1, 1, (6,)))


def test_actions_outside_bounds_error_and_clip(tmp_path: Path) -> None:
    arrays = make_episodes(act_dim=1, action_low=-2.0, action_high=2.0)
    arrays["actions"][:] = np.clip(arrays["actions"], -1.9, 1.9)
    arrays["actions"][6, 0] = 2.5
    arrays["actions"][9, 0] = -3.0
    path = tmp_path / "oob.hdf5"
    OfflineDataset.from_arrays(**arrays).save(path)
    pendulum = gym.make("Pendulum-v1")
    ds = load_dataset(path)
    with pytest.raises(
        ActionBoundsError,
        match=r"oob\.hdf5: key 'actions': 2 values .* first at index 6, column 0: 2\.5 not in \[-2\.0, 2\.0\]",
    ):
        ds.check_spaces(pendulum.observation_space, pendulum.action_space)
    with pytest.warns(DatasetWarning, match="clipping 2 values"):
        clipped = ds.check_spaces(pendulum.observation_space, pendulum.action_space, clip_actions=True)
    assert clipped is not ds and clipped.actions[6, 0] == 2.0 and clipped.actions[9, 0] == -2.0
    assert ds.actions[6, 0] == 2.5  # the original is untouched
    # The same at the door, through from_arrays / load_dataset:
    with pytest.raises(ActionBoundsError, match="index 6"):
        load_dataset(path, action_space=pendulum.action_space)
    with pytest.warns(DatasetWarning):
        at_door = load_dataset(path, action_space=pendulum.action_space, clip_actions=True)
    assert at_door.actions.max() == 2.0 and at_door.metadata["action_high"] == [2.0]


def test_actions_exactly_at_bounds_are_fine() -> None:
    arrays = make_episodes(act_dim=2)
    arrays["actions"][0] = [-1.0, 1.0]
    ds = OfflineDataset.from_arrays(**arrays)
    assert ds.check_spaces(BOX_OBS, BOX_ACT) is ds


# ------------------------------------------------------------------ unsafe and oversized files
def test_hdf5_external_link_refused(tmp_path: Path) -> None:
    arrays = make_episodes()
    write_d4rl_hdf5(tmp_path / "other.hdf5", {"observations": arrays["observations"]})
    with h5py.File(tmp_path / "linked.hdf5", "w") as f:
        for key in ("actions", "rewards", "terminals", "timeouts", "next_observations"):
            f[key] = arrays[key]
        f["observations"] = h5py.ExternalLink(str(tmp_path / "other.hdf5"), "/observations")
    with pytest.raises(UnsafeFileError, match=r"linked\.hdf5: key 'observations' is an external link"):
        load_dataset(tmp_path / "linked.hdf5")


def test_hdf5_external_storage_refused(tmp_path: Path) -> None:
    arrays = make_episodes()
    raw = tmp_path / "rewards.bin"
    arrays["rewards"].tofile(raw)
    with h5py.File(tmp_path / "external.hdf5", "w") as f:
        for key in ("observations", "actions", "terminals", "timeouts", "next_observations"):
            f[key] = arrays[key]
        f.create_dataset(
            "rewards", shape=arrays["rewards"].shape, dtype=np.float32, external=[(str(raw), 0, h5py.h5f.UNLIMITED)]
        )
    with pytest.raises(UnsafeFileError, match=r"external\.hdf5: key 'rewards' uses external storage"):
        load_dataset(tmp_path / "external.hdf5")


def test_hdf5_virtual_dataset_refused(tmp_path: Path) -> None:
    arrays = make_episodes()
    write_d4rl_hdf5(tmp_path / "source.hdf5", {"actions": arrays["actions"]})
    layout = h5py.VirtualLayout(shape=arrays["actions"].shape, dtype=np.float32)
    layout[:] = h5py.VirtualSource(str(tmp_path / "source.hdf5"), "actions", shape=arrays["actions"].shape)
    with h5py.File(tmp_path / "virtual.hdf5", "w") as f:
        for key in ("observations", "rewards", "terminals", "timeouts", "next_observations"):
            f[key] = arrays[key]
        f.create_virtual_dataset("actions", layout)
    with pytest.raises(UnsafeFileError, match=r"virtual\.hdf5: key 'actions' is a virtual dataset"):
        load_dataset(tmp_path / "virtual.hdf5")


def test_npz_object_array_refused(tmp_path: Path) -> None:
    arrays = make_episodes()
    arrays["rewards"] = np.array(list(arrays["rewards"]) + [None], dtype=object)[:-1]
    path = write_raw_npz(tmp_path / "objects.npz", arrays)
    with pytest.raises(UnsafeFileError, match=r"objects\.npz: key 'rewards' is an object array"):
        load_dataset(path)


def test_header_larger_than_memory_refused_before_reading(tmp_path: Path) -> None:
    # A 1e10 x 17 float32 array is declared (680 GB) but never written: HDF5 allocates chunks lazily.
    n = 10**10
    with h5py.File(tmp_path / "huge.hdf5", "w") as f:
        f.create_dataset("observations", shape=(n, 17), dtype=np.float32, chunks=(1024, 17))
        f.create_dataset("actions", shape=(n, 6), dtype=np.float32, chunks=(1024, 6))
        f.create_dataset("rewards", shape=(n,), dtype=np.float32, chunks=(1024,))
        f.create_dataset("terminals", shape=(n,), dtype=bool, chunks=(1024,))
    assert (tmp_path / "huge.hdf5").stat().st_size < 1_000_000
    with pytest.raises(DatasetTooLargeError, match=r"huge\.hdf5: key 'observations': the arrays need [\d.]+ GB"):
        load_dataset(tmp_path / "huge.hdf5")


def test_memory_override_for_small_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "small.npz"
    OfflineDataset.from_arrays(**make_episodes()).save(path)
    monkeypatch.setenv("SB3_CBEAR_AVAILABLE_MEMORY", "100")
    with pytest.raises(DatasetTooLargeError, match=r"small\.npz: .*only 0\.00 GB of memory is available"):
        load_dataset(path)
    monkeypatch.setenv("SB3_CBEAR_AVAILABLE_MEMORY", str(10**9))
    assert len(load_dataset(path)) == 12


def test_every_error_is_a_value_error() -> None:
    from sb3_cbear.data import DatasetError

    assert issubclass(DatasetError, ValueError)
    for cls in (ActionBoundsError, FlagError, MissingKeyError, NonFiniteError, UnsafeFileError):
        assert issubclass(cls, DatasetError)


# ------------------------------------------------------------------ inferred spaces
def test_infer_spaces_fallbacks() -> None:
    arrays = make_episodes(act_dim=2, action_low=-0.5, action_high=0.5)
    arrays["actions"][0, 1] = 1.7
    plain = OfflineDataset.from_arrays(**arrays, metadata={"env_id": "NoSuchEnv-v0"})
    obs_space, act_space = plain.infer_spaces()  # unknown env id: from the data
    assert obs_space.shape == (3,) and np.all(np.isinf(obs_space.low))
    np.testing.assert_array_equal(act_space.low, [-1.0, -1.0])  # never narrower than [-1, 1]
    np.testing.assert_allclose(act_space.high, [1.0, 1.7])
    bounded = OfflineDataset.from_arrays(**arrays, action_space=gym.spaces.Box(-2.0, 2.0, (2,)))
    _, act_space = bounded.infer_spaces()  # bounds recorded at the door
    np.testing.assert_array_equal(act_space.high, [2.0, 2.0])


def test_infer_spaces_env_id_with_wrong_shape() -> None:
    ds = OfflineDataset.from_arrays(**make_episodes(obs_dim=5, act_dim=1), metadata={"env_id": "Pendulum-v1"})
    with pytest.raises(SpaceMismatchError, match="Pendulum-v1"):
        ds.infer_spaces()
