"""tools/run_summary.py prints a finished run's own figures (the README's tables are made with it)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import polars as pl

TOOL = Path(__file__).resolve().parents[1] / "tools" / "run_summary.py"


def _tool():
    spec = importlib.util.spec_from_file_location("run_summary", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_run_summary_prints_the_runs_own_numbers(smoke_template, capsys):
    run = smoke_template[0] / "run"
    assert _tool().main([str(run)]) == 0
    out = capsys.readouterr().out
    b = json.loads((run / "predictor" / "budget.json").read_text())
    assert (f"| predictor | {b['epochs']} / {b['max_epochs']} | {b['best_epoch']} | {b['steps']:,} | "
            f"{b['seconds']:.0f} |") in out
    m = pl.read_parquet(run / "metrics.parquet").filter(
        (pl.col("paper_table") == "I") & (pl.col("split") == "test") & (pl.col("agent_group") == "all")
        & (pl.col("method") == "sa") & (pl.col("dataset") == "sind"))
    v = m["variant"][0]
    ade = m.filter((pl.col("variant") == v) & (pl.col("error_kind") == "ade"))["sas"][0]
    fde = m.filter((pl.col("variant") == v) & (pl.col("error_kind") == "fde"))["sas"][0]
    row = next(line for line in out.splitlines() if line.startswith(f"| sa / {v} |"))
    assert f"{ade:.3f} / {fde:.3f}" in row
    pred = pl.read_parquet(run / "predictions" / "cv__default.parquet").filter(
        (pl.col("split") == "test") & (pl.col("dataset") == "sind")).unique(["sample_id", "slot"])
    assert f"| cv | sind | {pred['ade'].mean():.3f} / {pred['fde'].mean():.3f} |" in out
    assert "## Coverage (joint, alpha = 0.1, global quantile)" in out


def test_run_summary_refuses_a_folder_that_is_no_run(tmp_path, capsys):
    assert _tool().main([str(tmp_path)]) == 2
    assert "no metrics.parquet" in capsys.readouterr().err
