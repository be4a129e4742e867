"""Issue 16, ingest side: hostile values, timestamps, uncounted nulls, unparseable files, odd record names,
a missing agent_type column and one unusable scenario among good ones (items 2-6 and 10).

Every input is a small CSV written into tmp_path (cut from the synthetic generator or from the real samples
in ../shared/data, which are only read); each test fails on the code before the issue and passes after.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from satp.cli import app
from satp.data.ingest import IngestError, ingest_interaction, ingest_sind
from satp.query import query
from satp.data.resample import resample
from satp.contracts.tables import scan
from tests.data.test_ingest_sind import PED_HEADER, STEP_MS, VEH_HEADER, veh_row, write, write_sind

SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
IVEH = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
IPED = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"
VEH_FILE = "sind/C/r/Veh_smoothed_tracks.csv"


def lines(*rows, header=VEH_HEADER) -> str:
    return "\n".join([header, *rows]) + "\n"


def report(data: Path) -> dict:
    return json.loads((data / "ingest_report.json").read_text())


def check_accounting(data: Path) -> None:
    """rows_read = written + rejected, rejection reasons are counted, Parquet rows = the report's."""
    rep = report(data)
    for key, f in rep["files"].items():
        assert f["rows_read"] == f["rows_written"] + f["rows_rejected"], key
    if (data / "tracks").exists():
        per = scan(data / "tracks").group_by("dataset").len().collect()
        for ds, n in per.rows():
            tracks = [f for f in rep["files"].values() if f["dataset"] == ds and "tracks" in f["kind"]]
            assert n == sum(f["output_rows"] for f in tracks)


def sind_veh(tmp_path: Path, text: str | bytes) -> tuple[dict, pl.DataFrame | None]:
    """Ingest one SinD record whose vehicle file is ``text``; (its file report, tracks)."""
    path = tmp_path / "raw" / "C" / "r" / "Veh_smoothed_tracks.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    check_accounting(tmp_path / "data")
    df = scan(tmp_path / "data" / "tracks").collect() if (tmp_path / "data" / "tracks").exists() else None
    return report(tmp_path / "data")["files"][VEH_FILE], df


def vrow(frame: int, tid=1, **kw) -> str:
    """A SinD vehicle row with any column replaced (names of VEH_HEADER)."""
    cols = VEH_HEADER.split(",")
    vals = dict(zip(cols, veh_row(tid, frame).split(",")))
    vals.update({k: str(v) for k, v in kw.items()})
    return ",".join(vals[c] for c in cols)


# ------------------------------------------------------------------ item 2: plausibility bounds
def test_bounds_documented_per_dataset():
    from satp.data.ingest.bounds import BOUNDS

    for ds in ("sind", "interaction"):
        b = BOUNDS[ds]
        assert (b.xy_max_m, b.speed_max_mps, b.accel_max_mps2, b.length_max_m, b.width_max_m) == (1e5, 100, 100, 30, 10)
    assert BOUNDS["sind"].step_ms == pytest.approx(100.1001001001) and BOUNDS["interaction"].step_ms == 100.0


def test_rows_outside_the_bounds_rejected_with_a_reason_per_column(tmp_path):
    rows = [vrow(0), vrow(1, x="1e308"), vrow(2, y="-200000.5"), vrow(3, vx="150"), vrow(4, vy="-101"),
            vrow(5, vx="80", vy="80"), vrow(6, ax="1e300"), vrow(7, ay="-500"), vrow(8, length="0"),
            vrow(9, length="45"), vrow(10, width="-1.8"), vrow(11, width="12"),
            vrow(20_000_000, timestamp_ms=repr(20_000_000 * STEP_MS)), vrow(12, x="99999.9", y="-99999.9")]
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["reasons"] == {
        "out_of_bounds_x": 1, "out_of_bounds_y": 1, "out_of_bounds_vx": 1, "out_of_bounds_vy": 1,
        "out_of_bounds_speed": 1, "out_of_bounds_ax": 1, "out_of_bounds_ay": 1, "out_of_bounds_length": 2,
        "out_of_bounds_width": 2, "out_of_bounds_frame": 1}
    assert rep["examples"]["out_of_bounds_x"] == [3] and rep["examples"]["out_of_bounds_length"] == [10, 11]
    assert (rep["rows_read"], rep["rows_written"], rep["rows_rejected"]) == (14, 2, 12)
    assert sorted(df["frame"].to_list()) == [0, 12]
    assert df["x"].abs().max() < 1e5


