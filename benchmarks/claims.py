"""The paper's claims against our measurements: writes ``benchmarks/results/CLAIMS.md``.

Every number in "ours" is read from the result files (``returns.csv`` / ``returns_summary.csv`` written by
``benchmarks/returns.py``, ``speed.csv`` by ``benchmarks/speed.py``, ``data_layer.json``, ``long_run.json``);
the only numbers typed here are the paper's own (Classification-BEAR, §3.3.3, §4.2.3, §5, Table 4, App. A.3,
B.1 Table A1, B.3, B.4, B.5 Table A3). A missing input gives the row "pending: <command>".

The paper's claims are checked on the paper's CBEAR, Appendix A.4's form (variant ``objective=eq7,q_weight=1``, the
pre-issue-13 default); the filtered_bc default's numbers stand beside it, and its own rows ("issue 13: ...", the
screened variants) are not paper claims.

    python -m benchmarks.claims            # -> benchmarks/results/CLAIMS.md
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, NamedTuple

import numpy as np

from . import common
from . import returns as R  # noqa: E402

RES = common.RESULTS_DIR
CMD_RETURNS = "python -m benchmarks.returns --launch --budget-seconds 150 && python -m benchmarks.returns --aggregate"
CMD_SPEED = "python -m benchmarks.speed"
CMD_SPEED_QUICK = "python -m benchmarks.speed --quick"

# The paper's numbers (typed from the paper, nowhere else)
PAPER_TABLE4 = {  # Table 4, final return mean ± std: BEAR, Classification-BEAR, third column (Hybrid)
    "pendulum": ((-213, 18), (-187, 12), (-198, 16)),
    "mountaincarcontinuous": ((45, 4), (52, 3), (48, 5)),
    "halfcheetah": ((3163, 252), (3424, 187), (3351, 201)),
}
PAPER_SPEEDUP = (3.0, 5.0)  # §1.3, §3.3.3, §4.2.3: "3-5x faster", "approximately 3x on average"
PAPER_MEMORY_REDUCTION = 0.57  # §3.3.3, §6.1
PAPER_ACC = (0.70, 0.85)  # §6.1
PAPER_TRANSITIVITY = {"halfcheetah": 1.0, "hopper": 0.9997, "walker2d": 0.9993}  # Table A1 (10,000 triplets)
PAPER_OOD = {"early": (0.20, 0.30), "mid": (0.80, 0.95), "late": (0.20, 0.40)}  # App. B.3
PAPER_LAMBDA = {  # Table A3 final scores for lambda 0.0 / 0.5 / 1.0, and the text's "best" lambda
    "halfcheetah": ({0.0: -2.05, 0.5: -2.43, 1.0: -3.37}, 0.0),
    "hopper": ({0.0: 12.63, 0.5: 16.30, 1.0: -3.37}, 1.0),
    "walker2d": ({0.0: 22.59, 0.5: 10.74, 1.0: 90.95}, 1.0),
}


def pm(m: float, s: float, d: int = 1) -> str:
    return f"{common.fmt(m, d)} ± {common.fmt(s, d)}"


def diff_ci(a: list[float], b: list[float], n: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Mean(a) - mean(b) with a seeded percentile-bootstrap 95% CI (each group resampled on its own)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.size == 0 or b.size == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    d = rng.choice(a, (n, a.size)).mean(1) - rng.choice(b, (n, b.size)).mean(1)
    lo, hi = np.quantile(d, [0.025, 0.975])
    return float(a.mean() - b.mean()), float(lo), float(hi)


def finals(cells: dict, ds: str, algo: str, variant: str = "default", seeds: set | None = None, key: str = "mean_return"):
    out = []
    for k, rows in cells.items():
        if k[0] == ds and k[1] == algo and k[2] == variant and (seeds is None or k[3] in seeds):
            out.append(common.to_float(rows[-1][key]))
    return [x for x in out if np.isfinite(x)]


# BEAR's cells of the snapshots before its argmax-Q test action (returns.FORMER_BEAR_DEFAULTS) executed tanh of the mean.
BEAR_BEFORE_ARGMAX = "test_action=mean"


def bear_finals(cells: dict, ds: str) -> list[float]:
    """BEAR's final returns for the paper-claim rows: today's default (argmax-Q action) where it has ≥ 2 seeds, else the
    tanh-mean cells run before it (the paper-claim comparisons were run then; their rows say which)."""
    today = finals(cells, ds, "bear")
    return today if len(today) >= 2 else finals(cells, ds, "bear", BEAR_BEFORE_ARGMAX)


def bear_note(cells: dict, ds: str) -> str:
    """What :func:`bear_finals` took, for the text beside its numbers."""
    return "" if len(finals(cells, ds, "bear")) >= 2 else " (tanh-mean test action: cells run before the argmax-Q default)"


PAPER_TABLE_A2_DATASETS = ("halfcheetah", "hopper", "walker2d")
TABLE_A2_PEERS = ("d3rlpy-cql", "d3rlpy-iql", "d3rlpy-td3bc")  # Table A2's peers (the paper has no BC)

# Which CBEAR a claim is about. The paper's claims are about the paper's CBEAR: Appendix A.4's J = E[Q + λ·C]
# (actor_objective="eq7", q_weight=1), the form every CBEAR cell ran before issue 13 and which returns.row_variant
# relabels them to. The package's default since issue 13 ("default", filtered_bc) is not the paper's: its numbers are
# shown beside the paper form's, and its own rows ("issue 13: ...") are not paper claims.
# (These labels are the legacy short keys the historical cells carry, returns_legacy.py; PAPER_FORM in today's
# constructor keywords is actor_objective=eq7,q_weight=1.0,pairing=neighbor, the summary's todays_variant column.)
PAPER_FORM = R.LEGACY_CBEAR_DEFAULT
DEFAULT_LABEL = "default (filtered_bc, not the paper's)"
# CBEAR variants screened for issue 13 at halfcheetah / hopper, 300 s, seeds 42 and 123 (rows "issue 13 screen"),
# beside any other CBEAR variant those cells have
SCREEN = {"datasets": ("halfcheetah", "hopper"), "budget": 300.0, "seeds": (42, 123), "variants": (
    "default", R.EQ7_EXACT, PAPER_FORM, "pairing=neighbor,max_neighbors=16",
    "pairing=neighbor,max_neighbors=16,objective=eq7,q_weight=2.5,q_normalization=mean_abs,bc_weight=1",
    "pairing=neighbor,max_neighbors=10,neighbor_epsilon=inf", "pairing=neighbor,max_neighbors=16,clone=mse",
    "lambda=0.0")}
ISSUE13_PEERS = ("d3rlpy-bc", "d3rlpy-td3bc", "bear")  # "default CBEAR >= BC, TD3+BC and BEAR" on MuJoCo
ISSUE13_NAMES = {"d3rlpy-bc": "BC", "d3rlpy-td3bc": "TD3+BC", "bear": "BEAR", PAPER_FORM: "pre-issue-13 default (A.4 form)"}


def summary_variant(s: dict[str, str]) -> str:
    """A ``returns_summary.csv`` row's variant in today's terms (as ``returns.row_variant`` for ``returns.csv`` rows).

    A summary aggregated before issue 13's relabeling still calls the pre-issue-13 CBEAR cells "default"; its
    ``snapshot_commits`` column says which they are.
    """
    variant = s.get("variant", "")
    if variant == R.YAML_OFF:  # named by today's aggregation (returns.row_variant): in today's terms already
        return variant
    formers = {R.FORMER_CBEAR_DEFAULTS.get(c) for c in s.get("snapshot_commits", "").split()}
    if s.get("algo") == "cbear" and len(formers) == 1 and None not in formers:
        return R.merge_variant(formers.pop(), variant)  # idempotent: a relabeled summary stays as it is
    return variant


def seeds_at(cells: dict, ds: str, algo: str, variant: str, budget: float) -> dict[int, float]:
    """seed -> final normalized score of the finished cells (dataset, algo, variant, budget)."""
    out = {}
    for k, rows in cells.items():
        if k[0] == ds and k[1] == algo and k[2] == variant and abs(k[4] - budget) < 1e-6:
            x = common.to_float(rows[-1]["normalized_score"])
            if np.isfinite(x):
                out[k[3]] = x
    return out


def ci_text(d: float, lo: float, hi: float) -> str:
    """``"d [lo, hi]"`` and whether the 95% CI includes 0."""
    where = "includes 0" if lo <= 0 <= hi else "excludes 0"
    return f"{common.fmt(d)} [95% CI {common.fmt(lo)}, {common.fmt(hi)}; {where}]"


def aucs(cells: dict, ds: str, algo: str, variant: str = "default") -> list[float]:
    """Per-seed AUC of return over calibrated time (common.normalized_auc: the time-averaged return)."""
    out = []
    for k, rows in cells.items():
        if k[0] == ds and k[1] == algo and k[2] == variant:
            out.append(common.normalized_auc([common.to_float(r["calib_time_s"]) for r in rows],
                                             [common.to_float(r["mean_return"]) for r in rows], float(k[4])))
    return [x for x in out if np.isfinite(x)]


def mmd_sweep_text() -> str:
    """BEAR's ms/step against N (speed_mmd.csv): the per-N times, the overall and the top-end log-log slopes."""
    rows = sorted(common.read_csv(os.path.join(RES, "speed_mmd.csv")), key=lambda r: int(r["n_mmd_samples"]))
    if len(rows) < 2:
        return f"not measured (pending: {CMD_SPEED} --mmd-sweep)"
    n = [int(r["n_mmd_samples"]) for r in rows]
    ms = [common.to_float(r["ms_median"]) for r in rows]
    top = float(np.log(ms[-1] / ms[-2]) / np.log(n[-1] / n[-2]))
    return (f"speed_mmd.csv (HalfCheetah, batch 256, commit {rows[0].get('commit', '')}): BEAR ms/step "
            + ", ".join(f"N={a} {b:.0f}" for a, b in zip(n, ms, strict=True))
            + f"; log-log slope in N {common.to_float(rows[0]['loglog_slope_vs_n']):.2f} overall, {top:.2f} between "
            f"N={n[-2]} and {n[-1]}: " + ("below 1, so up to this N the cost is dominated by work linear in N (the VAE "
            "decoder's and the actor's B·N samples, GEMMs), not by the B·N² kernel" if top < 1 else
            "above 1: the B·N² kernel dominates there"))


