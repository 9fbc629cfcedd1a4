"""Returns benchmark: CBEAR, BEAR and HybridBEAR on the offline datasets at equal calibrated compute time.

Fair budgets (the paper's AUC@time, Table A2) on a noisy shared machine
-----------------------------------------------------------------------
``--calibrate`` (run at the start of every ``--launch``) measures the milliseconds per gradient step of
every (algorithm, dataset) pair side by side in one process: all models are built, then timed in
interleaved blocks (round robin) for about ``--calib-seconds`` each, one torch thread; the median block
gives ``ms_per_step``, stored in ``benchmarks/results/calibration.json``. A cell then trains for
``steps = budget_seconds / ms_per_step`` gradient steps (rounded to a multiple of 5), so that all cells
are equal in *calibrated* compute time even when the machine is slower while they run. The calibrated
time of an evaluation is ``step * ms_per_step``; the actual wall time is recorded beside it.

Each cell: evaluations (deterministic policy; 10 episodes classic control, 5 MuJoCo) at steps
0, 20%, 40%, 60%, 80% of the budget and at the end, each with the mean return, the normalized score
(``sb3_cbear.common.evaluation.normalized_score``), the classifier's training accuracy (mean of the
algorithm's ``train/classifier_accuracy`` over the segment that ended there), its accuracy on a fixed
probe (``ClassifierAccuracyCallback``), the OOD rate on a fixed probe of 512 states (``OODRateCallback``,
θ = 0.1, k = 10) and, at the end for CBEAR / HybridBEAR, the transitivity on 1000 triplets
(``TransitivityCallback``). BEAR's ``warmup_steps`` is 20% of its steps (the 40K of rlkit / d3rlpy is far
above these budgets).

Cells run as separate processes (2 at a time, one torch thread each) from a frozen snapshot of
``sb3_cbear`` (``git archive HEAD``) so that edits to the working tree do not leak into a batch. Each
finished cell appends its rows (one per evaluation, the last with ``final=1``) to
``benchmarks/results/returns.csv`` under a file lock; a cell whose key (dataset, algo, variant, seed,
budget) already has a final row is skipped, so a batch can be relaunched.

Commands::

    python benchmarks/returns.py --quick                 # 2 tiny cells, ~1 min, writes /tmp/returns_quick/
    python benchmarks/returns.py --calibrate             # only the calibration
    python benchmarks/returns.py --launch                # calibrate, core matrix, then the lambda sweep
    python benchmarks/returns.py --launch --budget-seconds 100 --deadline 07:30
    python benchmarks/returns.py --aggregate             # summary CSV/MD and learning-curve PNGs
    python benchmarks/returns.py --launch --algos d3rlpy-cql d3rlpy-iql d3rlpy-td3bc --no-calibrate
                                                         # d3rlpy peers (peer venv, benchmarks/peers/), budgets
                                                         # anchored to the existing calibration.json
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import fcntl
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common  # noqa: E402
from peers.protocol import PeerPool  # noqa: E402
from timing import interleaved_blocks, paired_ratio, train_ms_per_step  # noqa: E402

DATASETS = ["pendulum", "mountaincarcontinuous", "halfcheetah", "hopper", "walker2d"]
MUJOCO = {"halfcheetah", "hopper", "walker2d"}
ALGOS = ["cbear", "bear", "hybrid"]
# d3rlpy 2.8.1 peers (optional; benchmarks/peers/d3rlpy_returns.py in the peer venv): returns.py name -> runner --algo,
# and the label of the same algorithm in peers/protocol.py's PeerWorker, which calibration times
PEERS = {"d3rlpy-cql": "cql", "d3rlpy-iql": "iql", "d3rlpy-td3bc": "td3bc", "d3rlpy-bc": "bc"}
PEER_SPEED_LABEL = {"d3rlpy-cql": "d3rlpy CQL", "d3rlpy-iql": "d3rlpy IQL", "d3rlpy-td3bc": "d3rlpy TD3+BC",
                    "d3rlpy-bc": "d3rlpy BC"}
CORE_SEEDS = [42, 123, 456]
SWEEP = {"datasets": ["halfcheetah", "hopper", "walker2d"], "lambdas": [0.0, 0.5], "seeds": [42, 123, 456]}
ISSUE_STEPS = {"mujoco": 50_000, "classic": 20_000}  # issue #4's suggested step budgets (CPU-hours estimate)
N_SEGMENTS = 5
OOD_PROBE = 512
N_TRIPLETS = 1000
DEFAULT_BUDGET = 150.0
RESULTS_CSV = os.path.join(common.RESULTS_DIR, "returns.csv")
CALIBRATION_JSON = os.path.join(common.RESULTS_DIR, "calibration.json")
PEER_CALIBRATION_JSON = os.path.join(common.RESULTS_DIR, "calibration_peers.json")
VARIANT_CALIBRATION_JSON = os.path.join(common.RESULTS_DIR, "calibration_variants.json")
PEER_RUNNER = os.path.join("benchmarks", "peers", "d3rlpy_returns.py")  # relative to the repo / the snapshot

COLUMNS = [
    "dataset", "env_id", "algo", "variant", "seed", "budget_s", "ms_per_step", "steps", "warmup_steps",
    "quality_weight", "eval_index", "step", "calib_time_s", "train_wall_s", "wall_s", "mean_return",
    "std_return", "normalized_score", "clf_acc_train", "clf_acc_probe", "ood_rate", "transitivity", "final",
    "n_eval_episodes", "torch_threads", "snapshot_commit", "git_commit", "git_dirty", "machine", "date",
    "command", "run_id", "ood_distance",
]


def dataset_path(name: str) -> str:
    return common.dataset_file(name)  # $SB3_CBEAR_DATASETS or shared/datasets beside the checkout


# What CBEAR's "default" ran in the snapshots of sb3_cbear taken before today's default, in today's variant terms.
# Before issue 13: Appendix A.4's −Q − λ·C − β·H (actor_objective="eq7", q_weight=1). Then, during issue 13's
# screening: classifier-filtered cloning with the paper's ε-neighbor pairs (16 kept; on MuJoCo all policy pairs).
LEGACY_CBEAR_DEFAULT = "pairing=neighbor,max_neighbors=16,objective=eq7,q_weight=1"
PRE_ISSUE13_SNAPSHOTS = {"ed39634", "f8c22cd", "86511a3"}
FORMER_CBEAR_DEFAULTS = {
    **{commit: LEGACY_CBEAR_DEFAULT for commit in PRE_ISSUE13_SNAPSHOTS},
    **{commit: "pairing=neighbor,max_neighbors=16" for commit in ("f7b8fc8", "2ca0fe5", "4b7e1d3", "36f5b1d")},
    # Issue 13's first default (filtered_bc, knn pairs) had no actor weight decay.
    **{commit: "actor_wd=0" for commit in ("1d667df", "4bf1b38", "6dbde58", "2318ade", "0fa7f87")},
}


# The paper's Eq. 7 exactly (no Q term, the paper's ε-neighbor pairs): the screening cells ran it as
# "objective=eq7,q_weight=0" on a snapshot whose pairing default was the paper's.
EQ7_EXACT = "pairing=neighbor,max_neighbors=16,objective=eq7,q_weight=0"


def merge_variant(base: str, variant: str) -> str:
    """``variant``'s keys laid over ``base``'s (both "k=v,k=v"; "default" is empty), in base's key order first."""
    merged: dict[str, str] = {}
    for part in [*base.split(","), *([] if variant == "default" else variant.split(","))]:
        if part and part != "default":
            key, _, value = part.partition("=")
            merged[key] = value
    return ",".join(f"{k}={v}" for k, v in merged.items()) or "default"


# BEAR's test-time action became the authors' argmax of Q over 10 policy samples in 93a4623; the BEAR cells of the
# snapshots before it executed tanh of the mean.
FORMER_BEAR_DEFAULTS = {commit: "test_action=mean" for commit in PRE_ISSUE13_SNAPSHOTS}
FORMER_DEFAULTS = {"cbear": FORMER_CBEAR_DEFAULTS, "bear": FORMER_BEAR_DEFAULTS}