def test_interaction_huge_coordinates_rejected_and_windows_stay_finite(tmp_path):
    s = tmp_path / "raw" / "S"
    rows = [f"1,{f},{f * 100},car,{1000 + f * 0.3},1000,3,0,0,4,2" for f in range(1, 70)]
    rows += [f"2,{f},{f * 100},car,{'1e308' if f == 30 else 1005},1000,0,0,0,4,2" for f in range(1, 70)]
    write(s / "vehicle_tracks_000.csv", lines(*rows, header=IVEH))
    ingest_interaction(s, tmp_path / "data")
    rep = report(tmp_path / "data")["files"]["interaction/vehicle_tracks_000.csv"]
    assert rep["reasons"] == {"out_of_bounds_x": 1} and rep["examples"] == {"out_of_bounds_x": [100]}
    check_accounting(tmp_path / "data")
    resample(tmp_path / "data")
    assert scan(tmp_path / "data" / "tracks_2hz").select(pl.col("x").is_finite().all()).collect().item()


def _nonfinite_record(track_x: float = 1e308):
    from tests.windows_helpers import agent_rows

    fr = np.arange(14)
    return pl.concat([agent_rows("A", fr, track_x, 0.0, record="bad"), agent_rows("B", fr, track_x, 1.0, record="bad"),
                      agent_rows("C", fr, 1.0, 2.0, record="bad")])


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on the inf values refused
def test_check_finite_names_record_track_and_time():
    from satp.data.windows import check_finite, densify, gather, t0_frames

    df = _nonfinite_record()
    d = densify(df, "sind", "bad", 120, 2.0)
    fr0 = t0_frames(d.n_frames, d.n_present, 6, 6, 1)
    arrays = gather(d, fr0, 6, 6, "full")
    assert not np.isfinite(arrays["hist_xy"]).all()  # what build-windows used to write
    with pytest.raises(ValueError, match=r"record sind/bad, track A, t = 2\.5 s: window tensor origin"):
        check_finite(d, arrays, fr0, 6, "bad.parquet")
    df = pl.concat([df.filter(pl.col("track_id") != "A"),
                    _nonfinite_record(1.0).filter(pl.col("track_id") == "A").with_columns(
                        x=pl.when(pl.col("frame") == 9).then(float("inf")).otherwise(pl.col("x")))])
    df = df.filter(pl.col("track_id") != "B")
    d = densify(df, "sind", "bad", 120, 2.0)
    arrays = gather(d, fr0, 6, 6, "full")
    with pytest.raises(ValueError, match=r"track A, t = 4\.5 s: window tensor (hist|fut)_xy"):
        check_finite(d, arrays, fr0, 6, "bad.parquet")


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # numpy on the inf values refused
def test_build_windows_refuses_non_finite_tensor(tmp_path):
    from satp.data.windows import build_windows
    from tests.windows_helpers import agent_rows, write_record

    fr = np.arange(14)
    ok = pl.concat([agent_rows("A", fr, fr * 1.0, 0.0, record="good"), agent_rows("B", fr, 3.0, 1.0, record="good")])
    write_record(tmp_path, ok, record="good")
    write_record(tmp_path, _nonfinite_record(), record="bad")
    with pytest.raises(ValueError, match=r"record sind/bad, track A, t = 2\.5 s.*non-finite"):
        build_windows(tmp_path, splits={"records": {"good": "train", "bad": "val"}})
    assert not (tmp_path / "windows").exists()


# ------------------------------------------------------------------ item 3: frame id vs timestamp
def test_timestamps_backwards_while_frames_forwards_rejected(tmp_path):
    rows = [vrow(f, timestamp_ms=repr((19 - f) * STEP_MS)) for f in range(20)]  # time runs backwards
    rows += [vrow(f, tid=2) for f in range(20)]  # a good track
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["reasons"] == {"timestamp_frame_mismatch": 20} and rep["examples"]["timestamp_frame_mismatch"][:2] == [2, 3]
    assert set(df["track_id"]) == {"2"}
    resample(tmp_path / "data")
    out = scan(tmp_path / "data" / "tracks_2hz").collect().sort("frame")
    assert out["t"].is_sorted() and out["x"].is_sorted()  # x rises with t, as vx > 0 says


