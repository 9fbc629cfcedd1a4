"""d3rlpy BC as a returns-benchmark peer: its wiring through returns.py / speed.py / the two peer scripts, its
settings (built in the peer venv, no training) and the merge that keeps the other peers' calibration entries."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import pytest

from bench_modules import BENCH, load_benchmark

PEERS_DIR = os.path.join(BENCH, "peers")


def _load(name: str, path: str):
    if BENCH not in sys.path:
        sys.path.insert(0, BENCH)
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


returns = load_benchmark("returns")  # package modules (python -m benchmarks.X); the peer scripts below run as files
speed = load_benchmark("speed")
runner = _load("peer_runner_bc", os.path.join(PEERS_DIR, "d3rlpy_returns.py"))
step = _load("peer_step_bc", os.path.join(PEERS_DIR, "d3rlpy_step.py"))


def test_every_peer_is_known_to_both_scripts_and_speed():
    assert returns.PEERS["d3rlpy-bc"] == "bc"
    for name, algo in returns.PEERS.items():
        # calibrate_peers times speed.PEERS[label] with d3rlpy_step.py; run_peer_cell trains with d3rlpy_returns.py
        assert speed.PEERS[returns.PEER_SPEED_LABEL[name]][0] == algo
        assert step.parse_args(["--algo", algo, "--obs-dim", "3", "--act-dim", "1"]).algo == algo
        assert runner.parse_args(["--algo", algo, "--dataset", "x.hdf5", "--steps", "10"]).algo == algo


def test_bc_runner_defaults():
    a = runner.parse_args(["--algo", "bc", "--dataset", "x.hdf5", "--steps", "10"])
    assert (a.batch_size, a.hidden, a.bc_learning_rate, a.bc_observation_scaler) == (256, "256,256", 1e-3, "standard")
    s = step.parse_args(["--algo", "bc", "--obs-dim", "3", "--act-dim", "1"])
    assert (s.batch_size, s.hidden, s.bc_learning_rate) == (256, [256, 256], 1e-3)


_BUILD = r"""
import json, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
import d3rlpy_returns as r, d3rlpy_step as s
a = r.parse_args(["--algo", "bc", "--dataset", "x.hdf5", "--steps", "10"] + sys.argv[2:])
cfg, algo = r.make_algo(a, np.array([-2.0], np.float32), np.array([2.0], np.float32), 10)
sa = s.parse_args(["--algo", "bc", "--obs-dim", "3", "--act-dim", "1"])
scfg, _ = s.make_algo(sa)
print(json.dumps({"type": cfg.get_type(), "settings": s.settings_of(cfg), "step_type": scfg.get_type(),
                  "step_settings": s.settings_of(scfg),
                  "bounds": [np.asarray(cfg.action_scaler.minimum).tolist(), np.asarray(cfg.action_scaler.maximum).tolist()]}))