def load_json(name: str) -> Any:
    path = os.path.join(RES, name)
    if not os.path.isfile(path):
        return None
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def main_budget(cells: dict) -> float | None:
    """The budget with the most finished cells (ties: the larger budget)."""
    counts: dict[float, int] = {}
    for k in cells:
        counts[k[4]] = counts.get(k[4], 0) + 1
    return max(counts, key=lambda b: (counts[b], b)) if counts else None


class Inputs(NamedTuple):
    """What the claim rows are computed from: the result files, read once, and the budget the verdicts use.

    (A NamedTuple, not a dataclass: the tests load this script without registering it in ``sys.modules``, which a
    dataclass with postponed annotations needs.)
    """

    all_cells: dict  # every finished return cell (returns.csv)
    cells: dict  # the cells at the verdicts' budget
    other_cells: dict  # the cells at any other budget
    summary: list[dict[str, str]]  # returns_summary.csv rows at the verdicts' budget
    speed: list[dict[str, str]]  # speed.csv
    budget_txt: str  # the verdicts' budget, as text
    cmd_ret: str  # the commands that produced the cells at that budget (or how to produce them)


def load_inputs(budget: float | None = None) -> Inputs:
    """Reads the result files under ``RES``; ``budget`` None: the budget with the most cells (:func:`main_budget`)."""
    all_cells = R.load_cells(os.path.join(RES, "returns.csv"))
    if budget is None:
        budget = main_budget(all_cells)
    cells = {k: v for k, v in all_cells.items() if budget is not None and abs(k[4] - budget) < 1e-6}
    other_cells = {k: v for k, v in all_cells.items() if k not in cells}
    summary = [s for s in common.read_csv(os.path.join(RES, "returns_summary.csv"))
               if budget is not None and abs(common.to_float(s["budget_s"]) - budget) < 1e-6]
    speed = common.read_csv(os.path.join(RES, "speed.csv"))
    budget_txt = f"{budget:.0f} s" if budget is not None else "n/a"
    cmds = sorted({rs[-1].get("command", "") for rs in cells.values()} - {""})
    cmd_ret = " ; ".join(cmds) + " && python -m benchmarks.returns --aggregate" if cmds else CMD_RETURNS
    return Inputs(all_cells, cells, other_cells, summary, speed, budget_txt, cmd_ret)


