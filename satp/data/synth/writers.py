"""Writers of the raw SinD and INTERACTION CSV layouts (streamed in row chunks)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.data.synth.generate import RecordData
from satp.data.synth.kinematics import Tracks

CHUNK = 200_000  # rows per CSV write
SIND_VEH_COLS = [
    "track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "yaw_rad",
    "heading_rad", "length", "width", "ax", "ay", "v_lon", "v_lat", "a_lon", "a_lat",
]
SIND_PED_COLS = ["track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "ax", "ay"]
SIND_CLASSES = ["car", "truck", "bus", "bicycle", "motorcycle", "tricycle", "pedestrian"]
RAW_FPS = 29.97


def _stream(path: Path, n: int, make_chunk) -> None:
    """Write ``make_chunk(lo, hi) -> DataFrame`` for row ranges to one CSV with one header."""
    with open(path, "wb") as fh:
        if n == 0:
            make_chunk(0, 0).write_csv(fh)
        for lo in range(0, max(n, 1), CHUNK) if n else []:
            make_chunk(lo, min(n, lo + CHUNK)).write_csv(fh, include_header=lo == 0)


def _ids(tr: Tracks) -> tuple[np.ndarray, np.ndarray]:
    """Track numbers 1.. in order of first appearance (then agent index) and the row -> id map."""
    agents = np.unique(tr.agent)
    fk = np.full(agents.max() + 1 if agents.size else 0, np.iinfo(np.int64).max)
    np.minimum.at(fk, tr.agent, tr.k)
    order = agents[np.lexsort((agents, fk[agents]))]
    num = np.zeros(agents.max() + 1 if agents.size else 0, dtype=np.int64)
    num[order] = np.arange(1, order.size + 1)
    return order, num


def track_meta(tr: Tracks) -> pl.DataFrame:
    """Per agent: agent index, first and last frame and the row count."""
    df = pl.DataFrame({"agent": tr.agent, "k": tr.k})
    return df.group_by("agent").agg(
        pl.col("k").min().alias("initialFrame"), pl.col("k").max().alias("finalFrame"), pl.len().alias("Frame_nums")
    ).sort("agent")


def write_sind_record(rec: RecordData, folder: Path, record: str, record_no: int, city: str, rng) -> dict:
    """Write one SinD record folder's six CSVs into ``folder``; return class counts."""
    dt_ms = rec.dt * 1000.0
    vt, pt = rec.veh, rec.ped
    _, vnum = _ids(vt)
    _, pnum = _ids(pt)
    vp = rec.veh_pop
    # vehicle rows must be sorted by written track id then frame
    vo = np.lexsort((vt.k, vnum[vt.agent])) if vt.agent.size else np.zeros(0, dtype=np.int64)
    po = np.lexsort((pt.k, pnum[pt.agent])) if pt.agent.size else np.zeros(0, dtype=np.int64)

    def veh_chunk(lo, hi):
        i = vo[lo:hi]
        ag = vt.agent[i]
        c, s_ = np.cos(vt.yaw[i]), np.sin(vt.yaw[i])
        vx, vy, ax, ay = vt.vx[i], vt.vy[i], vt.ax[i], vt.ay[i]
        return pl.DataFrame({
            "track_id": vnum[ag], "frame_id": vt.k[i], "timestamp_ms": vt.k[i] * dt_ms,
            "agent_type": vp.type_name[ag].astype(str), "x": vt.x[i], "y": vt.y[i], "vx": vx, "vy": vy,
            "yaw_rad": vt.yaw[i], "heading_rad": vt.heading[i], "length": vp.length[ag], "width": vp.width[ag],
            "ax": ax, "ay": ay, "v_lon": vx * c + vy * s_, "v_lat": -vx * s_ + vy * c,
            "a_lon": ax * c + ay * s_, "a_lat": -ax * s_ + ay * c,
        }, schema_overrides={"agent_type": pl.String})

    def ped_chunk(lo, hi):
        i = po[lo:hi]
        ag = pt.agent[i]
        return pl.DataFrame({
            "track_id": np.char.add("P", pnum[ag].astype(str)) if i.size else np.zeros(0, dtype=str),
            "frame_id": pt.k[i], "timestamp_ms": pt.k[i] * dt_ms,
            "agent_type": np.full(i.size, "pedestrian"), "x": pt.x[i], "y": pt.y[i],
            "vx": pt.vx[i], "vy": pt.vy[i], "ax": pt.ax[i], "ay": pt.ay[i],
        }, schema_overrides={"track_id": pl.String, "agent_type": pl.String})

    _stream(folder / "Veh_smoothed_tracks.csv", vo.size, veh_chunk)
    _stream(folder / "Ped_smoothed_tracks.csv", po.size, ped_chunk)
    vm = track_meta(vt)
    ag = vm["agent"].to_numpy()
    vmeta = pl.DataFrame({
        "trackId": vnum[ag], "initialFrame": vm["initialFrame"], "finalFrame": vm["finalFrame"],
        "Frame_nums": vm["Frame_nums"], "width": vp.width[ag], "length": vp.length[ag],
        "class": vp.type_name[ag].astype(str), "CrossType": rec.cross_type()[ag].astype(str),
        "Signal_Violation_Behavior": rec.violation()[ag].astype(str),
    }).sort("trackId")
    vmeta.write_csv(folder / "Veh_tracks_meta.csv")
    pm = track_meta(pt)
    pag = pm["agent"].to_numpy()
    pmeta = pl.DataFrame({
        "num": pnum[pag], "trackId": np.char.add("P", pnum[pag].astype(str)) if pag.size else np.zeros(0, str),
        "initialFrame": pm["initialFrame"], "finalFrame": pm["finalFrame"], "Frame_nums": pm["Frame_nums"],
        "class": np.full(pag.size, "pedestrian"),
    }, schema_overrides={"trackId": pl.String, "class": pl.String}).sort("num").drop("num")
    pmeta.write_csv(folder / "Ped_tracks_meta.csv")
    lights(rec).write_csv(folder / f"TrafficLight_{record}.csv")
    counts = {c: int((vmeta["class"] == c).sum()) for c in SIND_CLASSES[:-1]}
    counts["pedestrian"] = pmeta.height
    weekday = ["Monday", "Tuesday", "Wednesday", "Thursday", "Friday", "Saturday", "Sunday"][int(rng.integers(7))]
    hour = int(rng.integers(7, 19))
    pl.DataFrame({
        "RecordingID": [record_no], "City": [city], "Record weekday": [weekday],
        "Record time period": [f"{hour}:00-{hour + 1}:00"], "Weather": ["sunny"], "Raw frame rate": [RAW_FPS],
        "Record duration": [f"{rec.n_frames * rec.dt:.1f}s"], "Tps_num": [vmeta.height + pmeta.height],
        **{c: [counts[c]] for c in SIND_CLASSES},
    }).write_csv(folder / "recording_metas.csv")
    return counts


