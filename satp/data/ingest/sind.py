"""SinD adapter: city folders holding record folders (or one record folder).

Files read per record (names matched case-insensitively): ``Veh_smoothed_tracks.csv``
and ``Ped_smoothed_tracks.csv`` (-> tracks), ``Veh_tracks_meta.csv``
(-> vehicle_meta, CrossType and Signal_Violation_Behavior kept: stripped, raw, and
as the enums ``crossing`` / ``violation`` of :mod:`satp.data.scenario`),
``Ped_tracks_meta.csv`` (-> ped_meta), the traffic-light file
(``Traffic_Lights.csv`` / ``TrafficLight_*.csv`` -> traffic_lights, long
format) and ``recording_metas.csv`` (-> recording_meta). Files a record lacks
are listed in the report's ``records.<d>/<r>.missing``.

record = the record folder's name; location = its parent (city) folder's name,
or 'unknown' when RAW_DIR is itself a record folder. Vehicle heading =
heading_rad (yaw_rad as fallback); pedestrians have null heading.

Traffic lights: columns ``Traffic light N`` (light_kind 'unknown'),
``Vehicle Traffic light N`` and ``Pedestrian Traffic light N``; negative
timestamps are kept; an empty timestamp cell gives t = null (repair
``empty_timestamp_to_null``); an empty/non-integer RawFrameID rejects the row
(``invalid_raw_frame``); an empty state cell omits that light's long row
(repair ``missing_light_state``). Meta tables: empty trackId rejects the row,
duplicated trackId rejects later rows, surrounding whitespace of string values
is stripped (repair ``whitespace_stripped``), unknown class -> 'unknown'.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import polars as pl

from satp.contracts import schemas
from satp.data.ingest.base import (
    Adapter,
    IngestError,
    RawFile,
    RawRecord,
    apply_rejects,
    count_empty,
    count_repairs,
    ensure_columns,
    folded_label,
    map_agent_type,
    read_csv_checked,
    read_header,
    reject_duplicates,
)
from satp.data.ingest.report import FileReport
from satp.data.ingest.tracks import ACCEL_DTYPES, BASE_DTYPES, canonical_tracks
from satp.data.scenario import crossing_expr, violation_expr

F64, I64, STR = pl.Float64, pl.Int64, pl.String

VEH_KNOWN = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "yaw_rad", "heading_rad",
             "length", "width", "ax", "ay", "v_lon", "v_lat", "a_lon", "a_lat"]
PED_KNOWN = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "ax", "ay"]
META_COLS = {"trackId": STR, "initialFrame": I64, "finalFrame": I64, "Frame_nums": I64, "class": STR}
VEH_META_COLS = {**META_COLS, "width": F64, "length": F64, "CrossType": STR, "Signal_Violation_Behavior": STR}
REC_COLS = {
    "RecordingID": ("recording_id", STR), "City": ("city", STR), "Record weekday": ("weekday", STR),
    "Record time period": ("time_period", STR), "Weather": ("weather", STR),
    "Raw frame rate": ("raw_frame_rate", F64), "Record duration": ("duration", STR), "Tps_num": ("tps_num", I64),
    **{k: (f"n_{k}", I64) for k in ["car", "truck", "bus", "bicycle", "motorcycle", "tricycle", "pedestrian"]},
}
LIGHT_RE = re.compile(r"^\s*(?:(vehicle|pedestrian)\s+)?traffic\s*light\s*(\d+)\s*$", re.IGNORECASE)

#: kind -> (file-name test, description used in "missing")
FILE_KINDS: dict[str, tuple[re.Pattern, str]] = {
    "veh_tracks": (re.compile(r"^veh_smoothed_tracks\.csv$", re.I), "Veh_smoothed_tracks.csv"),
    "ped_tracks": (re.compile(r"^ped_smoothed_tracks\.csv$", re.I), "Ped_smoothed_tracks.csv"),
    "veh_meta": (re.compile(r"^veh_tracks_meta\.csv$", re.I), "Veh_tracks_meta.csv"),
    "ped_meta": (re.compile(r"^ped_tracks_meta\.csv$", re.I), "Ped_tracks_meta.csv"),
    "lights": (re.compile(r"^traffic_?lights?.*\.csv$", re.I), "traffic-light file (Traffic_Lights.csv / TrafficLight_*.csv)"),
    "recording": (re.compile(r"^recording_metas?\.csv$", re.I), "recording_metas.csv"),
}


def _classify(folder: Path) -> dict[str, list[Path]]:
    found: dict[str, list[Path]] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() or p.is_symlink():  # a link that loops or dangles is read, and fails: fatal, as INTERACTION's
            for kind, (pat, _) in FILE_KINDS.items():
                if pat.match(p.name):
                    found.setdefault(kind, []).append(p)
    return found


class SindAdapter(Adapter):
    dataset = "sind"

    def discover(self, raw_dir: Path) -> list[RawRecord]:
        """Record folders = folders (RAW_DIR, or up to two levels below) holding a SinD file."""
        raw_dir = Path(raw_dir)
        if not raw_dir.is_dir():
            raise IngestError(f"{raw_dir}: not a directory")
        cands = [raw_dir] + sorted(p for p in raw_dir.glob("*") if p.is_dir()) + sorted(p for p in raw_dir.glob("*/*") if p.is_dir())
        recs, seen = [], {}
        for folder in cands:
            if any(part.startswith(".") for part in folder.relative_to(raw_dir).parts):
                continue
            found = _classify(folder)
            if not found:
                continue
            rid = folder.name
            if rid in seen:
                raise IngestError(f"{folder}: record id '{rid}' also used by {seen[rid]}")
            seen[rid] = folder
            loc = "unknown" if folder == raw_dir else folder.parent.name
            files = [RawFile(k, ps[0]) for k, ps in found.items()]
            ignored = [str(p.relative_to(raw_dir)) for ps in found.values() for p in ps[1:]]
            missing = [desc for k, (_, desc) in FILE_KINDS.items() if k not in found]
            recs.append(RawRecord(rid, loc, sorted(files, key=lambda f: f.kind), missing, ignored))
        if not recs:
            raise IngestError(f"{raw_dir}: no SinD files found (expected e.g. City/record/Veh_smoothed_tracks.csv)")
        return recs

    def read(self, rec: RawRecord, f: RawFile, rep: FileReport) -> Iterator[tuple[str, pl.DataFrame]]:
        if f.kind in ("veh_tracks", "ped_tracks"):
            yield "tracks", read_tracks(f.path, rep, rec.location, vehicle=f.kind == "veh_tracks")
        elif f.kind in ("veh_meta", "ped_meta"):
            table = "vehicle_meta" if f.kind == "veh_meta" else "ped_meta"
            yield table, read_meta(f.path, rep, rec.location, table)
        elif f.kind == "lights":
            yield "traffic_lights", read_lights(f.path, rep, rec.location)
        elif f.kind == "recording":
            yield "recording_meta", read_recording(f.path, rep, rec.location)


def _empty(table: str) -> pl.DataFrame:
    return pl.DataFrame(schema=schemas.load(table).polars_schema(exclude_partitions=True))


def read_tracks(path: Path, rep: FileReport, location: str, vehicle: bool) -> pl.DataFrame:
    """A SinD Veh_/Ped_smoothed_tracks.csv -> canonical tracks rows."""
    heading = ["heading_rad", "yaw_rad"] if vehicle else []
    dtypes = {**BASE_DTYPES, **{c: F64 for c in heading}, **ACCEL_DTYPES}
    required = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy"]
    required += ["length", "width"] if vehicle else []
    unused = {c: F64 for c in ("v_lon", "v_lat", "a_lon", "a_lat")} if vehicle else {}  # read, not kept
    df = read_csv_checked(path, rep, dtypes, required, VEH_KNOWN if vehicle else PED_KNOWN, unused)
    if df is None:
        return _empty("tracks")
    rep.missing_optional_columns = [c for c in heading if c not in df.columns]
    return canonical_tracks(df, rep, location, heading)


def _strip(df: pl.DataFrame, cols: list[str]) -> pl.DataFrame:
    """Strip surrounding whitespace of string ``cols``; flag rows that changed."""
    changed = pl.any_horizontal([(pl.col(c).str.strip_chars() != pl.col(c)).fill_null(False) for c in cols])
    return df.with_columns(changed.alias("__rep_whitespace_stripped"), *[pl.col(c).str.strip_chars() for c in cols])


def read_meta(path: Path, rep: FileReport, location: str, table: str) -> pl.DataFrame:
    """Veh_tracks_meta.csv / Ped_tracks_meta.csv -> vehicle_meta / ped_meta rows."""
    dtypes = VEH_META_COLS if table == "vehicle_meta" else META_COLS
    df = read_csv_checked(path, rep, dtypes, ["trackId", "class"], list(dtypes))
    if df is None:
        return _empty(table)
    rep.missing_optional_columns = [c for c in dtypes if c not in df.columns]
    had_num = [c for c in dtypes if dtypes[c] != STR and c in df.columns]
    df = ensure_columns(df, dtypes)
    df = apply_rejects(df, rep, [("missing_track_id", pl.col("trackId").is_null() | (pl.col("trackId").str.strip_chars() == ""))])
    if table == "vehicle_meta":  # the raw strings as in the file, before stripping (e.g. "yellow-light running ")
        df = df.with_columns(pl.col("CrossType").alias("cross_type_raw"),
                             pl.col("Signal_Violation_Behavior").alias("signal_violation_raw"))
    df = _strip(df, ["trackId"] + [c for c in ("CrossType", "Signal_Violation_Behavior") if c in dtypes])
    df = reject_duplicates(df, rep, ["trackId"])
    df = count_empty(df, had_num, "empty_number_to_null")
    raw_c, typ, grp = map_agent_type(df, "class")
    bad_num = [c for c in dtypes if dtypes[c] != STR]
    df = df.with_columns(
        pl.lit(location).alias("location"), pl.col("trackId").alias("track_id"), raw_c.alias("raw_class"), typ, grp,
        pl.col("initialFrame").alias("initial_frame"), pl.col("finalFrame").alias("final_frame"),
        pl.col("Frame_nums").alias("frame_nums"), (typ == "unknown").alias("__rep_unknown_agent_type"),
        folded_label(df, "class").alias("__rep_agent_type_folded"),
        pl.any_horizontal([pl.col(f"__invalid_{c}") for c in bad_num]).alias("__rep_invalid_number_to_null"),
        *([pl.col("CrossType").alias("cross_type"), pl.col("Signal_Violation_Behavior").alias("signal_violation_behavior"),
           crossing_expr("CrossType").alias("crossing"), violation_expr("Signal_Violation_Behavior").alias("violation")]
          if table == "vehicle_meta" else []),
    )
    df = count_repairs(df, rep)
    out = schemas.load(table).conform(df, exclude_partitions=True).sort("track_id")
    rep.rows_written = rep.output_rows = out.height
    return out


def light_columns(path: Path, header: list[str]) -> dict[str, tuple[str, int]]:
    """Light column name -> (light_kind, light_id) for all three real layouts."""
    out = {}
    for c in header:
        m = LIGHT_RE.match(c)
        if m:
            out[c] = ((m.group(1) or "unknown").lower(), int(m.group(2)))
    if not out:
        raise IngestError(f"{path}: line 1 (header): no 'Traffic light N' / 'Vehicle Traffic light N' / "
                          f"'Pedestrian Traffic light N' column; header is {header}")
    return out


def read_lights(path: Path, rep: FileReport, location: str) -> pl.DataFrame:
    """A SinD traffic-light file (wide: one column per light) -> long traffic_lights rows."""
    header = read_header(path)
    lights = light_columns(path, header) if header else {}
    dtypes = {"RawFrameID": I64, "timestamp(ms)": F64, **{c: I64 for c in lights}}
    df = read_csv_checked(path, rep, dtypes, ["RawFrameID", "timestamp(ms)"], list(dtypes))
    if df is None:
        return _empty("traffic_lights")
    df = apply_rejects(df, rep, [("invalid_raw_frame", pl.col("RawFrameID").is_null())])
    ts = pl.col("timestamp(ms)")
    df = df.with_columns(
        (ts.is_null() | ~ts.is_finite()).alias("__rep_empty_timestamp_to_null"),
        pl.any_horizontal([pl.col(c).is_null() for c in lights]).alias("__rep_missing_light_state"),
        pl.when(ts.is_finite()).then(ts / 1000.0).otherwise(None).alias("t"),
    )
    wide = count_repairs(df.rename({"RawFrameID": "raw_frame"}), rep)
    rep.rows_written = wide.height
    kinds = pl.DataFrame({"column": list(lights), "light_kind": [k for k, _ in lights.values()],
                          "light_id": [i for _, i in lights.values()]})
    long = (wide.unpivot(on=list(lights), index=["raw_frame", "t"], variable_name="column", value_name="state")
            .filter(pl.col("state").is_not_null()).join(kinds, on="column", how="left")
            .with_columns(pl.lit(location).alias("location")))
    out = schemas.load("traffic_lights").conform(long, exclude_partitions=True).sort(["raw_frame", "light_kind", "light_id"])
    rep.output_rows = out.height
    return out


def read_recording(path: Path, rep: FileReport, location: str) -> pl.DataFrame:
    """recording_metas.csv -> recording_meta rows (duration '1201.6s' -> 1201.6 s)."""
    dtypes = {k: t for k, (_, t) in REC_COLS.items()}
    df = read_csv_checked(path, rep, dtypes, ["RecordingID"], list(dtypes))
    if df is None:
        return _empty("recording_meta")
    rep.missing_optional_columns = [c for c in dtypes if c not in df.columns]
    had_num = [c for c in dtypes if c in df.columns and (dtypes[c] != STR or c == "Record duration")]
    df = ensure_columns(df, dtypes)
    df = apply_rejects(df, rep, [])
    df = count_empty(df, had_num, "empty_number_to_null")
    dur = pl.col("Record duration").str.strip_chars().str.strip_suffix("s").cast(F64, strict=False)
    df = df.with_columns(
        (pl.col("Record duration").is_not_null() & dur.is_null()).alias("__rep_invalid_duration_to_null"),
        pl.any_horizontal([pl.col(f"__invalid_{c}") for c in dtypes]).alias("__rep_invalid_number_to_null"),
        dur.alias("Record duration"),
    ).rename({k: v for k, (v, _) in REC_COLS.items()})
    df = count_repairs(df.with_columns(pl.lit(location).alias("location")), rep)
    out = schemas.load("recording_meta").conform(df, exclude_partitions=True)
    rep.rows_written = rep.output_rows = out.height
    return out