def row(claim: str, paper: str, ours: str, cmd: str, verdict: str) -> dict[str, str]:
    """One row of the claims table."""
    return {"claim": claim, "paper": paper, "ours": ours, "command": cmd, "verdict": verdict}


# ---- Table 4: returns against BEAR (the paper's CBEAR: the A.4 form; the default beside it) -----------
def default_beside(cc: dict, ds: str, at: str) -> str:
    dc, db = finals(cc, ds, "cbear", "default"), bear_finals(cc, ds)
    if len(dc) < 2:
        return ""
    txt = f". {DEFAULT_LABEL}{at}: {pm(np.mean(dc), np.std(dc, ddof=1))} (n={len(dc)})"
    if len(db) >= 2:
        d3, lo3, hi3 = diff_ci(dc, db)
        txt += f", default − BEAR {common.fmt(d3)} [{common.fmt(lo3)}, {common.fmt(hi3)}]"
    return txt


def table4_paper_text(ds: str) -> str:
    if ds in PAPER_TABLE4:
        (bm, bs), (cm, cs), (hm, hs) = PAPER_TABLE4[ds]
        return f"Table 4: BEAR {bm} ± {bs}, CBEAR {cm} ± {cs}, unlabeled 3rd column (Hybrid?) {hm} ± {hs}"
    return "App. B.2: 'the same superiority trend' (no BEAR number given)"


def table4_other_budgets_text(other_cells: dict, ds: str) -> str:
    """CBEAR (A.4 form) against BEAR, and the default beside them, at each budget other than the verdicts'."""
    from scipy.stats import ttest_ind

    ours = ""
    for ob in sorted({k[4] for k in other_cells}):
        oc = {k: v for k, v in other_cells.items() if k[4] == ob}
        c2, b2 = finals(oc, ds, "cbear", PAPER_FORM), bear_finals(oc, ds)
        if len(c2) >= 2 and len(b2) >= 2:
            d2, lo2, hi2 = diff_ci(c2, b2)
            p2 = float(ttest_ind(c2, b2, equal_var=False).pvalue)
            ours += (f". At {ob:.0f} s: CBEAR {pm(np.mean(c2), np.std(c2, ddof=1))}, "
                     f"BEAR {pm(np.mean(b2), np.std(b2, ddof=1))} "
                     f"(n={len(c2)}/{len(b2)}), CBEAR − BEAR {common.fmt(d2)} "
                     f"[{common.fmt(lo2)}, {common.fmt(hi2)}], Welch p = {p2:.3f}")
        ours += default_beside(oc, ds, f" at {ob:.0f} s")
    return ours


def table4_verdict(d: float, lo: float, hi: float, pval: float, budget_txt: str) -> str:
    caveat = f"at our budget ({budget_txt} calibrated training vs the paper's 1M steps; absolute returns not comparable)"
    if lo > 0 and pval < 0.05:
        return f"direction reproduced (CBEAR > BEAR, CI excludes 0, p < 0.05) {caveat}"
    if hi < 0 and pval < 0.05:
        return f"not reproduced: BEAR is better {caveat}"
    if d > 0:
        return f"not reproduced: CBEAR ahead but not significant (CI and Welch p = {pval:.2f}) {caveat}"
    return f"not reproduced: BEAR ahead or equal, not significant (Welch p = {pval:.2f}) {caveat}"


def table4_row(inp: Inputs, ds: str) -> dict[str, str]:
    """"Returns, <ds>: CBEAR > BEAR" (Table 4 / B.2)."""
    from scipy.stats import ttest_ind

    cells = inp.cells
    c, b, h = finals(cells, ds, "cbear", PAPER_FORM), bear_finals(cells, ds), finals(cells, ds, "hybrid")
    paper = table4_paper_text(ds)
    claim = f"Returns, {ds}: CBEAR > BEAR (Table 4 / B.2)"
    if len(c) < 2 or len(b) < 2:
        return row(claim, paper, f"pending ({len(c)} CBEAR ({PAPER_FORM}) / {len(b)} BEAR seeds finished)"
                   + default_beside(cells, ds, f" at {inp.budget_txt}"), f"pending: {inp.cmd_ret}", "pending")
    d, lo, hi = diff_ci(c, b)
    pval = float(ttest_ind(c, b, equal_var=False).pvalue)
    ours = (f"final return CBEAR in the paper's form ({PAPER_FORM}: Appendix A.4, the pre-issue-13 default) "
            f"{pm(np.mean(c), np.std(c, ddof=1))} (n={len(c)}), BEAR{bear_note(cells, ds)} "
            f"{pm(np.mean(b), np.std(b, ddof=1))} (n={len(b)})"
            + (f", Hybrid {pm(np.mean(h), np.std(h, ddof=1))} (n={len(h)})" if len(h) > 1 else "")
            + f"; CBEAR − BEAR {common.fmt(d)} [95% bootstrap CI {common.fmt(lo)}, {common.fmt(hi)}], Welch p = {pval:.3f}"
            + default_beside(cells, ds, ""))
    ours += table4_other_budgets_text(inp.other_cells, ds)
    return row(claim, paper, ours, inp.cmd_ret, table4_verdict(d, lo, hi, pval, inp.budget_txt))


def table4_rows(inp: Inputs) -> list[dict[str, str]]:
    return [table4_row(inp, ds) for ds in R.DATASETS]


# ---- speed: 3-5x ---------------------------------------------------------------------------------
def speed_ratios(summary: list[dict[str, str]]) -> list[tuple[str, float]]:
    """(dataset, BEAR / CBEAR calibrated ms/step) from returns_summary.csv."""
    by_sum = {(s["dataset"], s["algo"], summary_variant(s)): s for s in summary}
    ratios = []
    for ds in R.DATASETS:
        sc = by_sum.get((ds, "cbear", PAPER_FORM))
        sb = by_sum.get((ds, "bear", "default")) or by_sum.get((ds, "bear", BEAR_BEFORE_ARGMAX))  # the same step
        if sc and sb:
            ratios.append((ds, common.to_float(sb["ms_per_step"]) / common.to_float(sc["ms_per_step"])))
    return ratios


