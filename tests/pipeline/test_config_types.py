"""Config values are type- and range-checked before the first stage runs (issue 16, item 8).

Each value is validated (pydantic) against the annotation of the function
parameter it becomes and against ``satp.pipeline.config.RANGES``; the error
names the file, the table, the key, the value and what is allowed, and comes
before synth or ingest has written anything.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from satp.pipeline.config import RANGES, allowed_text, range_text, type_text
from satp.pipeline.runner import PIPELINE_DIR, ConfigError, load_config, run_pipeline

SMOKE = PIPELINE_DIR / "smoke.toml"

BAD = [
    ("[resample]\nhz = 2.0", '[resample]\nhz = "fast"', r'\[resample\] hz = "fast": Input should be a valid number; '
                                                     r"allowed: a number > 0"),
    ("[predictor]\nepochs = 2", '[predictor]\nepochs = "two"',
     r'\[predictor\] epochs = "two": Input should be a valid integer; allowed: an integer >= 1'),
    ("[predictor]\nepochs = 2", "[predictor]\nepochs = -1",
     r"\[predictor\] epochs = -1: Input should be greater than or equal to 1; allowed: an integer >= 1"),
    ("batch_size = 32", "batch_size = 0",
     r"\[predictor\] batch_size = 0: Input should be greater than or equal to 1; allowed: an integer >= 1"),
]


@pytest.mark.parametrize("good,bad,message", BAD, ids=["hz", "epochs-text", "epochs-negative", "batch_size"])
def test_bad_value_in_the_file_fails_before_any_stage(tmp_path, good, bad, message):
    text = SMOKE.read_text()
    assert good in text
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text.replace(good, bad, 1))
    out = tmp_path / "out"
    with pytest.raises(ConfigError, match=f"^{cfg}: {message}$"):
        run_pipeline(cfg, out, quiet=True)
    assert not (out / "raw").exists() and not (out / "data").exists()  # synth / ingest never started
    assert not (out / "run.log").exists() or "running" not in (out / "run.log").read_text()


@pytest.mark.parametrize("item,message", [
    ("resample.hz=fast", r'\[resample\] hz = "fast" \(from --set resample.hz=fast\): .*allowed: a number > 0'),
    ("predictor.epochs=two", r'\[predictor\] epochs = "two" \(from --set predictor.epochs=two\): .*an integer >= 1'),
    ("predictor.epochs=-1", r"\[predictor\] epochs = -1 \(from --set predictor.epochs=-1\): "),
    ("predictor.batch_size=0", r"\[predictor\] batch_size = 0 \(from --set predictor.batch_size=0\): "),
    ("sa.batch_size=0", r"\[sa\] batch_size = 0 "),
    ("baselines.ensemble.members=0", r"\[baselines.ensemble\] members = 0 "),
    ("calibrate.alphas=[0.1, 1.5]", r"\[calibrate\] alphas = \[0.1, 1.5\] .*1.5: Input should be less than 1; "
                                    r"allowed: a list of numbers in \(0, 1\)"),
    ("run.seed=x", r'\[run\] seed = "x" .*allowed: an integer >= 0'),
    ("baselines.methods=mu", r'\[baselines\] methods = "mu" .*allowed: a list of strings'),
    ("windows.stride=1.5", r"\[windows\] stride = 1.5 .*Input should be a valid integer"),
])
def test_bad_value_via_set_is_named_with_its_override(tmp_path, item, message):
    with pytest.raises(ConfigError, match=message):
        load_config(SMOKE, [item])
    out = tmp_path / "out"
    with pytest.raises(ConfigError):
        run_pipeline(SMOKE, out, quiet=True, overrides=[item])
    assert not out.exists()  # nothing at all was written


@pytest.mark.parametrize("item, message", [
    ("predictor.epochs=two",
     '[predictor] epochs = "two" (from --set predictor.epochs=two): Input should be a valid integer; allowed: an '
     "integer >= 1"),
    ("joint.seeds=[0, -1]",
     "[joint] seeds = [0, -1] (from --set joint.seeds=[0, -1]): -1: Input should be greater than or equal to 0; "
     "allowed: a list of integers >= 0"),
])
def test_cli_one_line_exit_2(tmp_path, item, message):
    res = subprocess.run([sys.executable, "-m", "satp.cli", "run", str(SMOKE), "--out", str(tmp_path / "o"),
                          "--set", item], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"error: {SMOKE}: {message}"]
    assert not (tmp_path / "o").exists()


def test_good_values_pass_and_lenient_where_the_annotation_allows():
    cfg = load_config(SMOKE, ["resample.hz=2", "predictor.grad_clip=1", "calibrate.data_dir=/some/path",
                              "calibrate.failure_threshold={ pedestrian = 1.0, default = 2.0 }",
                              "sa.patience=3", "windows.splits.mode=time_block"])
    assert cfg["resample"]["hz"] == 2  # an integer is a valid float
    with pytest.raises(ConfigError, match=r"failure_threshold = .*-2.0: Input should be greater than 0"):
        load_config(SMOKE, ["calibrate.failure_threshold={ pedestrian = 1.0, default = -2.0 }"])


def test_every_shipped_config_passes():
    for p in sorted(PIPELINE_DIR.glob("*.toml")):
        load_config(p)


def test_the_converged_run_is_the_demo_with_a_higher_cap():
    """converged.toml copies demo.toml; only its name, the epoch caps and patience, the SA variants and seeds,
    the baselines' seeds and ensemble size, the bench / replay variants (seed 0) and the title differ."""
    demo, conv = load_config(PIPELINE_DIR / "demo.toml"), load_config(PIPELINE_DIR / "converged.toml")
    assert conv["predictor"] == {**demo["predictor"], "epochs": 60, "patience": 4}
    seeds = [0, 1, 2]
    assert {k: v for k, v in conv["sa"].items() if k != "variants"} == {
        **{k: v for k, v in demo["sa"].items() if k != "variants"}, "epochs": 60, "patience": 10, "seeds": seeds}
    assert all(v in conv["sa"]["variants"] for v in demo["sa"]["variants"])
    bl = demo["baselines"]
    assert conv["baselines"] == {**bl, "mu": {**bl["mu"], "seeds": seeds},
                                 "ensemble": {**bl["ensemble"], "members": 5, "seeds": seeds},
                                 "ae": {**bl["ae"], "epochs": 60, "patience": 10, "seeds": seeds}}
    assert conv["run"] == {**demo["run"], "name": "converged"}
    assert conv["replay"] == {**demo["replay"], "variant": "concat-lstm-distance-seed0"}
    assert conv["bench"] == {**demo["bench"], "sa_variant": "concat-lstm-distance-seed0",
                             "methods": ["predictor", "sa", "mu:seed0", "mc_dropout", "ensemble:seed0", "ae:seed0"]}
    rest = set(demo) - {"predictor", "baselines", "run", "report", "sa", "replay", "bench"}
    assert set(conv) == set(demo) and all(conv[k] == demo[k] for k in rest)
    assert {k: v for k, v in conv["report"].items() if k != "title"} == {
        k: v for k, v in demo["report"].items() if k != "title"}


