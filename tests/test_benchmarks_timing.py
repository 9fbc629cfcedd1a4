"""The benchmark base: ``benchmarks/timing.py`` (interleaved blocks, paired ratios), the dataset paths and provenance
of ``benchmarks/common.py``, and the peer protocol of ``benchmarks/peers/protocol.py`` (a worker in the peer venv)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.bench_modules import BENCH
from tests.bench_modules import load_benchmark as _load

timing = _load("timing")
common = _load("common")


def test_fixed_blocks_and_rounds_rotate():
    calls = []
    runners = {k: (lambda n, k=k: calls.append((k, n)) or float(n)) for k in ("a", "b", "c")}
    blocks, rounds = timing.interleaved_blocks(runners, block_steps={"a": 4, "b": 5, "c": 6}, rounds=3)
    assert rounds == 3 and blocks == {"a": [4.0] * 3, "b": [5.0] * 3, "c": [6.0] * 3}
    assert [k for k, _ in calls] == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]
    with pytest.raises(ValueError, match="block_steps"):
        timing.interleaved_blocks(runners)


def test_sized_blocks_run_until_the_time_is_spent():
    blocks, rounds = timing.interleaved_blocks({"a": lambda n: 1.0}, seconds_each=0.05, block_seconds=0.0, min_rounds=1)
    assert rounds == len(blocks["a"]) >= 1


def test_paired_ratio_steps_and_warm_up():
    assert timing.paired_ratio([2.0, 9.0, 6.0], [1.0, 3.0, 2.0]) == pytest.approx(3.0)  # per round, not of medians
    assert timing.paired_ratio([1.0], [0.0]) is None
    assert timing.steps_for(1.0, 1.0, max_steps=200) == 200 and timing.steps_for(1.0, 0.01) == 10
    done, ms = timing.warm_up(lambda n: 7.0, 0.0, min_steps=3)
    assert (done, ms) == (3, 7.0)


def test_datasets_dir_from_the_environment_or_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv(common.DATASETS_ENV, str(tmp_path))
    assert common.dataset_file("hopper") == os.path.join(str(tmp_path), "hopper-medium.hdf5")
    monkeypatch.setenv(common.DATASETS_ENV, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="SB3_CBEAR_DATASETS=.*missing: no such directory"):
        common.datasets_dir()
    monkeypatch.delenv(common.DATASETS_ENV)
    monkeypatch.setattr(common, "_checkout_roots", lambda repo=None: [str(tmp_path / "repo")])
    with pytest.raises(FileNotFoundError, match="set SB3_CBEAR_DATASETS to the directory holding <name>-medium.hdf5"):
        common.datasets_dir()


def test_provenance():
    commit, dirty = common.git_commit()
    assert commit and isinstance(dirty, bool)
    assert "nproc=" in common.machine() and len(common.load_average()) == 3


def test_peer_worker_answers_the_protocol():
    sys.path.insert(0, BENCH)
    from peers.make_venv import is_ready

    if not is_ready():
        pytest.skip("no peer venv (python benchmarks/peers/make_venv.py)")
    protocol = _load("peers/protocol")
    worker = protocol.PeerWorker("d3rlpy BC", 3, 1, 8, threads=1, dataset_size=200).wait_ready()
    try:
        assert worker.info["ready"] and worker.info["impl"].startswith("d3rlpy ")
        assert worker.info["settings"]["batch_size"] == 8 and worker.info["base_rss_mb"] > 0
        assert worker.steps(2) > 0
        assert worker.ask(op="rss")["peak_rss_mb"] >= worker.info["base_rss_mb"]
    finally:
        worker.close()
    assert worker.proc.returncode == 0


def test_the_worker_refuses_a_bad_command_line():
    proc = subprocess.run([sys.executable, os.path.join(BENCH, "peers", "protocol.py")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode != 0 and "usage" in proc.stderr
