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

Code: this file is the command line (the launcher starts ``python -m benchmarks.returns --cell JSON`` and
``--calibrate...`` subprocesses of it, which import sb3_cbear from the snapshot: ``returns_launch.use_snapshot``) and
re-exports the names of its parts beside it: ``returns_config`` (matrix, result files, CSV columns),
``returns_variants`` (a variant is constructor keywords, checked against the algorithm's constructor;
``PACKAGED_CBEAR_YAML``, ``YAML_OFF``), ``returns_legacy`` (the rows already in returns.csv, whose variants are in the
benchmark's former short keys, and their relabeling: ``FORMER_*``, ``BEFORE_PACKAGED_YAML``, only for those rows),
``returns_model`` (model building), ``returns_calibration``, ``returns_cells`` (one cell, the CSV), ``returns_launch``
(matrix, snapshot, batch) and ``returns_aggregate`` (summary and plots). Run it from the repository root as a module
(``python -m benchmarks.returns``): benchmarks/ is a namespace package, its parts import each other relatively.

Commands::

    python -m benchmarks.returns --quick                 # 2 tiny cells, ~1 min, writes /tmp/returns_quick/
    python -m benchmarks.returns --calibrate             # only the calibration
    python -m benchmarks.returns --launch                # calibrate, core matrix, then the lambda sweep
    python -m benchmarks.returns --launch --budget-seconds 100 --deadline 07:30
    python -m benchmarks.returns --aggregate             # summary CSV/MD and learning-curve PNGs
    python -m benchmarks.returns --launch --algos d3rlpy-cql d3rlpy-iql d3rlpy-td3bc --no-calibrate
                                                         # d3rlpy peers (peer venv, benchmarks/peers/), budgets
                                                         # anchored to the existing calibration.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

# The parts live beside this file; every name other code uses as returns.X is re-exported here.
from .returns_aggregate import aggregate, cpu_hours_estimate, label, load_cells, plot_curves, write_summary_md
from .returns_calibration import (
    calibrate,
    calibrate_peers,
    calibrate_variants,
    merge_peer_calibration,
)
from .returns_cells import append_rows, finish_cell, finished_keys, run_cell, run_peer_cell
from .returns_config import (
    ALGOS,
    CALIBRATION_JSON,
    COLUMNS,
    CORE_SEEDS,
    DATASETS,
    DEFAULT_BUDGET,
    ISSUE_STEPS,
    MUJOCO,
    N_SEGMENTS,
    N_TRIPLETS,
    OOD_PROBE,
    PEER_CALIBRATION_JSON,
    PEER_RUNNER,
    PEER_SPEED_LABEL,
    PEERS,
    RESULTS_CSV,
    SWEEP,
    VARIANT_CALIBRATION_JSON,
    command_line,
    dataset_path,
)
from .returns_launch import SNAPSHOT_ENV, launch, make_snapshot, matrix, use_snapshot, worker_env
from .returns_model import build_model
from .returns_variants import (
    BEFORE_PACKAGED_YAML,
    EQ7_EXACT,
    FORMER_BEAR_DEFAULTS,
    FORMER_CBEAR_DEFAULTS,
    FORMER_DEFAULTS,
    FORMER_PACKAGED_YAML,
    LEGACY_CBEAR_DEFAULT,
    LEGACY_PACKAGED_CBEAR_YAML,
    PACKAGED_CBEAR_YAML,
    PRE_ISSUE13_SNAPSHOTS,
    YAML_OFF,
    calibration_entry,
    calibration_variant,
    canonical_variant,
    cell_key,
    check_variant,
    constructor_kwargs,
    is_historical,
    merge_variant,
    row_variant,
    todays_variant,
    variant_key,
    variant_kwargs,
    variant_name,
)
from .timing import interleaved_blocks, paired_ratio, train_ms_per_step

__all__ = [
    "ALGOS", "BEFORE_PACKAGED_YAML", "CALIBRATION_JSON", "COLUMNS", "CORE_SEEDS", "DATASETS", "DEFAULT_BUDGET",
    "EQ7_EXACT", "FORMER_BEAR_DEFAULTS", "FORMER_CBEAR_DEFAULTS", "FORMER_DEFAULTS", "FORMER_PACKAGED_YAML", "ISSUE_STEPS",
    "LEGACY_CBEAR_DEFAULT", "LEGACY_PACKAGED_CBEAR_YAML", "MUJOCO", "N_SEGMENTS", "N_TRIPLETS", "OOD_PROBE",
    "PACKAGED_CBEAR_YAML", "PEER_CALIBRATION_JSON", "PEER_RUNNER", "PEER_SPEED_LABEL", "PEERS",
    "PRE_ISSUE13_SNAPSHOTS", "RESULTS_CSV", "SNAPSHOT_ENV", "SWEEP", "VARIANT_CALIBRATION_JSON", "YAML_OFF",
    "aggregate", "append_rows", "build_model", "calibrate", "calibrate_peers", "calibrate_variants",
    "calibration_entry", "calibration_variant", "canonical_variant", "cell_key", "check_variant", "command_line",
    "constructor_kwargs", "cpu_hours_estimate", "dataset_path", "finish_cell", "finished_keys", "interleaved_blocks",
    "is_historical",
    "label", "launch", "load_cells", "main", "make_snapshot", "matrix", "merge_peer_calibration", "merge_variant",
    "paired_ratio", "plot_curves", "row_variant", "run_cell", "run_peer_cell", "todays_variant", "train_ms_per_step",
    "use_snapshot", "variant_key", "variant_kwargs", "variant_name", "worker_env", "write_summary_md",
]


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
                        "step does the same work, e.g. another quality_weight)")
    p.add_argument("--variants", nargs="*", default=[],
                   help="extra CBEAR cells per dataset and core seed, each constructor keywords KEY=VALUE[,KEY=VALUE...] "
                        "(values true/false, null, numbers, strings; a policy keyword as policy_kwargs.NAME=VALUE), e.g. "
                        "backbone=td3,quality_weight=0 or actor_objective=eq7,pairing=neighbor (with --core-only and "
                        "--algos cbear: only those, the default cells being done)")
    p.add_argument("--variant-algos", nargs="+", choices=["cbear", "bear", "hybrid"], default=["cbear"],
                   help="the algorithms the --variants cells run (default cbear), e.g. bear with "
                        "policy_kwargs.test_action=mean")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--mujoco-episodes", type=int, default=5)
    p.add_argument("--classic-episodes", type=int, default=10)
    p.add_argument("--core-only", action="store_true")
    p.add_argument("--variants-only", action="store_true", help="only the --variants cells (no core matrix, no sweep)")
    p.add_argument("--seeds", nargs="+", type=int, default=CORE_SEEDS, help="seeds of the core and variant cells")
    p.add_argument("--sweep-only", action="store_true")
    p.add_argument("--together", action=argparse.BooleanOptionalAction, default=True,
                   help="train the seeds of each of our cells together, as one member-batched run (issue 14; "
                   "default); --no-together: each seed as its own cell")
    p.add_argument("--deadline", default="", help="HH:MM UTC: no cell is started that would end after it")
    p.add_argument("--overhead-seconds", type=float, default=40.0, help="set-up + evaluation per cell, for estimates")
    p.add_argument("--slowdown", type=float, default=1.65,
                   help="wall / calibrated training time with 2 workers (measured 1.65 on BEAR, 2026-12-14), for estimates")
    p.add_argument("--out-csv", default=RESULTS_CSV)
    p.add_argument("--out-dir", default=os.path.join(tempfile.gettempdir(), "returns_quick"))
    p.add_argument("--no-aggregate", action="store_true")
    args = p.parse_args(argv)
    use_snapshot(os.environ.get(SNAPSHOT_ENV))  # a worker of launch(): the snapshot's sb3_cbear, not the checkout's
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
