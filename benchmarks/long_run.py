"""Long run: 50K gradient steps of CBEAR on the HalfCheetah dataset, resident memory sampled every 5K steps.

The claim checked (issue 3 §6, reliability-tests row "long run"): after the first 5K steps (allocator warm-up, the
neighbor index, optimizer state), resident memory does not grow by more than 5% — no leak per gradient step.

RSS is read from ``/proc/self/statm`` (resident pages × page size) by a callback at every ``--sample-every`` steps.
The result goes to ``benchmarks/results/long_run.json`` with the git commit, machine, date and command
(``common.py``'s provenance, as every benchmark's).

Run (about 25 min on one core at ~28 ms/step)::

    OMP_NUM_THREADS=1 python benchmarks/long_run.py
    # quick check of the script itself:
    python benchmarks/long_run.py --steps 300 --sample-every 100 --dataset tests/... --out /tmp/long_run.json

Exit status 1 when the growth exceeds ``--max-growth``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import sys
import time
from pathlib import Path

# Kept: tests/test_reliability_long_run.py runs this file as a script (``python benchmarks/long_run.py``), where no
# package is known, and imports it as benchmarks.long_run; common.py is found beside it in both.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def default_dataset() -> Path | None:
    """halfcheetah-medium.hdf5 in $SB3_CBEAR_DATASETS or shared/datasets beside the checkout; None if there is none."""
    try:
        path = Path(common.dataset_file("halfcheetah"))
    except FileNotFoundError:  # a fresh clone has no shared/
        return None
    return path if path.is_file() else None


def rss_bytes() -> int:
    """Resident set size of this process, from /proc/self/statm."""
    with open("/proc/self/statm") as handle:
        resident_pages = int(handle.read().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--sample-every", type=int, default=5_000)
    parser.add_argument("--dataset", type=Path, default=None,
                        help="default: halfcheetah-medium.hdf5 in $SB3_CBEAR_DATASETS or shared/datasets beside the checkout")
    parser.add_argument("--env-id", default=None, help="attach this env (default: spaces from the dataset)")
    parser.add_argument("--max-growth", type=float, default=0.05, help="allowed RSS growth after the first sample")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "long_run.json")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(args.threads)
    from sb3_cbear import CBEAR

    samples: list[dict] = []
    t0 = time.time()

    class RSSCallback(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % args.sample_every == 0:
                samples.append(
                    {"step": self.num_timesteps, "rss_mb": rss_bytes() / 2**20, "elapsed_s": round(time.time() - t0, 1)}
                )
                print(f"step {self.num_timesteps}: RSS {samples[-1]['rss_mb']:.1f} MB, {samples[-1]['elapsed_s']} s",
                      flush=True)
            return True

    rss_start = rss_bytes()
    if args.dataset is None:  # looked up only when needed: a fresh clone has no shared/ (and the tests pass --dataset)
        args.dataset = default_dataset() or Path(common.dataset_file("halfcheetah"))  # the latter says what is missing
    model = CBEAR("MlpPolicy", args.env_id, dataset=str(args.dataset), seed=args.seed, device="cpu")
    rss_after_setup = rss_bytes()
    t0 = time.time()
    model.learn(args.steps, callback=RSSCallback(), log_interval=args.sample_every)
    wall = time.time() - t0

    reference = samples[0]["rss_mb"] if samples else rss_after_setup / 2**20
    peak_after = max((s["rss_mb"] for s in samples[1:]), default=reference)
    growth = (peak_after - reference) / reference
    passed = growth <= args.max_growth
    commit, dirty = common.git_commit()
    result = {
        "benchmark": "long_run",
        "claim": f"RSS growth after the first {args.sample_every} steps <= {args.max_growth:.0%}",
        "passed": passed,
        "steps": args.steps,
        "sample_every": args.sample_every,
        "rss_mb_at_start": rss_start / 2**20,
        "rss_mb_after_setup": rss_after_setup / 2**20,
        "rss_mb_reference": reference,
        "rss_mb_peak_after_reference": peak_after,
        "growth": growth,
        "max_rss_mb_getrusage": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "samples": samples,
        "wall_s": wall,
        "ms_per_step": 1000 * wall / max(args.steps, 1),
        "dataset": str(args.dataset),
        "git_commit": commit,
        "git_dirty": dirty,
        "machine": common.machine(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "date": common.utc_now(),
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(f"growth {growth:+.2%} ({'ok' if passed else 'FAILED'}); wrote {args.out}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
