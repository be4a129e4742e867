"""``satp status DIR`` (issue 16, item 12): every stage as done / stale / failed / running /
interrupted / disabled / not run, and the methods and variants a run holds.

The stages are stubs (as in tests/pipeline/test_logic.py), so the states are
made exactly and fast; the real smoke pipeline records the same manifests.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from satp.pipeline import config
from satp.pipeline import runner as pipeline
from satp.cli import app
from satp.locks import folder_lock
from satp.pipeline.runner import run_pipeline, status
from tests.pipeline.test_logic import CONFIG  # the same tiny config


ENABLED = ["synth", "ingest", "resample", "windows", "predictor", "cache", "sa", "ae", "evaluate", "bench", "report"]


@pytest.fixture
def stubbed(monkeypatch):
    crash: dict[str, BaseException] = {}

    def make(stage):
        def body(ctx):
            if stage.name in crash:
                raise crash.pop(stage.name)
            for p in stage.outputs(ctx):
                p.mkdir(parents=True, exist_ok=True)
                (p / "done").write_text(stage.name)

        return body

    for st in pipeline.STAGES:
        monkeypatch.setattr(st, "run", make(st))
    monkeypatch.setattr(config, "_targets", lambda: {})
    return crash


def _cfg(tmp: Path, sa_epochs: int = 3) -> Path:
    p = tmp / "cfg.toml"
    p.write_text(CONFIG.format(sa_epochs=sa_epochs))
    return p


def _states(st: dict) -> dict[str, str]:
    return {s["stage"]: s["state"] for s in st["stages"]}


def test_done_disabled_and_the_methods_held(tmp_path, stubbed):
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    pred, diag = out / "run" / "predictions", out / "run" / "diagnostics"
    shutil.rmtree(pred)  # the stub stages made folders where the real ones write files
    pred.mkdir(parents=True)
    diag.mkdir(parents=True)
    pl.DataFrame({"x": [1, 2, 3]}).write_parquet(pred / "predictor__default.parquet")
    pl.DataFrame({"x": [1, 2]}).write_parquet(diag / "sa__concat-lstm-distance.parquet")
    pl.DataFrame({"x": [1]}).write_parquet(diag / "ae__default.parquet")
    st = status(out)  # the config recorded in the manifests
    assert st["config"] == str(_cfg(tmp_path).resolve()) and st["config_source"] == "recorded in the manifests"
    states = _states(st)
    assert {s for s in ENABLED if states[s] == "done"} == set(ENABLED)
    assert {s for s, v in states.items() if v == "disabled"} == set(pipeline.STAGE_NAMES) - set(ENABLED)
    assert st["predictions"] == [{"method": "predictor", "variant": "default", "rows": 3,
                                  "file": "predictor__default.parquet"}]
    assert [(d["method"], d["variant"], d["rows"]) for d in st["diagnostics"]] == [
        ("ae", "default", 1), ("sa", "concat-lstm-distance", 2)]
    assert st["lock"] is None
    # the manifests record the config relative to themselves
    rec = json.loads((out / "manifests" / "synth.json").read_text())["run"]
    assert (out / "manifests" / rec["config"]).resolve() == _cfg(tmp_path).resolve()


def test_stale_after_a_parameter_change(tmp_path, stubbed):
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path, 3), out, quiet=True)
    st = status(out, config=_cfg(tmp_path, 4))  # the config edited: sa.epochs 3 -> 4
    states, detail = _states(st), {s["stage"]: s["detail"] for s in st["stages"]}
    assert {s for s, v in states.items() if v == "stale"} == {"sa", "evaluate", "bench", "report"}
    assert states["predictor"] == "done"
    assert detail["sa"].startswith("its parameters changed since it ran")
    assert detail["evaluate"].startswith("its inputs changed (sa) since it ran")
    # an override given to status counts like an edit; the recorded ones are used without --config
    run_pipeline(_cfg(tmp_path, 3), out, quiet=True, overrides=["predictor.epochs=2"])
    assert _states(status(out))["predictor"] == "done"
    assert _states(status(out, config=_cfg(tmp_path, 3)))["predictor"] == "stale"


def test_failed_and_interrupted(tmp_path, stubbed):
    out = tmp_path / "out"
    stubbed["cache"] = ValueError("cache went wrong")
    with pytest.raises(ValueError):
        run_pipeline(_cfg(tmp_path), out, quiet=True)
    st = {s["stage"]: s for s in status(out)["stages"]}
    assert st["windows"]["state"] == "done" and st["cache"]["state"] == "failed"
    assert "ValueError: cache went wrong" in st["cache"]["detail"] and "resumes" in st["cache"]["detail"]
    assert st["sa"]["state"] == "not run"
    # a run killed in a stage: .started without .failed, nobody holding the lock
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    stubbed["sa"] = KeyboardInterrupt("killed")
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(_cfg(tmp_path), out, quiet=True, force=["sa"])
    (out / "manifests" / "sa.failed").unlink()  # as after a kill -9, which writes nothing
    st = {s["stage"]: s for s in status(out)["stages"]}
    assert st["sa"]["state"] == "interrupted" and "resumes" in st["sa"]["detail"]
    assert st["evaluate"]["state"] == "done"  # (its manifest is from before; the key still matches)


def test_running_while_a_process_holds_the_out_folder(tmp_path, stubbed):
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    (out / "manifests" / "report.json").rename(out / "manifests" / "report.started")
    code = (f"import time; from satp.locks import folder_lock\nwith folder_lock({str(out)!r}):\n"
            f"    open({str(tmp_path / 'held')!r}, 'w').close(); time.sleep(60)")
    holder = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        import time

        deadline = time.time() + 60
        while not (tmp_path / "held").exists() and time.time() < deadline:
            time.sleep(0.05)
        st = status(out)
        assert st["lock"]["pid"] == holder.pid
        report = next(s for s in st["stages"] if s["stage"] == "report")
        assert report["state"] == "running" and f"pid {holder.pid}" in report["detail"]
    finally:
        holder.kill()
        holder.wait()
    assert _states(status(out))["report"] == "interrupted"
    with folder_lock(out):  # this process holding it counts as running too
        assert _states(status(out))["report"] == "running"


def test_cli_status_prints_every_stage(tmp_path, stubbed):
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    res = CliRunner().invoke(app, ["status", str(out)])
    assert res.exit_code == 0, res.output
    for name in pipeline.STAGE_NAMES:
        assert any(line.split()[:1] == [name] for line in res.output.splitlines()), name
    assert "predictions: none" in res.output
    res = CliRunner().invoke(app, ["status", str(out), "--json"])
    assert {s["stage"] for s in json.loads(res.output)["stages"]} == set(pipeline.STAGE_NAMES)
    res = CliRunner().invoke(app, ["status", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "no pipeline out folder" in res.output
    assert "Example: satp status" in CliRunner().invoke(app, ["status", "--help"]).output


def test_the_further_predictors_tables_are_listed_too(tmp_path, stubbed):
    """``[predictors.NAME]`` (bring your own) writes RUN_DIR/predictors/NAME/{predictions,diagnostics}: status
    lists them per predictor, after the run's own, in the dict and in the text."""
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    shutil.rmtree(out / "run" / "predictions")  # the stub stages made folders where the real ones write files
    (out / "run" / "predictions").mkdir()
    pl.DataFrame({"x": [1, 2, 3]}).write_parquet(out / "run" / "predictions" / "predictor__default.parquet")
    cv = out / "run" / "predictors" / "cv_python"
    for sub in ("predictions", "diagnostics"):
        (cv / sub).mkdir(parents=True)
    pl.DataFrame({"x": [1, 2, 3, 4]}).write_parquet(cv / "predictions" / "cv_python__default.parquet")
    pl.DataFrame({"x": [1, 2]}).write_parquet(cv / "diagnostics" / "sa__concat-lstm-distance.parquet")
    pl.DataFrame({"x": [1]}).write_parquet(cv / "diagnostics" / "floor_speed__default.parquet")
    (out / "run" / "predictors" / "other").mkdir()  # imported, nothing assessed yet
    (out / "run" / "predictors" / ".other.new").mkdir()  # a staging folder: not a predictor
    st = status(out)
    assert [(p["name"], [(r["method"], r["variant"], r["rows"]) for r in p["predictions"]],
             [(r["method"], r["variant"], r["rows"]) for r in p["diagnostics"]]) for p in st["predictors"]] == [
        ("cv_python", [("cv_python", "default", 4)], [("floor_speed", "default", 1), ("sa", "concat-lstm-distance", 2)]),
        ("other", [], [])]
    text = pipeline_status_text(out)
    tail = text.splitlines()[-6:]
    assert tail == ["predictions: predictor/default (3 rows)", "diagnostics: none",
                    "predictions of predictor cv_python: cv_python/default (4 rows)",
                    "diagnostics of predictor cv_python: floor_speed/default (1 rows), sa/concat-lstm-distance (2 rows)",
                    "predictions of predictor other: none", "diagnostics of predictor other: none"]


def pipeline_status_text(out: Path) -> str:
    res = CliRunner().invoke(app, ["status", str(out)])
    assert res.exit_code == 0, res.output
    return res.output.rstrip("\n")
