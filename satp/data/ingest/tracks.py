"""Raw track rows -> the canonical ``tracks`` table (schema ``schemas/tracks.json``).

Shared by the SinD and INTERACTION adapters. Units: x, y, length, width in
metres, vx, vy in m/s, heading in rad, t in seconds = ``timestamp_ms / 1000``
in float64 (SinD's fractional milliseconds, 100.1001... ms steps, are kept as
they are, never rounded). Plausibility bounds and time steps per dataset:
:mod:`satp.data.ingest.bounds`. See :mod:`satp.data.ingest.base` for the bad-input policy.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.contracts.agents import RAW_TO_TYPE, TYPE_TO_GROUP
from satp.data.ingest.base import (
    STRUCTURE,
    apply_rejects,
    count_empty,
    count_repairs,
    ensure_columns,
    finite,
    folded_label,
    map_agent_type,
    null_invalid,
    reject_duplicates,
)
from satp.data.ingest.bounds import bounds
from satp.data.ingest.report import FileReport

F64, I64, STR = pl.Float64, pl.Int64, pl.String
BASE_DTYPES: dict[str, pl.DataType] = {
    "track_id": STR, "frame_id": I64, "timestamp_ms": F64, "agent_type": STR, "x": F64, "y": F64,
    "vx": F64, "vy": F64, "length": F64, "width": F64,
}
#: Checked against the bounds where a file has them, not kept (SinD only).
ACCEL_DTYPES: dict[str, pl.DataType] = {"ax": F64, "ay": F64}
#: Optional numeric columns set to null when empty / invalid (``empty_<col>_to_null`` / ``invalid_<col>_to_null``).
NULLABLE = ["vx", "vy", "length", "width"]


def bound_rules(dataset: str, present: set[str]) -> list[tuple[str, pl.Expr]]:
    """Reject rules of :mod:`satp.data.ingest.bounds` for ``dataset`` (after the invalid_* rules).

    Order: frame range, then each column. A null or non-finite optional
    value is not checked here (it becomes null, counted). The timestamps are
    checked against the file's own time line afterwards (:func:`time_line`,
    :func:`reject_timestamps`).
    """
    b = bounds(dataset)

    def over(col: str, lim: float) -> pl.Expr:
        v = pl.col(col)
        return (v.is_finite() & (v.abs() > lim)).fill_null(False)

    def dim(col: str, lim: float) -> pl.Expr:
        v = pl.col(col)
        return (v.is_finite() & ((v <= 0) | (v > lim))).fill_null(False)

    vx = pl.when(pl.col("vx").is_finite()).then(pl.col("vx")).otherwise(0.0)
    vy = pl.when(pl.col("vy").is_finite()).then(pl.col("vy")).otherwise(0.0)
    rules = [
        ("out_of_bounds_frame", pl.col("frame_id").abs() > b.frame_max),
        ("out_of_bounds_x", pl.col("x").abs() > b.xy_max_m),
        ("out_of_bounds_y", pl.col("y").abs() > b.xy_max_m),
        ("out_of_bounds_vx", over("vx", b.speed_max_mps)),
        ("out_of_bounds_vy", over("vy", b.speed_max_mps)),
        ("out_of_bounds_speed", ((vx * vx + vy * vy).sqrt() > b.speed_max_mps).fill_null(False)),
    ]
    rules += [(f"out_of_bounds_{c}", over(c, b.accel_max_mps2)) for c in ACCEL_DTYPES if c in present]
    rules += [("out_of_bounds_length", dim("length", b.length_max_m)), ("out_of_bounds_width", dim("width", b.width_max_m))]
    return rules


def canonical_tracks(df: pl.DataFrame, rep: FileReport, location: str, heading_cols: list[str]) -> pl.DataFrame:
    """Check, repair and canonicalise one raw track file (already read by ``read_csv_checked``).

    ``heading_cols``: raw heading columns in priority order (first non-null
    wins; a fallback value counts as the ``heading_from_<col>`` repair); [] for
    pedestrians (heading null). Returns rows with
    the tracks schema's non-partition columns, tracks in order of their
    first row in the file, frames ascending within a track.
    """
    clean = clean_tracks(df, rep, location, heading_cols)
    if clean is not None:
        return clean
    present = set(df.columns)
    df = ensure_columns(df, {**BASE_DTYPES, **{c: F64 for c in heading_cols}})
    df = apply_rejects(df, rep, [
        ("missing_track_id", pl.col("track_id").is_null() | ~pl.col("track_id").str.contains(r"\S")),  # only spaces
        ("invalid_frame", pl.col("frame_id").is_null()),
        ("invalid_timestamp", ~finite("timestamp_ms")),
        ("invalid_xy", ~finite("x") | ~finite("y")),
        *bound_rules(rep.dataset, present),
    ])
    start = _track_starts(df)
    in_order = _in_track_order(df, start)  # then no (track, frame) can repeat
    if not in_order:
        df = reject_duplicates(df, rep, ["track_id", "frame_id"])
    df = reject_timestamps(df, rep, in_order, start)
    df = count_empty(df, [c for c in NULLABLE if c in present])
    df = null_invalid(df, [*NULLABLE, *heading_cols])
    raw_t, typ, grp = map_agent_type(df, "agent_type")
    heading = pl.coalesce([pl.col(c) for c in heading_cols]) if heading_cols else pl.lit(None, F64)
    order_flag = pl.lit(False) if in_order else (
        pl.col("frame_id") < pl.col("frame_id").shift(1).over("track_id")).fill_null(False)
    unknown = "unknown_agent_type" if "agent_type" in present else "missing_agent_type_column"
    flags = [order_flag.alias("__rep_frames_out_of_order"), (typ == "unknown").alias(f"__rep_{unknown}"),
             folded_label(df, "agent_type").alias("__rep_agent_type_folded")]
    had = [c for c in heading_cols if c in present]
    if had:  # heading null although the file has a heading column: every cell empty (invalid ones are counted)
        none_invalid = ~pl.any_horizontal([pl.col(f"__rep_invalid_{c}_to_null") for c in had])
        flags.append((heading.is_null() & none_invalid).alias("__rep_empty_heading_to_null"))
    flags += [
        (pl.col(heading_cols[0]).is_null() & pl.col(c).is_not_null()).alias(f"__rep_heading_from_{c}")
        for c in heading_cols[1:]
    ]
    df = df.with_columns(flags)
    df = df.with_columns(
        pl.lit(location).alias("location"), raw_t, typ, grp,
        pl.col("frame_id").alias("frame"), (pl.col("timestamp_ms") / 1000.0).alias("t"), heading.alias("heading"),
    )
    df = count_repairs(df, rep)
    out = schemas.load("tracks").conform(df, exclude_partitions=True)
    if not in_order:
        first = pl.col("__row").min().over("track_id")
        out = out.with_row_index("__row").sort([first, pl.col("frame")]).drop("__row")
    rep.rows_written = out.height
    rep.output_rows = out.height
    return out


def clean_tracks(df: pl.DataFrame, rep: FileReport, location: str, heading_cols: list[str]) -> pl.DataFrame | None:
    """:func:`canonical_tracks` of a file that needs no rejection and no repair, or None (then the general path runs).

    The usual file: every row complete and typed at the first read, no null where a rule rejects or
    repairs it, every value inside the bounds, every label a known type as written, each track's rows
    together with frames ascending, every timestamp on the file's own time line and rising. Decided per
    column, not per row and rule: null counts (kept by polars), one finiteness test and the extremes of
    each numeric column (numpy), the track-id rules on the first row of each run of equal ids (every
    row of a run holds the same id), the labels on their few distinct values, the timestamp rules as in
    :func:`reject_timestamps`. The speed rule holds for every row when it holds for the largest |vx| and
    |vy| together (the rounded square, sum and root are monotonic), else it is computed per row. A
    file that passes gets the same table and report as the general path would give it.
    """
    n = df.height
    present = set(df.columns)
    if n < 2 or "agent_type" not in present or (heading_cols and heading_cols[0] not in present):
        return None
    if df[STRUCTURE].null_count() != n or any(df[c].any() for c in df.columns if c.startswith("__invalid_")):
        return None  # a row short of fields / blank, or a cell that did not parse
    need = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", *[c for c in NULLABLE if c in present]]
    if any(df[c].null_count() for c in need + heading_cols[:1]):
        return None
    b = bounds(rep.dataset)
    arr = {c: df[c].to_numpy() for c in ["timestamp_ms", "x", "y", *NULLABLE, *heading_cols, *ACCEL_DTYPES]
           if c in present}
    for c in ["timestamp_ms", "x", "y", *NULLABLE, *heading_cols]:  # NaN / inf: rejected or set to null
        if c in arr and not np.isfinite(arr[c]).all():  # (a fallback heading's nulls are NaN: not clean either)
            return None
    frame = df["frame_id"].to_numpy()
    if frame.min() < -b.frame_max or frame.max() > b.frame_max or max(np.abs(arr["x"]).max(), np.abs(arr["y"]).max()) > b.xy_max_m:
        return None
    vmax = [np.abs(arr[c]).max() if c in arr else 0.0 for c in ("vx", "vy")]
    if max(vmax) > b.speed_max_mps:
        return None
    if np.sqrt(vmax[0] * vmax[0] + vmax[1] * vmax[1]) > b.speed_max_mps:
        vx, vy = (arr.get(c, np.zeros(n)) for c in ("vx", "vy"))
        if (np.sqrt(vx * vx + vy * vy) > b.speed_max_mps).any():
            return None
    for c in ACCEL_DTYPES:
        if c in arr and (np.abs(arr[c][np.isfinite(arr[c])]) > b.accel_max_mps2).any():
            return None
    for c, lim in (("length", b.length_max_m), ("width", b.width_max_m)):
        if c in arr and (arr[c].min() <= 0 or arr[c].max() > lim):
            return None
    run = df["track_id"].rle_id().to_numpy()  # no null ids here: the runs of equal ids
    start = np.flatnonzero(np.r_[True, run[1:] != run[:-1]])
    blank = df["track_id"].gather(start).str.strip_chars().str.len_bytes().min() == 0  # \s = White_Space
    if blank or not _in_track_order(df, start):
        return None  # an id of spaces only; a track in two runs or frames not ascending (maybe duplicates)
    first = df["agent_type"][0]  # one label in the whole file (the usual case): one comparison per row, no hashing
    labels = [first] if (df["agent_type"] == first).all() else df["agent_type"].unique().to_list()
    if any(RAW_TO_TYPE.get(lab, "unknown") == "unknown" for lab in labels):
        return None  # unknown, or known only once folded: a repair
    step, offset, source, (f, ts, start) = _clock(df, b.step_ms, start)
    if (np.abs(ts - (offset + f * step)) > b.step_tol * step).any():
        return None  # a timestamp off the file's time line
    back = ts[1:] <= ts[:-1]  # every row on the line: the monotonic rule is one comparison per row
    back[start[1:] - 1] = False  # (:func:`_not_monotonic`'s first test)
    if back.any():
        return None
    rep.nominal_step_ms, rep.step_ms, rep.step_source = b.step_ms, step, source
    typ = {lab: RAW_TO_TYPE[lab] for lab in labels}
    grp = {k: TYPE_TO_GROUP[v] for k, v in typ.items()}
    if len(labels) == 1:  # one label in the file: constant columns
        types = [pl.lit(typ[labels[0]]), pl.lit(labels[0]), pl.lit(grp[labels[0]])]
    else:
        types = [pl.col("agent_type").replace_strict(typ, return_dtype=STR), pl.col("agent_type"),
                 pl.col("agent_type").replace_strict(grp, return_dtype=STR)]
    heading = pl.col(heading_cols[0]) if heading_cols else pl.lit(None, F64)
    out = df.select(
        pl.lit(location).alias("location"), "track_id",
        *[e.alias(c) for e, c in zip(types, ["agent_type", "raw_agent_type", "agent_group"])],
        pl.col("frame_id").alias("frame"), (pl.col("timestamp_ms") / 1000.0).alias("t"), "x", "y",
        *[pl.col(c) if c in present else pl.lit(None, F64).alias(c) for c in ("vx", "vy")],
        heading.alias("heading"),
        *[pl.col(c) if c in present else pl.lit(None, F64).alias(c) for c in ("length", "width")],
    )
    want = schemas.load("tracks").polars_schema(exclude_partitions=True)
    if list(out.schema.items()) != list(want.items()):  # the columns above are the schema's, in its order and types: no cast needed
        out = schemas.load("tracks").conform(out, exclude_partitions=True)
    rep.rows_written = rep.output_rows = n
    return out


def time_line(df: pl.DataFrame, nominal_ms: float) -> tuple[float, float, str]:
    """(step_ms, offset_ms, source) of a track file's own clock: timestamp_ms ~ offset + frame_id * step.

    ``df``: rows with finite timestamps, each track's rows together, frames ascending. The step comes from the data:
    (1) the median of the slopes (timestamp difference / frame difference) of the row pairs half a track
    apart (row i and row i + n/2 of a track of n rows): long baselines, so timestamp jitter hardly moves
    them, and a median, so a wild row moves it by at most two pairs (a Theil-Sen estimate on those
    pairs); (2) the offset is the median of timestamp - frame x step; (3) one least-squares fit of
    timestamp on frame over the rows within a quarter step of that line refines both. A step outside
    [0.5, 2] x the dataset's nominal one (too few rows, time running backwards) is not believed: then the
    nominal step is used (``source`` 'nominal', else 'data').
    """
    step, offset, source, _ = _clock(df, nominal_ms)
    return step, offset, source


def _clock(df: pl.DataFrame, nominal_ms: float, start: np.ndarray | None = None):
    """:func:`time_line` and the arrays it used: (step, offset, source, (frame as float, timestamp_ms, first
    row of each track)); ``start``: those first rows when known."""
    start = _track_starts(df) if start is None else start
    f = df["frame_id"].cast(F64).to_numpy()
    ts = df["timestamp_ms"].to_numpy()
    arrays = (f, ts, start)
    a, b = _half_track_pairs(start, df.height)
    fa, fb = f[a], f[b]
    up = fb > fa
    if not up.all():  # (the usual file: frames rise within every track, every pair is kept)
        a, b, fa, fb = a[up], b[up], fa[up], fb[up]
    slopes = (ts[b] - ts[a]) / (fb - fa)
    step = float(pl.Series(slopes).median()) if slopes.size else float("nan")
    if not (0.5 * nominal_ms <= step <= 2.0 * nominal_ms):
        return nominal_ms, float(pl.Series(ts - f * nominal_ms).median()), "nominal", arrays
    offset = float(pl.Series(ts - f * step).median())
    near = np.abs(ts - (offset + f * step)) <= 0.25 * step
    fx, ty = (f, ts) if near.all() else (f[near], ts[near])  # (the usual file: every row near the line)
    if fx.size >= 2 and fx.min() < fx.max():
        fm, tm = fx.mean(), ty.mean()
        k = float(((fx - fm) * (ty - tm)).sum() / ((fx - fm) ** 2).sum())
        if 0.5 * nominal_ms <= k <= 2.0 * nominal_ms:
            step, offset = k, float(tm - k * fm)
    return step, offset, "data", arrays


def _half_track_pairs(start: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (a, b) of the pairs half a track apart: row i and row i + n // 2 of each track of n >= 2
    rows, the tracks contiguous, starting at the rows ``start`` (of ``rows``)."""
    n = np.diff(np.append(start, rows))
    lag = n // 2
    cnt = n - lag  # rows i of a track with i + lag < n ...
    cnt[lag == 0] = 0  # ... of the tracks of >= 2 rows
    first = np.repeat(start - (np.cumsum(cnt) - cnt), cnt)  # ragged arange: start[k] + 0 .. cnt[k] - 1
    a = np.arange(cnt.sum()) + first
    return a, a + np.repeat(lag, cnt)


