"""README.md is what users copy: its commands must be the ones CI runs, and its numbers must be generated."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _bash_blocks(text: str) -> list[str]:
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", text, re.S)]


def test_ci_runs_the_readme_install_and_test_commands():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    install, run, test = _bash_blocks(readme)[:3]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert install in ci, f"README's install command {install!r} is not a line of .ci/run"
    assert test in ci, f"README's test command {test!r} is not a line of .ci/run"
    assert run == "python -m sb3_cbear train"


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
