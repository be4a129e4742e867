"""Resample the canonical tracks onto a fixed time grid (default 2 Hz).

Every track is sampled at t = k / hz seconds (k integer) of its record's clock
by linear interpolation between the two neighbouring raw samples: x, y (m), vx,
vy (m/s) linearly; heading (rad) along the shorter arc and wrapped to
(-pi, pi]; length, width (m) and the agent labels carried from the earlier
neighbour. Nothing is extrapolated: only grid times within
[first raw t, last raw t] of a track are produced, and a grid time whose two
neighbours are more than ``max_gap`` seconds apart is dropped (no
interpolation across gaps). A grid time equal to a raw time takes that
sample's values. Output: ``DATA_DIR/tracks_2hz/dataset=<d>/record=<r>/part-0.parquet``
in the tracks schema with frame = k and t = k / hz, written as one atomic
folder swap with ``tracks_2hz/manifest.json``, holding the data folder's lock
(:mod:`satp.locks`).

Columnar: per record one polars ``join_asof`` backward and one forward; no
Python loop over rows or frames. :func:`resample_step` is the same resampling
in numpy for tracks with at most two samples (the online predictor's step). ``backend`` / ``workers``: the records in
worker processes (:func:`satp.parallel.map_records`), each writing its own
partition into the staging folder; same output as the default serial loop.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts import schemas
from satp.console import progress
from satp.io import atomic_path, code_version, make_manifest, manifest_matches, tree_hash, write_json, write_parquet
from satp.data.ingest.stage import to_arrow
from satp.data.lock import data_folder
from satp.contracts.tables import partition_path, partition_values
from satp.parallel import check_backend, is_serial, map_records

OUT_TABLE = "tracks_2hz"
CARRY = ["location", "agent_type", "raw_agent_type", "agent_group", "length", "width"]
LINEAR = ["x", "y", "vx", "vy"]
STRINGS = ["location", "track_id", "agent_type", "raw_agent_type", "agent_group"]


def _wrap(a: pl.Expr) -> pl.Expr:
    """Angle wrapped to (-pi, pi]."""
    return pl.arctan2(a.sin(), a.cos())


def resample_frame(df: pl.DataFrame, hz: float = 2.0, max_gap: float = 0.5) -> pl.DataFrame:
    """Resample one record's tracks rows (tracks schema, without partitions) to ``hz``.

    ``df``: rows with track_id, t (s), x, y, vx, vy, heading and the carried
    columns. Returns tracks-schema rows (frame = k, t = k / hz) sorted by
    (track_id, frame).
    """
    cols = schemas.load("tracks").polars_schema(exclude_partitions=True)
    if df.height == 0:
        return pl.DataFrame(schema=cols)
    raw = df.select("track_id", "t", *LINEAR, "heading", *CARRY).sort("t")
    span = raw.group_by("track_id").agg(pl.col("t").min().alias("t0"), pl.col("t").max().alias("t1"))
    # candidate grid indices floor(t0 hz) .. ceil(t1 hz): one wider than the span on each side, so that a first
    # (last) sample lying exactly on a grid time t_k = k * (1 / hz) is never lost when t0 * hz rounds just above
    # (t1 * hz just below) the integer k (10 Hz: t0 = 12.700000000000001 s = 127 * 0.1, t0 * 10 = 127.00000000000001);
    # the as-of rule below drops the candidates outside [t0, t1] (no extrapolation)
    grid = (
        span.select("track_id", pl.int_ranges((pl.col("t0") * hz).floor().cast(pl.Int64),
                                             (pl.col("t1") * hz).ceil().cast(pl.Int64) + 1).alias("frame"))
        .explode("frame").drop_nulls("frame")
        .with_columns(grid_time(pl.col("frame"), hz).alias("t")).sort("t")
    )
    prev = raw.rename({c: f"{c}_0" for c in raw.columns if c != "track_id"}).with_columns(pl.col("t_0").alias("t"))
    nxt = raw.select("track_id", "t", *LINEAR, "heading").rename({c: f"{c}_1" for c in ["t", *LINEAR, "heading"]})
    nxt = nxt.with_columns(pl.col("t_1").alias("t"))
    j = grid.join_asof(prev, on="t", by="track_id", strategy="backward", check_sortedness=False)
    j = j.join_asof(nxt, on="t", by="track_id", strategy="forward", check_sortedness=False)
    j = j.filter(pl.col("t_0").is_not_null() & pl.col("t_1").is_not_null() & (pl.col("t_1") - pl.col("t_0") <= max_gap + 1e-9))
    dt = pl.col("t_1") - pl.col("t_0")
    w = pl.when(dt > 0).then(((pl.col("t") - pl.col("t_0")) / dt).clip(0.0, 1.0)).otherwise(0.0)
    dh = _wrap(pl.col("heading_1") - pl.col("heading_0"))
    out = j.with_columns(
        *[(pl.col(f"{c}_0") + w * (pl.col(f"{c}_1") - pl.col(f"{c}_0"))).alias(c) for c in LINEAR],
        _wrap(pl.col("heading_0") + w * dh).alias("heading"),
        *[pl.col(f"{c}_0").alias(c) for c in CARRY],
    )
    return schemas.load("tracks").conform(out, exclude_partitions=True).sort(["track_id", "frame"])


def grid_time(k, hz: float):
    """Grid time t_k = k * (1 / hz) s of grid index ``k`` (a polars expression or a numpy array).

    One formula for the offline and the online resampler: polars evaluates ``k / hz`` as ``k * (1 / hz)``
    and numpy divides, which differ in the last bit for hz = 10 (127 / 10 = 12.7, 127 * 0.1 =
    12.700000000000001); at 2 Hz both are exact.
    """
    return k * (1.0 / hz)


def _wrap_np(a: np.ndarray) -> np.ndarray:
    """Angle wrapped to (-pi, pi] (:func:`_wrap` in numpy)."""
    return np.arctan2(np.sin(a), np.cos(a))


def resample_step(t_a: np.ndarray, a: dict[str, np.ndarray], t_b: np.ndarray, b: dict[str, np.ndarray],
                  hz: float, max_gap: float, k_lo: int, k_hi: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """:func:`resample_frame` of tracks with at most two raw samples each, in numpy (the online step).

    Track i has a sample ``b`` at ``t_b[i]`` and, when ``t_a[i]`` is not NaN, an
    earlier one ``a`` at ``t_a[i]``; ``a`` and ``b`` map x, y, vx, vy, heading
    to (n,) arrays. The same grid, as-of matching, gap rule and arithmetic as
    :func:`resample_frame` on those rows (tested equal: bit for bit, headings to
    1e-15 rad, where numpy's and polars' sin / cos / atan2 may differ in the last
    bit), for the grid indices in [k_lo, k_hi] only.

    Returns (track (m,) index into the n tracks, frame (m,) grid index k, values: x, y, vx, vy,
    heading (m,) and ``prev`` (m,) bool, True where the values' earlier neighbour is ``a``,
    whose labels a carried column takes); rows ordered by (track, frame).
    """
    has_a = ~np.isnan(t_a)
    first = np.where(has_a, t_a, t_b)
    lo = np.maximum(np.floor(first * hz), k_lo).astype(np.int64)  # candidates, as resample_frame's
    hi = np.minimum(np.ceil(t_b * hz), k_hi).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)
    track = np.repeat(np.arange(len(t_b)), n)
    frame = lo[track] + (np.arange(len(track)) - np.repeat(np.cumsum(n) - n, n))
    t = grid_time(frame, hz)
    ta, tb, ha = t_a[track], t_b[track], has_a[track]
    # backward as-of: the latest sample at or before t; forward: the earliest at or after t
    prev_b, prev_a = tb <= t, ~(tb <= t) & ha & (ta <= t)
    next_a = ha & (ta >= t)
    next_b = ~next_a & (tb >= t)
    t0, t1 = np.where(prev_b, tb, ta), np.where(next_a, ta, tb)
    ok = (prev_b | prev_a) & (next_a | next_b) & (t1 - t0 <= max_gap + 1e-9)
    track, frame, t, t0, t1 = track[ok], frame[ok], t[ok], t0[ok], t1[ok]
    prev_a, next_a = prev_a[ok], next_a[ok]
    dt = t1 - t0
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(dt > 0, np.clip((t - t0) / np.where(dt > 0, dt, 1.0), 0.0, 1.0), 0.0)
    v0 = {c: np.where(prev_a, a[c][track], b[c][track]) for c in (*LINEAR, "heading")}
    v1 = {c: np.where(next_a, a[c][track], b[c][track]) for c in (*LINEAR, "heading")}
    out = {c: v0[c] + w * (v1[c] - v0[c]) for c in LINEAR}
    out["heading"] = _wrap_np(v0["heading"] + w * _wrap_np(v1["heading"] - v0["heading"]))
    out["prev"] = prev_a
    return track, frame, out


def resample(data_dir: str | Path, hz: float = 2.0, max_gap: float = 0.5, force: bool = False,
             wait: bool | float = False, backend: str = "local", workers: int = 1) -> dict:
    """Resample ``DATA_DIR/tracks`` to ``DATA_DIR/tracks_2hz`` (hz in Hz, max_gap in s).

    Returns {records, rows_in, rows_out, hz, max_gap, skipped}. Skips when
    ``tracks_2hz/manifest.json`` matches the input tracks' hash and parameters.
    ``wait``: when another process is writing ``data_dir``, wait for it (True,
    or at most that many seconds) instead of raising
    :class:`satp.locks.FolderBusy`. ``backend`` / ``workers``: where the records are resampled
    (:func:`satp.parallel.map_records`; default: one after the other in this process).
    """
    data_dir = Path(data_dir)
    if hz <= 0 or max_gap <= 0:
        raise ValueError(f"hz ({hz}) and max_gap ({max_gap}) must be positive")
    check_backend(backend, workers)
    if not (data_dir / "tracks").is_dir():
        raise FileNotFoundError(f"{data_dir / 'tracks'}: no tracks partitions; run `satp ingest` first")
    with data_folder(data_dir, wait=wait):
        return _resample(data_dir, hz, max_gap, force, backend, workers)


def _resample_record(task) -> tuple[int, int]:
    """Resample one record's partition ``f`` into ``tmp``; (rows in, rows out)."""
    f, data_dir, tmp, hz, max_gap, version = task
    src = data_dir / "tracks"
    params = {"hz": hz, "max_gap": max_gap}
    ds, rec = partition_values(f.parent, src).values()  # decoded; partition_path encodes again
    df = pl.read_parquet(f, hive_partitioning=False)
    out = resample_frame(df, hz, max_gap)
    arrow = to_arrow(out, schemas.load("tracks").arrow_schema(exclude_partitions=True))
    write_parquet(arrow, partition_path(tmp, dataset=ds, record=rec), use_dictionary=STRINGS,
                  metadata={"satp_table": OUT_TABLE, "params": params, "satp_version": version,
                            "source": f.relative_to(data_dir).as_posix()})
    return df.height, out.height


