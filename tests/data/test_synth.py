"""Tests of the synthetic SinD / INTERACTION generator (satp.data.synth)."""

from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from satp.data.synth import INTERACTION_SCENE, SIND_DT, SIND_SCENE, generate_record, synth_interaction, synth_sind
from satp.data.synth.generate import VIOLATION_NONE, VIOLATION_RED, VIOLATION_YELLOW
from satp.data.synth.population import SIND_TYPES

SIND_VEH = ("track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,yaw_rad,heading_rad,length,width,"
            "ax,ay,v_lon,v_lat,a_lon,a_lat").split(",")
SIND_PED = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,ax,ay".split(",")
REAL = Path(__file__).resolve().parents[3] / "shared" / "data"


@pytest.fixture(scope="module")
def sind_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sind")
    folders = synth_sind(out, records=1, minutes=2.0, seed=3)
    assert folders == [out / "Synthetic" / "syn_1"]
    return folders[0]


@pytest.fixture(scope="module")
def veh(sind_dir) -> pl.DataFrame:
    return pl.read_csv(sind_dir / "Veh_smoothed_tracks.csv")


@pytest.fixture(scope="module")
def vmeta(sind_dir) -> pl.DataFrame:
    return pl.read_csv(sind_dir / "Veh_tracks_meta.csv")


@pytest.fixture(scope="module")
def truth():
    return generate_record(SIND_SCENE, SIND_TYPES, 1.5, 11, SIND_DT, jaywalker_share=0.4, density=1.5)


def test_sind_layout_and_columns(sind_dir, veh):
    names = sorted(p.name for p in sind_dir.iterdir())
    assert names == ["Ped_smoothed_tracks.csv", "Ped_tracks_meta.csv", "TrafficLight_syn_1.csv",
                     "Veh_smoothed_tracks.csv", "Veh_tracks_meta.csv", "recording_metas.csv"]
    assert veh.columns == SIND_VEH
    ped = pl.read_csv(sind_dir / "Ped_smoothed_tracks.csv")
    assert ped.columns == SIND_PED
    assert ped["track_id"].str.starts_with("P").all() and (ped["agent_type"] == "pedestrian").all()
    assert set(veh["agent_type"].unique()) <= {"car", "truck", "bus", "motorcycle", "bicycle", "tricycle"}
    np.testing.assert_allclose(veh["timestamp_ms"].to_numpy(), veh["frame_id"].to_numpy() * 3000 / 29.97, rtol=0, atol=1e-9)
    assert veh["frame_id"].min() == 0 and veh["frame_id"].max() == round(2 * 60 / SIND_DT) - 1
    # rows sorted by track then frame, frames consecutive inside a track
    d = veh.select(pl.col("track_id").diff().alias("dt"), pl.col("frame_id").diff().alias("df"))
    assert ((d["dt"] > 0) | ((d["dt"] == 0) & (d["df"] == 1))).fill_null(True).all()
    # metadata matches the tracks
    meta = pl.read_csv(sind_dir / "Veh_tracks_meta.csv")
    agg = veh.group_by("track_id").agg(pl.col("frame_id").min().alias("i"), pl.col("frame_id").max().alias("f"),
                                       pl.len().alias("n"), pl.col("agent_type").first()).sort("track_id")
    assert meta["trackId"].to_list() == agg["track_id"].to_list()
    assert meta["initialFrame"].to_list() == agg["i"].to_list() and meta["Frame_nums"].to_list() == agg["n"].to_list()
    assert meta["class"].to_list() == agg["agent_type"].to_list()
    assert set(meta["CrossType"]) <= {"StraightCross", "LeftTurn", "RightTurn", "Others"}
    assert set(meta["Signal_Violation_Behavior"]) <= {VIOLATION_NONE, VIOLATION_RED, VIOLATION_YELLOW}
    rm = pl.read_csv(sind_dir / "recording_metas.csv")
    real = pl.read_csv(REAL / "sind/Tianjin/8_2_1/recording_metas.csv") if REAL.exists() else rm
    assert rm.columns == real.columns
    for c in ["car", "truck", "bus", "bicycle", "motorcycle", "tricycle"]:
        assert rm[c][0] == (meta["class"] == c).sum()
    assert rm["pedestrian"][0] == ped["track_id"].n_unique() and rm["Tps_num"][0] == meta.height + rm["pedestrian"][0]
    assert rm["Record duration"][0] == "120.0s"


