"""Each script of examples/ runs end to end with a tiny budget (a subprocess, as a user would run it).

Budgets are a few gradient steps, two 50-step episodes and one evaluation episode, so that each example
finishes in well under a minute on a loaded 2-core machine; what is checked is the exit code and the
files each example promises to write.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.data_fixtures import pendulum_arrays

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
TIMEOUT_S = 240  # a hang fails the test instead of the whole run


def run_example(name: str, *args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["MPLBACKEND"] = "Agg"
    env["MINARI_DATASETS_PATH"] = str(tmp_path / "minari-home")  # never the user's ~/.minari
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert proc.returncode == 0, (
        f"{name} exited {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"
    )
    return proc


@pytest.fixture
def tiny_pendulum_hdf5(tmp_path: Path) -> Path:
    """Two 50-step Pendulum-v1 episodes of random actions, with reference returns, as a D4RL HDF5 file."""
    from sb3_cbear import OfflineDataset

    a = pendulum_arrays(n_episodes=2, steps=50, seed=0)
    dataset = OfflineDataset.from_arrays(
        a["observations"], a["actions"], a["rewards"], a["terminals"], timeouts=a["timeouts"],
        next_observations=a["next_observations"],
        metadata={"env_id": "Pendulum-v1", "random_return": -1300.0, "expert_return": -150.0},
    )
    path = tmp_path / "tiny-pendulum.hdf5"
    dataset.save(path)
    return path


def test_examples_have_docstring_and_budget_flags():
    for path in sorted(EXAMPLES.glob("*.py")):
        text = path.read_text()
        assert text.startswith('"""'), f"{path.name}: no module docstring"
        assert "python examples/" in text, f"{path.name}: the docstring does not say how to run it"
        for flag in ("--steps", "--out"):
            assert flag in text, f"{path.name}: no {flag} flag"


def test_quickstart(tmp_path, tiny_pendulum_hdf5):
    out = tmp_path / "out"
    # A dataset of our own keeps the test small (and independent of the embedded file being installed).
    proc = run_example(
        "quickstart.py", "--steps", "20", "--eval-episodes", "1", "--dataset", str(tiny_pendulum_hdf5),
        "--out", str(out), tmp_path=tmp_path,
    )
    for name in ("cbear", "bear", "hybrid"):
        assert (out / f"{name}-pendulum.zip").is_file()
    for algo in ("CBEAR", "BEAR", "HybridBEAR"):
        assert f"== {algo}:" in proc.stdout
    assert "normalized score" in proc.stdout and "normalized score n/a" not in proc.stdout


def test_quickstart_missing_dataset_exits_2(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    code = (
        "import sys, runpy, sb3_cbear.assets as assets\n"
        "def missing(): raise FileNotFoundError('the embedded dataset is missing (simulated)')\n"
        "assets.default_dataset_path = missing\n"
        f"sys.argv = ['quickstart.py', '--steps', '1', '--out', {str(tmp_path / 'out')!r}]\n"
        f"runpy.run_path({str(EXAMPLES / 'quickstart.py')!r}, run_name='__main__')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert proc.returncode == 2, proc.stderr
    assert "python -m sb3_cbear collect" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_own_dataset_from_arrays(tmp_path):
    out = tmp_path / "out"
    proc = run_example(
        "own_dataset_from_arrays.py", "--steps", "30", "--episodes", "2", "--episode-length", "50",
        "--eval-episodes", "1", "--out", str(out), "--no-progress-bar", tmp_path=tmp_path,
    )
    for name in ("pendulum-swingup.hdf5", "pendulum-swingup.npz", "cbear-pendulum-swingup.zip"):
        assert (out / name).is_file(), name
    assert proc.stdout.count("identical arrays: True") == 2
    assert "transitions:       100" in proc.stdout  # summary(): 2 episodes x 50 steps
    assert "normalized score" in proc.stdout


def test_minari_dataset(tmp_path):
    pytest.importorskip("minari")
    out = tmp_path / "out"
    args = ("--steps", "30", "--episodes", "2", "--episode-length", "50", "--eval-episodes", "1",
            "--out", str(out), "--no-progress-bar")
    proc = run_example("minari_dataset.py", *args, tmp_path=tmp_path)
    dataset_dir = out / "minari-datasets" / "sb3cbear" / "pendulum" / "swingup-v0"
    assert (dataset_dir / "data" / "main_data.hdf5").is_file()
    assert (out / "cbear-minari-pendulum.zip").is_file()
    assert "2 episodes, 100 steps" in proc.stdout
    assert not (tmp_path / "minari-home" / "sb3cbear").exists()  # MINARI_DATASETS_PATH followed --out
    # A second run replaces the dataset the first one left instead of failing on it.
    run_example("minari_dataset.py", *args, tmp_path=tmp_path)


def test_monitoring_callbacks(tmp_path, tiny_pendulum_hdf5):
    import json

    out = tmp_path / "out"
    proc = run_example(
        "monitoring_callbacks.py", "--steps", "30", "--eval-freq", "10", "--eval-episodes", "1",
        "--dataset", str(tiny_pendulum_hdf5), "--out", str(out), "--no-progress-bar", tmp_path=tmp_path,
    )
    png = out / "monitoring.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(png) in proc.stdout
    histories = json.loads((out / "monitoring.json").read_text())
    assert set(histories) == {"classifier_accuracy", "ood_rate", "transitivity", "eval"}
    for name, history in histories.items():
        assert [h["step"] for h in history] == [10, 20, 30], name
    for name in ("classifier_accuracy", "ood_rate", "transitivity"):
        assert all(0.0 <= h["value"] <= 1.0 for h in histories[name] if not np.isnan(h["value"])), name
