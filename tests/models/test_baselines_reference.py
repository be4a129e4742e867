"""Values of every baseline runner's trajectory and score against an independent computation.

A run folder is assembled from seeded, untrained tiny checkpoints (no
training: a few milliseconds) over windows with partly observed targets.
For every runner the reference is recomputed in the test from the
checkpoint's weights: the graph feature by the model's encoder (shared by all
methods and pinned by the predictor tests), everything after it (GRIP++'s
Seq2Seq decoders, MU's maneuver conditioning (the one-hot code
concatenated to the graph feature) and classifier, the AE's GRU, cumulative
positions, the most probable maneuver, NMaP, the predictive entropy,
averaging, masks, MU's maneuver labels and training loss) by the plain
transcriptions of :mod:`tests._reference`. The written tables of ``diagnose``
are checked against the same references (APE = mean_t H_t, FPE = H_{T_f}).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

import satp.engine.frozen as F
import satp.stages.baselines as B
import satp.engine.batches as BT
import satp.engine.runners as RN
import satp.eval.uncertainty as U
from satp.stages.baselines import ae as BAE, ensemble as BEN, mc_dropout as BMC, mu as BMU
from satp.contracts.paths import write_run_json
from satp.contracts.graph import fixed_graph
from satp.models.ae import AEConfig, HistoryDecoder
from satp.models.grip import GripConfig, GripPredictor
from satp.models.base import GripAdapter
from satp.models.mu import MANEUVERS, MUConfig, MUPredictor
from satp.engine.training import TrainConfig, save_checkpoint
from satp.contracts.window_store import WindowStore
from tests import _reference as R
from tests._dummies import make_windows

torch.set_num_threads(1)
V, T_H, T_F, RADIUS, MAX_HOP = 8, 6, 6, 15.0, 2
GCFG = GripConfig(num_node=V, max_hop=MAX_HOP, channels=8, hidden=6, n_blocks=1, dropout=0.5, future=T_F)
MCFG = MUConfig(grip=GCFG, cls_hidden=8, history=T_H)
K = 4  # MU's maneuvers: straight, left, right, uturn_or_stationary
ACFG = AEConfig(feature_dim=8, hidden=5, layers=2)
MEMBERS = 3
S_MC = B.N_SAMPLES


def _save(path: Path, model: torch.nn.Module, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, {"model": model.state_dict(), "meta": meta, "epoch": 1, "metrics": {},
                           "train_config": TrainConfig().to_dict()})


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("blref")
    data, run = root / "data", root / "run"
    make_windows(data / "windows", n_samples=6, V=V, seed=11, radius=RADIUS, max_hop=MAX_HOP, target_policy="t0")
    write_run_json(run, data)
    geo = {"radius": RADIUS, "max_hop": MAX_HOP}
    torch.manual_seed(0)
    _save(run / "predictor" / "best.pt", GripPredictor(GCFG), {"grip_config": GCFG.to_dict(), **geo})
    mu = MUPredictor(MCFG)
    with torch.no_grad():
        mu.classifier[3].weight.mul_(6.0)  # clearly different maneuver probabilities
        for d in mu.decoders:  # a clearly different trajectory per maneuver
            d.encoder.weight_ih_l0[:, -K:].mul_(8.0)
    _save(run / "baselines" / "mu" / "best.pt", mu, {"mu_config": MCFG.to_dict(), **geo})
    for k in range(1, MEMBERS):  # member 0 is the predictor
        torch.manual_seed(100 + k)
        _save(run / "baselines" / "ensemble" / f"member_{k}" / "best.pt", GripPredictor(GCFG),
              {"grip_config": GCFG.to_dict(), **geo})
    torch.manual_seed(7)
    _save(run / "baselines" / "ae" / "best.pt", HistoryDecoder(ACFG), {"ae_config": ACFG.to_dict()})
    (run / "baselines" / "mc_dropout").mkdir(parents=True)
    (run / "baselines" / "mc_dropout" / "config.json").write_text("{}")
    store = WindowStore(data / "windows")
    batch = BT.gather_batch(store, np.sort(store.sample_ids()))
    return data, run, batch


# -- independent pieces ------------------------------------------------------------------------------
def targets(batch: dict) -> tuple[np.ndarray, np.ndarray]:
    """(b, v) of the target agents in flat slot order b * V + v."""
    b, v = np.nonzero(batch["target"].numpy())
    return b, v


def graph_feature(model: GripPredictor, batch: dict) -> torch.Tensor:
    """(N, T_h, C) float64 graph feature of the targets: the model's encoder on the fixed graph."""
    x = batch["features"].float()
    pos = batch["hist_xy"][:, :, -1, :].float().transpose(1, 2)
    A = fixed_graph(pos, batch["present"].bool(), RADIUS, MAX_HOP)
    with torch.no_grad():
        g = model.eval().encode(x, A)  # (B, C, T_h, V)
    b, v = targets(batch)
    return g[b, :, :, v].transpose(1, 2).double()  # fancy index puts the (b, v) axis first: (N, C, T_h)


