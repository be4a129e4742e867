"""Baselines of Sec. IV-C: MU (NMaP, APE/FPE), MC dropout, deep ensemble, AE."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from satp import baselines as B
from satp.models.ae import recon_error
from satp.models.mu import mu_loss
from satp.predictor import gather_batch, train_predictor
from satp.training import load_checkpoint
from satp.window_store import WindowStore
from tests._dummies import make_windows

MEMBERS = 2
MODES = 3
T_F = 6


def build_run(root: Path) -> tuple[Path, Path]:
    """A tiny DATA_DIR + RUN_DIR with a 1-epoch predictor and every baseline trained for 1 epoch."""
    torch.set_num_threads(1)
    data, run = root / "data", root / "run"
    make_windows(data / "windows", n_samples=12, V=8, seed=3)
    train_predictor(data, run, epochs=1, batch_size=4, device="cpu", quiet=True)
    for name in B.TRAINABLE:
        B.train_baseline(name, data, run, device="cpu", members=MEMBERS, modes=MODES, quiet=True)
    return data, run


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    data, run = build_run(tmp_path_factory.mktemp("bl"))
    for m in ("mu", "mc_dropout", "ensemble", "ae"):
        B.diagnose(run, m, device="cpu")
    return data, run


def _targets(data: Path) -> pl.DataFrame:
    return WindowStore(data / "windows").index.filter(pl.col("is_target")).select("sample_id", "slot")


# -- formulas ------------------------------------------------------------------------------
def test_gaussian_entropy_hand_values():
    pos = torch.zeros(2, 2, 1, 2, dtype=torch.float64)
    pos[1, 1, 0, 0] = 0.2  # agent 1: samples (0, 0) and (0.2, 0): var_x = 0.01 = sigma0^2
    h = B.gaussian_entropy(pos)
    assert h.shape == (2, 1)
    assert h[0, 0].item() == 0.0
    assert h[1, 0].item() == pytest.approx(0.5 * math.log(2.0), abs=1e-12)
    # weights 3:1 -> var_x = 0.75 * 0.25 * 0.04 = 0.0075 -> H = 0.5 log(1.75)
    hw = B.gaussian_entropy(pos, torch.tensor([[1.0, 1.0], [3.0, 1.0]]))
    assert hw[1, 0].item() == pytest.approx(0.5 * math.log(1.75), abs=1e-12)


def test_nmap_bounds_formula():
    logits = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    v = B.nmap(logits)
    assert v[0].item() == pytest.approx(-1 / 3, abs=1e-12)
    assert v[1].item() == pytest.approx(-1 / (1 + 2 * math.exp(-10)), abs=1e-12)


def test_mu_loss_winner_takes_all():
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])  # (1, T=2, 2)
    disp = torch.zeros(1, 2, 2, 2)
    disp[0, 1] = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # mode 1 hits gt exactly
    logits = torch.tensor([[0.0, 0.0]])
    loss = mu_loss(disp, logits, gt, torch.ones(1, 2, dtype=torch.bool))
    assert loss.item() == pytest.approx(math.log(2.0), abs=1e-6)  # regression 0 + CE(uniform, 1)


def test_recon_error_masked_mean():
    rec = torch.zeros(1, 3, 2)
    hist = torch.tensor([[[3.0, 4.0], [0.0, 1.0], [0.0, 0.0]]])
    assert recon_error(rec, hist).item() == pytest.approx(2.0)
    mask = torch.tensor([[False, True, True]])
    assert recon_error(rec, hist, mask).item() == pytest.approx(0.5)


# -- trained baselines ---------------------------------------------------------------------
@pytest.mark.parametrize("method,pred", [("mu_nmap", "mu"), ("mu_entropy", "mu"), ("mc_dropout", "mc_dropout"),
                                         ("ensemble", "ensemble"), ("ae", "predictor")])
def test_diagnostics_complete(tiny_run, method, pred):
    data, run = tiny_run
    df = pl.read_parquet(run / "diagnostics" / f"{method}__default.parquet")
    tg = _targets(data)
    assert df.height == tg.height * T_F
    assert df.select(pl.struct("sample_id", "slot", "step").n_unique()).item() == df.height
    keys = df.select("sample_id", "slot").unique().sort("sample_id", "slot")
    assert keys.equals(tg.with_columns(pl.col("slot").cast(pl.Int16)).sort("sample_id", "slot"))
    assert set(df["step"].unique().to_list()) == set(range(1, T_F + 1))
    for c in ("est", "score_ade", "score_fde"):
        assert df[c].is_finite().all()
    assert df["pred_method"].unique().to_list() == [pred]
    assert df["method"].unique().to_list() == [method]


@pytest.mark.parametrize("method", ["mu", "mc_dropout", "ensemble"])
def test_own_predictions_match_targets(tiny_run, method):
    data, run = tiny_run
    p = pl.read_parquet(run / "predictions" / f"{method}__default.parquet")
    assert p.height == _targets(data).height * T_F
    err = np.hypot(p["pred_x"] - p["gt_x"], p["pred_y"] - p["gt_y"])
    assert np.allclose(err, p["err"].to_numpy())


def test_nmap_in_range(tiny_run):
    _, run = tiny_run
    df = pl.read_parquet(run / "diagnostics" / "mu_nmap__default.parquet")
    s = df["score_ade"].to_numpy()
    assert (s >= -1 - 1e-12).all() and (s <= -1 / MODES + 1e-12).all()
    assert np.array_equal(s, df["score_fde"].to_numpy()) and np.array_equal(s, df["est"].to_numpy())


def test_entropy_scores_are_ape_fpe(tiny_run):
    _, run = tiny_run
    df = pl.read_parquet(run / "diagnostics" / "ensemble__default.parquet")
    g = df.group_by("sample_id", "slot").agg(pl.col("est").mean().alias("ape"), pl.col("est").last().alias("fpe"),
                                             pl.col("score_ade").first(), pl.col("score_fde").first())
    assert np.allclose(g["ape"], g["score_ade"]) and np.allclose(g["fpe"], g["score_fde"])
    assert (df["est"] >= 0).all() and (df["est"] > 0).any()


def test_mc_dropout_rate_zero_gives_zero_entropy(tiny_run):
    data, run = tiny_run
    store = WindowStore(data / "windows")
    batch = gather_batch(store, store.sample_ids("test"))
    zero = B.mc_dropout_runner(run, "cpu", rate=0.0).fn(batch, "target")
    assert float(zero["ent"].abs().max()) < 1e-12
    ref = B.predictor_runner(run, "cpu").fn(batch, "target")
    assert torch.allclose(zero["pred_rel"], ref["pred_rel"], atol=1e-5)
    torch.manual_seed(0)
    half = B.mc_dropout_runner(run, "cpu", rate=0.5).fn(batch, "target")
    assert float(half["ent"].min()) > 0.0


def test_mc_dropout_keeps_batchnorm_in_eval(tiny_run):
    _, run = tiny_run
    from satp.predictor import load_predictor

    model = load_predictor(run, "cpu")[0].model
    active = B.set_mc_dropout(model, 0.5)
    assert len(active) == 3  # one per Seq2Seq decoder; graph blocks trained with p = 0 stay off
    assert all(m.training for m in active)
    assert not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_ensemble_members_differ(tiny_run):
    _, run = tiny_run
    sds = [load_checkpoint(run / "baselines" / "ensemble" / f"member_{k}" / "best.pt")["model"] for k in range(MEMBERS)]
    pred = load_checkpoint(run / "predictor" / "best.pt")["model"]
    w = "decoders.0.linear.weight"
    assert not torch.equal(sds[0][w], sds[1][w])
    assert not torch.equal(sds[0][w], pred[w])
    seeds = [load_checkpoint(run / "baselines" / "ensemble" / f"member_{k}" / "best.pt")["meta"]["member_seed"]
             for k in range(MEMBERS)]
    assert seeds == [1000, 2000]


def test_retrain_is_skipped_by_manifest(tiny_run):
    data, run = tiny_run
    r = B.train_baseline("mu", data, run, device="cpu", modes=MODES, quiet=True)
    assert r["skipped"] is True


def test_unknown_names_rejected(tiny_run):
    data, run = tiny_run
    with pytest.raises(ValueError, match="unknown baseline"):
        B.train_baseline("dropout", data, run)
    with pytest.raises(ValueError, match="unknown diagnostic method"):
        B.diagnose(run, "sa")


def test_cli_help_has_examples():
    from typer.testing import CliRunner

    from satp.cli import app

    for cmd in (["train", "baseline", "--help"], ["diagnose", "--help"], ["bench-inference", "--help"]):
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 0 and "Example:" in res.output
