"""Adapter interface and the shared, columnar CSV checks of the ingest stage.

One :class:`Adapter` per dataset (after omega-prime's converters and trajdata's
raw datasets) finds the records of a raw download and turns each raw file into
a canonical table; everything downstream sees only the canonical tables.

Bad-input policy (shared by every adapter; ``reasons`` in the ingest report).
"error" = :class:`IngestError` naming the file, the physical line (header =
line 1) and the column; it makes the file's record unusable (last block).
Limits of the track checks: :mod:`satp.data.ingest.bounds`.

=================================  =======  =============================================
case                               action   reason key / note
=================================  =======  =============================================
*file*
missing required column            error    line 1 (header) + the column(s)
missing optional column            note     ``missing_optional_columns``; values null
extra unknown column               ignored  listed in ``extra_columns``
a byte that is not UTF-8 (latin-1) error    line + column of the first such byte
row with more fields than header   error    line + column of its first extra field
quote inside an unquoted field,    error    line + column of the quote
quoted field never closed
other unreadable CSV               error    file + polars' message
empty file (0 bytes / header)      repair   0 rows, ``file_repairs: ["empty_file"]``
UTF-8 BOM / CRLF endings           repair   read transparently, ``file_repairs``
no newline after the last line     repair   read transparently, ``file_repairs:
                                            ["no_final_newline"]``
quoted field spanning lines        kept     line numbers stay the physical lines
*row structure (every file)*
fewer fields than the header       reject   ``truncated_last_line`` (the last line, no
                                            final newline), else ``too_few_fields``
blank line                         reject   ``blank_line``
*track files*
empty track id                     reject   ``missing_track_id``
non-integer / empty frame          reject   ``invalid_frame``
non-numeric/NaN/inf/empty t        reject   ``invalid_timestamp``
non-numeric/NaN/inf/empty x, y     reject   ``invalid_xy``
abs(frame_id) > frame_max          reject   ``out_of_bounds_frame``
timestamp off the file's own       reject   ``timestamp_frame_mismatch`` (more than 0.5 of
time line offset + frame_id x step          the step inferred from the file's rows: nearer
(:func:`~satp.data.ingest.tracks.           another frame's time; which is wrong is unknown;
time_line`; checked after the               ``step_ms`` / ``nominal_step_ms`` in the report)
bounds and the duplicates)
timestamp not after every earlier  reject   ``timestamp_not_monotonic`` (time still or
frame of its track                          running backwards while frames run forwards)
abs(x), abs(y) > xy_max_m          reject   ``out_of_bounds_x`` / ``out_of_bounds_y``
abs(vx), abs(vy), speed >          reject   ``out_of_bounds_vx`` / ``_vy`` / ``_speed``
speed_max_mps
abs(ax), abs(ay) > accel_max_mps2  reject   ``out_of_bounds_ax`` / ``_ay`` (SinD; the
                                            columns are checked, not kept)
length, width <= 0 or > max        reject   ``out_of_bounds_length`` / ``_width``
same (track, frame) twice          reject   ``duplicate_track_frame`` (first row kept;
                                            before the two timestamp rules above)
frames out of order                repair   ``frames_out_of_order`` (each track's rows
                                            put together, frames ascending)
non-numeric/NaN/inf vx, vy,        repair   ``invalid_<col>_to_null`` (set to null)
heading, length, width
empty vx, vy, length, width        repair   ``empty_<col>_to_null`` (null)
every heading cell empty           repair   ``empty_heading_to_null`` (null)
heading_rad empty, yaw_rad given   repair   ``heading_from_yaw_rad`` (SinD)
unknown / empty agent type         repair   ``unknown_agent_type`` -> 'unknown', raw
                                            label kept in ``raw_agent_type``
agent type known once folded       repair   ``agent_type_folded`` (" Car " -> car: case,
(case, surrounding spaces)                  spaces), raw label kept in ``raw_agent_type``
no agent_type column (INTERACTION  repair   ``missing_agent_type_column`` per row ->
only; SinD requires it)                     'unknown', raw label ''; the file lists it in
                                            ``missing_optional_columns``
non-numeric/NaN/inf/empty ax, ay   ignored  not kept (nor v_lon, v_lat, a_lon, a_lat)
*SinD meta, traffic-light and recording files*
empty trackId                      reject   ``missing_track_id``
trackId twice                      reject   ``duplicate_trackId`` (first row kept)
whitespace around a string         repair   ``whitespace_stripped``
non-numeric number                 repair   ``invalid_number_to_null``
empty number                       repair   ``empty_number_to_null``
unknown / empty class              repair   ``unknown_agent_type``
class known once folded            repair   ``agent_type_folded`` (raw kept in ``raw_class``)
unparseable Record duration        repair   ``invalid_duration_to_null``
empty / non-integer RawFrameID     reject   ``invalid_raw_frame``
empty / non-numeric light time     repair   ``empty_timestamp_to_null`` (t null)
empty / non-integer light state    repair   ``missing_light_state`` (no long row)
*records*
a file of the record errors        skip     nothing of the record is written; report:
                                            ``records.<d>/<r>.skipped`` / ``error``, the
                                            file's ``error``, the other files' rows
                                            ``record_skipped``, ``totals.<d>.
                                            records_skipped``; a warning on the terminal;
                                            the other records are ingested
... with ``strict`` / ``--strict``, error    the ingest stops, nothing is committed,
or no record usable at all                  CLI exit code 2
*the file system*
unreadable file (permissions),     fatal    ``OSError`` naming the whole path and the
a file that is a symlink loop               cause; the ingest stops, nothing is
                                            committed, CLI exit code 2 (one line)
a folder link that loops           ignored  discovery does not follow it
full disk while writing            fatal    ``OSError(ENOSPC)`` naming the file; nothing
                                            committed; rerun after freeing space
killed (kill -9) at any point      -        the data folder is the old ingest or the
                                            new one (commit journal, :mod:`satp.data.ingest.
                                            stage`); the next writer finishes / cleans up
a second ingest into the folder    fatal    exit 2 "DATA_DIR is being written by pid N
                                            (since ...)", or waits (``--wait``)
=================================  =======  =============================================

Rows are never dropped silently: ``rows_read == rows_written + rows_rejected``,
the rejection reasons sum to ``rows_rejected`` (first matching reason, in the
order above), and every value changed on a written row is counted under a
repair reason (``rows_repaired`` counts each such row once).
"""

