"""benchmarks/clone_decay.py: option parsing and one tiny end-to-end run on a Hopper-shaped file (no shared data)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from bench_modules import load_benchmark

clone_decay = load_benchmark("clone_decay")


def test_options_are_checked():
    assert clone_decay.parse_options(["weight_decay=1.0"])["weight_decay"] == 1.0
    assert clone_decay.parse_options([])["weight_decay"] == 0.0
    with pytest.raises(SystemExit, match="--option 'weight_decy=1': expected key=value with key one of weight_decay"):
        clone_decay.parse_options(["weight_decy=1"])


def test_tiny_run_writes_its_curve_and_provenance(tmp_path):
    rng = np.random.default_rng(0)
    with h5py.File(tmp_path / "hopper-medium.hdf5", "w") as f:  # Hopper-v5's shapes: 11-D states, 3-D actions
        f["observations"] = rng.normal(size=(64, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(64, 3)).astype(np.float32)
    argv = ["--dataset", "hopper", "--option", "steps=4", "--option", "weight_decay=1.0", "--evaluations", "2",
            "--episodes", "1", "--data-dir", str(tmp_path), "--out-dir", str(tmp_path / "out")]
    result = clone_decay.main(argv)
    assert [point["step"] for point in result["curve"]] == [2, 4]
    written = json.loads((tmp_path / "out" / "hopper_steps-4_weight_decay-1.0_42.json").read_text())
    assert written["options"]["weight_decay"] == 1.0 and written["curve"] == result["curve"]
    for key in ("command", "git_commit", "machine", "date", "load_average"):
        assert key in written
