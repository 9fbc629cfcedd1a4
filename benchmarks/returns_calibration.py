"""returns.py's calibration: ms per gradient step of every cell kind, timed side by side (see returns.py's docstring)."""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

from . import common
from .peers.protocol import PeerPool
from .returns_config import PEER_SPEED_LABEL, command_line
from .returns_model import build_model
from .returns_variants import YAML_OFF, canonical_variant, variant_key
from .timing import interleaved_blocks, paired_ratio, train_ms_per_step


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
        "command": command_line(),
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

    from .peers.make_venv import ensure_peer_venv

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
        "command": command_line(),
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


def calibrate_variants(datasets: list[str], variants: list[str], seconds_each: float, out: str, base_calibration: str,
                       block_seconds: float = 0.3) -> dict[str, Any]:
    """ms per step of CBEAR variants that cost more or less than the constructor's defaults (e.g. ``backbone=td3``).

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
    variants = [canonical_variant("cbear", v) for v in variants]  # entries are keyed by the canonical spelling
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
        "command": command_line(),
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