def test_traffic_light_file(sind_dir):
    tl = pl.read_csv(sind_dir / "TrafficLight_syn_1.csv")
    assert tl.columns == ["RawFrameID", "timestamp(ms)"] + [f"Traffic light {i}" for i in range(1, 9)]
    assert tl["RawFrameID"][0] <= 0 < tl["RawFrameID"][1]
    np.testing.assert_allclose(tl["timestamp(ms)"].to_numpy(), tl["RawFrameID"].to_numpy() * 1000 / 29.97)
    a, b = tl["Traffic light 1"].to_numpy(), tl["Traffic light 2"].to_numpy()
    assert set(a) | set(b) == {0, 1, 3}
    assert not ((a != 0) & (b != 0)).any()  # never both phases open
    for i in (4, 5, 8):
        assert (tl[f"Traffic light {i}"].to_numpy() == a).all()
    # a 60 s cycle: phase A turns green every 1798 raw frames (29.97 Hz)
    starts = tl["RawFrameID"].to_numpy()[np.r_[False, (a[1:] == 1) & (a[:-1] != 1)]]
    assert np.all(np.diff(starts) == round(60 * 29.97)) or len(starts) < 2


def test_same_seed_byte_identical(tmp_path):
    a = synth_sind(tmp_path / "a", records=2, minutes=0.5, seed=5)
    b = synth_sind(tmp_path / "b", records=2, minutes=0.5, seed=5)
    c = synth_sind(tmp_path / "c", records=1, minutes=0.5, seed=6)
    for fa, fb in zip(a, b):
        names = sorted(p.name for p in fa.iterdir())
        _, mismatch, errors = filecmp.cmpfiles(fa, fb, names, shallow=False)
        assert mismatch == [] and errors == []
    assert not filecmp.cmp(a[0] / "Veh_smoothed_tracks.csv", c[0] / "Veh_smoothed_tracks.csv", shallow=False)
    assert not filecmp.cmp(a[0] / "Veh_smoothed_tracks.csv", a[1] / "Veh_smoothed_tracks.csv", shallow=False)


def test_interaction_format_and_shift(tmp_path, veh):
    folder = synth_interaction(tmp_path, scenario="SYN_X", minutes=1.0, seed=2)
    assert folder == tmp_path / "recorded_trackfiles" / "SYN_X"
    v = pl.read_csv(folder / "vehicle_tracks_000.csv")
    p = pl.read_csv(folder / "pedestrian_tracks_000.csv")
    assert v.columns == "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width".split(",")
    assert p.columns == "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy".split(",")
    assert v.schema["timestamp_ms"] == pl.Int64 and v.schema["track_id"] == pl.Int64
    assert (v["timestamp_ms"] == v["frame_id"] * 100).all() and v["frame_id"].min() == 1
    assert set(v["agent_type"]) <= {"car", "truck_bus"} and (p["agent_type"] == "pedestrian/bicycle").all()
    assert p["track_id"].str.starts_with("P").all()
    # three decimals like the release
    assert ((v["x"] * 1000).round(6) % 1 == 0).all()
    # a real distribution shift: faster cars, other place
    sv = np.hypot(v["vx"], v["vy"]).to_numpy()
    cars = veh.filter(pl.col("agent_type") == "car")
    ss = np.hypot(cars["vx"], cars["vy"]).to_numpy()
    assert np.percentile(sv, 90) > 1.15 * np.percentile(ss, 90)
    assert abs(v["x"].mean() - INTERACTION_SCENE.origin[0]) < 80