# CBEAR's packaged per-env YAML where it is not empty, as a variant (tests/test_benchmarks_returns.py checks it against
# sb3_cbear/hyperparams), and the snapshots that ran before it (when the YAML was empty). A CBEAR *variant* cell is the
# constructor's defaults plus the variant, never the YAML (so a variant means the same on every dataset and in every
# snapshot); the "default" cell is what a user gets: the constructor plus the packaged YAML. Hence, on such a dataset,
# a variant cell whose settings are the YAML's is a "default" cell, and a "default" cell of an older snapshot ran the
# constructor's defaults, "yaml=off" in today's terms.
PACKAGED_CBEAR_YAML = {"halfcheetah": "clone=mse,q_weight=2.5,q_normalization=mean_abs,actor_wd=0,policy_delay=2"}
BEFORE_PACKAGED_YAML = {"halfcheetah": frozenset({
    "0fa7f87", "15bde1f", "1d667df", "2ca0fe5", "2f8da2e", "3db1dec", "4b7e1d3", "4bf1b38", "86511a3", "8845240",
    "8dbb4eb", "b08d285", "ed39634", "ed90367", "f51358d", "f8c22cd", "f18291d"})}
YAML_OFF = "yaml=off"  # the constructor's defaults on a dataset whose packaged YAML sets CBEAR values


def row_variant(row: dict[str, Any]) -> str:
    """A row's variant in today's terms: cells of a former default are relabeled (the CSV is left as written), and
    CBEAR cells are named after today's packaged YAML (``PACKAGED_CBEAR_YAML``)."""
    variant = str(row["variant"])
    algo, commit, ds = str(row.get("algo")), str(row.get("snapshot_commit", "")), str(row.get("dataset"))
    former = FORMER_DEFAULTS.get(algo, {}).get(commit)
    variant = variant if former is None else merge_variant(former, variant)
    if algo == "cbear" and ds in PACKAGED_CBEAR_YAML:
        if variant == "default" and commit in BEFORE_PACKAGED_YAML[ds]:
            return YAML_OFF
        if variant not in ("default", YAML_OFF) and variant_kwargs(algo, variant) == variant_kwargs(
                algo, PACKAGED_CBEAR_YAML[ds]):
            return "default"
    return variant


def calibration_variant(algo: str, variant: str, dataset: str) -> str:
    """The variant whose calibration entry a cell uses: the packaged YAML's settings for a "default" CBEAR cell."""
    if algo == "cbear" and variant == "default" and dataset in PACKAGED_CBEAR_YAML:
        return PACKAGED_CBEAR_YAML[dataset]
    return variant


def cell_key(row: dict[str, Any]) -> tuple[str, str, str, int, float]:
    return (str(row["dataset"]), str(row["algo"]), row_variant(row), int(row["seed"]), round(float(row["budget_s"]), 3))


# variant "key=value[,key=value...]" of a cell -> constructor keywords and their types ("lambda" is λ, Table A3's name)
VARIANT_KEYS: dict[str, tuple[str, Any]] = {
    "lambda": ("quality_weight", float),
    "objective": ("actor_objective", str),
    "filter": ("filter_weight", str),
    "clone": ("clone_loss", str),
    "pair_values": ("pair_values", str),
    "q_weight": ("q_weight", float),
    "q_normalization": ("q_normalization", str),
    "bc_weight": ("bc_weight", float),
    "pairing": ("pairing", str),
    "neighbor_epsilon": ("neighbor_epsilon", float),
    "max_neighbors": ("max_neighbors", int),
    "actor_wd": ("actor_weight_decay", float),
    "policy_delay": ("policy_delay", int),
    "test_action": ("test_action", str),  # a policy keyword: goes into policy_kwargs
    "actor_clip": ("actor_max_grad_norm", lambda v: None if v == "none" else float(v)),  # "none": no clipping
    "critic_clip": ("critic_max_grad_norm", lambda v: None if v == "none" else float(v)),
    "yaml": ("", str),  # "yaml=off": no keyword; names the constructor's defaults (see PACKAGED_CBEAR_YAML)
}

POLICY_VARIANT_KEYS = {"test_action"}


def variant_kwargs(algo: str, variant: str) -> dict[str, Any]:
    """``"objective=eq7,q_weight=1"`` -> ``{"actor_objective": "eq7", "q_weight": 1.0}``; ``"default"`` -> ``{}``."""
    if variant == "default":
        return {}
    kwargs: dict[str, Any] = {}
    for part in variant.split(","):
        key, sep, value = part.partition("=")
        if not sep or key not in VARIANT_KEYS:
            raise ValueError(f"unknown variant {variant!r}: expected 'default' or KEY=VALUE[,KEY=VALUE...] with KEY in "
                             f"{sorted(VARIANT_KEYS)}")
        name, cast = VARIANT_KEYS[key]
        if key == "yaml":
            if value != "off":
                raise ValueError(f"unknown variant {variant!r}: 'yaml' takes only 'off' (the constructor's defaults)")
            continue
        if key in POLICY_VARIANT_KEYS:
            kwargs.setdefault("policy_kwargs", {})[name] = cast(value)
        else:
            kwargs[name] = cast(value)
    return kwargs


# ------------------------------------------------------------------------------------------------------
# Model construction (inside worker / calibration processes: imports sb3_cbear from the snapshot)
# ------------------------------------------------------------------------------------------------------


class _CaptureWriter:
    """SB3 logger output that keeps the last dumped key/values (``name_to_value`` is cleared by dump)."""

    def __init__(self) -> None:
        self.last: dict[str, Any] = {}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.last = dict(key_values)

    def close(self) -> None:
        pass


def build_model(algo: str, dataset: str, seed: int, variant: str = "default", steps: int = 10_000):
    import gymnasium as gym
    from stable_baselines3.common.logger import KVWriter, Logger

    from sb3_cbear import algorithm_class, load_dataset
    from sb3_cbear.hyperparams import load_hyperparams

    data = load_dataset(dataset_path(dataset))
    env_id = str(data.env_id)
    # A CBEAR variant is the constructor's defaults plus the variant; the default is the packaged YAML (see
    # PACKAGED_CBEAR_YAML). The other algorithms have no variant cells, only their YAML.
    kwargs = {} if algo == "cbear" and variant != "default" else load_hyperparams(env_id, algo)
    kwargs.update(variant_kwargs(algo, variant))
    if algo == "bear":
        kwargs["warmup_steps"] = int(round(0.2 * steps))
    cls = algorithm_class(algo)
    env = gym.make(env_id)
    model = cls("MlpPolicy", env, dataset=data, seed=seed, verbose=0, device="cpu", **kwargs)
    writer = type("CaptureWriter", (_CaptureWriter, KVWriter), {})()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    return model, data, env_id, kwargs, writer


# ------------------------------------------------------------------------------------------------------
# Calibration
# ------------------------------------------------------------------------------------------------------


