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

Readers take no lock, so between a kill and the next writer a folder would be
half old, half new. Every reader (``satp query`` / :func:`satp.query.connect`,
``satp report``, ``satp assess``, the online predictor and ``satp replay``)
therefore calls :func:`settle` first: a journal that no live process holds is
replayed there, under the lock; a live writer's commit (a few renames) is
waited for; where neither is possible (no write access, a writer slower than
10 s) the reader refuses with one line (:class:`HalfCommitted`, exit code 2)
saying what to run. ``satp query`` also re-runs a query that an ingest commit
overlapped (:func:`consistent_read`, comparing :func:`generation` before and
after). ``resample`` and ``build-windows`` read under the lock and recover first.
Tested per fault point with real subprocesses in ``tests/data/test_ingest_commit.py``.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from functools import lru_cache
from pathlib import Path
from typing import Any

import polars as pl
import pyarrow as pa

from satp.contracts import schemas
from satp.faults import point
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


class HalfCommitted(OSError):
    """A data folder holds an ingest commit that is not finished and cannot be finished now (exit code 2)."""


def journals(data_dir: str | Path) -> list[Path]:
    """The commit journals in ``data_dir``: ingests whose commit began and has not ended."""
    d = Path(data_dir)
    return sorted(d.glob(".ingest-*.commit.json")) if d.is_dir() else []


def generation(data_dir: str | Path) -> tuple:
    """What changes at every ingest commit of ``data_dir``: its journals and the identity (inode, mtime) of
    the report and manifests the commit replaces last. Equal before and after a read: no commit ran
    in between, so the read saw one state."""
    d = Path(data_dir)
    files = [d / "ingest_report.json", *sorted(d.glob("ingest_*.manifest.json"))] if d.is_dir() else []
    stats = []
    for f in files:
        try:
            st = f.stat()
            stats.append((f.name, st.st_ino, st.st_mtime_ns))
        except FileNotFoundError:
            stats.append((f.name, None, None))
    return tuple(j.name for j in journals(d)), tuple(stats)


def settle(data_dir: str | Path, wait_s: float = 10.0) -> list[str]:
    """Make ``data_dir`` readable as one state before a reader (query, report, assess, replay) reads it.

    Nothing to do without a journal. A journal that no live process holds (its ingest was killed
    mid-commit: the tables are half old, half new) is finished here, under the folder's lock
    (:func:`recover`; the terminal says so). A journal of a live writer is its commit in progress (a few
    renames): waited for, at most ``wait_s`` seconds. Raises :class:`HalfCommitted` (one line: what
    to run) when the commit can be finished neither way (no write access, or the writer takes longer).
    Returns the datasets whose commit was finished here.
    """
    from satp.console import say
    from satp.locks import FolderBusy, folder_lock, holder_if_locked

    data_dir = Path(data_dir)
    deadline = time.monotonic() + wait_s
    while journals(data_dir):
        holder = holder_if_locked(data_dir)
        if holder is None:
            try:
                with folder_lock(data_dir, wait=False):
                    done = recover(data_dir)
            except FolderBusy:
                continue  # a writer took it a moment ago: wait for its commit as below
            except PermissionError as e:
                names = ", ".join(read_json(j).get("dataset", "?") for j in journals(data_dir))
                raise HalfCommitted(
                    f"{data_dir}: the ingest of {names} was killed in the middle of its commit, so its tables are "
                    "half old, half new, and this process may not finish it "
                    f"({e.strerror}); with write access, run `satp resample {data_dir}` (or any writer of "
                    "the folder), which finishes the commit first") from None
            if done:
                say(f"note: {data_dir}: finished the ingest commit of {', '.join(done)} that a killed process "
                    "left half done (the tables were half old, half new)")
            return done
        if time.monotonic() > deadline:
            raise HalfCommitted(f"{data_dir}: pid {holder.get('pid')} is committing an ingest (the tables are "
                                "changing); run the command again when it has finished")
        time.sleep(0.05)
    return []


def consistent_read(data_dir: str | Path | None, read, tries: int = 3):
    """``read()`` of a data folder that no ingest commit changed in the middle (settled first; retried when a
    commit ran meanwhile). ``data_dir`` None: just ``read()``."""
    if data_dir is None:
        return read()
    for _ in range(tries):
        settle(data_dir)
        before = generation(data_dir)
        out = read()
        if generation(data_dir) == before:
            return out
    raise HalfCommitted(f"{data_dir}: ingests kept committing while it was read ({tries} tries); run it again")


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
