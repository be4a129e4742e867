"""Ingest raw SinD / INTERACTION CSVs into the canonical hive-partitioned tables.

``ingest_sind(raw_dir, data_dir)`` and ``ingest_interaction(raw_dir, data_dir)``
write ``DATA_DIR/<table>/dataset=<d>/record=<r>/part-0.parquet`` for the tables
tracks, vehicle_meta, ped_meta, traffic_lights and recording_meta (schemas in
``schemas/``), merge this dataset's entries into ``DATA_DIR/ingest_report.json``
and write ``DATA_DIR/ingest_<dataset>.manifest.json``. Each run replaces the
dataset's partitions as a whole (records no longer in RAW_DIR disappear) and
leaves the other dataset's alone. The tables, the report and the manifest of
a dataset change together at one commit point (a journal replayed to the end
after a kill, :mod:`satp.data.ingest.stage`), and one process at a time writes a
data folder (its lock, :mod:`satp.locks`: a second ingest into the same folder
waits with ``wait=True`` / ``--wait`` or fails at once, exit code 2). Same
input -> byte-identical Parquet. Bad-input policy: :mod:`satp.data.ingest.base`.

A record one of whose files raises :class:`IngestError` (a missing required
column, an unparseable file) is skipped: nothing of it is written, the report
says why (``records.<d>/<r>.skipped`` / ``error``, its files' rows under
``record_skipped``), the terminal says it, and the other records are ingested.
With ``strict=True`` the first such error stops the ingest instead; it also
stops when no record at all could be ingested. Either way nothing is
committed on an error.

``backend`` / ``workers`` (default ``"local"``, 1: the records in this
process, ``READ_AHEAD`` (2) at a time in threads, with the output of one after
the other) read the records in worker processes instead
(:func:`satp.parallel.map_records`: a local process pool, Dask or Ray), one
task per record writing that record's partitions into the staging folder; the
parent holds the lock, merges the report in record order and commits once, so
the tables, report and manifest are byte-identical to a serial ingest.
"""

from __future__ import annotations

import itertools
import os
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import polars as pl

from satp.contracts import schemas
from satp.console import progress, say
from satp.data.ingest.base import Adapter, IngestError, RawRecord
from satp.data.ingest.interaction import InteractionAdapter
from satp.data.ingest.report import REPORT_NAME, FileReport, merged_report
from satp.data.ingest.sind import SindAdapter
from satp.data.ingest.stage import TABLES, Stage
from satp.data.ingest.stage import write_partition
from satp.io import code_version, file_hash, make_manifest, manifest_matches
from satp.data.lock import data_folder
from satp.parallel import check_backend, is_serial, map_records

__all__ = ["IngestError", "ingest_sind", "ingest_interaction", "run_ingest", "SindAdapter", "InteractionAdapter"]

def ingest_sind(raw_dir: str | Path, data_dir: str | Path, force: bool = False, strict: bool = False,
                wait: bool | float = False, backend: str = "local", workers: int = 1) -> dict:
    """Ingest a SinD download (city/record folders, or one record folder) into ``data_dir``.

    Returns a summary dict (records, rows_read/written/rejected/repaired,
    records_skipped, report path, skipped). Raises :class:`IngestError` on
    unrecoverable input: always when no record can be ingested; for any
    unusable record when ``strict`` (otherwise that record is skipped and
    reported). ``wait``: when another process is writing ``data_dir``, wait
    for it (True, or at most that many seconds) instead of raising
    :class:`satp.locks.FolderBusy` at once. ``backend`` / ``workers``: read the records in
    worker processes (:mod:`satp.parallel`; same output).
    """
    return run_ingest(SindAdapter(), raw_dir, data_dir, force, strict, wait, backend, workers)


def ingest_interaction(raw_dir: str | Path, data_dir: str | Path, force: bool = False, strict: bool = False,
                       wait: bool | float = False, backend: str = "local", workers: int = 1) -> dict:
    """Ingest INTERACTION ``recorded_trackfiles`` (or one scenario folder) into ``data_dir``.

    ``strict``: stop at the first unusable record (scenario file number)
    instead of skipping it; see :func:`ingest_sind` for the summary, ``wait``, ``backend`` and ``workers``.
    """
    return run_ingest(InteractionAdapter(), raw_dir, data_dir, force, strict, wait, backend, workers)


