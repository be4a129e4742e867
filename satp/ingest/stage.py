"""Staged, atomic output of one dataset's partitions.

All partitions of an ingest are first written under a hidden staging folder
``DATA_DIR/.ingest-<dataset>.tmp-<hex>/`` (outside every table folder, so no
reader's glob sees it). :meth:`Stage.commit` then swaps each table's
``<table>/dataset=<d>`` folder in by directory renames; other datasets'
partitions are untouched. A kill -9 before the commit leaves the previous
tables as they were; the next run removes the stale staging folder.
"""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from satp import schemas
from satp.io import write_parquet
from satp.tables import partition_path

TABLES = ("tracks", "vehicle_meta", "ped_meta", "traffic_lights", "recording_meta")


def to_arrow(df: pl.DataFrame, schema: pa.Schema) -> pa.Table:
    """``df`` as an Arrow table with exactly ``schema`` (no copy when the types already match)."""
    a = df.to_arrow()
    if [f.type for f in a.schema] == schema.types:
        return pa.Table.from_arrays(a.columns, schema=schema)
    return a.cast(schema)


def clean_stale(data_dir: Path, prefix: str) -> int:
    """Remove staging / trash folders a killed run of ``prefix`` left in ``data_dir``."""
    n = 0
    for p in data_dir.glob(f".{prefix}.tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        n += 1
    return n


class Stage:
    """Collects partitions of one dataset, then commits them atomically per table."""

    def __init__(self, data_dir: str | Path, dataset: str, tables: tuple[str, ...] = TABLES):
        self.data_dir = Path(data_dir)
        self.dataset = dataset
        self.tables = tables
        self.prefix = f"ingest-{dataset}"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        clean_stale(self.data_dir, self.prefix)
        self.root = self.data_dir / f".{self.prefix}.tmp-{uuid.uuid4().hex[:8]}"
        self.written: list[str] = []

    def write(self, table: str, record: str, df: pl.DataFrame, metadata: dict[str, Any]) -> None:
        """Write one partition ``<table>/dataset=<d>/record=<r>/part-0.parquet`` into the stage."""
        schema = schemas.load(table)
        arrow = to_arrow(df, schema.arrow_schema(exclude_partitions=True))
        path = partition_path(self.root / table, dataset=self.dataset, record=record)
        strings = [f.name for f in arrow.schema if pa.types.is_large_string(f.type) or pa.types.is_string(f.type)]
        write_parquet(arrow, path, metadata={"satp_table": table, **metadata}, use_dictionary=strings)
        self.written.append(str(path.relative_to(self.root)))

    def commit(self) -> None:
        """Swap every table's ``dataset=<d>`` folder for the staged one; drop the stage."""
        trash = self.data_dir / f".{self.prefix}.tmp-old-{uuid.uuid4().hex[:8]}"
        trash.mkdir()
        for table in self.tables:
            dest = self.data_dir / table / f"dataset={self.dataset}"
            new = self.root / table / f"dataset={self.dataset}"
            if dest.exists():
                dest.rename(trash / table)
            if new.exists():
                dest.parent.mkdir(parents=True, exist_ok=True)
                new.rename(dest)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.root, ignore_errors=True)

    def abort(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
