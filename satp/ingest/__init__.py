"""Ingest raw SinD / INTERACTION CSVs into the canonical hive-partitioned tables.

``ingest_sind(raw_dir, data_dir)`` and ``ingest_interaction(raw_dir, data_dir)``
write ``DATA_DIR/<table>/dataset=<d>/record=<r>/part-0.parquet`` for the tables
tracks, vehicle_meta, ped_meta, traffic_lights and recording_meta (schemas in
``schemas/``), merge this dataset's entries into ``DATA_DIR/ingest_report.json``
and write ``DATA_DIR/ingest_<dataset>.manifest.json``. Each run replaces the
dataset's partitions as a whole (records no longer in RAW_DIR disappear) and
leaves the other dataset's alone; the swap is atomic per table
(:mod:`satp.ingest.stage`). Same input -> byte-identical Parquet. Bad-input
policy: :mod:`satp.ingest.base`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import polars as pl

from satp import schemas
from satp.console import progress, say
from satp.ingest.base import Adapter, IngestError, RawRecord
from satp.ingest.interaction import InteractionAdapter
from satp.ingest.report import REPORT_NAME, FileReport, merge_report
from satp.ingest.sind import SindAdapter
from satp.ingest.stage import TABLES, Stage
from satp.io import code_version, file_hash, make_manifest, manifest_matches, write_json

__all__ = ["IngestError", "ingest_sind", "ingest_interaction", "run_ingest", "SindAdapter", "InteractionAdapter"]

def ingest_sind(raw_dir: str | Path, data_dir: str | Path, force: bool = False) -> dict:
    """Ingest a SinD download (city/record folders, or one record folder) into ``data_dir``.

    Returns a summary dict (records, rows_read/written/rejected/repaired,
    report path, skipped). Raises :class:`IngestError` on unrecoverable input.
    """
    return run_ingest(SindAdapter(), raw_dir, data_dir, force)


def ingest_interaction(raw_dir: str | Path, data_dir: str | Path, force: bool = False) -> dict:
    """Ingest INTERACTION ``recorded_trackfiles`` (or one scenario folder) into ``data_dir``."""
    return run_ingest(InteractionAdapter(), raw_dir, data_dir, force)


def _manifest_path(data_dir: Path, dataset: str) -> Path:
    return data_dir / f"ingest_{dataset}.manifest.json"


def _rel(path: Path, raw_dir: Path) -> str:
    return path.relative_to(raw_dir).as_posix() if path != raw_dir else path.name


def run_ingest(adapter: Adapter, raw_dir: str | Path, data_dir: str | Path, force: bool = False) -> dict:
    """Discover, read, check and write every record of ``raw_dir`` with ``adapter``.

    Skips the work (``skipped: True``) when the manifest (input SHA-256s,
    schema versions, code version) matches and every partition exists.
    """
    raw_dir, data_dir = Path(raw_dir).resolve(), Path(data_dir)
    records = adapter.discover(raw_dir)
    for h in hidden_folders(raw_dir) if raw_dir.is_dir() else []:
        say(f"note: skipped hidden folder {h}")
    paths = [f.path for r in records for f in r.files]
    params = {"dataset": adapter.dataset, "schemas": {t: schemas.load(t).version for t in TABLES}}
    mpath = _manifest_path(data_dir, adapter.dataset)
    with ThreadPoolExecutor(1) as pool:
        hashes = {p: pool.submit(file_hash, p) for p in paths}
        if not force and mpath.exists():
            manifest = make_manifest("ingest", {_rel(p, raw_dir): h.result() for p, h in hashes.items()}, params)
            old = manifest_matches(mpath, manifest) and _outputs_exist(data_dir, mpath)
            if old and (data_dir / REPORT_NAME).exists():
                return {**_summary(adapter.dataset, data_dir), "skipped": True}
        stage = Stage(data_dir, adapter.dataset)
        try:
            reports, rec_info = _ingest_records(adapter, records, raw_dir, hashes, stage)
            stage.commit()
        except BaseException:
            stage.abort()
            raise
        inputs = {_rel(p, raw_dir): h.result() for p, h in hashes.items()}
    merge_report(data_dir, adapter.dataset, reports, rec_info)
    manifest = make_manifest("ingest", inputs, params)
    manifest["outputs"] = stage.written
    write_json(mpath, manifest)
    return {**_summary(adapter.dataset, data_dir), "skipped": False}


def _ingest_records(adapter, records: list[RawRecord], raw_dir: Path, hashes: dict, stage: Stage):
    reports: list[FileReport] = []
    rec_info: dict[str, dict] = {}
    for rec in progress(records, desc=f"ingest {adapter.dataset}", unit="record", disable=len(records) < 2):
        parts: dict[str, list[pl.DataFrame]] = {}
        sources: dict[str, list[dict]] = {}
        for f in rec.files:
            rep = FileReport(adapter.dataset, rec.record, f.kind, _rel(f.path, raw_dir))
            for table, df in adapter.read(rec, f, rep):
                parts.setdefault(table, []).append(df)
                sources.setdefault(table, []).append(rep)
            reports.append(rep)
        for table, dfs in parts.items():
            df = pl.concat(dfs) if len(dfs) > 1 else dfs[0]  # e.g. SinD vehicles, then pedestrians
            for r in sources[table]:
                r.sha256 = hashes[raw_dir / r.path].result()
            meta = {"sources": [{"path": r.path, "sha256": r.sha256} for r in sources[table]],
                    "satp_version": code_version(), "location": rec.location}
            stage.write(table, rec.record, df, meta)
        _tell(adapter.dataset, rec, sorted(parts))
        rec_info[rec.record] = {"location": rec.location, "files": [_rel(f.path, raw_dir) for f in rec.files],
                                "missing": rec.missing, "ignored_files": rec.ignored,
                                "tables": sorted(parts)}
    return reports, rec_info


def _tell(dataset: str, rec: RawRecord, tables: list[str]) -> None:
    """Say on the terminal what a record lacks (the report has it too)."""
    if "tracks" not in tables:
        say(f"warning: {dataset} record {rec.record}: no tracks written (tables: {', '.join(tables) or 'none'}); "
            f"missing: {', '.join(rec.missing) or 'nothing'}")
    elif rec.missing:
        say(f"note: {dataset} record {rec.record}: missing {', '.join(rec.missing)}; ingested {', '.join(tables)}")


def hidden_folders(raw_dir: Path) -> list[Path]:
    """Hidden folders (name starting with '.') under ``raw_dir`` that discovery skips, outermost only."""
    found = sorted(p for p in raw_dir.rglob(".*") if p.is_dir())
    return [p for p in found if not any(q in p.parents for q in found)]


def _outputs_exist(data_dir: Path, mpath: Path) -> bool:
    from satp.io import read_json

    return all((data_dir / p).exists() for p in read_json(mpath).get("outputs", []))


def _summary(dataset: str, data_dir: Path) -> dict:
    from satp.io import read_json

    rep = read_json(data_dir / REPORT_NAME)
    tot = rep["totals"].get(dataset, {})
    n_rec = sum(1 for v in rep["records"].values() if v["dataset"] == dataset)
    return {"dataset": dataset, "records": n_rec, **tot, "report": str(data_dir / REPORT_NAME)}
