"""Raw SinD CSV -> ingest -> resample -> build_windows against an independent np.interp implementation."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

try:
    from satp.data.ingest import ingest_sind
    from satp.data.resample import resample
except ImportError as e:  # pragma: no cover - the ingest/resample stages live in another area
    pytest.skip(f"satp.data.ingest.ingest_sind / satp.data.resample.resample not importable: {e}", allow_module_level=True)

from satp.contracts.window_store import WindowStore
from satp.data.windows import build_windows

DT_MS = 100.1  # SinD: 29.97 / 3 Hz


def _tracks(n_frames: int = 140):
    """Raw tracks {track_id: (frame_ids, t_s, x, y, type)} with curved, non-linear paths."""
    fr = np.arange(n_frames)
    t = fr * DT_MS / 1000.0
    out = {
        "1": (fr, 3.0 * t + 0.2 * t**2, 10.0 + np.sin(t), "car"),
        "2": (fr[20:], -5.0 + 2.0 * t[20:], 4.0 * np.cos(0.3 * t[20:]), "bus"),  # appears at 2.0 s
        "3": (fr[:60], 20.0 - 8.0 * t[:60], -3.0 + 0.5 * t[:60] ** 1.5, "bicycle"),  # leaves at 5.9 s
        "P0": (fr[:81], 1.0 + 1.2 * t[:81], 2.0 - 0.4 * t[:81], "pedestrian"),  # leaves at 8.0 s
    }
    return {k: (f, f * DT_MS / 1000.0, x, y, ty) for k, (f, x, y, ty) in out.items()}


def _write_csvs(raw, tracks):
    rec = raw / "Tianjin" / "8_9_1"
    rec.mkdir(parents=True)
    veh, ped = [], []
    for tid, (f, t, x, y, ty) in tracks.items():
        vx, vy = np.gradient(x, t), np.gradient(y, t)
        base = {"track_id": tid, "frame_id": f, "timestamp_ms": np.round(f * DT_MS, 1), "agent_type": ty,
                "x": x, "y": y, "vx": vx, "vy": vy}
        if tid.startswith("P"):
            ped.append(pl.DataFrame({**base, "ax": 0.0, "ay": 0.0}))
        else:
            yaw = np.arctan2(vy, vx)
            veh.append(pl.DataFrame({**base, "yaw_rad": yaw, "heading_rad": yaw, "length": 4.5, "width": 1.8,
                                     "ax": 0.0, "ay": 0.0, "v_lon": 0.0, "v_lat": 0.0, "a_lon": 0.0, "a_lat": 0.0}))
    pl.concat(veh).write_csv(rec / "Veh_smoothed_tracks.csv")
    pl.concat(ped).write_csv(rec / "Ped_smoothed_tracks.csv")


def _expected(tracks, k0: int, hz: float = 2.0, history: int = 6, future: int = 6):
    """Independent: per agent np.interp of the raw track at the 2 Hz times, minus the mean at t0."""
    ks = np.arange(k0 - history + 1, k0 + future + 1)
    pos, obs = {}, {}
    for tid, (_, t, x, y, _) in tracks.items():
        tg = ks / hz
        inside = (tg >= t[0] - 1e-12) & (tg <= t[-1] + 1e-12)
        pos[tid] = np.stack([np.interp(tg, t, x), np.interp(tg, t, y)], 1)
        obs[tid] = inside
    now = [a for a in tracks if obs[a][history - 1]]
    origin = np.mean([pos[a][history - 1] for a in now], axis=0)
    return {a: (np.where(obs[a][:, None], pos[a] - origin, 0.0), obs[a]) for a in now}, origin


def test_raw_csv_to_windows_matches_interp(tmp_path):
    tracks = _tracks()
    _write_csvs(tmp_path / "raw", tracks)
    data = tmp_path / "data"
    ingest_sind(tmp_path / "raw", data)
    resample(data)
    rep = build_windows(data, splits={"records": {"8_9_1": "test"}}, require_splits=())
    st = WindowStore(data / "windows")
    smp, idx = st.samples, st.index
    # grid: k = 0 .. floor(13.9139 * 2) = 27; t0 k in 5 .. 21
    assert smp["t0"].to_list() == [k / 2 for k in range(5, 22)] and rep["n_samples"] == 17
    for row in smp.iter_rows(named=True):
        k0 = round(row["t0"] * 2)
        exp, origin = _expected(tracks, k0)
        sid = row["sample_id"]
        np.testing.assert_allclose(st.array("origin")[sid], origin, atol=1e-6)
        slots = idx.filter(pl.col("sample_id") == sid)
        assert sorted(slots["track_id"].to_list()) == sorted(exp)
        for r in slots.iter_rows(named=True):
            rel, ob = exp[r["track_id"]]
            v = r["slot"]
            got = np.concatenate([st.array("hist_xy")[sid, :, :, v].T, st.array("fut_xy")[sid, :, :, v].T])
            np.testing.assert_allclose(got, rel, atol=1e-6)
            np.testing.assert_array_equal(st.array("features")[sid, 3, :, v], ob[:6])
            np.testing.assert_array_equal(st.array("fut_mask")[sid, :, v], ob[6:])
            assert r["is_target"] == bool(ob.all())
    types = dict(zip(idx["track_id"], idx["agent_group"]))
    assert types == {"1": "small_vehicle", "2": "big_vehicle", "3": "two_wheeler", "P0": "pedestrian"}
