"""2 Hz resampling against hand-computed values (SinD 100.1 ms, INTERACTION 100 ms steps)."""

from __future__ import annotations

import math

import polars as pl
import pytest

from satp.contracts import schemas
from satp.data.ingest import ingest_interaction
from satp.data.resample import resample, resample_frame
from satp.contracts.tables import scan
from tests.data.test_ingest_sind import write

SIND_STEP = 100.10010010010012 / 1000  # s, = 100/999 s


def track(ts, xs, heading=None, tid="1"):
    n = len(ts)
    return pl.DataFrame({
        "location": ["L"] * n, "track_id": [tid] * n, "agent_type": ["car"] * n, "raw_agent_type": ["car"] * n,
        "agent_group": ["small_vehicle"] * n, "frame": list(range(n)), "t": ts, "x": xs, "y": [1.0] * n,
        "vx": [2.0 * v for v in xs], "vy": [None] * n, "heading": heading or [0.0] * n, "length": [4.0] * n,
        "width": [1.8] * n,
    }, schema=schemas.load("tracks").polars_schema(exclude_partitions=True))


def test_sind_steps():
    ts = [i * SIND_STEP for i in range(11)]  # 0 .. 1.001 s
    out = resample_frame(track(ts, [float(i) for i in range(11)]))
    assert out["frame"].to_list() == [0, 1, 2] and out["t"].to_list() == [0.0, 0.5, 1.0]
    # x = i at t = i * 100/999 s, so x(t) = 9.99 t: 0.5 s lies between samples 4 (0.4004 s) and 5 (0.5005 s)
    assert out["x"].to_list() == pytest.approx([0.0, 4.995, 9.99], abs=1e-12)
    assert out["vx"].to_list() == pytest.approx([0.0, 9.99, 19.98], abs=1e-12)
    assert out["vy"].to_list() == [None] * 3 and out["length"].to_list() == [4.0] * 3
    assert out["y"].to_list() == [1.0] * 3


def test_heading_on_circle():
    ts = [i * SIND_STEP for i in range(11)]
    hd = [3.1] * 5 + [-3.1] * 6  # crosses +-pi between samples 4 and 5
    out = resample_frame(track(ts, [0.0] * 11, hd))
    w = (0.5 - 4 * SIND_STEP) / SIND_STEP  # 0.995
    d = -6.2 + 2 * math.pi
    want = 3.1 + w * d - 2 * math.pi
    assert out["heading"].to_list() == pytest.approx([3.1, want, -3.1], abs=1e-9)


def test_interaction_steps_no_extrapolation():
    ts = [f / 10 for f in range(1, 11)]  # timestamp_ms 100 .. 1000
    out = resample_frame(track(ts, [2.0 * f for f in range(1, 11)]))
    assert out["frame"].to_list() == [1, 2]  # t = 0 lies before the first sample
    assert out["x"].to_list() == pytest.approx([10.0, 20.0], abs=1e-12)


def test_gap_not_interpolated():
    ts = [0.1, 0.2, 0.3, 0.9, 1.0, 1.1, 1.2]
    xs = [1.0, 2.0, 3.0, 9.0, 10.0, 11.0, 12.0]
    out = resample_frame(track(ts, xs), max_gap=0.5)
    assert out["frame"].to_list() == [2]
    out = resample_frame(track(ts, xs), max_gap=1.0)
    assert out["frame"].to_list() == [1, 2] and out["x"].to_list() == pytest.approx([5.0, 10.0])


def test_two_tracks_independent():
    a = track([0.0, 0.5, 1.0], [0.0, 1.0, 2.0], tid="a")
    b = track([0.25, 0.75], [0.0, 5.0], tid="b")
    out = resample_frame(pl.concat([a, b]))
    assert out.select("track_id", "frame", "x").rows() == [("a", 0, 0.0), ("a", 1, 1.0), ("a", 2, 2.0), ("b", 1, 2.5)]


def test_resample_end_to_end(tmp_path):
    s = tmp_path / "raw" / "S"
    rows = "".join(f"1,{f},{f * 100},car,{f * 0.3},0,3,0,0.1,4,2\n" for f in range(1, 21))
    write(s / "vehicle_tracks_000.csv", "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n" + rows)
    ingest_interaction(s, tmp_path / "data")
    out = resample(tmp_path / "data", hz=2.0)
    assert (out["records"], out["rows_in"], out["rows_out"], out["skipped"]) == (1, 20, 4, False)
    df = scan(tmp_path / "data" / "tracks_2hz").collect()
    schemas.load("tracks").validate(df)
    assert df["t"].to_list() == [0.5, 1.0, 1.5, 2.0] and df["x"].to_list() == pytest.approx([1.5, 3.0, 4.5, 6.0])
    assert set(df["record"]) == {"S_000"} and set(df["dataset"]) == {"interaction"}
    assert resample(tmp_path / "data", hz=2.0)["skipped"] is True


