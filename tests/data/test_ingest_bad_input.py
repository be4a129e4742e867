"""Every bad-input case of issue 2, each with small files written by the test."""

from __future__ import annotations

import json
import pytest
from typer.testing import CliRunner

from satp.cli import app
from satp.data.ingest import IngestError, ingest_sind
from satp.contracts.tables import scan
from tests.data.test_ingest_sind import PED_HEADER, STEP_MS, VEH_HEADER, veh_row, write, write_sind


def run(tmp_path, veh_text: str, mode="w"):
    d = tmp_path / "raw" / "C" / "r"
    write(d / "Veh_smoothed_tracks.csv", veh_text, mode)
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]["sind/C/r/Veh_smoothed_tracks.csv"]
    assert rep["rows_read"] == rep["rows_written"] + rep["rows_rejected"]
    df = scan(tmp_path / "data" / "tracks").collect() if (tmp_path / "data" / "tracks").exists() else None
    return rep, df


def lines(*rows):
    return "\n".join([VEH_HEADER, *rows]) + "\n"


def test_missing_required_column_errors_cli(tmp_path):
    d = tmp_path / "raw" / "C" / "r"
    write(d / "Veh_smoothed_tracks.csv", "track_id,frame_id,timestamp_ms,agent_type,x,vx,vy,length,width\n1,0,0,car,1,0,0,4,2\n")
    with pytest.raises(IngestError, match=r"Veh_smoothed_tracks\.csv.*missing required column\(s\) \['y'\]"):
        ingest_sind(tmp_path / "raw", tmp_path / "data")
    res = CliRunner().invoke(app, ["ingest", "sind", str(tmp_path / "raw"), "--out", str(tmp_path / "d2")])
    assert res.exit_code == 2 and "Veh_smoothed_tracks.csv" in res.stderr and "'y'" in res.stderr
    assert not (tmp_path / "d2" / "tracks").exists()


def test_extra_columns_listed(tmp_path):
    rows = [veh_row(1, 0) + ",zzz"]
    rep, df = run(tmp_path, VEH_HEADER + ",my_extra\n" + "\n".join(rows) + "\n")
    assert rep["extra_columns"] == ["my_extra"] and df.height == 1 and "my_extra" not in df.columns


def test_non_numeric_nan_inf_coordinates_rejected(tmp_path):
    rows = [veh_row(1, 0), veh_row(1, 1, x="abc"), veh_row(1, 2, x="nan"), veh_row(1, 3, y="inf"), veh_row(1, 4, x="")]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"invalid_xy": 4} and rep["examples"]["invalid_xy"] == [3, 4, 5, 6]
    assert (rep["rows_read"], rep["rows_written"], rep["rows_rejected"]) == (5, 1, 4)
    assert df["frame"].to_list() == [0]


def test_non_numeric_optional_set_null(tmp_path):
    rows = [veh_row(1, 0, heading="n/a", yaw=""), veh_row(1, 1)]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"invalid_heading_rad_to_null": 1} and rep["rows_repaired"] == 1
    assert df.sort("frame")["heading"].to_list() == [None, 0.5]


def test_duplicate_track_frame_keeps_first(tmp_path):
    rows = [veh_row(1, 0, y=1.0), veh_row(1, 1), veh_row(1, 1, y=9.0), veh_row(1, 0, y=7.0)]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"duplicate_track_frame": 2} and rep["examples"]["duplicate_track_frame"] == [4, 5]
    assert df.sort("frame")["y"].to_list() == [1.0, 1.0]


def test_frames_out_of_order_sorted(tmp_path):
    rows = [veh_row(1, 2), veh_row(1, 0), veh_row(2, 0), veh_row(1, 1)]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"frames_out_of_order": 1} and rep["rows_rejected"] == 0
    assert df.select("track_id", "frame").rows() == [("1", 0), ("1", 1), ("1", 2), ("2", 0)]
    assert df["t"].to_list()[:3] == [0.0, STEP_MS / 1000, 2 * STEP_MS / 1000]


def test_truncated_last_line_rejected(tmp_path):
    text = lines(veh_row(1, 0), veh_row(1, 1)) + "1,2,200.2,car,3.0"
    rep, df = run(tmp_path, text)
    assert rep["reasons"] == {"truncated_last_line": 1} and rep["examples"]["truncated_last_line"] == [4]
    assert (rep["rows_read"], rep["rows_written"]) == (3, 2)