def calibrate(datasets: list[str], algos: list[str], seconds_each: float, out: str,
              block_seconds: float = 0.3) -> dict[str, Any]:
    """Median ms per gradient step of every (algo, dataset), measured in interleaved rounds (:func:`interleaved_blocks`)."""
    import numpy as np
    import torch as th

    th.set_num_threads(1)
    models = {}
    t_build = time.time()
    for ds in datasets:
        for algo in algos:
            # CBEAR's entry is the anchor of every other: the constructor's defaults, whatever the YAML adds
            model, *_ = build_model(algo, ds, seed=0, variant=YAML_OFF if algo == "cbear" else "default", steps=10_000)
            model.ensure_replay_buffer()
            if algo == "bear":
                model.warmup_steps = 0  # time the full (post-warm-up) step: the actor update includes Q
            model.train(gradient_steps=10, batch_size=model.batch_size)  # warm-up, untimed
            models[(algo, ds)] = model
    build_s = time.time() - t_build
    t_all = time.time()
    runners = {key: (lambda n, m=model: train_ms_per_step(m, n)) for key, model in models.items()}
    blocks, n_rounds = interleaved_blocks(runners, seconds_each, block_seconds)
    commit, dirty = common.git_commit()
    ms = {f"{a}/{d}": float(np.median(v)) for (a, d), v in blocks.items()}
    ratio = {}
    for ds in datasets:
        if f"cbear/{ds}" in ms:
            for algo in algos:
                # median of per-round paired ratios: the load-robust version of the ratio of medians
                ratio[f"{algo}/{ds}"] = paired_ratio(blocks[(algo, ds)], blocks[("cbear", ds)])
    result = {
        "date": common.utc_now(),
        "machine": common.machine(),
        "git_commit": commit,
        "git_dirty": dirty,
        "command": " ".join(shlex.quote(a) for a in ["python", "benchmarks/returns.py", *sys.argv[1:]]),
        "sb3_cbear": __import__("sb3_cbear").__file__,
        "torch_threads": th.get_num_threads(),
        "seconds_each": seconds_each,
        "block_seconds": block_seconds,
        "rounds": n_rounds,
        "build_s": build_s,
        "timing_s": time.time() - t_all,
        "load_average": common.load_average(),
        "note": "ms per gradient step: median over interleaved rounds (one block of every model per round, rotated order); "
                "batch and hyperparameters from the packaged YAML files; BEAR timed post-warm-up",
        "ms_per_step": ms,
        "paired_ratio_to_cbear": ratio,
        "blocks_ms": {f"{a}/{d}": [round(x, 3) for x in v] for (a, d), v in blocks.items()},
    }
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    return result


def calibrate_peers(datasets: list[str], peers: list[str], seconds_each: float, out: str, base_calibration: str,
                    block_seconds: float = 0.3) -> dict[str, Any] | None:
    """Calibrated ms per step of the d3rlpy peers, anchored to our CBEAR's entry in ``base_calibration``.

    Our cells' budgets come from ``calibration.json``, measured at one moment's machine load. To give a peer cell the
    same calibrated time, the peer is timed *beside our CBEAR* now (per dataset: the CBEAR model in this process, each
    peer in a persistent worker of the peer venv, ``peers.protocol.PeerPool``; one block of each per round, order rotated),
    and its ms/step is ``median over rounds(peer block / CBEAR block) x calibration.json's CBEAR ms/step``: a
    load-robust ratio times the anchor every other cell used. The peer timed is speed.py's matched build (hidden
    [256, 256], batch 256, no scalers); the scalers of the returns runner add O(batch x obs) work per step.
    The peers timed now replace their entries in ``out``; the others are kept (:func:`merge_peer_calibration`).
    Returns None, after printing why, when the peer venv cannot be made.
    """
    import torch as th

    from peers.make_venv import ensure_peer_venv

    if not ensure_peer_venv(quiet=True):
        print("[peers] no peer venv: peer cells cannot run", file=sys.stderr)
        return None
    with open(base_calibration, encoding="utf-8") as f:
        base = json.load(f)
    th.set_num_threads(1)
    ratios: dict[str, float] = {}
    blocks_out: dict[str, list[float]] = {}
    rounds_done: dict[str, int] = {}
    for ds in datasets:
        model, data, *_ = build_model("cbear", ds, seed=0, variant=YAML_OFF, steps=10_000)  # the anchor, as calibrate()
        model.ensure_replay_buffer()
        obs_dim, act_dim = int(data.observations.shape[1]), int(data.actions.shape[1])
        with PeerPool({p: PEER_SPEED_LABEL[p] for p in peers}, obs_dim, act_dim, model.batch_size) as pool:
            workers = pool.ready()
            runners = {"cbear": lambda n, model=model: train_ms_per_step(model, n), **{p: w.steps for p, w in workers.items()}}
            for fn in runners.values():
                fn(5)  # warm-up, untimed
            blocks, n_rounds = interleaved_blocks(runners, seconds_each, block_seconds)
        for p in peers:
            ratios[f"{p}/{ds}"] = paired_ratio(blocks[p], blocks["cbear"])
            blocks_out[f"{p}/{ds}"] = [round(x, 3) for x in blocks[p]]
        blocks_out[f"cbear/{ds}"] = [round(x, 3) for x in blocks["cbear"]]
        rounds_done[ds] = n_rounds
        print(f"[peers] {ds}: " + ", ".join(f"{p} {ratios[f'{p}/{ds}']:.2f}x CBEAR" for p in peers), flush=True)
    commit, dirty = common.git_commit()
    result = {
        "date": common.utc_now(), "machine": common.machine(), "git_commit": commit, "git_dirty": dirty,
        "command": " ".join(shlex.quote(a) for a in ["python", "benchmarks/returns.py", *sys.argv[1:]]),
        "sb3_cbear": sys.modules["sb3_cbear"].__file__,
        "torch_threads": th.get_num_threads(), "seconds_each": seconds_each, "rounds": rounds_done,
        "load_average": common.load_average(), "anchor": os.path.relpath(base_calibration, common.REPO_ROOT),
        "anchor_date": base.get("date", ""),
        "note": "peer ms/step = median over interleaved rounds of (peer block ms / our CBEAR block ms), same dataset "
                "shapes and batch, times the anchor calibration's CBEAR ms/step",
        "paired_ratio_to_cbear": ratios,
        "ms_per_step": {k: r * float(base["ms_per_step"][f"cbear/{k.split('/')[1]}"]) for k, r in ratios.items()},
        "blocks_ms": blocks_out,
    }
    if os.path.isfile(out):
        with open(out, encoding="utf-8") as f:
            result = merge_peer_calibration(json.load(f), result, base["ms_per_step"])
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    return result


_PEER_RUN_KEYS = ("date", "machine", "git_commit", "git_dirty", "command", "sb3_cbear", "torch_threads", "seconds_each",
                  "rounds", "load_average", "anchor", "anchor_date")


def variant_key(algo: str, variant: str, dataset: str) -> str:
    """The calibration entry of a variant cell: ``cbear[policy_delay=2]/halfcheetah``."""
    return f"{algo}[{variant}]/{dataset}"


def calibrate_variants(datasets: list[str], variants: list[str], seconds_each: float, out: str, base_calibration: str,
                       block_seconds: float = 0.3) -> dict[str, Any]:
    """ms per step of CBEAR variants that cost more or less than the constructor's defaults (e.g. ``policy_delay=2``).

    A variant cell trains for ``budget / ms`` steps like any other, with ``ms = paired ratio(variant / anchor) x
    calibration.json's cbear/<dataset>``, the anchor being the constructor's defaults (what :func:`calibrate` times
    for CBEAR): the variant and the anchor are timed here in interleaved rounds (:func:`interleaved_blocks`) and only
    their ratio is used, so the variant's budget is the same calibrated time on the anchor every other cell used. A
    "default" cell on a dataset with a packaged CBEAR YAML uses the entry of the YAML's settings
    (:func:`calibration_variant`). Variants not timed here keep the anchor's ms/step (their cost is the anchor's, or
    was taken to be). Entries are merged into ``out``; the others are kept.
    """
    import torch as th

    th.set_num_threads(1)
    with open(base_calibration, encoding="utf-8") as f:
        base = json.load(f)
    old: dict[str, Any] = {}
    if os.path.isfile(out):
        with open(out, encoding="utf-8") as f:
            old = json.load(f)
    entries = dict(old.get("entries", {}))
    commit, dirty = common.git_commit()
    for ds in datasets:
        models = {}
        for variant in [YAML_OFF, *variants]:  # the anchor: the constructor's defaults, as calibrate() timed them
            model, *_ = build_model("cbear", ds, seed=0, variant=variant)
            model.ensure_replay_buffer()
            model.train(gradient_steps=10, batch_size=model.batch_size)  # warm-up, untimed
            models[variant] = model
        runners = {v: (lambda n, m=m: train_ms_per_step(m, n)) for v, m in models.items()}
        blocks, n_rounds = interleaved_blocks(runners, seconds_each, block_seconds)
        anchor = float(base["ms_per_step"][f"cbear/{ds}"])
        for variant in variants:
            ratio = paired_ratio(blocks[variant], blocks[YAML_OFF])
            entries[variant_key("cbear", variant, ds)] = {
                "ratio_to_default": ratio, "ms_per_step": ratio * anchor, "anchor_ms_per_step": anchor,
                "rounds": n_rounds, "date": common.utc_now(), "machine": common.machine(),
                "load_average": common.load_average(), "git_commit": commit, "git_dirty": dirty,
                "blocks_ms": {v: [round(x, 3) for x in blocks[v]] for v in (YAML_OFF, variant)},
            }
            print(f"{ds} {variant}: {ratio:.3f} x default -> {ratio * anchor:.2f} ms/step", flush=True)
    result = {
        "note": "ms per step of CBEAR variants = paired ratio to the default (timed together, interleaved rounds, one "
                "thread) x calibration.json's CBEAR ms/step; a variant without an entry uses the default's",
        "command": " ".join(shlex.quote(a) for a in ["python", "benchmarks/returns.py", *sys.argv[1:]]),
        "base_calibration": os.path.basename(base_calibration),
        "entries": dict(sorted(entries.items())),
    }
    with open(out, "w", encoding="utf-8") as f:
        json.dump(result, f, indent=2)
    return result


