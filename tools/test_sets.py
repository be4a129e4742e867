"""Per-test-set results of a run whose test split holds several locations (the real benchmark).

The metrics table is keyed by dataset; in pipeline/interaction_gl*.toml both test sets (the GL test
recordings and the EP0 intersection) are dataset ``interaction``. This recomputes, per location (the
scenario: the record name without its ``_NNN``), exactly what ``satp evaluate`` computes per dataset
(:func:`satp.eval.evaluate.compute_metrics` over :func:`satp.eval.evaluate.load_joined`'s test rows), and
the predictor's and constant velocity's ADE / FDE per location.

Usage: python tools/test_sets.py OUT [--n-boot 100] [--json FILE]
Prints two markdown tables: ADE / FDE (m) of the predictor and CV, and SAS ADE / FDE of every method.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import polars as pl

from satp.eval.evaluate import compute_metrics, load_joined, scan_tables
from satp.query import resolve


def locations(data_dir: Path) -> pl.DataFrame:
    """sample_id -> location of every window (DATA_DIR/windows/samples.parquet)."""
    return pl.read_parquet(Path(data_dir) / "windows" / "samples.parquet", columns=["sample_id", "location"])


def trajectory_errors(run_dir: Path, data_dir: Path) -> pl.DataFrame:
    """ADE / FDE (m) of every trajectory method (predictor, cv, ...) per test location, one row per agent."""
    pred = (scan_tables(run_dir, "predictions", "predictions").filter(pl.col("split") == "test")
            .group_by("method", "variant", "sample_id", "slot").agg(pl.col("ade", "fde").first()).collect())
    pred = pred.join(locations(data_dir), on="sample_id")
    return (pred.group_by("location", "method", "variant")
            .agg(pl.len().alias("agents"), pl.col("ade").mean(), pl.col("fde").mean()).sort("location", "method", "variant"))


def sas_by_location(run_dir: Path, data_dir: Path, n_boot: int = 100, seed: int = 0) -> pl.DataFrame:
    """The metrics table (paper table I rows, agent group 'all') with ``dataset`` = the test location."""
    joined = load_joined(run_dir).join(locations(data_dir), on="sample_id")
    joined = joined.with_columns(pl.col("location").alias("dataset")).drop("location")
    m = compute_metrics(joined, n_boot=n_boot, seed=seed)
    m = m.filter((pl.col("agent_group") == "all") & pl.col("error_kind").is_in(["ade", "fde"]))
    return m.unique(["method", "variant", "dataset", "error_kind"], keep="first").sort("dataset", "method", "variant")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="a satp run --out folder (or its run/)")
    ap.add_argument("--n-boot", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    data_dir, run_dir = resolve(args.out)
    traj = trajectory_errors(run_dir, data_dir)
    sas = sas_by_location(run_dir, data_dir, args.n_boot)
    locs = sorted(set(traj["location"]))
    print("| ADE / FDE (m), test | " + " | ".join(locs) + " |")
    print("|---" * (len(locs) + 1) + "|")
    for (meth, var), g in traj.group_by("method", "variant", maintain_order=True):
        cells = {r["location"]: f"{r['ade']:.3f} / {r['fde']:.3f} (n={r['agents']})" for r in g.iter_rows(named=True)}
        print(f"| {meth}{'' if var == 'default' else ':' + var} | " + " | ".join(cells.get(loc, "-") for loc in locs) + " |")
    print()
    print("| SAS ADE / FDE, test | " + " | ".join(locs) + " |")
    print("|---" * (len(locs) + 1) + "|")
    wide = sas.pivot(on="error_kind", index=["method", "variant", "dataset"], values="sas")
    for (meth, var), g in wide.group_by("method", "variant", maintain_order=True):
        cells = {r["dataset"]: f"{r['ade']:.3f} / {r['fde']:.3f}" for r in g.iter_rows(named=True)}
        print(f"| {meth}{'' if var == 'default' else ':' + var} | " + " | ".join(cells.get(loc, "-") for loc in locs) + " |")
    if args.json:
        args.json.write_text(json.dumps({"trajectory": traj.to_dicts(), "sas": sas.to_dicts()}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