def test_timestamp_must_lie_near_its_frames_time(tmp_path):
    """Rejected: a timestamp nearer another frame's time than its own (more than half the file's step off
    its frame's place on the file's own time line); kept: anything closer, as recorded (issue 34)."""
    rows = [vrow(0), vrow(1, timestamp_ms="200.2"), vrow(2, timestamp_ms=repr(2 * STEP_MS + 4.9)),
            vrow(3, timestamp_ms=repr(3 * STEP_MS - 45.0)), vrow(4, timestamp_ms="400.4"),  # within half a step: kept
            vrow(5), vrow(6, timestamp_ms=repr(6 * STEP_MS + 51.0))]  # names frame 7 more than frame 6
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["reasons"] == {"timestamp_frame_mismatch": 2} and rep["examples"]["timestamp_frame_mismatch"] == [3, 8]
    assert sorted(df["frame"].to_list()) == [0, 2, 3, 4, 5]
    assert df.sort("frame")["t"].to_list()[2] == (3 * STEP_MS - 45.0) / 1000  # the time as recorded
    assert rep["step_source"] == "data" and rep["nominal_step_ms"] == pytest.approx(STEP_MS, abs=1e-12)
    s = tmp_path / "iraw" / "S"
    write(s / "vehicle_tracks_000.csv", lines("1,1,100,car,1,1,0,0,0,4,2", "1,2,900,car,1,1,0,0,0,4,2",
                                              "1,3,300,car,1,1,0,0,0,4,2", "1,4,0,car,1,1,0,0,0,4,2", header=IVEH))
    ingest_interaction(s, tmp_path / "idata")
    irep = report(tmp_path / "idata")["files"]["interaction/vehicle_tracks_000.csv"]
    # four rows, two of them wild: no believable step in the data, so the nominal 100 ms places them
    assert irep["reasons"] == {"timestamp_frame_mismatch": 2} and irep["examples"] == {"timestamp_frame_mismatch": [3, 5]}
    assert (irep["step_ms"], irep["step_source"]) == (100.0, "nominal")


def _jittered(n_frames: int, step: float, jitter: float, missing: float, seed: int, tracks: int = 3) -> list[str]:
    rng = np.random.default_rng(seed)
    rows = []
    for tid in range(1, tracks + 1):
        for f in range(n_frames):
            if rng.random() < missing:
                continue
            rows.append(vrow(f, tid=tid, timestamp_ms=repr(f * step + rng.uniform(-jitter, jitter)), x=f * 0.1))
    return rows


def test_jittered_recording_keeps_its_rows_and_resamples_on_its_times(tmp_path, capsys):
    """+-40 ms jitter at a 100 ms step with 30 % of the frames missing (issue 34: 179 of 212 rows were lost)."""
    rows = _jittered(100, 100.0, 40.0, 0.3, seed=0, tracks=3)
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["rows_rejected"] == 0 and rep["rows_written"] == len(rows) >= 0.99 * len(rows)
    assert rep["step_ms"] == pytest.approx(100.0, abs=0.5) and rep["step_source"] == "data"
    err = capsys.readouterr().err
    assert "time step" not in err  # 100 ms against SinD's 100.1 ms: -0.1 %, within 0.5 %
    resample(tmp_path / "data")
    out = scan(tmp_path / "data" / "tracks_2hz").collect()
    # 100 frames of 100 ms = 9.9 s a track: about 19 grid times each, interpolated on the recorded times
    assert out.group_by("track_id").len()["len"].min() >= 17


def test_sind_format_file_at_exactly_100_ms_keeps_every_row(tmp_path, capsys):
    """SinD's nominal step is 100.1 ms; a re-export stepping exactly 100 ms lost every row after frame 50."""
    rows = [vrow(f, tid=t, timestamp_ms=repr(f * 100.0)) for t in (1, 2) for f in range(300)]
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert (rep["rows_read"], rep["rows_written"], rep["rows_rejected"]) == (600, 600, 0)
    assert rep["step_ms"] == pytest.approx(100.0, abs=1e-9) and rep["nominal_step_ms"] == pytest.approx(STEP_MS)
    assert "time step" not in capsys.readouterr().err  # -0.1 %: within 0.5 % of the nominal step
    assert sorted(df["t"].unique().to_list())[-1] == pytest.approx(29.9)


def test_a_step_more_than_half_a_percent_off_the_nominal_one_is_said(tmp_path, capsys):
    rows = [vrow(f, tid=t, timestamp_ms=repr(f * 120.0)) for t in (1, 2) for f in range(100)]  # an 8.33 Hz export
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["rows_rejected"] == 0 and rep["step_ms"] == pytest.approx(120.0, abs=1e-9)
    err = [ln for ln in capsys.readouterr().err.splitlines() if "time step" in ln]
    assert err == [f"note: {VEH_FILE}: time step 120.0000 ms from its timestamps, nominal 100.1001 ms (+19.88 %); "
                   "rows are checked against the file's own step"]