def last_disp(batch: dict) -> torch.Tensor:
    """(N, 2) the targets' last observed displacement (input channels dx, dy at t0)."""
    b, v = targets(batch)
    return batch["features"][b, :2, -1, v].double()


def mean_decoders(sd: dict, feat: torch.Tensor, last: torch.Tensor) -> torch.Tensor:
    """The average of the decoders' Seq2Seq outputs (N, T_f, 2): per-step displacements."""
    n = len({k.split(".")[1] for k in sd if k.startswith("decoders.")})
    outs = [R.seq2seq(feat, last, T_F, sd, f"decoders.{d}.", GCFG.rnn_layers, GCFG.hidden) for d in range(n)]
    assert outs[0].shape[-1] == 2
    return sum(outs) / n


def predictor_positions(model: GripPredictor, batch: dict) -> np.ndarray:
    """(N, T_f, 2) positions relative to the last observed one: cumulative sum of the mean decoder steps."""
    sd = {k: v.double() for k, v in model.state_dict().items()}
    disp = mean_decoders(sd, graph_feature(model, batch), last_disp(batch))
    return np.cumsum(disp.numpy(), axis=1)


def load(path: Path, model: torch.nn.Module) -> torch.nn.Module:
    model.load_state_dict(torch.load(path, weights_only=False)["model"])
    return model.eval()


def mu_reference(run: Path, batch: dict) -> dict:
    """Maneuver trajectories (N, K, T_f, 2), logits and probabilities (N, K), the most probable maneuver's
    trajectory, NMaP and the probability-weighted entropy H (N, T_f).

    Maneuver k's trajectory: the decoders read the graph feature with the one-hot code of k appended at
    every history step (N, T_h, C + K); positions = cumulative sum of their mean per-step displacements.
    """
    model = load(run / "baselines" / "mu" / "best.pt", MUPredictor(MCFG))
    sd = {k: v.double() for k, v in model.state_dict().items()}
    feat = graph_feature(model, batch)
    N = len(feat)
    modes = []
    for k in range(K):
        code = torch.zeros(N, T_H, K, dtype=torch.float64)
        code[:, :, k] = 1.0
        disp = mean_decoders(sd, torch.cat([feat, code], -1), last_disp(batch)).numpy()
        modes.append(np.cumsum(disp, axis=1))
    modes = np.stack(modes, 1)
    hid = R.relu(R.linear(feat.reshape(N, -1), sd["classifier.1.weight"], sd["classifier.1.bias"]))
    logits = R.linear(hid, sd["classifier.3.weight"], sd["classifier.3.bias"]).numpy()
    prob = np.exp(logits - logits.max(1, keepdims=True))
    prob /= prob.sum(1, keepdims=True)
    best = prob.argmax(1)
    return {"modes": modes, "logits": logits, "prob": prob, "best": best, "pred": modes[np.arange(N), best],
            "nmap": -prob.max(1), "ent": R.entropy_ref(modes, prob)}