def _manifest_path(data_dir: Path, dataset: str) -> Path:
    return data_dir / f"ingest_{dataset}.manifest.json"


def _rel(path: Path, raw_dir: Path) -> str:
    return path.relative_to(raw_dir).as_posix() if path != raw_dir else path.name


def run_ingest(adapter: Adapter, raw_dir: str | Path, data_dir: str | Path, force: bool = False,
               strict: bool = False, wait: bool | float = False, backend: str = "local", workers: int = 1) -> dict:
    """Discover, read, check and write every record of ``raw_dir`` with ``adapter``.

    Skips the work (``skipped: True``) when the manifest (input SHA-256s,
    schema versions, code version) matches and every partition exists (not
    when ``strict`` and the last run skipped a record: then it re-runs, and
    stops at that record). Holds ``data_dir``'s lock throughout (``wait``:
    see :func:`ingest_sind`) and first finishes a commit a killed run left. ``backend`` /
    ``workers``: see :func:`satp.parallel.map_records` (``"local"``, 1: in this process).
    """
    check_backend(backend, workers)
    raw_dir, data_dir = Path(raw_dir).resolve(), Path(data_dir)
    records = adapter.discover(raw_dir)  # a bad RAW_DIR fails before DATA_DIR is touched
    with data_folder(data_dir, wait=wait):
        return _run_ingest(adapter, records, raw_dir, data_dir, force, strict, backend, workers)


def _run_ingest(adapter: Adapter, records: list[RawRecord], raw_dir: Path, data_dir: Path, force: bool,
                strict: bool, backend: str = "local", workers: int = 1) -> dict:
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
                summary = _summary(adapter.dataset, data_dir)
                if not (strict and summary["records_skipped"]):
                    for r in summary["records_skipped"]:
                        say(f"note: {adapter.dataset} record {r} was skipped (unchanged input; see {REPORT_NAME})")
                    return {**summary, "skipped": True}
        stage = Stage(data_dir, adapter.dataset)
        try:
            if is_serial(backend, workers):
                reports, rec_info = _ingest_records(adapter, records, raw_dir, hashes, stage, strict)
            else:
                for h in hashes.values():  # the workers hash their own records' files
                    h.cancel()
                reports, rec_info, hashes = _ingest_parallel(adapter, records, raw_dir, stage, strict, backend,
                                                             workers)
            inputs = {_rel(p, raw_dir): h.result() for p, h in hashes.items()}
            manifest = make_manifest("ingest", inputs, params)
            manifest["outputs"] = stage.written
            # tables, report and manifest become current together (one commit point)
            stage.commit({REPORT_NAME: merged_report(data_dir, adapter.dataset, reports, rec_info),
                          mpath.name: manifest})
        except BaseException:
            stage.abort()
            raise
    return {**_summary(adapter.dataset, data_dir), "skipped": False}


def _read_record(adapter, rec: RawRecord, raw_dir: Path, strict: bool):
    """Read every file of ``rec``: (file reports, table -> frames, table -> reports, error or None).

    On an :class:`IngestError` (re-raised when ``strict``) the record is
    unusable: the files read so far and the failing one are marked skipped,
    the rest are listed unread.
    """
    reps: list[FileReport] = []
    parts: dict[str, list[pl.DataFrame]] = {}
    sources: dict[str, list[FileReport]] = {}
    for i, f in enumerate(rec.files):
        rep = FileReport(adapter.dataset, rec.record, f.kind, _rel(f.path, raw_dir))
        reps.append(rep)
        try:
            try:
                for table, df in adapter.read(rec, f, rep):
                    parts.setdefault(table, []).append(df)
                    sources.setdefault(table, []).append(rep)
            except OSError as e:  # unreadable, a link loop, ...: fatal (exit 2), naming the whole path
                raise _named(e, f.path) from e
        except IngestError as e:
            if strict:
                raise
            rep.rows_read = 0  # the file could not be read through
            for r in reps:
                r.skip(str(e) if r is rep else None)
            for g in rec.files[i + 1:]:
                other = FileReport(adapter.dataset, rec.record, g.kind, _rel(g.path, raw_dir))
                other.skip(f"not read: record skipped because of {rep.path}")
                reps.append(other)
            return reps, {}, {}, e
    return reps, parts, sources, None


