"""Baselines of Sec. IV-C: MU (NMaP, APE/FPE), MC dropout, deep ensemble, AE."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from satp.stages import baselines as B
import satp.engine.runners as RN
import satp.eval.uncertainty as U
import satp.models.wrappers as W
from satp.stages.baselines import mc_dropout as BMC, mu as BMU
from satp.models import mu as MU
from satp.models.ae import HistoryDecoder, recon_error
from satp.models.grip import GripPredictor, count_parameters
from satp.models.mu import MANEUVERS, NO_LABEL, MUPredictor, maneuver_labels, mu_loss
from satp.stages.predictor import train_predictor
from satp.engine.batches import gather_batch
from satp.engine.training import load_checkpoint
from satp.contracts.window_store import WindowStore
from tests import _reference as R
from tests._dummies import make_windows

MEMBERS = 2
K = 4  # straight, left, right, uturn_or_stationary
T_F = 6


def build_run(root: Path) -> tuple[Path, Path]:
    """A tiny DATA_DIR + RUN_DIR with a 1-epoch predictor and every baseline trained for 1 epoch."""
    torch.set_num_threads(1)
    data, run = root / "data", root / "run"
    make_windows(data / "windows", n_samples=12, V=8, seed=3)
    train_predictor(data, run, epochs=1, batch_size=4, device="cpu", quiet=True)
    for name in B.TRAINABLE:
        B.train_baseline(name, data, run, device="cpu", members=MEMBERS, quiet=True)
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
    h = U.gaussian_entropy(pos)
    assert h.shape == (2, 1)
    assert h[0, 0].item() == 0.0
    assert h[1, 0].item() == pytest.approx(0.5 * math.log(2.0), abs=1e-12)
    # weights 3:1 -> var_x = 0.75 * 0.25 * 0.04 = 0.0075 -> H = 0.5 log(1.75)
    hw = U.gaussian_entropy(pos, torch.tensor([[1.0, 1.0], [3.0, 1.0]]))
    assert hw[1, 0].item() == pytest.approx(0.5 * math.log(1.75), abs=1e-12)


def test_nmap_bounds_formula():
    logits = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    v = U.nmap(logits)
    assert v[0].item() == pytest.approx(-1 / 3, abs=1e-12)
    assert v[1].item() == pytest.approx(-1 / (1 + 2 * math.exp(-10)), abs=1e-12)


def test_mu_loss_true_maneuver_hand_values():
    # agent 0: the true maneuver's trajectory hits gt (error 0 at both steps); agent 1: error 5 at its one
    # observed step (the second is cut off); agent 2: no label, huge error, skipped
    gt = torch.tensor([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])
    disp = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[3.0, 4.0], [0.0, 0.0]], [[90.0, 0.0], [90.0, 0.0]]])
    mask = torch.tensor([[True, True], [True, False], [True, True]])
    logits = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, math.log(2.0), 0.0], [9.0, 0.0, 0.0, 0.0]])
    labels = torch.tensor([1, 2, NO_LABEL])
    reg = 5.0 / 3.0  # masked mean over the 3 observed steps of the labelled agents
    ce = (math.log(4.0) + math.log(2.5)) / 2  # -log p(true): 1/4 and 2/5
    assert mu_loss(disp, logits, labels, gt, mask).item() == pytest.approx(reg + ce, abs=1e-5)
    assert mu_loss(disp, logits, labels, gt, mask, ce_weight=0.5).item() == pytest.approx(reg + 0.5 * ce, abs=1e-5)
    # the CE target is the label, not the classifier's own choice (class 2 for agent 1, class 0 for agent 0)
    other = mu_loss(disp, logits, torch.tensor([0, 2, NO_LABEL]), gt, mask).item()
    assert other == pytest.approx(reg + ce, abs=1e-5)  # uniform logits for agent 0: any label costs log 4
    alt = mu_loss(disp, logits, torch.tensor([1, 0, NO_LABEL]), gt, mask).item()
    assert alt == pytest.approx(reg + (math.log(4.0) + math.log(5.0)) / 2, abs=1e-5)
    # no labelled agent: zero loss with a graph
    z = mu_loss(disp, logits.requires_grad_(), torch.full((3,), NO_LABEL), gt, mask)
    assert z.item() == 0.0 and z.requires_grad


def _line(theta_deg: float, step: float = 1.0, n: int = T_F) -> list[list[float]]:
    t = math.radians(theta_deg)
    return [[(j + 1) * step * math.cos(t), (j + 1) * step * math.sin(t)] for j in range(n)]


# (name, heading0 rad, future positions relative to t0 (T_F, 2), observed steps, expected class)
LABEL_CASES = [
    ("straight east", 0.0, _line(0.0), "111111", "straight"),
    ("left: east then north", 0.0, [[1, 0], [2, 0], [3, 0], [4, 0], [4, 1], [4, 2]], "111111", "left"),
    ("right: east then south", 0.0, [[1, 0], [2, 0], [3, 0], [4, 0], [4, -1], [4, -2]], "111111", "right"),
    ("left heading north, ends west", math.pi / 2, [[0, 1], [0, 2], [0, 3], [-1, 3], [-2, 3], [-3, 3]], "111111",
     "left"),
    ("u-turn: east, then back west", 0.0, [[1, 0], [2, 0], [2.5, 0.5], [2, 1], [1, 1], [0, 1]], "111111",
     "uturn_or_stationary"),
    ("stationary: 0.6 m in 3 s", 0.0, _line(0.0, 0.1), "111111", "uturn_or_stationary"),
    ("stationary whatever the heading change", 0.0, _line(90.0, 0.1), "111111", "uturn_or_stationary"),
    ("heading wraps: +177.6 deg, moving west", 3.1, _line(180.0), "111111", "straight"),
    ("heading wraps: -177.6 deg, moving west", -3.1, _line(180.0), "111111", "straight"),
    # partly observed: the unobserved steps (here at the origin) are ignored, L = 3
    ("cut after a left", 0.0, [[1, 0], [2, 0], [2, 1], [0, 0], [0, 0], [0, 0]], "111000", "left"),
    # 0.6 m in the 1 s observed (0.6 m/s): moving, though 0.6 m < 1.5 m over the full 3 s
    ("cut short, slow but moving", 0.0, [[0.3, 0], [0.6, 0], [0, 0], [0, 0], [0, 0], [0, 0]], "110000",
     "straight"),
    ("cut short, stationary", 0.0, [[0.1, 0], [0.2, 0], [0, 0], [0, 0], [0, 0], [0, 0]], "110000",
     "uturn_or_stationary"),
    # a gap: step 2 unobserved; the path and the last displacement join the observed points 1 and 3
    ("gap in the future", 0.0, [[1, 0], [99, 99], [1, 1], [0, 0], [0, 0], [0, 0]], "101000", "left"),
    # the last step is 0.32 m (< CHORD_M): the end direction is p_6 - p_4 = (1.1, 0.3), 15 deg, not 72 deg
    ("short last step: chord", 0.0, [[1, 0], [2, 0], [3, 0], [4, 0], [5, 0], [5.1, 0.3]], "111111", "straight"),
    ("29 deg", 0.0, _line(29.0), "111111", "straight"),
    ("31 deg", 0.0, _line(31.0), "111111", "left"),
    ("-31 deg", 0.0, _line(-31.0), "111111", "right"),
    ("149 deg", 0.0, _line(149.0), "111111", "left"),
    ("151 deg", 0.0, _line(151.0), "111111", "uturn_or_stationary"),
    ("-149 deg", 0.0, _line(-149.0), "111111", "right"),
    ("-151 deg", 0.0, _line(-151.0), "111111", "uturn_or_stationary"),
]


def test_maneuver_labels_hand_worked():
    assert MANEUVERS == ("straight", "left", "right", "uturn_or_stationary")
    assert (MU.TURN_DEG, MU.UTURN_DEG, MU.STATIONARY_M, MU.CHORD_M) == (30.0, 150.0, 1.5, 0.5)
    h = torch.tensor([c[1] for c in LABEL_CASES], dtype=torch.float32)
    fut = torch.tensor([c[2] for c in LABEL_CASES], dtype=torch.float32)
    mask = torch.tensor([[ch == "1" for ch in c[3]] for c in LABEL_CASES])
    got = maneuver_labels(h, fut, mask).tolist()
    want = [MANEUVERS.index(c[4]) for c in LABEL_CASES]
    assert {c[0]: MANEUVERS[g] for c, g in zip(LABEL_CASES, got)} == {c[0]: c[4] for c in LABEL_CASES}
    assert got == want
    # the loop transcription of the tests agrees on the same cases
    assert R.maneuver_ref(h.numpy(), fut.numpy(), mask.numpy()).tolist() == want
    # no observed future step: no label
    none = maneuver_labels(torch.zeros(1), torch.ones(1, T_F, 2), torch.zeros(1, T_F, dtype=torch.bool))
    assert none.tolist() == [NO_LABEL]


def test_paper_sizes_of_mu_and_ae():
    """Table I: MU 572,966 parameters, AE 615,545 with the predictor; ours within 0.1 %."""
    n_pred = count_parameters(GripPredictor())
    assert n_pred == 496_302
    assert count_parameters(MUPredictor()) == 573_154  # +188
    assert n_pred + count_parameters(HistoryDecoder()) == 615_072  # -473


def test_mu_training_uses_the_true_maneuver(tmp_path, monkeypatch):
    """Every training batch's loss gets the labels of the true future (CE target) and their trajectories."""
    torch.set_num_threads(1)
    data = tmp_path / "data"
    make_windows(data / "windows", n_samples=12, V=8, seed=5, target_policy="t0")
    seen, batches = [], []
    real_loss, real_batch = MU.mu_loss, BMU._mu_batch_loss

    def spy_loss(disp, logits, labels, gt, mask, ce_weight=1.0):
        seen.append({"labels": labels.clone(), "disp": disp.detach().clone()})
        return real_loss(disp, logits, labels, gt, mask, ce_weight)

    def spy_batch(adapter, batch):
        batches.append(batch)
        return real_batch(adapter, batch)

    monkeypatch.setattr(BMU, "mu_loss", spy_loss)
    monkeypatch.setattr(BMU, "_mu_batch_loss", spy_batch)
    B.train_baseline("mu", data, tmp_path / "run", epochs=1, batch_size=2, device="cpu", quiet=True)
    assert len(seen) == len(batches) >= 2
    classes = set()
    for batch, s in zip(batches, seen):
        b, v = np.nonzero(batch["target"].numpy())
        heading0 = batch["features"].numpy()[b, 2, -1, v]
        fut = batch["fut_xy"].numpy()[b, :, :, v].transpose(0, 2, 1) - batch["hist_xy"].numpy()[b, :, -1, v][:, None]
        want = R.maneuver_ref(heading0, fut, batch["fut_mask"].numpy()[b, :, v] > 0)
        assert s["labels"].tolist() == want.tolist()
        classes |= set(want.tolist())
    assert len(classes) >= 2
    # the trajectory the loss sees is the one decoded under the true maneuver (deterministic in eval mode)
    from satp.engine.frozen import load_grip_checkpoint

    adapter, _ = load_grip_checkpoint(tmp_path / "run" / "baselines" / "mu" / "best.pt", torch.device("cpu"), MUPredictor)
    seen.clear()
    batch = batches[0]
    with torch.no_grad():
        BMU._mu_batch_loss(adapter, batch)
        x, A, _ = adapter.inputs(batch)
        disp_k, _, _, _ = adapter.model.forward_modes(x, A, batch["target"].bool())
    lab = seen[0]["labels"]
    assert torch.allclose(seen[0]["disp"], disp_k[torch.arange(len(lab)), lab], atol=1e-5)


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
    assert (s >= -1 - 1e-12).all() and (s <= -1 / K + 1e-12).all()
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
    zero = BMC.mc_dropout_runner(run, "cpu", rate=0.0).fn(batch, "target")
    assert float(zero["ent"].abs().max()) < 1e-12
    ref = RN.predictor_runner(run, "cpu").fn(batch, "target")
    assert torch.allclose(zero["pred_rel"], ref["pred_rel"], atol=1e-5)
    torch.manual_seed(0)
    half = BMC.mc_dropout_runner(run, "cpu", rate=0.5).fn(batch, "target")
    assert float(half["ent"].min()) > 0.0