def true_future(batch: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Targets' heading at t0 (N,), true future relative to t0 (N, T_f, 2) and its mask (N, T_f)."""
    b, v = targets(batch)
    heading0 = batch["features"].numpy()[b, 2, -1, v]
    fut = batch["fut_xy"].numpy()[b, :, :, v].transpose(0, 2, 1) - batch["hist_xy"].numpy()[b, :, -1, v][:, None]
    return heading0, fut, batch["fut_mask"].numpy()[b, :, v] > 0


def ensemble_reference(run: Path, batch: dict) -> dict:
    paths = [run / "predictor" / "best.pt"] + [run / "baselines" / "ensemble" / f"member_{k}" / "best.pt"
                                                for k in range(1, MEMBERS)]
    pos = np.stack([predictor_positions(load(p, GripPredictor(GCFG)), batch) for p in paths], 1)
    return {"pos": pos, "pred": pos.mean(1), "ent": R.entropy_ref(pos)}


def ae_reference(run: Path, batch: dict) -> dict:
    pred_model = load(run / "predictor" / "best.pt", GripPredictor(GCFG))
    feat = graph_feature(pred_model, batch)
    dec = load(run / "baselines" / "ae" / "best.pt", HistoryDecoder(ACFG))
    sd = {k: v.double() for k, v in dec.state_dict().items()}
    o, _ = R.gru(feat, sd, "gru.", ACFG.layers, ACFG.hidden)
    recon = R.linear(o, sd["out.weight"], sd["out.bias"]).numpy()  # (N, T_h, 2)
    b, v = targets(batch)
    hist = batch["hist_xy"].numpy()[b, :, :, v].transpose(0, 2, 1)  # (N, T_h, 2)
    hist = hist - hist[:, -1:]
    obs = batch["features"].numpy()[b, 3, :, v] > 0.5  # (N, T_h)
    err = np.zeros(len(b))
    for n in range(len(b)):
        d = [math.hypot(*(recon[n, t] - hist[n, t])) for t in range(T_H) if obs[n, t]]
        err[n] = sum(d) / len(d)
    return {"recon": err, "obs": obs, "hist": hist, "pred": predictor_positions(pred_model, batch)}


def flat_idx(batch: dict) -> np.ndarray:
    b, v = targets(batch)
    return b * V + v


def close(a, b, tol=1e-4):
    np.testing.assert_allclose(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), rtol=tol, atol=tol)


# -- hand values -------------------------------------------------------------------------------------
def test_entropy_hand_values_with_cross_term():
    # samples (0, 0) and (0.2, 0.2): Sigma / sigma0^2 = [[1, 1], [1, 1]] -> det(I + .) = 2 * 2 - 1 = 3
    pos = torch.tensor([[[[0.0, 0.0]], [[0.2, 0.2]]]], dtype=torch.float64)  # (N=1, S=2, T=1, 2)
    assert U.gaussian_entropy(pos)[0, 0].item() == pytest.approx(0.5 * math.log(3.0), abs=1e-12)
    # anti-correlated: (0.2, 0) and (0, 0.2) -> [[1, -1], [-1, 1]]: det 3 as well (b enters squared)
    pos2 = torch.tensor([[[[0.2, 0.0]], [[0.0, 0.2]]]], dtype=torch.float64)
    assert U.gaussian_entropy(pos2)[0, 0].item() == pytest.approx(0.5 * math.log(3.0), abs=1e-12)
    # weights 3:1 on (0, 0), (0.2, 0.4): d = (0.05, 0.1), (-0.15, -0.3) -> Sigma = 0.1875 * [[0.04, 0.08], [0.08, 0.16]]
    # / 0.01 = [[0.75, 1.5], [1.5, 3]] -> det [[1.75, 1.5], [1.5, 4]] = 7 - 2.25 = 4.75
    pos3 = torch.tensor([[[[0.0, 0.0]], [[0.2, 0.4]]]], dtype=torch.float64)
    h = U.gaussian_entropy(pos3, torch.tensor([[3.0, 1.0]]))
    assert h[0, 0].item() == pytest.approx(0.5 * math.log(4.75), abs=1e-12)
    # the same by the loop reference, and on random samples with correlated spread
    assert R.entropy_ref(pos3.numpy(), np.array([[3.0, 1.0]]))[0, 0] == pytest.approx(0.5 * math.log(4.75))
    g = np.random.default_rng(0)
    base = g.normal(size=(4, 5, 3, 1))
    rnd = np.concatenate([base, 0.7 * base + 0.1 * g.normal(size=base.shape)], -1) * 0.3
    w = g.uniform(0.1, 2.0, size=(4, 5))
    close(U.gaussian_entropy(torch.from_numpy(rnd), torch.from_numpy(w)).numpy(), R.entropy_ref(rnd, w), 1e-10)
    close(U.gaussian_entropy(torch.from_numpy(rnd)).numpy(), R.entropy_ref(rnd), 1e-10)


