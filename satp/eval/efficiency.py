"""The ``efficiency`` table (``RUN_DIR/efficiency.parquet``, written by :mod:`satp.eval.bench`): reading it and
its ratios to the predictor.

Pure table code: no torch, so the report reads the table without importing the benchmark's models.
"""

from __future__ import annotations

import polars as pl

#: Issue 5's targets for predictor + self-awareness module.
SA_MAX_RATIO = 1.25
SA_MAX_MS = 10.66


def with_paths(df: pl.DataFrame) -> pl.DataFrame:
    """``df`` with a ``path`` column: tables written before issue 19 have none and are all eager."""
    return df if "path" in df.columns else df.with_columns(pl.lit("eager").alias("path"))


def format_ratios(df: pl.DataFrame) -> str:
    """A printable table of each method's time and parameter ratios to the predictor on the same device
    and path (the eager predictor for the baselines, which have no plan)."""
    df = with_paths(df)
    ref = df.filter(pl.col("method") == "predictor").select(
        "device", "path", pl.col("ms_per_frame").alias("ref_ms"), pl.col("params").alias("ref_params"))
    t = df.join(ref, on=["device", "path"]).with_columns(
        (pl.col("ms_per_frame") / pl.col("ref_ms")).alias("time_x"),
        (pl.col("params") / pl.col("ref_params")).alias("params_x"))
    lines = [f"{'method':<28}{'path':<7}{'device':<28}{'params':>11}{'x':>6}{'ms/frame':>10}{'p90':>8}{'x':>7}"]
    for r in t.iter_rows(named=True):
        lines.append(f"{r['method']:<28}{r['path']:<7}{r['device'][:27]:<28}{r['params']:>11,}{r['params_x']:>6.2f}"
                     f"{r['ms_per_frame']:>11.2f}{r['ms_p90']:>11.2f}{r['time_x']:>7.2f}")
    for r in t.filter(pl.col("method") == "sa").iter_rows(named=True):
        ok = r["time_x"] <= SA_MAX_RATIO and r["ms_per_frame"] <= SA_MAX_MS
        lines.append(f"target sa ({r['path']}) on {r['device']}: <= {SA_MAX_RATIO}x and <= {SA_MAX_MS} ms -> "
                     f"{r['time_x']:.2f}x, {r['ms_per_frame']:.2f} ms: {'met' if ok else 'NOT met'}")
    return "\n".join(lines)
