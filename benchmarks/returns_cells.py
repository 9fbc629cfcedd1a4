"""returns.py's cells (worker processes): train and evaluate one cell, append its rows to the CSV under a lock."""

from __future__ import annotations

import csv
import fcntl
import json
import os
import shlex
import subprocess
import tempfile
import time
from typing import Any

from . import common
from .returns_config import COLUMNS, N_SEGMENTS, N_TRIPLETS, OOD_PROBE, PEER_RUNNER, PEERS, dataset_path
from .returns_model import build_model
from .returns_variants import constructor_kwargs, finished_cell_keys, kwargs_json


def run_cell(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Train and evaluate one cell: one seed (``spec["seed"]``), or several trained together (``spec["seeds"]``:
    the member-batched engine, ``sb3_cbear.common.stacking``; each seed is evaluated and written as its own cell)."""
    import torch as th

    th.set_num_threads(1)
    t_start = time.time()
    seeds = [int(s) for s in spec.get("seeds", [spec["seed"]])]
    steps = int(spec["steps"])
    members = [_Member(spec, seed, steps) for seed in seeds]
    seg = steps // N_SEGMENTS
    train_wall = 0.0
    for k in range(N_SEGMENTS + 1):
        if k > 0:
            t0 = time.time()
            _learn_together([m.model for m in members], seg, reset=(k == 1))
            train_wall += time.time() - t0
        for member in members:
            # each seed's own logged training accuracy (trained together too: member_loggers)
            clf_train = float(member.writer.last.get("train/classifier_accuracy", float("nan"))) if k > 0 else float("nan")
            member.evaluate(k, clf_train, train_wall, t_start)
    return [row for m in members for row in m.finish()]


def _learn_together(models: list, steps: int, reset: bool) -> None:
    """``steps`` more gradient steps of every model: alone, or stacked (then written back, to be evaluated)."""
    if len(models) == 1:
        models[0].learn(total_timesteps=steps, log_interval=steps, reset_num_timesteps=reset)
        return
    from stable_baselines3.common.logger import Logger

    from sb3_cbear.common.stacking import train_together

    # each model's own logger (its capture writer) gets its own values; the members' means go nowhere
    train_together(models, steps, log_interval=steps, logger=Logger(folder=None, output_formats=[]),
                   member_loggers=[m.logger for m in models], reset_num_timesteps=reset)


class _Member:
    """One seed of a cell: its model, evaluation env, monitors and rows."""

    def __init__(self, spec: dict[str, Any], seed: int, steps: int) -> None:
        import gymnasium as gym
        from stable_baselines3.common.vec_env import DummyVecEnv

        from sb3_cbear.common.callbacks import ClassifierAccuracyCallback, OODRateCallback, TransitivityCallback

        self.spec, self.seed = {**spec, "seed": seed}, seed
        # the seeds this one trained with (one member-batched run), or "" for a cell trained alone
        group = self.spec.pop("seeds", None)
        self.together = " ".join(str(s) for s in group) if group and len(group) > 1 else ""
        self.label = f"{spec['dataset']}/{spec['algo']}/{spec['variant']}/{seed}"
        self.model, self.data, self.env_id, self.kwargs, self.writer = build_model(
            spec["algo"], spec["dataset"], seed, spec["variant"], steps)
        self.model.ensure_replay_buffer()
        self.eval_env = DummyVecEnv([lambda: gym.make(self.env_id)])
        self.eval_env.seed(seed + 1000)
        self.ood = OODRateCallback(probe_size=OOD_PROBE, eval_freq=10**12, threshold=0.1, n_neighbors=10, seed=0)
        monitors = [self.ood]
        self.has_clf = getattr(self.model.policy, "classifier", None) is not None
        self.acc = self.trans = None
        if self.has_clf:
            self.acc = ClassifierAccuracyCallback(probe_size=1024, eval_freq=10**12, seed=0)
            self.trans = TransitivityCallback(n_triplets=N_TRIPLETS, eval_freq=10**12, seed=0)
            monitors += [self.acc, self.trans]
        for cb in monitors:
            cb.init_callback(self.model)
            cb.on_training_start({}, {})
        self.rows: list[dict[str, Any]] = []

    def evaluate(self, k: int, clf_train: float, train_wall: float, t_start: float) -> None:
        from sb3_cbear import evaluate_policy
        from sb3_cbear.common.evaluation import normalized_score

        step = int(self.model.num_timesteps)
        mean_r, std_r = evaluate_policy(self.model, self.eval_env, n_eval_episodes=int(self.spec["n_eval_episodes"]),
                                        deterministic=True, warn=False)
        score = normalized_score(float(mean_r), self.env_id, self.data)
        row = {
            "eval_index": k,
            "step": step,
            "calib_time_s": step * float(self.spec["ms_per_step"]) / 1000.0,
            "train_wall_s": train_wall,
            "wall_s": time.time() - t_start,
            "mean_return": float(mean_r),
            "std_return": float(std_r),
            "normalized_score": "" if score is None else float(score),
            "clf_acc_train": clf_train if self.has_clf else "",
            "clf_acc_probe": self.acc.evaluate() if self.acc is not None else "",
            "ood_rate": self.ood.evaluate(),
            "ood_distance": self.ood.last_distance,
            "transitivity": self.trans.evaluate() if (self.trans is not None and k == N_SEGMENTS) else "",
            "final": int(k == N_SEGMENTS),
        }
        self.rows.append(row)
        print(f"[{self.label}] step {step}: return {mean_r:.1f} ood {row['ood_rate']:.3f}", flush=True)

    def finish(self) -> list[dict[str, Any]]:
        import torch as th

        # the model's own arguments as built (every default resolved): the row says what ran, no relabeling needed
        return finish_cell(self.spec, self.env_id, self.rows, warmup_steps=self.kwargs.get("warmup_steps", ""),
                           quality_weight=self.kwargs.get("quality_weight", ""), torch_threads=th.get_num_threads(),
                           seeds_together=self.together, constructor_kwargs=kwargs_json(constructor_kwargs(self.model)))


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

    from sb3_cbear.common.callbacks import OODRateCallback, ood_distance, ood_rate
    from sb3_cbear.common.evaluation import normalized_score

    from .peers.make_venv import peer_python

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
    """The finished cells of the CSV at ``path`` (``returns_variants.finished_cell_keys``)."""
    return finished_cell_keys(common.read_csv(path))