def _named(e: OSError, path: Path) -> OSError:
    """``e`` naming ``path`` in full (polars gives no errno and cuts long paths: "... (os error 13): ...ab.csv")."""
    if e.filename is not None and e.errno is not None:
        return e
    code = e.errno
    if code is None and (m := re.search(r"os error (\d+)", str(e))):
        code = int(m.group(1))
    if code is None:
        return OSError(f"{path}: {e}")
    return OSError(code, os.strerror(code), str(path))


def _ingest_record(adapter, rec: RawRecord, raw_dir: Path, hashes: dict, write, strict: bool, version: str):
    """Read, check and ``write(table, record, df, meta)`` one record: (file reports, record info, error or None)."""
    reps, parts, sources, err = _read_record(adapter, rec, raw_dir, strict)
    if err is not None:
        for r in reps:
            r.sha256 = hashes[raw_dir / r.path].result()
        info = {"location": rec.location, "files": [_rel(f.path, raw_dir) for f in rec.files],
                "missing": rec.missing, "ignored_files": rec.ignored, "tables": [],
                "skipped": True, "error": str(err)}
        return reps, info, err
    for table, dfs in parts.items():
        df = pl.concat(dfs) if len(dfs) > 1 else dfs[0]  # e.g. SinD vehicles, then pedestrians
        for r in sources[table]:
            r.sha256 = hashes[raw_dir / r.path].result()
        meta = {"sources": [{"path": r.path, "sha256": r.sha256} for r in sources[table]],
                "satp_version": version, "location": rec.location}
        write(table, rec.record, df, meta)
    info = {"location": rec.location, "files": [_rel(f.path, raw_dir) for f in rec.files],
            "missing": rec.missing, "ignored_files": rec.ignored, "tables": sorted(parts)}
    return reps, info, None


#: records read, checked and written at once by a serial ingest (threads: polars and pyarrow work outside the
#: GIL, so while one record's partitions are written the next one is read); the output is the same
READ_AHEAD = 2


def _ingest_records(adapter, records: list[RawRecord], raw_dir: Path, hashes: dict, stage: Stage, strict: bool = False):
    """Every record through :func:`_ingest_record` into ``stage``, ``READ_AHEAD`` at a time in threads; the
    results (and ``stage.written``) in record order, so the output is that of one record after the other.
    An error (strict, or fatal) is raised at its record, after the records before it; later ones are
    cancelled."""
    version = code_version()

    def one(rec: RawRecord):
        written: list[str] = []
        res = _ingest_record(adapter, rec, raw_dir, hashes, lambda *a: written.append(stage.write(*a)), strict,
                             version)
        return res, written

    results, written = [], []
    with ThreadPoolExecutor(READ_AHEAD) as pool:
        todo = iter(records)
        futures = [pool.submit(one, rec) for rec in itertools.islice(todo, READ_AHEAD)]
        try:
            for rec in progress(records, desc=f"ingest {adapter.dataset}", unit="record", disable=len(records) < 2):
                res, paths = futures.pop(0).result()
                futures += [pool.submit(one, nxt) for nxt in itertools.islice(todo, 1)]
                results.append(res)
                written.extend(paths)
                if res[2] is None:
                    _tell(adapter.dataset, rec, res[1]["tables"])
        except BaseException:
            for f in futures:
                f.cancel()
            raise
    stage.written[:] = written  # record order (the threads append as they finish)
    _tell_missing(adapter.dataset, records, results)
    return _merge_records(adapter, records, results)


class _Hashed:
    """A file hash computed in a worker, with the ``result()`` of the parent's hash futures."""

    def __init__(self, value: str):
        self.value = value

    def result(self) -> str:
        return self.value


