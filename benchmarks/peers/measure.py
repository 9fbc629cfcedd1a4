"""Measure d3rlpy 2.8.1's BEAR, CQL, IQL and TD3+BC: ms/step, x floor, peak RSS.

Main-env script; creates the peer venv when needed and runs
``benchmarks/peers/d3rlpy_step.py`` in it, one subprocess per (round, algo),
alternating the order across rounds (noisy shared machine)::

    python benchmarks/peers/measure.py                      # HalfCheetah shapes, batch 256, 1 thread
    python benchmarks/peers/measure.py --obs-dim 11 --act-dim 3 --rounds 3 --json out.jsonl

The floor is computed inside each peer subprocess (same torch 2.13 CPU, same
thread count, at that step's own GEMM shapes). With ``--recheck-floor`` the
sgemm rate is also re-measured here in the main env at the GEMM shapes the
peer reported, as a cross-check of the two environments.

``run_peer(...)`` is the function speed.py can import to get one peer row
(returns None when the peer venv cannot be made).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from make_venv import ensure_peer_venv, peer_python  # noqa: E402

STEP_SCRIPT = HERE / "d3rlpy_step.py"
ALGOS = ["bear", "cql", "iql", "td3bc"]


def run_peer(algo: str, obs_dim: int, act_dim: int, batch_size: int = 256, blocks: int = 5,
             block_steps: int = 50, warmup: int = 20, threads: int = 1, flops: bool = True,
             extra: list[str] | None = None, timeout: float = 1800) -> dict | None:
    """One peer row (the JSON dict of d3rlpy_step.py), or None when peers are unavailable."""
    if not ensure_peer_venv(quiet=True):
        return None
    cmd = [str(peer_python()), str(STEP_SCRIPT), "--algo", algo, "--obs-dim", str(obs_dim),
           "--act-dim", str(act_dim), "--batch-size", str(batch_size), "--blocks", str(blocks),
           "--block-steps", str(block_steps), "--warmup", str(warmup), "--threads", str(threads)]
    if flops:
        cmd.append("--flops")
    cmd += extra or []
    env = {**__import__("os").environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if r.returncode != 0:
        print(f"[peers] {algo} failed:\n{r.stderr[-3000:]}", file=sys.stderr)
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algos", default=",".join(ALGOS))
    ap.add_argument("--obs-dim", type=int, default=17)
    ap.add_argument("--act-dim", type=int, default=6)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--block-steps", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--recheck-floor", action="store_true")
    ap.add_argument("--json", help="append every row as a JSON line to this file")
    a = ap.parse_args()
    algos = a.algos.split(",")
    if not ensure_peer_venv():
        print("[peers] d3rlpy peers unavailable; nothing to measure")
        return 1
    rows: dict[str, list[dict]] = {k: [] for k in algos}
    for rnd in range(a.rounds):
        order = algos if rnd % 2 == 0 else algos[::-1]
        for algo in order:
            row = run_peer(algo, a.obs_dim, a.act_dim, a.batch_size, a.blocks, a.block_steps,
                           a.warmup, a.threads)
            if row is None:
                continue
            row["round"] = rnd
            if a.recheck_floor:
                import flops as fl

                shapes = Counter({tuple(s[:7]): s[7] for s in row["gemm_shapes"]})
                rate = fl.sgemm_rate(shapes, threads=a.threads)
                row["main_env_sgemm_gflops"] = round(rate / 1e9, 2)
                row["main_env_x_floor"] = round(row["median_ms"] / (row["flops_per_step"] / rate * 1e3), 3)
            rows[algo].append(row)
            print(f"  round {rnd} {algo:6s} {row['median_ms']:8.2f} ms/step  {row['x_floor']:.2f}x floor"
                  + (f" (main env {row['main_env_x_floor']:.2f}x)" if a.recheck_floor else "")
                  + f"  rss {row['peak_rss_mb']:.0f} MB", flush=True)
            if a.json:
                with open(a.json, "a") as f:
                    f.write(json.dumps(row) + "\n")
    print(f"\nd3rlpy 2.8.1, obs {a.obs_dim}, act {a.act_dim}, batch {a.batch_size}, {a.threads} thread(s), "
          f"{a.blocks}x{a.block_steps} steps, median over rounds")
    print(f"{'algo':7s} {'ms/step':>8s} {'sample':>7s} {'update':>7s} {'GFLOP':>6s} {'floor ms':>8s} "
          f"{'x floor':>7s} {'sgemm GF/s':>10s} {'RSS MB':>7s}")
    for algo, rs in rows.items():
        if not rs:
            print(f"{algo:7s} (failed)")
            continue
        med = lambda k, rs=rs: statistics.median(r[k] for r in rs)  # noqa: E731
        print(f"{algo:7s} {med('median_ms'):8.2f} {med('median_sample_ms'):7.2f} {med('median_update_ms'):7.2f} "
              f"{med('flops_per_step') / 1e9:6.2f} {med('floor_ms'):8.2f} {med('x_floor'):7.2f} "
              f"{med('sgemm_gflops'):10.1f} {max(r['peak_rss_mb'] for r in rs):7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