def speed_verdict(allr: list[float]) -> str:
    lo_r, hi_r = min(allr), max(allr)
    if lo_r >= PAPER_SPEEDUP[0] * 0.9 and hi_r <= PAPER_SPEEDUP[1] * 1.1:
        return "reproduced"
    if lo_r >= PAPER_SPEEDUP[0] * 0.9:
        return (f"reproduced and exceeded: {lo_r:.1f}–{hi_r:.1f}× "
                "(the ratio depends on the configuration, see the two sources)")
    if hi_r >= PAPER_SPEEDUP[0] * 0.9:
        return "partly reproduced: 3× or more on some shapes only"
    return f"not reproduced: {lo_r:.1f}–{hi_r:.1f}× on this CPU (paper: RTX 3080 GPU)"


def speed_row(inp: Inputs) -> dict[str, str]:
    """"Training speed: CBEAR 3–5× faster than BEAR"."""
    ratios = speed_ratios(inp.summary)
    speed_ours = []
    if ratios:
        speed_ours.append("calibrated ms/step at each dataset's shapes and hyperparameters (batch 256, BEAR post-warm-up, "
                          "10 MMD samples): BEAR / CBEAR = " + ", ".join(f"{d} {r:.2f}×" for d, r in ratios))
    sp = [r for r in inp.speed if r.get("algo") == "CBEAR(neighbor)" and r.get("batch_size") == "256"
          and common.to_float(r.get("speedup_vs_bear10")) > 0]
    if sp:
        speed_ours.append("speed.csv (batch 256, paired interleaved ratio): CBEAR(neighbor) vs BEAR(m=10) = "
                          + ", ".join(f"{r['dataset']} {common.to_float(r['speedup_vs_bear10']):.2f}× ({r.get('mode', '')})"
                                      for r in sp))
    allr = [r for _, r in ratios] + [common.to_float(r["speedup_vs_bear10"]) for r in sp]
    if not allr:
        return row("Training speed: CBEAR 3–5× faster than BEAR", "3–5×", "pending", f"pending: {CMD_SPEED_QUICK}",
                   "pending")
    return row("Training speed: CBEAR 3–5× faster than BEAR (§1.3, §3.3.3, §4.2.3)", "3–5× (≈3× on average)",
               "; ".join(speed_ours), f"python -m benchmarks.returns --calibrate (in --launch) ; {CMD_SPEED}",
               speed_verdict(allr))


# ---- scaling --------------------------------------------------------------------------------------
def scaling_row(inp: Inputs) -> dict[str, str]:
    """"Scaling: CBEAR O(n) vs BEAR O(n²) in batch size n"."""
    slopes = {}
    for r in inp.speed:
        s = common.to_float(r.get("loglog_slope"))
        if np.isfinite(s):
            slopes.setdefault(r["algo"], s)
    if not slopes:
        return row("Scaling: CBEAR O(n) vs BEAR O(n²) (§3.3.3, App. A.3)", "O(n) vs O(n²)",
                   "pending (BEAR's MMD is per state over N samples: O(B·N²), linear in batch; what grows as N² is N)",
                   f"pending: {CMD_SPEED}", "pending")
    txt = ", ".join(f"{a} {s:.2f}" for a, s in slopes.items())
    bear = [s for a, s in slopes.items() if a.startswith("BEAR")]
    cb = [s for a, s in slopes.items() if a.startswith("CBEAR")]
    v_parts = []
    if bear:
        v_parts.append("BEAR O(n²) in batch: not reproduced "
                       "(slope ≈ 1: the MMD is per state over N samples, O(B·N²), linear in B)"
                       if max(bear) < 1.5 else "BEAR O(n²) in batch: reproduced (slope ≥ 1.5)")
    if cb:
        v_parts.append("CBEAR O(n): reproduced (slope ≤ 1.2)" if max(cb) <= 1.2
                       else "CBEAR O(n): not reproduced (slope > 1.2)")
    return row("Scaling: CBEAR O(n) vs BEAR O(n²) in batch size n (§3.3.3, Table 2, App. A.3)",
               "O(n) vs O(n²); 'theoretical speedup ≈ 256× at n = 256'",
               f"log-log slope of ms/step against batch (speed.csv, HalfCheetah shapes): {txt}. What grows as N² in BEAR is "
               "the number of MMD samples per state N (constant in batch): " + mmd_sweep_text(),
               f"{CMD_SPEED} ; {CMD_SPEED} --mmd-sweep", "; ".join(v_parts))


# ---- memory ---------------------------------------------------------------------------------------
def memory_row(inp: Inputs) -> dict[str, str]:
    """"Peak memory: CBEAR ≈57% less than BEAR"."""
    mem = {}
    for r in inp.speed:
        if (r.get("batch_size") == "256" and r.get("dataset", "").lower() == "halfcheetah"
                and common.to_float(r.get("rss_peak_mb")) > 0):
            mem.setdefault(r["algo"], (common.to_float(r["rss_peak_mb"]), common.to_float(r.get("rss_delta_mb"))))
    if not ("CBEAR(neighbor)" in mem and ("BEAR(m=10)" in mem or "BEAR(m=4)" in mem)):
        return row("Peak memory: CBEAR ≈57% less than BEAR (§3.3.3)", "≈57% less", "pending",
                   f"pending: {CMD_SPEED_QUICK}", "pending")
    base = "BEAR(m=10)" if "BEAR(m=10)" in mem else "BEAR(m=4)"
    (cp, cd), (bp, bd) = mem["CBEAR(neighbor)"], mem[base]
    red_peak, red_delta = 1 - cp / bp, (1 - cd / bd) if bd > 0 else float("nan")
    v = ("reproduced" if abs(red_peak - PAPER_MEMORY_REDUCTION) <= 0.10 else
         f"not reproduced: {100 * red_peak:.0f}% less peak RSS")
    return row("Peak memory: CBEAR ≈57% less than BEAR (§3.3.3, §6.1)",
               "≈57% less (HalfCheetah); App. B.4 gives 3.7–7.0% vs TD3BC",
               f"HalfCheetah shapes, batch 256 (speed.csv): peak RSS CBEAR {cp:.0f} MB vs {base} {bp:.0f} MB "
               f"({100 * red_peak:.0f}% less); above the import+data base: {cd:.0f} vs {bd:.0f} MB "
               f"({common.fmt(100 * red_delta, 0)}% less)",
               CMD_SPEED, v)


