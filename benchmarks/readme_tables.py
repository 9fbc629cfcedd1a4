"""Regenerate README.md's result tables and CLI reference from the committed results: never type a number.

Each generated block sits between ``<!-- BEGIN GENERATED: name -->`` and ``<!-- END GENERATED: name -->``:

- ``returns``: from ``benchmarks/results/returns_summary.csv`` (``python -m benchmarks.returns --aggregate``)
- ``cbear_default``: CBEAR's default objective (issue 13) against its other variants and the other algorithms, per
  dataset and budget, from ``returns_summary.csv`` and the per-seed final scores of ``returns.csv``
- ``speed``: from ``benchmarks/results/speed.csv`` (``python -m benchmarks.speed``), HalfCheetah shapes, batch 256
- ``members``: from ``benchmarks/results/speed_members.csv`` (``python -m benchmarks.speed --members``): K seeds
  trained together as one member-batched run (issue 14)
- ``cli``: ``sb3-cbear train --help`` as argparse prints it

    python benchmarks/readme_tables.py           # rewrite README.md in place
    python benchmarks/readme_tables.py --check   # exit 1 if README.md is out of date (benchmarks/tests/test_readme_tables.py)
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import re
import sys
from contextlib import redirect_stdout

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(REPO, "benchmarks", "results")
README = os.path.join(REPO, "README.md")


def _rows(name: str) -> list[dict[str, str]]:
    path = os.path.join(RESULTS, name)
    if not os.path.exists(path):
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _num(value: str | None, digits: int = 1) -> str:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return "—"
    return "—" if math.isnan(x) else f"{x:.{digits}f}"


def _benchmarks_importable() -> None:
    """This script also runs as a file (``python benchmarks/readme_tables.py --check``: tests/test_readme.py and the
    docs run it so, and load it by path), where the ``benchmarks`` package it reads (returns.py, claims.py) is not on
    ``sys.path``: the checkout's root goes there, which also makes its sb3_cbear the one imported. Under ``python -m
    benchmarks.readme_tables`` the root is there already."""
    if REPO not in sys.path:
        sys.path.insert(0, REPO)


def _full_matrix_estimate() -> list[str]:
    """The CPU hours of the full matrix at issue #4's step budgets, as returns_summary.md states them."""
    _benchmarks_importable()
    from benchmarks import returns

    return returns.cpu_hours_estimate(returns.CALIBRATION_JSON)[:1]


def returns_block() -> str:
    rows = _rows("returns_summary.csv")
    if not rows:
        return "No returns results committed yet: run `python -m benchmarks.returns --launch`, then `--aggregate`."
    lines = [
        "Generated from `benchmarks/results/returns_summary.csv` (`python -m benchmarks.returns --aggregate`; cells run by "
        "`python -m benchmarks.returns --launch`, each row of `returns.csv` names its commit, machine and command). "
        "Equal *calibrated compute time* per cell, so BEAR gets far fewer gradient steps than CBEAR (d3rlpy's CQL / IQL / "
        "TD3+BC rows: peer cells, `benchmarks/peers/d3rlpy_returns.py`); AUC: the return averaged over the calibrated "
        "training time (the paper's AUC@time, Table A2); score: D4RL-normalized "
        "for the MuJoCo sets, the dataset's random/behavior-best references otherwise. Budgets are calibrated seconds and "
        "the batches were calibrated at different machine loads (`benchmarks/results/calibration*.json`): across batches, "
        "compare the gradient-steps column. Full table with OOD rates and "
        "transitivity: `benchmarks/results/returns_summary.md`.",
        "",
        *_full_matrix_estimate(),
        "",
        "| dataset | algorithm | seeds | budget s | gradient steps | final score mean ± std | IQM [95% CI] "
        "| final return mean ± std | AUC (time-avg. return) | classifier acc. |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['label']} | {r['n_seeds']} | {_num(r['budget_s'], 0)} | {_num(r['steps_mean'], 0)} | "
            f"{_num(r['score_mean'])} ± {_num(r['score_std'])} | "
            f"{_num(r['iqm'])} [{_num(r['iqm_ci_lo'])}, {_num(r['iqm_ci_hi'])}] | "
            f"{_num(r['return_mean'])} ± {_num(r['return_std'])} | {_num(r.get('auc_return_mean'))} | "
            f"{_num(r.get('clf_acc_train_final'), 3)} |"
        )
    return "\n".join(lines)


def _bench_modules():
    """benchmarks/returns.py and benchmarks/claims.py (the variant names, the cell reader, the bootstrap)."""
    _benchmarks_importable()
    from benchmarks import claims, returns

    return returns, claims


