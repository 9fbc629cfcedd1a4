"""Smoke test of benchmarks/returns.py and benchmarks/common.py: matrix, statistics, resumability, aggregates.

No training: the rows are synthetic (a real cell is exercised by ``python -m benchmarks.returns --quick``).
"""

from __future__ import annotations

import importlib.util
import os
import sys

import numpy as np
import pytest

from bench_modules import BENCH
from bench_modules import load_benchmark as _load

returns = _load("returns")
common = _load("common")
legacy = _load("returns_legacy")


def test_matrix_priority_order():
    cells = returns.matrix()
    core, sweep = cells[:75], cells[75:]  # 5 datasets x 3 algorithms x 5 seeds, then the λ sweep
    assert len(core) == 75 and len(sweep) == 18
    assert {c[2] for c in core} == {"default"}
    assert {c[0] for c in core} == set(returns.DATASETS) and {c[1] for c in core} == set(returns.ALGOS)
    assert {c[3] for c in core} == {42, 123, 456, 789, 1011}
    assert all(c[1] == "cbear" and c[2] in ("quality_weight=0.0", "quality_weight=0.5") and c[3] in (42, 123, 456)
               for c in sweep)
    assert returns.variant_kwargs("cbear", "quality_weight=0.5") == {"quality_weight": 0.5}


def test_statistics():
    assert common.iqm([1, 2, 3, 4]) == pytest.approx(2.5)
    assert common.iqm([0, 1, 1, 1, 100]) < 10  # the outer quartiles do not count fully
    lo, hi = common.bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0], seed=0)
    assert lo <= common.iqm([1, 2, 3, 4, 5]) <= hi
    assert (lo, hi) == common.bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0], seed=0)  # seeded
    assert common.normalized_auc([0, 5, 10], [2, 2, 2], 10) == pytest.approx(2.0)
    assert common.normalized_auc([0, 10], [0, 10], 10) == pytest.approx(5.0)
    assert np.isnan(common.normalized_auc([0], [1], 10))


def _rows(ds, algo, seed, final_return, budget=10.0, run_id="r1", complete=True, variant="default"):
    rows = []
    n = returns.N_SEGMENTS + 1 if complete else 3
    for k in range(n):
        rows.append({
            "dataset": ds, "env_id": "Pendulum-v1", "algo": algo, "variant": variant, "seed": seed,
            "budget_s": budget, "ms_per_step": 10.0, "steps": 1000, "eval_index": k, "step": 200 * k,
            "calib_time_s": 2.0 * k, "mean_return": final_return * k / 5, "normalized_score": final_return / 10 * k / 5,
            "clf_acc_train": 0.7 if k else "", "ood_rate": 0.3, "transitivity": 1.0 if k == 5 and algo != "bear" else "",
            "final": int(k == returns.N_SEGMENTS), "date": f"2026-12-14T00:00:0{k}Z", "run_id": run_id,
        })
    return rows


def test_resume_and_aggregate(tmp_path):
    csv_path = str(tmp_path / "returns.csv")
    for seed, r in ((42, 100.0), (123, 200.0), (456, 300.0)):
        returns.append_rows(csv_path, _rows("pendulum", "cbear", seed, r))
    returns.append_rows(csv_path, _rows("pendulum", "bear", 42, 50.0))
    returns.append_rows(csv_path, _rows("pendulum", "bear", 123, 999.0, run_id="killed", complete=False))
    done = returns.finished_keys(csv_path)
    assert ("pendulum", "cbear", "default", 42, 10.0) in done
    assert ("pendulum", "bear", "default", 123, 10.0) not in done  # an interrupted cell is re-run
    summary = returns.aggregate(csv_path, str(tmp_path))
    by = {s["algo"]: s for s in summary}
    assert by["cbear"]["n_seeds"] == 3 and by["bear"]["n_seeds"] == 1
    assert by["cbear"]["return_mean"] == pytest.approx(200.0)
    assert by["cbear"]["iqm_ci_lo"] <= by["cbear"]["iqm"] <= by["cbear"]["iqm_ci_hi"]
    # linear curve from 0 to R over the whole budget: time-averaged return R / 2
    assert by["cbear"]["auc_return_mean"] == pytest.approx(100.0)
    assert by["cbear"]["transitivity_mean"] == pytest.approx(1.0)
    assert by["cbear"]["todays_variant"] == "default"
    for name in ("returns_summary.csv", "returns_summary.md", "returns_pendulum.png"):
        assert os.path.getsize(tmp_path / name) > 0


