"""INTERACTION adapter, atomic kill -9 behaviour and integration on ../shared/data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

from satp.data.ingest import ingest_interaction, ingest_sind
from satp.contracts.tables import scan
from tests.data.test_ingest_sind import write, write_sind

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
VEH = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
PED = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\n"


def test_interaction_records_and_types(tmp_path):
    s = tmp_path / "raw" / "recorded_trackfiles" / "DR_X"
    write(s / "vehicle_tracks_000.csv", VEH + "1,1,100,car,1.5,2,3,4,0.25,4,2\n2,1,100,truck_bus,0,0,0,0,0,9,3\n")
    write(s / "pedestrian_tracks_000.csv", PED + "P1,1,100,pedestrian/bicycle,5,6,1,1\n")
    write(s / "vehicle_tracks_001.csv", VEH + "1,5,500,car,1,1,0,0,0,4,2\n")
    write(tmp_path / "raw" / "recorded_trackfiles" / ".Toy" / "vehicle_tracks_000.csv", VEH + "1,1,100,car,1,1,0,0,0,4,2\n")
    out = ingest_interaction(tmp_path / "raw", tmp_path / "data")
    assert out["records"] == 2 and out["rows_written"] == 4
    df = scan(tmp_path / "data" / "tracks").collect().sort("record", "track_id")
    assert df["record"].to_list() == ["DR_X_000"] * 3 + ["DR_X_001"]
    assert set(df["location"]) == {"DR_X"}
    r = df.row(0, named=True)
    assert (r["t"], r["x"], r["heading"], r["length"], r["agent_group"]) == (0.1, 1.5, 0.25, 4.0, "small_vehicle")
    assert df.select("agent_type", "agent_group").rows()[1:3] == [("truck_bus", "big_vehicle"), ("pedestrian_bicycle", "pedestrian")]
    assert df.row(2, named=True)["heading"] is None
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())
    assert rep["records"]["interaction/DR_X_001"]["missing"] == ["pedestrian_tracks_001.csv"]
    # a single scenario folder given directly
    out2 = ingest_interaction(s, tmp_path / "d2")
    assert out2["records"] == 2


KILLER = """
import os, sys
import satp.data.ingest.stage as st
orig = st.Stage.write
def write(self, *a, **k):
    orig(self, *a, **k)
    os._exit(137)  # like kill -9 right after the first partition was written
