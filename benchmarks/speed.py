"""Speed and scaling of one gradient step: ours (BEAR, HybridBEAR, CBEAR) beside d3rlpy 2.8.1's BEAR, CQL, IQL, TD3+BC.

Run::

    python -m benchmarks.speed --quick     # < 5 min: HalfCheetah shapes, batch 256 (+ peers, memory), ours also at 64 / 1024
    python -m benchmarks.speed             # full: batch sweep 64..4096 (HalfCheetah shapes) + the five datasets' shapes at 256
    python -m benchmarks.speed --mmd-sweep # BEAR at N = 2..40 MMD samples per state (HalfCheetah, batch 256): what grows
    python -m benchmarks.speed --members   # seeds in parallel: K = 1, 2, 5, 10 stacked members per step (issue 14)

Writes ``benchmarks/results/speed.csv`` (one row per algorithm x shape x batch, with commit, dirty flag, machine,
date, torch threads, command line and ``mode``), ``speed.png`` (ms/step against batch, log-log) and ``speed.md``
(the printed tables as markdown, generated).

What is measured
----------------
* **ms/step**: wall time of ``model.train(k, batch)`` (index sampling + batch gather + one full train step of every
  network; d3rlpy's rows likewise time ``sample_transition_batch`` + ``update``), per block of k steps; median and
  IQR over >= 5 blocks after a warm-up. Data: synthetic, 10K rows (standard normal observations and rewards,
  actions uniform in [-1, 1], a timeout every 1000 rows), the five datasets' (obs, act) sizes, no file needed.
  Synthetic states are spread out, so CBEAR's ε-neighbor index finds (almost) no partners: "neighbor" pairing
  then falls back to the policy pair for (almost) every state (``neighbor_pair_rate`` column).
* **Interleaving** (noisy shared machine): all our models of one (shape, batch) cell live in this process; each d3rlpy
  peer lives in a persistent worker subprocess of its own venv (``benchmarks/.peer-venv``; ``peers/protocol.py``,
  building the algorithm with ``peers/d3rlpy_step.py``'s own functions). Every round runs one block of every
  algorithm, ours and peers alike, in an order rotated each round, so every algorithm sees the same load
  (``timing.interleaved_blocks``). Every ratio (CBEAR / BEAR, ours / d3rlpy) is the median over rounds of the
  ratio of the two blocks of the same round (``timing.paired_ratio``).
* **Matched settings**: hidden [256, 256] for actor and critics, 2 critics, same batch, Adam; BEAR: VAE 750-750,
  10 target samples, λ = 0.75, laplacian σ = 20, timed after warm-up (``warmup_steps=0`` on both sides). Our BEAR
  runs with 4 MMD samples (d3rlpy's default; the "ours / d3rlpy BEAR" ratio is 4 vs 4) and 10 (the authors' and
  our default). HybridBEAR and CBEAR use their defaults (HybridBEAR: 10 MMD samples).
* **FLOPs / × floor**: ``benchmarks/flops.py``: ``profile_step`` (FlopCounterMode) around one ``train(1, batch)``;
  floor = FLOPs / sgemm rate measured with torch.mm/bmm at the step's own GEMM shapes, same thread count;
  × floor = measured ms / floor ms.
* **Peak memory**: a fresh subprocess per algorithm: peak RSS (VmHWM, see ``peers.protocol.peak_rss_mb``) after the
  imports and the dataset (base) and after building the model and N train steps (peak); both are reported, and
  peak - base.
* **Slope**: ``np.polyfit(log batch, log ms, 1)`` per algorithm over the batch sweep (HalfCheetah shapes).
* **Members** (``--members``, ``speed_members.csv`` / ``speed_members.md``): K seeds of one configuration trained as
  the K members of one member-batched run (``sb3_cbear.common.stacking``; HalfCheetah shapes, batch 256 per member).
  Per algorithm, one runner per K (K = 1 is the ordinary single model; K > 1 the stacked engine), timed in the same
  interleaved rounds; "× K = 1" is the paired ratio of a K-member step to the single model's step, "per seed" that
  divided by K, "× floor" the step's time over its own FLOP floor (the stacked step's FLOPs, its own GEMM shapes).
* **MMD samples** (``--mmd-sweep``, ``speed_mmd.csv``): BEAR's per-state cost in N, the number of MMD samples: the
  kernel is O(B·N²·A) elementwise work (which FlopCounterMode does not count: it counts GEMMs) and the VAE decoder and
  actor draw B·N samples (GEMMs, linear in N). The log-log slope of ms/step against N says which dominates.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import gc
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from . import common
from .peers.protocol import PEERS, PeerPool, peak_rss_mb, thread_env
from .timing import interleaved_blocks, paired_ratio, quantiles, steps_for, train_ms_per_step, warm_up

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"

DATASETS: dict[str, tuple[int, int]] = {
    "Pendulum": (3, 1),
    "MountainCarContinuous": (2, 1),
    "HalfCheetah": (17, 6),
    "Hopper": (11, 3),
    "Walker2d": (17, 6),
}
SWEEP_DATASET = "HalfCheetah"
SHAPE_BATCH = 256
FULL_BATCHES = [64, 128, 256, 512, 1024, 2048, 4096]
QUICK_BATCHES = [64, 256, 1024]
DATASET_SIZE = 10_000
EPISODE_LENGTH = 1000

# label -> (class name, constructor kwargs beyond the shared ones)
OURS: dict[str, tuple[str, dict]] = {
    "BEAR(m=4)": ("BEAR", {"warmup_steps": 0, "n_mmd_samples": 4}),
    "BEAR(m=10)": ("BEAR", {"warmup_steps": 0, "n_mmd_samples": 10}),
    "HybridBEAR": ("HybridBEAR", {}),
    # The default since issue 13 (classifier-filtered cloning, k-NN dataset pairs) and the paper's form as every
    # earlier speed row measured it (Eq. 7 + Appendix A.4's Q term, ε-neighbor or policy pairs).
    "CBEAR(default)": ("CBEAR", {}),
    "CBEAR(neighbor)": ("CBEAR", {"pairing": "neighbor", "actor_objective": "eq7", "q_weight": 1.0}),
    "CBEAR(policy)": ("CBEAR", {"pairing": "policy", "actor_objective": "eq7", "q_weight": 1.0}),
    # the packaged halfcheetah.yml's form (the "td3" backbone: TD3+BC with the classifier's batch-normalized cloning
    # weights), which the HalfCheetah returns cells train; its learning rate (1e-3) changes no operation of the step
    "CBEAR(halfcheetah.yml)": ("CBEAR", {"backbone": "td3", "partners_in_batch": True, "actor_max_grad_norm": None,
                                         "critic_max_grad_norm": None}),
}
VAE_ALGOS = {"BEAR", "HybridBEAR"}
BEAR_BASELINES = ("BEAR(m=10)", "BEAR(m=4)")
MATCHED_PEER = {"BEAR(m=4)": "d3rlpy BEAR(m=4)"}  # like-for-like pairs for the "ours / d3rlpy" column
MMD_SWEEP = [2, 4, 10, 20, 40]  # BEAR's MMD samples per state in --mmd-sweep (authors: 10; d3rlpy: 4)
MEMBER_COUNTS = [1, 2, 5, 10]  # --members: K stacked seeds per step (issue 14's sweep)
MEMBER_ALGOS = ["CBEAR(default)", "CBEAR(halfcheetah.yml)", "BEAR(m=10)", "HybridBEAR"]

CSV_COLUMNS = [
    "mode", "date", "commit", "dirty", "machine", "torch_version", "torch_threads", "command",
    "dataset", "obs_dim", "act_dim", "batch_size", "algo", "impl", "settings",
    "blocks", "block_steps", "warmup_steps", "ms_median", "ms_q25", "ms_q75", "ms_iqr", "ms_blocks",
    "flops_per_step", "gflops_per_step", "sgemm_gflops", "floor_ms", "x_floor",
    "speedup_vs_bear10", "speedup_vs_bear4", "ratio_vs_d3rlpy", "d3rlpy_peer",
    "loglog_slope", "rss_base_mb", "rss_peak_mb", "rss_delta_mb", "memory_steps",
    "neighbor_pair_rate", "loadavg_1m",
]


# ------------------------------------------------------------------------------------------------------------------
# data and models
# ------------------------------------------------------------------------------------------------------------------
def make_dataset(obs_dim: int, act_dim: int, size: int = DATASET_SIZE, episode_length: int = EPISODE_LENGTH,
                 seed: int = 0):
    """Synthetic OfflineDataset of the given sizes (the same distribution as the d3rlpy peer's)."""
    import numpy as np

    from sb3_cbear.data import OfflineDataset

    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((size, obs_dim)).astype(np.float32)
    act = rng.uniform(-1.0, 1.0, (size, act_dim)).astype(np.float32)
    rew = rng.standard_normal(size).astype(np.float32)
    terminals = np.zeros(size, dtype=bool)
    timeouts = np.zeros(size, dtype=bool)
    timeouts[episode_length - 1 :: episode_length] = True
    timeouts[-1] = True
    return OfflineDataset.from_arrays(obs, act, rew, terminals, timeouts=timeouts, source="synthetic")


def build_ours(label: str, dataset, batch_size: int, seed: int = 0, device: str = "cpu"):
    """One of our models (OURS[label]) on ``dataset``, on ``device`` (CPU unless ``--members --device cuda``),
    matched network sizes."""
    import sb3_cbear

    cls_name, extra = OURS[label]
    cls = getattr(sb3_cbear, cls_name)
    policy_kwargs: dict = {"net_arch": [256, 256]}
    if cls_name in VAE_ALGOS:
        policy_kwargs["vae_net_arch"] = [750, 750]
    return cls("MlpPolicy", None, dataset=dataset, batch_size=batch_size, n_critics=2, policy_kwargs=policy_kwargs,
               seed=seed, device=device, **extra)


def settings_of(label: str) -> str:
    cls_name, extra = OURS[label]
    s = {"class": cls_name, "net_arch": [256, 256], "n_critics": 2, **extra}
    if cls_name in VAE_ALGOS:
        s["vae_net_arch"] = [750, 750]
    return json.dumps(s, sort_keys=True)


def neighbor_pair_rate(model) -> float | None:
    return model.logged_mean("neighbor_pair_rate")


# ------------------------------------------------------------------------------------------------------------------
# scaling and floor
# ------------------------------------------------------------------------------------------------------------------
def loglog_slope(batches: list[int], ms: list[float]) -> float | None:
    """Slope of log(ms) against log(batch) (np.polyfit, degree 1); None with fewer than 2 batch sizes."""
    import numpy as np

    if len(set(batches)) < 2:
        return None
    return float(np.polyfit(np.log(np.asarray(batches, float)), np.log(np.asarray(ms, float)), 1)[0])


def sgemm_peak_gflops(threads: int, device: str = "cpu") -> float:
    """This machine's sgemm rate at its most favourable size (one 2048 x 2048 x 2048 GEMM, on ``device``), GFLOP/s."""
    from . import flops as fl

    return fl.sgemm_rate([("mm", 1, 2048, 2048, 2048, False, False)], threads=threads, repeats=3, min_block_s=0.2,
                         device=device) / 1e9


#: Steps in one cycle of the delayed policy update of each CBEAR backbone (its public ``backbone`` name): TD3's delay 2
#: for "td3", every step for "sac" (benchmarks/tests/test_benchmarks_speed.py checks these against the backbones themselves).
POLICY_DELAY = {"sac": 1, "td3": 2}


def update_cycle(model) -> int:
    """Steps in one cycle of the model's delayed updates (2 for CBEAR's "td3" backbone; 1 for the others)."""
    return POLICY_DELAY.get(getattr(model, "backbone", None), 1)


def floor_of(model, batch_size: int, threads: int, repeats: int = 7, device: str = "cpu") -> dict:
    """FLOPs of one train step and its sgemm floor (benchmarks/flops.py), averaged over one cycle of the model's
    delayed updates: with a policy delay d (CBEAR's "td3" backbone: 2) only every d-th step updates the actor,
    classifier and targets, so one step alone would count either the cheap or the full kind (the K = 2 row of an
    earlier table counted a cheap one)."""
    from . import flops as fl

    cycle = update_cycle(model)
    prof = fl.profile_step(lambda: model.train(cycle, batch_size))
    rate = fl.sgemm_rate(prof.shapes, threads=threads, repeats=repeats, device=device)
    return {"flops_per_step": prof.flops / cycle, "sgemm_gflops": rate / 1e9,
            "floor_ms": prof.flops / cycle / rate * 1e3}


# ------------------------------------------------------------------------------------------------------------------
# memory: a fresh subprocess per algorithm
# ------------------------------------------------------------------------------------------------------------------
def memory_worker(spec: dict) -> dict:
    """Body of the fresh process: base RSS after imports + dataset, peak after building and ``steps`` train steps."""
    import torch

    torch.set_num_threads(spec["threads"])
    import sb3_cbear  # noqa: F401  (imports count in the base, as d3rlpy's import does in the peer's)

    dataset = make_dataset(spec["obs_dim"], spec["act_dim"], spec.get("size", DATASET_SIZE))
    base = peak_rss_mb()
    model = build_ours(spec["algo"], dataset, spec["batch_size"])
    model.train(spec["steps"], spec["batch_size"])
    peak = peak_rss_mb()
    return {"rss_base_mb": base, "rss_peak_mb": peak, "rss_delta_mb": peak - base, "memory_steps": spec["steps"]}


def run_memory(label: str, obs_dim: int, act_dim: int, batch_size: int, steps: int, threads: int = 1,
               size: int = DATASET_SIZE, timeout: float = 900) -> dict | None:
    spec = {"algo": label, "obs_dim": obs_dim, "act_dim": act_dim, "batch_size": batch_size, "steps": steps,
            "threads": threads, "size": size}
    r = subprocess.run([sys.executable, "-m", "benchmarks.speed", "--memory-worker", json.dumps(spec)],
                       capture_output=True, text=True, timeout=timeout, env=thread_env(threads), cwd=str(ROOT))
    if r.returncode != 0:
        print(f"[memory] {label} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(r.stdout.strip().splitlines()[-1])


class OursRunner:
    """One of our models as a runner (``runner.steps(n)`` -> ms/step of n train steps)."""

    def __init__(self, label: str, dataset, batch_size: int):
        self.label, self.batch_size = label, batch_size
        self.model = build_ours(label, dataset, batch_size)

    def steps(self, n: int) -> float:
        return train_ms_per_step(self.model, n, self.batch_size)


# ------------------------------------------------------------------------------------------------------------------
# one (shape, batch) cell, interleaved block by block
# ------------------------------------------------------------------------------------------------------------------
def _ours_fields(runner: OursRunner, batch_size: int, cfg: dict) -> dict:
    """The columns of one of our models beside its timing: settings, neighbor pair rate, FLOP floor (``cfg["flops"]``)."""
    fields = {"impl": "sb3-cbear", "settings": settings_of(runner.label),
              "neighbor_pair_rate": neighbor_pair_rate(runner.model)}
    if cfg["flops"]:
        fields.update(floor_of(runner.model, batch_size, cfg["threads"], cfg.get("sgemm_repeats", 7)))
    return fields


def _peer_fields(worker, memory_steps: int, cfg: dict) -> dict:
    """The columns of a peer worker beside its timing: impl, settings, RSS (its own process), FLOP floor."""
    fields = {"impl": worker.info["impl"], "settings": json.dumps(worker.info["settings"], sort_keys=True),
              "rss_base_mb": worker.info["base_rss_mb"], "rss_peak_mb": worker.ask(op="rss")["peak_rss_mb"],
              "memory_steps": memory_steps}
    fields["rss_delta_mb"] = fields["rss_peak_mb"] - fields["rss_base_mb"]
    if cfg["flops"]:
        f = worker.ask(op="flops", steps=2, repeats=cfg.get("sgemm_repeats", 7))
        fields.update(flops_per_step=int(f["flops_per_step"]), sgemm_gflops=f["sgemm_gflops"], floor_ms=f["floor_ms"])
    return fields


def _time_runners(runners: dict, cfg: dict) -> tuple[dict, dict, dict]:
    """Warm every runner up, size its block, then time them all in interleaved rounds: (warm, block_steps, blocks)."""
    warm, block_steps = {}, {}
    for label, runner in runners.items():
        warm[label], ms = warm_up(runner.steps, cfg["warmup_seconds"])
        block_steps[label] = steps_for(ms, cfg["block_seconds"], cfg.get("min_block_steps", 2))
    blocks, _ = interleaved_blocks({label: runner.steps for label, runner in runners.items()}, block_steps=block_steps,
                                   rounds=cfg["blocks"])
    return warm, block_steps, blocks


def _timing_rows(runners: dict, warm: dict, block_steps: dict, blocks: dict, batch_size: int, cfg: dict,
                 log=print) -> list[dict]:
    """One row per runner: its block quantiles and the columns of its kind (ours or a peer)."""
    rows = []
    for label, r in runners.items():
        med, q25, q75 = quantiles(blocks[label])
        row = {"algo": label, "blocks": len(blocks[label]), "block_steps": block_steps[label],
               "warmup_steps": warm[label], "ms_median": med, "ms_q25": q25, "ms_q75": q75, "ms_iqr": q75 - q25,
               "ms_blocks": blocks[label]}
        if isinstance(r, OursRunner):
            row.update(_ours_fields(r, batch_size, cfg))
        else:
            row.update(_peer_fields(r, warm[label] + sum([block_steps[label]] * len(blocks[label])), cfg))
        rows.append(row)
        log(f"    {label:18s} {med:9.2f} ms/step  IQR {q75 - q25:7.2f}  ({len(blocks[label])} x {block_steps[label]})")
    return rows


def _add_memory(rows: list[dict], obs_dim: int, act_dim: int, batch_size: int, cfg: dict, size: int) -> None:
    """Our rows' memory columns, each from a fresh process, a few at a time (RSS does not depend on the load)."""
    from concurrent.futures import ThreadPoolExecutor

    ours = [row for row in rows if row["impl"] == "sb3-cbear"]
    with ThreadPoolExecutor(max_workers=cfg.get("memory_parallel", 3)) as ex:
        mems = list(ex.map(lambda row: run_memory(row["algo"], obs_dim, act_dim, batch_size, cfg["memory_steps"],
                                                  cfg["threads"], size), ours))
    for row, mem in zip(ours, mems, strict=True):
        if mem:
            row.update(mem)


def _add_derived(row: dict, blocks: dict) -> None:
    """A row's floor multiple, GFLOPs per step and, for ours, its paired ratios to BEAR and to its d3rlpy peer."""
    if row.get("floor_ms"):
        row["x_floor"] = row["ms_median"] / row["floor_ms"]
    if row.get("flops_per_step") is not None:
        row["gflops_per_step"] = row["flops_per_step"] / 1e9
    if row["impl"] == "sb3-cbear":
        for base, col in zip(BEAR_BASELINES, ("speedup_vs_bear10", "speedup_vs_bear4"), strict=True):
            if base in blocks and row["algo"] != base:
                row[col] = paired_ratio(blocks[base], blocks[row["algo"]])
        peer = MATCHED_PEER.get(row["algo"])
        if peer in blocks:
            row["ratio_vs_d3rlpy"] = paired_ratio(blocks[row["algo"]], blocks[peer])
            row["d3rlpy_peer"] = peer


def measure_cell(dataset_name: str, obs_dim: int, act_dim: int, batch_size: int, algos: list[str],
                 peers: list[str], cfg: dict, log=print) -> list[dict]:
    """Rows for every algorithm of one (shape, batch) cell.

    Our models are built in this process, each peer in a persistent worker process; then every round runs ONE block
    of every algorithm (ours and peers alike), in an order rotated each round, so all algorithms share the
    machine's load of that moment. Ratios are medians of per-round paired ratios.

    cfg keys: blocks, block_seconds, warmup_seconds, threads, flops (bool), memory (bool), memory_steps,
    dataset_size, sgemm_repeats.
    """
    load = common.load_average()[0]
    size = cfg.get("dataset_size", DATASET_SIZE)
    dataset = make_dataset(obs_dim, act_dim, size)
    # peers started first: they boot (import d3rlpy, build) while we build ours; they are optional rows
    pool = PeerPool(peers, obs_dim, act_dim, batch_size, cfg["threads"], size, optional=True)
    try:
        runners: dict = {label: OursRunner(label, dataset, batch_size) for label in algos}
        runners.update(pool.ready())
        warm, block_steps, blocks = _time_runners(runners, cfg)
        rows = _timing_rows(runners, warm, block_steps, blocks, batch_size, cfg, log)
    finally:
        pool.close()
        runners = None
        gc.collect()
    if cfg["memory"]:  # after the timing: a few fresh processes at a time (RSS does not depend on the load)
        _add_memory(rows, obs_dim, act_dim, batch_size, cfg, size)
    for row in rows:
        row.update(dataset=dataset_name, obs_dim=obs_dim, act_dim=act_dim, batch_size=batch_size, loadavg_1m=load)
        _add_derived(row, blocks)
        row["_blocks_of_cell"] = blocks  # for the paired ratio matrix (not written)
    return rows


def add_slopes(rows: list[dict]) -> dict[str, float]:
    """Log-log slope per algorithm over the sweep dataset's batch sizes; written into those rows."""
    slopes = {}
    for algo in dict.fromkeys(r["algo"] for r in rows):
        pts = sorted((r["batch_size"], r["ms_median"]) for r in rows if r["algo"] == algo
                     and r["dataset"] == SWEEP_DATASET)
        s = loglog_slope([b for b, _ in pts], [m for _, m in pts])
        if s is not None:
            slopes[algo] = s
            for r in rows:
                if r["algo"] == algo and r["dataset"] == SWEEP_DATASET:
                    r["loglog_slope"] = s
    return slopes


# ------------------------------------------------------------------------------------------------------------------
# output
# ------------------------------------------------------------------------------------------------------------------
def _fmt(v, nd=2) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def tables(rows: list[dict], slopes: dict[str, float], meta: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, body) of every table: main, ratios at the shape batch, slopes."""
    main_h = ["dataset (obs,act)", "batch", "algo", "ms/step", "IQR", "GFLOP/step", "floor ms", "x floor",
              "BEAR10/this", "BEAR4/this", "ours/d3rlpy", "RSS base MB", "RSS peak MB", "peak-base MB"]
    body = []
    for r in rows:
        body.append([f"{r['dataset']} ({r['obs_dim']},{r['act_dim']})", str(r["batch_size"]), r["algo"],
                     _fmt(r["ms_median"]), _fmt(r["ms_iqr"]), _fmt(r.get("gflops_per_step"), 3),
                     _fmt(r.get("floor_ms")), _fmt(r.get("x_floor")), _fmt(r.get("speedup_vs_bear10")),
                     _fmt(r.get("speedup_vs_bear4")), _fmt(r.get("ratio_vs_d3rlpy")), _fmt(r.get("rss_base_mb"), 0),
                     _fmt(r.get("rss_peak_mb"), 0), _fmt(r.get("rss_delta_mb"), 0)])
    out = [("ms per gradient step (median over blocks), floor and memory", main_h, body)]

    # ratio matrix per cell that has peers: ours (rows) / d3rlpy (columns), ms ratios (< 1: ours faster)
    cells = dict.fromkeys((r["dataset"], r["batch_size"]) for r in rows)
    for ds, b in cells:
        cell = [r for r in rows if r["dataset"] == ds and r["batch_size"] == b]
        peers = [r for r in cell if r["impl"] != "sb3-cbear"]
        ours = [r for r in cell if r["impl"] == "sb3-cbear"]
        if not peers or not ours:
            continue
        h = ["ours \\ ms ratio to", *(p["algo"] for p in peers), "speed-up vs BEAR(m=10)", "speed-up vs BEAR(m=4)"]
        blk = ours[0].get("_blocks_of_cell") or {}

        def ratio(o, p, blk=blk):
            if o["algo"] in blk and p["algo"] in blk:
                return paired_ratio(blk[o["algo"]], blk[p["algo"]])
            return o["ms_median"] / p["ms_median"]

        bb = [[o["algo"], *(_fmt(ratio(o, p)) for p in peers),
               _fmt(o.get("speedup_vs_bear10")), _fmt(o.get("speedup_vs_bear4"))] for o in ours]
        out.append((f"ratios, {ds} shapes, batch {b}: ours ms / d3rlpy ms (< 1: ours faster); "
                    f"speed-up = BEAR ms / this ms; all paired per round", h, bb))
    if slopes:
        h = ["algo", f"log-log slope of ms vs batch ({SWEEP_DATASET} shapes)", "batches"]
        bb = [[a, _fmt(s), ",".join(str(r["batch_size"]) for r in rows if r["algo"] == a
                                   and r["dataset"] == SWEEP_DATASET)] for a, s in slopes.items()]
        out.append(("scaling", h, bb))
    return out


def render_text(tbls) -> str:
    parts = []
    for title, h, body in tbls:
        w = [max(len(h[i]), *(len(r[i]) for r in body)) if body else len(h[i]) for i in range(len(h))]
        parts.append(title)
        parts.append("  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(h)))
        for r in body:
            parts.append("  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r)))
        parts.append("")
    return "\n".join(parts)


def render_markdown(tbls, meta: dict) -> str:
    lines = ["# Speed benchmark", "",
             f"Generated by `benchmarks/speed.py`; do not edit. Mode **{meta['mode']}**, commit `{meta['commit']}`"
             f"{' (dirty working tree)' if meta['dirty'] else ''}, {meta['date']}.", "",
             f"Machine: {meta['machine']}; torch {meta['torch_version']}, {meta['torch_threads']} thread(s).", "",
             f"Command: `{meta['command']}`", ""]
    for title, h, body in tbls:
        lines += [f"## {title}", "", "| " + " | ".join(h) + " |", "|" + "---|" * len(h)]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        lines.append("")
    lines += ["ms/step includes sampling the minibatch (both sides). x floor = ms/step / (FLOPs / sgemm rate at the "
              "step's own GEMM shapes, same threads). RSS from a fresh process: base = after imports + 10K-row "
              "dataset, peak = after building the model and the memory steps (peers: their timed run).", ""]
    if meta.get("notes"):
        lines += [meta["notes"], ""]
    return "\n".join(lines)


def write_csv(rows: list[dict], meta: dict, path: Path, columns: list[str] = CSV_COLUMNS) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            out = {**meta, **r}
            out["ms_blocks"] = ";".join(f"{v:.4f}" for v in r.get("ms_blocks", []))
            for k, v in list(out.items()):
                if isinstance(v, float):
                    out[k] = f"{v:.6g}"
                elif v is None:
                    out[k] = ""
            w.writerow(out)


def write_png(rows: list[dict], meta: dict, path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("[speed] matplotlib not installed: no PNG", file=sys.stderr)
        return False
    fig, ax = plt.subplots(figsize=(7.5, 5))
    shown = SWEEP_DATASET if any(r["dataset"] == SWEEP_DATASET for r in rows) else (rows[0]["dataset"] if rows else "")
    for algo in dict.fromkeys(r["algo"] for r in rows):
        pts = sorted((r["batch_size"], r["ms_median"], r["ms_q25"], r["ms_q75"]) for r in rows
                     if r["algo"] == algo and r["dataset"] == shown)
        if not pts:
            continue
        b, m, lo, hi = zip(*pts, strict=True)
        peer = not algo.startswith(("BEAR", "CBEAR", "HybridBEAR"))
        ax.errorbar(b, m,
                    yerr=[[mm - low for mm, low in zip(m, lo, strict=True)], [h - mm for mm, h in zip(m, hi, strict=True)]],
                    marker="s" if peer else "o", linestyle="--" if peer else "-", capsize=2, label=algo)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("batch size")
    ax.set_ylabel("ms per gradient step (median, IQR bars)")
    ax.set_title(f"{shown} shapes, {meta['torch_threads']} torch thread(s), {meta['mode']} run, "
                 f"{meta['commit']}{'+dirty' if meta['dirty'] else ''}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------------------------
def run_mmd_sweep(a, meta: dict, dataset: str = SWEEP_DATASET, batch_size: int = SHAPE_BATCH,
                  counts: list[int] = MMD_SWEEP, dataset_size: int = DATASET_SIZE) -> list[dict]:
    """BEAR at several MMD sample counts N, interleaved in one cell (HalfCheetah shapes, batch 256): ms/step vs N.

    Writes ``speed_mmd.csv`` into ``a.out``. :return: the rows, with ``n_mmd_samples`` and ``loglog_slope_vs_n``
    """
    labels = []
    for n in counts:
        label = f"BEAR(m={n})"
        OURS.setdefault(label, ("BEAR", {"warmup_steps": 0, "n_mmd_samples": n}))
        labels.append(label)
    obs_dim, act_dim = DATASETS[dataset]
    cfg = {"blocks": a.blocks, "block_seconds": a.block_seconds, "warmup_seconds": a.warmup_seconds,
           "threads": a.threads, "flops": not a.no_flops, "memory": False, "memory_steps": a.memory_steps,
           "dataset_size": dataset_size}
    rows = measure_cell(dataset, obs_dim, act_dim, batch_size, labels, [], cfg, log=lambda x: print(x, flush=True))
    slope = loglog_slope(counts, [r["ms_median"] for r in rows])
    for n, r in zip(counts, rows, strict=False):
        r["n_mmd_samples"], r["loglog_slope_vs_n"] = n, slope
    print(f"log-log slope of BEAR's ms/step against N (MMD samples per state), N = {counts}: {slope:.2f}")
    path = a.out / "speed_mmd.csv"
    write_csv(rows, meta, path, [*CSV_COLUMNS, "n_mmd_samples", "loglog_slope_vs_n"])
    print(f"wrote {path}")
    return rows


class MembersRunner:
    """K models of one configuration (seeds 0..K-1) as one runner: K = 1 the ordinary model, K > 1 stacked
    (``stacked_models`` is entered here and left by :meth:`close`)."""

    def __init__(self, label: str, dataset, batch_size: int, count: int, device: str = "cpu"):
        from sb3_cbear.common.stacking import stacked_models

        from . import flops as fl

        self.batch_size = batch_size
        self.sync = fl.synchronizer(device)  # a GPU step is queued, not done, when train() returns
        self.models = [build_ours(label, dataset, batch_size, seed=seed, device=device) for seed in range(count)]
        self._context = stacked_models(self.models) if count > 1 else None
        self.model = self._context.__enter__() if self._context is not None else self.models[0]

    def steps(self, n: int) -> float:
        return train_ms_per_step(self.model, n, self.batch_size, self.sync)

    def close(self) -> None:
        if self._context is not None:
            self._context.__exit__(None, None, None)
            self._context = None


def run_members_sweep(a, meta: dict, dataset: str = SWEEP_DATASET, batch_size: int = SHAPE_BATCH) -> list[dict]:
    """Every algorithm of ``a.algos`` (default: CBEAR, BEAR, HybridBEAR) at K = ``a.member_counts`` stacked members,
    the K runners of one algorithm interleaved in one cell; writes ``speed_members.csv`` and ``speed_members.md``
    (``speed_members_cuda.*`` with ``--device cuda``)."""
    obs_dim, act_dim = DATASETS[dataset]
    data = make_dataset(obs_dim, act_dim)
    cfg = {"blocks": a.blocks, "block_seconds": a.block_seconds, "warmup_seconds": a.warmup_seconds,
           "threads": a.threads}
    rows: list[dict] = []
    peak = sgemm_peak_gflops(a.threads, a.device)
    print(f"  sgemm peak (one 2048^3 GEMM on {a.device}, {a.threads} thread(s)): {peak:.1f} GFLOP/s", flush=True)
    for label in a.algos:
        load = common.load_average()[0]
        runners = {count: MembersRunner(label, data, batch_size, count, a.device) for count in a.member_counts}
        try:
            warm, block_steps, blocks = _time_runners(runners, cfg)
            for count, runner in runners.items():
                med, q25, q75 = quantiles(blocks[count])
                row = {"dataset": dataset, "obs_dim": obs_dim, "act_dim": act_dim, "batch_size": batch_size,
                       "algo": label, "impl": "sb3-cbear", "settings": settings_of(label), "members": count,
                       "blocks": len(blocks[count]), "block_steps": block_steps[count], "warmup_steps": warm[count],
                       "ms_median": med, "ms_q25": q25, "ms_q75": q75, "ms_iqr": q75 - q25,
                       "ms_blocks": blocks[count], "loadavg_1m": load,
                       "ms_per_member": med / count, "x_k1": paired_ratio(blocks[count], blocks[1]),
                       "sgemm_peak_gflops": peak, "device": a.device}
                row["x_k1_per_member"] = row["x_k1"] / count
                if not a.no_flops:
                    row.update(floor_of(runner.model, batch_size, a.threads, 7, a.device))
                    row["x_floor"] = med / row["floor_ms"]
                    row["gflops_per_step"] = row["flops_per_step"] / 1e9
                if "floor_ms" in row:
                    # The least "x K=1" any schedule of these GEMMs could reach on this machine: the K-member step's
                    # GEMMs alone at their measured rate, over the single model's whole step. Stacking shares
                    # per-operation overhead, not GEMM work, so when this is above a goal no fusion can meet it.
                    row["x_k1_at_floor"] = row["floor_ms"] / quantiles(blocks[1])[0]
                rows.append(row)
                print(f"  {label:16s} K={count:3d}: {med:8.1f} ms/step, {med / count:7.1f} ms per member, "
                      f"x K=1 {row['x_k1']:.2f}" + (f", x floor {row['x_floor']:.2f}" if "x_floor" in row else ""),
                      flush=True)
        finally:
            for runner in runners.values():
                runner.close()
            runners = None
            gc.collect()
    stem = "speed_members" if a.device == "cpu" else f"speed_members_{a.device}"  # a GPU run keeps the CPU table
    path = a.out / f"{stem}.csv"
    a.out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, meta, path, [*CSV_COLUMNS, "members", "ms_per_member", "x_k1", "x_k1_per_member", "x_k1_at_floor",
                                 "sgemm_peak_gflops", "device"])
    header = ["algo", "K", "ms/step", "ms per seed", "x K=1", "per-seed cost vs K=1", "x floor", "x K=1 at floor",
              "GFLOP/step", "sgemm GFLOP/s", "load"]
    body = [[r["algo"], str(r["members"]), _fmt(r["ms_median"], 1), _fmt(r["ms_per_member"], 1), _fmt(r["x_k1"]),
             _fmt(r["x_k1_per_member"]), _fmt(r.get("x_floor")), _fmt(r.get("x_k1_at_floor")),
             _fmt(r.get("gflops_per_step")), _fmt(r.get("sgemm_gflops"), 1), _fmt(r["loadavg_1m"], 1)] for r in rows]
    notes = (f"x K=1 at floor = the K-member step's GEMM floor over the single model's measured step: the least x K=1 "
             f"any implementation could reach, since stacking shares per-operation overhead but not GEMM work. The "
             f"GEMMs cannot get cheaper per member by stacking here: one 2048^3 sgemm, the best case, runs at "
             f"{peak:.1f} GFLOP/s on this machine, against the sgemm GFLOP/s column at the steps' own shapes.")
    where = "one thread" if a.device == "cpu" else f"on {a.device}"
    table = render_markdown([("Seeds in parallel: K stacked members per gradient step (HalfCheetah shapes, batch 256 "
                              f"per member, {where})", header, body)], {**meta, "notes": notes})
    (a.out / f"{stem}.md").write_text(table)
    print(f"wrote {path} and {stem}.md")
    return rows


def plan(a) -> list[tuple[str, int, bool, bool]]:
    """Cells (dataset, batch, with_peers, with_memory) of a run."""
    cells: list[tuple[str, int, bool, bool]] = []  # peers: quick at batch 256 only; full at every cell
    batches = a.batches or (QUICK_BATCHES if a.quick else FULL_BATCHES)
    datasets = a.datasets or ([SWEEP_DATASET] if a.quick else list(DATASETS))
    if SWEEP_DATASET in datasets:
        for b in batches:
            at_shape_batch = b == SHAPE_BATCH
            cells.append((SWEEP_DATASET, b, at_shape_batch or not a.quick, at_shape_batch or not a.quick))
    for ds in datasets:
        if ds != SWEEP_DATASET:
            cells.append((ds, SHAPE_BATCH, True, True))
    return cells


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="< 5 min: HalfCheetah, batches 64/256/1024, peers at 256")
    ap.add_argument("--datasets", type=lambda s: s.split(","), default=None, help="comma list of " + ",".join(DATASETS))
    ap.add_argument("--batches", type=lambda s: [int(v) for v in s.split(",")], default=None)
    ap.add_argument("--algos", type=lambda s: s.split(","), default=None)
    ap.add_argument("--blocks", type=int, default=None, help="timed blocks per algorithm (>= 5; quick 5, full 7)")
    ap.add_argument("--block-seconds", type=float, default=None, help="target block length (quick 0.3, full 1.0)")
    ap.add_argument("--warmup-seconds", type=float, default=None, help="untimed warm-up (quick 0.5, full 2.0)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--mmd-sweep", action="store_true", help="only BEAR at N = " + ",".join(map(str, MMD_SWEEP))
                    + " MMD samples (HalfCheetah, batch 256) -> speed_mmd.csv")
    ap.add_argument("--members", action="store_true", help="only the seeds-in-parallel sweep: K = "
                    + ",".join(map(str, MEMBER_COUNTS)) + " stacked members (HalfCheetah, batch 256) -> speed_members.*")
    ap.add_argument("--member-counts", type=lambda s: [int(v) for v in s.split(",")], default=MEMBER_COUNTS,
                    help="K values of --members (comma list; 1 is always timed, as the baseline)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                    help="--members only: where the models train (the GPU sweep of issue 14: --device cuda "
                         "--member-counts 1,2,5,10,32,64); timings synchronize the device")
    ap.add_argument("--no-peers", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-flops", action="store_true")
    ap.add_argument("--memory-steps", type=int, default=None, help="train steps in the memory subprocess (10 / 20)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--memory-worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.blocks is None:
        a.blocks = 5 if a.quick else 7
    if a.blocks < 5:
        ap.error("--blocks must be >= 5 (medians over at least 5 blocks)")
    a.block_seconds = a.block_seconds or (0.3 if a.quick else 1.0)
    a.warmup_seconds = a.warmup_seconds if a.warmup_seconds is not None else (0.5 if a.quick else 2.0)
    a.memory_steps = a.memory_steps or (10 if a.quick else 20)
    if a.algos is None:
        a.algos = list(MEMBER_ALGOS) if a.members else list(OURS)
    if a.members and 1 not in a.member_counts:
        a.member_counts = [1, *a.member_counts]
    if a.device != "cpu" and not a.members:
        ap.error("--device cuda goes with --members only (the other modes compare with d3rlpy's CPU peers)")
    if a.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            ap.error("--device cuda: torch.cuda.is_available() is False on this machine (torch "
                     f"{torch.__version__}); run the sweep where a GPU and a CUDA build of torch are")
    unknown = [x for x in a.algos if x not in OURS]
    if unknown:
        ap.error(f"unknown algos {unknown}; choose from {list(OURS)}")
    return a


def main(argv=None) -> int:
    a = parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(a.threads)
    import torch

    torch.set_num_threads(a.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    if a.memory_worker:
        print(json.dumps(memory_worker(json.loads(a.memory_worker))), flush=True)
        return 0

    t_start = time.perf_counter()
    commit, dirty = common.git_commit()
    meta = {"mode": "quick" if a.quick else "full", "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "commit": commit, "dirty": dirty, "machine": common.machine(), "torch_version": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            "command": " ".join(["python", "-m", "benchmarks.speed", *(argv if argv is not None else sys.argv[1:])])}
    if a.mmd_sweep:
        meta["mode"] = "mmd-sweep"
        run_mmd_sweep(a, meta)
        return 0
    if a.members:
        meta["mode"] = "members"
        if a.device == "cuda":  # name the card: the machine line alone describes the host
            meta["machine"] += f" | {torch.cuda.get_device_name()} (CUDA {torch.version.cuda})"
        run_members_sweep(a, meta)
        return 0
    peers = []
    if not a.no_peers:
        from .peers.make_venv import ensure_peer_venv

        if ensure_peer_venv(quiet=True):
            peers = list(PEERS)
        else:
            print("[speed] d3rlpy peer venv unavailable: peer rows left out", file=sys.stderr)
    cfg = {"blocks": a.blocks, "block_seconds": a.block_seconds, "warmup_seconds": a.warmup_seconds,
           "threads": a.threads, "flops": not a.no_flops, "memory_steps": a.memory_steps}
    print(f"speed benchmark ({meta['mode']}): {meta['machine']}; torch {meta['torch_version']}, "
          f"{meta['torch_threads']} thread(s); commit {commit}{' (dirty)' if dirty else ''}", flush=True)
    rows: list[dict] = []
    for i, (ds, b, with_peers, with_memory) in enumerate(plan(a)):
        obs_dim, act_dim = DATASETS[ds]
        print(f"[{i + 1}] {ds} (obs {obs_dim}, act {act_dim}), batch {b}"
              f"{', + peers' if with_peers and peers else ''}{', + memory' if with_memory and not a.no_memory else ''}"
              f"  [{time.perf_counter() - t_start:.0f} s]", flush=True)
        cell_peers = peers if with_peers else []  # fixed order; the rounds rotate who goes first
        cell_cfg = {**cfg, "memory": with_memory and not a.no_memory}
        rows += measure_cell(ds, obs_dim, act_dim, b, list(a.algos), cell_peers, cell_cfg,
                             log=lambda s: print(s, flush=True))
    slopes = add_slopes(rows)
    loads = {f"{r['dataset']}/{r['batch_size']}": r["loadavg_1m"] for r in rows}
    rates = {f"{r['dataset']}/{r['batch_size']}": r["neighbor_pair_rate"] for r in rows
             if r["algo"] == "CBEAR(neighbor)" and r.get("neighbor_pair_rate") is not None}
    meta["notes"] = ("1-minute load average at the start of each cell (2 cores; other jobs share them): "
                     + ", ".join(f"{k} {v:.1f}" for k, v in loads.items())
                     + ". CBEAR(neighbor)'s share of states with an ε-neighbor partner on this synthetic data: "
                     + (", ".join(f"{k} {v:.2f}" for k, v in rates.items()) or "n/a")
                     + " (no partner: the policy pair is used, so neighbor ≈ policy pairing + the index lookup).")
    tbls = tables(rows, slopes, meta)
    print()
    print(render_text(tbls))
    a.out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, meta, a.out / "speed.csv")
    write_png(rows, meta, a.out / "speed.png")
    (a.out / "speed.md").write_text(render_markdown(tbls, meta))
    print(f"wrote {a.out / 'speed.csv'}, speed.png, speed.md in {time.perf_counter() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
