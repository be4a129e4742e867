"""SinD adapter: canonical tracks, metadata, traffic lights, report, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest

from satp.contracts import schemas
from satp.data.ingest import ingest_interaction, ingest_sind
from satp.contracts.tables import scan

VEH_HEADER = ("track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,yaw_rad,heading_rad,length,width,"
              "ax,ay,v_lon,v_lat,a_lon,a_lat")
PED_HEADER = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,ax,ay"
STEP_MS = 100.10010010010012


def veh_row(tid, frame, agent="car", x=None, y=1.0, heading="0.5", yaw="0.4"):
    x = frame * 1.0 if x is None else x
    return f"{tid},{frame},{frame * STEP_MS!r},{agent},{x},{y},1.0,0.0,{yaw},{heading},4.5,1.8,0,0,1,0,0,0"


def write(path: Path, text: str, mode: str = "w") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, mode, newline="") as fh:
        fh.write(text)
    return path


def write_sind(root: Path, city="Tianjin", rec="r1", veh_rows=None, ped_rows=None) -> Path:
    d = root / city / rec
    veh_rows = veh_rows if veh_rows is not None else [veh_row(1, f) for f in range(3)] + [veh_row(2, f, "bus") for f in range(2)]
    write(d / "Veh_smoothed_tracks.csv", "\n".join([VEH_HEADER, *veh_rows]) + "\n")
    if ped_rows is None:
        ped_rows = [f"P0,{f},{f * STEP_MS!r},pedestrian,{f * 0.1},2.0,1.0,0.0,0,0" for f in range(4)]
    write(d / "Ped_smoothed_tracks.csv", "\n".join([PED_HEADER, *ped_rows]) + "\n")
    return d


def test_tracks_canonical_values(tmp_path):
    write_sind(tmp_path / "raw", veh_rows=[veh_row(1, 0), veh_row(1, 1, heading="", yaw="0.4"), veh_row(2, 0, "Tricycle")])
    out = ingest_sind(tmp_path / "raw", tmp_path / "data")
    assert (out["rows_read"], out["rows_written"], out["rows_rejected"]) == (7, 7, 0)
    df = scan(tmp_path / "data" / "tracks").collect().sort("track_id", "frame")
    schemas.load("tracks").validate(df)
    assert df["dataset"].unique().to_list() == ["sind"]
    assert df["record"].unique().to_list() == ["r1"]
    assert df["location"].unique().to_list() == ["Tianjin"]
    v1 = df.filter(pl.col("track_id") == "1")
    # fractional milliseconds kept exactly: t = timestamp_ms / 1000
    assert v1["t"].to_list() == [0.0, STEP_MS / 1000.0]
    assert v1["heading"].to_list() == [0.5, 0.4]  # heading_rad, yaw_rad fallback
    v2 = df.filter(pl.col("track_id") == "2").row(0, named=True)
    assert (v2["agent_type"], v2["raw_agent_type"], v2["agent_group"]) == ("tricycle", "Tricycle", "two_wheeler")
    ped = df.filter(pl.col("track_id") == "P0")
    assert ped["heading"].null_count() == 4 and ped["length"].null_count() == 4
    assert set(ped["agent_group"]) == {"pedestrian"}
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())
    veh = rep["files"]["sind/Tianjin/r1/Veh_smoothed_tracks.csv"]
    # "Tricycle" is a known type once lower-cased: counted as the repair agent_type_folded (issue 34)
    assert veh["reasons"] == {"heading_from_yaw_rad": 1, "agent_type_folded": 1} and veh["rows_repaired"] == 2
    assert "Veh_tracks_meta.csv" in rep["records"]["sind/r1"]["missing"]


def test_single_record_folder_location_unknown(tmp_path):
    d = write_sind(tmp_path / "raw")
    ingest_sind(d, tmp_path / "data")
    df = scan(tmp_path / "data" / "tracks").collect()
    assert set(df["location"]) == {"unknown"} and set(df["record"]) == {"r1"}


def test_meta_and_lights(tmp_path):
    d = tmp_path / "raw" / "Chongqing" / "r2"
    write(d / "Veh_tracks_meta.csv", "trackId,initialFrame,finalFrame,Frame_nums,width,length,class,CrossType,"
          "Signal_Violation_Behavior\n12,58,230,173,1.87,4.9,car,StraightCross,yellow-light running \n"
          "14,85,147,63,1.8,4.8,van,LeftTurn,No violation of traffic lights\n")
    write(d / "Ped_tracks_meta.csv", "trackId,initialFrame,finalFrame,Frame_nums,class\nP1,0,35,36,pedestrian\n")
    write(d / "TrafficLight_x.csv", "RawFrameID,timestamp(ms),Vehicle Traffic light 1,Pedestrian Traffic light 1\n"
          "-489,-16316.3163163163,1,0\n290,,3,1\n")
    write(d / "recording_metas.csv", "RecordingID,City,Record weekday,Record time period,Weather,Raw frame rate,"
          "Record duration,Tps_num,car,truck,bus,bicycle,motorcycle,tricycle,pedestrian\n"
          "1,Chongqing,Monday,9:00-10:00,sunny,29.97,1201.6s,677,268,4,4,131,171,33,66\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    vm = scan(tmp_path / "data" / "vehicle_meta").collect().sort("track_id")
    assert vm["cross_type"].to_list() == ["StraightCross", "LeftTurn"]
    assert vm["signal_violation_behavior"].to_list() == ["yellow-light running", "No violation of traffic lights"]
    assert vm["agent_type"].to_list() == ["car", "unknown"] and vm["raw_class"].to_list() == ["car", "van"]
    tl = scan(tmp_path / "data" / "traffic_lights").collect().sort("raw_frame", "light_kind")
    assert tl.select("raw_frame", "light_kind", "light_id", "state").rows() == [
        (-489, "pedestrian", 1, 0), (-489, "vehicle", 1, 1), (290, "pedestrian", 1, 1), (290, "vehicle", 1, 3)]
    assert tl["t"].to_list()[:2] == [-16316.3163163163 / 1000] * 2 and tl["t"].null_count() == 2
    rm = scan(tmp_path / "data" / "recording_meta").collect().row(0, named=True)
    assert (rm["duration"], rm["raw_frame_rate"], rm["n_pedestrian"], rm["city"]) == (1201.6, 29.97, 66, "Chongqing")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]
    lights = rep["sind/Chongqing/r2/TrafficLight_x.csv"]
    assert (lights["rows_read"], lights["rows_written"], lights["output_rows"]) == (2, 2, 4)
    assert lights["reasons"] == {"empty_timestamp_to_null": 1} and lights["examples"] == {"empty_timestamp_to_null": [3]}
    vmr = rep["sind/Chongqing/r2/Veh_tracks_meta.csv"]
    assert vmr["reasons"] == {"unknown_agent_type": 1, "whitespace_stripped": 1}


@pytest.mark.parametrize("header,kind", [("Traffic light 3", "unknown"), ("Vehicle Traffic light 3", "vehicle"),
                                         ("Pedestrian Traffic light 3", "pedestrian")])
def test_three_light_layouts(tmp_path, header, kind):
    write(tmp_path / "raw" / "C" / "r" / "Traffic_Lights.csv", f"RawFrameID,timestamp(ms),{header}\n5,166.8,2\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    tl = scan(tmp_path / "data" / "traffic_lights").collect()
    assert tl.select("raw_frame", "t", "light_id", "light_kind", "state").rows() == [(5, 0.1668, 3, kind, 2)]


def test_reingest_byte_identical_and_merge_with_interaction(tmp_path):
    write_sind(tmp_path / "raw")
    inter = tmp_path / "iraw" / "recorded_trackfiles" / "S"
    write(inter / "vehicle_tracks_000.csv", "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
          "1,1,100,car,1,2,0,0,0,4,2\n")
    data = tmp_path / "data"
    ingest_sind(tmp_path / "raw", data)
    files = sorted(data.glob("**/*.parquet"))
    first = {p: p.read_bytes() for p in files}
    ingest_interaction(tmp_path / "iraw", data)
    ingest_sind(tmp_path / "raw", data, force=True)
    for p, b in first.items():
        assert p.read_bytes() == b
    df = scan(data / "tracks").collect()
    assert sorted(df["dataset"].unique()) == ["interaction", "sind"]
    rep = json.loads((data / "ingest_report.json").read_text())
    assert {v["dataset"] for v in rep["files"].values()} == {"interaction", "sind"}
    assert rep["totals"]["sind"]["rows_written"] == 9 and rep["totals"]["interaction"]["rows_written"] == 1
    # skipped when nothing changed
    assert ingest_sind(tmp_path / "raw", data)["skipped"] is True
