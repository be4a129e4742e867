"""Stage caching and resume logic of satp.pipeline.runner, with recording stub stages.

The real stages are exercised end to end by tests/pipeline/test_smoke.py; here
every stage body is replaced by a stub that records that it ran, so the
skip / re-run / resume rules are checked exactly and fast.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from satp.pipeline import config
from satp.pipeline import runner as pipeline
from satp.pipeline.runner import ConfigError, run_pipeline

CONFIG = """
[run]
seed = 0
[synth.sind]
records = 2
[resample]
hz = 2.0
[windows]
stride = 1
[predictor]
epochs = 1
[sa]
epochs = {sa_epochs}
[baselines]
methods = ["ae"]
[evaluate]
n_boot = 10
[bench]
frames = 5
[report]
title = "t"
"""


@pytest.fixture
def stubbed(monkeypatch):
    ran: list[str] = []
    crash: dict[str, int] = {}

    def make(stage):
        def body(ctx):
            if crash.get(stage.name):
                crash[stage.name] -= 1
                for p in stage.outputs(ctx):
                    p.mkdir(parents=True, exist_ok=True)
                    (p / "partial").write_text("x")
                raise KeyboardInterrupt(f"killed in {stage.name}")
            ran.append(stage.name)
            for p in stage.outputs(ctx):
                p.mkdir(parents=True, exist_ok=True)
                (p / "done").write_text(stage.name)

        return body

    for st in pipeline.STAGES:
        monkeypatch.setattr(st, "run", make(st))
    monkeypatch.setattr(config, "_targets", lambda: {})
    return ran, crash


def _cfg(tmp: Path, sa_epochs: int = 3) -> Path:
    p = tmp / "cfg.toml"
    p.write_text(CONFIG.format(sa_epochs=sa_epochs))
    return p


ALL = ["synth", "ingest", "resample", "windows", "predictor", "cache", "sa", "ae", "evaluate", "bench", "report"]


def test_second_run_recomputes_nothing(tmp_path, stubbed):
    ran, _ = stubbed
    out = tmp_path / "out"
    r1 = run_pipeline(_cfg(tmp_path), out, quiet=True)
    assert ran == ALL
    assert r1["status"]["joint"] == "disabled" and r1["status"]["mu"] == "disabled"
    ran.clear()
    r2 = run_pipeline(_cfg(tmp_path), out, quiet=True)
    assert ran == []
    assert {r2["status"][s] for s in ALL} == {"skipped"}
    assert "up to date, skipped" in (out / "run.log").read_text()


def test_changed_sa_parameter_reruns_stage2_onward_only(tmp_path, stubbed):
    ran, _ = stubbed
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path, 3), out, quiet=True)
    ran.clear()
    run_pipeline(_cfg(tmp_path, 4), out, quiet=True)
    assert ran == ["sa", "evaluate", "bench", "report"]


def test_force_reruns_stage_and_downstream(tmp_path, stubbed):
    ran, _ = stubbed
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    ran.clear()
    run_pipeline(_cfg(tmp_path), out, quiet=True, force=["cache"])
    assert ran == ["cache", "sa", "ae", "evaluate", "bench", "report"]


def test_the_predictors_stage_keeps_its_outputs_unless_forced_itself(tmp_path, stubbed):
    """The incremental predictors stage (satp.pipeline.predictors reuses what its sub-runs' manifests show unchanged):
    a rerun for a changed key or a --force of a stage upstream keeps RUN_DIR/predictors; --force predictors clears it
    first, so everything in it is recomputed; an ordinary stage is cleared on any rerun."""
    ran, _ = stubbed
    out = tmp_path / "out"
    extra = '\n[predictors.cv2]\nsource = "satp.models.cv:ConstantVelocity"\n'
    cfg = _cfg(tmp_path)
    cfg.write_text(cfg.read_text() + extra)
    run_pipeline(cfg, out, quiet=True)
    assert "predictors" in ran
    kept, sa_mark = out / "run" / "predictors" / "kept", out / "run" / "sa" / "mark"
    kept.write_text("x")
    sa_mark.write_text("x")
    changed = tmp_path / "changed.toml"
    changed.write_text(CONFIG.format(sa_epochs=4) + extra)
    ran.clear()
    run_pipeline(changed, out, quiet=True)
    assert ran == ["sa", "evaluate", "predictors", "bench", "report"]
    assert kept.exists() and not sa_mark.exists()
    ran.clear()
    run_pipeline(changed, out, quiet=True, force=["evaluate"])
    assert ran == ["evaluate", "predictors", "report"] and kept.exists()
    ran.clear()
    run_pipeline(changed, out, quiet=True, force=["predictors"])
    assert ran == ["predictors", "report"] and not kept.exists()


def test_killed_stage_resumes_without_clearing(tmp_path, stubbed):
    ran, crash = stubbed
    out = tmp_path / "out"
    crash["predictor"] = 1
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(_cfg(tmp_path), out, quiet=True)
    assert ran == ["synth", "ingest", "resample", "windows"]
    assert (out / "manifests" / "predictor.started").exists()
    assert not (out / "manifests" / "predictor.json").exists()
    ran.clear()
    run_pipeline(_cfg(tmp_path), out, quiet=True)
    assert ran == ["predictor", "cache", "sa", "ae", "evaluate", "bench", "report"]
    # resumed, not restarted: the partial state of the killed attempt was kept for the stage to continue from
    assert (out / "run" / "predictor" / "partial").exists()
    assert not (out / "manifests" / "predictor.started").exists()


def test_changed_parameter_after_kill_starts_afresh(tmp_path, stubbed):
    ran, crash = stubbed
    out = tmp_path / "out"
    crash["sa"] = 1
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(_cfg(tmp_path, 3), out, quiet=True)
    run_pipeline(_cfg(tmp_path, 5), out, quiet=True)
    assert not (out / "run" / "sa" / "partial").exists()
    assert (out / "run" / "sa" / "done").exists()


def test_from_until_limit_the_range(tmp_path, stubbed):
    ran, _ = stubbed
    out = tmp_path / "out"
    run_pipeline(_cfg(tmp_path), out, quiet=True, until="windows")
    assert ran == ["synth", "ingest", "resample", "windows"]
    ran.clear()
    run_pipeline(_cfg(tmp_path), out, quiet=True, from_stage="predictor", until="cache")
    assert ran == ["predictor", "cache"]


def test_unknown_keys_and_stages_are_clear_errors(tmp_path, stubbed):
    p = tmp_path / "bad.toml"
    p.write_text("[run]\nseed = 1\nsede = 2\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \[run\] unknown key\(s\) \['sede'\]"):
        run_pipeline(p, tmp_path / "o", quiet=True)
    p.write_text("[windws]\nstride = 1\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['windws'\]"):
        run_pipeline(p, tmp_path / "o", quiet=True)
    with pytest.raises(ConfigError, match="unknown stage 'trian'"):
        run_pipeline(_cfg(tmp_path), tmp_path / "o", quiet=True, from_stage="trian")


def test_shipped_configs_validate_against_the_stage_functions():
    for name in ("smoke", "demo", "ablations", "sind_interaction"):
        cfg = pipeline.load_config(pipeline.PIPELINE_DIR / f"{name}.toml")
        assert "run" in cfg and "windows" in cfg


def test_a_key_the_stage_function_does_not_take_is_an_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[predictor]\nepochs = 1\nepoch = 2\n")
    with pytest.raises(ConfigError, match=r"\[predictor\] unknown key\(s\) \['epoch'\]"):
        pipeline.load_config(p)


def test_clear_outputs_removes_a_link_not_what_it_points_to(tmp_path):
    from satp.io import clear_outputs

    target = tmp_path / "target"
    (target / "sub").mkdir(parents=True)
    (target / "sub" / "f").write_text("x")
    out = tmp_path / "out"
    out.mkdir()
    (out / "dir").mkdir()
    (out / "dir" / "g").write_text("y")
    (out / "file").write_text("z")
    (out / "link").symlink_to(target)
    (out / "dangling").symlink_to(tmp_path / "missing")
    clear_outputs([out / n for n in ("dir", "file", "link", "dangling", "never_there")])
    assert list(out.iterdir()) == []
    assert (target / "sub" / "f").read_text() == "x"