# rows of a cbear_default table after CBEAR's default and its other variants, in this order
CBEAR_DEFAULT_OTHERS = ("d3rlpy-bc", "d3rlpy-td3bc", "bear", "hybrid", "d3rlpy-iql", "d3rlpy-cql")
# a peer's former default shown after today's (BEAR's cells before its argmax-Q test action: returns.FORMER_BEAR_DEFAULTS)
OTHERS_BEFORE_TODAY = {"bear": ("test_action=mean",)}
CMD_AGGREGATE = "python -m benchmarks.returns --aggregate"


def _cbear_label(variant: str, paper_form: str, dataset: str = "") -> str:
    returns = _bench_modules()[0]
    if variant == "default":
        if dataset in returns.PACKAGED_CBEAR_YAML:
            # the YAML in the legacy short keys the table's cells were launched with (returns_legacy.py; today's
            # spelling is returns.PACKAGED_CBEAR_YAML, the same arguments)
            return (f"**CBEAR default** (the packaged {dataset}.yml: filtered_bc with knn pairs and "
                    f"{returns.LEGACY_PACKAGED_CBEAR_YAML[dataset]})")
        return "**CBEAR default** (filtered_bc, knn pairs, actor weight decay 1.0)"
    if variant == returns.YAML_OFF:
        return (f"CBEAR {variant} (the constructor's defaults without {dataset}.yml: filtered_bc, knn pairs, actor "
                "weight decay 1.0; the default here before the YAML)")
    name = variant.replace("lambda", "λ")
    if variant == "actor_wd=0":
        return f"CBEAR {name} (issue 13's first default, before the actor's weight decay)"
    if variant == paper_form:
        return f"CBEAR {name} (Appendix A.4's form, the pre-issue-13 default)"
    if variant == _bench_modules()[0].EQ7_EXACT:
        return f"CBEAR {name} (Eq. 7 exactly)"
    if variant.startswith(paper_form + ","):
        return f"CBEAR {name} (A.4 form)"
    return f"CBEAR {name}"


