"""``seeds`` in [sa] / [joint] / [baselines.<name>] (issue 29): each variant trains once per seed under a seed-suffixed
name; without ``seeds`` the calls and names are exactly as before."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from satp.pipeline import runner
from satp.pipeline import stages as R
from satp.stages import baselines as B
from satp.stages import joint as J
from satp.stages import sa as S


def _ctx(tmp_path: Path, config: dict) -> R.Ctx:
    return R.Ctx(config_path=tmp_path / "x.toml", config=config, out=tmp_path, report_dir=tmp_path / "report",
                 device="cpu", seed=7)


def _spy_sa(monkeypatch) -> list[dict]:
    calls: list[dict] = []
    monkeypatch.setattr(S, "train_sa", lambda run, **kw: calls.append(kw) or {})
    return calls


def test_sa_without_seeds_trains_each_variant_once_with_the_run_seed(tmp_path, monkeypatch):
    calls = _spy_sa(monkeypatch)
    R._sa(_ctx(tmp_path, {"sa": {"epochs": 2, "variants": [{}, {"frame": "agent"}]}}))
    assert calls == [{"device": "cpu", "seed": 7, "epochs": 2}, {"device": "cpu", "seed": 7, "epochs": 2,
                                                                   "frame": "agent"}]


def test_sa_seeds_train_every_variant_once_per_seed_with_suffixed_names(tmp_path, monkeypatch):
    calls = _spy_sa(monkeypatch)
    R._sa(_ctx(tmp_path, {"sa": {"epochs": 2, "seeds": [0, 2], "variants": [{}, {"frame": "agent"}]}}))
    assert [(c.get("frame", "world"), c["seed"], c["name_seed"]) for c in calls] == [
        ("world", 0, True), ("world", 2, True), ("agent", 0, True), ("agent", 2, True)]
    assert all("seeds" not in c for c in calls)


def test_baseline_seeds_train_and_diagnose_each_seed(tmp_path, monkeypatch):
    trained, diagnosed = [], []
    monkeypatch.setattr(B, "train_baseline", lambda name, data, run, **kw: trained.append(kw) or
                        {"run_dir": str(Path(run) / "baselines" / name / f"seed{kw['seed']}")})
    monkeypatch.setattr(B, "diagnose", lambda run, method, **kw: diagnosed.append((Path(run).name, method, kw)))
    ctx = _ctx(tmp_path, {"baselines": {"methods": ["mu"], "mu": {"seeds": [1, 2], "min_steps": "predictor"}}})
    R._baseline("mu")(ctx)
    assert [(k["seed"], k["name_seed"], k["min_steps"]) for k in trained] == [(1, True, "predictor"),
                                                                             (2, True, "predictor")]
    assert [(d[0], d[1], d[2]["variant"], d[2]["out_dir"]) for d in diagnosed] == [
        ("seed1", "mu_nmap", "seed1", ctx.run), ("seed1", "mu_entropy", "seed1", ctx.run),
        ("seed2", "mu_nmap", "seed2", ctx.run), ("seed2", "mu_entropy", "seed2", ctx.run)]


def test_baseline_without_seeds_is_unchanged(tmp_path, monkeypatch):
    trained, diagnosed = [], []
    monkeypatch.setattr(B, "train_baseline", lambda name, data, run, **kw: trained.append(kw) or {"name": name})
    monkeypatch.setattr(B, "diagnose", lambda run, method, **kw: diagnosed.append((run, method, kw)))
    ctx = _ctx(tmp_path, {"baselines": {"methods": ["ae"], "ae": {"epochs": 3}}})
    R._baseline("ae")(ctx)
    assert trained == [{"device": "cpu", "seed": 7, "epochs": 3}]
    assert diagnosed == [(ctx.run, "ae", {"device": "cpu", "splits": ["calib", "test"]})]


@pytest.mark.parametrize("table,text", [("[sa]\nseeds = [0, 1]\n", None), ("[sa]\nseeds = [0, -1]\n", "seeds"),
                                        ("[sa]\nseeds = 3\n", "seeds"),
                                        ("[baselines]\nmethods = [\"mu\"]\n[baselines.mu]\nseeds = [1]\n", None),
                                        ("[joint]\nlam = 0.1\nseeds = [0, 1, 2]\n", None),
                                        # name_seed is the stage's way of passing a seed, `seeds` the config's
                                        ("[joint]\nname_seed = true\n", r"\[joint\] unknown key\(s\) \['name_seed'\]"),
                                        ("[sa]\nname_seed = true\n", r"\[sa\] unknown key\(s\) \['name_seed'\]"),
                                        ("[sa]\nvariants = [{ name_seed = true }]\n", r"\[sa.variants\] unknown key"),
                                        ("[baselines]\nmethods = [\"mu\"]\n[baselines.mu]\nname_seed = true\n",
                                         r"\[baselines.mu\] unknown key\(s\) \['name_seed'\]")])
def test_seeds_are_validated(tmp_path, table, text):
    p = tmp_path / "c.toml"
    p.write_text(table)
    if text is None:
        runner.validate_config(p, tomllib.loads(table))
    else:
        with pytest.raises(runner.ConfigError, match=text):
            runner.validate_config(p, tomllib.loads(table))


def _spy_joint(monkeypatch) -> list[dict]:
    calls: list[dict] = []
    monkeypatch.setattr(J, "train_joint", lambda data, run, **kw: calls.append(kw) or {})
    return calls


def test_joint_without_seeds_trains_once_with_the_run_seed(tmp_path, monkeypatch):
    calls = _spy_joint(monkeypatch)
    R._joint(_ctx(tmp_path, {"joint": {"lam": 0.1, "epochs": 2}}))
    assert calls == [{"device": "cpu", "seed": 7, "lam": 0.1, "epochs": 2}]


def test_joint_seeds_train_once_per_seed_with_suffixed_names(tmp_path, monkeypatch):
    calls = _spy_joint(monkeypatch)
    R._joint(_ctx(tmp_path, {"joint": {"lam": 0.1, "epochs": 2, "seeds": [0, 2]}}))
    assert calls == [{"device": "cpu", "seed": s, "lam": 0.1, "epochs": 2, "name_seed": True} for s in (0, 2)]


@pytest.mark.parametrize("value,message", [
    ("[0, -1]", "[joint] seeds = [0, -1]: -1: Input should be greater than or equal to 0; "
                "allowed: a list of integers >= 0"),
    ("3", "[joint] seeds = 3: Input should be a valid list; allowed: a list of integers >= 0"),
    ('["a"]', '[joint] seeds = ["a"]: Input should be a valid integer; allowed: a list of integers >= 0')])
def test_bad_joint_seeds_give_one_line_naming_the_file_and_key(tmp_path, value, message):
    p = tmp_path / "c.toml"
    p.write_text(f"[joint]\nseeds = {value}\n")
    with pytest.raises(runner.ConfigError) as e:
        runner.validate_config(p, tomllib.loads(p.read_text()))
    assert str(e.value) == f"{p}: {message}"
