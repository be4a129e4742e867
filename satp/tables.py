"""Reading the hive-partitioned Parquet tables that stages write."""

from __future__ import annotations

from pathlib import Path

import polars as pl


def scan(folder: str | Path) -> pl.LazyFrame:
    """Lazily scan ``folder/**/*.parquet`` with hive partition columns as strings."""
    folder = Path(folder)
    files = sorted(folder.glob("**/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{folder}: no parquet files")
    parts = [seg.split("=", 1)[0] for seg in files[0].relative_to(folder).parts[:-1] if "=" in seg]
    return pl.scan_parquet(
        folder / "**/*.parquet",
        hive_partitioning=True,
        hive_schema={p: pl.String for p in parts},
        try_parse_hive_dates=False,
    )


def partition_path(folder: str | Path, **parts: str) -> Path:
    """``folder/k1=v1/k2=v2/part-0.parquet`` for the given partition values (in order)."""
    p = Path(folder)
    for k, v in parts.items():
        p = p / f"{k}={v}"
    return p / "part-0.parquet"