def cbear_default_block() -> str:
    returns, claims = _bench_modules()
    paper_form = claims.PAPER_FORM
    summary = _rows("returns_summary.csv")
    cells = returns.load_cells(os.path.join(RESULTS, "returns.csv"))
    head = (
        "Generated from `benchmarks/results/returns_summary.csv` and, for the last column, the per-seed final normalized "
        f"scores in `benchmarks/results/returns.csv` (`{CMD_AGGREGATE}`, then `python benchmarks/readme_tables.py`; the "
        "command of each cell is in its `returns.csv` rows). One table per dataset and budget at which CBEAR's default "
        "(`actor_objective=\"filtered_bc\"`) has cells: the default, every other CBEAR variant run there "
        f"(`{paper_form}`: Appendix A.4's form, the pre-issue-13 default that every earlier CBEAR cell ran; "
        f"`{returns.EQ7_EXACT}`: Eq. 7 exactly), then d3rlpy's BC and TD3+BC, our BEAR and HybridBEAR, d3rlpy's IQL "
        "and CQL, at equal calibrated compute time. AUC: the return averaged over the calibrated training time; OOD: "
        "the final θ = 0.1 rate (saturates near 1 on the MuJoCo action spaces) and the final mean distance to the nearest "
        "neighborhood dataset action in action stds (— where a cell predates that column). Last column: mean final "
        "score of the default minus this row's, 95% percentile bootstrap CI (each group resampled on its own, 2000 "
        "resamples, seed 0; with 2–3 seeds a rough guide)."
        + "".join(f" On {ds} the default is the packaged `{ds}.yml` (`{v}` over the constructor's defaults); its earlier "
                  f"default cells, the constructor's defaults, are the `{returns.YAML_OFF}` rows, and a table of a budget "
                  "the new default has not run at has no difference column."
                  for ds, v in returns.LEGACY_PACKAGED_CBEAR_YAML.items())  # as the cells were launched (see above)
    )
    groups: dict[tuple, dict[str, str]] = {}
    for r in summary:
        groups[(r["dataset"], r["algo"], claims.summary_variant(r), round(float(r["budget_s"]), 3))] = r

    def per_seed(ds: str, algo: str, variant: str, b: float, r: dict[str, str]) -> list[float] | None:
        """The final scores of the summary row's seeds, or None where returns.csv no longer gives that row."""
        out = []
        for seed in r["seeds"].split():
            rows = cells.get((ds, algo, variant, int(seed), b))
            if rows is None:
                return None
            out.append(claims.common.to_float(rows[-1]["normalized_score"]))
        x = [v for v in out if math.isfinite(v)]
        mean = claims.common.to_float(r["score_mean"])
        if not x:
            return [] if not math.isfinite(mean) else None
        return x if math.isfinite(mean) and abs(sum(x) / len(x) - mean) <= 1e-6 * max(1.0, abs(mean)) else None

    tables = []
    stale = False
    for ds in returns.DATASETS:
        # where the default changed with a packaged YAML, also the budgets its former default ("yaml=off") ran at
        budgets = sorted({b for (d, a, v, b) in groups if (d, a) == (ds, "cbear") and v in ("default", returns.YAML_OFF)})
        for b in budgets:
            cbear = sorted((v for (d, a, v, bb) in groups if (d, a, bb) == (ds, "cbear", b) and v != "default"),
                           key=lambda v: (v != paper_form, v != returns.EQ7_EXACT, v))
            order = [("cbear", "default")] + [("cbear", v) for v in cbear] + [
                pair for a in CBEAR_DEFAULT_OTHERS
                for pair in ((a, "default"), *((a, v) for v in OTHERS_BEFORE_TODAY.get(a, ())))]
            has_default = (ds, "cbear", "default", b) in groups
            dflt = per_seed(ds, "cbear", "default", b, groups[(ds, "cbear", "default", b)]) if has_default else []
            lines = [f"**{ds}, {b:.0f} s** (calibrated budget per cell)", "",
                     "| algorithm | seeds | gradient steps | final score mean ± std | final return mean ± std "
                     "| AUC (time-avg. return) "
                     "| final OOD rate | final OOD distance | default − this: final score [95% bootstrap CI] |",
                     "|---|---|---|---|---|---|---|---|---|"]
            for algo, variant in order:
                r = groups.get((ds, algo, variant, b))
                if r is None:
                    continue
                this = per_seed(ds, algo, variant, b, r)
                if algo == "cbear" and variant == "default":
                    diff = "—"
                elif this is None or dflt is None:
                    stale = True
                    diff = f"pending: `{CMD_AGGREGATE}` (the summary is older than returns.csv)"
                elif not this or not dflt:
                    diff = "—"
                else:
                    d, lo, hi = claims.diff_ci(dflt, this)
                    diff = f"{_num(d)} [{_num(lo)}, {_num(hi)}]"
                label = _cbear_label(variant, paper_form, ds) if algo == "cbear" else (
                    returns.PEER_SPEED_LABEL.get(algo) or {"bear": "BEAR", "hybrid": "HybridBEAR"}.get(algo, algo)) + (
                    "" if variant == "default" else " (tanh-mean test action, before BEAR's argmax-Q default)"
                    if (algo, variant) == ("bear", "test_action=mean") else f" {variant}")
                lines.append(
                    f"| {label} | {r['n_seeds']} | {_num(r['steps_mean'], 0)} | "
                    f"{_num(r['score_mean'])} ± {_num(r['score_std'])} | "
                    f"{_num(r['return_mean'])} ± {_num(r['return_std'])} | {_num(r.get('auc_return_mean'))} | "
                    f"{_num(r.get('ood_late'), 2)} | {_num(r.get('ood_distance_final'), 2)} | {diff} |")
            tables.append("\n".join(lines))
    if not tables:
        ran = sorted({k[0] for k in cells if k[1:3] == ("cbear", "default")})
        todo = (f"pending: `{CMD_AGGREGATE}` (returns.csv has default CBEAR cells on {', '.join(ran)})" if ran else
                "pending: `python -m benchmarks.returns --launch --algos cbear --variants-only --variants default "
                f"--no-calibrate --budget-seconds 300`, then `{CMD_AGGREGATE}`")
        return head + "\n\nNo default (filtered_bc) CBEAR rows in returns_summary.csv yet: " + todo + "."
    if stale:
        head += f" Rows marked pending: `returns_summary.csv` is older than `returns.csv`; run `{CMD_AGGREGATE}`."
    return head + "\n\n" + "\n\n".join(tables)