def test_empty_file_and_header_only(tmp_path):
    d = write_sind(tmp_path / "raw", ped_rows=[])
    write(d / "Veh_smoothed_tracks.csv", "")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]
    veh, ped = rep["sind/Tianjin/r1/Veh_smoothed_tracks.csv"], rep["sind/Tianjin/r1/Ped_smoothed_tracks.csv"]
    assert veh["file_repairs"] == ["empty_file"] and veh["rows_read"] == 0
    assert ped["rows_read"] == 0 and ped["rows_written"] == 0
    assert scan(tmp_path / "data" / "tracks").collect().height == 0


def test_bom_and_crlf(tmp_path):
    text = "\ufeff" + lines(veh_row(1, 0), veh_row(1, 1)).replace("\n", "\r\n")
    rep, df = run(tmp_path, text)
    assert rep["file_repairs"] == ["utf8_bom", "crlf_line_endings"] and rep["extra_columns"] == []
    assert df.sort("frame")["width"].to_list() == [1.8, 1.8] and df["track_id"].to_list() == ["1", "1"]


def test_unknown_agent_type(tmp_path):
    rows = [veh_row(1, 0, agent="hovercraft"), veh_row(2, 0, agent="")]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"unknown_agent_type": 2} and rep["rows_repaired"] == 2
    got = df.sort("track_id").select("agent_type", "raw_agent_type", "agent_group").rows()
    assert got == [("unknown", "hovercraft", "unknown"), ("unknown", "", "unknown")]


def test_missing_track_and_frame(tmp_path):
    rows = [veh_row("", 0), veh_row(1, 0).replace(",0,", ",x,", 1), veh_row(1, 1)]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"missing_track_id": 1, "invalid_frame": 1} and df.height == 1


def test_ped_file_bad_timestamp(tmp_path):
    d = tmp_path / "raw" / "C" / "r"
    write(d / "Ped_smoothed_tracks.csv", PED_HEADER + "\nP0,0,,pedestrian,1,2,0,0,0,0\nP0,1,100.1,pedestrian,1,2,0,0,0,0\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]["sind/C/r/Ped_smoothed_tracks.csv"]
    assert rep["reasons"] == {"invalid_timestamp": 1} and rep["rows_written"] == 1
    assert scan(tmp_path / "data" / "tracks").collect()["t"].to_list() == [pytest.approx(0.1001, abs=0)]


def test_no_final_newline_is_a_listed_repair(tmp_path):
    """A complete last line without a newline is read (issue 34) and listed beside CRLF and BOM."""
    rep, df = run(tmp_path, lines(veh_row(1, 0), veh_row(1, 1)).rstrip("\n"))
    assert rep["file_repairs"] == ["no_final_newline"] and rep["reasons"] == {}
    assert (rep["rows_read"], rep["rows_written"], rep["rows_rejected"]) == (2, 2, 0)
    assert df.sort("frame")["frame"].to_list() == [0, 1]
    rep, _ = run(tmp_path / "b", lines(veh_row(1, 0), veh_row(1, 1)))
    assert rep["file_repairs"] == []


def test_agent_labels_folded_for_case_and_spaces_are_repairs(tmp_path):
    """' Car ' and 'BUS' map to car / bus and count as the repair agent_type_folded; the raw label is kept."""
    rows = [veh_row(1, 0, agent=" Car "), veh_row(2, 0, agent="BUS"), veh_row(3, 0), veh_row(4, 0, agent="hovercraft")]
    rep, df = run(tmp_path, lines(*rows))
    assert rep["reasons"] == {"agent_type_folded": 2, "unknown_agent_type": 1}
    assert rep["examples"]["agent_type_folded"] == [2, 3] and rep["rows_repaired"] == 3
    got = df.sort("track_id").select("agent_type", "raw_agent_type", "agent_group").rows()
    assert got == [("car", " Car ", "small_vehicle"), ("bus", "BUS", "big_vehicle"), ("car", "car", "small_vehicle"),
                   ("unknown", "hovercraft", "unknown")]


def test_meta_class_folded_is_a_repair(tmp_path):
    d = write_sind(tmp_path / "raw")
    write(d / "Veh_tracks_meta.csv", "trackId,initialFrame,finalFrame,Frame_nums,width,length,class\n"
                                     "1,0,2,3,1.8,4.5, Car\n2,0,1,2,2.5,12.0,bus\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    rep = json.loads((tmp_path / "data" / "ingest_report.json").read_text())["files"]["sind/Tianjin/r1/Veh_tracks_meta.csv"]
    assert rep["reasons"] == {"agent_type_folded": 1}
    assert rep["rows_repaired"] == 1
    meta = scan(tmp_path / "data" / "vehicle_meta").collect().sort("track_id")
    assert meta.select("agent_type", "raw_class").rows() == [("car", " Car"), ("bus", "bus")]