# ---- classifier accuracy --------------------------------------------------------------------------
def accuracy_row(inp: Inputs) -> dict[str, str]:
    """"Classifier accuracy 70–85%"."""
    acc = [(s["dataset"], common.to_float(s["clf_acc_train_final"]), common.to_float(s["clf_acc_train_min"]),
            common.to_float(s["clf_acc_train_max"]), common.to_float(s["clf_acc_probe_final"]))
           for s in inp.summary if s["algo"] == "cbear" and summary_variant(s) == PAPER_FORM]
    acc = [a for a in acc if np.isfinite(a[1])]
    if not acc:
        return row("Classifier accuracy 70–85%", "70–85%", "pending", f"pending: {inp.cmd_ret}", "pending")
    inside = [PAPER_ACC[0] <= a[1] <= PAPER_ACC[1] for a in acc]
    above = [a[0] for a in acc if a[1] > PAPER_ACC[1]]
    below = [a[0] for a in acc if a[1] < PAPER_ACC[0]]
    ours = "; ".join(f"{d} final {f:.3f} (range over training {mn:.3f}–{mx:.3f}; probe {common.fmt(p, 3)})"
                     for d, f, mn, mx, p in acc)
    v = ("reproduced" if all(inside) else
         f"not reproduced on {sum(not x for x in inside)}/{len(inside)} datasets"
         + (f"; above 85% on {', '.join(above)}" if above else "")
         + (f"; below 70% on {', '.join(below)}" if below else ""))
    return row("Classifier accuracy 70–85% (§5.2.2, §6.1)",
               "70–85% (Pendulum 75–80, MountainCar 70–75, HalfCheetah 80–85)",
               f"CBEAR ({PAPER_FORM}) training-batch accuracy (mean over the last segment, seed mean): " + ours,
               inp.cmd_ret, v + f" (budget {inp.budget_txt})")


# ---- transitivity ---------------------------------------------------------------------------------
def transitivity_row(inp: Inputs) -> dict[str, str]:
    """"Preference transitivity ≥ 99.9%" (Table A1)."""
    tr = [(s["dataset"], s["label"], common.to_float(s["transitivity_mean"]), common.to_float(s["transitivity_min"]),
           s["n_seeds"])
          for s in inp.summary if (s["algo"], summary_variant(s)) in (("cbear", PAPER_FORM), ("hybrid", "default"))]
    tr = [t for t in tr if np.isfinite(t[2])]
    if not tr:
        return row("Preference transitivity ≥ 99.9% (Table A1)", "≥ 99.9%", "pending", f"pending: {inp.cmd_ret}",
                   "pending")
    mj = [t for t in tr if t[0] in PAPER_TRANSITIVITY]
    ok = bool(mj) and all(t[3] >= 0.999 for t in mj)
    v = ("reproduced on " + "/".join(sorted({t[0] for t in mj})) if ok else
         "pending (no MuJoCo cell yet)" if not mj else "not reproduced on " +
         ", ".join(f"{t[0]} {t[1]}" for t in mj if t[3] < 0.999))
    return row("Preference transitivity ≥ 99.9% (§4.2.3, App. B.1 Table A1)",
               "HalfCheetah 100.00%, Hopper 99.97%, Walker2d 99.93% (10,000 triplets)",
               "at the end of training, 1000 triplets (dataset action, uniform action, policy sample): "
               + "; ".join(f"{d} {lab} mean {100 * m:.2f}% min {100 * mn:.2f}% (n={n})" for d, lab, m, mn, n in tr),
               inp.cmd_ret, v + " (Table A1's environments; min over seeds ≥ 99.9%; 1000 not 10,000 triplets; "
               "classic control shown for information)")


# ---- OOD rate over training -------------------------------------------------------------------------
def _in_range(x: float, r: tuple[float, float]) -> bool:
    return r[0] <= x <= r[1]


def ood_verdict(ood: list[tuple]) -> str:
    mj = [o for o in ood if o[0] in R.MUJOCO]  # B.3's figures: HalfCheetah, Hopper, Walker2d
    pattern = [o for o in mj if o[2] > o[1] and o[2] > o[3]]
    full = [o for o in mj if _in_range(o[1], PAPER_OOD["early"]) and _in_range(o[2], PAPER_OOD["mid"])
            and _in_range(o[3], PAPER_OOD["late"])]
    if not mj:
        return "pending (no MuJoCo cell yet)"
    if len(full) == len(mj):
        return "reproduced"
    return (f"not reproduced: rise-then-fall shape on {len(pattern)}/{len(mj)} MuJoCo datasets, "
            f"the paper's ranges on {len(full)}/{len(mj)}")


def ood_row(inp: Inputs) -> dict[str, str]:
    """"OOD rate over training: 20–30% early, 80–95% mid, 20–40% late" (App. B.3)."""
    ood = [(s["dataset"], common.to_float(s["ood_early"]), common.to_float(s["ood_mid"]), common.to_float(s["ood_late"]),
            common.to_float(s.get("ood_init")))
           for s in inp.summary if s["algo"] == "cbear" and summary_variant(s) == PAPER_FORM]
    ood = [o for o in ood if np.isfinite(o[1])]
    if not ood:
        return row("OOD rate pattern (App. B.3)", "20–30% / 80–95% / 20–40%", "pending", f"pending: {inp.cmd_ret}",
                   "pending")
    return row("OOD rate over training: 20–30% early, 80–95% mid, 20–40% late (App. B.3)",
               "20–30% / 80–95% / 20–40% (≈20% Walker2d late)",
               f"CBEAR ({PAPER_FORM}), θ = 0.1 in scaled action units, nearest of the 10 nearest-state dataset actions, "
               "512 probe states; "
               "early = 20% of the budget, mid = 40–60%, late = end: "
               + "; ".join(f"{d} {100 * e:.0f}% / {100 * m:.0f}% / {100 * late:.0f}% "
                           f"(untrained policy at step 0: {common.fmt(100 * i, 0)}%)"
                           for d, e, m, late, i in ood),
               inp.cmd_ret, ood_verdict(ood) + f" (budget {inp.budget_txt}, the paper's 'training' is 1M steps)")


