"""INTERACTION adapter: ``recorded_trackfiles/<scenario>/{vehicle,pedestrian}_tracks_NNN.csv``.

RAW_DIR may be the release root (holding ``recorded_trackfiles/``), the
``recorded_trackfiles`` folder itself, or a single scenario folder. Hidden
scenario folders (``.TestScenarioForScripts``, the official toy scenario) are
skipped unless given directly. record = ``<scenario>_<NNN>`` (leading dots
stripped), location = scenario. Heading = psi_rad for vehicles, null for
pedestrians (whose files have no psi_rad / length / width). ``agent_type`` is
optional (older releases and many copies lack it): without it every row gets
agent_type 'unknown' with an empty ``raw_agent_type``, the file lists it in
``missing_optional_columns`` and its rows count as the repair
``missing_agent_type_column``. Bad-input policy: :mod:`satp.data.ingest.base`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import polars as pl

from satp.data.ingest.base import Adapter, IngestError, RawFile, RawRecord, read_csv_checked
from satp.data.ingest.report import FileReport
from satp.data.ingest.sind import _empty
from satp.data.ingest.tracks import BASE_DTYPES, canonical_tracks

FILE_RE = re.compile(r"^(vehicle|pedestrian)_tracks_(\d+)\.csv$")
VEH_COLS = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width"]
PED_COLS = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy"]
OPTIONAL = ["agent_type"]


def _scenario_dirs(raw_dir: Path) -> list[Path]:
    if any(FILE_RE.match(p.name) for p in raw_dir.glob("*.csv")):
        return [raw_dir]
    root = raw_dir / "recorded_trackfiles" if (raw_dir / "recorded_trackfiles").is_dir() else raw_dir
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


class InteractionAdapter(Adapter):
    dataset = "interaction"

    def discover(self, raw_dir: Path) -> list[RawRecord]:
        raw_dir = Path(raw_dir)
        if not raw_dir.is_dir():
            raise IngestError(f"{raw_dir}: not a directory")
        recs = []
        for scen in _scenario_dirs(raw_dir):
            groups: dict[str, dict[str, Path]] = {}
            for p in sorted(scen.glob("*.csv")):
                m = FILE_RE.match(p.name)
                if m:
                    groups.setdefault(m.group(2), {})[m.group(1)] = p
            name = scen.name.lstrip(".")
            for num, kinds in sorted(groups.items()):
                files = [RawFile(f"{k}_tracks", p) for k, p in sorted(kinds.items())]
                missing = [f"{k}_tracks_{num}.csv" for k in ("vehicle", "pedestrian") if k not in kinds]
                recs.append(RawRecord(f"{name}_{num}", name, files, missing))
        if not recs:
            raise IngestError(f"{raw_dir}: no INTERACTION files found (expected recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv)")
        return recs

    def read(self, rec: RawRecord, f: RawFile, rep: FileReport) -> Iterator[tuple[str, pl.DataFrame]]:
        vehicle = f.kind == "vehicle_tracks"
        dtypes = {**BASE_DTYPES, "psi_rad": pl.Float64} if vehicle else dict(BASE_DTYPES)
        cols = VEH_COLS if vehicle else PED_COLS
        df = read_csv_checked(f.path, rep, dtypes, [c for c in cols if c not in OPTIONAL], cols)
        if df is None:
            yield "tracks", _empty("tracks")
            return
        rep.missing_optional_columns = [c for c in OPTIONAL if c not in df.columns]
        yield "tracks", canonical_tracks(df, rep, rec.location, ["psi_rad"] if vehicle else [])
