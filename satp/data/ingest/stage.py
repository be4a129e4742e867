"""Staged output of one dataset's partitions, committed with its report at one point.

All partitions of an ingest are first written under a hidden staging folder
``DATA_DIR/.ingest-<dataset>.tmp-<hex>/`` (outside every table folder, so no
reader's glob sees it), together with the files that must change with them
(``ingest_report.json``, ``ingest_<dataset>.manifest.json``).
:meth:`Stage.commit` then writes the journal
``DATA_DIR/.ingest-<dataset>.commit.json`` (one atomic rename: **the commit
point**) naming the staging folder, the tables and the files, and replays it:
each table's ``<table>/dataset=<d>`` folder is swapped for the staged one by
directory renames (other datasets' partitions are untouched), then the files
replace theirs, then the journal is removed.

A kill -9 before the journal exists leaves the previous tables and report as
they were (the next run removes the stale staging folder); a kill -9 after it
leaves a journal that :func:`recover` replays to the end (every step of the
replay can be repeated), so the data folder is always either entirely the old
state or entirely the new one, tables and report together. ``recover`` runs
first in every writer of a data folder (ingest, resample, build-windows),
under the folder's lock (:mod:`satp.locks`). The crash tests kill the process
at each step through :func:`satp.faults.point` (``ingest.commit:<step>``).
"""

from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from satp.contracts import schemas
from satp.faults import point
from satp.io import read_json, write_json, write_parquet
from satp.contracts.tables import partition_path

TABLES = ("tracks", "vehicle_meta", "ped_meta", "traffic_lights", "recording_meta")


def to_arrow(df: pl.DataFrame, schema: pa.Schema) -> pa.Table:
    """``df`` as an Arrow table with exactly ``schema`` (no copy when the types already match)."""
    a = df.to_arrow()
    if [f.type for f in a.schema] == schema.types:
        return pa.Table.from_arrays(a.columns, schema=schema)
    return a.cast(schema)


def journal_path(data_dir: Path, dataset: str) -> Path:
    return Path(data_dir) / f".ingest-{dataset}.commit.json"


def clean_stale(data_dir: Path, prefix: str) -> int:
    """Remove staging / trash folders a killed run of ``prefix`` left in ``data_dir`` (after :func:`recover`)."""
    n = 0
    for p in data_dir.glob(f".{prefix}.tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        n += 1
    return n


def recover(data_dir: str | Path) -> list[str]:
    """Finish every ingest commit a killed process left half done (replay its journal), then remove the
    staging folders killed runs left; return the datasets whose commit was finished.

    Call it holding the data folder's lock (:func:`satp.data.lock.data_folder`), before reading or writing
    the tables: a staging folder without a journal then belongs to no live process.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        return []
    done = [_replay(data_dir, j) for j in sorted(data_dir.glob(".ingest-*.commit.json"))]
    for p in data_dir.glob(".ingest-*.tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return done


def _replay(data_dir: Path, jpath: Path) -> str:
    """Carry out a commit journal to the end; every step can be repeated after a crash."""
    j = read_json(jpath)
    ds, root = j["dataset"], data_dir / j["stage"]
    trash = root / "old"
    for table, has_new in j["tables"].items():
        dest = data_dir / table / f"dataset={ds}"
        new = root / table / f"dataset={ds}"
        if has_new and not new.exists():
            continue  # swapped in before the crash
        if dest.exists():  # the old partitions of this dataset
            trash.mkdir(parents=True, exist_ok=True)
            dest.rename(trash / f"{table}-{uuid.uuid4().hex[:8]}")
        if has_new:
            dest.parent.mkdir(parents=True, exist_ok=True)
            new.rename(dest)
        point(f"ingest.commit:table:{table}")
    for name in j["files"]:
        staged = root / "files" / name
        if staged.exists():
            os.replace(staged, data_dir / name)
        point(f"ingest.commit:file:{name}")
    jpath.unlink()
    point("ingest.commit:done")
    shutil.rmtree(root, ignore_errors=True)
    return ds


def write_partition(root: Path, dataset: str, table: str, record: str, df: pl.DataFrame,
                    metadata: dict[str, Any]) -> str:
    """Write one partition into the staging folder ``root``; return its path relative to ``root``.

    :meth:`Stage.write`, and a worker process of a parallel ingest (:mod:`satp.parallel`; the
    parent collects the returned paths in record order).
    """
    schema = schemas.load(table)
    arrow = to_arrow(df, schema.arrow_schema(exclude_partitions=True))
    path = partition_path(Path(root) / table, dataset=dataset, record=record)
    strings = [f.name for f in arrow.schema if pa.types.is_large_string(f.type) or pa.types.is_string(f.type)]
    write_parquet(arrow, path, metadata={"satp_table": table, **metadata}, use_dictionary=strings)
    return str(path.relative_to(root))


class Stage:
    """Collects partitions of one dataset, then commits them atomically per table."""

    def __init__(self, data_dir: str | Path, dataset: str, tables: tuple[str, ...] = TABLES):
        self.data_dir = Path(data_dir)
        self.dataset = dataset
        self.tables = tables
        self.prefix = f"ingest-{dataset}"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        recover(self.data_dir)  # a journal names a staging folder: replay it before cleaning those up
        clean_stale(self.data_dir, self.prefix)
        self.root = self.data_dir / f".{self.prefix}.tmp-{uuid.uuid4().hex[:8]}"
        self.written: list[str] = []

    def write(self, table: str, record: str, df: pl.DataFrame, metadata: dict[str, Any]) -> None:
        """Write one partition ``<table>/dataset=<d>/record=<r>/part-0.parquet`` into the stage."""
        self.written.append(write_partition(self.root, self.dataset, table, record, df, metadata))

    def commit(self, files: dict[str, Any] | None = None) -> None:
        """Make the staged tables and ``files`` (name in DATA_DIR -> JSON object) current, at one point.

        Writes the files into the stage, then the journal (the commit point),
        then replays it (:func:`_replay`). Raises only before the journal
        exists (nothing changed) or during the replay (the journal stays; the
        next :func:`recover` finishes it).
        """
        files = files or {}
        for name, obj in files.items():
            write_json(self.root / "files" / name, obj)
        point("ingest.commit:staged")
        tables = {t: (self.root / t / f"dataset={self.dataset}").exists() for t in self.tables}
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(journal_path(self.data_dir, self.dataset),
                   {"version": 1, "dataset": self.dataset, "stage": self.root.name, "tables": tables,
                    "files": sorted(files)})
        point("ingest.commit:journal")
        _replay(self.data_dir, journal_path(self.data_dir, self.dataset))

    def abort(self) -> None:
        """Drop the stage, unless it is committed (its journal exists: :func:`recover` finishes it)."""
        j = journal_path(self.data_dir, self.dataset)
        if j.exists() and read_json(j).get("stage") == self.root.name:
            return
        shutil.rmtree(self.root, ignore_errors=True)
