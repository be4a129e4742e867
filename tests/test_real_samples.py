"""pipeline/real_samples.toml end to end on the real samples in ../shared/data (skipped when absent).

Tiny budgets through ``--set`` overrides and every 16th window (``windows.stride=16``: the trainings, the
cache and the evaluation on a sixteenth of the windows, 201 of 3,141; every record and split keeps windows, as at
stride 8, which is all the checks below read); checks the report and every view. That no window of
one split overlaps in time a window of another (the time-block split) is checked on the config's own
windows (stride 1, every window the split had to place), from a run of the data stages only.
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest

from satp.pipeline.runner import PIPELINE_DIR, run_pipeline
from satp.query import connect, views

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared" / "data"
pytestmark = pytest.mark.skipif(not (SHARED / "sind").is_dir() or not (SHARED / "interaction").is_dir(),
                                reason="../shared/data not present")

# bench: 3 timed frames after 1 untimed on one thread (the stage runs, its numbers are not checked here; the
# default 20 warm-up frames at 2 threads were 493 of 856 s of stages in this run, nice 10 at load ~8 on 2 cores)
TINY = ["predictor.epochs=1", "sa.epochs=1", "baselines.ensemble.members=2", "bench.frames=3", "bench.warmup=1",
        "bench.threads=1", "evaluate.n_boot=5", "windows.stride=16"]


def _run(out: Path, **kw) -> dict:
    import os

    cwd = os.getcwd()
    os.chdir(REPO)  # the config's paths are the README's: relative to the repository root
    try:
        return run_pipeline(PIPELINE_DIR / "real_samples.toml", out, quiet=True, **kw)
    finally:
        os.chdir(cwd)


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "out"
    return out, _run(out, overrides=TINY)


@pytest.fixture(scope="module")
def real_windows(tmp_path_factory):
    """The config as it is (stride 1) through its data stages (ingest, resample, windows) -> the out folder."""
    out = tmp_path_factory.mktemp("real_windows") / "out"
    res = _run(out, until="windows")
    assert {k for k, v in res["status"].items() if v == "ran"} == {"ingest", "resample", "windows"}, res["status"]
    return out


def test_every_stage_ran_and_the_report_and_views_exist(real_run):
    out, res = real_run
    assert {v for v in res["status"].values()} <= {"ran", "disabled"} and res["status"]["report"] == "ran"
    assert (out / "report" / "index.html").stat().st_size > 10_000
    con = connect(out)
    assert set(views(con)) == {"tracks", "tracks_2hz", "windows", "samples", "predictions", "diagnostics",
                               "test_sets", "metrics", "efficiency", "bounds", "coverage", "alarms", "slices"}
    recs = dict(con.execute("SELECT dataset, count(DISTINCT record) FROM samples GROUP BY 1").fetchall())
    assert recs == {"sind": 2, "interaction": 1}  # Tianjin's sample holds no tracks
    splits = {r[0] for r in con.execute("SELECT DISTINCT split FROM samples").fetchall()}
    assert splits == {"train", "val", "calib", "test"}


def test_no_window_overlaps_another_splits_window_in_time(real_windows, real_run):
    for out, stride in ((real_windows, 1), (real_run[0], 16)):  # every window the split placed; the trained ones
        meta = json.loads((out / "data" / "windows" / "meta.json").read_text())
        hz, th, tf = float(meta["hz"]), int(meta["history"]), int(meta["future"])
        assert int(meta["stride"]) == stride
        s = pl.read_parquet(out / "data" / "windows" / "samples.parquet").with_columns(
            (pl.col("t0") - (th - 1) / hz).alias("start"), (pl.col("t0") + tf / hz).alias("end"))
        pairs = s.join(s, on=["dataset", "record"], suffix="_b").filter(
            (pl.col("split") != pl.col("split_b")) & (pl.col("start") <= pl.col("end_b"))
            & (pl.col("start_b") <= pl.col("end")))
        assert pairs.height == 0, (stride, pairs.height)