# ---- lambda sweep ---------------------------------------------------------------------------------------
def lambda_dataset(cells: dict, ds: str, paper_best: float, sw_seeds: set) -> tuple[str, str | None]:
    """One dataset's part of the λ-sweep row and its status ("match" / "contradicted" / "indistinguishable"; None:
    pending)."""
    vals = {}
    for lam in (0.0, 0.5, 1.0):
        variant = PAPER_FORM if lam == 1.0 else f"{PAPER_FORM},lambda={lam}"  # λ within Appendix A.4's form
        vals[lam] = finals(cells, ds, "cbear", variant, sw_seeds, key="normalized_score")
    if any(len(v) < len(sw_seeds) for v in vals.values()):
        return f"{ds}: pending ({', '.join(f'λ={k}: {len(v)}' for k, v in vals.items())} seeds)", None
    means = {k: float(np.mean(v)) for k, v in vals.items()}
    best = max(means, key=means.get)
    txt = f"{ds}: " + ", ".join(f"λ={k} {m:.1f}" for k, m in means.items()) + f" → best λ={best} (paper {paper_best})"
    if best == paper_best:
        return txt, "match"
    from scipy.stats import ttest_ind

    d, lo, hi = diff_ci(vals[best], vals[paper_best])
    pval = float(ttest_ind(vals[best], vals[paper_best], equal_var=False).pvalue)
    status = "contradicted" if (lo > 0 and pval < 0.05) else "indistinguishable"
    txt += f" [best − paper's best {d:.1f}, CI {lo:.1f}, {hi:.1f}, Welch p = {pval:.2f}: {status}]"
    return txt, status


def lambda_verdict(lam_status: list[str], n_seeds: int) -> str:
    matches, contra = lam_status.count("match"), lam_status.count("contradicted")
    if matches == len(lam_status):
        return f"reproduced (best λ matches on all 3; {n_seeds} seeds)"
    if contra:
        return f"not reproduced: another λ is significantly better on {contra}/3 datasets (best λ matches on {matches}/3)"
    return (f"inconclusive: best λ matches on {matches}/3, the other differences are within seed noise "
            f"({n_seeds} seeds)")


def lambda_row(inp: Inputs) -> dict[str, str]:
    """"λ sweep: best λ = 0.0 HalfCheetah, 1.0 Hopper and Walker2d" (App. B.5 Table A3)."""
    sw_seeds = set(R.SWEEP["seeds"])
    lam_rows = []
    lam_status: list[str] = []
    complete = True
    for ds, (_paper_scores, paper_best) in PAPER_LAMBDA.items():
        txt, status = lambda_dataset(inp.cells, ds, paper_best, sw_seeds)
        lam_rows.append(txt)
        if status is None:
            complete = False
        else:
            lam_status.append(status)
    paper_txt = "; ".join(f"{ds} " + "/".join(f"{v:g}" for v in s.values()) + f" (best λ={b})"
                          for ds, (s, b) in PAPER_LAMBDA.items())
    if not complete:
        v = "pending" if all("pending" in r for r in lam_rows) else "partly pending"
        cmd = f"pending: {inp.cmd_ret}" if v == "pending" else inp.cmd_ret
    else:
        v = lambda_verdict(lam_status, len(sw_seeds))
        cmd = inp.cmd_ret
    return row("λ sweep: best λ = 0.0 HalfCheetah, 1.0 Hopper and Walker2d (App. B.5 Table A3)",
               f"final score λ=0/0.5/1: {paper_txt}. (Table A3's Hopper λ=1.0 row repeats HalfCheetah's −3.37 yet is "
               "called best.)",
               f"normalized score at the end, seeds {'/'.join(str(x) for x in sorted(sw_seeds))} "
               f"(CBEAR in Appendix A.4's form, {PAPER_FORM}; λ=1.0 = its core cells): " + "; ".join(lam_rows), cmd, v)


# ---- peers ----------------------------------------------------------------------------------------------
def peers_dataset(cells: dict, ds: str) -> tuple[str, bool, int] | None:
    """One dataset's part of the Table A2 row, whether CBEAR's AUC is above every peer's (CI excluding 0), and how many
    peers are above CBEAR's (CI excluding 0); None: fewer than 2 CBEAR seeds or no peer with 2."""
    c = aucs(cells, ds, "cbear", PAPER_FORM)
    peers = {p: aucs(cells, ds, p) for p in TABLE_A2_PEERS}
    peers = {p: v for p, v in peers.items() if len(v) >= 2}
    if len(c) < 2 or not peers:
        return None
    part = f"{ds}: CBEAR {pm(np.mean(c), np.std(c, ddof=1))}"
    beats_all, losses = True, 0
    for p, v in peers.items():
        d, lo, hi = diff_ci(c, v)
        part += (f", {p.replace('d3rlpy-', '')} {pm(np.mean(v), np.std(v, ddof=1))} "
                 f"(CBEAR − it {common.fmt(d)} [{common.fmt(lo)}, {common.fmt(hi)}])")
        beats_all &= lo > 0
        losses += hi < 0
    return part, beats_all, losses


def peers_verdict(wins: int, losses: int, n_compared: int) -> str:
    if wins == n_compared == len(PAPER_TABLE_A2_DATASETS):
        return "reproduced at our budget: CBEAR's AUC above every peer's on all three datasets (CIs exclude 0)"
    if losses:
        return (f"not reproduced: a peer's AUC is above CBEAR's with the CI excluding 0 in {losses} comparison(s); "
                f"CBEAR above all peers on {wins} of {n_compared} datasets")
    return (f"not reproduced: CBEAR above all peers (CI excluding 0) on {wins} of {n_compared} datasets, "
            "the rest within the CIs")


def peers_row(inp: Inputs) -> dict[str, str]:
    """"vs CQL / IQL / TD3+BC: CBEAR highest AUC@30m" (§5.6, App. B.2 Table A2)."""
    claim = "vs CQL / IQL / TD3+BC: CBEAR highest AUC@30m (§5.6, App. B.2 Table A2)"
    paper = ("AUC@30m HalfCheetah 268.87 vs CQL −494.66, IQL 110.24, TD3BC −77.21; Hopper 56.39 vs 17.55/5.18/20.57; "
             "Walker2d 95.33 vs 15.58/37.56/22.20")
    peer_parts, wins, losses, n_compared = [], 0, 0, 0
    for ds in PAPER_TABLE_A2_DATASETS:
        got = peers_dataset(inp.cells, ds)
        if got is None:
            continue
        part, beats_all, ds_losses = got
        n_compared += 1
        wins += beats_all
        losses += ds_losses
        peer_parts.append(part)
    if n_compared == 0:
        return row(claim, paper, "no peer cells at this budget (d3rlpy runs in the peer venv: benchmarks/peers/)",
                   "pending: python -m benchmarks.returns --launch --algos d3rlpy-cql d3rlpy-iql d3rlpy-td3bc "
                   "--no-calibrate", "pending")
    ours = (f"CBEAR in the paper's form ({PAPER_FORM}); "
            f"AUC = time-averaged return over the {inp.budget_txt} calibrated budget (6 evaluations), mean ± std over "
            "seeds, CBEAR − peer with a 95% bootstrap CI; d3rlpy 2.8.1 with its reproduction-script hyperparameters, "
            "hidden [256, 256], its budget in steps from its paired speed ratio to our CBEAR: " + "; ".join(peer_parts))
    return row(claim, paper, ours, inp.cmd_ret, peers_verdict(wins, losses, n_compared))


