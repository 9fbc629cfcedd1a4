"""Where one gradient step's time goes: by phase (process time) and by kind of operation (torch.profiler), beside the
step's GEMM floor (issue 14, part 5).

Run::

    python -m benchmarks.profile_step             # CBEAR (default, halfcheetah.yml), BEAR, HybridBEAR at K = 1 and 5
    python -m benchmarks.profile_step --algos "CBEAR(default)" --members 1,2,5,10 --steps 40

Writes ``benchmarks/results/profile_step.csv`` and ``profile_step.md`` (generated; do not edit).

What is measured (HalfCheetah shapes (17, 6), batch 256 per member, synthetic data as in ``speed.py``, one thread):

* **Phases**: exclusive process time (``time.process_time``, so time the OS gives other jobs is not counted) of the step's
  pieces, by wrapping the model's own methods on the instance: sampling (``_minibatch_indices`` and the buffer's
  ``get_samples``), the critic update (``_update_critic``: TD target, forward, backward, Adam), the constraint's models
  (CBEAR and HybridBEAR: ``_update_classifier``, the pairs and the classifier's step; BEAR and HybridBEAR: the VAE
  update, the MMD and the multiplier, ``mmd_constraint.*``), the actor's loss (CBEAR: its actor objective's ``loss``),
  the actor's update (backward and Adam, ``_update_actor``), the target networks (``_update_targets``), the logged
  statistics (``_accumulate``); "rest" is the step minus those (e.g. BEAR's and HybridBEAR's actor sampling and Q
  term). With a policy delay d (CBEAR's "td3" backbone: 2) every phase is the mean over d consecutive steps, so the
  delayed updates count once per d steps, as in training.
* **Kinds**: self CPU time of every operator in ``torch.profiler`` over the same number of steps, summed as GEMM
  (``aten::mm / addmm / bmm / baddbmm``), optimizer (``Optimizer.*``, ``_fused_adam*``, ``_foreach_*``) and
  everything else (elementwise work, copies, autograd bookkeeping, Python-side dispatch).
* **Floor**: ``speed.floor_of``: the step's FLOPs at this core's sgemm rate for its own GEMM shapes (operands hot
  in cache). "GEMMs ÷ floor" is the profiled GEMM time over that floor: how much slower the step's GEMMs run in
  the step than alone.
* **GEMMs only ÷ K = 1** (K > 1): the K-member step's profiled GEMM time over the single model's whole step: the
  "× K = 1" a K-member step would reach if everything but its GEMMs, as they run inside the step, cost nothing.
  Issue 14's CPU goal (K = 5 at ≤ 3.5× K = 1) is out of reach wherever this is near or above 3.5.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

from . import common, speed

HERE = Path(__file__).resolve().parent

ALGOS = ["CBEAR(default)", "CBEAR(halfcheetah.yml)", "BEAR(m=10)", "HybridBEAR"]
PHASES = ["sample", "critic", "constraint", "actor_loss", "actor_update", "targets", "logging", "rest"]
# (phase, owner attribute or "" for the model itself, method name)
WRAPPED = [
    ("sample", "", "_minibatch_indices"), ("sample", "replay_buffer", "get_samples"),
    ("critic", "", "_update_critic"),
    ("constraint", "", "_update_classifier"),
    ("constraint", "mmd_constraint", "update_behavior_model"), ("constraint", "mmd_constraint", "distance"),
    ("constraint", "mmd_constraint", "update_multiplier"),
    ("actor_loss", "_objective", "loss"),  # CBEAR's actor objective (cbear/objectives.py)
    ("actor_update", "", "_update_actor"),
    ("targets", "", "_update_targets"),
    ("logging", "", "_accumulate"),
]
GEMMS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"}


def _kind(op: str) -> str:
    if op in GEMMS:
        return "gemm"
    if op.startswith("Optimizer.") or "_fused_adam" in op or op.startswith("aten::_foreach_"):
        return "optimizer"
    return "other"


def phase_times(model, steps: int, batch_size: int) -> dict[str, float]:
    """Process ms per step of each phase over ``steps`` steps (wrappers on the instance, removed afterwards)."""
    spent: dict[str, float] = defaultdict(float)
    open_calls: list[list[float]] = []  # per wrapped call in progress: [time spent in wrapped calls inside it]
    patched = []
    for phase, owner_name, method in WRAPPED:
        owner = getattr(model, owner_name, None) if owner_name else model
        if owner is None or not hasattr(owner, method):
            continue
        original = getattr(owner, method)

        @functools.wraps(original)
        def timed(*args, _original=original, _phase=phase, **kwargs):
            # Exclusive time: a wrapped call inside another (HybridBEAR's actor loss calls the MMD) counts for its
            # own phase only, so the phases add up to the step.
            t0 = time.process_time()
            open_calls.append([0.0])
            try:
                return _original(*args, **kwargs)
            finally:
                elapsed = time.process_time() - t0
                spent[_phase] += elapsed - open_calls.pop()[0]
                if open_calls:
                    open_calls[-1][0] += elapsed

        setattr(owner, method, timed)
        patched.append((owner, method))
    try:
        t0 = time.process_time()
        model.train(steps, batch_size)
        total = time.process_time() - t0
    finally:
        for owner, method in patched:
            delattr(owner, method)  # the instance attribute only: the class's method shows through again
    out = {p: spent[p] * 1e3 / steps for p in PHASES if p != "rest"}
    out["rest"] = total * 1e3 / steps - sum(out.values())
    out["total"] = total * 1e3 / steps
    return out


def kind_times(model, steps: int, batch_size: int) -> dict[str, float]:
    """Self CPU ms per step by kind of operator (torch.profiler) over ``steps`` steps."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(steps, batch_size)
    kinds: Counter = Counter()
    for event in prof.key_averages():
        kinds[_kind(event.key)] += event.self_cpu_time_total
    return {k: kinds[k] / 1e3 / steps for k in ("gemm", "optimizer", "other")}


