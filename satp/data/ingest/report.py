"""Per-file ingest accounting and the merged ``DATA_DIR/ingest_report.json``.

Every input file gets one :class:`FileReport`: ``rows_read`` data rows (header
excluded), of which ``rows_written`` reached a table and ``rows_rejected`` did
not (``rows_read == rows_written + rows_rejected`` always holds);
``rows_repaired`` counts written rows that needed at least one documented
repair. ``reasons`` maps each rejection / repair reason to its row count (a
row rejected for several reasons is counted under the first one only, so the
rejection reasons sum to ``rows_rejected``); ``examples`` gives the first file
line numbers (header = line 1) of each reason.

A record that could not be ingested (a file of it raised
:class:`~satp.data.ingest.base.IngestError`, not ``--strict``) is written nowhere:
its entry in ``records`` has ``skipped: true`` and the ``error``; the file
that failed has ``error`` (its rows could not be read: ``rows_read`` 0), the
record's other files have all their rows under ``record_skipped`` (rejected),
and ``totals.<dataset>.records_skipped`` counts such records.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from satp.io import read_json, write_json

REPORT_NAME = "ingest_report.json"
REPORT_VERSION = 1
N_EXAMPLES = 5


@dataclass
class FileReport:
    """Counts for one input file (see the module docstring for the invariants)."""

    dataset: str
    record: str
    kind: str
    path: str
    sha256: str = ""
    rows_read: int = 0
    rows_written: int = 0
    rows_rejected: int = 0
    rows_repaired: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    examples: dict[str, list[int]] = field(default_factory=dict)
    extra_columns: list[str] = field(default_factory=list)
    missing_optional_columns: list[str] = field(default_factory=list)
    file_repairs: list[str] = field(default_factory=list)
    output_rows: int = 0
    error: str | None = None  # set when this file made its record unusable (only then in the JSON)
    #: track files only (only then in the JSON): the time step (ms) of the file's own timestamps, how it was
    #: found ('data', or 'nominal' when the data gave no believable step) and the dataset's nominal step
    step_ms: float | None = None
    step_source: str | None = None
    nominal_step_ms: float | None = None

    def add(self, reason: str, count: int, lines: list[int] | None = None) -> None:
        """Count ``count`` rows under ``reason`` (no-op for 0)."""
        if count <= 0:
            return
        self.reasons[reason] = self.reasons.get(reason, 0) + int(count)
        if lines:
            self.examples[reason] = sorted(set(self.examples.get(reason, []) + [int(x) for x in lines]))[:N_EXAMPLES]

    def skip(self, error: str | None = None) -> None:
        """This file's record is not written: every row read is rejected as ``record_skipped``."""
        self.rows_written = self.rows_repaired = self.output_rows = 0
        self.rows_rejected = self.rows_read
        self.reasons, self.examples = {}, {}
        self.add("record_skipped", self.rows_read)
        self.error = error

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["reasons"] = dict(sorted(self.reasons.items()))
        d["examples"] = dict(sorted(self.examples.items()))
        for k in ("error", "step_ms", "step_source", "nominal_step_ms"):
            if d[k] is None:
                del d[k]
        return d


def _totals(files: dict[str, dict], records: dict[str, dict]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    zero = {"files": 0, "rows_read": 0, "rows_written": 0, "rows_rejected": 0, "rows_repaired": 0, "records_skipped": 0}
    for f in files.values():
        t = out.setdefault(f["dataset"], dict(zero))
        t["files"] += 1
        for k in ("rows_read", "rows_written", "rows_rejected", "rows_repaired"):
            t[k] += int(f[k])
    for r in records.values():
        if r.get("skipped"):
            out.setdefault(r["dataset"], dict(zero))["records_skipped"] += 1
    return out


def merge_report(data_dir: str | Path, dataset: str, files: list[FileReport], records: dict[str, dict]) -> dict:
    """Replace ``dataset``'s entries in ``DATA_DIR/ingest_report.json``, keep the others.

    Files are keyed ``<dataset>/<path relative to RAW_DIR>``, records
    ``<dataset>/<record>``. Written atomically; returns the merged report.
    (The ingest itself commits the report together with the tables:
    :func:`merged_report` + :meth:`satp.data.ingest.stage.Stage.commit`.)
    """
    report = merged_report(data_dir, dataset, files, records)
    write_json(Path(data_dir) / REPORT_NAME, report)
    return report


def merged_report(data_dir: str | Path, dataset: str, files: list[FileReport], records: dict[str, dict]) -> dict:
    """The report :func:`merge_report` would write (the current one with ``dataset``'s entries replaced)."""
    path = Path(data_dir) / REPORT_NAME
    old = read_json(path) if path.exists() else {}
    keep_files = {k: v for k, v in old.get("files", {}).items() if v.get("dataset") != dataset}
    keep_recs = {k: v for k, v in old.get("records", {}).items() if v.get("dataset") != dataset}
    keep_files.update({f"{dataset}/{f.path}": f.to_dict() for f in files})
    keep_recs.update({f"{dataset}/{r}": {"dataset": dataset, **v} for r, v in records.items()})
    return {"version": REPORT_VERSION, "files": keep_files, "records": keep_recs, "totals": _totals(keep_files, keep_recs)}