# -- runners -----------------------------------------------------------------------------------------
def test_fixture_has_partly_observed_targets(tiny):
    _, _, batch = tiny
    b, v = targets(batch)
    hmask = batch["features"].numpy()[b, 3, :, v] > 0.5
    fmask = batch["fut_mask"].numpy()[b, :, v]
    assert (~hmask.all(1)).sum() >= 2 and (~fmask.all(1)).sum() >= 2 and hmask.all(1).sum() >= 2


def test_predictor_runner_trajectory(tiny):
    _, run, batch = tiny
    out = RN.predictor_runner(run, "cpu").fn(batch, "target")
    assert out["idx"].tolist() == flat_idx(batch).tolist()
    close(out["pred_rel"], predictor_positions(load(run / "predictor" / "best.pt", GripPredictor(GCFG)), batch))


def test_mu_runner_most_probable_maneuver_nmap_and_entropy(tiny):
    _, run, batch = tiny
    ref = mu_reference(run, batch)
    # non-vacuous: the least probable maneuver differs from the most probable one, and its trajectory too
    worst = ref["prob"].argmin(1)
    assert (worst != ref["best"]).all() and len(set(ref["best"].tolist())) > 1
    assert np.abs(ref["modes"][np.arange(len(worst)), worst] - ref["pred"]).max() > 0.05
    out = BMU.mu_runner(run, "cpu").fn(batch, "target")
    assert out["idx"].tolist() == flat_idx(batch).tolist()
    close(out["pred_rel"], ref["pred"])
    close(out["nmap"], ref["nmap"], 1e-6)
    assert (ref["nmap"] < -1 / K).all() and (ref["nmap"] > -1).all()
    close(out["ent"], ref["ent"])
    assert np.median(ref["ent"]) > 0.1  # the maneuvers spread: a zero-entropy fixture would pin nothing


def test_mu_model_forward_is_the_most_probable_maneuver(tiny):
    """MUPredictor.forward (used for checkpoint selection) decodes only the argmax maneuver: the same trajectory."""
    _, run, batch = tiny
    ref = mu_reference(run, batch)
    model = load(run / "baselines" / "mu" / "best.pt", MUPredictor(MCFG))
    adapter = GripAdapter(model, RADIUS, MAX_HOP).eval()
    with torch.no_grad():
        out = adapter.predict(batch, "target")
    close(out.pred_rel, ref["pred"])


def test_mu_labels_on_partly_observed_targets(tiny):
    _, _, batch = tiny
    heading0, fut, fmask = true_future(batch)
    want = R.maneuver_ref(heading0, fut, fmask)
    got = BMU.mu_true_maneuvers(batch, torch.as_tensor(flat_idx(batch)))
    assert got.tolist() == want.tolist()
    assert len(set(want.tolist())) >= 3 and (want >= 0).all()
    assert (~fmask.all(1)).sum() >= 2  # cut futures are labelled too
    assert MANEUVERS == ("straight", "left", "right", "uturn_or_stationary")


