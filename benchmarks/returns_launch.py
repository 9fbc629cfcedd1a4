"""returns.py's batch (parent process): the cell matrix, the sb3_cbear snapshot, and the launcher of the cell and
calibration subprocesses (``python -m benchmarks.returns --cell JSON`` / ``--calibrate...``, from the checkout's root,
importing sb3_cbear from the snapshot: :func:`use_snapshot`)."""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

from . import common
from .returns_aggregate import aggregate
from .returns_cells import finished_keys
from .returns_config import (
    ALGOS,
    CORE_SEEDS,
    DATASETS,
    MUJOCO,
    PEER_RUNNER,
    PEERS,
    SWEEP,
    cell_steps,
    command_line,
)
from .returns_variants import calibration_entry, calibration_variant, canonical_variant, check_variant

# the command line the cell and calibration subprocesses run, from the checkout's root (cwd=common.REPO_ROOT): this
# checkout's benchmark code, the snapshot's sb3_cbear (SNAPSHOT_ENV)
RETURNS_MODULE = [sys.executable, "-m", "benchmarks.returns"]
SNAPSHOT_ENV = "SB3_CBEAR_SNAPSHOT"  # set by worker_env: the snapshot folder whose sb3_cbear a worker imports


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
    """The environment of a worker of the snapshot ``snap``: its folder in SNAPSHOT_ENV (read by
    :func:`use_snapshot`) and first on PYTHONPATH (where a plain interpreter of the worker's finds the snapshot's
    sb3_cbear: ``weights_at.py``'s ``python -c``); one thread."""
    env = dict(os.environ)
    env[SNAPSHOT_ENV] = snap
    env["PYTHONPATH"] = snap + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["OMP_NUM_THREADS"] = "1"
    env["MKL_NUM_THREADS"] = "1"
    env["MUJOCO_GL"] = env.get("MUJOCO_GL", "egl")
    return env


def use_snapshot(snap: str | None) -> None:
    """In a worker (``snap``: its SNAPSHOT_ENV), import sb3_cbear from the snapshot, before anything else imports it.

    Kept on purpose, and the one ``sys.path`` edit of the returns benchmark: under ``python -m benchmarks.returns`` the
    checkout's root is first on ``sys.path``, ahead of PYTHONPATH, so its own sb3_cbear would shadow the snapshot's.
    The package is imported here with the snapshot first on the path (then taken off again); its submodules follow the
    package's ``__path__``, so every later ``import sb3_cbear...`` is the snapshot's, however old, while ``benchmarks``
    stays the checkout's. No-op for ``snap`` None or empty.

    :raises RuntimeError: sb3_cbear was imported from elsewhere first
    """
    if not snap:
        return
    loaded = sys.modules.get("sb3_cbear")
    if loaded is None:
        sys.path.insert(0, snap)
        try:
            import sb3_cbear as loaded
        finally:
            sys.path.remove(snap)
    where = os.path.dirname(os.path.realpath(str(loaded.__file__)))
    if where != os.path.join(os.path.realpath(snap), "sb3_cbear"):
        raise RuntimeError(f"sb3_cbear was imported from {where}, not from the snapshot {snap}")


def matrix(core: bool = True, sweep: bool = True, algos: list[str] | None = None,
           variants: list[str] | None = None, seeds: list[int] | None = None,
           variant_algos: Sequence[str] = ("cbear",)) -> list[tuple[str, str, str, int]]:
    """Cells (dataset, algo, variant, seed) in launch order: the core matrix, the λ sweep (``quality_weight``), then
    ``variants`` (extra cells of each of ``variant_algos``, CBEAR by default, e.g. ``actor_objective=eq7,pairing=neighbor``,
    or BEAR's ``policy_kwargs.test_action=mean``, on every dataset and seed), each checked against the algorithm's
    constructor (``returns_variants.check_variant``) and named in its canonical spelling. ``seeds``: the core and
    variant seeds (default ``CORE_SEEDS``)."""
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
                    cells.append((ds, "cbear", canonical_variant("cbear", f"quality_weight={lam}"), seed))
    for variant in variants or []:
        for algo in variant_algos:
            check_variant(algo, variant)  # fail before anything runs
    for variant in variants or []:
        for algo in variant_algos:
            named = canonical_variant(algo, variant)
            for seed in seeds:
                for ds in DATASETS:
                    cells.append((ds, algo, named, seed))
    return cells