def _ingest_task(task):
    """One record in a worker process: its partitions go into the staging folder ``root``."""
    adapter, rec, raw_dir, root, strict, version = task
    hashes = {f.path: _Hashed(file_hash(f.path)) for f in rec.files}
    written: list[str] = []

    def write(table, record, df, meta):
        written.append(write_partition(root, adapter.dataset, table, record, df, meta))

    reps, info, err = _ingest_record(adapter, rec, raw_dir, hashes, write, strict, version)
    return reps, info, err, written, {p: h.value for p, h in hashes.items()}


def _ingest_parallel(adapter, records: list[RawRecord], raw_dir: Path, stage: Stage, strict: bool, backend: str,
                     workers: int):
    """:func:`_ingest_records` with one task per record (:func:`satp.parallel.map_records`).

    Returns (file reports, record infos, path -> hash); the staged partitions are listed in
    ``stage.written`` in record order, as a serial ingest lists them.
    """
    version = code_version()  # the parent's: a source edited during the run must not split the partitions
    tasks = [(adapter, rec, raw_dir, stage.root, strict, version) for rec in records]
    out = map_records(_ingest_task, tasks, backend=backend, workers=workers)
    hashes: dict = {}
    for rec, (_, info, err, written, h) in zip(records, out):
        stage.written.extend(written)
        hashes.update({p: _Hashed(v) for p, v in h.items()})
        if err is None:
            _tell(adapter.dataset, rec, info["tables"])
    hashes = {f.path: hashes[f.path] for r in records for f in r.files}  # the order of the serial manifest
    _tell_missing(adapter.dataset, records, [o[:3] for o in out])
    reports, rec_info = _merge_records(adapter, records, [o[:3] for o in out])
    return reports, rec_info, hashes


def _merge_records(adapter, records: list[RawRecord], results):
    """File reports and record infos of ``results`` (one (reps, info, err) per record, in order)."""
    reports: list[FileReport] = []
    rec_info: dict[str, dict] = {}
    errors: list[IngestError] = []
    for rec, (reps, info, err) in zip(records, results):
        reports.extend(reps)
        rec_info[rec.record] = info
        if err is not None:
            errors.append(err)
    if errors and len(errors) == len(records):  # nothing usable: a fatal error (exit code 2), nothing committed
        raise errors[0] if len(errors) == 1 else IngestError(
            f"no {adapter.dataset} record could be ingested ({len(errors)} records); first: {errors[0]}")
    _tell_files(reports)
    for r, info in rec_info.items():
        if info.get("skipped"):
            say(f"warning: {adapter.dataset} record {r} skipped (nothing written; --strict stops instead): "
                f"{info['error']}")
    return reports, rec_info


#: a file's inferred time step this far (relative) from the nominal one is said on the terminal
STEP_NOTE = 0.005
#: a file with more than this fraction of its rows rejected is said on the terminal
REJECT_NOTE = 0.01


def _tell_files(reports: list[FileReport]) -> None:
    """One line per file whose time step is > 0.5 % off the nominal one, one per file with > 1 % of its rows
    rejected (reasons and counts; a skipped record's files are said by the skip warning)."""
    for r in reports:
        if r.step_ms is not None and r.nominal_step_ms and abs(r.step_ms / r.nominal_step_ms - 1) > STEP_NOTE:
            say(f"note: {r.dataset}/{r.path}: time step {r.step_ms:.4f} ms from its timestamps, nominal "
                f"{r.nominal_step_ms:.4f} ms ({100 * (r.step_ms / r.nominal_step_ms - 1):+.2f} %); rows are "
                "checked against the file's own step")
        if r.rows_read and r.rows_rejected > REJECT_NOTE * r.rows_read and r.error is None \
                and "record_skipped" not in r.reasons:
            why = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items(), key=lambda kv: -kv[1])
                            if k in _rejections(r))
            say(f"warning: {r.dataset}/{r.path}: {r.rows_rejected} of {r.rows_read} rows rejected "
                f"({100 * r.rows_rejected / r.rows_read:.1f} %): {why} (see {REPORT_NAME})")