def test_mu_training_loss_is_true_maneuver_trajectory_plus_ce(tiny):
    """The training objective by hand: masked mean error of the TRUE maneuver's trajectory + CE on it."""
    _, run, batch = tiny
    ref = mu_reference(run, batch)
    heading0, fut, fmask = true_future(batch)
    lab = R.maneuver_ref(heading0, fut, fmask)
    # non-vacuous: for some agents the true maneuver is not the most probable one
    assert (lab != ref["best"]).any()
    errs, ces = [], []
    for n in range(len(lab)):
        for t in range(T_F):
            if fmask[n, t]:
                errs.append(math.hypot(*(ref["modes"][n, lab[n], t] - fut[n, t])))
        lg = ref["logits"][n]
        ces.append(math.log(sum(math.exp(x) for x in lg)) - lg[lab[n]])
    want = sum(errs) / len(errs) + MCFG.ce_weight * sum(ces) / len(ces)
    model = load(run / "baselines" / "mu" / "best.pt", MUPredictor(MCFG))  # eval: dropout off
    adapter = GripAdapter(model, RADIUS, MAX_HOP).eval()
    got = BMU._mu_batch_loss(adapter, batch)
    assert got.requires_grad
    assert got.item() == pytest.approx(want, rel=1e-4, abs=1e-4)


def test_mc_dropout_runner_is_mean_and_entropy_of_the_samples(tiny, monkeypatch):
    """The runner's S = 5 stochastic passes are captured; trajectory = their mean, score = their entropy."""
    _, run, batch = tiny
    calls = []
    real = F.load_predictor

    def spy_load(*a, **k):
        adapter, meta = real(*a, **k)
        model = adapter.model
        orig = model.decode_packed

        def spy(feat, last):
            out = orig(feat, last)
            calls.append({"feat": feat.clone(), "last": last.clone(), "out": out.clone(),
                          "drop": [(d.dropout.training, d.dropout.p) for d in model.decoders]})
            return out

        model.decode_packed = spy
        return adapter, meta

    monkeypatch.setattr(BMC, "load_predictor", spy_load)
    runner = BMC.mc_dropout_runner(run, "cpu")
    torch.manual_seed(0)
    out = runner.fn(batch, "target")
    assert len(calls) == 1
    c = calls[0]
    assert c["drop"] == [(True, 0.5)] * GCFG.n_decoders
    N = len(flat_idx(batch))
    assert c["out"].shape == (S_MC * N, T_F, 2)
    # the S passes are sample-major repeats of the targets' own graph feature and last displacement
    feat = graph_feature(load(run / "predictor" / "best.pt", GripPredictor(GCFG)), batch)
    close(c["feat"], feat.repeat(S_MC, 1, 1), 1e-5)
    close(c["last"][:, 0], last_disp(batch).repeat(S_MC, 1), 1e-6)
    samples = np.stack([np.cumsum(c["out"][s * N:(s + 1) * N].double().numpy(), axis=1) for s in range(S_MC)], 1)
    assert np.abs(samples[:, 0] - samples[:, 1]).max() > 0.05  # dropout active: the samples differ
    assert out["idx"].tolist() == flat_idx(batch).tolist()
    close(out["pred_rel"], samples.mean(1), 1e-5)
    ref_ent = R.entropy_ref(samples)
    close(out["ent"], ref_ent)
    # the spread is correlated across x and y for some agents: the cross term of Sigma matters
    d = samples - samples.mean(1, keepdims=True)
    cross = np.abs((d[..., 0] * d[..., 1]).mean(1)) / 0.01
    assert cross.max() > 0.1


def test_ensemble_runner_mean_and_entropy(tiny):
    _, run, batch = tiny
    ref = ensemble_reference(run, batch)
    assert np.abs(ref["pos"][:, 0] - ref["pred"]).max() > 0.05
    r = BEN.ensemble_runner(run, "cpu")
    assert r.params == MEMBERS * sum(p.numel() for p in GripPredictor(GCFG).parameters())
    out = r.fn(batch, "target")
    assert out["idx"].tolist() == flat_idx(batch).tolist()
    close(out["pred_rel"], ref["pred"])
    close(out["ent"], ref["ent"])


def test_ae_runner_reconstruction_error_over_observed_history(tiny):
    _, run, batch = tiny
    ref = ae_reference(run, batch)
    # at unobserved history steps the relative position is not 0, so the mask matters
    assert np.abs(ref["hist"][~ref["obs"]]).max() > 1.0
    out = BAE.ae_runner(run, "cpu").fn(batch, "target")
    assert out["idx"].tolist() == flat_idx(batch).tolist()
    close(out["pred_rel"], ref["pred"])
    close(out["recon"], ref["recon"], 1e-5)