"""


def _build_in_peer_venv(*extra: str) -> dict:
    sys.path.insert(0, BENCH)
    from peers.make_venv import is_ready, peer_python

    if not is_ready():
        pytest.skip("no peer venv (python benchmarks/peers/make_venv.py)")
    proc = subprocess.run([str(peer_python()), "-c", _BUILD, PEERS_DIR, *extra], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_bc_make_algo_settings_in_peer_venv():
    got = _build_in_peer_venv()
    st = got["settings"]
    assert got["type"] == got["step_type"] == "bc"
    assert st["policy_type"] == "deterministic" and st["learning_rate"] == 1e-3 and st["batch_size"] == 256
    assert st["encoder_factory"] == [256, 256] and st["optim_factory"] == "adam"
    assert st["observation_scaler"] == "standard" and st["action_scaler"] == "min_max"
    assert got["bounds"] == [[-2.0], [2.0]]
    # the timed build (speed.py / calibration): the same networks and optimizer, no scalers
    ss = got["step_settings"]
    assert {k: ss[k] for k in ("policy_type", "learning_rate", "batch_size", "encoder_factory", "optim_factory")} == \
        {k: st[k] for k in ("policy_type", "learning_rate", "batch_size", "encoder_factory", "optim_factory")}
    assert ss["observation_scaler"] is None and ss["action_scaler"] is None
    assert _build_in_peer_venv("--bc-observation-scaler", "none")["settings"]["observation_scaler"] is None


def _run(date: str, anchor_date: str, ratios: dict[str, float], anchor: dict[str, float], cbear_block: float) -> dict:
    dss = sorted({k.split("/")[1] for k in ratios})
    return {"date": date, "anchor_date": anchor_date, "rounds": {d: 5 for d in dss}, "note": "n",
            "paired_ratio_to_cbear": dict(ratios),
            "ms_per_step": {k: r * anchor[f"cbear/{k.split('/')[1]}"] for k, r in ratios.items()},
            "blocks_ms": {**{k: [r * cbear_block] for k, r in ratios.items()},
                          **{f"cbear/{d}": [cbear_block] for d in dss}}}


def test_merge_peer_calibration_adds_bc_and_keeps_the_others():
    anchor = {"cbear/pendulum": 60.0, "cbear/hopper": 70.0}
    old = _run("d1", "a1", {"d3rlpy-cql/pendulum": 5.0, "d3rlpy-td3bc/pendulum": 0.5, "d3rlpy-cql/hopper": 4.0},
               anchor, 20.0)
    old_copy = json.loads(json.dumps(old))
    new = _run("d2", "a1", {"d3rlpy-bc/pendulum": 0.2, "d3rlpy-bc/hopper": 0.25}, anchor, 30.0)
    m = returns.merge_peer_calibration(old, new, anchor)
    assert old == old_copy  # not mutated
    for f in ("paired_ratio_to_cbear", "ms_per_step"):
        assert m[f] == {**old[f], **new[f]}
    assert m["ms_per_step"]["d3rlpy-cql/pendulum"] == 300.0 and m["ms_per_step"]["d3rlpy-bc/hopper"] == 17.5
    assert m["blocks_ms"]["cbear/pendulum"] == [20.0] and m["blocks_ms"]["d3rlpy-bc/pendulum"] == [6.0]
    assert m["date"] == "d2" and [r["date"] for r in m["runs"]] == ["d1", "d2"]
    assert m["runs"][0]["entries"] == sorted(old["ms_per_step"]) and m["runs"][1]["cbear_blocks_ms"] == {
        "cbear/pendulum": [30.0], "cbear/hopper": [30.0]}
    # a second BC run replaces BC's entries only; a new anchor re-anchors the kept ones (ratio x new CBEAR ms)
    anchor2 = {"cbear/pendulum": 30.0, "cbear/hopper": 35.0}
    m2 = returns.merge_peer_calibration(m, _run("d3", "a2", {"d3rlpy-bc/pendulum": 0.3}, anchor2, 10.0), anchor2)
    assert m2["ms_per_step"]["d3rlpy-bc/pendulum"] == pytest.approx(9.0)
    assert m2["ms_per_step"]["d3rlpy-bc/hopper"] == pytest.approx(0.25 * 35.0)
    assert m2["ms_per_step"]["d3rlpy-cql/pendulum"] == pytest.approx(150.0)
    assert m2["paired_ratio_to_cbear"]["d3rlpy-cql/pendulum"] == 5.0
    assert [r["date"] for r in m2["runs"]] == ["d1", "d2", "d3"] and m2["runs"][1]["entries"] == ["d3rlpy-bc/hopper"]
    assert [r.get("reanchored_to") for r in m2["runs"]] == ["a2", "a2", None] and "reanchored_to" not in m["runs"][0]
    # a run whose entries are all superseded leaves runs; cbear/* blocks are the oldest remaining run's
    m3 = returns.merge_peer_calibration(
        m2, _run("d4", "a2", {"d3rlpy-cql/pendulum": 6.0, "d3rlpy-td3bc/pendulum": 0.6, "d3rlpy-cql/hopper": 4.5},
                 anchor2, 40.0), anchor2)
    assert [r["date"] for r in m3["runs"]] == ["d2", "d3", "d4"]
    assert m3["blocks_ms"]["cbear/pendulum"] == [30.0] and m3["ms_per_step"]["d3rlpy-td3bc/pendulum"] == 18.0
