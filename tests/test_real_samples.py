"""pipeline/real_samples.toml end to end on the real samples in ../shared/data (skipped when absent).

Tiny budgets through ``--set`` overrides; checks the report and every view, and that no
window of one split overlaps in time a window of another (the time-block split).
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

TINY = ["predictor.epochs=1", "sa.epochs=1", "baselines.ensemble.members=2", "bench.frames=3",
        "evaluate.n_boot=5"]


@pytest.fixture(scope="module")
def real_run(tmp_path_factory):
    import os

    out = tmp_path_factory.mktemp("real") / "out"
    cwd = os.getcwd()
    os.chdir(REPO)  # the config's paths are the README's: relative to the repository root
    try:
        res = run_pipeline(PIPELINE_DIR / "real_samples.toml", out, quiet=True, overrides=TINY)
    finally:
        os.chdir(cwd)
    return out, res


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


def test_no_window_overlaps_another_splits_window_in_time(real_run):
    out, _ = real_run
    meta = json.loads((out / "data" / "windows" / "meta.json").read_text())
    hz, th, tf = float(meta["hz"]), int(meta["history"]), int(meta["future"])
    s = pl.read_parquet(out / "data" / "windows" / "samples.parquet").with_columns(
        (pl.col("t0") - (th - 1) / hz).alias("start"), (pl.col("t0") + tf / hz).alias("end"))
    pairs = s.join(s, on=["dataset", "record"], suffix="_b").filter(
        (pl.col("split") != pl.col("split_b")) & (pl.col("start") <= pl.col("end_b"))
        & (pl.col("start_b") <= pl.col("end")))
    assert pairs.height == 0
