"""README.md's numbers must be generated: its generated blocks are ``benchmarks/readme_tables.py``'s output.

(Moved from ``tests/test_readme.py``, which keeps the check that README's commands are the ones CI runs.)
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_readme_generated_blocks_are_up_to_date():
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "readme_tables.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr


def test_speed_block_shows_halfcheetah_rows_only(tmp_path, monkeypatch):
    """Walker2d has HalfCheetah's (17, 6) shapes: the README's speed table must pick its rows by dataset name."""
    import csv
    import importlib.util

    spec = importlib.util.spec_from_file_location("readme_tables", REPO / "benchmarks" / "readme_tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    fields = ["dataset", "obs_dim", "batch_size", "algo", "impl", "ms_median", "gflops_per_step", "x_floor", "command",
              "commit", "date", "machine", "torch_version", "torch_threads"]
    with open(tmp_path / "speed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for ds in ("HalfCheetah", "Walker2d"):
            w.writerow({"dataset": ds, "obs_dim": "17", "batch_size": "256", "algo": f"CBEAR-{ds}", "impl": "sb3-cbear",
                        "ms_median": "1.0", "gflops_per_step": "1.3", "x_floor": "2.0", "command": "x", "commit": "c",
                        "date": "d", "machine": "m", "torch_version": "2.13.0", "torch_threads": "1"})
    monkeypatch.setattr(tables, "RESULTS", str(tmp_path))
    block = tables.speed_block()
    assert "CBEAR-HalfCheetah" in block and "CBEAR-Walker2d" not in block