def test_matrix_with_peers():
    cells = returns.matrix(core=True, sweep=False, algos=list(returns.PEERS))
    assert len(cells) == 5 * len(returns.CORE_SEEDS) * len(returns.PEERS) and {c[1] for c in cells} == set(returns.PEERS)
    assert set(returns.PEER_SPEED_LABEL) == set(returns.PEERS)


def test_peer_runner_names_file_and_key_of_bad_hdf5(tmp_path):
    h5py = pytest.importorskip("h5py")
    peer_runner = _load_file("peer_runner", os.path.join(BENCH, "peers", "d3rlpy_returns.py"))
    path = tmp_path / "bad.hdf5"
    with h5py.File(path, "w") as f:
        for key in ("observations", "actions", "terminals", "timeouts"):
            f[key] = np.zeros((4, 2), np.float32)
    with pytest.raises(SystemExit, match=r"bad\.hdf5.*rewards"):
        peer_runner.read_hdf5(str(path))
    with h5py.File(path, "a") as f:
        f["rewards"] = np.zeros(3, np.float32)
    with pytest.raises(SystemExit, match=r"bad\.hdf5.*'rewards' has 3 rows, expected 4"):
        peer_runner.read_hdf5(str(path))


def _load_file(name: str, path: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("peer_return, verdict", [(50.0, "reproduced at our budget"), (900.0, "not reproduced: a peer")])
def test_claims_peer_row(tmp_path, monkeypatch, peer_return, verdict):
    """Table A2 is about the paper's CBEAR (Appendix A.4's form) against CQL / IQL / TD3+BC: BC is not in it."""
    claims = _load("claims")
    csv_path = str(tmp_path / "returns.csv")
    for ds in claims.PAPER_TABLE_A2_DATASETS:
        for seed, jitter in ((42, 0.0), (123, 5.0), (456, -5.0)):
            returns.append_rows(csv_path, _rows(ds, "cbear", seed, 500.0 + jitter, variant=claims.PAPER_FORM))
            returns.append_rows(csv_path, _rows(ds, "cbear", seed, -900.0 + jitter))  # the default: not Table A2's
            for peer in returns.PEERS:  # BC far above CBEAR: ignored
                returns.append_rows(csv_path, _rows(ds, peer, seed, (2000.0 if peer == "d3rlpy-bc" else peer_return) + jitter))
    monkeypatch.setattr(claims, "RES", str(tmp_path))
    rows, _ = claims.build_rows()
    row = next(r for r in rows if r["claim"].startswith("vs CQL"))
    assert row["verdict"].startswith(verdict)
    assert "halfcheetah: CBEAR" in row["ours"] and "td3bc" in row["ours"] and ", bc " not in row["ours"]


def test_summary_variant_relabels_a_stale_summary():
    """A summary aggregated before issue 13 calls pre-issue-13 CBEAR cells "default": their snapshots say otherwise."""
    claims = _load("claims")
    old = next(iter(returns.PRE_ISSUE13_SNAPSHOTS))
    assert claims.summary_variant({"algo": "cbear", "variant": "default", "snapshot_commits": old}) == claims.PAPER_FORM
    assert (claims.summary_variant({"algo": "cbear", "variant": "lambda=0.0", "snapshot_commits": old})
            == f"{claims.PAPER_FORM},lambda=0.0")
    assert (claims.summary_variant({"algo": "cbear", "variant": claims.PAPER_FORM, "snapshot_commits": old})
            == claims.PAPER_FORM)
    assert claims.summary_variant({"algo": "cbear", "variant": "default", "snapshot_commits": "abc1234"}) == "default"
    assert claims.summary_variant({"algo": "bear", "variant": "default", "snapshot_commits": old}) == "default"


@pytest.mark.parametrize("default_returns, verdict", [((500.0, 520.0), "met"), ((200.0, 220.0), "not met")])
def test_issue13_default_against_bc(tmp_path, monkeypatch, default_returns, verdict):
    """Two seeds each: default − BC and its bootstrap CI in README's cbear_default table and CLAIMS' issue-13 row."""
    claims = _load("claims")
    tables = _load("readme_tables")
    csv_path = str(tmp_path / "returns.csv")
    for seed, r in zip((42, 123), default_returns, strict=True):
        returns.append_rows(csv_path, _rows("halfcheetah", "cbear", seed, r))
    for seed, r in ((42, 300.0), (123, 340.0)):  # final scores 30 and 34 (normalized_score = return / 10)
        returns.append_rows(csv_path, _rows("halfcheetah", "d3rlpy-bc", seed, r))
        returns.append_rows(csv_path, _rows("halfcheetah", "d3rlpy-td3bc", seed, r - 200.0))
        returns.append_rows(csv_path, _rows("halfcheetah", "bear", seed, r - 250.0))
    returns.aggregate(csv_path, str(tmp_path))
    # default's scores 50/52 (or 20/22) against BC's 30/34: each mean of two takes 3 values, so the 95% CI is the range
    d = (sum(default_returns) / 20.0) - 32.0
    expected = f"{d:.1f} [{d - 3:.1f}, {d + 3:.1f}]"

    monkeypatch.setattr(tables, "RESULTS", str(tmp_path))
    block = tables.cbear_default_block()
    assert "**halfcheetah, 10 s**" in block
    bc_row = next(line for line in block.splitlines() if line.startswith("| d3rlpy BC |"))
    assert bc_row.endswith(f"| {expected} |"), bc_row
    assert block.index("CBEAR default") < block.index("d3rlpy BC") < block.index("d3rlpy TD3+BC") < block.index("| BEAR |")

    monkeypatch.setattr(claims, "RES", str(tmp_path))
    rows, _ = claims.build_rows()
    row = next(r for r in rows if r["claim"] == "issue 13: default CBEAR ≥ BC, TD3+BC, BEAR (halfcheetah)")
    assert row["verdict"].startswith(verdict + (":" if verdict == "not met" else ";")), row["verdict"]
    assert f"default − BC {d:.1f} [95% CI {d - 3:.1f}, {d + 3:.1f}; excludes 0]" in row["ours"]
    if verdict == "not met":
        assert "below BC" in row["verdict"] and "TD3+BC" not in row["verdict"].split(";")[0]
    pending = next(r for r in rows if r["claim"].startswith("issue 13: default CBEAR ≥") and "(hopper)" in r["claim"])
    assert pending["verdict"] == "pending" and pending["command"].startswith("pending: python -m benchmarks.returns --launch")


@pytest.mark.slow
def test_peer_cell_end_to_end(tmp_path):
    """A real d3rlpy TD3+BC cell through returns.py (needs the peer venv: python benchmarks/peers/make_venv.py)."""
    from benchmarks.peers.make_venv import is_ready

    if not is_ready():
        pytest.skip("no peer venv (python benchmarks/peers/make_venv.py)")
    spec = {"dataset": "pendulum", "algo": "d3rlpy-td3bc", "variant": "default", "seed": 0, "budget_s": 1.0,
            "ms_per_step": 10.0, "steps": 10, "n_eval_episodes": 1, "out_csv": str(tmp_path / "r.csv")}
    if not os.path.isfile(returns.dataset_path("pendulum")):
        pytest.skip("no ../shared/datasets/pendulum-medium.hdf5")
    rows = returns.run_peer_cell(spec)
    assert [r["eval_index"] for r in rows] == list(range(returns.N_SEGMENTS + 1))
    assert all(0.0 <= r["ood_rate"] <= 1.0 for r in rows) and rows[-1]["final"] == 1
    assert returns.finished_keys(spec["out_csv"]) == {("pendulum", "d3rlpy-td3bc", "default", 0, 1.0)}


def test_variant_cells():
    """A variant is constructor keywords, named in canonical order and spelling; each key and value is checked against
    the constructor, and so is the combination (a setting the chosen parts do not read)."""
    cells = returns.matrix(core=False, sweep=False, variants=["quality_weight=0,backbone=td3"])
    assert len(cells) == 5 * len(returns.CORE_SEEDS) and {c[2] for c in cells} == {"backbone=td3,quality_weight=0.0"}
    assert returns.variant_kwargs("cbear", "backbone=td3,partners_in_batch=true,quality_weight=0,"
                                  "actor_max_grad_norm=null,tau=0.01") == {
        "backbone": "td3", "partners_in_batch": True, "quality_weight": 0.0, "actor_max_grad_norm": None, "tau": 0.01}
    assert returns.variant_kwargs("cbear", "neighbor_epsilon=inf,pairing=neighbor,max_neighbors=8") == {
        "neighbor_epsilon": float("inf"), "pairing": "neighbor", "max_neighbors": 8}
    for removed in ("clone_loss=mse", "q_normalization=mean_abs", "lambda=0.0", "seed=3", "policy_kwargs.bogus=1"):
        with pytest.raises(ValueError, match=f"unknown variant '{removed}' for cbear"):
            returns.matrix(core=False, sweep=False, variants=[removed])
    with pytest.raises(ValueError, match="backbone must be one of 'sac', 'td3', got 'ddpg'"):
        returns.variant_kwargs("cbear", "backbone=ddpg")
    with pytest.raises(ValueError, match="max_neighbors must be an integer"):
        returns.variant_kwargs("cbear", "max_neighbors=2.5")
    with pytest.raises(ValueError, match="entropy_weight=0.0 is a setting of backbone='sac'"):
        returns.matrix(core=False, sweep=False, variants=["backbone=td3,entropy_weight=0"])


def test_interleaved_blocks_rotates_and_sizes():
    calls = []
    runners = {k: (lambda n, k=k: calls.append((k, n)) or {"a": 1.0, "b": 100.0}[k]) for k in ("a", "b")}
    blocks, rounds = returns.interleaved_blocks(runners, seconds_each=0.0, block_seconds=0.05)
    assert rounds == 5 and blocks == {"a": [1.0] * 5, "b": [100.0] * 5}
    assert [k for k, _ in calls[:4]] == ["a", "b", "b", "a"]  # order rotated each round
    assert dict(calls[-2:]) == {"a": 50, "b": 2}  # blocks sized to ~block_seconds from the running median


def test_former_defaults_relabel_cells_in_todays_terms():
    """BEAR cells run before its argmax-Q test action (93a4623) are 'test_action=mean', later ones its default;
    CBEAR cells of issue 13's first default keep their actor_wd=0 label; other algorithms are never relabeled."""
    row = dict(algo="bear", variant="default", snapshot_commit="86511a3")
    assert returns.row_variant(row) == "test_action=mean"
    assert returns.row_variant({**row, "snapshot_commit": "2318ade"}) == "default"
    assert returns.row_variant(dict(algo="cbear", variant="lambda=0.0", snapshot_commit="0fa7f87")) == "actor_wd=0,lambda=0.0"
    assert returns.row_variant(dict(algo="d3rlpy-bc", variant="default", snapshot_commit="86511a3")) == "default"


def test_packaged_cbear_yaml_is_the_variant_the_benchmark_names():
    """PACKAGED_CBEAR_YAML must say what sb3_cbear/hyperparams ships, and every other dataset's CBEAR YAML is empty;
    the legacy label of the cells that ran it (LEGACY_PACKAGED_CBEAR_YAML) must be the same arguments."""
    from sb3_cbear.hyperparams import load_hyperparams

    env_ids = {"pendulum": "Pendulum-v1", "mountaincarcontinuous": "MountainCarContinuous-v0",
               "halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5", "walker2d": "Walker2d-v5"}
    for ds, env_id in env_ids.items():
        shipped = load_hyperparams(env_id, "cbear")
        assert shipped == returns.variant_kwargs("cbear", returns.PACKAGED_CBEAR_YAML.get(ds, "default")), ds
    assert all(returns.canonical_variant("cbear", v) == v for v in returns.PACKAGED_CBEAR_YAML.values())
    assert set(returns.LEGACY_PACKAGED_CBEAR_YAML) == set(returns.PACKAGED_CBEAR_YAML)
    for ds, label in returns.LEGACY_PACKAGED_CBEAR_YAML.items():
        assert legacy.legacy_in_todays_arguments("cbear", label) == returns.variant_kwargs(
            "cbear", returns.PACKAGED_CBEAR_YAML[ds]), ds


def test_cells_are_named_after_todays_packaged_yaml():
    """On a dataset with a CBEAR YAML: a variant cell with the YAML's settings is a default cell, a default cell of a
    snapshot before the YAML ran the constructor's defaults ("yaml=off"); other datasets and algorithms are untouched."""
    yaml = returns.LEGACY_PACKAGED_CBEAR_YAML["halfcheetah"]  # as the historical cells were launched
    old = "15bde1f"  # a snapshot before the YAML, of the constructor default of today
    assert old in returns.BEFORE_PACKAGED_YAML["halfcheetah"] and old not in returns.FORMER_CBEAR_DEFAULTS
    cell = dict(algo="cbear", dataset="halfcheetah", snapshot_commit="abc1234")
    assert returns.row_variant({**cell, "variant": yaml, "snapshot_commit": old}) == "default"
    assert returns.row_variant({**cell, "variant": "default", "snapshot_commit": old}) == "yaml=off"
    assert returns.row_variant({**cell, "variant": "default"}) == "default"  # a snapshot with the YAML
    assert returns.row_variant({**cell, "variant": "lambda=0.0"}) == "lambda=0.0"  # variants are constructor-relative
    # a new row (it records its constructor arguments) is named in today's vocabulary, canonically
    new = {**cell, "constructor_kwargs": "{}"}
    today = returns.PACKAGED_CBEAR_YAML["halfcheetah"]
    assert returns.row_variant({**new, "variant": today}) == "default"
    assert returns.row_variant({**new, "variant": ",".join(reversed(today.split(",")))}) == "default"
    assert returns.row_variant({**new, "variant": "quality_weight=0"}) == "quality_weight=0.0"
    assert returns.row_variant({**new, "dataset": "hopper", "variant": today}) == today
    # the same settings in another order or spelling are the same cell
    reordered = ",".join(reversed(yaml.split(","))).replace("q_weight=2.5", "q_weight=2.50")
    assert returns.row_variant({**cell, "variant": reordered}) == "default"
    assert returns.row_variant({**cell, "dataset": "hopper", "variant": "default", "snapshot_commit": old}) == "default"
    assert returns.row_variant({**cell, "algo": "d3rlpy-bc", "variant": "default", "snapshot_commit": old}) == "default"
    assert returns.variant_kwargs("cbear", "yaml=off") == {}
    # a default cell of a snapshot that shipped an earlier YAML ran that YAML: a variant today
    former = returns.FORMER_PACKAGED_YAML["halfcheetah"]["586b19a"]
    assert former != yaml and returns.row_variant({**cell, "variant": "default", "snapshot_commit": "586b19a"}) == former
    assert returns.row_variant({**cell, "variant": former}) == former
    with pytest.raises(ValueError, match="yaml"):
        returns.variant_kwargs("cbear", "yaml=on")
    # a default cell is timed as the YAML's settings (but its learning rate, which costs nothing); a variant as itself
    timed = returns.calibration_variant("cbear", "default", "halfcheetah")
    assert timed == "backbone=td3,partners_in_batch=true,critic_max_grad_norm=null,actor_max_grad_norm=null"
    assert returns.calibration_variant("cbear", "default", "hopper") == "default"
    assert returns.calibration_variant("cbear", "quality_weight=0.0", "halfcheetah") == "quality_weight=0.0"
    # a learning rate changes no operation of the step: timed as the variant without it
    assert returns.calibration_variant("cbear", "quality_weight=0,learning_rate=0.001", "hopper") == "quality_weight=0.0"
    assert returns.calibration_variant("cbear", "learning_rate=0.001", "hopper") == "default"
    # the entry of the same arguments times it, an older entry in the legacy short keys too
    entries = [f"cbear[{yaml.replace(',lr=0.001', '')}]/halfcheetah", "cbear[policy_delay=2]/halfcheetah"]
    assert returns.calibration_entry(entries, "cbear", timed, "halfcheetah") == entries[0]
    assert returns.calibration_entry(entries, "cbear", timed, "hopper") is None
    assert returns.calibration_entry(entries, "cbear", "backbone=td3", "halfcheetah") is None
    assert returns.calibration_entry([f"cbear[{timed}]/halfcheetah", *entries], "cbear", timed,
                                     "halfcheetah") == f"cbear[{timed}]/halfcheetah"


def test_cell_log_names_fit_a_file_name_and_stay_distinct():
    launch = _load("returns_launch")
    short = launch.cell_log_name("halfcheetah", "cbear", "lambda=0.0", 42)
    assert short == "halfcheetah-cbear-lambda=0.0-42.log"
    long_a = ",".join(f"key{i}=value{i}" for i in range(30))
    long_b = long_a + ",one=more"
    names = {launch.cell_log_name("halfcheetah", "cbear", v, 42) for v in (long_a, long_b)}
    assert len(names) == 2 and all(len(n.encode()) <= 255 for n in names)


def test_together_groups_our_seeds_and_leaves_peers_alone():
    from benchmarks import returns_launch

    cells = [("hopper", "cbear", "default", 42), ("hopper", "d3rlpy-bc", "default", 42),
             ("hopper", "cbear", "default", 123), ("walker2d", "cbear", "default", 42),
             ("hopper", "d3rlpy-bc", "default", 123), ("hopper", "bear", "default", 7)]
    assert returns_launch.group_seeds(cells) == [
        ("hopper", "cbear", "default", (42, 123)), ("hopper", "d3rlpy-bc", "default", 42),
        ("walker2d", "cbear", "default", (42,)), ("hopper", "d3rlpy-bc", "default", 123),
        ("hopper", "bear", "default", (7,))]


def test_a_cell_of_seeds_trained_together_writes_each_seed_as_its_cell(tmp_path, monkeypatch):
    """A real two-seed CBEAR cell (tiny data): one row set per seed, each marked with the seeds it trained with, and
    each seed's final policy that of the seed trained alone (the member-batched engine's promise, test_members.py)."""
    from benchmarks import returns_cells, returns_model
    from tests.algo_fixtures import pendulum_dataset

    data_path = str(tmp_path / "tiny.hdf5")
    pendulum_dataset().save(data_path)
    monkeypatch.setattr(returns_model, "dataset_path", lambda ds: data_path)
    spec = {"dataset": "pendulum", "algo": "cbear", "variant": "default", "seed": 1, "seeds": [1, 2], "budget_s": 1.0,
            "ms_per_step": 10.0, "steps": returns.N_SEGMENTS * 2, "n_eval_episodes": 1,
            "out_csv": str(tmp_path / "r.csv")}
    rows = returns_cells.run_cell(spec)
    assert sorted({(r["seed"], r["seeds_together"]) for r in rows}) == [(1, "1 2"), (2, "1 2")]
    assert returns.finished_keys(spec["out_csv"]) == {("pendulum", "cbear", "default", s, 1.0) for s in (1, 2)}
    alone = returns_cells.run_cell({**spec, "seeds": [2], "seed": 2, "out_csv": str(tmp_path / "alone.csv")})
    together = [r for r in rows if r["seed"] == 2]
    assert [r["step"] for r in together] == [r["step"] for r in alone]
    assert alone[0]["seeds_together"] == ""
    # the same policy at every evaluation (Pendulum returns are continuous in the weights: float32 rounding only)
    np.testing.assert_allclose([r["mean_return"] for r in together], [r["mean_return"] for r in alone], rtol=1e-3)
    # and each seed's own logged classifier accuracy, not the members' mean
    np.testing.assert_allclose([r["clf_acc_train"] for r in together[1:]], [r["clf_acc_train"] for r in alone[1:]],
                               rtol=1e-3)
    # every row records the model's resolved constructor arguments: CBEAR's defaults, every part setting resolved
    import json

    recorded = json.loads(rows[0]["constructor_kwargs"])
    assert all(json.loads(r["constructor_kwargs"]) == {**recorded, "seed": r["seed"]} for r in rows)
    assert {k: recorded[k] for k in ("backbone", "actor_objective", "pairing", "max_neighbors", "partners_in_batch",
                                     "q_weight", "actor_weight_decay", "entropy_weight", "seed", "device")} == {
        "backbone": "sac", "actor_objective": "filtered_bc", "pairing": "knn", "max_neighbors": 10,
        "partners_in_batch": False, "q_weight": 0.0, "actor_weight_decay": 1.0, "entropy_weight": 0.01, "seed": 1,
        "device": "cpu"}
    assert recorded["policy_kwargs"]["actor_weight_decay"] == 1.0 and recorded["n_critics"] == 2
    from sb3_cbear import CBEAR

    assert set(recorded) == set(CBEAR.argument_checks())  # every argument, none left out
    assert not returns.is_historical(rows[0]) and returns.row_variant(rows[0]) == "default"


def test_variant_cells_of_bear():
    """--variant-algos bear: BEAR cells of a variant (its test-time rule); CBEAR's keys are refused for BEAR."""
    variant = "policy_kwargs.test_action=mean"
    cells = returns.matrix(core=False, sweep=False, variants=[variant], variant_algos=["bear"], seeds=[7])
    assert cells == [(ds, "bear", variant, 7) for ds in returns.DATASETS]
    assert returns.variant_kwargs("bear", variant) == {"policy_kwargs": {"test_action": "mean"}}
    with pytest.raises(ValueError, match="unknown variant 'quality_weight=0' for bear"):
        returns.matrix(core=False, sweep=False, variants=["quality_weight=0"], variant_algos=["bear"])
    assert {c[1] for c in returns.matrix(core=False, sweep=False, variants=["quality_weight=0"])} == {"cbear"}
    # BEAR's cells before its argmax-Q test action are that variant in today's terms
    old = dict(algo="bear", dataset="pendulum", variant="default", snapshot_commit="86511a3", seed=1, budget_s=1,
               final="1")
    assert returns.todays_variant(old) == variant


def test_historical_variants_translate_exactly_or_keep_their_label():
    """Every variant of the rows in returns.csv is read by the legacy part only: where it translates into today's
    arguments the constructor accepts them; the labels with a removed option translate to nothing."""
    rows = common.read_csv(os.path.join(BENCH, "results", "returns.csv"))
    assert rows and all(returns.is_historical(r) for r in rows)  # written before the constructor_kwargs column
    untranslated = set()
    for r in rows:
        algo, label = r["algo"], returns.row_variant(r)
        today = returns.todays_variant(r)
        if today is None:
            untranslated.add(label)
        elif algo in returns.ALGOS and today not in ("default", returns.YAML_OFF):
            returns.check_variant(algo, today)  # today's constructor builds it
    removed = ("pair_values=", "bc_weight=", "clone=mse", "q_normalization=mean_abs")
    assert untranslated and all(any(k in v for k in removed) for v in untranslated), untranslated
    # the paper's forms, in today's terms
    names = {legacy.LEGACY_CBEAR_DEFAULT: "actor_objective=eq7,q_weight=1.0,pairing=neighbor",
             legacy.EQ7_EXACT: "actor_objective=eq7,pairing=neighbor", "actor_wd=0,lambda=0.0":
             "quality_weight=0.0,actor_weight_decay=0.0"}
    for label, name in names.items():
        assert returns.variant_name("cbear", legacy.legacy_in_todays_arguments("cbear", label)) == name
    # removed options (and mixes of the former backbones' parts) do not translate
    for label in ("pair_values=critic", "clone=mse", "q_weight=10,q_normalization=mean_abs", "filter=binary",
                  "target=smoothed", "pairing=neighbor,pairs_in_batch=on"):
        assert legacy.legacy_in_todays_arguments("cbear", label) is None, label


def test_a_launch_skips_the_historical_cells_it_repeats(tmp_path):
    """finished_keys names a historical cell also as today's cell of the same arguments: the λ sweep's old
    "lambda=0.0" cells are today's "quality_weight=0.0" ones; a removed option's cells are only their label."""
    csv_path = str(tmp_path / "returns.csv")
    returns.append_rows(csv_path, _rows("hopper", "cbear", 42, 1.0, variant="lambda=0.0"))
    returns.append_rows(csv_path, _rows("hopper", "cbear", 42, 1.0, variant="pair_values=critic"))
    done = returns.finished_keys(csv_path)
    assert {k[2] for k in done} == {"lambda=0.0", "quality_weight=0.0", "pair_values=critic"}
    assert ("hopper", "cbear", returns.matrix(core=False, seeds=[42])[0][2], 42, 10.0) in done


def test_a_worker_imports_sb3_cbear_from_its_snapshot(tmp_path):
    """Under ``python -m benchmarks.returns`` the checkout's root is first on sys.path: use_snapshot must still give the
    snapshot's sb3_cbear (the worker's only sys.path edit), and refuse when another one was imported first."""
    import subprocess

    (tmp_path / "sb3_cbear").mkdir()
    (tmp_path / "sb3_cbear" / "__init__.py").write_text("SNAPSHOT = True\n")
    code = ("import sys; from benchmarks.returns_launch import use_snapshot; use_snapshot(sys.argv[1]); "
            "import sb3_cbear; print(sb3_cbear.__file__, getattr(sb3_cbear, 'SNAPSHOT', False))")
    root = os.path.dirname(BENCH)
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=root, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.split() == [str(tmp_path / "sb3_cbear" / "__init__.py"), "True"], done
    late = subprocess.run([sys.executable, "-c", "import sb3_cbear; " + code, str(tmp_path)], cwd=root,
                          capture_output=True, text=True, timeout=120)
    assert late.returncode != 0 and "not from the snapshot" in late.stderr
