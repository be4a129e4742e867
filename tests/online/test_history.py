"""The online glue equals the offline code: resampling of irregular timestamps, slot choice, frame inputs."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from satp.data.resample import resample_frame
from satp.data.windows import densify
from satp.online.frames import as_frame
from satp.online.history import GridHistory, nearest_slots


def _irregular_tracks(seed: int = 0, n_tracks: int = 12, seconds: float = 12.0) -> pl.DataFrame:
    """Tracks sampled at jittered, shared frame times (~7.3 Hz), each alive for a random span, some with gaps."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.08, 0.2, int(seconds / 0.08)))
    times = times[times < seconds]
    rows = []
    for j in range(n_tracks):
        a, b = sorted(rng.choice(len(times), 2, replace=False))
        t = times[a:b + 1]
        if j % 4 == 0 and len(t) > 10:  # a gap longer than max_gap: no interpolation across it
            t = np.concatenate([t[:3], t[3:][t[3:] > t[2] + 0.8]])
        x0, y0, vx, vy = rng.normal(0, 15), rng.normal(0, 15), rng.normal(0, 3), rng.normal(0, 3)
        for tt in t:
            rows.append({"track_id": f"v{j}", "agent_type": "car" if j % 3 else "pedestrian", "t": float(tt),
                         "x": x0 + vx * tt + 0.1 * np.sin(tt), "y": y0 + vy * tt, "vx": vx, "vy": vy,
                         "heading": float(np.arctan2(vy, vx)) if j % 3 else None})
    return pl.DataFrame(rows).with_columns(pl.col("heading").cast(pl.Float64)).sort("t", "track_id")


def _canon(df: pl.DataFrame) -> pl.DataFrame:
    from satp.contracts.agents import TYPE_TO_GROUP

    return df.with_columns(pl.lit("loc").alias("location"), pl.col("agent_type").alias("raw_agent_type"),
                           pl.col("agent_type").replace_strict(TYPE_TO_GROUP).alias("agent_group"),
                           pl.lit(None, pl.Float64).alias("length"), pl.lit(None, pl.Float64).alias("width"))


def test_online_grid_equals_offline_resampler():
    tracks = _irregular_tracks()
    off = resample_frame(_canon(tracks), 2.0, 0.5)
    H = 4
    h = GridHistory(2.0, H, 50, 0.5)
    seen = 0
    for fr in tracks.partition_by("t", maintain_order=True):
        k = h.push(as_frame(fr))
        if k is None:
            continue
        want = off.filter(pl.col("frame") == k).sort("track_id")
        col = np.searchsorted(h.ids, want["track_id"].to_numpy().astype(str))
        got_ids = h.ids[~np.isnan(h.xyh[0, -1])]
        assert sorted(got_ids.tolist()) == want["track_id"].to_list(), f"grid frame {k}"
        np.testing.assert_array_equal(h.xyh[0, -1, col], want["x"].to_numpy())
        np.testing.assert_array_equal(h.xyh[1, -1, col], want["y"].to_numpy())
        seen += want.height
    assert seen > 50


@pytest.mark.parametrize("V", [3, 8, 40])
def test_choose_slots_equals_densify(V):
    rng = np.random.default_rng(V)
    n = 25
    x, y = rng.normal(0, 10, n).round(0), rng.normal(0, 10, n).round(0)  # rounded: ties in distance occur
    x[[2, 7]] = np.nan
    ids = [f"a{i:02d}" for i in range(n)]
    df = pl.DataFrame({"location": "l", "track_id": ids, "agent_type": "car", "agent_group": "small_vehicle",
                       "frame": 0, "t": 0.0, "x": x, "y": y, "vx": 0.0, "vy": 0.0, "heading": 0.0}).filter(
        pl.col("x").is_not_nan())
    d = densify(df, "d", "r", V, 2.0)
    got = nearest_slots(x, y, V)
    # densify's agent index = rank among the observed tracks; map ours (index among all n) to it
    observed = np.flatnonzero(~np.isnan(x))
    assert np.searchsorted(observed, got).tolist() == d.slots[0][d.slots[0] < d.n_agents].tolist()


def test_frame_containers_agree():
    import pandas as pd

    df = pl.DataFrame({"track_id": [3, 1, 2], "agent_type": ["car", "pedestrian", "bus"], "x": [1.0, 2.0, 3.0],
                       "y": [0.0, 1.0, 2.0], "t": [0.5] * 3, "vx": [1.0, 0.0, 2.0]})
    a, b = as_frame(df), as_frame(df.to_pandas())
    c = as_frame(df.to_pandas().to_records(index=False))
    for f in (b, c):
        assert f.ids.tolist() == a.ids.tolist() == ["1", "2", "3"]
        np.testing.assert_array_equal(f.x, a.x)
        np.testing.assert_array_equal(f.vx, a.vx)
        assert f.agent_group.tolist() == ["pedestrian", "big_vehicle", "small_vehicle"]
    assert np.isnan(a.vy).all() and np.isnan(a.heading).all()
    assert isinstance(pd.DataFrame(), object)


@pytest.mark.parametrize("bad,match", [
    ({"t": [0.5, 0.6]}, "one finite time"),
    ({"track_id": [1, 1]}, "occurs twice"),
    ({"x": [0.0, float("nan")]}, "non-finite x"),
])
def test_bad_frames_raise_value_error(bad, match):
    base = {"track_id": [1, 2], "agent_type": ["car", "car"], "x": [0.0, 1.0], "y": [0.0, 1.0], "t": [0.5, 0.5]}
    with pytest.raises(ValueError, match=match):
        as_frame(pl.DataFrame({**base, **bad}))
    with pytest.raises(ValueError, match="missing column"):
        as_frame(pl.DataFrame({k: v for k, v in base.items() if k != "y"}))
    with pytest.raises(ValueError, match="expected a polars or pandas"):
        as_frame([1, 2, 3])


def test_time_must_increase():
    h = GridHistory(2.0, 4, 10)
    f = as_frame(pl.DataFrame({"track_id": [1], "agent_type": ["car"], "x": [0.0], "y": [0.0], "t": [1.0]}))
    h.push(f)
    with pytest.raises(ValueError, match="not after the previous frame"):
        h.push(f)


def test_time_jump_and_disappearing_tracks():
    """A jump longer than the history empties the ring; a track gone for T_h grid frames is dropped."""
    h = GridHistory(2.0, 3, 10)

    def frame(t, ids):
        return as_frame(pl.DataFrame({"track_id": ids, "agent_type": ["car"] * len(ids), "x": [float(t)] * len(ids),
                                      "y": [0.0] * len(ids), "t": [t] * len(ids)}))

    for t in (0.0, 0.5, 1.0):
        assert h.push(frame(t, ["a", "b"])) == int(t * 2)
    assert h.window().arrays["features"][0, 3].sum(0)[:2].tolist() == [3.0, 3.0]
    for t in (1.5, 2.0):
        h.push(frame(t, ["a"]))
    assert h.ids.tolist() == ["a", "b"]  # b last seen 1.0 s: still in the 3-frame ring
    h.push(frame(2.5, ["a"]))
    assert h.ids.tolist() == ["a"]
    assert h.push(frame(20.0, ["c"])) == 40
    assert h.ids.tolist() == ["c"] and np.isnan(h.xyh[0, :-1]).all()
    w = h.window()
    assert w.ids[0] == "c" and w.arrays["features"][0, 3, :, 0].tolist() == [0.0, 0.0, 1.0]
    assert h.push(frame(20.3, ["c"])) is None  # no grid time passed
