"""returns.py's matrix, its files and its CSV columns (benchmarks/returns.py re-exports every name)."""

from __future__ import annotations

import os
import shlex
import sys

from . import common

DATASETS = ["pendulum", "mountaincarcontinuous", "halfcheetah", "hopper", "walker2d"]
MUJOCO = {"halfcheetah", "hopper", "walker2d"}
ALGOS = ["cbear", "bear", "hybrid"]
# d3rlpy 2.8.1 peers (optional; benchmarks/peers/d3rlpy_returns.py in the peer venv): returns.py name -> runner --algo,
# and the label of the same algorithm in peers/protocol.py's PeerWorker, which calibration times
PEERS = {"d3rlpy-cql": "cql", "d3rlpy-iql": "iql", "d3rlpy-td3bc": "td3bc", "d3rlpy-bc": "bc"}
PEER_SPEED_LABEL = {"d3rlpy-cql": "d3rlpy CQL", "d3rlpy-iql": "d3rlpy IQL", "d3rlpy-td3bc": "d3rlpy TD3+BC",
                    "d3rlpy-bc": "d3rlpy BC"}
# Five seeds per cell (issue 14: rliable's IQM wants >= 5), trained together by default (returns.py --together)
CORE_SEEDS = [42, 123, 456, 789, 1011]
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
    "command", "run_id", "ood_distance", "seeds_together", "constructor_kwargs",
]
# constructor_kwargs: the model's fully resolved constructor arguments as built (JSON; returns_variants.constructor_kwargs),
# in every row of ours written since variants are constructor keywords; empty in the older rows and in the peers'.



def cell_steps(budget_s: float, ms_per_step: float) -> int:
    """The gradient steps of a cell: its calibrated budget at ``ms_per_step``, in whole evaluation segments."""
    return max(N_SEGMENTS, int(round(budget_s * 1000.0 / ms_per_step / N_SEGMENTS)) * N_SEGMENTS)

def dataset_path(name: str) -> str:
    return common.dataset_file(name)  # $SB3_CBEAR_DATASETS or shared/datasets beside the checkout


def command_line() -> str:
    """This process's command line as ``python -m benchmarks.returns ...`` (the provenance of a result)."""
    return " ".join(shlex.quote(a) for a in ["python", "-m", "benchmarks.returns", *sys.argv[1:]])
