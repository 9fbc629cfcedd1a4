"""Smoke test of benchmarks/speed.py's functions at minuscule sizes (no peers, no subprocesses)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from bench_modules import load_benchmark


@pytest.fixture(scope="module")
def speed():
    return load_benchmark("speed")


def test_helpers(speed):
    b = [64, 128, 256, 512]
    assert speed.loglog_slope(b, [0.5 * x**0.8 for x in b]) == pytest.approx(0.8)
    assert speed.loglog_slope([256], [1.0]) is None
    assert speed.paired_ratio([2.0, 4.0, 6.0], [1.0, 2.0, 2.0]) == pytest.approx(2.0)
    med, q25, q75 = speed.quantiles([1.0, 2.0, 3.0, 4.0, 5.0])
    assert (med, q25, q75) == (3.0, 2.0, 4.0)
    assert speed.steps_for(10.0, 0.1) == 10 and speed.steps_for(1e4, 0.1) == 2
    with pytest.raises(SystemExit):
        speed.parse_args(["--blocks", "3"])
    a = speed.parse_args(["--quick"])
    cells = speed.plan(a)
    assert ("HalfCheetah", 256, True, True) in cells and len(cells) == 3
    assert len(speed.plan(speed.parse_args([]))) == 7 + 4
    assert speed.peak_rss_mb() > 0


def test_cell_tables_and_outputs(speed, tmp_path):
    import torch

    torch.set_num_threads(1)
    cfg = {"blocks": 5, "block_seconds": 1e-3, "warmup_seconds": 0.0, "threads": 1, "flops": True,
           "memory": False, "memory_steps": 1, "peer_blocks": 5, "dataset_size": 300, "sgemm_repeats": 1}
    algos = ["BEAR(m=4)", "CBEAR(policy)"]
    rows = []
    for batch, flops in ((4, True), (8, False)):
        rows += speed.measure_cell("Pendulum", 3, 1, batch, algos, [], {**cfg, "flops": flops}, log=lambda s: None)
    assert [r["algo"] for r in rows] == algos * 2
    for r in rows:
        assert r["ms_median"] > 0 and len(r["ms_blocks"]) == 5
    assert all(r["x_floor"] > 0 and r["flops_per_step"] > 0 for r in rows[:2])
    assert rows[1]["speedup_vs_bear4"] > 0
    for r in rows:  # pretend the sweep dataset so slopes are computed
        r["dataset"] = speed.SWEEP_DATASET
    slopes = speed.add_slopes(rows)
    assert set(slopes) == set(algos) and all(np.isfinite(list(slopes.values())))
    meta = {"mode": "test", "date": "2026-01-01", "commit": "abc", "dirty": False, "machine": speed.common.machine(),
            "torch_version": torch.__version__, "torch_threads": 1, "command": "pytest"}
    tbls = speed.tables(rows, slopes, meta)
    assert "CBEAR(policy)" in speed.render_text(tbls)
    assert "| algo |" in speed.render_markdown(tbls, meta)
    speed.write_csv(rows, meta, tmp_path / "speed.csv")
    with open(tmp_path / "speed.csv") as f:
        got = list(csv.DictReader(f))
    assert len(got) == 4 and got[0]["mode"] == "test" and got[0]["loglog_slope"] != ""
    assert set(speed.CSV_COLUMNS) == set(got[0])
    # write_png is left out: importing matplotlib alone would take a good part of the time budget


def test_mmd_sweep_writes_rows_and_slope(speed, tmp_path):
    import torch

    torch.set_num_threads(1)
    a = speed.parse_args(["--mmd-sweep", "--blocks", "5", "--block-seconds", "0.001", "--warmup-seconds", "0",
                          "--no-flops", "--out", str(tmp_path)])
    rows = speed.run_mmd_sweep(a, {"mode": "mmd-sweep", "commit": "abc"}, dataset="Pendulum", batch_size=4,
                               counts=[2, 4], dataset_size=300)
    assert [r["algo"] for r in rows] == ["BEAR(m=2)", "BEAR(m=4)"] and [r["n_mmd_samples"] for r in rows] == [2, 4]
    assert np.isfinite(rows[0]["loglog_slope_vs_n"])
    with open(tmp_path / "speed_mmd.csv") as f:
        got = list(csv.DictReader(f))
    assert [g["n_mmd_samples"] for g in got] == ["2", "4"] and got[0]["mode"] == "mmd-sweep"


def test_floor_counts_a_whole_cycle_of_delayed_updates(speed):
    import torch

    torch.set_num_threads(1)
    data = speed.make_dataset(3, 1, size=300)
    on_phase, off_phase = (speed.build_ours("CBEAR(halfcheetah.yml)", data, 4) for _ in range(2))
    assert speed.update_cycle(on_phase) == 2 and on_phase.backbone == "td3"
    # speed.POLICY_DELAY names each backbone's delay by its public name: it must be the backbones' own
    assert {name: speed.update_cycle(speed.build_ours(label, data, 4)) for name, label in
            (("sac", "CBEAR(default)"), ("td3", "CBEAR(halfcheetah.yml)"))} == speed.POLICY_DELAY
    assert on_phase._backbone.policy_delay == speed.POLICY_DELAY["td3"]
    off_phase.train(1, 4)  # the other phase of the delayed update: one step alone would count the other kind of step
    assert speed.floor_of(off_phase, 4, 1, 1)["flops_per_step"] == speed.floor_of(on_phase, 4, 1, 1)["flops_per_step"]


def test_members_sweep_writes_the_floor_bound(speed, tmp_path, monkeypatch):
    import torch

    torch.set_num_threads(1)
    monkeypatch.setattr(speed, "sgemm_peak_gflops", lambda threads, device: 50.0)  # the 2048^3 GEMM takes seconds
    a = speed.parse_args(["--members", "--member-counts", "2", "--algos", "CBEAR(halfcheetah.yml)", "--blocks", "5",
                          "--block-seconds", "0.001", "--warmup-seconds", "0", "--out", str(tmp_path)])
    rows = speed.run_members_sweep(a, {"mode": "members", "date": "2026-01-01", "commit": "abc", "dirty": False,
                                       "machine": "m", "torch_version": torch.__version__, "torch_threads": 1,
                                       "command": "pytest"}, dataset="Pendulum", batch_size=4)
    assert [r["members"] for r in rows] == [1, 2]
    one, two = rows
    assert two["flops_per_step"] == pytest.approx(2 * one["flops_per_step"], rel=1e-6)
    for r in rows:  # the bound: the K-member step's GEMM floor over the single model's measured step
        assert r["x_k1_at_floor"] == pytest.approx(r["floor_ms"] / one["ms_median"])
    text = (tmp_path / "speed_members.md").read_text()
    assert "x K=1 at floor" in text and "50.0 GFLOP/s" in text


def test_profile_step_times_every_phase_and_unwraps_the_model(tmp_path):
    import torch

    profile_step = load_benchmark("profile_step")
    torch.set_num_threads(1)
    data = profile_step.speed.make_dataset(3, 1, size=300)
    for label, constraint in (("CBEAR(halfcheetah.yml)", "classifier"), ("BEAR(m=10)", "VAE + MMD"),
                              ("HybridBEAR", "classifier, VAE + MMD (called inside the actor's loss too)")):
        runner = profile_step.speed.MembersRunner(label, data, 4, 1)
        model = runner.model
        phases = profile_step.phase_times(model, 2, 4)
        # each wrapped phase was seen, and the wrappers are gone: the class's methods show through again
        assert phases["critic"] > 0 and phases["actor_update"] > 0 and phases["sample"] > 0, label
        assert phases["constraint"] > 0, f"{label}: its {constraint} update was not timed"
        assert not {"_update_critic", "_update_actor", "_accumulate"} & set(vars(model)), label
        assert sum(v for k, v in phases.items() if k != "total") == pytest.approx(phases["total"])
        assert all(v >= 0 for k, v in phases.items() if k != "rest"), f"{label}: a phase counted twice: {phases}"
        assert phases["rest"] > -0.05 * phases["total"], f"{label}: nested phases counted twice: {phases}"
        runner.close()
    assert profile_step.main(["--algos", "CBEAR(halfcheetah.yml)", "--members", "1,2", "--steps", "2",
                              "--batch-size", "4", "--out", str(tmp_path)]) == 0
    with open(tmp_path / "profile_step.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["members"] for r in rows] == ["1", "2"]
    assert all(0 < float(r["gemm_share"]) < 1 and float(r["floor_ms"]) > 0 for r in rows)
    one, two = rows
    assert one["gemm_only_x_k1"] == "" and float(two["gemm_only_x_k1"]) == pytest.approx(
        float(two["gemm_ms"]) / float(one["total_ms"]))
    assert "| CBEAR(halfcheetah.yml) | 2 |" in (tmp_path / "profile_step.md").read_text()


def test_device_cuda_is_for_the_members_sweep_and_needs_cuda(speed, capsys):
    import torch

    with pytest.raises(SystemExit):
        speed.parse_args(["--device", "cuda"])  # the other modes compare with d3rlpy's CPU peers
    assert "--device cuda goes with --members only" in capsys.readouterr().err
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit):
            speed.parse_args(["--members", "--device", "cuda"])
        assert "torch.cuda.is_available() is False" in capsys.readouterr().err


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a GPU (issue 14's GPU sweep)")
def test_members_sweep_on_cuda(speed, tmp_path):
    import torch

    a = speed.parse_args(["--members", "--device", "cuda", "--member-counts", "2", "--algos", "CBEAR(default)",
                          "--blocks", "5", "--block-seconds", "0.001", "--warmup-seconds", "0", "--out", str(tmp_path)])
    rows = speed.run_members_sweep(a, {"mode": "members", "date": "2026-01-01", "commit": "abc", "dirty": False,
                                       "machine": "m", "torch_version": torch.__version__, "torch_threads": 1,
                                       "command": "pytest"}, dataset="Pendulum", batch_size=8)
    assert [r["members"] for r in rows] == [1, 2] and all(r["device"] == "cuda" for r in rows)
    assert all(r["x_floor"] > 0 for r in rows)
    assert (tmp_path / "speed_members_cuda.md").exists() and not (tmp_path / "speed_members.md").exists()


@pytest.mark.slow  # 20 s, and a digest is only comparable on the machine kind that wrote it (float kernels differ)
def test_shipped_configurations_train_as_recorded():
    digests = load_benchmark("config_digests")
    recorded = Path(__file__).resolve().parents[1] / "results" / "config_digests.json"
    assert digests.main(["--check", str(recorded)]) == 0
