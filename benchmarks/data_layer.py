"""Numbers of the offline data layer (issue 5): load time, peak memory, sampling speed.

- load time of ``halfcheetah-medium.hdf5`` (100K transitions): median over repeats (target < 2 s);
- peak memory of loading a synthetic 1M-transition HalfCheetah-shaped HDF5 file, measured in a fresh
  subprocess as (peak RSS after loading - RSS before loading) / raw array bytes (target <= 1.3);
- ``OfflineReplayBuffer.sample(256)`` vs SB3's ``ReplayBuffer.sample(256)`` on the same data, timed in
  interleaved blocks (``timing.interleaved_blocks``), median of the blocks (target: at least as fast);
- for information: ``NeighborIndex`` build time on the 100K HalfCheetah states (z-scored, ε = 0.01) and
  ``partners`` time at batch 256.

Run: ``python -m benchmarks.data_layer`` (from the repository root). Writes
``benchmarks/results/data_layer.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from . import common
from .timing import interleaved_blocks

ROOT = Path(__file__).resolve().parents[1]
RESULT = ROOT / "benchmarks" / "results" / "data_layer.json"

# Runs in a fresh interpreter so that nothing else held in memory blurs the peak.
_MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, sys
    def status(field):
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    from sb3_cbear.data import load_dataset
    before_rss = status("VmRSS")
    ds = load_dataset(sys.argv[1])
    peak = status("VmHWM")
    raw = sum(a.nbytes for a in ds.arrays().values())
    print(json.dumps({"rss_before": before_rss, "peak_after": peak, "raw_bytes": raw, "n": len(ds)}))
    """
)


def bench_load(path: Path, repeats: int) -> dict:
    """Median wall time of ``load_dataset(path)``."""
    from sb3_cbear.data import load_dataset

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        load_dataset(path)
        times.append(time.perf_counter() - start)
    return {"file": str(path.resolve()), "repeats": repeats, "median_s": statistics.median(times), "all_s": times}


def bench_memory(n: int) -> dict:
    """Peak memory of loading a synthetic n-transition HalfCheetah-shaped (17 / 6 dims) HDF5 file."""
    import h5py
    import numpy as np

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "synthetic.hdf5"
        rng = np.random.default_rng(0)
        timeouts = np.zeros(n, bool)
        timeouts[999::1000] = True
        timeouts[-1] = True
        with h5py.File(path, "w") as f:  # written in slices so this process stays small too
            for key, width in (("observations", 17), ("next_observations", 17), ("actions", 6)):
                d = f.create_dataset(key, shape=(n, width), dtype=np.float32)
                for s in range(0, n, 100_000):
                    d[s : s + 100_000] = rng.uniform(-1, 1, size=(min(100_000, n - s), width)).astype(np.float32)
            f["rewards"] = rng.normal(size=n).astype(np.float32)
            f["terminals"] = np.zeros(n, bool)
            f["timeouts"] = timeouts
            f.attrs["env_id"] = "HalfCheetah-v5"
        out = subprocess.run(
            [sys.executable, "-c", _MEMORY_SCRIPT, str(path)], cwd=ROOT, capture_output=True, text=True, check=True
        )
    numbers = json.loads(out.stdout.strip().splitlines()[-1])
    extra = numbers["peak_after"] - numbers["rss_before"]
    return {
        "transitions": numbers["n"],
        "raw_array_bytes": numbers["raw_bytes"],
        "peak_rss_increase_bytes": extra,
        "ratio_to_raw": extra / numbers["raw_bytes"],
        "method": "fresh subprocess: VmHWM after load_dataset minus VmRSS before it (after imports)",
    }


