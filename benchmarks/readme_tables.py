"""Regenerate README.md's result tables and CLI reference from the committed results: never type a number.

Each generated block sits between ``<!-- BEGIN GENERATED: name -->`` and ``<!-- END GENERATED: name -->``:

- ``returns``: from ``benchmarks/results/returns_summary.csv`` (``python benchmarks/returns.py --aggregate``)
- ``speed``: from ``benchmarks/results/speed.csv`` (``python benchmarks/speed.py``), HalfCheetah shapes, batch 256
- ``cli``: ``sb3-cbear train --help`` as argparse prints it

    python benchmarks/readme_tables.py           # rewrite README.md in place
    python benchmarks/readme_tables.py --check   # exit 1 if README.md is out of date (tests/test_readme.py)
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


def _full_matrix_estimate() -> list[str]:
    """The CPU hours of the full matrix at issue #4's step budgets, as returns_summary.md states them."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import returns

    return returns.cpu_hours_estimate(returns.CALIBRATION_JSON)[:1]


def returns_block() -> str:
    rows = _rows("returns_summary.csv")
    if not rows:
        return "No returns results committed yet: run `python benchmarks/returns.py --launch`, then `--aggregate`."
    lines = [
        "Generated from `benchmarks/results/returns_summary.csv` (`python benchmarks/returns.py --aggregate`; cells run by "
        "`python benchmarks/returns.py --launch`, each row of `returns.csv` names its commit, machine and command). "
        "Equal *calibrated compute time* per cell, so BEAR gets far fewer gradient steps than CBEAR (d3rlpy's CQL / IQL / "
        "TD3+BC rows: peer cells, `benchmarks/peers/d3rlpy_returns.py`); AUC: the return averaged over the calibrated "
        "training time (the paper's AUC@time, Table A2); score: D4RL-normalized "
        "for the MuJoCo sets, the dataset's random/behaviour-best references otherwise. Budgets are calibrated seconds and "
        "the batches were calibrated at different machine loads (`benchmarks/results/calibration*.json`): across batches, "
        "compare the gradient-steps column. Full table with OOD rates and "
        "transitivity: `benchmarks/results/returns_summary.md`.",
        "",
        *_full_matrix_estimate(),
        "",
        "| dataset | algorithm | seeds | budget s | gradient steps | final score mean ± std | IQM [95% CI] | final return mean ± std | AUC (time-avg. return) | classifier acc. |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['dataset']} | {r['label']} | {r['n_seeds']} | {_num(r['budget_s'], 0)} | {_num(r['steps_mean'], 0)} | "
            f"{_num(r['score_mean'])} ± {_num(r['score_std'])} | {_num(r['iqm'])} [{_num(r['iqm_ci_lo'])}, {_num(r['iqm_ci_hi'])}] | "
            f"{_num(r['return_mean'])} ± {_num(r['return_std'])} | {_num(r.get('auc_return_mean'))} | {_num(r.get('clf_acc_train_final'), 3)} |"
        )
    return "\n".join(lines)


def speed_block() -> str:
    # HalfCheetah by name: Walker2d has the same (17, 6) shapes and its own rows in a full run
    rows = [r for r in _rows("speed.csv") if r.get("dataset") == "HalfCheetah" and r.get("batch_size") == "256"]
    if not rows:
        return "No speed results committed yet: run `python benchmarks/speed.py --quick`."
    # The newest run only: a table mixing runs would mix machines' moods.
    newest = max(r["date"] for r in rows)
    rows = [r for r in rows if r["date"] == newest]
    head = rows[0]
    lines = [
        f"Generated from `benchmarks/results/speed.csv`: `{head['command']}` at commit `{head['commit']}`"
        f"{' (dirty tree)' if head.get('dirty') == 'True' else ''}, {head['date']}, {head['machine']}, "
        f"torch {head['torch_version']} with {head['torch_threads']} thread(s), 1-minute load average "
        f"{_num(head.get('loadavg_1m'), 1)} (the machine is shared: compare rows, not absolute times). HalfCheetah "
        "shapes (17, 6), batch 256. × floor = measured time ÷ (FLOPs executed ÷ this core's sgemm rate at the step's own "
        "GEMM shapes).",
        "",
        "| algorithm | implementation | ms / step (median) | GFLOP / step | × floor | BEAR(10 MMD samples) ÷ this | peak RSS − base (MB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['algo']} | {r['impl']} | {_num(r['ms_median'])} | {_num(r['gflops_per_step'], 2)} | {_num(r['x_floor'], 2)} | "
            f"{_num(r.get('speedup_vs_bear10'), 2)} | {_num(r.get('rss_delta_mb'), 0)} |"
        )
    return "\n".join(lines)


def cli_block() -> str:
    sys.path.insert(0, REPO)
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


BLOCKS = {"returns": returns_block, "speed": speed_block, "cli": cli_block}


def render(text: str) -> str:
    for name, make in BLOCKS.items():
        pattern = re.compile(rf"(<!-- BEGIN GENERATED: {name} -->).*?(<!-- END GENERATED: {name} -->)", re.S)
        if not pattern.search(text):
            raise SystemExit(f"README.md has no generated block {name!r}")
        block = make()
        text = pattern.sub(lambda m: m.group(1) + "\n" + block + "\n" + m.group(2), text)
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
