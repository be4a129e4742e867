"""Staged output of one dataset's partitions, committed with its report at one point.

All partitions of an ingest are first written under a hidden staging folder
``DATA_DIR/.ingest-<dataset>.tmp-<hex>/`` (outside every table folder, so no
reader's glob sees it), together with the files that must change with them
(``ingest_report.json``, ``ingest_<dataset>.manifest.json``).
:meth:`Stage.commit` then commits it through :class:`satp.commit.Commit` (the one
mechanism every multi-file commit uses): the journal
``DATA_DIR/.ingest-<dataset>.commit.json`` (one atomic rename: **the commit
point**) names the staging folder, the tables and the files, and is replayed:
each table's ``<table>/dataset=<d>`` folder is exchanged with the staged one
(:func:`satp.io.swap_folder`: never missing; other datasets' partitions are
untouched), then the files replace theirs, then the journal is removed.

A kill -9 before the journal exists leaves the previous tables and report as
they were (the next run removes the stale staging folder); a kill -9 after it
leaves a journal that :func:`recover` replays to the end (every step of the
replay can be repeated), so the data folder is always either entirely the old
state or entirely the new one, tables and report together. ``recover`` runs
first in every writer of a data folder (ingest, resample, build-windows),
under the folder's lock (:mod:`satp.locks`). The crash tests kill the process
at each step through :func:`satp.faults.point` (``ingest.commit:<step>``).

Readers take no lock, so between a kill and the next writer a folder would be
half old, half new. Every reader (``satp query`` / :func:`satp.query.connect`,
``satp report``, ``satp assess``, the online predictor and ``satp replay``)
therefore calls :func:`settle` (:func:`satp.commit.settle`) first: a journal that no live process holds is
replayed there, under the lock; a live writer's commit (a few renames) is
waited for; where neither is possible (no write access, a writer slower than
10 s) the reader refuses with one line (:class:`HalfCommitted`, exit code 2)
saying what to run. ``satp query`` also re-runs a query that an ingest commit
overlapped (:func:`consistent_read`, comparing :func:`generation` before and
after). ``resample`` and ``build-windows`` read under the lock and recover first.
Tested per fault point with real subprocesses in ``tests/data/test_ingest_commit.py``.
"""

from __future__ import annotations

import shutil
import uuid
from functools import lru_cache
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from satp.commit import Commit, HalfCommitted, consistent_read, generation, journals  # noqa: F401 (re-exported)
from satp.commit import journal_path as commit_journal
from satp.commit import recover as commit_recover
from satp.commit import settle as commit_settle
from satp.contracts import schemas
from satp.io import read_json, write_json, write_parquet
from satp.contracts.tables import partition_path

TABLES = ("tracks", "vehicle_meta", "ped_meta", "traffic_lights", "recording_meta")
#: Parquet codec of the ingested partitions: LZ4 (LZ4_RAW; polars, pyarrow and DuckDB read it) costs about
#: two thirds of zstd's CPU when writing (the 68 INTERACTION recordings: 33 MB instead of 25 MB)
COMPRESSION = "lz4"


def to_arrow(df: pl.DataFrame, schema: pa.Schema) -> pa.Table:
    """``df`` as an Arrow table with exactly ``schema`` (no copy when the types already match)."""
    a = df.to_arrow()
    if [f.type for f in a.schema] == schema.types:
        return pa.Table.from_arrays(a.columns, schema=schema)
    return a.cast(schema)


@lru_cache(maxsize=None)
def _arrow_schema(table: str) -> pa.Schema:
    """The Arrow schema of ``table``'s partitions (its non-partition columns; built once per table)."""
    return schemas.load(table).arrow_schema(exclude_partitions=True)


def journal_path(data_dir: Path, dataset: str) -> Path:
    return commit_journal(data_dir, f"ingest-{dataset}")


def clean_stale(data_dir: Path, prefix: str) -> int:
    """Remove staging / trash folders a killed run of ``prefix`` left in ``data_dir`` (after :func:`recover`)."""
    n = 0
    for p in data_dir.glob(f".{prefix}.tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        n += 1
    return n


def recover(data_dir: str | Path) -> list[str]:
    """Finish every commit a killed process left half done in ``data_dir`` (:func:`satp.commit.recover`),
    then remove the staging folders killed ingests left; return the datasets whose commit was finished.

    Call it holding the data folder's lock (:func:`satp.data.lock.data_folder`), before reading or writing
    the tables: an ingest staging folder without a journal then belongs to no live process.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        return []
    done = [n.removeprefix("ingest-") for n in commit_recover(data_dir)]
    for p in data_dir.glob(".ingest-*.tmp-*"):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
    return done


def settle(data_dir: str | Path, wait_s: float = 10.0) -> list[str]:
    """:func:`satp.commit.settle` of a data folder (the readers' rule: module docstring); the datasets whose
    ingest commit was finished here."""
    return [n.removeprefix("ingest-") for n in commit_settle(data_dir, wait_s)]


def write_partition(root: Path, dataset: str, table: str, record: str, df: pl.DataFrame,
                    metadata: dict[str, Any]) -> str:
    """Write one partition into the staging folder ``root``; return its path relative to ``root``.

    :meth:`Stage.write`, and a worker process of a parallel ingest (:mod:`satp.parallel`; the
    parent collects the returned paths in record order).
    """
    arrow = to_arrow(df, _arrow_schema(table))
    path = partition_path(Path(root) / table, dataset=dataset, record=record)
    strings = [f.name for f in arrow.schema if pa.types.is_large_string(f.type) or pa.types.is_string(f.type)]
    write_parquet(arrow, path, metadata={"satp_table": table, **metadata}, use_dictionary=strings,
                  compression=COMPRESSION)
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

    def write(self, table: str, record: str, df: pl.DataFrame, metadata: dict[str, Any]) -> str:
        """Write one partition ``<table>/dataset=<d>/record=<r>/part-0.parquet`` into the stage; its path
        relative to the stage is appended to ``written`` and returned."""
        path = write_partition(self.root, self.dataset, table, record, df, metadata)
        self.written.append(path)
        return path

    def commit(self, files: dict[str, Any] | None = None) -> None:
        """Make the staged tables and ``files`` (name in DATA_DIR -> JSON object) current, at one point.

        A :class:`satp.commit.Commit` over the staging folder: a table this ingest has replaces its
        ``<table>/dataset=<d>`` folder, one it lacks removes it, then the files replace theirs. Raises
        only before the journal exists (nothing changed) or during the replay (the journal stays; the
        next :func:`recover` finishes it).
        """
        c = Commit(self.data_dir, self.prefix, stage="ingest", of=self.dataset, hint="satp resample {folder}",
                   root=self.root)
        for t in self.tables:
            rel = f"{t}/dataset={self.dataset}"
            c.entries[rel] = {"path": rel, "new": (self.root / rel).exists(), "label": f"table:{t}"}
        for name, obj in (files or {}).items():
            write_json(c.path(name), obj)
        c.commit()

    def abort(self) -> None:
        """Drop the stage, unless it is committed (its journal exists: :func:`recover` finishes it)."""
        j = journal_path(self.data_dir, self.dataset)
        if j.exists() and read_json(j).get("root", read_json(j).get("stage")) == self.root.name:
            return
        shutil.rmtree(self.root, ignore_errors=True)
