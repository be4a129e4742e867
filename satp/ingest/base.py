"""Adapter interface and the shared, columnar CSV checks of the ingest stage.

One :class:`Adapter` per dataset (after omega-prime's converters and trajdata's
raw datasets) finds the records of a raw download and turns each raw file into
a canonical table; everything downstream sees only the canonical tables.

Bad-input policy (shared by every adapter; ``reasons`` in the ingest report):

=============================  =========  ===========================================
case                           action     reason key / note
=============================  =========  ===========================================
missing required column        error      IngestError: file + column, CLI exit 2
extra unknown column           ignored    listed in ``extra_columns``
column that is neither         error      IngestError: file, line, column (e.g. more
parseable nor CSV                         fields than the header)
empty file (0 bytes/header)    repair     0 rows, ``file_repairs: ["empty_file"]``
UTF-8 BOM / CRLF endings       repair     read transparently, ``file_repairs``
truncated last line            reject     ``truncated_last_line`` (fewer fields than
                                          the header and no final newline)
empty track id                 reject     ``missing_track_id``
non-integer / empty frame      reject     ``invalid_frame``
non-numeric/NaN/inf/empty t    reject     ``invalid_timestamp``
non-numeric/NaN/inf/empty x,y  reject     ``invalid_xy``
same (track, frame) twice      reject     ``duplicate_track_frame`` (first row kept)
frames out of order            repair     ``frames_out_of_order`` (each track's rows
                                          put together, frames ascending)
non-numeric/NaN/inf vx, vy,    repair     ``invalid_<col>_to_null`` (set to null)
heading, length, width
unknown / empty agent type     repair     ``unknown_agent_type`` -> 'unknown', raw
                                          label kept in ``raw_agent_type``
=============================  =========  ===========================================

Rows are never dropped silently: ``rows_read == rows_written + rows_rejected``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import polars as pl

from satp.agents import RAW_TO_TYPE, TYPE_TO_GROUP
from satp.ingest.report import N_EXAMPLES, FileReport

LINE = "__line"
REJECT = "__reject"


class IngestError(ValueError):
    """Unrecoverable bad input; the message names the file, row (line) and column."""


@dataclass
class RawFile:
    """One raw input file of a record: which canonical table it feeds."""

    kind: str  # e.g. 'veh_tracks', 'ped_tracks', 'veh_meta', 'ped_meta', 'lights', 'recording'
    path: Path


@dataclass
class RawRecord:
    """A record of a raw download: its id, location and the files found."""

    record: str
    location: str
    files: list[RawFile]
    missing: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)


class Adapter(abc.ABC):
    """Dataset adapter: discover records, read one raw file into canonical tables."""

    dataset: str

    @abc.abstractmethod
    def discover(self, raw_dir: Path) -> list[RawRecord]:
        """Records under ``raw_dir`` (sorted, record ids unique)."""

    @abc.abstractmethod
    def read(self, rec: RawRecord, f: RawFile, rep: FileReport) -> Iterator[tuple[str, pl.DataFrame]]:
        """Yield ``(table, frame)`` pairs for one raw file, counting into ``rep``."""


# --------------------------------------------------------------------- reading
def read_header(path: Path) -> list[str]:
    """Column names of a CSV (BOM stripped); [] for a 0-byte file."""
    if path.stat().st_size == 0:
        return []
    try:
        return pl.read_csv(path, n_rows=0).columns
    except pl.exceptions.NoDataError:
        return []


def require(path: Path, header: list[str], required: list[str]) -> None:
    missing = [c for c in required if c not in header]
    if missing:
        raise IngestError(f"{path}: line 1 (header): missing required column(s) {missing}; header is {header}")


def _sniff(path: Path, rep: FileReport, n_fields: int) -> bool:
    """Note BOM / CRLF in ``rep``; return True when the last line is truncated."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(4096)
        fh.seek(max(0, size - 65536))
        tail = fh.read()
    if head.startswith(b"\xef\xbb\xbf"):
        rep.file_repairs.append("utf8_bom")
    if b"\r\n" in head:
        rep.file_repairs.append("crlf_line_endings")
    if tail.endswith(b"\n"):
        return False
    last = tail.rsplit(b"\n", 1)[-1]
    return 0 < len(last.strip()) and last.count(b",") + 1 < n_fields


def read_csv_checked(
    path: Path, rep: FileReport, dtypes: dict[str, pl.DataType], required: list[str], known: list[str]
) -> pl.DataFrame | None:
    """Read the ``dtypes`` columns present in ``path``, with a 1-based file line column.

    Fast path: a typed read. If a cell does not parse, re-read as strings and
    cast non-strictly, recording ``__invalid_<col>`` flags (value present but
    not parseable). Returns None for an empty file. Raises :class:`IngestError`
    for a missing required column.
    """
    header = read_header(path)
    if not header:
        rep.file_repairs.append("empty_file")
        return None
    require(path, header, required)
    rep.extra_columns = [c for c in header if c not in known]
    cols = [c for c in dtypes if c in header]
    truncated = _sniff(path, rep, len(header))
    try:
        df = pl.read_csv(path, columns=cols, infer_schema=False, schema_overrides={c: dtypes[c] for c in cols})
        df = df.with_columns([pl.lit(False).alias(f"__invalid_{c}") for c in cols])
    except pl.exceptions.ComputeError:
        df = _read_lenient(path, cols, dtypes)
    df = df.select(cols + [f"__invalid_{c}" for c in cols]).with_row_index(LINE, offset=2)
    if truncated and df.height:
        df = df.with_columns((pl.col(LINE) == df.height + 1).alias("__truncated"))
    else:
        df = df.with_columns(pl.lit(False).alias("__truncated"))
    rep.rows_read = df.height
    return df