def _rejections(r: FileReport) -> set[str]:
    """The reasons of ``r`` that are rejections (the others are repairs): the ones whose counts sum to
    ``rows_rejected`` (rejections are named by the policy of :mod:`satp.data.ingest.base`)."""
    return {k for k in r.reasons if k in REJECTS or k.startswith(("out_of_bounds_", "duplicate_"))}


#: rejection reasons (every other reason of a file report is a repair)
REJECTS = {"truncated_last_line", "too_few_fields", "blank_line", "missing_track_id", "invalid_frame",
           "invalid_timestamp", "invalid_xy", "timestamp_frame_mismatch", "timestamp_not_monotonic",
           "invalid_raw_frame", "record_skipped"}


def _worst(files: dict[str, dict]) -> dict | None:
    """The file with the largest rejected fraction of its rows (None when nothing was rejected)."""
    bad = [(f["rows_rejected"] / f["rows_read"], k, f) for k, f in files.items() if f["rows_read"] and f["rows_rejected"]]
    if not bad:
        return None
    frac, key, f = max(bad, key=lambda b: (b[0], b[2]["rows_rejected"], b[1]))
    return {"file": key, "rows_rejected": f["rows_rejected"], "rows_read": f["rows_read"],
            "fraction": round(frac, 6), "reasons": {k: v for k, v in f["reasons"].items() if k in REJECTS
                                                     or k.startswith(("out_of_bounds_", "duplicate_"))}}


def _tell(dataset: str, rec: RawRecord, tables: list[str]) -> None:
    """Warn on the terminal about a record that yields no tracks (the report has it too)."""
    if "tracks" not in tables:
        say(f"warning: {dataset} record {rec.record}: no tracks written (tables: {', '.join(tables) or 'none'}); "
            f"missing: {', '.join(rec.missing) or 'nothing'}")


def _tell_missing(dataset: str, records: list[RawRecord], results) -> None:
    """Say what the ingested records (with tracks) lack: one line per location and kind of missing file.

    A kind is the file name with its digits as ``NNN`` (``pedestrian_tracks_NNN.csv``): an INTERACTION
    scenario without pedestrians gives one line, not one per recording. A kind one record alone lacks
    keeps that record's own line (``note: sind record R: missing F; ingested T``). The report lists every
    record's ``missing`` files either way.
    """
    groups: dict[tuple[str, str], list[tuple[RawRecord, list[str]]]] = {}
    n_loc: dict[str, int] = {}
    for rec, (_, info, err) in zip(records, results):
        n_loc[rec.location] = n_loc.get(rec.location, 0) + 1
        if err is not None or "tracks" not in info["tables"]:
            continue  # skipped or trackless: warned about already
        for name in rec.missing:
            groups.setdefault((rec.location, re.sub(r"\d+", "NNN", name)), []).append((rec, info["tables"]))
    alone: dict[str, tuple[RawRecord, list[str], list[str]]] = {}
    for (loc, kind), hits in groups.items():
        if len(hits) == 1:
            rec, tables = hits[0]
            names = [n for n in rec.missing if re.sub(r"\d+", "NNN", n) == kind]
            alone.setdefault(rec.record, (rec, tables, []))[2].extend(names)
        else:
            say(f"note: {dataset} {loc}: {len(hits)} of {n_loc[loc]} records have no {kind} "
                f"({hits[0][0].record} .. {hits[-1][0].record}); ingested {', '.join(hits[0][1])} "
                f"(every record's missing files: {REPORT_NAME})")
    for rec, tables, names in alone.values():
        say(f"note: {dataset} record {rec.record}: missing {', '.join(names)}; ingested {', '.join(tables)}")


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
    mine = {k.split("/", 1)[1]: v for k, v in rep["records"].items() if v["dataset"] == dataset}
    skipped = sorted(r for r, v in mine.items() if v.get("skipped"))
    tot = {k: v for k, v in tot.items() if k != "records_skipped"}
    files = {k: v for k, v in rep["files"].items() if v["dataset"] == dataset}
    return {"dataset": dataset, "records": len(mine) - len(skipped), **tot, "records_skipped": skipped,
            "worst_rejected": _worst(files), "report": str(data_dir / REPORT_NAME)}