def test_mc_dropout_keeps_batchnorm_in_eval(tiny_run):
    _, run = tiny_run
    from satp.engine.frozen import load_predictor

    model = load_predictor(run, "cpu")[0].model
    active = W.set_mc_dropout(model, 0.5)
    assert len(active) == 3  # one per Seq2Seq decoder; graph blocks trained with p = 0 stay off
    assert all(m.training for m in active)
    assert not any(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))


def test_ensemble_member_0_is_the_predictor_and_the_others_differ(tiny_run):
    _, run = tiny_run
    from satp.contracts.layout import RunLayout

    paths = RunLayout(run).ensemble_members()
    assert paths == [run / "predictor" / "best.pt"] + [run / "baselines" / "ensemble" / f"member_{k}" / "best.pt"
                                                       for k in range(1, MEMBERS)]
    assert not (run / "baselines" / "ensemble" / "member_0").exists()
    w = "decoders.0.linear.weight"
    sds = [load_checkpoint(p)["model"] for p in paths]
    assert all(not torch.equal(sds[0][w], sd[w]) for sd in sds[1:])
    assert [load_checkpoint(p)["meta"]["member_seed"] for p in paths[1:]] == [1000 * (k + 1) for k in range(1, MEMBERS)]
    runner = B.REGISTRY["ensemble"].runner(run, "cpu")
    assert set(runner.checkpoints) == {"predictor", *(f"member_{k}" for k in range(1, MEMBERS))}