st.Stage.write = write
from satp.data.ingest import ingest_sind
ingest_sind(sys.argv[1], sys.argv[2])
"""


def test_kill_leaves_nothing_partial_and_rerun_completes(tmp_path):
    raw = tmp_path / "raw"
    write_sind(raw, rec="r1")
    write_sind(raw, rec="r2")
    data = tmp_path / "data"
    ingest_sind(raw, data)
    before = {p.relative_to(data): p.read_bytes() for p in data.glob("tracks/**/*.parquet")}
    write_sind(raw, rec="r3")  # new input, then a run killed mid-way
    p = subprocess.run([sys.executable, "-c", KILLER, str(raw), str(data)], cwd=Path(__file__).resolve().parents[2])
    assert p.returncode == 137
    after = {p.relative_to(data): p.read_bytes() for p in data.glob("tracks/**/*.parquet")}
    assert after == before  # old tables intact, nothing of the killed run visible
    assert list(data.glob(".ingest-sind.tmp-*"))  # its staging folder is hidden beside the tables
    assert scan(data / "tracks").collect()["record"].unique().sort().to_list() == ["r1", "r2"]
    ingest_sind(raw, data)
    assert not list(data.glob(".ingest-sind.tmp-*"))
    assert scan(data / "tracks").collect()["record"].unique().sort().to_list() == ["r1", "r2", "r3"]


needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data not present")


def _csv_rows(path: Path) -> int:
    with open(path, "rb") as fh:
        return sum(1 for _ in fh) - 1


@needs_shared
def test_real_sind(tmp_path):
    out = ingest_sind(SHARED / "sind", tmp_path)
    rep = json.loads((tmp_path / "ingest_report.json").read_text())
    for key, f in rep["files"].items():
        assert f["rows_read"] == _csv_rows(SHARED / "sind" / f["path"]) == f["rows_written"] + f["rows_rejected"], key
    tr = scan(tmp_path / "tracks").collect()
    assert tr.height == 10451 + 15453 and out["rows_rejected"] == 0
    assert set(tr["agent_type"]) == {"pedestrian"} and set(tr["location"]) == {"Changchun", "Chongqing"}
    tl = scan(tmp_path / "traffic_lights").collect()
    kinds = tl.group_by("record", "light_kind").agg(pl.col("light_id").n_unique()).sort("record", "light_kind").rows()
    assert kinds == [("6_22_NR_1", "pedestrian", 4), ("6_22_NR_1", "vehicle", 4), ("8_2_1", "unknown", 8),
                     ("changchun_pudong_507_009", "vehicle", 2)]
    assert tl.filter(pl.col("t") < 0).height > 0
    vm = scan(tmp_path / "vehicle_meta").collect()
    assert vm.height == 611 and vm["cross_type"].null_count() == 0
    assert vm.group_by("signal_violation_behavior").len().sort("len")["len"].to_list() == [15, 101, 495]
    assert dict(vm.group_by("agent_type").len().rows()) == {"car": 268, "bicycle": 131, "motorcycle": 171,
                                                            "tricycle": 33, "truck": 4, "bus": 4}
    assert "Veh_smoothed_tracks.csv" in rep["records"]["sind/8_2_1"]["missing"]


@needs_shared
def test_real_interaction(tmp_path):
    ingest_interaction(SHARED / "interaction", tmp_path)
    tr = scan(tmp_path / "tracks").collect()
    assert tr.height == 11939 + 740 and set(tr["record"]) == {"DR_DEU_Roundabout_OF_000"}
    assert tr.filter(pl.col("track_id").str.starts_with("P"))["agent_type"].unique().to_list() == ["pedestrian_bicycle"]
    assert tr["agent_type"].is_in(["unknown"]).sum() == 0


def test_scenario_without_pedestrians_gives_one_line(tmp_path, capsys):
    """A scenario with no pedestrian file at all (INTERACTION GL, EP0) says so once, not once per recording;
    a file one recording alone lacks keeps that recording's own line; the report lists every record's."""
    gl = tmp_path / "raw" / "recorded_trackfiles" / "DR_GL"
    for n in range(4):
        write(gl / f"vehicle_tracks_{n:03d}.csv", VEH + f"1,1,100,car,{n},2,3,4,0.25,4,2\n")
    of = tmp_path / "raw" / "recorded_trackfiles" / "DR_OF"
    write(of / "vehicle_tracks_000.csv", VEH + "1,1,100,car,1,2,3,4,0.25,4,2\n")
    write(of / "pedestrian_tracks_000.csv", PED + "P1,1,100,pedestrian/bicycle,5,6,1,1\n")
    write(of / "vehicle_tracks_001.csv", VEH + "1,1,100,car,1,2,3,4,0.25,4,2\n")
    out = ingest_interaction(tmp_path / "raw", tmp_path / "data")
    assert out["records"] == 6 and out["rows_written"] == 7
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("note: interaction")]
    assert lines == [
        "note: interaction DR_GL: 4 of 4 records have no pedestrian_tracks_NNN.csv (DR_GL_000 .. DR_GL_003); "
        "ingested tracks (every record's missing files: ingest_report.json)",
        "note: interaction record DR_OF_001: missing pedestrian_tracks_001.csv; ingested tracks",
    ]
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())
    assert [rep["records"][f"interaction/DR_GL_{n:03d}"]["missing"] for n in range(4)] == [
        [f"pedestrian_tracks_{n:03d}.csv"] for n in range(4)]


def test_two_records_in_flight_write_what_one_at_a_time_writes(tmp_path, monkeypatch, capsys):
    """The serial ingest works on READ_AHEAD records at once (threads): the same Parquet bytes, partition
    list, report and terminal lines as one record after the other; a strict error names its record and
    nothing is committed."""
    import satp.data.ingest as ingest

    s = tmp_path / "raw" / "DR_X"
    rows = "".join(f"{t},{f},{f * 100},car,{f * 0.5 + t},{t},1,0,0,4,2\n" for t in range(1, 4) for f in range(1, 30))
    for n in range(6):
        write(s / f"vehicle_tracks_{n:03d}.csv", VEH + rows)
    write(s / "vehicle_tracks_002.csv", VEH + rows + "2,5,500,car,9,9,1,0,0,4,2\n")  # (track 2, frame 5) twice
    write(s / "vehicle_tracks_004.csv", VEH + rows.replace("3,7,700,", "3,7,70000,"))  # off its time line
    got = {}
    for n in (1, 2):
        monkeypatch.setattr(ingest, "READ_AHEAD", n)
        data = tmp_path / f"data{n}"
        out = ingest_interaction(tmp_path / "raw", data)
        lines = capsys.readouterr().err.splitlines()
        parts = {p.relative_to(data).as_posix(): p.read_bytes() for p in sorted(data.glob("*/**/*.parquet"))}
        rep = json.loads((data / "ingest_report.json").read_text())
        outputs = json.loads((data / "ingest_interaction.manifest.json").read_text())["outputs"]
        got[n] = ({k: v for k, v in out.items() if k != "report"}, parts, rep, outputs, lines)
    assert got[1] == got[2]
    summary, parts, rep, outputs, _ = got[2]
    assert outputs == [f"tracks/dataset=interaction/record=DR_X_{n:03d}/part-0.parquet" for n in range(6)]
    assert len(parts) == 6 and (summary["rows_read"], summary["rows_rejected"], summary["rows_written"]) == (
        6 * 87 + 1, 2, 6 * 87 - 1)
    assert rep["files"]["interaction/DR_X/vehicle_tracks_002.csv"]["reasons"] == {"duplicate_track_frame": 1}
    assert rep["files"]["interaction/DR_X/vehicle_tracks_004.csv"]["reasons"] == {"timestamp_frame_mismatch": 1}
    write(s / "vehicle_tracks_003.csv", VEH.replace(",x,", ",xx,") + rows)  # a required column missing
    with pytest.raises(ingest.IngestError, match=r"vehicle_tracks_003\.csv: line 1 \(header\): missing required"):
        ingest_interaction(tmp_path / "raw", tmp_path / "strict", strict=True)
    assert not [p for p in (tmp_path / "strict").rglob("*") if p.suffix in (".parquet", ".json")]