def test_rejections_over_one_percent_are_said_per_file_and_the_worst_is_summarised(tmp_path, capsys):
    good = [vrow(f, tid=2) for f in range(50)]
    back = [vrow(f, tid=1, timestamp_ms=repr(f * STEP_MS if f < 5 else 5 * STEP_MS - 10.0 * (f - 4)))
            for f in range(10)]  # time stops at frame 5 and runs back while the frames run on
    rep, df = sind_veh(tmp_path, lines(*back, *good))
    assert rep["reasons"] == {"timestamp_frame_mismatch": 4} and rep["examples"]["timestamp_frame_mismatch"] == [8, 9, 10, 11]
    err = [ln for ln in capsys.readouterr().err.splitlines() if "rows rejected" in ln]
    assert err == [f"warning: {VEH_FILE}: 4 of 60 rows rejected (6.7 %): timestamp_frame_mismatch 4 "
                   "(see ingest_report.json)"]
    summary = ingest_sind(tmp_path / "raw", tmp_path / "data")  # unchanged: skipped, the same summary
    assert summary["skipped"] and summary["worst_rejected"] == {
        "file": VEH_FILE, "rows_rejected": 4, "rows_read": 60, "fraction": round(4 / 60, 6),
        "reasons": {"timestamp_frame_mismatch": 4}}


def test_time_running_backwards_is_not_monotonic(monkeypatch):
    """The monotonic rule, on its own (with half a step of tolerance, a row it rejects is nearly always nearer
    another frame's time already): with a looser placement tolerance, a track whose time runs back is cut."""
    import dataclasses

    from satp.data.ingest import bounds as B
    from satp.data.ingest.report import FileReport
    from satp.data.ingest.tracks import reject_timestamps

    monkeypatch.setitem(B.BOUNDS, "interaction", dataclasses.replace(B.BOUNDS["interaction"], step_tol=0.9))
    n = 40
    df = pl.DataFrame({"track_id": ["1"] * n + ["2"] * 3, "frame_id": list(range(n)) + [5, 6, 7],
                       "timestamp_ms": [f * 100.0 for f in range(n)] + [570.0, 540.0, 700.0]})
    df = df.with_columns(pl.int_range(pl.len()).alias("__line"), pl.lit(None, pl.String).alias("__structure"))
    rep = FileReport("interaction", "r", "vehicle_tracks", "f.csv", rows_read=df.height)
    out = reject_timestamps(df, rep, in_order=True)
    assert rep.reasons == {"timestamp_not_monotonic": 1} and rep.examples == {"timestamp_not_monotonic": [41]}
    assert rep.step_ms == pytest.approx(100.0, abs=1e-6) and out.height == n + 2


def test_synthetic_records_pass_the_step_and_bound_checks(tmp_path):
    from satp.data.synth import synth_interaction, synth_sind

    synth_sind(tmp_path / "raw", records=1, minutes=0.5, seed=3)
    synth_interaction(tmp_path / "iraw", minutes=0.5, seed=3)
    out = ingest_sind(tmp_path / "raw", tmp_path / "data")
    iout = ingest_interaction(tmp_path / "iraw", tmp_path / "data")
    assert out["rows_rejected"] == 0 and iout["rows_rejected"] == 0 and out["rows_written"] > 1000
    check_accounting(tmp_path / "data")


# ------------------------------------------------------------------ item 4: every changed value counted
def test_empty_numeric_cells_counted(tmp_path):
    rows = [vrow(0), vrow(1, vx=""), vrow(2, length=""), vrow(3, width="", vy=""), vrow(4, heading_rad="", yaw_rad=""),
            vrow(5, vx="nan"), vrow(6, heading_rad="", yaw_rad="0.4")]
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["reasons"] == {"empty_vx_to_null": 1, "empty_length_to_null": 1, "empty_width_to_null": 1,
                              "empty_vy_to_null": 1, "empty_heading_to_null": 1, "invalid_vx_to_null": 1,
                              "heading_from_yaw_rad": 1}
    assert rep["examples"]["empty_vx_to_null"] == [3] and rep["examples"]["empty_heading_to_null"] == [6]
    assert rep["rows_repaired"] == 6 and df.height == 7
    got = df.sort("frame")
    assert got["vx"].null_count() == 2 and got["length"].null_count() == 1 and got["heading"].null_count() == 1


