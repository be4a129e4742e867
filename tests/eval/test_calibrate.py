"""satp.eval.calibrate on a small hand-made run: exact values recomputed independently, refusals, caching."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from satp.contracts import schemas
from satp.eval import alarms as A
from satp.eval.calibrate import TABLES, calibrate
from satp.io import write_json
from satp.contracts.outputs import write_diagnostics, write_predictions

T = 6
GROUPS = ["small_vehicle", "pedestrian", "two_wheeler", "big_vehicle"]
TYPES = {"small_vehicle": "car", "pedestrian": "pedestrian", "two_wheeler": "bicycle", "big_vehicle": "bus"}


def _agents(rng, n: int, dataset: str, split: str, record: str, sid0: int, big: bool = True) -> pl.DataFrame:
    p = [0.4, 0.3, 0.27, 0.03] if big else [0.4, 0.3, 0.3, 0.0]
    g = rng.choice(GROUPS, size=n, p=p)
    i = np.arange(n)
    return pl.DataFrame({
        "sample_id": (sid0 + i // 4).astype(np.int64), "slot": (i % 4).astype(np.int16),
        "track_id": [f"T{k // 3}" for k in i], "dataset": dataset, "record": record,
        "agent_type": [TYPES[x] for x in g], "agent_group": g, "split": split,
    })


def make_run(root, seed: int = 0, n_cal: int = 400, n_test: int = 600, n_shift: int = 300):
    """A run with heteroscedastic errors: sigma depends on an input, est = sigma * log-normal noise."""
    rng = np.random.default_rng(seed)
    run = root / "run"
    parts = [_agents(rng, n_cal, "sind", "calib", "c1", 0), _agents(rng, n_test, "sind", "test", "t1", 1000),
             _agents(rng, n_shift, "interaction", "test", "VA", 5000, big=False),
             _agents(rng, 80, "sind", "train", "r1", 9000)]
    idx = pl.concat([p for p in parts if p.height])
    M = idx.height
    sigma = rng.uniform(0.2, 3.0, M) * np.where(idx["agent_group"].to_numpy() == "pedestrian", 0.3, 1.0)
    sigma *= np.where(idx["dataset"].to_numpy() == "interaction", 1.5, 1.0)  # the shift set is harder
    ramp = np.arange(1, T + 1) / T
    err = sigma[:, None] * ramp[None, :] * np.abs(rng.normal(1.0, 0.6, (M, T)))
    ang = rng.uniform(-np.pi, np.pi, (M, T))
    pred = np.cumsum(np.ones((M, T, 2)), axis=1) + rng.uniform(-50, 50, (M, 1, 2))
    gt = pred + err[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    write_predictions(run, "predictor", "default", idx, pred, gt)
    est = sigma[:, None] * ramp[None, :] * np.exp(rng.normal(0, 0.3, (M, T)))
    write_diagnostics(run, "sa", "v1", "predictor", "default", idx, est, est.mean(1), est[:, -1])
    # a baseline on its own trajectory, with a poor estimate
    pred2 = pred + 0.2
    write_predictions(run, "mu", "default", idx, pred2, gt)
    est2 = np.exp(rng.normal(0, 1.0, (M, T)))
    write_diagnostics(run, "mu_entropy", "default", "mu", "default", idx, est2, est2.mean(1), est2[:, -1])
    return run


@pytest.fixture(scope="module")
def cal(tmp_path_factory):
    run = make_run(tmp_path_factory.mktemp("cal"))
    res = calibrate(run, alphas=[0.1, 0.2], n_boot=20)
    return run, res


def _agent_matrix(run, method_file: str, split: str, dataset: str, est_file: str | None):
    p = pl.read_parquet(run / "predictions" / method_file).filter((pl.col("split") == split)
                                                                   & (pl.col("dataset") == dataset))
    p = p.sort("sample_id", "slot", "step")
    err = p["err"].to_numpy().reshape(-1, T)
    groups = p.filter(pl.col("step") == 1)["agent_group"].to_numpy()
    if est_file is None:
        return err, np.ones_like(err), groups, p.filter(pl.col("step") == 1)
    d = pl.read_parquet(run / "diagnostics" / est_file).filter((pl.col("split") == split)
                                                                & (pl.col("dataset") == dataset))
    d = d.sort("sample_id", "slot", "step")
    return err, d["est"].to_numpy().reshape(-1, T), groups, d.filter(pl.col("step") == 1)


def _q(scores: np.ndarray, alpha: float) -> float:
    s = np.sort(scores)
    k = math.ceil((len(s) + 1) * (1 - alpha) - 1e-9)
    return math.inf if k > len(s) else float(s[k - 1])


def test_tables_match_their_schemas(cal):
    run, res = cal
    for t in TABLES:
        df = pl.read_parquet(run / f"{t}.parquet")
        schemas.load(t).validate(df, source=t)
        assert df.columns == schemas.load(t).names and df.height == res[t].height > 0


@pytest.mark.parametrize("method,file,pfile", [("sa", "sa__v1.parquet", "predictor__default.parquet"),
                                               ("constant", None, "predictor__default.parquet"),
                                               ("mu_entropy", "mu_entropy__default.parquet", "mu__default.parquet")])
@pytest.mark.parametrize("dataset", ["sind", "interaction"])
def test_joint_coverage_recomputed_independently(cal, method, file, pfile, dataset):
    run, res = cal
    variant = {"sa": "v1", "constant": pfile.split("__")[0], "mu_entropy": "default"}[method]
    err_c, est_c, _, _ = _agent_matrix(run, pfile, "calib", "sind", file)
    err_t, est_t, _, _ = _agent_matrix(run, pfile, "test", dataset, file)
    for alpha in (0.1, 0.2):
        q = _q((err_c / np.maximum(est_c, 1e-3)).max(1), alpha)
        r = q * np.maximum(est_t, 1e-3)
        row = res["coverage"].filter(
            (pl.col("method") == method) & (pl.col("variant") == variant) & (pl.col("dataset") == dataset)
            & (pl.col("alpha") == alpha) & (pl.col("mode") == "joint") & (pl.col("calibration") == "global")
            & (pl.col("agent_group") == "all")).row(0, named=True)
        assert row["n"] == len(err_t) and row["n_calib"] == len(err_c)
        assert row["joint_coverage"] == (err_t <= r).all(1).mean()
        assert row["joint_coverage_lo"] <= row["joint_coverage"] <= row["joint_coverage_hi"]
        assert row["mean_step_coverage"] == pytest.approx((err_t <= r).mean(), abs=1e-15)
        assert row["mean_radius"] == pytest.approx(r.mean(), rel=1e-12)
        assert row["area"] == pytest.approx((np.pi * r**2).sum(1).mean(), rel=1e-12)
        assert row["shift"] is (dataset == "interaction")


def test_per_step_and_mondrian_recomputed(cal):
    run, res = cal
    err_c, est_c, g_c, _ = _agent_matrix(run, "predictor__default.parquet", "calib", "sind", "sa__v1.parquet")
    err_t, est_t, g_t, _ = _agent_matrix(run, "predictor__default.parquet", "test", "sind", "sa__v1.parquet")
    sc = err_c / np.maximum(est_c, 1e-3)
    q = np.array([_q(sc[:, t], 0.1) for t in range(T)])
    r = q * np.maximum(est_t, 1e-3)
    sel = (pl.col("method") == "sa") & (pl.col("dataset") == "sind") & (pl.col("alpha") == 0.1)
    row = res["coverage"].filter(sel & (pl.col("mode") == "per_step") & (pl.col("calibration") == "global")
                                 & (pl.col("agent_group") == "all")).row(0, named=True)
    assert row["mean_step_coverage"] == pytest.approx((err_t <= r).mean(), abs=1e-15)
    # Mondrian: pedestrians with their own quantile
    m_c, m_t = g_c == "pedestrian", g_t == "pedestrian"
    qp = _q(sc[m_c].max(1), 0.1)
    rp = qp * np.maximum(est_t[m_t], 1e-3)
    row = res["coverage"].filter(sel & (pl.col("mode") == "joint") & (pl.col("calibration") == "mondrian")
                                 & (pl.col("agent_group") == "pedestrian")).row(0, named=True)
    assert row["n_calib"] == m_c.sum() and row["joint_coverage"] == (err_t[m_t] <= rp).all(1).mean()
    # big vehicles: fewer than 9 calibration agents -> infinite Mondrian radius, covered by definition
    n_big = int((g_c == "big_vehicle").sum())
    row = res["coverage"].filter(sel & (pl.col("mode") == "joint") & (pl.col("calibration") == "mondrian")
                                 & (pl.col("agent_group") == "big_vehicle")).row(0, named=True)
    assert (math.isinf(row["mean_radius"]) and row["inf_fraction"] == 1.0) == (n_big < 9)


def test_normalised_bounds_tighter_than_constant_radius(cal):
    _, res = cal
    c = res["coverage"].filter((pl.col("dataset") == "sind") & (pl.col("alpha") == 0.1) & (pl.col("mode") == "joint")
                               & (pl.col("calibration") == "global") & (pl.col("agent_group") == "all"))
    by = {(r["method"], r["variant"]): r for r in c.iter_rows(named=True)}
    sa, const = by[("sa", "v1")], by[("constant", "predictor")]
    assert abs(sa["joint_coverage"] - 0.9) < 0.05 and abs(const["joint_coverage"] - 0.9) < 0.05
    assert sa["mean_radius"] < 0.8 * const["mean_radius"]
    assert ("constant", "mu") in by  # a constant-radius row around every trajectory


def test_bounds_rows(cal):
    run, res = cal
    b = res["bounds"]
    assert set(b["split"]) == {"test"} and set(b["alpha"]) == {0.1, 0.2}
    assert set(b["mode"]) == {"per_step", "joint", "bonferroni"}
    n_test = 600 + 300
    assert b.filter((pl.col("method") == "sa") & (pl.col("alpha") == 0.1) & (pl.col("mode") == "joint")).height \
        == n_test * T
    err_c, est_c, _, _ = _agent_matrix(run, "predictor__default.parquet", "calib", "sind", "sa__v1.parquet")
    q = _q((err_c / np.maximum(est_c, 1e-3)).max(1), 0.1)
    d = pl.read_parquet(run / "diagnostics" / "sa__v1.parquet").filter(pl.col("split") == "test")
    j = b.filter((pl.col("method") == "sa") & (pl.col("alpha") == 0.1) & (pl.col("mode") == "joint")).join(
        d.select("sample_id", "slot", "step", "est"), on=["sample_id", "slot", "step"])
    np.testing.assert_allclose(j["radius"].to_numpy(), q * np.maximum(j["est"].to_numpy(), 1e-3), rtol=1e-12)


def test_alarm_rows_recomputed(cal):
    run, res = cal
    _, _, _, dc = _agent_matrix(run, "predictor__default.parquet", "calib", "sind", "sa__v1.parquet")
    _, _, _, dt = _agent_matrix(run, "predictor__default.parquet", "test", "sind", "sa__v1.parquet")
    pc = pl.read_parquet(run / "predictions" / "predictor__default.parquet").filter(pl.col("step") == 1)
    dc = dc.join(pc.select("sample_id", "slot", "fde"), on=["sample_id", "slot"])
    dt = dt.join(pc.select("sample_id", "slot", "fde"), on=["sample_id", "slot"])
    yc, yt = dc["fde"].to_numpy() > 2.0, dt["fde"].to_numpy() > 2.0
    sc, st = dc["score_fde"].to_numpy(), dt["score_fde"].to_numpy()
    row = res["alarms"].filter((pl.col("method") == "sa") & (pl.col("dataset") == "sind")
                               & (pl.col("agent_group") == "all")).row(0, named=True)
    assert row["failure"] == "FDE > 2 m" and row["n"] == len(yt) and row["n_failed"] == yt.sum()
    assert row["base_rate"] == yt.mean() and row["auroc"] == A.auroc(st, yt) and row["aupr"] == A.aupr(st, yt)
    thr = A.threshold_for_recall(sc, yc, 0.95)
    op = A.apply_threshold(st, yt, thr)
    assert row["threshold"] == thr and row["test_recall"] == op["recall"]
    assert row["test_false_alarm_rate"] == op["false_alarm_rate"] and row["n_calib"] == len(yc)
    assert row["fpr_at_recall"] == A.fpr_at_recall(st, yt) and row["recall_at_budget"] == A.recall_at_budget(st, yt)
    assert row["auroc"] > 0.75  # the estimate tracks sigma
    assert "constant" not in set(res["alarms"]["method"])


def test_per_group_failure_threshold(tmp_path):
    run = make_run(tmp_path, seed=1)
    res = calibrate(run, alphas=[0.1], n_boot=0, failure_threshold={"default": 2.0, "pedestrian": 0.5})
    p = pl.read_parquet(run / "predictions" / "predictor__default.parquet").filter(
        (pl.col("step") == 1) & (pl.col("split") == "test") & (pl.col("dataset") == "sind"))
    for g, thr in (("pedestrian", 0.5), ("small_vehicle", 2.0)):
        fde = p.filter(pl.col("agent_group") == g)["fde"].to_numpy()
        row = res["alarms"].filter((pl.col("method") == "sa") & (pl.col("dataset") == "sind")
                                   & (pl.col("agent_group") == g)).row(0, named=True)
        assert row["base_rate"] == (fde > thr).mean()
    assert res["alarms"]["failure"][0] == "FDE > default 2 m, pedestrian 0.5 m"
    with pytest.raises(ValueError, match="unknown group"):
        calibrate(run, failure_threshold={"walkers": 1.0}, force=True)
    res = calibrate(run, alphas=[0.1], n_boot=0, failure="step", force=True)
    assert res["alarms"]["failure"][0] == "e(t) > (2 m) * t/T"
    res = calibrate(run, alphas=[0.1], n_boot=0, failure="top", top_p=0.2, force=True)
    row = res["alarms"].filter((pl.col("method") == "sa") & (pl.col("dataset") == "sind")
                               & (pl.col("agent_group") == "all")).row(0, named=True)
    assert row["base_rate"] == pytest.approx(0.2, abs=0.01)


def test_slices_rows(cal):
    _, res = cal
    s = res["slices"].filter((pl.col("method") == "sa") & (pl.col("dataset") == "sind"))
    allr = s.filter(pl.col("slice_kind") == "all").row(0, named=True)
    assert allr["n_agents"] == 600 and allr["n_tracks"] == 200 and allr["n_windows"] == 150
    assert allr["n_calib"] == 400 and not allr["few_tracks"] and allr["flag"] == ""
    assert allr["sas_fde_lo"] <= allr["sas_fde"] <= allr["sas_fde_hi"]
    big = s.filter((pl.col("slice_kind") == "agent_group") & (pl.col("slice") == "big_vehicle")).row(0, named=True)
    assert big["few_tracks"] and "fewer than 30 tracks" in big["flag"]
    assert big["few_calib"] == (big["n_calib"] < 9)
    assert set(s["slice_kind"]) == {"all", "agent_group"}  # no data dir: no meta or maneuver slices


def test_manifest_skips_and_changes_recompute(tmp_path):
    run = make_run(tmp_path, seed=2)
    a = calibrate(run, alphas=[0.1], n_boot=0)
    assert a["skipped"] is False
    b = calibrate(run, alphas=[0.1], n_boot=0)
    assert b["skipped"] is True and b["coverage"].equals(a["coverage"])
    c = calibrate(run, alphas=[0.1, 0.3], n_boot=0)
    assert c["skipped"] is False and set(c["coverage"]["alpha"]) == {0.1, 0.3}


def test_refuses_to_calibrate_on_training_rows(tmp_path):
    run = make_run(tmp_path, seed=3)
    (run / "predictor").mkdir()
    meta = {"assignment": {"sind/c1": "calib", "sind/t1": "test", "sind/r1": "train", "interaction/VA": "test"},
            "hz": 2.0, "history": 6, "future": 6}
    write_json(run / "predictor" / "config.json", {"windows_meta": meta})
    write_json(run / "sa" / "v1" / "config.json", {"source": "val"})
    for split in ("train", "val"):
        with pytest.raises(ValueError, match=rf"split '{split}' was used to train or select .*predictor"):
            calibrate(run, calib_split=split)
    with pytest.raises(ValueError, match="both 'test'"):
        calibrate(run, calib_split="test")
    calibrate(run, alphas=[0.1], n_boot=0)  # the held-out calib record is accepted
    # the windows were re-split after training: c1 was a training record when the predictor learned
    meta["assignment"]["sind/c1"] = "train"
    write_json(run / "predictor" / "config.json", {"windows_meta": meta})
    with pytest.raises(ValueError, match=r"overlap data the predictor was trained on.*sind/c1 \(whole record: train"):
        calibrate(run, alphas=[0.1], n_boot=0)


def test_no_calib_rows_is_a_clear_error(tmp_path):
    run = make_run(tmp_path, seed=4, n_cal=0)
    with pytest.raises(ValueError, match="no rows of split 'calib'"):
        calibrate(run)


def test_cli(cal, tmp_path):
    from satp.cli import app

    run = make_run(tmp_path, seed=5)
    res = CliRunner().invoke(app, ["calibrate", str(run), "--alphas", "0.1,0.2", "--n-boot", "0"])
    assert res.exit_code == 0, res.output
    assert "joint coverage at alpha = 0.1" in res.output and "wrote" in res.output
    assert "sind" in res.output and "(shift)" in res.output
    res = CliRunner().invoke(app, ["calibrate", str(run), "--calib-split", "val"])
    assert res.exit_code == 2 and "no rows of split 'val'" in res.output  # one line, no traceback
    bad = CliRunner().invoke(app, ["calibrate", str(run), "--alphas", "1.5"])
    assert bad.exit_code == 2 and "alpha" in bad.output
    assert "Example:" in CliRunner().invoke(app, ["calibrate", "--help"]).output


def test_refuses_calib_rows_inside_training_time_blocks(tmp_path):
    run = make_run(tmp_path, seed=6)
    p = pl.read_parquet(run / "predictions" / "predictor__default.parquet").filter(pl.col("step") == 1)
    data = tmp_path / "data"
    (data / "windows").mkdir(parents=True)
    p.select("sample_id", "slot", "record", "track_id", (pl.col("sample_id") * 1.5).alias("t0")).write_parquet(
        data / "windows" / "index.parquet")
    (run / "predictor").mkdir()
    blocks = [{"dataset": "sind", "record": "c1", "block": 0, "split": "calib", "start_s": 0.0, "end_s": 100.0},
              {"dataset": "sind", "record": "c1", "block": 1, "split": "calib", "start_s": 100.0, "end_s": 400.0}]
    meta = {"assignment": {"sind/c1": "time_block", "sind/t1": "test", "sind/r1": "train", "interaction/VA": "test"},
            "blocks": blocks, "hz": 2.0, "history": 6, "future": 6}
    write_json(run / "predictor" / "config.json", {"windows_meta": meta})
    calibrate(run, data_dir=data, alphas=[0.1], n_boot=0)  # every calib window in calib blocks
    blocks[1]["split"] = "train"  # windows from t0 = 100 - 3 s on touch a training block
    write_json(run / "predictor" / "config.json", {"windows_meta": meta})
    with pytest.raises(ValueError, match=r"sind/c1 \(\d+ rows in time blocks of \['train', 'val'\]\)"):
        calibrate(run, data_dir=data, alphas=[0.1], n_boot=0)
    (data / "windows" / "index.parquet").unlink()
    with pytest.raises(ValueError, match="time-block splits"):
        calibrate(run, data_dir=data, alphas=[0.1], n_boot=0)
