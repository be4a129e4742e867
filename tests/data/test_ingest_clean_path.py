"""The clean-file path of the track ingest (:func:`satp.data.ingest.tracks.clean_tracks`) gives what the
general path gives: the same tables and the same report, for files it takes and files it leaves.

Each case is ingested twice, once as shipped and once with the clean path switched off (every file then
goes through the general rules of :func:`~satp.data.ingest.tracks.canonical_tracks`); the tracks table and
the ingest report must be equal, and the clean path must have taken exactly the files expected of it.
"""

from __future__ import annotations

import json

import polars as pl
import pytest

import satp.data.ingest.tracks as tracks
from satp.contracts.tables import scan
from satp.data.ingest import ingest_interaction, ingest_sind
from tests.data.test_ingest_sind import veh_row, write, write_sind

VEH = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
PED = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\n"


def _rows(tid="1", frames=range(1, 5), label="car", vx=1.0, vy=0.5, length=4.5, width=1.8):
    return "".join(f"{tid},{f},{f * 100},{label},{10 + f * 0.1},{-5.0},{vx},{vy},0.25,{length},{width}\n"
                   for f in frames)


CLEAN = _rows("1") + _rows("2", range(3, 9), "truck") + _rows("3", range(2, 4))
#: name -> (vehicle file body, whether the clean path takes it)
CASES = {
    "clean, two labels": (CLEAN, True),
    "clean, one label": (_rows("1") + _rows("2", range(2, 7)), True),
    # the largest |vx| and |vy| together exceed the speed bound, no single row does: checked per row, clean
    "speed bound per row": (_rows("1", vx=90.0, vy=0.0) + _rows("2", vx=0.0, vy=90.0), True),
    "id with a leading space": (_rows(" 7") + _rows("8"), True),
    "quoted id": (_rows('"1"') + _rows("2"), True),
    "speed over the bound": (_rows("1", vx=80.0, vy=80.0) + _rows("2"), False),
    "vx over the bound": (CLEAN + _rows("4", vx=101.0), False),
    "x NaN": (CLEAN.replace("10.1,", "NaN,", 1), False),
    "x not a number": (CLEAN.replace("10.1,", "abc,", 1), False),
    "vx empty": (CLEAN.replace(",1.0,0.5,", ",,0.5,", 1), False),
    "heading inf": (CLEAN.replace(",0.25,", ",inf,", 1), False),
    "id of spaces": (CLEAN + _rows("  "), False),
    "id empty": (CLEAN + _rows(""), False),
    "label folded": (CLEAN + _rows("4", label=" Car "), False),
    "label unknown": (CLEAN + _rows("4", label="ufo"), False),
    "label empty": (CLEAN + _rows("4", label=""), False),
    "frames out of order": (_rows("1", [3, 1, 2]) + _rows("2"), False),
    "track in two runs": (_rows("1", [1, 2]) + _rows("2") + _rows("1", [3, 4]), False),
    "duplicate track frame": (_rows("1", [1, 2, 2, 3]) + _rows("2"), False),
    "timestamp off its frame": (CLEAN.replace("2,200,", "2,260,", 1), False),
    "timestamp not rising": (_rows("1") + "1,5,300,car,1,1,0,0,0,4,2\n" + _rows("2"), False),
    "length zero": (CLEAN + _rows("4", length=0), False),
    "width over the bound": (CLEAN + _rows("4", width=11), False),
    "frame over the bound": (CLEAN + "9,20000001,2000000100,car,1,1,0,0,0,4,2\n", False),
    "x over the bound": (CLEAN.replace("10.1,", "200000.5,", 1), False),
    "short row": (CLEAN + "4,1,100,car,1,1\n", False),
    "blank line": (CLEAN + "\n" + _rows("4"), False),
    "newline in a quoted id": (CLEAN + _rows('"4\n"'), True),  # line numbers shift; nothing to report
    "one row": ("1,1,100,car,1,1,0,0,0,4,2\n", False),
}


def _ingest(tmp_path, name, body, clean: bool, monkeypatch, ped: str | None = None):
    taken = []
    orig = tracks.clean_tracks

    def spy(*a, **k):
        out = orig(*a, **k) if clean else None
        taken.append(out is not None)
        return out

    monkeypatch.setattr(tracks, "clean_tracks", spy)
    root = tmp_path / ("fast" if clean else "general")
    s = root / "raw" / "DR_T"
    write(s / "vehicle_tracks_000.csv", VEH + body)
    if ped is not None:
        write(s / "pedestrian_tracks_000.csv", PED + ped)
    try:
        ingest_interaction(s, root / "data")
    except Exception as e:  # the same error either way
        return ("error", str(e).replace(str(root), "ROOT")), taken
    return _tables(root / "data"), taken