def merge_peer_calibration(old: dict[str, Any], new: dict[str, Any], anchor_ms: dict[str, float]) -> dict[str, Any]:
    """``new`` (one calibrate_peers run) merged into ``old`` (the file so far): new's entries replace old's of the same
    (peer, dataset), old's others are kept; ``runs`` holds, per run that still has entries, its metadata, entries
    and CBEAR blocks (paired block by block with its entries).

    Top-level metadata is the latest run's; ``blocks_ms['cbear/<ds>']`` is the oldest run's. Kept entries made
    against another anchor calibration (another ``anchor_date``) are re-anchored: paired ratio x ``anchor_ms``' CBEAR.
    """
    def run_record(d: dict[str, Any]) -> dict[str, Any]:
        cbear = {k: v for k, v in d.get("blocks_ms", {}).items() if k.startswith("cbear/")}
        return {**{k: d.get(k) for k in _PEER_RUN_KEYS}, "entries": sorted(d.get("ms_per_step", {})),
                "cbear_blocks_ms": cbear}

    runs = [{**r, "entries": [e for e in r["entries"] if e not in new["ms_per_step"]]}
            for r in (old.get("runs") or [run_record(old)])]
    runs = [r for r in runs if r["entries"]] + [run_record(new)]
    merged = {**old, **{k: new[k] for k in new if k not in ("paired_ratio_to_cbear", "ms_per_step", "blocks_ms")}}
    for field in ("paired_ratio_to_cbear", "ms_per_step", "blocks_ms"):
        merged[field] = {**old.get(field, {}), **new.get(field, {})}
    if old.get("anchor_date") != new.get("anchor_date"):
        kept = [k for k in old.get("ms_per_step", {}) if k not in new["ms_per_step"]]
        for k in kept:
            merged["ms_per_step"][k] = old["paired_ratio_to_cbear"][k] * float(anchor_ms[f"cbear/{k.split('/')[1]}"])
        for r in runs[:-1]:
            r["reanchored_to"] = new.get("anchor_date")
        if kept:
            print(f"[peers] anchor changed ({old.get('anchor_date')} -> {new.get('anchor_date')}): re-anchored "
                  f"{len(kept)} kept entries (their paired ratio x the new anchor's CBEAR ms/step)", file=sys.stderr)
    merged["blocks_ms"] = {**{k: v for k, v in merged["blocks_ms"].items() if not k.startswith("cbear/")},
                           **runs[0]["cbear_blocks_ms"]}
    merged["runs"] = runs
    merged["note"] = new["note"] + ("; entries of several runs (runs: each run's entries, metadata and CBEAR "
                                    "blocks; top-level metadata = the latest run, blocks_ms cbear/* = the oldest run's)")
    return merged


# ------------------------------------------------------------------------------------------------------
# One cell (worker process)
# ------------------------------------------------------------------------------------------------------


def run_cell(spec: dict[str, Any]) -> list[dict[str, Any]]:
    import torch as th
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_cbear import evaluate_policy
    from sb3_cbear.common.callbacks import ClassifierAccuracyCallback, OODRateCallback, TransitivityCallback
    from sb3_cbear.common.evaluation import normalized_score

    th.set_num_threads(1)
    t_start = time.time()
    ds, algo, variant, seed = spec["dataset"], spec["algo"], spec["variant"], int(spec["seed"])
    steps = int(spec["steps"])
    model, data, env_id, kwargs, writer = build_model(algo, ds, seed, variant, steps)
    model.ensure_replay_buffer()
    import gymnasium as gym

    eval_env = DummyVecEnv([lambda: gym.make(env_id)])
    eval_env.seed(seed + 1000)
    n_episodes = int(spec["n_eval_episodes"])

    ood = OODRateCallback(probe_size=OOD_PROBE, eval_freq=10**12, threshold=0.1, n_neighbors=10, seed=0)
    monitors = [ood]
    has_clf = getattr(model.policy, "classifier", None) is not None
    acc = trans = None
    if has_clf:
        acc = ClassifierAccuracyCallback(probe_size=1024, eval_freq=10**12, seed=0)
        trans = TransitivityCallback(n_triplets=N_TRIPLETS, eval_freq=10**12, seed=0)
        monitors += [acc, trans]
    for cb in monitors:
        cb.init_callback(model)
        cb.on_training_start({}, {})

    seg = steps // N_SEGMENTS
    rows = []
    train_wall = 0.0
    ms = float(spec["ms_per_step"])
    for k in range(N_SEGMENTS + 1):
        clf_train = float("nan")
        if k > 0:
            t0 = time.time()
            model.learn(total_timesteps=seg, log_interval=seg, reset_num_timesteps=(k == 1))
            train_wall += time.time() - t0
            clf_train = float(writer.last.get("train/classifier_accuracy", float("nan")))
        step = int(model.num_timesteps)
        mean_r, std_r = evaluate_policy(model, eval_env, n_eval_episodes=n_episodes, deterministic=True, warn=False)
        score = normalized_score(float(mean_r), env_id, data)
        row = {
            "eval_index": k,
            "step": step,
            "calib_time_s": step * ms / 1000.0,
            "train_wall_s": train_wall,
            "wall_s": time.time() - t_start,
            "mean_return": float(mean_r),
            "std_return": float(std_r),
            "normalized_score": "" if score is None else float(score),
            "clf_acc_train": clf_train if has_clf else "",
            "clf_acc_probe": acc.evaluate() if acc is not None else "",
            "ood_rate": ood.evaluate(),
            "ood_distance": ood.last_distance,
            "transitivity": trans.evaluate() if (trans is not None and k == N_SEGMENTS) else "",
            "final": int(k == N_SEGMENTS),
        }
        rows.append(row)
        print(f"[{ds}/{algo}/{variant}/{seed}] step {step}: return {mean_r:.1f} ood {row['ood_rate']:.3f}", flush=True)
    return finish_cell(spec, env_id, rows, warmup_steps=kwargs.get("warmup_steps", ""),
                       quality_weight=kwargs.get("quality_weight", ""), torch_threads=th.get_num_threads())


def finish_cell(spec: dict[str, Any], env_id: str, rows: list[dict[str, Any]], **cell_fields: Any) -> list[dict[str, Any]]:
    """Add the cell's own columns and its provenance to every evaluation row, append them to the CSV, return them."""
    commit, dirty = common.git_commit()
    fields = {
        "dataset": spec["dataset"], "env_id": env_id, "algo": spec["algo"], "variant": spec["variant"],
        "seed": int(spec["seed"]), "budget_s": spec["budget_s"], "ms_per_step": float(spec["ms_per_step"]),
        "steps": int(spec["steps"]), "n_eval_episodes": spec["n_eval_episodes"],
        "snapshot_commit": spec.get("snapshot_commit", ""), "git_commit": commit, "git_dirty": int(dirty),
        "machine": common.machine(), "date": common.utc_now(), "command": spec.get("command", ""),
        "run_id": spec.get("run_id", ""), **cell_fields,
    }
    out_rows = [{**fields, **r} for r in rows]
    append_rows(spec["out_csv"], out_rows)
    return out_rows