# -- diagnose: the written tables -----------------------------------------------------------------------
def _per_agent(df: pl.DataFrame, col: str) -> np.ndarray:
    df = df.sort("sample_id", "slot", "step")
    return df[col].to_numpy().reshape(-1, T_F)


def _world(batch: dict, rel: np.ndarray) -> np.ndarray:
    b, v = targets(batch)
    origin = batch["origin"].numpy()[b][:, None]
    last = batch["hist_xy"].numpy()[b, :, -1, v][:, None]
    return origin + last + rel


def test_diagnose_mu_tables(tiny):
    data, run, batch = tiny
    ref = mu_reference(run, batch)
    B.diagnose(run, "mu", device="cpu", data_dir=data)
    p = pl.read_parquet(run / "predictions" / "mu__default.parquet").sort("sample_id", "slot", "step")
    b, v = targets(batch)
    assert p.select("sample_id", "slot").unique(maintain_order=True).rows() == list(zip(b.tolist(), v.tolist()))
    close(p.select("pred_x", "pred_y").to_numpy().reshape(-1, T_F, 2), _world(batch, ref["pred"]))
    nm = pl.read_parquet(run / "diagnostics" / "mu_nmap__default.parquet")
    for col in ("est", "score_ade", "score_fde"):
        close(_per_agent(nm, col), np.repeat(ref["nmap"][:, None], T_F, 1), 1e-6)
    en = pl.read_parquet(run / "diagnostics" / "mu_entropy__default.parquet")
    assert set(en["pred_method"]) == {"mu"}
    close(_per_agent(en, "est"), ref["ent"])
    close(_per_agent(en, "score_ade")[:, 0], ref["ent"].mean(1))  # APE
    close(_per_agent(en, "score_fde")[:, 0], ref["ent"][:, -1])  # FPE
    assert np.abs(ref["ent"].mean(1) - ref["ent"][:, -1]).max() > 1e-2  # APE and FPE distinguishable


def test_diagnose_ensemble_and_ae_tables(tiny):
    data, run, batch = tiny
    ref = ensemble_reference(run, batch)
    B.diagnose(run, "ensemble", device="cpu", data_dir=data)
    d = pl.read_parquet(run / "diagnostics" / "ensemble__default.parquet")
    close(_per_agent(d, "est"), ref["ent"])
    close(_per_agent(d, "score_ade")[:, 0], ref["ent"].mean(1))
    close(_per_agent(d, "score_fde")[:, 0], ref["ent"][:, -1])
    assert np.abs(ref["ent"].mean(1) - ref["ent"][:, -1]).max() > 1e-2
    p = pl.read_parquet(run / "predictions" / "ensemble__default.parquet").sort("sample_id", "slot", "step")
    close(p.select("pred_x", "pred_y").to_numpy().reshape(-1, T_F, 2), _world(batch, ref["pred"]))
    ra = ae_reference(run, batch)
    B.diagnose(run, "ae", device="cpu", data_dir=data)
    a = pl.read_parquet(run / "diagnostics" / "ae__default.parquet")
    assert set(a["pred_method"]) == {"predictor"}
    for col in ("est", "score_ade", "score_fde"):
        close(_per_agent(a, col), np.repeat(ra["recon"][:, None], T_F, 1), 1e-5)


def test_diagnose_mc_dropout_scores_are_ape_fpe(tiny):
    data, run, _ = tiny
    torch.manual_seed(0)
    B.diagnose(run, "mc_dropout", device="cpu", data_dir=data)
    d = pl.read_parquet(run / "diagnostics" / "mc_dropout__default.parquet")
    est = _per_agent(d, "est")
    assert est.min() > 0
    close(_per_agent(d, "score_ade")[:, 0], est.mean(1), 1e-12)
    close(_per_agent(d, "score_fde")[:, 0], est[:, -1], 1e-12)