def test_empty_cells_in_meta_and_recording_counted(tmp_path):
    d = tmp_path / "raw" / "C" / "r"
    write(d / "Veh_tracks_meta.csv", "trackId,initialFrame,finalFrame,Frame_nums,width,length,class,CrossType,"
          "Signal_Violation_Behavior\n1,0,10,11,1.8,,car,LeftTurn,none\n2,,10,11,1.8,4.5,car,LeftTurn,none\n"
          "3,0,10,11,1.8,4.5,car,LeftTurn,none\n")
    write(d / "recording_metas.csv", "RecordingID,City,Raw frame rate,Record duration,Tps_num\n1,C,,,5\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    files = report(tmp_path / "data")["files"]
    vm = files["sind/C/r/Veh_tracks_meta.csv"]
    assert vm["reasons"] == {"empty_number_to_null": 2} and vm["examples"]["empty_number_to_null"] == [2, 3]
    assert files["sind/C/r/recording_metas.csv"]["reasons"] == {"empty_number_to_null": 1}
    check_accounting(tmp_path / "data")


def test_mid_file_short_row_and_blank_line_rejected(tmp_path):
    short = vrow(1).rsplit(",", 5)[0]  # 13 of 18 fields
    rows = [vrow(0), short, vrow(2), "", vrow(3), vrow(4).rsplit(",", 1)[0]]  # the last one short, with a newline
    rep, df = sind_veh(tmp_path, lines(*rows))
    assert rep["reasons"] == {"too_few_fields": 2, "blank_line": 1}
    assert rep["examples"] == {"too_few_fields": [3, 7], "blank_line": [5]}
    assert sorted(df["frame"].to_list()) == [0, 2, 3]
    # the same cut on the last line without a final newline stays truncated_last_line
    rep2, _ = sind_veh(tmp_path / "b", lines(vrow(0), short)[:-1])
    assert rep2["reasons"] == {"truncated_last_line": 1}


def test_short_row_in_meta_and_lights_rejected(tmp_path):
    d = tmp_path / "raw" / "C" / "r"
    write(d / "Ped_tracks_meta.csv", "trackId,initialFrame,finalFrame,Frame_nums,class\nP1,0,35,36,pedestrian\n"
          "P2,0,35\nP3,0,35,36,pedestrian\n")
    write(d / "Traffic_Lights.csv", "RawFrameID,timestamp(ms),Traffic light 1,Traffic light 2\n0,0.0,1,0\n3,100.1\n"
          "6,200.2,0,1\n")
    ingest_sind(tmp_path / "raw", tmp_path / "data")
    files = report(tmp_path / "data")["files"]
    assert files["sind/C/r/Ped_tracks_meta.csv"]["reasons"] == {"too_few_fields": 1}
    assert files["sind/C/r/Traffic_Lights.csv"]["reasons"] == {"too_few_fields": 1}
    assert scan(tmp_path / "data" / "traffic_lights").collect()["raw_frame"].unique().sort().to_list() == [0, 6]
    check_accounting(tmp_path / "data")


# ------------------------------------------------------------------ item 5: unparseable files say where
def _error(tmp_path: Path, data: bytes, name="Veh_smoothed_tracks.csv") -> str:
    path = tmp_path / "raw" / "C" / "r" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    with pytest.raises(IngestError) as e:
        ingest_sind(tmp_path / "raw", tmp_path / "data")
    assert not (tmp_path / "data" / "tracks").exists()
    return str(e.value)


def test_latin1_byte_names_line_and_column(tmp_path):
    text = lines(vrow(0), vrow(1), vrow(2, agent_type="caf\xe9")).encode("latin-1")
    msg = _error(tmp_path, text)
    assert "Veh_smoothed_tracks.csv: line 4, column 4 ('agent_type')" in msg and "UTF-8" in msg
    # in a column the ingest does not keep, and after a quoted field spanning two lines
    text = lines(vrow(0, agent_type='"car\ncar"'), vrow(1), vrow(2, v_lat="0\xb0")).encode("latin-1")
    msg = _error(tmp_path / "b", text)
    assert "line 5, column 16 ('v_lat')" in msg and "0xB0" in msg
    # in the header (polars would read it lossily)
    msg = _error(tmp_path / "c", lines(vrow(0), header=VEH_HEADER.replace("yaw_rad", "yaw_r\xe4d")).encode("latin-1"))
    assert "line 1, column 9 ('yaw_r\ufffdd')" in msg and "0xE4" in msg


def test_more_fields_than_header_names_line_and_column(tmp_path):
    msg = _error(tmp_path, lines(vrow(0), vrow(1), vrow(2) + ",7,8", vrow(3)).encode())
    assert "line 4, column 19 (beyond the header's 18 columns)" in msg and "20 fields, the header has 18" in msg
    s = tmp_path / "i" / "S"
    write(s / "pedestrian_tracks_000.csv", lines("P1,1,100,pedestrian/bicycle,1,1,0,0",
                                                 "P1,2,200,pedestrian/bicycle,1,1,0,0,5", header=IPED))
    with pytest.raises(IngestError, match=r"pedestrian_tracks_000\.csv: line 3, column 9 \(beyond"):
        ingest_interaction(s, tmp_path / "i" / "data")


def test_quote_errors_name_line_and_column(tmp_path):
    msg = _error(tmp_path, lines(vrow(0), vrow(1, agent_type='ca"r'), vrow(2)).encode())
    assert "line 3, column 4 ('agent_type'): quote character inside an unquoted field" in msg
    msg = _error(tmp_path / "b", lines(vrow(0), vrow(1), vrow(2, agent_type='"car')).encode())
    assert "line 4, column 4 ('agent_type'): quoted field is never closed" in msg


def test_unparseable_file_cli_exit_2_names_line(tmp_path):
    p = tmp_path / "raw" / "C" / "r" / "Veh_smoothed_tracks.csv"
    p.parent.mkdir(parents=True)
    p.write_bytes(lines(vrow(0), vrow(1, agent_type="\xe9")).encode("latin-1"))
    res = CliRunner().invoke(app, ["ingest", "sind", str(tmp_path / "raw"), "--out", str(tmp_path / "data")])
    assert res.exit_code == 2 and "line 3, column 4 ('agent_type')" in res.stderr


def test_line_numbers_after_embedded_newline_are_physical(tmp_path):
    rows = [vrow(0, agent_type='"car\nwith a note"'), vrow(1), vrow(2, x="abc"), vrow(3, agent_type='"a\n\nb"'),
            vrow(4, y="nan"), vrow(5).rsplit(",", 2)[0], vrow(6)]
    rep, df = sind_veh(tmp_path, lines(*rows))
    # physical lines: header 1, row 0 on 2-3, row 1 on 4, row 2 on 5, row 3 on 6-8, row 4 on 9, row 5 on 10
    assert rep["examples"] == {"invalid_xy": [5, 9], "too_few_fields": [10], "unknown_agent_type": [2, 6]}
    assert sorted(df["frame"].to_list()) == [0, 1, 3, 6]
    assert df.filter(pl.col("frame") == 0)["raw_agent_type"].item() == "car\nwith a note"


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data not present")
def test_real_interaction_sample_cut_latin1_and_short_rows(tmp_path):
    src = SHARED / "interaction" / "recorded_trackfiles" / "DR_DEU_Roundabout_OF" / "vehicle_tracks_000.csv"
    head = src.read_bytes().split(b"\n")[:40]
    s = tmp_path / "S"
    s.mkdir()
    cut = head[:10] + [head[10].rsplit(b",", 3)[0]] + head[11:]  # a mid-file short row (line 11)
    (s / "vehicle_tracks_000.csv").write_bytes(b"\n".join(cut) + b"\n")
    ingest_interaction(s, tmp_path / "data")
    rep = report(tmp_path / "data")["files"]["interaction/vehicle_tracks_000.csv"]
    assert rep["reasons"] == {"too_few_fields": 1} and rep["examples"] == {"too_few_fields": [11]}
    (s / "vehicle_tracks_000.csv").write_bytes(b"\n".join(head[:20] + [head[20].replace(b"car", b"c\xe4r")]) + b"\n")
    with pytest.raises(IngestError, match=r"line 21, column 4 \('agent_type'\).*not valid UTF-8"):
        ingest_interaction(s, tmp_path / "d2")


# ------------------------------------------------------------------ item 6: record names round-trip
ODD = ["a=b", "x%2Fy", "Xi'an", "西安_412", "sp ace", "50%", "q*?[1]{2}", "back\\slash", 'say "hi"']


def test_partition_value_encoding_round_trips():
    from satp.contracts.tables import decode_value, encode_value, partition_path, partition_values

    for name in ODD:
        enc = encode_value(name)
        assert "/" not in enc and "=" not in enc and decode_value(enc) == name
    assert encode_value("Xi'an") == "Xi'an" and encode_value("西安_412") == "西安_412"  # kept readable
    assert partition_path("T", dataset="sind", record="a=b") == Path("T/dataset=sind/record=a%3Db/part-0.parquet")
    p = partition_path("T", dataset="sind", record="x%2Fy")
    assert partition_values(p.parent, "T") == {"dataset": "sind", "record": "x%2Fy"}
    with pytest.raises(ValueError, match="null"):
        encode_value("__HIVE_DEFAULT_PARTITION__")


def test_odd_record_names_end_to_end_ingest_resample_query(tmp_path):
    raw = tmp_path / "raw"
    for i, name in enumerate(ODD):
        write_sind(raw, city="Xi'an" if i % 2 else "C", rec=name)
    data = tmp_path / "data"
    out = ingest_sind(raw, data)
    assert out["records"] == len(ODD) and out["records_skipped"] == []
    check_accounting(data)
    assert sorted(scan(data / "tracks").select("record").unique().collect()["record"]) == sorted(ODD)
    resample(data)
    assert sorted(scan(data / "tracks_2hz").select("record").unique().collect()["record"]) == sorted(ODD)
    for view in ("tracks", "tracks_2hz"):
        got = json.loads(query(data, f"SELECT DISTINCT record FROM {view} ORDER BY 1", fmt="json"))
        assert sorted(r["record"] for r in got) == sorted(ODD), view
    got = json.loads(query(data, "SELECT record, count(*) AS n FROM tracks WHERE record = 'a=b' GROUP BY 1", fmt="json"))
    assert got == [{"record": "a=b", "n": 9}]
    res = CliRunner().invoke(app, ["query", str(data), "SELECT count(DISTINCT record) FROM tracks", "--format", "csv"])
    assert res.exit_code == 0 and res.stdout.strip().splitlines()[-1] == str(len(ODD))
    rep = report(data)
    assert sorted(k.split("/", 1)[1] for k in rep["records"]) == sorted(ODD)


def test_odd_record_names_reach_the_windows_index(tmp_path):
    from satp.data.windows import record_files
    from tests.windows_helpers import agent_rows, write_record

    for name in ("a=b", "x%2Fy", "西安_412"):
        write_record(tmp_path, agent_rows("A", range(14), 0.0, 0.0, record=name), record=name)
    assert sorted(r for _, r, _ in record_files(tmp_path)) == sorted(["a=b", "x%2Fy", "西安_412"])


# ------------------------------------------------------------------ item 10: agent_type optional, one bad scenario
def test_interaction_without_agent_type_filled_unknown_and_others_written(tmp_path):
    root = tmp_path / "raw" / "recorded_trackfiles"
    old = "track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length,width"
    write(root / "OLD" / "vehicle_tracks_000.csv", lines("1,1,100,1,2,0,0,0,4,2", "1,2,200,1,2,0,0,0,4,2", header=old))
    write(root / "OLD" / "pedestrian_tracks_000.csv", lines("P1,1,100,5,6,1,1", header="track_id,frame_id,timestamp_ms,x,y,vx,vy"))
    write(root / "NEW" / "vehicle_tracks_000.csv", lines("1,1,100,car,1,2,0,0,0,4,2", header=IVEH))
    out = ingest_interaction(tmp_path / "raw", tmp_path / "data")
    assert out["records"] == 2 and out["rows_written"] == 4 and out["records_skipped"] == []
    files = report(tmp_path / "data")["files"]
    veh = files["interaction/recorded_trackfiles/OLD/vehicle_tracks_000.csv"]
    assert veh["missing_optional_columns"] == ["agent_type"] and veh["reasons"] == {"missing_agent_type_column": 2}
    assert veh["rows_repaired"] == 2
    df = scan(tmp_path / "data" / "tracks").collect().sort("record", "track_id")
    old_rows = df.filter(pl.col("record") == "OLD_000")
    assert set(old_rows["agent_type"]) == {"unknown"} and set(old_rows["raw_agent_type"]) == {""}
    assert set(old_rows["agent_group"]) == {"unknown"}
    assert df.filter(pl.col("record") == "NEW_000")["agent_type"].to_list() == ["car"]
    check_accounting(tmp_path / "data")


def _two_scenarios(tmp_path: Path) -> Path:
    root = tmp_path / "raw" / "recorded_trackfiles"
    write(root / "BAD" / "vehicle_tracks_000.csv", lines("1,1,100,car,1,0,0,0,4,2",
                                                         header="track_id,frame_id,timestamp_ms,agent_type,x,vx,vy,psi_rad,length,width"))
    write(root / "BAD" / "pedestrian_tracks_000.csv", lines("P1,1,100,pedestrian/bicycle,5,6,1,1", header=IPED))
    write(root / "GOOD" / "vehicle_tracks_000.csv", lines("1,1,100,car,1,2,0,0,0,4,2", "2,1,100,car,3,2,0,0,0,4,2",
                                                          header=IVEH))
    return tmp_path / "raw"


def test_unusable_scenario_skipped_reported_and_said(tmp_path, capsys):
    raw = _two_scenarios(tmp_path)
    out = ingest_interaction(raw, tmp_path / "data")
    err = capsys.readouterr().err
    assert "warning: interaction record BAD_000 skipped" in err and "missing required column(s) ['y']" in err
    assert out["records"] == 1 and out["records_skipped"] == ["BAD_000"] and out["rows_written"] == 2
    rep = report(tmp_path / "data")
    assert rep["records"]["interaction/BAD_000"]["skipped"] is True and "['y']" in rep["records"]["interaction/BAD_000"]["error"]
    assert rep["totals"]["interaction"]["records_skipped"] == 1
    files = rep["files"]
    bad = files["interaction/recorded_trackfiles/BAD/vehicle_tracks_000.csv"]
    assert "missing required column" in bad["error"] and bad["rows_written"] == 0
    ped = files["interaction/recorded_trackfiles/BAD/pedestrian_tracks_000.csv"]
    assert (ped["rows_read"], ped["rows_written"], ped["rows_rejected"]) == (1, 0, 1)
    assert ped["reasons"] == {"record_skipped": 1}
    assert scan(tmp_path / "data" / "tracks").collect()["record"].unique().to_list() == ["GOOD_000"]
    check_accounting(tmp_path / "data")
    # unchanged input: cached, and still said
    assert ingest_interaction(raw, tmp_path / "data")["skipped"] is True
    assert "BAD_000 was skipped" in capsys.readouterr().err
    # strict re-runs and stops at the bad record, leaving the tables as they were
    before = {p: p.read_bytes() for p in (tmp_path / "data").glob("tracks/**/*.parquet")}
    with pytest.raises(IngestError, match=r"BAD/vehicle_tracks_000\.csv.*\['y'\]"):
        ingest_interaction(raw, tmp_path / "data", strict=True)
    assert {p: p.read_bytes() for p in (tmp_path / "data").glob("tracks/**/*.parquet")} == before


def test_strict_flag_cli_and_fatal_exit_code(tmp_path):
    raw = _two_scenarios(tmp_path)
    res = CliRunner().invoke(app, ["ingest", "interaction", str(raw), "--out", str(tmp_path / "d1"), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["records_skipped"] == ["BAD_000"]
    assert "BAD_000 skipped" in res.stderr
    res = CliRunner().invoke(app, ["ingest", "interaction", str(raw), "--out", str(tmp_path / "d2"), "--strict"])
    assert res.exit_code == 2 and "['y']" in res.stderr and not (tmp_path / "d2" / "tracks").exists()
    shutil.rmtree(raw / "recorded_trackfiles" / "GOOD")  # nothing usable left: fatal without --strict too
    res = CliRunner().invoke(app, ["ingest", "interaction", str(raw), "--out", str(tmp_path / "d3")])
    assert res.exit_code == 2 and "['y']" in res.stderr


def test_sind_strict_parameter(tmp_path):
    write_sind(tmp_path / "raw", rec="ok")
    write(tmp_path / "raw" / "Tianjin" / "broken" / "Ped_smoothed_tracks.csv", "track_id,frame_id\nP0,0\n")
    out = ingest_sind(tmp_path / "raw", tmp_path / "data")
    assert out["records_skipped"] == ["broken"] and out["records"] == 1
    with pytest.raises(IngestError, match="broken"):
        ingest_sind(tmp_path / "raw", tmp_path / "d2", strict=True)


def test_good_input_report_and_step_constants_unchanged(tmp_path):
    from satp.data.ingest.bounds import SIND_STEP_MS

    write_sind(tmp_path / "raw")
    out = ingest_sind(tmp_path / "raw", tmp_path / "data")
    assert (out["rows_read"], out["rows_written"], out["rows_rejected"], out["rows_repaired"]) == (9, 9, 0, 0)
    assert SIND_STEP_MS == pytest.approx(STEP_MS, abs=1e-9)
    ped = report(tmp_path / "data")["files"]["sind/Tianjin/r1/Ped_smoothed_tracks.csv"]
    assert ped["reasons"] == {} and PED_HEADER.startswith("track_id")