def test_the_demo_trains_every_sa_variant_at_least_the_predictors_steps():
    """Issue 29's rule in the shipped configs: every SA variant and the trained baselines get min_steps =
    "predictor" (the AE trains on agent rows at batch 32: thousands of steps), 4 val records."""
    for name in ("demo", "converged", "ablations"):
        cfg = load_config(PIPELINE_DIR / f"{name}.toml")
        assert cfg["sa"]["min_steps"] == "predictor" and cfg["sa"]["batch_size"] <= 128
        assert all(cfg["baselines"][b]["min_steps"] == "predictor" for b in ("mu", "ensemble"))
        val = [r for r, s in cfg["windows"]["splits"]["records"].items() if s == "val"]
        assert len(val) >= 3, name


def test_ranges_are_in_one_table_and_read_well():
    assert RANGES["epochs"] == {"ge": 1} and RANGES["lr"] == {"gt": 0} and RANGES["hz"] == {"gt": 0}
    assert range_text("alphas") == "in (0, 1)" and range_text("recall") == "in (0, 1]"
    assert type_text(int | None) == "an integer" and type_text(tuple[str, ...] | list[str]) == "a list of strings"
    assert allowed_text("batch_size", int) == "an integer >= 1"


def test_variants_of_sa_checked_one_by_one(tmp_path):
    cfg = tmp_path / "v.toml"
    cfg.write_text(SMOKE.read_text().replace("[sa]\nepochs = 3", '[sa]\nepochs = 3\nvariants = [{ fusion = "add" }, '
                                                                 '{ epochs = 0 }]'))
    with pytest.raises(ConfigError, match=r"\[sa.variants\[1\]\] epochs = 0: "):
        load_config(cfg)


def test_run_backend_and_workers_are_checked_and_kept_out_of_stage_keys(tmp_path):
    """[run] backend / workers reach the data stages (satp.parallel), are validated, and change no stage key."""
    text = SMOKE.read_text()
    assert "[run]\n" in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[run]\n", '[run]\nbackend = "spark"\n', 1))
    with pytest.raises(ConfigError, match=r'\[run\] backend = "spark"'):
        load_config(bad)
    good = tmp_path / "good.toml"
    good.write_text(text.replace("[run]\n", '[run]\nbackend = "local"\nworkers = 2\n', 1))
    from satp.pipeline import runner as R

    cfg = load_config(good)
    ctx = R.Ctx(good, cfg, tmp_path / "out", tmp_path / "out" / "report")
    assert R._engine(ctx) == {"backend": "local", "workers": 2}
    plain = R.Ctx(SMOKE, load_config(SMOKE), tmp_path / "out", tmp_path / "out" / "report")
    for name in ("resample", "windows"):
        st = R._BY_NAME[name]
        assert R._stage_key(ctx, st, {"ingest": "k", "resample": "k"})["key"] == \
            R._stage_key(plain, st, {"ingest": "k", "resample": "k"})["key"]