def bench_sampling(path: Path, batch_size: int, blocks: int, calls: int) -> dict:
    """Per-call time of our sample vs SB3's, interleaved blocks of ``calls`` calls each."""
    import numpy as np
    import torch as th
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_cbear.data import NeighborIndex, OfflineReplayBuffer, load_dataset

    ds = load_dataset(path)
    # float32 observation Box for both, so SB3 is not slowed by the float64 of MuJoCo's space.
    obs_space = spaces.Box(-np.inf, np.inf, (ds.observation_dim,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (ds.action_dim,), np.float32)
    mean, std = ds.observation_mean_std()
    ours = OfflineReplayBuffer.from_dataset(ds, obs_space, act_space, obs_mean=mean, obs_std=std)
    sb3 = ReplayBuffer(len(ds), obs_space, act_space, device="cpu", handle_timeout_termination=True)
    sb3.observations[:] = ours.observations
    sb3.next_observations[:] = ours.next_observations
    sb3.actions[:] = ours.actions
    sb3.rewards[:] = ours.rewards
    sb3.dones[:] = ours.dones
    sb3.timeouts[:] = ours.timeouts
    sb3.full = True

    def per_call(fn, n: int = calls) -> float:
        start = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - start) / n

    ours_fn, sb3_fn = (lambda: ours.sample(batch_size)), (lambda: sb3.sample(batch_size))
    per_call(ours_fn), per_call(sb3_fn)  # warm-up
    # interleaved blocks, the order rotated each round (timing.py); runners give ms per call
    runners = {"ours": lambda n: per_call(ours_fn, n) * 1e3, "sb3": lambda n: per_call(sb3_fn, n) * 1e3}
    ms, _ = interleaved_blocks(runners, block_steps={"ours": calls, "sb3": calls}, rounds=blocks)
    ours_t, sb3_t = [t / 1e3 for t in ms["ours"]], [t / 1e3 for t in ms["sb3"]]

    start = time.perf_counter()
    index = NeighborIndex(ours.observations[:, 0], epsilon=0.01, max_neighbors=16)
    build_s = time.perf_counter() - start
    idx = ours.sample_indices(batch_size)
    partners_t = statistics.median(per_call(lambda: index.partners(idx)) for _ in range(blocks))
    return {
        "batch_size": batch_size,
        "blocks": blocks,
        "calls_per_block": calls,
        "torch_threads": th.get_num_threads(),
        "ours_median_us": statistics.median(ours_t) * 1e6,
        "sb3_median_us": statistics.median(sb3_t) * 1e6,
        "speedup": statistics.median(sb3_t) / statistics.median(ours_t),
        "neighbor_index": {
            "rows": len(ds),
            "dims": ds.observation_dim,
            "epsilon": 0.01,
            "max_neighbors": 16,
            "build_s": build_s,
            "coverage": index.coverage,
            "partners_median_us": partners_t * 1e6,
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--file", type=Path, default=None,
                        help="the 100K HalfCheetah file (default: halfcheetah-medium.hdf5 in $SB3_CBEAR_DATASETS or "
                        "shared/datasets beside the checkout)")
    parser.add_argument("--load-repeats", type=int, default=7)
    parser.add_argument("--memory-transitions", type=int, default=1_000_000)
    parser.add_argument("--blocks", type=int, default=15)
    parser.add_argument("--calls", type=int, default=500)
    parser.add_argument("--out", type=Path, default=RESULT)
    args = parser.parse_args()
    if args.file is None:
        args.file = Path(common.dataset_file("halfcheetah"))
    commit, dirty = common.git_commit()

    results = {
        "benchmark": "data_layer",
        "git_commit": commit,
        "git_dirty": dirty,
        "date": common.utc_now(),
        "machine": common.machine(),
        "load_average": common.load_average(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "load": bench_load(args.file, args.load_repeats),
        "memory": bench_memory(args.memory_transitions),
        "sampling": bench_sampling(args.file, 256, args.blocks, args.calls),
    }
    results["targets"] = {
        "load_under_2s": results["load"]["median_s"] < 2.0,
        "memory_at_most_1.3x": results["memory"]["ratio_to_raw"] <= 1.3,
        "sample_at_least_sb3_speed": results["sampling"]["speedup"] >= 1.0,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