def _resample(data_dir: Path, hz: float, max_gap: float, force: bool, backend: str = "local",
              workers: int = 1) -> dict:
    src, dst = data_dir / "tracks", data_dir / OUT_TABLE
    files = sorted(src.glob("dataset=*/record=*/part-0.parquet"))
    if not files:
        raise FileNotFoundError(f"{src}: no tracks partitions; run `satp ingest` first")
    params = {"hz": hz, "max_gap": max_gap}
    manifest = make_manifest("resample", {"tracks": tree_hash(src)}, params)
    if not force and manifest_matches(dst / "manifest.json", manifest):
        return {**_read_summary(dst), "skipped": True}
    summary = {"records": 0, "rows_in": 0, "rows_out": 0, "hz": hz, "max_gap": max_gap}
    with atomic_path(dst) as tmp:
        tasks = [(f, data_dir, tmp, hz, max_gap, code_version()) for f in files]
        if is_serial(backend, workers):
            rows = (_resample_record(t) for t in progress(tasks, desc="resample", unit="record",
                                                           disable=len(files) < 2))
        else:
            rows = map_records(_resample_record, tasks, backend=backend, workers=workers)
        for rows_in, rows_out in rows:
            summary["records"] += 1
            summary["rows_in"] += rows_in
            summary["rows_out"] += rows_out
        manifest["summary"] = summary
        write_json(tmp / "manifest.json", manifest)
    return {**summary, "skipped": False}


def _read_summary(dst: Path) -> dict:
    from satp.io import read_json

    return read_json(dst / "manifest.json").get("summary", {})


__all__ = ["resample", "resample_frame"]
