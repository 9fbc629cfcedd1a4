"""returns.py's aggregates: the finished cells of the CSV, the summary CSV / Markdown and the learning-curve PNGs."""

from __future__ import annotations

import csv
import json
import os
from typing import Any

from . import common
from .returns_config import (
    ALGOS,
    CALIBRATION_JSON,
    CORE_SEEDS,
    DATASETS,
    ISSUE_STEPS,
    MUJOCO,
    N_SEGMENTS,
    PEERS,
    SWEEP,
)
from .returns_variants import cell_key, todays_variant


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
            # the cell's arguments as today's constructor keywords (a historical label translated where it is exact;
            # empty where the cell ran an option since removed): what to pass to run it again
            "todays_variant": todays_variant(finals[0]) or "",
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
    return [f"Full matrix at issue #4's budgets (50K steps MuJoCo, 20K classic control; {len(CORE_SEEDS)} seeds x "
            f"{len(DATASETS)} datasets x {len(ALGOS)} algorithms "
            f"+ the lambda sweep {len(SWEEP['lambdas'])} lambdas x {len(SWEEP['datasets'])} datasets x "
            f"{len(SWEEP['seeds'])} seeds) at the calibrated ms/step: **{total:.1f} CPU hours** of "
            f"training (one thread per cell, evaluation excluded); calibration {cal['date']} on {cal['machine']}, "
            f"load average then {', '.join(f'{x:.1f}' for x in cal.get('load_average', []))}.",
            "Calibrated ms/step: " + "; ".join(per) + "."]


def write_summary_md(summary: list[dict], cells: dict, path: str, csv_path: str) -> None:
    f = common.fmt
    lines = ["# Returns benchmark summary", "",
             "Generated by `python -m benchmarks.returns --aggregate` from `benchmarks/results/returns.csv`; do not edit.", ""]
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
        lines.append("Peers (d3rlpy CQL / IQL / TD3+BC): no rows yet (`python -m benchmarks.returns --launch --algos "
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

