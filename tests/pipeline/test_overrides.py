"""``satp run CONFIG --set TABLE.KEY=VALUE``: typed like TOML, validated like the file, part of the cache key."""

from __future__ import annotations

import json

import pytest

from satp.pipeline.runner import PIPELINE_DIR, ConfigError, apply_overrides, load_config, parse_override, run_pipeline

SMOKE = PIPELINE_DIR / "smoke.toml"


@pytest.mark.parametrize("item,parts,value", [
    ("predictor.epochs=50", ["predictor", "epochs"], 50),
    ("resample.max_gap=0.25", ["resample", "max_gap"], 0.25),
    ("report.title='my run'", ["report", "title"], "my run"),
    ('report.title="x = y"', ["report", "title"], "x = y"),
    ("ingest.sind=/data/SinD", ["ingest", "sind"], "/data/SinD"),  # not TOML: a plain string
    ("baselines.methods=['mu', 'ae']", ["baselines", "methods"], ["mu", "ae"]),
    ("synth.sind.seed=7", ["synth", "sind", "seed"], 7),
    ("run.device=cpu", ["run", "device"], "cpu"),
    ("evaluate.n_boot = 0", ["evaluate", "n_boot"], 0),
])
def test_parse_override(item, parts, value):
    assert parse_override(item) == (parts, value)


@pytest.mark.parametrize("item", ["predictor.epochs", "=3", "predictor..epochs=3"])
def test_malformed_override_is_a_config_error(item):
    with pytest.raises(ConfigError, match="expected TABLE.KEY=VALUE"):
        parse_override(item)


def test_overrides_apply_on_a_copy_and_are_validated():
    cfg = load_config(SMOKE)
    new = apply_overrides(cfg, ["predictor.epochs=5", "synth.sind.records=2"])
    assert new["predictor"]["epochs"] == 5 and new["synth"]["sind"]["records"] == 2
    assert cfg["predictor"]["epochs"] == 2  # the file's values are untouched
    assert load_config(SMOKE, ["predictor.epochs=5"])["predictor"]["epochs"] == 5
    with pytest.raises(ConfigError, match=r"\[predictor\] unknown key\(s\) \['epoch'\]"):
        load_config(SMOKE, ["predictor.epoch=5"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_config(SMOKE, ["nosuchtable.x=1"])


def test_override_changes_the_stage_key_and_is_recorded(tmp_path, short_smoke_config):
    out, cfg = tmp_path / "out", short_smoke_config
    run_pipeline(cfg, out, until="synth", quiet=True)
    key = json.loads((out / "manifests" / "synth.json").read_text())["key"]
    res = run_pipeline(cfg, out, until="synth", quiet=True)
    assert res["status"]["synth"] == "skipped"
    res = run_pipeline(cfg, out, until="synth", quiet=True, overrides=["synth.sind.seed=9"])
    assert res["status"]["synth"] == "ran"
    man = json.loads((out / "manifests" / "synth.json").read_text())
    assert man["key"] != key and man["overrides"] == ["synth.sind.seed=9"]
    assert man["params"]["config"]["sind"]["seed"] == 9
    assert "override: --set synth.sind.seed=9" in (out / "run.log").read_text()


def test_a_failed_stage_is_named_in_run_log_and_manifests(tmp_path, monkeypatch, short_smoke_config):
    import satp.pipeline.runner as P

    def boom(ctx):
        raise ValueError("resampling went wrong")

    monkeypatch.setattr(P._BY_NAME["resample"], "run", boom)
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="resampling went wrong"):
        run_pipeline(short_smoke_config, out, until="windows", quiet=True)
    log = (out / "run.log").read_text()
    assert "[resample] FAILED" in log and "pipeline FAILED at stage resample" in log
    assert "pipeline finished" not in log
    failed = json.loads((out / "manifests" / "resample.failed").read_text())
    assert failed["error"] == "ValueError: resampling went wrong"
    assert not (out / "manifests" / "resample.json").exists()
