"""Print a finished run's figures as Markdown: budgets, trajectories, headline SAS, coverage at one alpha.

The README's result tables were made with it, so that every number there is one a run wrote. The
seed-aware results document (verdict, headline with mean and spread over seeds, budgets with the
under-trained flag, coverage; commit, machine, seeds and date) is ``satp report RUN --markdown FILE``
(satp/report/markdown.py), which docs/results.md is generated with.

Usage: python tools/run_summary.py RUN_DIR [--alpha 0.1]
  e.g. python tools/run_summary.py runs/demo/run
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import polars as pl

from satp.report.data import by_test_set  # the column dataset holds the test set (satp.eval.test_sets)

TRAJ = ("predictor", "cv", "ensemble", "mu")


def budgets(run: Path) -> list[str]:
    """One row per budget.json under RUN: epochs run of the cap, best epoch, steps, wall seconds, converged."""
    rows = ["| model | epochs / cap | best epoch | steps | wall s | stopped early | converged |", "|---|---|---|---|---|---|---|"]
    for p in sorted(run.rglob("budget.json")):
        b = json.loads(p.read_text())
        rows.append(f"| {p.parent.relative_to(run)} | {b['epochs']} / {b['max_epochs']} | {b['best_epoch']} | "
                    f"{b['steps']:,} | {b['seconds']:.0f} | {'yes' if b['stopped_early'] else 'no'} | "
                    f"{'yes' if b['converged'] else '**no**'} |")
    return rows


def trajectories(run: Path, split: str = "test") -> list[str]:
    """ADE / FDE (m) per dataset of the predictor, constant velocity, the ensemble mean and MU."""
    rows = ["| method | dataset | ADE / FDE (m) |", "|---|---|---|"]
    for m in TRAJ:
        p = run / "predictions" / f"{m}__default.parquet"
        if not p.exists():
            continue
        d = (pl.scan_parquet(p).filter(pl.col("split") == split).group_by("dataset", "sample_id", "slot")
             .agg(pl.col("ade").first(), pl.col("fde").first()).group_by("dataset")
             .agg(pl.col("ade").mean(), pl.col("fde").mean()).sort("dataset").collect())
        for r in d.iter_rows(named=True):
            rows.append(f"| {m} | {r['dataset']} | {r['ade']:.3f} / {r['fde']:.3f} |")
    return rows


def headline(run: Path, split: str = "test") -> list[str]:
    """SAS ADE / FDE of Table I's rows per test set (all agents; the dataset by default)."""
    d = by_test_set(pl.read_parquet(run / "metrics.parquet")).filter(
        (pl.col("paper_table") == "I") & (pl.col("split") == split) & (pl.col("agent_group") == "all"))
    ds = sorted(d["dataset"].unique())
    wide = (d.with_columns(pl.format("{} / {}", pl.col("method"), pl.col("variant")).alias("row"))
            .group_by("row", "dataset").agg(
                pl.col("sas").filter(pl.col("error_kind") == "ade").first().alias("a"),
                pl.col("sas").filter(pl.col("error_kind") == "fde").first().alias("f")))
    rows = ["| method / variant | " + " | ".join(ds) + " |", "|---|" + "---|" * len(ds)]
    for row in sorted(wide["row"].unique()):
        cells = []
        for dset in ds:
            r = wide.filter((pl.col("row") == row) & (pl.col("dataset") == dset))
            cells.append(f"{r['a'][0]:.3f} / {r['f'][0]:.3f}" if r.height else "-")
        rows.append(f"| {row} | " + " | ".join(cells) + " |")
    return rows


def coverage(run: Path, alpha: float, split: str = "test") -> list[str]:
    """Joint coverage (95 % interval) and mean radius per method at ``alpha``, global quantile, all agents."""
    p = run / "coverage.parquet"
    if not p.exists():
        return []
    d = by_test_set(pl.read_parquet(p)).filter((pl.col("alpha") == alpha) & (pl.col("mode") == "joint")
                                  & (pl.col("agent_group") == "all") & (pl.col("split") == split)
                                  & (pl.col("calibration") == "global")).sort("dataset", "method", "variant")
    rows = ["| dataset | method / variant | joint coverage [95 % interval] | mean radius (m) |", "|---|---|---|---|"]
    for r in d.iter_rows(named=True):
        rows.append(f"| {r['dataset']} | {r['method']} / {r['variant']} | {r['joint_coverage']:.3f} "
                    f"[{r['joint_coverage_lo']:.3f}, {r['joint_coverage_hi']:.3f}] | {r['mean_radius']:.2f} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="RUN_DIR of a finished pipeline run (e.g. runs/demo/run)")
    ap.add_argument("--alpha", type=float, default=0.1, help="miscoverage level of the coverage table")
    a = ap.parse_args(argv)
    if not (a.run / "metrics.parquet").exists():
        print(f"run_summary: {a.run}: no metrics.parquet (not a finished run)", file=sys.stderr)
        return 2
    for title, rows in (("Budgets", budgets(a.run)), ("Trajectories (test split)", trajectories(a.run)),
                        ("SAS ADE / FDE (test split, Table I rows)", headline(a.run)),
                        (f"Coverage (joint, alpha = {a.alpha}, global quantile)", coverage(a.run, a.alpha))):
        print(f"## {title}\n" + "\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
