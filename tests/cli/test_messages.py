"""What the commands say (issue 31, "a CLI that never misleads"): each message states what happened.

calibrate says it skipped (and why) instead of "wrote"; `run --until` says it stopped, not "no report
stage"; status shows a stage's own running time and reads an assess folder as one; assess names a lone
SinD record; replay lists the trained variants; query --help lists every view; ingest speaks sentences
(--json for the machine form); run.log holds the stages' status lines (epoch lines), --quiet or not;
each stage's start line says where the run stands and how long the rest should take.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import polars as pl
import pytest
from typer.testing import CliRunner

from satp import console
from satp.cli import app
from satp.cli.calibrate import outcome_lines
from satp.cli.run import report_line
from satp.pipeline import config, eta
from satp.pipeline import runner as pipeline
from satp.pipeline.status import _running, format_status, status
from tests.pipeline.test_logic import CONFIG


def _res(skipped: bool) -> dict:
    t = pl.DataFrame({"a": [1, 2]})
    return {"skipped": skipped, "skipped_methods": ["ae/default (no calib rows)"], "bounds": t, "coverage": t,
            "paths": {"bounds": "/r/bounds.parquet", "coverage": "/r/coverage.parquet"}}


def test_calibrate_says_it_skipped_and_why():
    text = outcome_lines(_res(True))
    assert text.splitlines()[0].startswith("up to date, skipped: ") and "--force" in text
    assert "wrote" not in text and "kept /r/bounds.parquet (2 rows)" in text
    assert "not calibrated: ae/default (no calib rows)" in text
    fresh = outcome_lines(_res(False)).splitlines()
    assert fresh == ["wrote /r/bounds.parquet (2 rows)", "wrote /r/coverage.parquet (2 rows)",
                     "not calibrated: ae/default (no calib rows)"]


def test_run_says_why_there_is_no_report(tmp_path):
    rep = tmp_path / "report" / "index.html"
    res = {"report": str(rep), "status": {"synth": "ran", "windows": "ran", "predictor": "out of range",
                                          "report": "out of range"}}
    line = report_line(res, tmp_path, "windows")
    assert line == f"done: {tmp_path} (stopped after stage windows, as --until windows asked; report not built)"
    assert "no report" not in line
    rep.parent.mkdir()
    rep.write_text("x")
    assert "is from an earlier run and was not updated" in report_line(res, tmp_path, "windows")
    assert report_line({**res, "status": {"report": "disabled"}}, tmp_path) == \
        f"done: {tmp_path} (no report: this config has no [report] table)"
    assert report_line({**res, "status": {"report": "ran"}}, tmp_path) == f"report: {rep}"


def test_running_stage_shows_its_own_start_not_the_run_s(tmp_path):
    started = tmp_path / "sa.started"
    started.write_text("{}")
    t0 = time.time() - 75
    os.utime(started, (t0, t0))
    text = _running(started, {"pid": 42, "since": "2026-12-20 10:00:00 +0000"})
    assert text.startswith("for 1 min 1") and f"(since {time.strftime('%H:%M:%S', time.localtime(t0))})" in text
    assert text.endswith("by pid 42 (run since 2026-12-20 10:00:00 +0000)")


def test_status_of_an_assess_folder_shows_its_steps(tmp_path):
    out = tmp_path / "assess"
    (out / "manifests").mkdir(parents=True)
    steps = {"ingest": "ran", "resample": "skipped", "fit": "ran", "joint": "disabled", "evaluate": "failed"}
    for s in ("ingest", "resample", "fit"):
        (out / "manifests" / f"{s}.json").write_text("{}")
    (out / "assess.json").write_text(json.dumps({"trained_run": "../demo/run", "raw": "../raw/x", "dataset": "sind",
                                                 "status": steps, "seconds": {"ingest": 1.25, "fit": 0.5}}))
    st = status(out)
    assert st["kind"] == "assess"
    assert [(s["stage"], s["state"]) for s in st["stages"]] == [
        ("ingest", "done"), ("resample", "done"), ("fit", "done"), ("joint", "disabled"), ("evaluate", "failed")]
    text = format_status(st)
    assert "an assessment: satp assess of ../demo/run on ../raw/x (sind)" in text
    assert "1.2 s" in text and "not run" not in text and "cache" not in text  # no pipeline stage invented


def test_assess_names_a_lone_sind_record_not_unknown():
    from satp.pipeline.assess import data_name, report_title

    c = SimpleNamespace(name=None, raw=Path("/data/Tianjin/8_2_1"), dataset="sind", trained=SimpleNamespace(name="demo"),
                        results={"ingest": {"locations": ["unknown"], "records": ["8_2_1"]}})
    assert data_name(c) == "record 8_2_1"
    assert report_title(c).startswith("record 8_2_1 (SinD): ") and "unknown" not in report_title(c)
    c.results = {"ingest": {"locations": ["Tianjin"], "records": ["8_2_1"]}}
    assert data_name(c) == "Tianjin"


def test_replay_lists_the_trained_variants(tmp_path):
    run = tmp_path / "run"
    for v in ("concat-lstm-distance", "add-mlp-distance"):
        (run / "sa" / v).mkdir(parents=True)
        (run / "sa" / v / "best.pt").write_text("x")
    res = CliRunner().invoke(app, ["replay", str(run), str(tmp_path), "--variant", "concat-lstm-velocity"])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        f"error: --variant concat-lstm-velocity: {run} has no trained SA variant of that name; "
        "trained: add-mlp-distance, concat-lstm-distance"]


def test_query_help_lists_every_view():
    from satp.query import VIEWS

    res = CliRunner().invoke(app, ["query", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    for v in VIEWS:
        assert f"{v}:" in res.output, v
    assert {"bounds", "coverage", "alarms", "slices"} <= set(VIEWS)


def test_ingest_speaks_sentences_and_json_on_request(tmp_path):
    from satp.data.synth import synth_sind

    synth_sind(tmp_path / "raw", records=1, minutes=0.2, seed=0)
    args = ["ingest", "sind", str(tmp_path / "raw"), "--out", str(tmp_path / "data")]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    assert first.output.startswith("sind: 1 record(s), ") and "rows read" in first.output and "{" not in first.output
    again = CliRunner().invoke(app, [*args, "--json"])
    assert again.exit_code == 0
    rec = json.loads(again.output)
    assert rec["skipped"] is True and rec["records"] == 1
    assert "up to date, skipped" in CliRunner().invoke(app, args).output


@pytest.fixture
def talking(monkeypatch):
    """Stub stages (tests/pipeline/test_logic.py) whose body prints an epoch line through satp.console."""
    def make(stage):
        def body(ctx):
            console.say(f"[{stage.name}] epoch 1/1 train_loss 0.5")
            for p in stage.outputs(ctx):
                p.mkdir(parents=True, exist_ok=True)
                (p / "done").write_text(stage.name)
        return body

    for st in pipeline.STAGES:
        monkeypatch.setattr(st, "run", make(st))
    monkeypatch.setattr(config, "_targets", lambda: {})


def test_run_log_keeps_the_epoch_lines_quiet_or_not(tmp_path, talking, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(CONFIG.format(sa_epochs=1))
    pipeline.run_pipeline(cfg, tmp_path / "q", quiet=True)
    log = (tmp_path / "q" / "run.log").read_text()
    assert "[predictor] epoch 1/1 train_loss 0.5" in log and "[sa] epoch 1/1" in log
    assert "epoch" not in capsys.readouterr().err  # --quiet: nothing on the terminal
    pipeline.run_pipeline(cfg, tmp_path / "loud")
    err = capsys.readouterr().err
    assert err.count("[predictor] epoch 1/1") == 1  # on the terminal once, not twice
    assert "[predictor] epoch 1/1" in (tmp_path / "loud" / "run.log").read_text()


def test_stage_lines_say_where_the_run_stands_and_what_is_left(tmp_path, talking):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(CONFIG.format(sa_epochs=1))
    out = tmp_path / "out"
    pipeline.run_pipeline(cfg, out, quiet=True)
    first = (out / "run.log").read_text()
    assert "[synth] running: write synthetic raw CSVs (stage 1 of 11, 0 s elapsed, no estimate yet" in first
    assert "[report] running: self-contained HTML report (stage 11 of 11, " in first
    times = json.loads((out / "manifests" / eta.DURATIONS).read_text())
    assert set(times) == {"synth", "ingest", "resample", "windows", "predictor", "cache", "sa", "ae", "evaluate",
                          "bench", "report"}
    (out / "run.log").unlink()
    pipeline.run_pipeline(cfg, out, quiet=True, force=["sa"])  # sa and what depends on it run again
    again = (out / "run.log").read_text()
    assert "[sa] running" in again and "[predictor] running" not in again
    assert "about " in again.split("[sa] running")[1].splitlines()[0]


def test_progress_text_sums_what_will_run():
    d = {"sa": 100.0, "evaluate": 30.0}
    assert eta.progress_text(3, 5, 65, ["sa", "evaluate"], d) == "stage 3 of 5, 1 min 5 s elapsed, about 2 min 10 s left"
    assert eta.progress_text(3, 5, 5, ["sa", "report"], d) == \
        "stage 3 of 5, 5 s elapsed, about 1 min 40 s left + 1 stage never timed here"
    assert eta.progress_text(1, 5, 0, ["report"], d).endswith("no estimate yet (this folder has not timed these stages)")
    assert eta.clock(3725) == "1 h 2 min"


def _metrics(rows: list[tuple[str, str]]) -> pl.DataFrame:
    """A metrics table of Table I rows: (method, variant) x the sind test set x ADE / FDE, SAS 0.5."""
    return pl.DataFrame([{"method": m, "variant": v, "paper_table": "I", "agent_group": "all", "dataset": "sind",
                          "error_kind": k, "sas": 0.5} for m, v in rows for k in ("ade", "fde")])


def test_run_and_demo_end_with_how_many_seeds_the_headline_rests_on(tmp_path, capsys):
    """The demo trains one seed per method and its terminal output says so; several seeds are counted per
    method (a joint seed's predictions ``joint/seed<k>`` and its module ``...-joint-seed<k>`` too)."""
    from satp.cli.run import _finish

    (tmp_path / "run").mkdir()
    res = {"report": str(tmp_path / "report" / "index.html"), "status": {"evaluate": "ran", "report": "disabled"}}
    _metrics([("sa", "concat-lstm-distance"), ("mu_nmap", "default"), ("joint", "default")]).write_parquet(
        tmp_path / "run" / "metrics.parquet")
    _finish(res, tmp_path)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "SAS ADE / SAS FDE (test split)" and lines[-2:] == [
        "seeds: one seed for every method (no spread: an order between two methods may flip with the seed or the CPU)",
        f"done: {tmp_path} (no report: this config has no [report] table)"]
    _metrics([*[("sa", f"concat-lstm-distance-seed{k}") for k in (0, 1, 2)], ("mu_nmap", "default"),
              ("joint", "seed0"), ("joint", "seed1"), ("sa", "concat-lstm-distance-joint-seed0"),
              ("sa", "concat-lstm-distance-joint-seed1")]).write_parquet(tmp_path / "run" / "metrics.parquet")
    _finish(res, tmp_path)
    assert capsys.readouterr().out.splitlines()[-2] == (
        "seeds: joint 2, sa 3, sa[concat-lstm-distance-joint] 2; every other method one seed")
    demo_help = " ".join(CliRunner().invoke(app, ["demo", "--help"]).output.split())
    assert "It trains every learned method with one seed (the run seed; pipeline/converged.toml trains 3)" in demo_help
