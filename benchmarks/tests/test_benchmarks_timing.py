"""The benchmark base: ``benchmarks/timing.py`` (interleaved blocks, paired ratios), the dataset paths and provenance
of ``benchmarks/common.py``, and the peer protocol of ``benchmarks/peers/protocol.py`` (a worker in the peer venv)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from bench_modules import BENCH
from bench_modules import load_benchmark as _load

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


def test_peer_pool_workers_answer_the_protocol(capsys):
    from benchmarks.peers.make_venv import is_ready

    if not is_ready():
        pytest.skip("no peer venv (python benchmarks/peers/make_venv.py)")
    protocol = _load("peers/protocol")
    with pytest.raises(KeyError):  # not optional: a worker that cannot start raises
        protocol.PeerPool(["no such peer"], 3, 1, 8)
    with protocol.PeerPool({"bc": "d3rlpy BC", "bad": "no such peer"}, 3, 1, 8, dataset_size=200, optional=True) as pool:
        workers = pool.ready()
        assert list(workers) == ["bc"] and "[peers] bad unavailable" in capsys.readouterr().err
        worker = workers["bc"]
        assert worker.info["ready"] and worker.info["impl"].startswith("d3rlpy ")
        assert worker.info["settings"]["batch_size"] == 8 and worker.info["base_rss_mb"] > 0
        assert worker.steps(2) > 0
        assert worker.ask(op="rss")["peak_rss_mb"] >= worker.info["base_rss_mb"]
    assert worker.proc.returncode == 0 and worker.log.closed  # closed on leaving the block, after a clean quit


def test_the_worker_refuses_a_bad_command_line():
    proc = subprocess.run([sys.executable, os.path.join(BENCH, "peers", "protocol.py")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode != 0 and "usage" in proc.stderr


def test_one_shot_peer_step_shares_the_workers_functions():
    from benchmarks.peers.make_venv import is_ready, peer_python

    if not is_ready():
        pytest.skip("no peer venv (python benchmarks/peers/make_venv.py)")
    cmd = [str(peer_python()), os.path.join(BENCH, "peers", "d3rlpy_step.py"), "--algo", "td3bc", "--obs-dim", "3",
           "--act-dim", "1", "--batch-size", "8", "--blocks", "2", "--block-steps", "2", "--warmup", "1",
           "--dataset-size", "200", "--flops", "--sgemm-repeats", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(row["ms_per_step_blocks"]) == 2 and row["median_ms"] >= row["median_update_ms"] > 0
    assert row["peak_rss_mb"] >= row["base_rss_mb"] > 0
    assert row["flops_per_step"] == row["gemm_flops_recorded"] > 0 and row["x_floor"] > 0