def _tables(data):
    df = scan(data / "tracks").collect()
    rep = json.loads((data / "ingest_report.json").read_text())
    return df, rep["files"], rep["totals"]


@pytest.mark.parametrize("name", list(CASES))
def test_clean_path_equals_general_path(tmp_path, monkeypatch, name):
    body, fast = CASES[name]
    got, taken = _ingest(tmp_path, name, body, True, monkeypatch)
    want, _ = _ingest(tmp_path, name, body, False, monkeypatch)
    assert taken == [fast]
    if isinstance(want[0], str):  # an error, the same either way
        assert got == want
        return
    assert got[0].equals(want[0]) and got[0].schema == want[0].schema
    assert got[1:] == want[1:]


def test_clean_path_pedestrians_and_a_repaired_file_beside_a_clean_one(tmp_path, monkeypatch):
    ped = "P1,1,100,pedestrian/bicycle,5,6,1,1\nP1,2,200,pedestrian/bicycle,5.1,6,1,1\n"
    got, taken = _ingest(tmp_path, "ped", CLEAN + _rows("4", label=" Car "), True, monkeypatch, ped)
    want, _ = _ingest(tmp_path, "ped", CLEAN + _rows("4", label=" Car "), False, monkeypatch, ped)
    assert sorted(taken) == [False, True]  # the pedestrian file clean, the vehicle file repaired
    assert got[0].sort("track_id", "frame").equals(want[0].sort("track_id", "frame")) and got[1:] == want[1:]
    peds = got[0].filter(pl.col("track_id") == "P1")
    assert peds["heading"].null_count() == 2 and peds["agent_group"].to_list() == ["pedestrian"] * 2


@pytest.mark.parametrize("veh_rows, fast", [
    ([veh_row(1, f) for f in range(3)] + [veh_row(2, f, "bus") for f in range(2)], True),
    ([veh_row(1, 0), veh_row(1, 1, heading="", yaw="0.4"), veh_row(2, 0, "bus"), veh_row(2, 1, "bus")], False),
])
def test_clean_path_sind(tmp_path, monkeypatch, veh_rows, fast):
    out = {}
    for clean in (True, False):
        taken = []
        orig = tracks.clean_tracks

        def spy(*a, _clean=clean, _taken=taken, **k):
            r = orig(*a, **k) if _clean else None
            _taken.append(r is not None)
            return r

        monkeypatch.setattr(tracks, "clean_tracks", spy)
        root = tmp_path / str(clean)
        write_sind(root / "raw", veh_rows=veh_rows)
        ingest_sind(root / "raw", root / "data")
        monkeypatch.setattr(tracks, "clean_tracks", orig)
        out[clean] = (_tables(root / "data"), taken)
    (got, taken), (want, _) = out[True], out[False]
    assert sorted(taken) == sorted([fast, True])  # vehicles (a heading from yaw_rad is a repair), then pedestrians
    assert got[0].sort("track_id", "frame").equals(want[0].sort("track_id", "frame"))
    assert got[1:] == want[1:]


def test_time_line_drops_pairs_whose_frames_do_not_rise():
    """:func:`~satp.data.ingest.tracks.time_line` on a track whose frames run backwards while its time runs
    forwards: its half-track pairs (slope -100) are left out of the median (else it would be 0 and the nominal
    step would be used); the other track gives 100 ms, offset 0."""
    df = pl.DataFrame({"track_id": ["a"] * 4 + ["b"] * 4, "frame_id": [0, 1, 2, 3, 3, 2, 1, 0],
                       "timestamp_ms": [0.0, 100.0, 200.0, 300.0, 0.0, 100.0, 200.0, 300.0]})
    assert tracks.time_line(df, 90.0) == (100.0, 0.0, "data")
    # the backward track alone: no pair of rising frames, so the nominal step and the median offset
    assert tracks.time_line(df.filter(pl.col("track_id") == "b"), 90.0) == (90.0, 15.0, "nominal")


def test_time_line_fits_only_the_rows_near_the_line():
    """Rows 40 ms off the line (more than a quarter step) stay out of the least-squares refinement: the two
    tracks on the line give offset 0 (with the third track's rows in the fit it would be 13.3 ms)."""
    f = [0, 1, 2, 3]
    df = pl.DataFrame({"track_id": ["a"] * 4 + ["b"] * 4 + ["c"] * 4, "frame_id": f * 3,
                       "timestamp_ms": [100.0 * x for x in f] * 2 + [100.0 * x + 40 for x in f]})
    assert tracks.time_line(df, 90.0) == (100.0, 0.0, "data")