def launch(args: argparse.Namespace) -> None:
    commit, snap = make_snapshot(args.commit)
    env = worker_env(snap)
    print(f"{common.utc_now()} snapshot of sb3_cbear at {commit}: {snap}", flush=True)
    cal_path = args.calibration
    ours = [a for a in args.algos if a in ALGOS]
    # peers are anchored to our CBEAR's calibrated ms/step, so CBEAR is calibrated whenever ours are
    if not os.path.isfile(cal_path) or (ours and not args.no_calibrate):
        cmd = [*RETURNS_MODULE, "--calibrate", "--calib-seconds", str(args.calib_seconds),
               "--calibration", cal_path, "--datasets", *args.datasets,
               "--algos", *(ours if "cbear" in ours else ["cbear", *ours])]
        print(f"{common.utc_now()} calibrating: {' '.join(cmd)}", flush=True)
        subprocess.run(cmd, env=env, check=True, cwd=common.REPO_ROOT)
    with open(cal_path, encoding="utf-8") as f:
        cal = json.load(f)
    ms = dict(cal["ms_per_step"])
    peers = [a for a in args.algos if a in PEERS]
    if peers:
        peer_path = args.peer_calibration
        if not args.no_calibrate or not os.path.isfile(peer_path):
            cmd = [*RETURNS_MODULE, "--calibrate-peers", "--calib-seconds", str(args.calib_seconds),
                   "--calibration", cal_path, "--peer-calibration", peer_path, "--datasets", *args.datasets,
                   "--algos", *peers]
            print(f"{common.utc_now()} calibrating peers: {' '.join(cmd)}", flush=True)
            subprocess.run(cmd, env=env, check=True, cwd=common.REPO_ROOT)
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
                               seeds=args.seeds, variant_algos=args.variant_algos)
             if c[0] in args.datasets]
    done = finished_keys(args.out_csv)
    budget = float(args.budget_seconds)
    todo = [c for c in cells if (c[0], c[1], c[2], c[3], round(budget, 3)) not in done]
    print(f"{common.utc_now()} budget {budget:.0f} s calibrated training per cell; {len(cells)} cells, "
          f"{len(cells) - len(todo)} already done, {len(todo)} to run, {args.workers} workers", flush=True)
    if args.together:
        todo = group_seeds(todo)
        print(f"  --together: our cells' seeds train together: {len(todo)} runs", flush=True)
    deadline = parse_deadline(args.deadline)

    def estimate(cell: tuple) -> float:
        return cell_estimate(cell, budget * args.slowdown, args.overhead_seconds)

    total_est = sum(estimate(c) for c in todo)
    end = dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=total_est / args.workers)
    print(f"  estimate: {len(todo)} x ({budget:.0f} s x slowdown {args.slowdown} + "
          f"{args.overhead_seconds:.0f} s set-up/eval) / "
          f"{args.workers} workers = {total_est / args.workers / 60:.0f} min, ending ~{end:%H:%M} UTC"
          + (f"; deadline {deadline:%H:%M} UTC" + (" (EXCEEDED: lower --budget-seconds)" if end > deadline else "")
             if deadline else ""),
          flush=True)
    command = command_line()
    run_id = f"{commit}-{int(time.time())}"
    logdir = os.path.join(tempfile.gettempdir(), "returns-cells")
    os.makedirs(logdir, exist_ok=True)
    running: list[tuple[subprocess.Popen, tuple, float, Any]] = []
    queue = list(todo)
    durations: list[float] = []
    while queue or running:
        while queue and len(running) < args.workers:
            ds, algo, variant, seed = queue[0]
            seeds = list(seed) if isinstance(seed, tuple) else [seed]
            est = (sorted(durations)[len(durations) // 2] if durations else estimate(queue[0]))
            if deadline and dt.datetime.now(dt.timezone.utc) + dt.timedelta(seconds=est * 1.1) > deadline:
                print(f"{common.utc_now()} deadline: not starting {len(queue)} cells: {queue}", flush=True)
                queue = []
                break
            queue.pop(0)
            # a variant timed by --calibrate-variants trains for its own calibrated step count (an entry of the same
            # arguments, whatever its spelling, the legacy short keys of an older entry included)
            timed = args.timed_as or (calibration_variant(algo, variant, ds) if algo in ALGOS else "default")
            key = calibration_entry([k for k in ms if "[" in k], algo, timed, ds) or f"{algo}/{ds}"
            spec = {
                "dataset": ds, "algo": algo, "variant": variant, "seed": seeds[0], "seeds": seeds, "budget_s": budget,
                "ms_per_step": ms[key],
                "steps": cell_steps(budget, ms[key]),
                "n_eval_episodes": args.mujoco_episodes if ds in MUJOCO else args.classic_episodes,
                "snapshot_commit": commit, "snapshot_dir": snap, "command": command, "run_id": run_id, "out_csv": args.out_csv,
            }
            log = open(os.path.join(logdir, cell_log_name(ds, algo, variant, "+".join(map(str, seeds)))), "w")
            p = subprocess.Popen([*RETURNS_MODULE, "--cell", json.dumps(spec)],
                                 env=env, stdout=log, stderr=subprocess.STDOUT, cwd=common.REPO_ROOT)
            running.append((p, (ds, algo, variant, seed, spec["steps"]), time.time(), log))
            print(f"{common.utc_now()} start {ds}/{algo}/{variant}/seed {'+'.join(map(str, seeds))}: {spec['steps']} "
                  f"steps{' each, trained together' if len(seeds) > 1 else ''}", flush=True)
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


def parse_deadline(text: str) -> dt.datetime | None:
    """``HH:MM`` UTC as the next such moment (today's, or tomorrow's once passed); None for ""."""
    if not text:
        return None
    hh, mm = (int(x) for x in text.split(":"))
    now = dt.datetime.now(dt.timezone.utc)
    deadline = now.replace(hour=hh, minute=mm, second=0, microsecond=0)
    return deadline + dt.timedelta(days=1) if deadline < now else deadline


def cell_estimate(cell: tuple, training_s: float, overhead_s: float) -> float:
    """Wall seconds a cell is expected to take; K seeds trained together: about 0.75 K cells' training (speed.py
    --members), K evaluations."""
    k = len(cell[3]) if isinstance(cell[3], tuple) else 1
    return training_s + overhead_s if k == 1 else 0.75 * k * training_s + k * overhead_s


def group_seeds(cells: list[tuple]) -> list[tuple]:
    """``--together``: the cells of one (dataset, algorithm, variant) of ours become one cell whose seeds train as the
    members of one member-batched run (``seed`` is then the tuple of the seeds); peers' cells stay one per seed."""
    grouped: dict[tuple, list[int]] = {}
    out: list[tuple] = []
    for ds, algo, variant, seed in cells:
        if algo not in ALGOS:
            out.append((ds, algo, variant, seed))
            continue
        key = (ds, algo, variant)
        if key not in grouped:
            grouped[key] = []
            out.append(key)
        grouped[key].append(seed)
    return [(*c, tuple(grouped[c])) if len(c) == 3 else c for c in out]


def cell_log_name(ds: str, algo: str, variant: str, seed: int | str) -> str:
    """``ds-algo-variant-seed.log``; a variant too long for one file name (255 bytes) keeps its first 150 characters
    and a hash of the whole, so two long variants never share a log."""
    if len(variant) > 150:
        variant = f"{variant[:150]}~{hashlib.sha1(variant.encode()).hexdigest()[:10]}"
    return f"{ds}-{algo}-{variant}-{seed}.log"