from __future__ import annotations

import abc
import codecs
import mmap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import polars as pl

from satp.contracts.agents import RAW_TO_TYPE, TYPE_TO_GROUP
from satp.data.ingest.report import N_EXAMPLES, FileReport

LINE = "__line"
REJECT = "__reject"
STRUCTURE = "__structure"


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
    """Column names of a CSV (BOM stripped); [] for a 0-byte file.

    Raises :class:`IngestError` naming line 1 and the column when the header is
    not readable (e.g. not UTF-8).
    """
    if path.stat().st_size == 0:
        return []
    try:
        header = pl.read_csv(path, n_rows=0, glob=False).columns
    except pl.exceptions.NoDataError:
        return []
    except pl.exceptions.ComputeError as e:
        diagnose(path, [], e)
        raise IngestError(f"{path}: line 1 (header): not readable as CSV: {str(e).splitlines()[0]}") from e
    if any("\ufffd" in c for c in header):  # polars decodes the header lossily: say where the bad byte is
        diagnose(path, header)
    return header


def require(path: Path, header: list[str], required: list[str]) -> None:
    missing = [c for c in required if c not in header]
    if missing:
        raise IngestError(f"{path}: line 1 (header): missing required column(s) {missing}; header is {header}")


def _sniff(path: Path, rep: FileReport) -> None:
    """Note a UTF-8 BOM / CRLF line endings / no newline at the end of the file in ``rep`` (all read
    transparently; a last line that is also short of fields is rejected as ``truncated_last_line``)."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
        fh.seek(-1, 2)
        last = fh.read(1)
    if head.startswith(b"\xef\xbb\xbf"):
        rep.file_repairs.append("utf8_bom")
    if b"\r\n" in head:
        rep.file_repairs.append("crlf_line_endings")
    if last not in (b"\n", b"\r"):
        rep.file_repairs.append("no_final_newline")


def read_csv_checked(
    path: Path, rep: FileReport, dtypes: dict[str, pl.DataType], required: list[str], known: list[str],
    unused: dict[str, pl.DataType] | None = None,
) -> pl.DataFrame | None:
    """Read the ``dtypes`` columns present in ``path``, with a 1-based physical file line column.

    Fast path: one typed read of every column, the header with it (the ``dtypes`` ones typed,
    ``unused`` ones -- known columns the caller does not keep -- with their
    type, others as strings; all of them, so that a row with more fields than
    the header is caught).
    If that read fails, the header is read on its own and checked first (not UTF-8, required
    columns); then, if a cell does not parse, the file is checked for what makes it
    unparseable (:func:`diagnose`: not UTF-8, more fields than the header, an
    unclosed or stray quote -> :class:`IngestError` naming the line and
    column), then re-read as strings and cast non-strictly, recording
    ``__invalid_<col>`` flags (value present but not parseable). Rows with fewer
    fields than the header and blank lines are tagged in ``__structure`` (see
    :func:`structure`). Returns None for an empty file. Raises
    :class:`IngestError` for a missing required column.
    """
    types = {**(unused or {}), **dtypes}
    raw, err = _read_typed(path, types)  # one read: the header comes with it
    if raw is None:  # unreadable as typed (or empty): check the header first, as the fallback read does
        header = read_header(path)
    else:
        header = raw.columns
        if any("\ufffd" in c for c in header):  # polars decodes the header lossily: say where the bad byte is
            diagnose(path, header)
    if not header:
        rep.file_repairs.append("empty_file")
        return None
    require(path, header, required)
    rep.extra_columns = [c for c in header if c not in known]
    cols = [c for c in dtypes if c in header]
    _sniff(path, rep)
    typed = raw is not None
    if not typed:  # a cell that does not parse, or the file's structure: say where, else read leniently
        diagnose(path, header, err)
        raw = _read_strings(path)
    lines, reasons = structure(path, raw, header)
    if typed and lines is None:  # the usual file: one select (line numbers, columns, no invalid cell, no fault)
        df = raw.select(pl.int_range(2, raw.height + 2, dtype=pl.UInt32).alias(LINE), *cols,
                        *[pl.lit(False).alias(f"__invalid_{c}") for c in cols], pl.lit(None, pl.String).alias(STRUCTURE))
        rep.rows_read = df.height
        return df
    df = raw.select(cols).with_columns([pl.lit(False).alias(f"__invalid_{c}") for c in cols]) if typed \
        else _cast_lenient(raw, cols, dtypes)
    del raw
    df = df.select(cols + [f"__invalid_{c}" for c in cols])
    if lines is None:
        df = df.with_row_index(LINE, offset=2).with_columns(pl.lit(None, pl.String).alias(STRUCTURE))
    else:
        df = df.with_columns(pl.Series(LINE, lines, pl.UInt32), pl.Series(STRUCTURE, reasons, pl.String))
        df = df.select(LINE, pl.exclude(LINE))
    rep.rows_read = df.height
    return df


def _read_typed(path: Path, types: dict[str, pl.DataType]) -> tuple[pl.DataFrame | None, Exception | None]:
    """(the whole file, None): the ``types`` columns typed (names not in the header are ignored), every
    other column a string; or (None, polars' error) when that read fails (a cell that does not parse, a
    structural fault, no header at all): then the caller takes the careful path, header first, then the
    diagnosis and a lenient read."""
    if path.stat().st_size == 0:
        return None, None
    try:
        return pl.read_csv(path, glob=False, infer_schema=False, schema_overrides=types), None
    except (pl.exceptions.ComputeError, pl.exceptions.NoDataError) as e:
        return None, e


def _read_strings(path: Path) -> pl.DataFrame:
    try:
        return pl.read_csv(path, glob=False, infer_schema=False)
    except pl.exceptions.ComputeError as e:
        raise IngestError(f"{path}: not readable as CSV: {str(e).splitlines()[0]}") from e


def _cast_lenient(raw: pl.DataFrame, cols: list[str], dtypes: dict[str, pl.DataType]) -> pl.DataFrame:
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


# ------------------------------------------------------------ file structure
_CHUNK = 1 << 24  # bytes per read of the structure scans
_QUOTE, _NL, _COMMA, _CR = 34, 10, 44, 13


@dataclass
class Records:
    """The records of a CSV file as polars splits it (quoted newlines and commas are data).

    Record 0 is the header. Arrays, one entry per record: ``start`` byte
    offset, ``line`` physical line (1-based) it starts on, ``fields`` number
    of fields, ``blank`` (an empty line, or a lone CR). ``newline_end``: the
    file ends with a newline. ``open_quote`` / ``stray_quote``: byte offset of
    a quote that opens a field never closed / of a quote inside an unquoted
    field (-1: none).
    """

    start: np.ndarray
    line: np.ndarray
    fields: np.ndarray
    blank: np.ndarray
    newline_end: bool
    open_quote: int
    stray_quote: int

    def __len__(self) -> int:
        return len(self.start)


def scan_records(path: Path) -> Records:
    """Split ``path`` into CSV records with numpy, in chunks (memory: a few times the chunk).

    A quote toggles "inside a quoted field"; newlines and commas inside are
    data (so ``""`` escapes read right). Vectorised per chunk: positions of
    quotes, newlines and commas, parity of the quotes before each.
    """
    ends, commas, nls, crs = [], [], [], []
    q_par = n_c = n_nl = base = 0
    prev_last, last_open, stray = -1, -1, -1
    with open(path, "rb") as fh:
        while True:
            buf = fh.read(_CHUNK)
            if not buf:
                break
            a = np.frombuffer(buf, np.uint8)
            q = np.flatnonzero(a == _QUOTE)
            nl = np.flatnonzero(a == _NL)
            cm = np.flatnonzero(a == _COMMA)
            if q.size:
                snl = nl[((np.searchsorted(q, nl) + q_par) & 1) == 0]
                scm = cm[((np.searchsorted(q, cm) + q_par) & 1) == 0]
                opening = q[((np.arange(q.size) + q_par) & 1) == 0]
                if opening.size:
                    last_open = base + int(opening[-1])
                    if stray < 0:
                        before = np.where(opening > 0, a[np.maximum(opening - 1, 0)], prev_last)
                        after_bom = (opening == 3) & (base == 0) & (a[:3].tobytes() == b"\xef\xbb\xbf")
                        odd = ~np.isin(before, [_COMMA, _NL, _CR, -1]) & ~after_bom  # not at a field's start
                        if odd.any():
                            stray = base + int(opening[np.argmax(odd)])
            elif q_par:
                snl, scm = nl[:0], cm[:0]
            else:
                snl, scm = nl, cm
            ends.append(base + snl)
            commas.append(n_c + np.searchsorted(scm, snl))
            nls.append(n_nl + np.searchsorted(nl, snl) + 1)
            cr = np.zeros(snl.size, bool)
            inner = snl > 0
            cr[inner] = a[snl[inner] - 1] == _CR
            cr[~inner] = prev_last == _CR
            crs.append(cr)
            q_par = (q_par + q.size) & 1
            n_c += scm.size
            n_nl += nl.size
            prev_last = int(a[-1])
            base += a.size
    size = base
    E = np.concatenate(ends) if ends else np.zeros(0, np.int64)
    C = np.concatenate(commas) if commas else np.zeros(0, np.int64)
    L = np.concatenate(nls) if nls else np.zeros(0, np.int64)
    CR = np.concatenate(crs) if crs else np.zeros(0, bool)
    newline_end = bool(E.size) and int(E[-1]) == size - 1
    final = size > 0 and not newline_end
    start = np.concatenate([[0], E + 1])[: E.size + final]
    c_end = np.concatenate([C, [n_c]]) if final else C
    fields = np.diff(np.concatenate([[0], c_end])) + 1
    line = 1 + np.concatenate([[0], L])[: E.size + final]
    length = np.concatenate([E, [size]])[: E.size + final] - start
    blank = (length == 0) | ((length == 1) & np.concatenate([CR, [prev_last == _CR]])[: E.size + final])
    return Records(start.astype(np.int64), line.astype(np.int64), fields.astype(np.int64), blank, newline_end,
                   last_open if q_par else -1, stray)


def _segment(path: Path, lo: int, hi: int) -> bytes:
    with open(path, "rb") as fh:
        fh.seek(lo)
        return fh.read(max(0, hi - lo))


def locate(path: Path, recs: Records, offset: int) -> tuple[int, int]:
    """(physical line, 0-based field index) of byte ``offset`` of ``path``."""
    r = int(np.searchsorted(recs.start, offset, side="right")) - 1
    seg = _segment(path, int(recs.start[r]), offset)
    a = np.frombuffer(seg, np.uint8)
    q = np.flatnonzero(a == _QUOTE)
    cm = np.flatnonzero(a == _COMMA)
    field = int((((np.searchsorted(q, cm)) & 1) == 0).sum())
    return int(recs.line[r]) + seg.count(b"\n"), field


def _column(header: list[str], i: int) -> str:
    if not header:
        return f"column {i + 1}"
    if i < len(header):
        return f"column {i + 1} ({header[i]!r})"
    return f"column {i + 1} (beyond the header's {len(header)} columns)"


def first_invalid_utf8(path: Path) -> int | None:
    """Byte offset of the first byte of ``path`` that is not valid UTF-8 (None: all valid)."""
    dec = codecs.getincrementaldecoder("utf-8")("strict")
    base = 0
    with open(path, "rb") as fh:
        while True:
            buf = fh.read(_CHUNK)
            pending = len(dec.getstate()[0])
            try:
                dec.decode(buf, final=not buf)
            except UnicodeDecodeError as e:
                return base - pending + e.start
            if not buf:
                return None
            base += len(buf)


def diagnose(path: Path, header: list[str], err: Exception | None = None) -> None:
    """Raise :class:`IngestError` naming the line and column when ``path`` is structurally unreadable.

    Checks, in order: bytes that are not UTF-8; a quote inside an unquoted
    field; a quoted field never closed; a row with more fields than the
    header. Returns (does nothing) when none applies, e.g. when only cell
    values do not parse (those are counted by the lenient read).
    """
    why = f" (polars: {str(err).splitlines()[0]})" if err is not None else ""
    bad = first_invalid_utf8(path)
    recs = scan_records(path)
    if bad is not None:
        line, field = locate(path, recs, bad)
        byte = _segment(path, bad, bad + 1)[0]
        raise IngestError(f"{path}: line {line}, {_column(header, field)}: byte 0x{byte:02X} is not valid UTF-8; "
                          "the file must be UTF-8 encoded (re-save it as UTF-8)")
    if recs.stray_quote >= 0:
        line, field = locate(path, recs, recs.stray_quote)
        raise IngestError(f"{path}: line {line}, {_column(header, field)}: quote character inside an unquoted field "
                          f"(quote the whole field and double the quote){why}")
    if recs.open_quote >= 0:
        line, field = locate(path, recs, recs.open_quote)
        raise IngestError(f"{path}: line {line}, {_column(header, field)}: quoted field is never closed{why}")
    n = len(header) if header else int(recs.fields[0])
    long = np.flatnonzero(recs.fields > n)
    if long.size:
        r = int(long[0])
        end = int(recs.start[r + 1]) if r + 1 < len(recs) else path.stat().st_size
        seg = np.frombuffer(_segment(path, int(recs.start[r]), end), np.uint8)
        q, cm = np.flatnonzero(seg == _QUOTE), np.flatnonzero(seg == _COMMA)
        cm = cm[(np.searchsorted(q, cm) & 1) == 0]
        line, field = locate(path, recs, int(recs.start[r]) + int(cm[n - 1]) + 1)
        more = f"; {long.size} rows have more fields than the header" if long.size > 1 else ""
        raise IngestError(f"{path}: line {line}, {_column(header, field)}: {int(recs.fields[r])} fields, the header "
                          f"has {n}{more}{why}")


def _has_quote(path: Path) -> bool:
    """Whether ``path`` holds a quote character anywhere (one memchr over the mapped file)."""
    with open(path, "rb") as fh:
        if fh.seek(0, 2) == 0:
            return False
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as m:
            return m.find(b'"') >= 0


def structure(path: Path, raw: pl.DataFrame, header: list[str]) -> tuple[np.ndarray | None, pl.Series | None]:
    """Physical line numbers and structure reject reasons of ``raw``'s rows, or (None, None) when trivial.

    The file is scanned (:func:`scan_records`) only when it may be needed: the
    last header column has a null (a row may have fewer fields than the
    header, or be blank) or a string value holds a newline (a quoted field
    spans lines, so later rows start on later physical lines). Reasons:
    ``truncated_last_line`` (fewer fields, no final newline), ``blank_line``,
    ``too_few_fields``; None for a complete row.
    """
    strs = [c for c, t in raw.schema.items() if t == pl.String]
    probe = [pl.col(header[-1]).is_null().any().alias("short")]
    if strs and _has_quote(path):  # only a quoted field can hold a newline
        probe.append(pl.any_horizontal([pl.col(c).str.contains("\n", literal=True).any() for c in strs]).alias("nl"))
    if not any(raw.select(probe).row(0)):
        return None, None
    recs = scan_records(path)
    if len(recs) - 1 != raw.height:
        raise IngestError(f"{path}: {len(recs) - 1} records found outside quoted fields but polars read {raw.height} "
                          "rows; check the quoting")
    diagnose_long = recs.fields[1:] > len(header)
    if diagnose_long.any():
        diagnose(path, header)
    fields, blank = recs.fields[1:], recs.blank[1:]
    code = np.where(fields < len(header), 3, 0)
    code[blank & (len(header) > 1)] = 2
    if code.size and not recs.newline_end and code[-1] == 3:
        code[-1] = 1
    names = pl.Series([None, "truncated_last_line", "blank_line", "too_few_fields"], dtype=pl.String)
    return recs.line[1:], names.gather(code)


# ---------------------------------------------------------------- accounting
def first_lines(df: pl.DataFrame, mask: pl.Expr) -> list[int]:
    return df.filter(mask)[LINE].head(N_EXAMPLES).to_list()


def apply_rejects(df: pl.DataFrame, rep: FileReport, rules: list[tuple[str, pl.Expr]]) -> pl.DataFrame:
    """Tag each row with the first matching reject rule (row structure first), count, drop rejected rows.

    One boolean pass finds the rejected rows; only those get their reason
    (so a clean file costs no string column and no copy).
    """
    conds = [pl.col(STRUCTURE).is_not_null()] + [cond.fill_null(False) for _, cond in rules]
    mask = df.select(pl.any_horizontal(conds).alias("m")).to_series()
    if not mask.any():
        return df
    chain = pl.when(pl.col(STRUCTURE).is_not_null()).then(pl.col(STRUCTURE))
    for name, cond in rules:
        chain = chain.when(cond).then(pl.lit(name))
    bad = df.filter(mask).with_columns(chain.otherwise(pl.lit(None, pl.String)).alias(REJECT))
    for (name,), g in bad.group_by([REJECT], maintain_order=True):
        rep.add(name, g.height, g[LINE].head(N_EXAMPLES).to_list())
    rep.rows_rejected += bad.height
    return df.filter(~mask)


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


def count_empty(df: pl.DataFrame, cols: list[str], reason: str = "empty_{col}_to_null") -> pl.DataFrame:
    """Flag rows whose ``cols`` cell was empty (read as null, not an unparseable value).

    Adds one ``__rep_<reason>`` flag column per column (``{col}`` in ``reason``
    is the column name) or, when ``reason`` has no ``{col}``, one for all.
    Only columns the file has (absent ones are in ``missing_optional_columns``).
    """
    if not cols:
        return df
    empty = {c: pl.col(c).is_null() & ~pl.col(f"__invalid_{c}") for c in cols}
    if "{col}" in reason:
        return df.with_columns([e.alias("__rep_" + reason.format(col=c)) for c, e in empty.items()])
    return df.with_columns(pl.any_horizontal(list(empty.values())).alias("__rep_" + reason))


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


def folded_label(df: pl.DataFrame, col: str) -> pl.Expr:
    """Rows whose raw label in ``col`` is a known type only once stripped and lower-cased (" Car "): the
    repair ``agent_type_folded`` (the raw label stays in ``raw_agent_type`` / ``raw_class``)."""
    labels = df.get_column(col).fill_null("").unique().to_list()
    folded = [lab for lab in labels if lab not in RAW_TO_TYPE and lab.strip().lower() in RAW_TO_TYPE]
    if not folded:
        return pl.lit(False)
    return pl.col(col).is_in(folded).fill_null(False)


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