def _track_starts(df: pl.DataFrame) -> np.ndarray:
    """First row of each run of equal track ids of ``df`` (one per track when its tracks are contiguous)."""
    tid = df["track_id"]
    return np.flatnonzero((tid != tid.shift(1)).fill_null(True).to_numpy())


def _not_monotonic(ts: np.ndarray, off: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Rows whose time ``ts`` is not after that of every earlier row of their track, among the rows not
    ``off`` (those count as -inf); tracks contiguous, starting at the rows ``start``.

    When the kept rows' times rise within every track (the usual case: one comparison per row), no row
    is; otherwise the latest earlier time of each row is a window over each track's run of rows.
    """
    first = np.zeros(ts.size, bool)
    first[start] = True
    run = np.cumsum(first) - 1
    keep = np.flatnonzero(~off)
    same = run[keep[1:]] == run[keep[:-1]]
    if not (same & (ts[keep[1:]] <= ts[keep[:-1]])).any():
        return np.zeros(ts.size, bool)
    kept = pl.DataFrame({"k": np.where(off, -np.inf, ts), "r": run}).with_columns(pl.col("r").set_sorted())
    earlier = kept.select(pl.col("k").cum_max().shift(1).over("r")).to_series().to_numpy()
    return ts <= earlier  # NaN (no earlier row): False


def reject_timestamps(df: pl.DataFrame, rep: FileReport, in_order: bool,
                      start: np.ndarray | None = None) -> pl.DataFrame:
    """Keep the rows whose timestamp can be placed on the file's own time line; count the rest.

    The file's step and offset come from its data (:func:`time_line`; the step is reported beside the
    dataset's nominal one in ``rep``). A row is rejected when its timestamp is more than
    ``bounds.step_tol`` (0.5) of that step away from offset + frame_id x step, i.e. nearer another
    frame's time than its own (``timestamp_frame_mismatch``), or when it does not come after every earlier
    frame of its track (``timestamp_not_monotonic``: time standing still or running backwards while frames
    run forwards). Jitter below half a step, missing frames and a step other than the nominal one
    (a 100 ms export of SinD, whose nominal step is 100.1 ms) are kept. ``start``: the first row of each
    track when ``in_order`` (:func:`_track_starts`), if known.
    """
    b = bounds(rep.dataset)
    rep.nominal_step_ms = b.step_ms
    if df.height == 0:
        return df
    if not in_order:
        df = df.with_row_index("__order").sort(["track_id", "frame_id"], maintain_order=True)
    step, offset, source, (f, ts, start) = _clock(df, b.step_ms, start if in_order else None)
    rep.step_ms, rep.step_source = step, source
    off = np.abs(ts - (offset + f * step)) > b.step_tol * step
    back = _not_monotonic(ts, off, start)
    if off.any() or back.any():
        df = df.with_columns(pl.Series("__off", off), pl.Series("__back", back))
        df = apply_rejects(df, rep, [("timestamp_frame_mismatch", pl.col("__off")),
                                     ("timestamp_not_monotonic", pl.col("__back"))]).drop("__off", "__back")
    if not in_order:
        df = df.sort("__order").drop("__order")
    return df


def _in_track_order(df: pl.DataFrame, start: np.ndarray) -> bool:
    """True when every track's rows are contiguous with strictly increasing frames (``start``: the first
    row of each run of equal track ids, :func:`_track_starts`)."""
    if df.height < 2:
        return True
    if df["track_id"].gather(start).n_unique() != start.size:  # a track id starts two runs
        return False
    f = df["frame_id"].to_numpy()
    back = f[1:] <= f[:-1]
    back[start[1:] - 1] = False  # a new track may start at any frame
    return not back.any()