# ---- issue 13 (not paper claims): the default against BC, TD3+BC and BEAR, and the screened variants --------
def launch_cmd(algo: str, variant: str, datasets: list[str] | tuple[str, ...], at: float, seeds=None) -> str:
    if algo == "cbear":
        cmd = f"python -m benchmarks.returns --launch --algos cbear --variants-only --variants {variant}"
    else:
        cmd = f"python -m benchmarks.returns --launch --algos {algo} --core-only"
    cmd += f" --no-calibrate --budget-seconds {at:.0f} --datasets {' '.join(datasets)}"
    return cmd + (f" --seeds {' '.join(str(x) for x in seeds)}" if seeds else "")


def cell_cmds(all_cells: dict, keys: list[tuple]) -> str:
    return " ; ".join(sorted({all_cells[k][-1].get("command", "") for k in keys} - {""}))


def issue13_group(o: str) -> tuple[str, str]:
    """(algo, variant) of what the default is compared with: a peer's default, or CBEAR's pre-issue-13 default."""
    return ("cbear", o) if o == PAPER_FORM else (o, "default")


def issue13_pending_row(all_cells: dict, ds: str, others: tuple[str, ...], claim: str, paper: str) -> dict[str, str]:
    """The issue-13 default row while some group has fewer than 2 seeds at the default's largest budget."""
    at_budgets = sorted({k[4] for k in all_cells}, reverse=True)
    have = [b for b in at_budgets if len(seeds_at(all_cells, ds, "cbear", "default", b)) >= 2]
    at = have[0] if have else SCREEN["budget"]
    need = [("cbear", "default")] + [issue13_group(o) for o in others]
    missing = [g for g in need if len(seeds_at(all_cells, ds, *g, at)) < 2]
    names_of = {("cbear", "default"): "default", **{issue13_group(o): ISSUE13_NAMES[o] for o in others}}
    counts = ", ".join(f"{names_of[g]}: {len(seeds_at(all_cells, ds, *g, at))}" for g in need)
    return row(claim, paper, f"pending at {at:.0f} s (seeds with a final score: {counts}; 2 needed)",
               "pending: " + " ; ".join(launch_cmd(a, v, [ds], at) for a, v in missing)
               + " && python -m benchmarks.returns --aggregate", "pending")


def issue13_default_row(all_cells: dict, ds: str) -> dict[str, str]:
    """"issue 13: default CBEAR ≥ BC, TD3+BC, BEAR (<MuJoCo ds>)" / "... not worse than the pre-issue-13 default"."""
    mujoco = ds in R.MUJOCO
    others = ISSUE13_PEERS if mujoco else (PAPER_FORM,)
    names = ", ".join(ISSUE13_NAMES[o] for o in others)
    claim = (f"issue 13: default CBEAR ≥ {names} ({ds})" if mujoco else
             f"issue 13: default CBEAR not worse than the pre-issue-13 default ({ds})")
    paper = "— (not a paper claim: the default since issue 13 is filtered_bc, not the paper's Eq. 7)"
    at_budgets = sorted({k[4] for k in all_cells}, reverse=True)
    ok = [b for b in at_budgets if len(seeds_at(all_cells, ds, "cbear", "default", b)) >= 2
          and all(len(seeds_at(all_cells, ds, *issue13_group(o), b)) >= 2 for o in others)]
    if not ok:
        return issue13_pending_row(all_cells, ds, others, claim, paper)
    at = ok[0]
    dflt = seeds_at(all_cells, ds, "cbear", "default", at)
    dv = list(dflt.values())
    parts = [f"final normalized score at {at:.0f} s (the largest budget with ≥ 2 seeds of each): default (filtered_bc) "
             f"{pm(np.mean(dv), np.std(dv, ddof=1))} (n={len(dv)})"]
    below, ci0, significantly_below = [], [], []
    keys = [k for k in all_cells if k[:3] == (ds, "cbear", "default") and abs(k[4] - at) < 1e-6]
    for o in others:
        ov = list(seeds_at(all_cells, ds, *issue13_group(o), at).values())
        d, lo, hi = diff_ci(dv, ov)
        parts.append(f"{ISSUE13_NAMES[o]} {pm(np.mean(ov), np.std(ov, ddof=1))} (n={len(ov)}), "
                     f"default − {ISSUE13_NAMES[o]} "
                     + ci_text(d, lo, hi))
        if np.mean(dv) < np.mean(ov):
            below.append(ISSUE13_NAMES[o])
        if lo <= 0 <= hi:
            ci0.append(ISSUE13_NAMES[o])
        if hi < 0:
            significantly_below.append(ISSUE13_NAMES[o])
        keys += [k for k in all_cells if k[:3] == (ds, *issue13_group(o)) and abs(k[4] - at) < 1e-6]
    cmd = cell_cmds(all_cells, keys) + " && python -m benchmarks.returns --aggregate"
    if not mujoco:
        # "not worse": refuted only by a difference whose CI lies below 0, not by a lower mean within the noise
        verdict = (f"not met: the default is below {', '.join(significantly_below)} (CI excludes 0)"
                   if significantly_below
                   else "met" + (f" (mean below {', '.join(below)}, within the CI)" if below else ""))
        return row(claim, paper, "; ".join(parts), cmd, verdict + f" ({at:.0f} s)")
    verdict = ("met" if not below else f"not met: the default's mean is below {', '.join(below)}") + (
        f"; the CI includes 0 against {', '.join(ci0)}" if ci0 else "; every CI excludes 0") + f" ({at:.0f} s)"
    return row(claim, paper, "; ".join(parts), cmd, verdict)


def issue13_default_rows(inp: Inputs) -> list[dict[str, str]]:
    return [issue13_default_row(inp.all_cells, ds) for ds in R.DATASETS]