def test_speed_and_accel_plausible(veh, sind_dir):
    ped = pl.read_csv(sind_dir / "Ped_smoothed_tracks.csv")
    limits = {"car": 17.0, "truck": 14.0, "bus": 14.0, "motorcycle": 12.0, "bicycle": 8.0, "tricycle": 8.0}
    speed = np.hypot(veh["vx"], veh["vy"]).to_numpy()
    acc = np.hypot(veh["ax"], veh["ay"]).to_numpy()
    typ = veh["agent_type"].to_numpy()
    for t, vmax in limits.items():
        m = typ == t
        if m.sum() > 50:
            assert np.percentile(speed[m], 99) < vmax, t
            assert np.percentile(speed[m], 75) > 0.5, t
    assert np.percentile(acc, 99) < 4.0 and acc.max() < 9.0
    ps = np.hypot(ped["vx"], ped["vy"]).to_numpy()
    assert np.percentile(ps, 99) < 2.6 and 0.8 < np.median(ps[ps > 0.3]) < 1.8
    # heading of motion agrees with the velocity and the body yaw when moving
    mv = speed > 2.0
    dh = np.angle(np.exp(1j * (veh["heading_rad"].to_numpy() - np.arctan2(veh["vy"], veh["vx"]).to_numpy())))
    assert np.abs(dh[mv]).max() < 1e-9
    dy = np.angle(np.exp(1j * (veh["yaw_rad"].to_numpy() - veh["heading_rad"].to_numpy())))
    assert np.percentile(np.abs(dy[mv & (typ == "car")]), 99) < 0.15
    # v_lon is the speed along the yaw
    assert np.percentile(np.abs(veh["v_lon"].to_numpy() - speed)[mv & (typ == "car")], 99) < 0.2
    # position and velocity consistent: x(t+1) - x(t) ~ vx dt
    same = (veh["track_id"].diff() == 0).fill_null(False).to_numpy()[1:]
    dx = np.diff(veh["x"].to_numpy())[same]
    vmid = 0.5 * (veh["vx"].to_numpy()[1:] + veh["vx"].to_numpy()[:-1])[same]
    assert np.percentile(np.abs(dx - vmid * SIND_DT), 99) < 0.05


def test_no_overlap_in_lane(truth):
    r, sim = truth, truth.veh_sim
    p = r.veh_pop.path[sim.agent]
    on_in = sim.s < r.vpaths.s_stop[p]  # on the shared entry lane
    key = r.vpaths.lane_in[p][on_in]
    k, s, a = sim.k[on_in], sim.s[on_in], sim.agent[on_in]
    o = np.lexsort((s, key, k))
    same = (k[o][1:] == k[o][:-1]) & (key[o][1:] == key[o][:-1])
    gap = np.diff(s[o])[same] - 0.5 * (r.veh_pop.length[a[o][1:]] + r.veh_pop.length[a[o][:-1]])[same]
    assert same.sum() > 1000
    assert gap.min() > 0.0


def test_every_red_light_runner_labelled(sind_dir, veh, vmeta):
    """Stop-line crossings reconstructed from the raw file and the light file give the labels."""
    tl = pl.read_csv(sind_dir / "TrafficLight_syn_1.csv")
    ch_t = tl["timestamp(ms)"].to_numpy() / 1000.0
    sc = SIND_SCENE
    x, y = veh["x"].to_numpy(), veh["y"].to_numpy()
    tid = veh["track_id"].to_numpy()
    t = veh["timestamp_ms"].to_numpy() / 1000.0
    meta = {r["trackId"]: r for r in vmeta.iter_rows(named=True)}
    L = np.array([meta[i]["length"] for i in tid])
    checked = labelled = 0
    for arm in range(4):
        light = tl[f"Traffic light {1 if arm % 2 == 0 else 2}"].to_numpy()
        al, la = sc.to_arm(arm, np.stack([x, y], 1))
        front = al - 0.5 * L  # inbound: the front is nearer the centre
        inb = (la > 0) & (la < sc.half_width)
        cross = np.flatnonzero(inb[:-1] & inb[1:] & (tid[:-1] == tid[1:]) & (front[:-1] > sc.stop_line) & (front[1:] <= sc.stop_line))
        for i in cross:
            m = meta[tid[i]]
            if m["CrossType"] == "RightTurn":
                continue
            j = np.searchsorted(ch_t, t[i + 1], side="right") - 1
            if min(abs(t[i + 1] - ch_t[j]), abs(ch_t[min(j + 1, len(ch_t) - 1)] - t[i + 1])) < 0.4:
                continue  # too close to a light change to tell
            checked += 1
            if light[j] == 0:
                labelled += 1
                assert m["Signal_Violation_Behavior"] == VIOLATION_RED, m
            elif light[j] == 1:
                assert m["Signal_Violation_Behavior"] == VIOLATION_NONE, m
    assert checked > 30 and labelled >= 1
    assert (vmeta["Signal_Violation_Behavior"] == VIOLATION_RED).sum() >= labelled


def test_pedestrians_on_crosswalks_except_jaywalkers(truth):
    ped, pop = truth.ped, truth.ped_pop
    xy = np.stack([ped.x, ped.y], 1)
    off = SIND_SCENE.in_roadway(xy) & ~SIND_SCENE.on_crosswalk(xy)
    jay = pop.runner[ped.agent]
    assert not off[~jay].any()
    jay_agents = np.unique(ped.agent[jay])
    off_agents = np.unique(ped.agent[off])
    assert jay_agents.size >= 3
    # every jaywalker that reached the far side of the arm walked off the crosswalks
    done = np.array([ped.s[ped.agent == a].max() > truth.ppaths.s_stop[pop.path[a]] + 25 for a in jay_agents])
    assert set(jay_agents[done]) <= set(off_agents) and done.sum() >= 2