def _pairs(n: int, seed: int):
    """n tracks: each a sample b and (for most) an earlier sample a; gaps, exact grid hits and NaN headings."""
    import numpy as np

    rng = np.random.default_rng(seed)
    t_b = np.round(rng.uniform(10, 12, n), 1)
    t_b[:5] = [10.5, 11.0, 10.0, 11.5, 10.7]  # exactly on the 2 Hz grid (first four)
    gap = rng.choice([0.1, 0.1001, 0.3, 0.5, 0.5000000001, 0.7, 1.2], n)
    t_a = t_b - gap
    t_a[rng.random(n) < 0.2] = np.nan  # new tracks: one sample only
    t_a[5] = 10.5  # a sample exactly on the grid
    vals = lambda: {c: rng.normal(0, 5, n) for c in ("x", "y", "vx", "vy")} | {"heading": rng.uniform(-3.2, 3.2, n)}
    a, b = vals(), vals()
    a["heading"][rng.random(n) < 0.2] = np.nan
    b["vx"][rng.random(n) < 0.2] = np.nan
    return t_a, a, t_b, b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_resample_step_is_resample_frame(seed):
    """The online step's numpy resampler gives resample_frame's rows and values on the same raw samples."""
    import numpy as np

    from satp.data.resample import resample_step

    n = 60
    t_a, a, t_b, b = _pairs(n, seed)
    ids = np.array([f"{i:03d}" for i in range(n)])
    rows = []
    for tt, v, lab in ((t_a, a, "early"), (t_b, b, "late")):
        keep = ~np.isnan(tt)
        rows.append(pl.DataFrame({
            "track_id": ids[keep], "t": tt[keep], **{c: v[c][keep] for c in ("x", "y", "vx", "vy", "heading")},
            "location": [""] * int(keep.sum()), "agent_type": [lab] * int(keep.sum()),
            "raw_agent_type": [lab] * int(keep.sum()), "agent_group": [lab] * int(keep.sum()),
            "length": [4.0] * int(keep.sum()), "width": [2.0] * int(keep.sum())}))
    want = resample_frame(pl.concat(rows), 2.0, 0.5)
    track, frame, got = resample_step(t_a, a, t_b, b, 2.0, 0.5, -(2 ** 62), 2 ** 62)
    assert len(want) > 20
    assert ids[track].tolist() == want["track_id"].to_list() and frame.tolist() == want["frame"].to_list()
    for c in ("x", "y", "vx", "vy"):  # the same IEEE operations: bit for bit
        np.testing.assert_array_equal(got[c], want[c].fill_null(np.nan).to_numpy(), err_msg=c)
    # sin, cos, atan2 of numpy and of polars may differ in the last bit
    np.testing.assert_allclose(got["heading"], want["heading"].to_numpy(), rtol=0, atol=1e-15)
    assert np.where(got["prev"], "early", "late").tolist() == want["agent_type"].to_list()
    # a grid window keeps only its frames
    lo = int(frame.min()) + 1
    t2, f2, _ = resample_step(t_a, a, t_b, b, 2.0, 0.5, lo, lo)
    assert f2.tolist() == [lo] * int((frame == lo).sum()) and t2.tolist() == track[frame == lo].tolist()


def test_heading_values_is_heading_expr():
    import numpy as np

    from satp.data.windows import heading_expr, heading_values

    nan = float("nan")
    h = np.array([0.5, nan, nan, 4.0, -3.5, nan])
    vx = np.array([1.0, 0.0, nan, 1.0, 0.0, -1.0])
    vy = np.array([0.0, 2.0, 1.0, 0.0, 0.0, -1e-9])
    want = pl.DataFrame({"heading": h, "vx": vx, "vy": vy}).select(heading_expr())["heading"].to_numpy()
    np.testing.assert_allclose(heading_values(h, vx, vy), want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("hz, want", [
    (10.0, list(range(127, 136))),  # a grid time at every sample (to 1 ulp), the first included
    (2.0, [26, 27]),  # 13.0 s and 13.5 s; 12.7 s lies before the first 2 Hz grid time of the span
])
def test_first_sample_on_a_grid_time_that_rounds_above(hz, want):
    """A track whose first sample lies exactly on a grid time t_k = k * (1 / hz) where t0 * hz rounds just above
    k (issue 34): t0 = 12.700000000000001 s = 127 * 0.1 (an INTERACTION timestamp 12700 ms / 1000, as ingest
    computes it), t0 * 10 = 127.00000000000001, whose ceil would start the 10 Hz grid at 128 and lose the sample.
    The exact frame list and values, offline and in the online step's numpy resampler."""
    import numpy as np

    from satp.data.resample import resample_step

    ts = (pl.Series(np.arange(12700.0, 13600.0, 100.0)) / 1000.0).to_list()  # 12.7 .. 13.5 s, ingest's arithmetic
    assert ts[0] == 127 * 0.1 and ts[0] * 10 > 127  # the corner itself
    xs = [float(i) for i in range(len(ts))]
    out = resample_frame(track(ts, xs), hz=hz)
    assert out["frame"].to_list() == want
    assert out["t"].to_list() == [k * (1.0 / hz) for k in want]
    if hz == 10.0:
        assert out["x"][0] == 0.0  # the first sample's values, exactly
        assert out["x"].to_list() == pytest.approx(xs, abs=1e-12)  # 13100 ms / 1000 is 1 ulp off 131 * 0.1
    else:
        assert out["x"].to_list() == pytest.approx([3.0, 8.0], abs=1e-9)
    # online: the first two samples, then each later pair, as the online step sees them
    frames = []
    for i in range(len(ts)):
        t_a = np.array([ts[i - 1] if i else np.nan])
        a = {c: np.array([xs[i - 1] if i else np.nan]) for c in ("x", "y", "vx", "vy", "heading")}
        b = {c: np.array([xs[i]]) for c in ("x", "y", "vx", "vy", "heading")}
        k_lo = frames[-1] + 1 if frames else -(2 ** 62)
        _, f, _ = resample_step(t_a, a, np.array([ts[i]]), b, hz, 0.5, k_lo, int(np.floor(ts[i] * hz)))
        frames += f.tolist()
    assert frames == want