def measure(label: str, count: int, steps: int, batch_size: int, data, threads: int) -> dict:
    runner = speed.MembersRunner(label, data, batch_size, count)
    try:
        model = runner.model
        cycle = speed.update_cycle(model)
        steps = max(cycle, steps // cycle * cycle)  # whole cycles of the delayed update
        model.train(2 * cycle, batch_size)  # warm-up
        row = {"algo": label, "members": count, "steps": steps, "loadavg_1m": common.load_average()[0]}
        row.update({f"{k}_ms": v for k, v in phase_times(model, steps, batch_size).items()})
        row.update({f"{k}_ms": v for k, v in kind_times(model, steps, batch_size).items()})
        row.update(speed.floor_of(model, batch_size, threads))
        row["x_floor"] = row["total_ms"] / row["floor_ms"]
        row["gemm_share"] = row["gemm_ms"] / (row["gemm_ms"] + row["optimizer_ms"] + row["other_ms"])
        row["gemm_x_floor"] = row["gemm_ms"] / row["floor_ms"]
        return row
    finally:
        runner.close()


COLUMNS = ["algo", "members", "steps", "total_ms", *[f"{p}_ms" for p in PHASES], "gemm_ms", "optimizer_ms",
           "other_ms", "gemm_share", "flops_per_step", "sgemm_gflops", "floor_ms", "x_floor", "gemm_x_floor",
           "gemm_only_x_k1", "loadavg_1m"]


def render(rows: list[dict], meta: dict) -> str:
    f = speed._fmt
    lines = ["# Where a gradient step's time goes", "",
             f"Generated by `benchmarks/profile_step.py`; do not edit. Commit `{meta['commit']}`"
             f"{' (dirty working tree)' if meta['dirty'] else ''}, {meta['date']}.", "",
             f"Machine: {meta['machine']}; torch {meta['torch_version']}, 1 thread.", "",
             f"Command: `{meta['command']}`", "",
             f"HalfCheetah shapes (17, 6), batch {meta['batch_size']} per member. Process ms per step (the mean over whole "
             "cycles of the delayed policy update). Phases by wrapping the model's methods; kinds by torch.profiler's self "
             "CPU time (profiling adds its own overhead, so kinds sum above the phases' total); floor = FLOPs at this core's "
             "sgemm rate for the step's own GEMM shapes; GEMMs only ÷ K = 1: the K-member step's GEMM time over the single "
             "model's whole step, the least × K = 1 reachable if all but the GEMMs were free.", "",
             "| algo | K | ms / step | " + " | ".join(PHASES) + " | GEMM | optimizer | other | GEMM share | floor | "
             "× floor | GEMMs ÷ floor | GEMMs only ÷ K = 1 | load |",
             "|" + "---|" * (len(PHASES) + 13)]
    for r in rows:
        lines.append("| " + " | ".join([r["algo"], str(r["members"]), f(r["total_ms"], 1),
                                         *[f(r[f"{p}_ms"], 2) for p in PHASES], f(r["gemm_ms"], 1),
                                         f(r["optimizer_ms"], 2), f(r["other_ms"], 1), f(r["gemm_share"]),
                                         f(r["floor_ms"], 1), f(r["x_floor"]), f(r["gemm_x_floor"]),
                                         f(r.get("gemm_only_x_k1")), f(r["loadavg_1m"], 1)]) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algos", type=lambda s: s.split(","), default=ALGOS)
    ap.add_argument("--members", type=lambda s: [int(v) for v in s.split(",")], default=[1, 5])
    ap.add_argument("--steps", type=int, default=20, help="steps per measurement (each of phases and kinds)")
    ap.add_argument("--batch-size", type=int, default=speed.SHAPE_BATCH)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    a = ap.parse_args(argv)
    unknown = [x for x in a.algos if x not in speed.OURS]
    if unknown:
        ap.error(f"unknown --algos {unknown}; choose from {list(speed.OURS)}")
    torch.set_num_threads(1)
    commit, dirty = common.git_commit()
    meta = {"commit": commit, "dirty": dirty, "date": common.utc_now(), "machine": common.machine(),
            "torch_version": torch.__version__, "batch_size": a.batch_size,
            "command": " ".join(["python", "-m", "benchmarks.profile_step", *(argv if argv is not None else sys.argv[1:])])}
    data = speed.make_dataset(*speed.DATASETS[speed.SWEEP_DATASET])
    rows = []
    for label in a.algos:
        for count in a.members:
            row = measure(label, count, a.steps, a.batch_size, data, threads=1)
            single = next((r for r in rows if r["algo"] == label and r["members"] == 1), None)
            if single is not None and count > 1:
                row["gemm_only_x_k1"] = row["gemm_ms"] / single["total_ms"]
            rows.append(row)
            print(f"  {label:24s} K={count:2d}: {row['total_ms']:7.1f} ms/step, GEMM share {row['gemm_share']:.2f}, "
                  f"x floor {row['x_floor']:.2f}", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "profile_step.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*COLUMNS, "commit", "dirty", "date", "machine", "command"])
        w.writeheader()
        for r in rows:
            w.writerow({**{c: r.get(c) for c in COLUMNS}, **{k: meta[k] for k in ("commit", "dirty", "date",
                                                                                 "machine", "command")}})
    (a.out / "profile_step.md").write_text(render(rows, meta))
    print(f"wrote {a.out / 'profile_step.csv'} and profile_step.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