def _read_lenient(path: Path, cols: list[str], dtypes: dict[str, pl.DataType]) -> pl.DataFrame:
    try:
        raw = pl.read_csv(path, columns=cols, infer_schema=False)
    except pl.exceptions.ComputeError as e:
        raise IngestError(f"{path}: not readable as CSV: {str(e).splitlines()[0]}") from e
    exprs, flags = [], []
    for c in cols:
        if dtypes[c] == pl.String:
            exprs.append(pl.col(c))
            flags.append(pl.lit(False).alias(f"__invalid_{c}"))
        else:
            s = pl.col(c).str.strip_chars()
            exprs.append(s.cast(dtypes[c], strict=False).alias(c))
            flags.append((s.is_not_null() & (s != "") & s.cast(dtypes[c], strict=False).is_null()).alias(f"__invalid_{c}"))
    return raw.select(exprs + flags)


# ---------------------------------------------------------------- accounting
def first_lines(df: pl.DataFrame, mask: pl.Expr) -> list[int]:
    return df.filter(mask)[LINE].head(N_EXAMPLES).to_list()


def apply_rejects(df: pl.DataFrame, rep: FileReport, rules: list[tuple[str, pl.Expr]]) -> pl.DataFrame:
    """Tag each row with the first matching reject rule, count, drop rejected rows."""
    chain = pl.when(pl.col("__truncated")).then(pl.lit("truncated_last_line"))
    for name, cond in rules:
        chain = chain.when(cond).then(pl.lit(name))
    df = df.with_columns(chain.otherwise(pl.lit(None, pl.String)).alias(REJECT))
    bad = df.filter(pl.col(REJECT).is_not_null())
    if bad.height:
        for (name,), g in bad.group_by([REJECT], maintain_order=True):
            rep.add(name, g.height, g[LINE].head(N_EXAMPLES).to_list())
        rep.rows_rejected += bad.height
    return df.filter(pl.col(REJECT).is_null()).drop(REJECT)


def reject_duplicates(df: pl.DataFrame, rep: FileReport, keys: list[str]) -> pl.DataFrame:
    """Keep the first row (file order) of each ``keys`` value; reject the rest."""
    dup = ~pl.struct(keys).is_first_distinct()
    n = int(df.select(dup.sum()).item())
    if n:
        rep.add("duplicate_" + "_".join(k.replace("_id", "") for k in keys), n, first_lines(df, dup))
        rep.rows_rejected += n
        df = df.filter(~dup)
    return df


def finite(col: str) -> pl.Expr:
    return pl.col(col).is_not_null() & pl.col(col).is_finite()


def null_invalid(df: pl.DataFrame, cols: list[str]) -> pl.DataFrame:
    """Set non-numeric / NaN / inf values of optional float ``cols`` to null.

    Adds a ``__rep_invalid_<col>_to_null`` repair flag per column.
    """
    exprs = []
    for c in cols:
        bad = pl.col(f"__invalid_{c}") | (pl.col(c).is_not_null() & ~pl.col(c).is_finite())
        exprs += [pl.when(bad).then(None).otherwise(pl.col(c)).alias(c), bad.alias(f"__rep_invalid_{c}_to_null")]
    return df.with_columns(exprs)


def ensure_columns(df: pl.DataFrame, dtypes: dict[str, pl.DataType]) -> pl.DataFrame:
    """Add absent optional columns as nulls (with a False ``__invalid_`` flag)."""
    add = []
    for c, t in dtypes.items():
        if c not in df.columns:
            add += [pl.lit(None, t).alias(c), pl.lit(False).alias(f"__invalid_{c}")]
    return df.with_columns(add) if add else df


def map_agent_type(df: pl.DataFrame, col: str) -> tuple[pl.Expr, pl.Expr, pl.Expr]:
    """(raw_agent_type, agent_type, agent_group) expressions for the raw label column ``col``.

    Labels are matched stripped and lower-cased against ``RAW_TO_TYPE``; the
    mapping is built from the column's few distinct labels, then applied as one
    hash lookup per row.
    """
    labels = df.get_column(col).fill_null("").unique().to_list()
    to_type = {lab: RAW_TO_TYPE.get(lab.strip().lower(), "unknown") for lab in labels}
    raw_s = pl.col(col).fill_null("")
    typ = raw_s.replace_strict(to_type, default="unknown", return_dtype=pl.String)
    grp = raw_s.replace_strict({k: TYPE_TO_GROUP[v] for k, v in to_type.items()}, default="unknown", return_dtype=pl.String)
    return raw_s.alias("raw_agent_type"), typ.alias("agent_type"), grp.alias("agent_group")


def count_repairs(df: pl.DataFrame, rep: FileReport) -> pl.DataFrame:
    """Count the ``__rep_<reason>`` flag columns into ``rep`` and drop all helper columns."""
    flags = [c for c in df.columns if c.startswith("__rep_")]
    if flags and df.height:
        sums = df.select([pl.col(c).sum() for c in flags]).row(0)
        for c, n in zip(flags, sums):
            if n:
                rep.add(c[len("__rep_"):], int(n), first_lines(df, pl.col(c)))
        rep.rows_repaired += int(df.select(pl.any_horizontal(flags).sum()).item())
    return df.drop([c for c in df.columns if c.startswith("__")])