def test_an_ensemble_needs_two_members_and_no_member_0_folder(tiny_run, tmp_path):
    data, run = tiny_run
    with pytest.raises(ValueError, match="at least 2 members"):
        B.train_baseline("ensemble", data, run, device="cpu", members=1, quiet=True)
    (run / "baselines" / "ensemble" / "member_0").mkdir()
    try:
        with pytest.raises(ValueError, match="member_0: member 0 is the stage-1 predictor; remove it"):
            B.train_baseline("ensemble", data, run, device="cpu", members=MEMBERS, quiet=True)
    finally:
        (run / "baselines" / "ensemble" / "member_0").rmdir()
    with pytest.raises(FileNotFoundError, match="member 0 is the stage-1 predictor; train it first"):
        B.train_baseline("ensemble", data, tmp_path / "fresh", device="cpu", members=MEMBERS, quiet=True)


def test_retrain_is_skipped_by_manifest(tiny_run):
    data, run = tiny_run
    r = B.train_baseline("mu", data, run, device="cpu", quiet=True)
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


def test_changed_windows_retrain_the_baseline_never_resume_it(tmp_path):
    """A baseline trained on other windows is retrained, not resumed from its old last.pt (issue 14)."""
    data, run = tmp_path / "data", tmp_path / "run"
    make_windows(data / "windows", n_samples=12, V=8, seed=3)
    train_predictor(data, run, epochs=1, batch_size=4, device="cpu", quiet=True)
    first = B.train_baseline("mu", data, run, epochs=1, device="cpu", quiet=True)
    old_hash = json.loads((run / "baselines" / "mu" / "manifest.json").read_text())["inputs"]["windows"]
    old_best = (run / "baselines" / "mu" / "best.pt").read_bytes()
    # a killed retrain on the old windows leaves a staged last.pt behind
    staged = run / "baselines" / ".mu.new"
    shutil.copytree(run / "baselines" / "mu", staged)
    (staged / "pending.json").write_text(json.dumps({"key": "an-old-key"}))
    shutil.rmtree(data / "windows")
    make_windows(data / "windows", n_samples=12, V=8, seed=4)
    second = B.train_baseline("mu", data, run, epochs=1, device="cpu", quiet=True)
    man = json.loads((run / "baselines" / "mu" / "manifest.json").read_text())
    assert first["skipped"] is False and second["skipped"] is False
    assert man["inputs"]["windows"] != old_hash
    log = [json.loads(line) for line in (run / "baselines" / "mu" / "train_log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log if "epoch" in r] == [1]  # one fresh epoch: the old log was not continued
    # resuming the finished stale last.pt would have trained nothing and kept the old weights
    assert (run / "baselines" / "mu" / "best.pt").read_bytes() != old_best
    assert not staged.exists()


def test_a_seed_trains_in_its_own_folder_and_writes_seed_tables(tiny_run, tmp_path):
    """[baselines.<name>] seeds: seed k trains in RUN_DIR/baselines/<name>/seed<k>/ (the predictor linked,
    not retrained) and its diagnostics are the variant seed<k> beside the default ones."""
    data, run0 = tiny_run
    run = tmp_path / "run"
    shutil.copytree(run0, run, symlinks=True)
    res = B.train_baseline("mu", data, run, device="cpu", seed=1, name_seed=True, epochs=1, min_steps=5, quiet=True)
    sub = run / "baselines" / "mu" / "seed1"
    assert Path(res["run_dir"]) == sub and (sub / "predictor").is_symlink()
    assert (sub / "predictor" / "best.pt").resolve() == (run / "predictor" / "best.pt").resolve()
    budget = json.loads((sub / "baselines" / "mu" / "budget.json").read_text())
    assert budget["min_steps"] == 5 and budget["steps"] >= 5 and budget["val_rows"] > 0
    assert load_checkpoint(sub / "baselines" / "mu" / "best.pt")["train_config"]["seed"] == 1
    out = B.diagnose(sub, "mu", device="cpu", data_dir=data, out_dir=run, variant="seed1")
    d = pl.read_parquet(out["diagnostics/mu_nmap"])
    assert Path(out["diagnostics/mu_nmap"]).name == "mu_nmap__seed1.parquet"
    assert set(d["variant"].unique()) == {"seed1"} and set(d["pred_variant"].unique()) == {"seed1"}
    default = pl.read_parquet(run / "diagnostics" / "mu_nmap__default.parquet")
    assert d.height == default.height and not np.allclose(d["score_ade"].to_numpy(), default["score_ade"].to_numpy())
    with pytest.raises(ValueError, match="no seeds"):
        B.train_baseline("mc_dropout", data, run, device="cpu", seed=1, name_seed=True, quiet=True)
    assert "mu:seed1" in B.available_methods(run)
    assert B.load_runner(run, "mu:seed1", device="cpu").checkpoints["mu"] != B.load_runner(run, "mu", "cpu").checkpoints["mu"]
