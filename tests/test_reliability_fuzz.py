"""Row 13 of reliability-tests.md, and issue 3 §2: fuzzed HDF5, npz and model zips never crash or hang.

Small valid files are corrupted at seeded random offsets (``tests/fuzz_helpers.py``: bit flips, random bytes,
truncation, zeroed blocks, insertions, deletions; offsets biased towards headers and directories) and loaded in a
child interpreter, many cases per child. Every case must end in a valid load or in one of the accepted exceptions:

- datasets (``load_dataset``): a :class:`sb3_cbear.data.DatasetError` (a ``ValueError``: ``CorruptFileError``,
  ``MissingKeyError``, ``NonFiniteError`` ...), which names the file and the key;
- model zips (``CBEAR.load``, then one ``predict``): ``CorruptModelFileError`` or ``UnsafeModelFileError`` from
  ``sb3_cbear.common.serialization`` (``ValueError``s naming the zip and the entry).

For npz and model zips, 60% of the cases corrupt one archive member (the ``data`` JSON, a ``.pth`` tensor file, a
``.npy`` array) and re-zip it with a valid CRC, so the damage reaches ``json``, ``torch.load(weights_only=True)``,
the restricted unpickler and numpy's header parser instead of stopping at the zip CRC check.

A child killed by a signal (segfault, abort) or still running at the batch timeout fails the test, naming the case.

Default run: 220 cases (80 HDF5, 60 npz, 80 zip). More: ``pytest -m slow tests/test_reliability_fuzz.py``
(2200 cases, other seeds).
"""

from __future__ import annotations

import collections
import concurrent.futures
from pathlib import Path

import gymnasium as gym
import pytest
import torch as th

from sb3_cbear import CBEAR, OfflineDataset
from tests.data_fixtures import make_episodes, pendulum_arrays
from tests.fuzz_helpers import make_cases, run_cases

ACCEPTED = {
    "hdf5": ("DatasetError",),
    "npz": ("DatasetError",),
    "zip": ("CorruptModelFileError", "UnsafeModelFileError"),
}
DEFAULT_CASES = {"hdf5": 80, "npz": 60, "zip": 80}
BATCH_TIMEOUT_S = 240.0  # generous: shared CI cores; a hang still fails, only later


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("fuzz_sources")
    ds = OfflineDataset.from_arrays(**make_episodes(lengths=(10, 10, 10)), metadata={"env_id": None, "note": "fuzz"})
    ds.save(folder / "small.hdf5")
    ds.save(folder / "small.npz")
    previous = th.get_num_threads()
    th.set_num_threads(1)
    try:
        pendulum = OfflineDataset.from_arrays(**pendulum_arrays(2, 10), metadata={"env_id": "Pendulum-v1"})
        model = CBEAR(
            "MlpPolicy", gym.make("Pendulum-v1"), dataset=pendulum, batch_size=8, seed=0, device="cpu",
            policy_kwargs=dict(net_arch=[8, 8], classifier_net_arch=[8, 8, 4]),
        )
        model.learn(2)
        model.save(folder / "small.zip")
    finally:
        th.set_num_threads(previous)
    return {"hdf5": folder / "small.hdf5", "npz": folder / "small.npz", "zip": folder / "small.zip"}


#: Share of cases that corrupt one member of a zip-based file and re-zip it with a valid CRC (else the zip layer's CRC
#: check catches nearly every raw corruption and the member readers are never reached).
MEMBER_FRACTION = {"hdf5": 0.0, "npz": 0.6, "zip": 0.6}


def _check(kind: str, source: Path, out: Path, n: int, seed: int) -> collections.Counter:
    """Fuzz ``n`` cases of ``kind`` in one child; the untouched source goes first, as the control."""
    cases = make_cases(source, out, n, seed, member_fraction=MEMBER_FRACTION[kind])
    how = {str(path): text for path, text in cases}
    how[str(source)] = "untouched"
    batch = run_cases(kind, [source, *(path for path, _ in cases)], timeout=BATCH_TIMEOUT_S)
    if batch.crashed:
        what = "hung (batch timeout)" if batch.timed_out else f"died with exit status {batch.returncode}"
        pytest.fail(
            f"{kind} fuzz child {what} on {batch.stuck_on} ({how.get(batch.stuck_on or '', '?')}); "
            f"stderr: {batch.stderr[-2000:]}"
        )
    assert len(batch.results) == n + 1
    assert batch.results[0]["outcome"] == "loaded", f"the untouched {kind} file does not load: {batch.results[0]}"
    outcomes: collections.Counter = collections.Counter()
    for result in batch.results[1:]:
        if result["outcome"] == "loaded":
            outcomes["loaded"] += 1
            continue
        accepted = set(result["mro"]) & set(ACCEPTED[kind])
        assert accepted, f"{kind} {result['path']} ({how[result['path']]}): unexpected {result['type']}: {result['message']}"
        # Every message names the file it is about.
        assert Path(result["path"]).name in result["message"], result
        outcomes[result["type"]] += 1
    # Most corruptions must be detected (not silently loaded), else the test would pass vacuously.
    assert sum(v for k, v in outcomes.items() if k != "loaded") >= n // 4, outcomes
    return outcomes


def _run_all(sources: dict[str, Path], tmp_path: Path, seed: int) -> None:
    # One child per kind, run side by side (most of a child's time is importing torch).
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        futures = {
            kind: pool.submit(_check, kind, sources[kind], tmp_path / kind, DEFAULT_CASES[kind], seed)
            for kind in DEFAULT_CASES
        }
        for future in futures.values():
            future.result()


def test_fuzzed_files_fail_cleanly(sources: dict[str, Path], tmp_path: Path) -> None:
    _run_all(sources, tmp_path, seed=1000)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
def test_fuzzed_files_fail_cleanly_many(seed: int, sources: dict[str, Path], tmp_path: Path) -> None:
    _run_all(sources, tmp_path, seed=seed)