def lights(rec: RecordData) -> pl.DataFrame:
    """Traffic-light state changes at raw (29.97 Hz) frames, Tianjin layout (0 red, 1 green, 3 yellow).

    Lights 1, 4, 5, 8 show phase A (arms 0 and 2), lights 2, 3, 6, 7 phase B.
    The first row is the last change before frame 0 (negative RawFrameID).
    """
    sc = rec.scene
    step = 3 if abs(rec.dt - 3 / RAW_FPS) < 1e-9 else 1
    fps = RAW_FPS if step == 3 else 1.0 / rec.dt
    raw = np.arange(-int(np.ceil(sc.cycle * fps)), rec.n_frames * step + 1)
    t = raw / fps
    a, b = sc.phase_state(t)
    code = a * 10 + b
    ch = np.flatnonzero(np.r_[True, code[1:] != code[:-1]])
    first = ch[raw[ch] <= 0].max()
    ch = ch[ch >= first]
    cols = {"RawFrameID": raw[ch], "timestamp(ms)": raw[ch] * (1000.0 / fps)}
    for li in range(1, 9):
        cols[f"Traffic light {li}"] = (a if li in (1, 4, 5, 8) else b)[ch]
    return pl.DataFrame(cols)


def write_interaction(rec: RecordData, folder: Path) -> None:
    """Write ``vehicle_tracks_000.csv`` and ``pedestrian_tracks_000.csv`` (3-decimal values).

    Cyclists and pedestrians go to the pedestrian file as ``pedestrian/bicycle``.
    Frames start at 1; timestamp_ms = frame * 100.
    """
    vt, pt, vp = rec.veh, rec.ped, rec.veh_pop
    motor = vp.kind[vt.agent] == 0
    _, vnum = _ids(_mask(vt, motor))
    bike = _mask(vt, ~motor)
    _, pnum = _ids(_concat(bike, pt, len(vp.t_arr)))
    vm = _mask(vt, motor)
    vo = np.lexsort((vm.k, vnum[vm.agent])) if vm.agent.size else np.zeros(0, dtype=np.int64)

    def veh_chunk(lo, hi):
        i = vo[lo:hi]
        ag = vm.agent[i]
        f = vm.k[i] + 1
        return pl.DataFrame({
            "track_id": vnum[ag], "frame_id": f, "timestamp_ms": f * 100, "agent_type": vp.type_name[ag].astype(str),
            "x": vm.x[i], "y": vm.y[i], "vx": vm.vx[i], "vy": vm.vy[i], "psi_rad": vm.yaw[i],
            "length": vp.length[ag], "width": vp.width[ag],
        }, schema_overrides={"agent_type": pl.String}).with_columns(
            pl.col("x", "y", "vx", "vy", "psi_rad").round(3), pl.col("length", "width").round(2)
        )

    allp = _concat(bike, pt, len(vp.t_arr))
    po = np.lexsort((allp.k, pnum[allp.agent])) if allp.agent.size else np.zeros(0, dtype=np.int64)

    def ped_chunk(lo, hi):
        i = po[lo:hi]
        f = allp.k[i] + 1
        return pl.DataFrame({
            "track_id": np.char.add("P", pnum[allp.agent[i]].astype(str)) if i.size else np.zeros(0, str),
            "frame_id": f, "timestamp_ms": f * 100, "agent_type": np.full(i.size, "pedestrian/bicycle"),
            "x": allp.x[i], "y": allp.y[i], "vx": allp.vx[i], "vy": allp.vy[i],
        }, schema_overrides={"track_id": pl.String, "agent_type": pl.String}).with_columns(
            pl.col("x", "y", "vx", "vy").round(3)
        )

    _stream(folder / "vehicle_tracks_000.csv", vo.size, veh_chunk)
    _stream(folder / "pedestrian_tracks_000.csv", po.size, ped_chunk)


def _mask(tr: Tracks, m: np.ndarray) -> Tracks:
    return Tracks(*(getattr(tr, f)[m] for f in Tracks.__dataclass_fields__))


def _concat(a: Tracks, b: Tracks, shift: int) -> Tracks:
    """Rows of ``a`` then ``b`` with ``b``'s agent indices shifted by ``shift`` (distinct ids)."""
    out = {f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in Tracks.__dataclass_fields__}
    out["agent"] = np.concatenate([a.agent, b.agent + shift])
    return Tracks(**out)