def _newest_run(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """The rows of the newest run only: a table mixing runs would mix machines' moods."""
    newest = max(r["date"] for r in rows)
    return [r for r in rows if r["date"] == newest]


def _provenance(csv_name: str, head: dict[str, str]) -> str:
    """Which command, commit, date, machine and torch wrote a speed CSV's rows."""
    return (f"Generated from `benchmarks/results/{csv_name}`: `{head['command']}` at commit `{head['commit']}`"
            f"{' (dirty tree)' if head.get('dirty') == 'True' else ''}, {head['date']}, {head['machine']}, "
            f"torch {head['torch_version']} with {head['torch_threads']} thread(s)")


def speed_block() -> str:
    # HalfCheetah by name: Walker2d has the same (17, 6) shapes and its own rows in a full run
    rows = [r for r in _rows("speed.csv") if r.get("dataset") == "HalfCheetah" and r.get("batch_size") == "256"]
    if not rows:
        return "No speed results committed yet: run `python -m benchmarks.speed --quick`."
    rows = _newest_run(rows)
    head = rows[0]
    lines = [
        f"{_provenance('speed.csv', head)}, 1-minute load average "
        f"{_num(head.get('loadavg_1m'), 1)} (the machine is shared: compare rows, not absolute times). HalfCheetah "
        "shapes (17, 6), batch 256. × floor = measured time ÷ (FLOPs executed ÷ this core's sgemm rate at the step's own "
        "GEMM shapes).",
        "",
        "| algorithm | implementation | ms / step (median) | GFLOP / step | × floor | BEAR(10 MMD samples) ÷ this "
        "| peak RSS − base (MB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['algo']} | {r['impl']} | {_num(r['ms_median'])} | {_num(r['gflops_per_step'], 2)} | "
            f"{_num(r['x_floor'], 2)} | "
            f"{_num(r.get('speedup_vs_bear10'), 2)} | {_num(r.get('rss_delta_mb'), 0)} |"
        )
    return "\n".join(lines)


def members_block() -> str:
    rows = _rows("speed_members.csv")
    if not rows:
        return "No members sweep committed yet: run `python -m benchmarks.speed --members`."
    rows = _newest_run(rows)
    head = rows[0]
    lines = [
        f"{_provenance('speed_members.csv', head)}, 1-minute load average at the start of "
        f"each algorithm's cell {', '.join(sorted({_num(r.get('loadavg_1m'), 1) for r in rows}))}. HalfCheetah shapes "
        "(17, 6), batch 256 per member, every K of one algorithm timed in the same interleaved rounds. K = 1 is the "
        "ordinary single model; K > 1 trains K seeds as the members of one run (`sb3_cbear.train_seeds`). × K = 1: "
        "the median over rounds of (K-member step ÷ single-model step); per seed: that ÷ K. × floor: the step's "
        "time ÷ its FLOPs at this core's sgemm rate for the step's own GEMM shapes. × K = 1 at floor: the K-member "
        "step's GEMM floor ÷ the single model's measured step, the least × K = 1 that any implementation of these "
        "GEMMs could reach here (stacking shares per-operation overhead, not GEMM work)"
        + (f"; one 2048³ sgemm, this core's best case, runs at {_num(head.get('sgemm_peak_gflops'), 1)} GFLOP/s."
           if head.get("sgemm_peak_gflops") else "."),
        "",
        "| algorithm | K | ms / step | ms per seed | × K = 1 | per seed ÷ single | × floor | × K = 1 at floor | "
        "sgemm GFLOP/s | GFLOP / step |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['algo']} | {r['members']} | {_num(r['ms_median'])} | {_num(r['ms_per_member'])} | "
                     f"{_num(r['x_k1'], 2)} | {_num(r['x_k1_per_member'], 2)} | {_num(r.get('x_floor'), 2)} | "
                     f"{_num(r.get('x_k1_at_floor'), 2)} | {_num(r.get('sgemm_gflops'), 1)} | "
                     f"{_num(r.get('gflops_per_step'), 2)} |")
    return "\n".join(lines)


def cli_block() -> str:
    _benchmarks_importable()
    from sb3_cbear.cli import build_parser

    parser = build_parser()
    out = io.StringIO()
    with redirect_stdout(out):
        try:
            parser.parse_args(["train", "--help"])
        except SystemExit:
            pass
    # argparse wraps to $COLUMNS; fix it so the block does not depend on the terminal.
    return "```text\n" + out.getvalue().rstrip() + "\n```"


BLOCKS = {"cbear_default": cbear_default_block, "returns": returns_block, "speed": speed_block,
          "members": members_block, "cli": cli_block}


def render(text: str) -> str:
    for name, make in BLOCKS.items():
        pattern = re.compile(rf"(<!-- BEGIN GENERATED: {name} -->).*?(<!-- END GENERATED: {name} -->)", re.S)
        if not pattern.search(text):
            raise SystemExit(f"README.md has no generated block {name!r}")
        block = make()
        text = pattern.sub(lambda m, block=block: m.group(1) + "\n" + block + "\n" + m.group(2), text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md is not what the results give")
    args = parser.parse_args(argv)
    os.environ["COLUMNS"] = "100"
    with open(README, encoding="utf-8") as f:
        current = f.read()
    wanted = render(current)
    if args.check:
        if wanted != current:
            print("README.md is out of date: run python benchmarks/readme_tables.py", file=sys.stderr)
            return 1
        return 0
    with open(README, "w", encoding="utf-8") as f:
        f.write(wanted)
    print("README.md regenerated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