def test_cv_error_larger_on_turns_and_violators(tmp_path):
    folder = synth_sind(tmp_path, records=1, minutes=4.0, seed=1)[0]
    veh = pl.read_csv(folder / "Veh_smoothed_tracks.csv", columns=["track_id", "frame_id", "x", "y"])
    meta = pl.read_csv(folder / "Veh_tracks_meta.csv")
    two_w = meta.filter(pl.col("class").is_in(["bicycle", "motorcycle", "tricycle"]))["trackId"]
    veh = veh.filter(pl.col("track_id").is_in(two_w.implode()))  # compare within the two-wheelers
    v2 = veh.filter(pl.col("frame_id") % 5 == 0).sort("track_id", "frame_id")  # 9.99 Hz -> ~2 Hz
    tid, x, y = v2["track_id"].to_numpy(), v2["x"].to_numpy(), v2["y"].to_numpy()
    h = 6  # 3 s at 2 Hz
    i = np.arange(1, len(tid) - h)
    ok = (tid[i - 1] == tid[i]) & (tid[i + h] == tid[i])
    i = i[ok]
    px = x[i] + (x[i] - x[i - 1]) * h
    py = y[i] + (y[i] - y[i - 1]) * h
    err = np.hypot(px - x[i + h], py - y[i + h])
    lab = dict(zip(meta["trackId"], zip(meta["CrossType"], meta["Signal_Violation_Behavior"])))
    ct = np.array([lab[t][0] for t in tid[i]])
    vio = np.array([lab[t][1] == VIOLATION_RED for t in tid[i]])
    straight = (ct == "StraightCross") & ~vio
    turning = np.isin(ct, ["LeftTurn", "RightTurn"]) & ~vio
    assert straight.sum() > 80 and turning.sum() > 80 and vio.sum() > 20
    e_s, e_t, e_v = err[straight].mean(), err[turning].mean(), err[vio].mean()
    assert e_t > 1.3 * e_s, (e_s, e_t)
    assert e_v > 1.15 * e_s, (e_s, e_v)
    # the hard tail: share of 3 s windows with a CV error above 2 m
    h_s, h_t, h_v = [(err[m] > 2.0).mean() for m in (straight, turning, vio)]
    assert h_t > 1.3 * h_s and h_v >= h_s, (h_s, h_t, h_v)


def test_plot_png(tmp_path, sind_dir):
    from satp.data.synth.plot import plot_sind_record

    png = plot_sind_record(sind_dir, SIND_SCENE, tmp_path / "p.png")
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_cli(tmp_path):
    from typer.testing import CliRunner

    from satp.cli import app

    res = CliRunner().invoke(app, ["synth", "interaction", str(tmp_path / "i"), "--minutes", "0.3", "--seed", "1",
                                   "--plot", str(tmp_path / "i.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "i/recorded_trackfiles/SYN_Intersection_VA/vehicle_tracks_000.csv").exists()
    assert (tmp_path / "i.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_param_named():
    with pytest.raises(ValueError, match="unknown synth parameter.*'lanes'"):
        synth_sind("/nonexistent-never-written", minutes=0.1, lanes=3)


def test_round_trip_through_ingest(tmp_path, sind_dir):
    ingest = pytest.importorskip("satp.data.ingest")
    if not hasattr(ingest, "ingest_sind"):
        pytest.skip("satp.data.ingest.ingest_sind not available yet")
    from satp.contracts.tables import scan

    raw = sind_dir.parents[1]
    ingest.ingest_sind(raw, tmp_path / "data")
    tr = scan(tmp_path / "data" / "tracks").collect()
    veh = pl.read_csv(sind_dir / "Veh_smoothed_tracks.csv")
    ped = pl.read_csv(sind_dir / "Ped_smoothed_tracks.csv")
    assert tr.height == veh.height + ped.height
    got = tr.group_by("track_id").agg(pl.col("raw_agent_type").first(), pl.len()).sort("track_id")
    want = pl.concat([veh.select(pl.col("track_id").cast(pl.String), "agent_type"),
                      ped.select("track_id", "agent_type")]).group_by("track_id").agg(
        pl.col("agent_type").first().alias("raw_agent_type"), pl.len()).sort("track_id")
    assert got.to_dicts() == want.to_dicts()