def screen_paper_text(variant: str) -> str:
    return {"default": "— (filtered_bc, not the paper's)", "objective=eq7,q_weight=0": "Eq. 7 exactly",
            PAPER_FORM: "Appendix A.4's J = E[Q + λ·C] (the pre-issue-13 default)"}.get(
        variant, "— (Appendix A.4's form with one setting changed)" if variant.startswith(PAPER_FORM + ",") else "—")


def screen_row(all_cells: dict, variant: str, sc_ds: tuple[str, ...], sc_budget: float) -> dict[str, str]:
    """"issue 13 screen: CBEAR <variant> (<datasets>; <budget>)"."""
    claim = f"issue 13 screen: CBEAR {variant} (halfcheetah, hopper; {sc_budget:.0f} s)"
    paper = screen_paper_text(variant)
    parts, keys, n_done = [], [], 0
    for ds in sc_ds:
        # "yaml=off" (the constructor's defaults) is the default itself where no packaged YAML sets CBEAR values
        v_ds = "default" if variant == R.YAML_OFF and ds not in R.PACKAGED_CBEAR_YAML else variant
        vals = seeds_at(all_cells, ds, "cbear", v_ds, sc_budget)
        keys += [k for k in all_cells if k[:3] == (ds, "cbear", v_ds) and abs(k[4] - sc_budget) < 1e-6]
        if not vals:
            parts.append(f"{ds}: pending")
            continue
        n_done += 1
        txt = f"{ds}: final normalized score {common.fmt(float(np.mean(list(vals.values()))))} (n={len(vals)})"
        dflt = seeds_at(all_cells, ds, "cbear", "default", sc_budget)
        if v_ds != "default" and dflt:
            d, lo, hi = diff_ci(list(vals.values()), list(dflt.values()))
            txt += f", this − default {common.fmt(d)} [{common.fmt(lo)}, {common.fmt(hi)}]"
        parts.append(txt)
    run = launch_cmd("cbear", variant, list(sc_ds), sc_budget, SCREEN["seeds"])
    if n_done == len(sc_ds):
        cmd, verdict = (cell_cmds(all_cells, keys) + " && python -m benchmarks.returns --aggregate",
                        "measured (a screen: seeds per dataset as shown, not a significance test)")
    elif n_done:
        cmd, verdict = cell_cmds(all_cells, keys) + f" ; pending: {run}", "partly pending"
    else:
        cmd, verdict = f"pending: {run} && python -m benchmarks.returns --aggregate", "pending"
    return row(claim, paper, "; ".join(parts), cmd, verdict)


def screen_rows(inp: Inputs) -> list[dict[str, str]]:
    """The screen proper (SCREEN, 300 s), then every variant run at 1200 s on the screen's datasets (later screening at
    the issue's budget; the default's own 1200 s rows are the "issue 13: default CBEAR ≥ ..." rows)."""
    all_cells = inp.all_cells
    sc_ds = SCREEN["datasets"]
    out = []
    for sc_budget, listed in ((SCREEN["budget"], SCREEN["variants"]), (1200.0, ())):
        present = sorted({k[2] for k in all_cells if k[0] in sc_ds and k[1] == "cbear" and abs(k[4] - sc_budget) < 1e-6})
        screened = list(listed) + [v for v in present if v not in listed and (listed or v != "default")]
        out += [screen_row(all_cells, variant, sc_ds, sc_budget) for variant in screened]
    return out


# ---- extra context --------------------------------------------------------------------------------------
def extra_notes() -> list[str]:
    """The notes under the table: data_layer.json, long_run.json (not paper claims)."""
    notes = []
    dl = load_json("data_layer.json")
    if dl:
        notes.append(f"data_layer.json (not a paper claim): dataset load {dl['load']['median_s']:.2f} s, "
                     f"sample(256) {dl['sampling']['speedup']:.1f}× SB3's, commit {dl.get('git_commit', '')[:7]}.")
    lr = load_json("long_run.json")
    if lr is not None:
        notes.append("long_run.json present: " + json.dumps(lr)[:300])
    else:
        notes.append("long_run.json: absent (no long run at the paper's step counts).")
    return notes


def paper_claim_rows(inp: Inputs) -> list[dict[str, str]]:
    """The paper's claims, in the table's order."""
    return table4_rows(inp) + [speed_row(inp), scaling_row(inp), memory_row(inp), accuracy_row(inp),
                               transitivity_row(inp), ood_row(inp), lambda_row(inp), peers_row(inp)]


def build_rows(budget: float | None = None) -> tuple[list[dict[str, str]], list[str]]:
    """The table's rows (the paper's claims, then issue 13's default rows and its screen) and the notes under it."""
    inp = load_inputs(budget)
    rows = paper_claim_rows(inp) + issue13_default_rows(inp) + screen_rows(inp)
    return rows, extra_notes()


def write(path: str, budget: float | None = None) -> None:
    rows, notes = build_rows(budget)
    commit, dirty = common.git_commit()
    cells = R.load_cells(os.path.join(RES, "returns.csv"))
    lines = ["# Claims of the Classification-BEAR paper against our measurements", "",
             "Generated by `python -m benchmarks.claims` from `benchmarks/results/` (returns.csv, returns_summary.csv, "
             "speed.csv, data_layer.json, long_run.json); do not edit. Only the paper's numbers are typed in the script.", "",
             f"Generated {common.utc_now()} at commit {commit}{' (dirty)' if dirty else ''}; "
             f"{len(cells)} finished return cells.",
             "Return cells train at equal *calibrated* compute time (see returns_summary.md), far below the paper's 1M steps: "
             "a verdict on returns says what holds at that budget, on these datasets (100K transitions, behavior weaker than "
             "D4RL's medium), on a 2-core CPU.", "",
             "| claim | paper | ours (95% CI where given) | command | verdict |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append("| " + " | ".join(r[k].replace("|", "/") for k in ("claim", "paper", "ours", "command", "verdict"))
                     + " |")
    lines.append("")
    lines += [f"- {n}" for n in notes]
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {path}")
    for r in rows:
        print(f"- {r['claim']}: {r['verdict']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=os.path.join(RES, "CLAIMS.md"))
    ap.add_argument("--budget", type=float, default=None,
                    help="returns budget the verdicts use (default: the one with most cells)")
    args = ap.parse_args()
    write(args.out, args.budget)
    return 0


if __name__ == "__main__":
    sys.exit(main())
