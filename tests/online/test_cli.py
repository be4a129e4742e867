"""``satp replay``: help text, outputs, user errors."""

from __future__ import annotations

import polars as pl
from typer.testing import CliRunner

from satp.cli import app
from satp.online.replay import LATENCY_COLUMNS

runner = CliRunner()


def test_help_has_an_example():
    r = runner.invoke(app, ["replay", "--help"])
    assert r.exit_code == 0 and "Example:" in r.output


def test_replay_writes_latency_predictions_and_page(smoke_out, tmp_path):
    raw = smoke_out / "raw" / "sind" / "Synthetic" / "syn_4"
    r = runner.invoke(app, ["replay", str(smoke_out), str(raw), "--out", str(tmp_path), "--max-frames", "80",
                            "--threads", "1"])
    assert r.exit_code == 0, r.output
    lat = pl.read_parquet(tmp_path / "latency.parquet")
    assert tuple(lat.columns) == LATENCY_COLUMNS and lat.height == 1
    row = lat.row(0, named=True)
    assert row["frames"] == 80 and row["method"] == "sa" and row["p50_ms"] <= row["p99_ms"] <= row["max_ms"]
    page = (tmp_path / "replay.html").read_text()
    assert "<svg" in page and "conformal radius" in page and "http" not in page.replace(
        "http://www.w3.org/2000/svg", "")  # self-contained: no external resource
    pred = pl.read_parquet(tmp_path / "predictions.parquet")
    assert {"track_id", "t0", "step", "pred_x", "pred_y", "est", "radius", "alarm"} <= set(pred.columns)


def test_user_errors_exit_2(smoke_out, tmp_path):
    r = runner.invoke(app, ["replay", str(smoke_out), str(tmp_path / "nope")])
    assert r.exit_code == 2 and "error:" in r.output
    raw = smoke_out / "raw" / "sind" / "Synthetic" / "syn_4"
    r = runner.invoke(app, ["replay", str(smoke_out), str(raw), "--method", "bogus", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "unknown method" in r.output