def run_peer_cell(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """One d3rlpy peer cell: the peer venv trains and evaluates (peers/d3rlpy_returns.py); scores and OOD rates here.

    The OOD probe is our own: an ``OODRateCallback`` set up on a (never trained) CBEAR model of the same dataset
    gives the 512 probe rows and their k = 10 z-scored-state neighborhoods; the runner reports its deterministic
    actions at those rows' raw states, in [-1, 1] units, and :func:`ood_rate` compares them with the same
    neighborhood actions as for our algorithms.
    """
    import numpy as np

    from peers.make_venv import peer_python
    from sb3_cbear.common.callbacks import OODRateCallback, ood_distance, ood_rate
    from sb3_cbear.common.evaluation import normalized_score

    t_start = time.time()
    ds, algo, variant, seed = spec["dataset"], spec["algo"], spec["variant"], int(spec["seed"])
    steps, ms = int(spec["steps"]), float(spec["ms_per_step"])
    probe_model, data, env_id, _, _ = build_model("cbear", ds, seed=0, steps=10)
    probe_model.ensure_replay_buffer()
    ood = OODRateCallback(probe_size=OOD_PROBE, eval_freq=10**12, threshold=0.1, n_neighbors=10, seed=0)
    ood.init_callback(probe_model)
    ood.on_training_start({}, {})
    runner = os.path.join(spec.get("snapshot_dir") or common.REPO_ROOT, PEER_RUNNER)
    with tempfile.TemporaryDirectory() as tmp:
        probe_path = os.path.join(tmp, "probe_obs.npy")
        np.save(probe_path, np.asarray(data.observations)[ood.probe_indices])
        cmd = [str(peer_python()), runner, "--algo", PEERS[algo], "--dataset", dataset_path(ds), "--env-id", env_id,
               "--seed", str(seed), "--steps", str(steps), "--segments", str(N_SEGMENTS),
               "--n-eval-episodes", str(spec["n_eval_episodes"]), "--threads", "1", "--probe-obs", probe_path]
        print("+ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
        setup_s = time.time() - t_start  # the runner's clocks start at its own launch
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise RuntimeError(f"peer runner failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.strip().startswith("{")]
    evals = [x for x in lines if "eval_index" in x]
    info = next((x for x in lines if x.get("done")), {})
    if len(evals) != N_SEGMENTS + 1 or not info:
        raise RuntimeError(f"peer runner printed {len(evals)} evaluations (expected {N_SEGMENTS + 1}):\n{proc.stdout[-2000:]}")
    rows = []
    for e in evals:
        score = normalized_score(float(e["mean_return"]), env_id, data)
        probe_actions = np.asarray(e["probe_actions"], dtype=np.float32)
        rate = ood_rate(probe_actions, ood.neighbor_actions, ood.threshold)
        distance = ood_distance(probe_actions, ood.neighbor_actions, ood.action_std)
        rows.append({
            "eval_index": e["eval_index"], "step": e["step"], "calib_time_s": e["step"] * ms / 1000.0,
            "train_wall_s": e["train_wall_s"], "wall_s": setup_s + e["wall_s"],
            "mean_return": e["mean_return"], "std_return": e["std_return"],
            "normalized_score": "" if score is None else float(score), "clf_acc_train": "", "clf_acc_probe": "",
            "ood_rate": rate, "ood_distance": distance, "transitivity": "", "final": int(e["eval_index"] == N_SEGMENTS),
        })
        print(f"[{ds}/{algo}/{variant}/{seed}] step {e['step']}: return {e['mean_return']:.1f} ood {rate:.3f}", flush=True)
    return finish_cell(spec, env_id, rows, torch_threads=info.get("torch_threads", ""))


def _upgrade_header(path: str) -> None:
    """Rewrite ``path`` with the current ``COLUMNS`` header if it was written with an older, shorter one.

    Columns are only ever appended to ``COLUMNS``, so an older file's header is a prefix of it: its rows
    are kept and get empty values in the new columns (which read back as nan). Without this, new rows
    appended under an old header would put their extra fields under ``csv.DictReader``'s ``None`` key.
    The caller holds the CSV's lock.
    """
    with open(path, newline="", encoding="utf-8") as f:
        header = next(csv.reader(f), [])
    if header == COLUMNS:
        return
    if header != COLUMNS[: len(header)]:
        raise ValueError(f"{path}: header is not a prefix of returns.COLUMNS, refusing to append: {header}")
    old_rows = common.read_csv(path)
    tmp = path + ".upgrade"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in old_rows:
            w.writerow({c: r.get(c) or "" for c in COLUMNS})
    os.replace(tmp, path)


def append_rows(path: str, rows: list[dict[str, Any]]) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        new = not os.path.isfile(path) or os.path.getsize(path) == 0
        if not new:
            _upgrade_header(path)
        with open(path, "a", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({c: r.get(c, "") for c in COLUMNS})
        fcntl.flock(lock, fcntl.LOCK_UN)


def finished_keys(path: str) -> set[tuple]:
    return {cell_key(r) for r in common.read_csv(path) if r.get("final") == "1"}


# ------------------------------------------------------------------------------------------------------
# Batch (parent process)
# ------------------------------------------------------------------------------------------------------


def make_snapshot(rev: str = "HEAD") -> tuple[str, str]:
    commit = subprocess.run(["git", "rev-parse", "--short", rev], cwd=common.REPO_ROOT, capture_output=True, text=True,
                            check=True).stdout.strip()
    snap = os.path.join(tempfile.gettempdir(), f"returns-snapshot-{commit}")
    if not (os.path.isdir(os.path.join(snap, "sb3_cbear")) and os.path.isfile(os.path.join(snap, PEER_RUNNER))):
        os.makedirs(snap, exist_ok=True)
        archive = subprocess.run(["git", "archive", commit, "sb3_cbear", "benchmarks/peers"], cwd=common.REPO_ROOT,
                                 capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", snap], input=archive.stdout, check=True)
    return commit, snap


def worker_env(snap: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = snap + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    env["MKL_NUM_THREADS"] = "1"
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    return env


def matrix(core: bool = True, sweep: bool = True, algos: list[str] | None = None,
           variants: list[str] | None = None, seeds: list[int] | None = None) -> list[tuple[str, str, str, int]]:
    """Cells (dataset, algo, variant, seed) in launch order: the core matrix, the λ sweep, then ``variants`` (extra
    CBEAR variants, e.g. ``objective=eq7,q_weight=1``, on every dataset and seed). ``seeds``: the core and variant
    seeds (default ``CORE_SEEDS``)."""
    seeds = list(CORE_SEEDS if seeds is None else seeds)
    cells = []
    if core:
        for seed in seeds:  # seeds outermost: every (dataset, algo) gets a first seed early
            for ds in DATASETS:
                for algo in (algos or ALGOS):
                    cells.append((ds, algo, "default", seed))
    if sweep:
        for seed in SWEEP["seeds"]:
            for ds in SWEEP["datasets"]:
                for lam in SWEEP["lambdas"]:
                    cells.append((ds, "cbear", f"lambda={lam}", seed))
    for variant in variants or []:
        variant_kwargs("cbear", variant)  # fail before anything runs
        for seed in seeds:
            for ds in DATASETS:
                cells.append((ds, "cbear", variant, seed))
    return cells


def launch(args: argparse.Namespace) -> None:
    commit, snap = make_snapshot(args.commit)
    env = worker_env(snap)
    print(f"{common.utc_now()} snapshot of sb3_cbear at {commit}: {snap}", flush=True)
    cal_path = args.calibration
    ours = [a for a in args.algos if a in ALGOS]
    # peers are anchored to our CBEAR's calibrated ms/step, so CBEAR is calibrated whenever ours are
    if not os.path.isfile(cal_path) or (ours and not args.no_calibrate):
        cmd = [sys.executable, os.path.abspath(__file__), "--calibrate", "--calib-seconds", str(args.calib_seconds),
               "--calibration", cal_path, "--datasets", *args.datasets,
               "--algos", *(ours if "cbear" in ours else ["cbear", *ours])]
        print(f"{common.utc_now()} calibrating: {' '.join(cmd)}", flush=True)
        subprocess.run(cmd, env=env, check=True)
    with open(cal_path, encoding="utf-8") as f:
        cal = json.load(f)
    ms = dict(cal["ms_per_step"])
    peers = [a for a in args.algos if a in PEERS]
    if peers:
        peer_path = args.peer_calibration
        if not args.no_calibrate or not os.path.isfile(peer_path):
            cmd = [sys.executable, os.path.abspath(__file__), "--calibrate-peers", "--calib-seconds", str(args.calib_seconds),
                   "--calibration", cal_path, "--peer-calibration", peer_path, "--datasets", *args.datasets,
                   "--algos", *peers]
            print(f"{common.utc_now()} calibrating peers: {' '.join(cmd)}", flush=True)
            subprocess.run(cmd, env=env, check=True)
        with open(peer_path, encoding="utf-8") as f:
            ms.update(json.load(f)["ms_per_step"])
    if os.path.isfile(args.variant_calibration):
        with open(args.variant_calibration, encoding="utf-8") as f:
            ms.update({k: float(e["ms_per_step"]) for k, e in json.load(f)["entries"].items()})
    for k, v in sorted(ms.items()):
        print(f"  {k:32s} {v:8.2f} ms/step", flush=True)
    cells = [c for c in matrix(core=not (args.sweep_only or args.variants_only),
                               sweep=not (args.core_only or args.variants_only) and "cbear" in args.algos,
                               algos=[a for a in [*ALGOS, *PEERS] if a in args.algos], variants=args.variants,
                               seeds=args.seeds)
             if c[0] in args.datasets]
    done = finished_keys(args.out_csv)
    budget = float(args.budget_seconds)
    todo = [c for c in cells if (c[0], c[1], c[2], c[3], round(budget, 3)) not in done]
    print(f"{common.utc_now()} budget {budget:.0f} s calibrated training per cell; {len(cells)} cells, "
          f"{len(cells) - len(todo)} already done, {len(todo)} to run, {args.workers} workers", flush=True)
    deadline = None
    if args.deadline:
        hh, mm = (int(x) for x in args.deadline.split(":"))
        now = dt.datetime.now(dt.timezone.utc)
        deadline = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
        if deadline < now:
            deadline += dt.timedelta(days=1)
    est_cell = budget * args.slowdown + args.overhead_seconds
    end = dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=len(todo) * est_cell / args.workers)
    print(f"  estimate: {len(todo)} x ({budget:.0f} s x slowdown {args.slowdown} + "
          f"{args.overhead_seconds:.0f} s set-up/eval) / "
          f"{args.workers} workers = {len(todo) * est_cell / args.workers / 60:.0f} min, ending ~{end:%H:%M} UTC"
          + (f"; deadline {deadline:%H:%M} UTC" + (" (EXCEEDED: lower --budget-seconds)" if end > deadline else "")
             if deadline else ""),
          flush=True)
    command = " ".join(shlex.quote(a) for a in ["python", "benchmarks/returns.py", *sys.argv[1:]])
    run_id = f"{commit}-{int(time.time())}"
    logdir = os.path.join(tempfile.gettempdir(), "returns-cells")
    os.makedirs(logdir, exist_ok=True)
    running: list[tuple[subprocess.Popen, tuple, float, Any]] = []
    queue = list(todo)
    durations: list[float] = []
    while queue or running:
        while queue and len(running) < args.workers:
            ds, algo, variant, seed = queue[0]
            est = (sorted(durations)[len(durations) // 2] if durations else est_cell)
            if deadline and dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=est * 1.1) > deadline:
                print(f"{common.utc_now()} deadline: not starting {len(queue)} cells: {queue}", flush=True)
                queue = []
                break
            queue.pop(0)
            # a variant timed by --calibrate-variants trains for its own calibrated step count
            timed = variant_key(algo, args.timed_as or calibration_variant(algo, variant, ds), ds)
            key = timed if timed in ms else f"{algo}/{ds}"
            spec = {
                "dataset": ds, "algo": algo, "variant": variant, "seed": seed, "budget_s": budget,
                "ms_per_step": ms[key],
                "steps": max(N_SEGMENTS, int(round(budget * 1000.0 / ms[key] / N_SEGMENTS)) * N_SEGMENTS),
                "n_eval_episodes": args.mujoco_episodes if ds in MUJOCO else args.classic_episodes,
                "snapshot_commit": commit, "snapshot_dir": snap, "command": command, "run_id": run_id, "out_csv": args.out_csv,
            }
            log = open(os.path.join(logdir, f"{ds}-{algo}-{variant}-{seed}.log"), "w")
            p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--cell", json.dumps(spec)],
                                 env=env, stdout=log, stderr=subprocess.STDOUT, cwd=common.REPO_ROOT)
            running.append((p, (ds, algo, variant, seed, spec["steps"]), time.time(), log))
            print(f"{common.utc_now()} start {ds}/{algo}/{variant}/seed {seed}: {spec['steps']} steps", flush=True)
        time.sleep(2)
        still = []
        for p, c, t0, log in running:
            if p.poll() is None:
                still.append((p, c, t0, log))
                continue
            log.close()
            durations.append(time.time() - t0)
            status = "done" if p.returncode == 0 else f"FAILED rc={p.returncode} (log {log.name})"
            print(f"{common.utc_now()} {status} {c} in {time.time() - t0:.0f} s", flush=True)
        running = still
    if not args.no_aggregate:
        # every budget in the CSV, not only this batch's: the summary file is shared by all batches
        aggregate(args.out_csv, os.path.dirname(args.out_csv), None)
    print(f"{common.utc_now()} batch finished", flush=True)


# ------------------------------------------------------------------------------------------------------
# Aggregates
# ------------------------------------------------------------------------------------------------------


def label(algo: str, variant: str) -> str:
    return algo if variant == "default" else f"{algo} {variant.replace('lambda', 'λ')}"


def load_cells(csv_path: str, budget: float | None = None) -> dict[tuple, list[dict[str, str]]]:
    """Finished cells: key -> rows of its latest run (by run_id with a final row), sorted by eval index."""
    rows = common.read_csv(csv_path)
    by_run: dict[tuple, dict[str, list]] = {}
    for r in rows:
        key = cell_key(r)
        if budget is not None and abs(key[4] - budget) > 1e-6:
            continue
        by_run.setdefault(key, {}).setdefault(r.get("run_id", ""), []).append(r)
    cells = {}
    for key, runs in by_run.items():
        finished = [rs for rs in runs.values() if any(x.get("final") == "1" for x in rs)]
        if finished:
            rs = max(finished, key=lambda rs: max(x["date"] for x in rs))
            cells[key] = sorted(rs, key=lambda x: int(x["eval_index"]))
    return cells


def aggregate(csv_path: str, out_dir: str, budget: float | None = None) -> list[dict[str, Any]]:
    import numpy as np

    cells = load_cells(csv_path, budget)
    if not cells:
        print("no finished cells")
        return []
    budgets = sorted({k[4] for k in cells})
    groups: dict[tuple, list] = {}
    for key, rows in cells.items():
        groups.setdefault((key[0], key[1], key[2], key[4]), []).append(rows)
    summary = []
    for (ds, algo, variant, b), runs in sorted(
            groups.items(), key=lambda kv: (DATASETS.index(kv[0][0]) if kv[0][0] in DATASETS else 99, kv[0])):
        finals = [rs[-1] for rs in runs]
        ret = np.array([common.to_float(r["mean_return"]) for r in finals])
        score = np.array([common.to_float(r["normalized_score"]) for r in finals])
        auc = np.array([common.normalized_auc([common.to_float(x["calib_time_s"]) for x in rs],
                                              [common.to_float(x["mean_return"]) for x in rs], float(b)) for rs in runs])
        use = score if np.isfinite(score).any() else ret
        lo, hi = common.bootstrap_ci(list(use), n_resamples=2000, seed=0)
        def col(name: str, which: str = "final", *, finals=finals, runs=runs) -> np.ndarray:
            if which == "final":
                return np.array([common.to_float(r[name]) for r in finals])
            return np.array([common.to_float(x[name]) for rs in runs for x in rs])
        def nanmean(x: np.ndarray) -> float:
            x = x[np.isfinite(x)]
            return float(x.mean()) if x.size else float("nan")
        def nanstd(x: np.ndarray) -> float:
            x = x[np.isfinite(x)]
            return float(x.std(ddof=1)) if x.size > 1 else float("nan")
        ood_by_phase = {}
        for phase, idx in (("init", {0}), ("early", {1}), ("mid", {2, 3}), ("late", {5})):
            ood_by_phase[phase] = nanmean(np.array([common.to_float(x["ood_rate"]) for rs in runs for x in rs
                                                    if int(x["eval_index"]) in idx]))
        summary.append({
            "dataset": ds, "algo": algo, "variant": variant, "label": label(algo, variant), "budget_s": b,
            "n_seeds": len(runs), "seeds": " ".join(sorted(str(rs[0]["seed"]) for rs in runs)),
            "steps_mean": nanmean(np.array([common.to_float(r["steps"]) for r in finals])),
            "ms_per_step": nanmean(np.array([common.to_float(r["ms_per_step"]) for r in finals])),
            "return_mean": nanmean(ret), "return_std": nanstd(ret),
            "score_mean": nanmean(score), "score_std": nanstd(score),
            "iqm_metric": "normalized_score" if np.isfinite(score).any() else "return",
            "iqm": common.iqm(list(use)), "iqm_ci_lo": lo, "iqm_ci_hi": hi,
            "auc_return_mean": nanmean(auc), "auc_return_std": nanstd(auc),
            "clf_acc_train_final": nanmean(col("clf_acc_train")), "clf_acc_probe_final": nanmean(col("clf_acc_probe")),
            "clf_acc_train_all_mean": nanmean(col("clf_acc_train", "all")),
            "clf_acc_train_min": (float(np.nanmin(col("clf_acc_train", "all")))
                                  if np.isfinite(col("clf_acc_train", "all")).any() else float("nan")),
            "clf_acc_train_max": (float(np.nanmax(col("clf_acc_train", "all")))
                                  if np.isfinite(col("clf_acc_train", "all")).any() else float("nan")),
            "transitivity_mean": nanmean(col("transitivity")),
            "transitivity_min": (float(np.nanmin(col("transitivity")))
                                 if np.isfinite(col("transitivity")).any() else float("nan")),
            "ood_init": ood_by_phase["init"], "ood_early": ood_by_phase["early"],
            "ood_mid": ood_by_phase["mid"], "ood_late": ood_by_phase["late"],
            # final scaled nearest-action distance (empty in rows written before the column existed -> nan)
            "ood_distance_final": nanmean(np.array([common.to_float(r.get("ood_distance")) for r in finals])),
            "train_wall_s_mean": nanmean(col("train_wall_s")),
            "snapshot_commits": " ".join(sorted({r.get("snapshot_commit", "") for r in finals})),
        })
    os.makedirs(out_dir, exist_ok=True)
    out_csv = os.path.join(out_dir, "returns_summary.csv")
    with open(out_csv, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(summary[0]))
        w.writeheader()
        w.writerows(summary)
    write_summary_md(summary, cells, os.path.join(out_dir, "returns_summary.md"), csv_path)
    plot_curves(cells, out_dir)
    print(f"wrote {out_csv}, returns_summary.md and {len({k[0] for k in cells})} PNGs ({len(cells)} cells, budgets {budgets})")
    return summary


def cpu_hours_estimate(cal_path: str) -> list[str]:
    if not os.path.isfile(cal_path):
        return ["(no calibration.json)"]
    with open(cal_path, encoding="utf-8") as f:
        cal = json.load(f)
    total = 0.0
    per = []
    for key, ms in sorted(cal["ms_per_step"].items()):
        algo, ds = key.split("/")
        if algo not in ALGOS:
            continue
        n = ISSUE_STEPS["mujoco" if ds in MUJOCO else "classic"]
        seeds = len(CORE_SEEDS)
        h = seeds * n * ms / 1000.0 / 3600.0
        if algo == "cbear" and ds in SWEEP["datasets"]:
            h += len(SWEEP["lambdas"]) * len(SWEEP["seeds"]) * n * ms / 1000.0 / 3600.0
        total += h
        per.append(f"{key}: {ms:.1f} ms/step")
    return [f"Full matrix at issue #4's budgets (50K steps MuJoCo, 20K classic control; 3 seeds x 5 datasets x 3 algorithms "
            f"+ the lambda sweep {len(SWEEP['lambdas'])} lambdas x {len(SWEEP['datasets'])} datasets x "
            f"{len(SWEEP['seeds'])} seeds) at the calibrated ms/step: **{total:.1f} CPU hours** of "
            f"training (one thread per cell, evaluation excluded); calibration {cal['date']} on {cal['machine']}, "
            f"load average then {', '.join(f'{x:.1f}' for x in cal.get('load_average', []))}.",
            "Calibrated ms/step: " + "; ".join(per) + "."]


def write_summary_md(summary: list[dict], cells: dict, path: str, csv_path: str) -> None:
    f = common.fmt
    lines = ["# Returns benchmark summary", "",
             "Generated by `python benchmarks/returns.py --aggregate` from `benchmarks/results/returns.csv`; do not edit.", ""]
    budgets = sorted({s["budget_s"] for s in summary})
    lines.append(f"Budget: {', '.join(f'{b:.0f}' for b in budgets)} s of *calibrated* training per cell "
                 "(steps = budget / calibrated ms per step; `benchmarks/results/calibration.json`). "
                 "Score = D4RL-normalized for halfcheetah / hopper / walker2d, dataset random/expert references "
                 "for pendulum / mountaincarcontinuous. IQM with a 95% percentile bootstrap CI (2000 resamples, seed 0) "
                 "over seeds; with 2-3 seeds the IQM is close to the median and the CI spans the seeds. AUC = "
                 "trapezoid area of return over calibrated time (6 evaluations, step 0 to the end), divided by the "
                 "budget: the time-averaged return.")
    commands = sorted({r[-1].get("command", "") for r in cells.values()} - {""})
    snaps = sorted({r[-1].get("snapshot_commit", "") for r in cells.values()} - {""})
    lines.append("")
    lines.append("Command(s): " + "; ".join(f"`{c}`" for c in commands)
                 + f". sb3_cbear snapshot commit(s): {', '.join(snaps)}. "
                 "BEAR's warm-up (actor on MMD only) is 20% of its steps (40K in rlkit / d3rlpy, far above these budgets). "
                 "Evaluations: deterministic policy, 10 episodes (classic control) / 5 (MuJoCo).")
    lines.append("")
    lines += cpu_hours_estimate(CALIBRATION_JSON)
    lines.append("")
    lines.append("| dataset | algorithm | budget (s) | seeds | steps | final return mean ± std | final score mean ± std "
                 "| IQM score [95% CI] | AUC (return) | clf acc (train, final) | OOD early / mid / late | transitivity |")
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        lines.append(
            f"| {s['dataset']} | {s['label']} | {s['budget_s']:.0f} | {s['n_seeds']} | {s['steps_mean']:.0f} | "
            f"{f(s['return_mean'])} ± {f(s['return_std'])} | "
            f"{f(s['score_mean'])} ± {f(s['score_std'])} | {f(s['iqm'])} [{f(s['iqm_ci_lo'])}, {f(s['iqm_ci_hi'])}] | "
            f"{f(s['auc_return_mean'])} | {f(s['clf_acc_train_final'], 3)} | "
            f"{f(s['ood_early'], 2)} / {f(s['ood_mid'], 2)} / {f(s['ood_late'], 2)} | {f(s['transitivity_mean'], 4)} |")
    lines.append("")
    peer_cells = [k for k in cells if k[1] in PEERS]
    if peer_cells:
        lines.append(f"Peers (d3rlpy 2.8.1 CQL / IQL / TD3+BC, `benchmarks/peers/d3rlpy_returns.py` in the peer venv): "
                     f"{len(peer_cells)} cells; their calibrated ms/step is their median paired ratio to our CBEAR, "
                     "timed side by side, times calibration.json's CBEAR ms/step "
                     "(`benchmarks/results/calibration_peers.json`); "
                     "hyperparameters of d3rlpy's reproduction scripts with hidden [256, 256]; no classifier columns.")
    else:
        lines.append("Peers (d3rlpy CQL / IQL / TD3+BC): no rows yet (`python benchmarks/returns.py --launch --algos "
                     "d3rlpy-cql d3rlpy-iql d3rlpy-td3bc --no-calibrate`).")
    lines.append("")
    lines.append(f"{len(cells)} finished cells. Learning curves: `benchmarks/results/returns_<dataset>.png`.")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")


def plot_curves(cells: dict, out_dir: str) -> None:
    """One PNG per dataset, one panel per budget; each algorithm (and variant) keeps one color in every figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = sorted({label(k[1], k[2]) for k in cells}, key=lambda x: (x.startswith("d3rlpy"), x))
    palette = list(plt.get_cmap("tab10").colors) + list(plt.get_cmap("tab20").colors[1::2])  # distinct hues first
    color = {lab: palette[i % len(palette)] for i, lab in enumerate(labels)}
    by_ds: dict[str, dict[float, dict[str, list]]] = {}
    for key, rows in cells.items():
        if len(rows) == N_SEGMENTS + 1:
            by_ds.setdefault(key[0], {}).setdefault(key[4], {}).setdefault(label(key[1], key[2]), []).append(rows)
    for ds, by_budget in by_ds.items():
        budgets = sorted(by_budget)
        fig, axes = plt.subplots(1, len(budgets), figsize=(4.2 * len(budgets) + 2.6, 4.2), squeeze=False)
        for ax, b in zip(axes[0], budgets, strict=True):
            for lab, runs in sorted(by_budget[b].items(), key=lambda kv: labels.index(kv[0])):
                t = np.array([[common.to_float(x["calib_time_s"]) for x in rs] for rs in runs]).mean(0)
                y = np.array([[common.to_float(x["mean_return"]) for x in rs] for rs in runs])
                ax.plot(t, y.mean(0), marker="o", ms=3, color=color[lab], label=f"{lab} (n={len(y)})")
                if len(y) > 1:
                    ax.fill_between(t, y.min(0), y.max(0), alpha=0.12, color=color[lab])
            ax.set_title(f"budget {b:.0f} s", fontsize=9)
            ax.set_xlabel("calibrated training time (s)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
        axes[0][0].set_ylabel("mean evaluation return")
        fig.suptitle(f"{ds}: return over calibrated training time (line: mean over seeds; band: min-max)", fontsize=10)
        fig.tight_layout()
        fig.savefig(os.path.join(out_dir, f"returns_{ds}.png"), dpi=110)
        plt.close(fig)


# ------------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--quick", action="store_true", help="2 tiny cells (pendulum cbear + bear), ~1 min, into --out-dir")
    mode.add_argument("--calibrate", action="store_true")
    mode.add_argument("--launch", action="store_true")
    mode.add_argument("--aggregate", action="store_true")
    mode.add_argument("--calibrate-peers", action="store_true", help="only the peers' calibration (see calibrate_peers)")
    mode.add_argument("--cell", help=argparse.SUPPRESS)
    mode.add_argument("--calibrate-variants", action="store_true",
                      help="time --variants against the default (see calibrate_variants) into --variant-calibration")
    p.add_argument("--budget-seconds", type=float, default=DEFAULT_BUDGET, help="calibrated training seconds per cell")
    p.add_argument("--calib-seconds", type=float, default=8.0, help="timing seconds per model (interleaved)")
    p.add_argument("--calibration", default=CALIBRATION_JSON)
    p.add_argument("--no-calibrate", action="store_true", help="reuse --calibration (made with the same --commit)")
    p.add_argument("--commit", default="HEAD", help="git revision of sb3_cbear to snapshot and run (default HEAD)")
    p.add_argument("--datasets", nargs="+", default=DATASETS)
    p.add_argument("--algos", nargs="+", default=ALGOS, choices=[*ALGOS, *PEERS],
                   help="ours and, when the peer venv can be made, d3rlpy's: " + " ".join(PEERS))
    p.add_argument("--peer-calibration", default=PEER_CALIBRATION_JSON)
    p.add_argument("--variant-calibration", default=VARIANT_CALIBRATION_JSON)
    p.add_argument("--timed-as", default="",
                   help="use this variant's --variant-calibration entry for every cell launched (for a variant whose "
                        "step does the same work, e.g. another lambda)")
    p.add_argument("--variants", nargs="*", default=[],
                   help="extra CBEAR cells per dataset and core seed, e.g. q_normalization=mean_abs (with --core-only "
                        "and --algos cbear: only those, the default cells being done)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--mujoco-episodes", type=int, default=5)
    p.add_argument("--classic-episodes", type=int, default=10)
    p.add_argument("--core-only", action="store_true")
    p.add_argument("--variants-only", action="store_true", help="only the --variants cells (no core matrix, no sweep)")
    p.add_argument("--seeds", nargs="+", type=int, default=CORE_SEEDS, help="seeds of the core and variant cells")
    p.add_argument("--sweep-only", action="store_true")
    p.add_argument("--deadline", default="", help="HH:MM UTC: no cell is started that would end after it")
    p.add_argument("--overhead-seconds", type=float, default=40.0, help="set-up + evaluation per cell, for estimates")
    p.add_argument("--slowdown", type=float, default=1.65,
                   help="wall / calibrated training time with 2 workers (measured 1.65 on BEAR, 2026-12-14), for estimates")
    p.add_argument("--out-csv", default=RESULTS_CSV)
    p.add_argument("--out-dir", default=os.path.join(tempfile.gettempdir(), "returns_quick"))
    p.add_argument("--no-aggregate", action="store_true")
    args = p.parse_args(argv)
    if args.cell:
        spec = json.loads(args.cell)
        (run_peer_cell if spec["algo"] in PEERS else run_cell)(spec)
        return 0
    if args.calibrate_peers:
        res = calibrate_peers(args.datasets, [a for a in args.algos if a in PEERS], args.calib_seconds,
                              args.peer_calibration, args.calibration)
        if res is None:
            return 1
        print(json.dumps(res["ms_per_step"], indent=1))
        return 0
    if args.calibrate_variants:
        calibrate_variants(args.datasets, args.variants, args.calib_seconds, args.variant_calibration, args.calibration)
        return 0
    if args.calibrate:
        res = calibrate(args.datasets, args.algos, args.calib_seconds, args.calibration)
        print(json.dumps(res["ms_per_step"], indent=1))
        return 0
    if args.aggregate:
        aggregate(args.out_csv, os.path.dirname(os.path.abspath(args.out_csv)), None)
        return 0
    if args.quick:
        os.makedirs(args.out_dir, exist_ok=True)
        args.datasets, args.algos = ["pendulum"], ["cbear", "bear"]
        args.calibration = os.path.join(args.out_dir, "calibration.json")
        args.calib_seconds = min(args.calib_seconds, 2.0)
        args.budget_seconds = min(args.budget_seconds, 5.0) if args.budget_seconds != DEFAULT_BUDGET else 5.0
        args.out_csv = os.path.join(args.out_dir, "returns.csv")
        args.classic_episodes = min(args.classic_episodes, 2)
        args.seeds = [42]
        args.core_only = True
    launch(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
