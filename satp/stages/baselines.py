"""The paper's baselines (Sec. IV-C): MU (NMaP, APE/FPE), MC dropout, deep ensemble, AE.

Every baseline is a *runner*: ``runner.fn(batch, slots)`` maps a windows batch
(:func:`satp.engine.batches.gather_batch`) to the packed outputs of the slots it
decodes (``"target"`` or ``"present"``): ``pred_rel`` (N, T_f, 2) positions
relative to the last observed position (m), ``idx`` (N,) flat slot b * V + v,
and the method's diagnostic(s). :func:`diagnose` runs a runner over the
windows and writes the ``predictions`` / ``diagnostics`` tables;
:mod:`satp.eval.bench` times the same runners on single frames.

Diagnostics (higher = larger expected error):

* ``mu_nmap``: NMaP = -max_k softmax(logits)_k over the K = 4 semantic
  maneuvers (:mod:`satp.models.mu`), one score per agent in [-1, -1/K];
  est_t = NMaP at every step, score_ade = score_fde = NMaP.
* ``mu_entropy``, ``mc_dropout``, ``ensemble``: predictive entropy of the
  (weighted) sample positions at each step (:func:`gaussian_entropy`):
  est_t = H_t, score_ade = APE = mean_t H_t, score_fde = FPE = H_{T_f}.
* ``ae``: reconstruction error of the history (mean Euclidean, m) as
  score_ade = score_fde = est_t.

Trajectories: ``mu`` = the most probable maneuver's (``mu_entropy``
weights the K maneuvers' trajectories by their probabilities); ``mc_dropout`` and
``ensemble`` = the average of the 5 samples / members; ``ae`` diagnoses the
plain predictor's trajectory.

Checkpoints: ``RUN_DIR/baselines/mu/``, ``baselines/mc_dropout/`` (config
only: it is the stage-1 predictor, trained with dropout 0.5 in its decoders),
``baselines/ensemble/member_<k>/``, ``baselines/ae/``, each with best.pt,
last.pt, train_log.jsonl and manifest.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import torch
from torch import nn
from torch.utils.data import Dataset

from satp.console import progress, say
from satp.device import resolve
from satp.io import file_hash, git_commit, make_manifest, manifest_matches, read_json, write_json
from satp.models.ae import AEConfig, HistoryDecoder, recon_error
from satp.models.base import GripAdapter, PredictorOutput
from satp.models.grip import GripConfig, GripPredictor, count_parameters
from satp.models.mu import MUConfig, MUPredictor, maneuver_labels, mu_loss
from satp.contracts.outputs import AGENT_COLUMNS, table_path, write_diagnostics, write_predictions
from satp.stages.predictor import predictor_outputs
from satp.contracts.paths import run_data_dir
from satp.engine.batches import agent_rows, batch_loss, data_hash, evaluate, gather_batch, rel_targets, split_ids, to_world, windows_path, history_inputs
from satp.engine.frozen import grip_config_for, load_grip_checkpoint, load_predictor
from satp.engine.training import (IndexDataset, TrainConfig, begin_staging, checkpoint_stale, commit_staging, fit,
                            load_checkpoint, seed_everything)
from satp.contracts.window_store import WindowStore

TRAINABLE = ("mu", "mc_dropout", "ensemble", "ae")  # "mc-dropout" is accepted too
DIAG_METHODS = ("mu", "mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae")
SIGMA0 = 0.1  # m, entropy floor of gaussian_entropy
N_SAMPLES = 5
DROPOUT_RATE = 0.5


def _canon(name: str) -> str:
    return name.replace("-", "_")


def _dir(run_dir: str | Path, name: str) -> Path:
    return Path(run_dir) / "baselines" / _canon(name)


# -- predictive entropy --------------------------------------------------------------------
def gaussian_entropy(pos: torch.Tensor, weights: torch.Tensor | None = None, sigma0: float = SIGMA0) -> torch.Tensor:
    """Per-step predictive entropy of S sample trajectories (nats).

    At each step t a 2-D Gaussian is fitted to the S (weighted) positions:
    mean mu_t = sum_s w_s p_st, covariance Sigma_t = sum_s w_s (p_st - mu_t)(p_st - mu_t)^T
    (weights sum to 1; uniform when ``weights`` is None). The entropy used is

        H_t = 0.5 * log det(I + Sigma_t / sigma0^2),

    the entropy of N(mu_t, Sigma_t + sigma0^2 I) minus that of N(0, sigma0^2 I)
    (sigma0 = 0.1 m): 0 when all samples coincide, growing with their spread.
    APE = mean_t H_t, FPE = H_{T_f}.

    Args:
        pos: (N, S, T, 2) positions (m).
        weights: (N, S) non-negative, or None.

    Returns: (N, T) float64.
    """
    p = pos.double()
    N, S = p.shape[:2]
    w = (torch.full((N, S), 1.0 / S, dtype=p.dtype, device=p.device) if weights is None
         else weights.double() / weights.double().sum(1, keepdim=True))
    w = w[:, :, None, None]
    mu = (w * p).sum(1, keepdim=True)
    d = p - mu
    a = (w[..., 0] * d[..., 0] ** 2).sum(1) / sigma0**2
    c = (w[..., 0] * d[..., 1] ** 2).sum(1) / sigma0**2
    b = (w[..., 0] * d[..., 0] * d[..., 1]).sum(1) / sigma0**2
    det = (1 + a) * (1 + c) - b**2
    return 0.5 * torch.log(det.clamp(min=1.0))


def nmap(logits: torch.Tensor) -> torch.Tensor:
    """(N, K) logits -> (N,) negative maximum softmax probability, in [-1, -1/K]."""
    return -torch.softmax(logits.double(), dim=1).max(1).values


# -- runners -------------------------------------------------------------------------------
@dataclass
class Runner:
    """A method's inference: ``fn(batch, slots) -> dict`` (see the module docstring); ``params`` in total."""

    method: str
    params: int
    fn: Callable[[dict, str], dict]
    checkpoints: dict


def _slots(batch: dict, slots: str, dev: torch.device) -> torch.Tensor:
    return batch[slots].to(dev).bool()


def _idx(mask: torch.Tensor) -> torch.Tensor:
    return mask.reshape(-1).nonzero(as_tuple=False).squeeze(1)


def predictor_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """The plain stage-1 predictor (trajectories only)."""
    adapter, meta = load_predictor(run_dir, device)

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            out = adapter.predict(batch, slots)
            return {"pred_rel": out.pred_rel, "idx": out.idx}

    return Runner("predictor", count_parameters(adapter.model), fn, {"predictor": meta["checkpoint_hash"]})


def set_mc_dropout(model: nn.Module, rate: float) -> list[nn.Dropout]:
    """Eval mode (BatchNorm frozen); every Dropout trained with p > 0 goes to train mode at ``rate``.

    Dropouts trained with p = 0 (GripConfig.graph_dropout = 0: the graph blocks) stay off. Returns the active ones.
    """
    model.eval()
    drops = [m for m in model.modules() if isinstance(m, nn.Dropout) and m.p > 0]
    for m in drops:
        m.p = float(rate)
        m.train()
    return drops


def mc_dropout_runner(run_dir: str | Path, device: str = "auto", samples: int = N_SAMPLES,
                      rate: float = DROPOUT_RATE) -> Runner:
    """MC dropout on the stage-1 predictor: ``samples`` stochastic passes batched into one forward.

    When the encoder has no active dropout (graph_dropout = 0, the default) it is
    deterministic, so it runs once and only the decoders see the S-fold
    repeated batch (identical to S full passes); otherwise the whole input is
    repeated S times.
    """
    adapter, meta = load_predictor(run_dir, device)
    model: GripPredictor = adapter.model
    active = set_mc_dropout(model, rate)
    enc_drop = rate > 0 and any(m in active for m in model.blocks.modules())
    T = model.cfg.future

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapter.inputs(batch)
            want = _slots(batch, slots, x.device)
            idx = _idx(want)
            N = len(idx)
            if enc_drop:
                disp, _, _ = model(x.repeat(samples, 1, 1, 1), A.repeat(samples, 1, 1, 1), want.repeat(samples, 1))
            else:
                g = model.encode(x, A)
                feat = model.pack(g, idx).repeat(samples, 1, 1)
                last = model.pack(x[:, :2, -1:, :], idx).repeat(samples, 1, 1)
                disp = model.decode_packed(feat, last)
            pos = disp.view(samples, N, T, 2).cumsum(2).transpose(0, 1)  # (N, S, T, 2)
            return {"pred_rel": pos.mean(1), "idx": idx, "ent": gaussian_entropy(pos)}

    ck = {"predictor": meta["checkpoint_hash"]}
    return Runner("mc_dropout", count_parameters(model), fn, ck)


def mu_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """MU: the most probable maneuver's trajectory, NMaP and the probability-weighted entropy of the K maneuvers'
    trajectories (all K decoded in one pass, :meth:`MUPredictor.forward_modes`)."""
    dev = resolve(device)
    adapter, meta = load_grip_checkpoint(_dir(run_dir, "mu") / "best.pt", dev, MUPredictor)
    model: MUPredictor = adapter.model

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapter.inputs(batch)
            disp, logits, _, idx = model.forward_modes(x, A, _slots(batch, slots, x.device))
            pos = disp.cumsum(2)  # (N, K, T, 2)
            prob = torch.softmax(logits, 1)
            best = prob.argmax(1)
            return {"pred_rel": pos[torch.arange(len(best), device=pos.device), best], "idx": idx,
                    "nmap": -prob.max(1).values.double(), "ent": gaussian_entropy(pos, prob)}

    return Runner("mu", count_parameters(model), fn, {"mu": meta["checkpoint_hash"]})


def ensemble_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """Deep ensemble: every member's forward pass in sequence (torch.vmap has no GRU batching rule).

    The fixed graph is built once and shared; the average trajectory and the
    entropy across members are returned.
    """
    dev = resolve(device)
    paths = sorted(_dir(run_dir, "ensemble").glob("member_*/best.pt"), key=lambda p: int(p.parent.name[7:]))
    if not paths:
        raise FileNotFoundError(f"{_dir(run_dir, 'ensemble')}: no members; run `satp train baseline ensemble`")
    loaded = [load_grip_checkpoint(p, dev) for p in paths]
    adapters = [a for a, _ in loaded]

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            x, A, _ = adapters[0].inputs(batch)
            want = _slots(batch, slots, x.device)
            outs = [a.model(x, A, want) for a in adapters]
            pos = torch.stack([o[0] for o in outs], 1).cumsum(2)  # (N, S, T, 2)
            return {"pred_rel": pos.mean(1), "idx": outs[0][2], "ent": gaussian_entropy(pos)}

    params = sum(count_parameters(a.model) for a in adapters)
    return Runner("ensemble", params, fn, {p.parent.name: m["checkpoint_hash"] for p, (_, m) in zip(paths, loaded)})


def ae_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """AE: the predictor's trajectory plus the history reconstruction error of the decoder (m)."""
    dev = resolve(device)
    adapter, pmeta = load_predictor(run_dir, device)
    path = _dir(run_dir, "ae") / "best.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing; run `satp train baseline ae DATA_DIR --run {run_dir}`")
    ck = load_checkpoint(path, map_location=dev)
    dec = HistoryDecoder(AEConfig(**ck["meta"]["ae_config"]))
    dec.load_state_dict(ck["model"])
    dec.to(dev).eval()

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            out = adapter.predict(batch, slots)
            hist, mask = history_inputs(batch, out.idx)
            return {"pred_rel": out.pred_rel, "idx": out.idx, "recon": recon_error(dec(out.feature), hist, mask)}

    params = count_parameters(adapter.model) + count_parameters(dec)
    return Runner("ae", params, fn, {"predictor": pmeta["checkpoint_hash"], "ae": file_hash(path)})


def sa_runner(run_dir: str | Path, variant: str, device: str = "auto") -> Runner:
    """Predictor + self-awareness module (satp.engine.frozen.load_sa) on the predictor's feature and trajectory."""
    from satp.stages.sa import predict_with_sa
    from satp.engine.frozen import load_sa

    adapter, pmeta = load_predictor(run_dir, device)
    loaded = load_sa(run_dir, variant, device)
    module = loaded[0] if isinstance(loaded, tuple) else loaded
    module.eval()

    def fn(batch: dict, slots: str = "target") -> dict:
        with torch.no_grad():
            out, est = predict_with_sa(adapter, module, batch, slots)
            return {"pred_rel": out.pred_rel, "idx": out.idx, "est": est}

    params = count_parameters(adapter.model) + count_parameters(module)
    return Runner("sa", params, fn, {"predictor": pmeta["checkpoint_hash"]})


RUNNERS = {"predictor": predictor_runner, "mu": mu_runner, "mc_dropout": mc_dropout_runner,
           "ensemble": ensemble_runner, "ae": ae_runner}


def available_methods(run_dir: str | Path) -> list[str]:
    """Methods with what they need in RUN_DIR (predictor first; sa variants as ``sa:<variant>``)."""
    run = Path(run_dir)
    out = ["predictor"] if (run / "predictor" / "best.pt").exists() else []
    out += [f"sa:{p.parent.name}" for p in sorted((run / "sa").glob("*/best.pt")) if not p.parent.name.startswith(".")]
    if (_dir(run, "mu") / "best.pt").exists():
        out.append("mu")
    if out and out[0] == "predictor" and (_dir(run, "mc_dropout") / "config.json").exists():
        out.append("mc_dropout")
    if list(_dir(run, "ensemble").glob("member_*/best.pt")):
        out.append("ensemble")
    if (_dir(run, "ae") / "best.pt").exists():
        out.append("ae")
    return out


def load_runner(run_dir: str | Path, method: str, device: str = "auto") -> Runner:
    """A runner by name: predictor, mu, mc_dropout, ensemble, ae or sa:<variant>."""
    if method.startswith("sa:"):  # variant names keep their dashes
        return sa_runner(run_dir, method[3:], device)
    m = _canon(method)
    if m not in RUNNERS:
        raise ValueError(f"unknown method {method!r}; expected one of {sorted(RUNNERS)} or sa:<variant>")
    return RUNNERS[m](run_dir, device)


# -- training ------------------------------------------------------------------------------
def _budget(run_dir: Path, epochs, batch_size, lr, seed, patience=None) -> TrainConfig:
    """The stage-1 predictor's training budget (epoch cap, batch, lr, schedule, early stopping) unless overridden."""
    base = TrainConfig()
    p = run_dir / "predictor" / "best.pt"
    if p.exists():
        tc = load_checkpoint(p).get("train_config") or {}
        base = TrainConfig(**{k: v for k, v in tc.items() if k in TrainConfig.__dataclass_fields__})
    d = base.to_dict()
    d.update({k: v for k, v in dict(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                                    patience=patience).items() if v is not None})
    return TrainConfig(**d)


def _predictor_grip(run_dir: Path, wmeta: dict) -> GripConfig:
    p = run_dir / "predictor" / "best.pt"
    cfg = GripConfig(**load_checkpoint(p)["meta"]["grip_config"]) if p.exists() else None
    return grip_config_for(wmeta, cfg)


def _fit_adapter(adapter: GripAdapter, store: WindowStore, out_dir: Path, tcfg: TrainConfig, loss: Callable,
                 meta: dict, desc: str, quiet: bool) -> dict:
    train_ids, val_ids = split_ids(store, "train"), split_ids(store, "val")

    def loss_fn(_model, ids):
        return loss(adapter, gather_batch(store, ids))

    def val_fn(_model):
        r = evaluate(adapter, store, val_ids, batch_size=max(64, tcfg.batch_size))
        return {"val_ade": r["ade"], "val_fde": r["fde"]}

    return fit(adapter.model, IndexDataset(train_ids), loss_fn, val_fn, out_dir, tcfg, metric="val_ade",
               meta=meta, desc=desc, quiet=quiet)


def mu_true_maneuvers(batch: dict, idx: torch.Tensor) -> torch.Tensor:
    """(N,) true maneuver of the packed slots ``idx`` from the ground-truth future (:func:`maneuver_labels`):
    heading at t0 = features channel 2, future positions relative to t0 and fut_mask."""
    gt, mask = rel_targets(batch, idx)
    heading0 = agent_rows(batch["features"][:, 2, -1].to(idx.device), idx)
    return maneuver_labels(heading0, gt, mask)


def _mu_batch_loss(adapter: GripAdapter, batch: dict) -> torch.Tensor:
    """Trajectory loss of the true maneuver's trajectory + CE on the true maneuver (:func:`mu_loss`)."""
    x, A, _ = adapter.inputs(batch)
    model: MUPredictor = adapter.model
    feat, last, idx = model.encode_packed(x, A, batch["target"].to(x.device).bool())
    gt, mask = rel_targets(batch, idx)
    labels = mu_true_maneuvers(batch, idx)
    disp = model.decode_maneuver(feat, last, labels.clamp(min=0))  # NO_LABEL rows: decoded, skipped by the loss
    return mu_loss(disp, model.classifier(feat), labels, gt.float(), mask, model.mu_cfg.ce_weight)


def _train_grip_like(kind: str, model: nn.Module, store: WindowStore, out_dir: Path, tcfg: TrainConfig,
                     extra_meta: dict, loss: Callable, dev: torch.device, quiet: bool) -> dict:
    wm = store.meta
    radius, max_hop = float(wm["neighbor_radius"]), int(wm["max_hop"])
    meta = {"kind": kind, "grip_config": model.cfg.to_dict(), "train_config": tcfg.to_dict(), "radius": radius,
            "max_hop": max_hop, "data_hash": data_hash(store.path), "git_commit": git_commit(), **extra_meta}
    adapter = GripAdapter(model, radius, max_hop).to(dev)
    res = _fit_adapter(adapter, store, out_dir, tcfg, loss, meta, kind, quiet)
    return {"best": res["best"], "parameters": count_parameters(model), "epochs_run": res["epochs_run"]}


def _manifested(out_dir: Path, manifest: dict, force: bool, work: Callable[[Path], dict],
                tcfg: TrainConfig | None = None, stale_outputs: Callable[[], list] = list) -> dict:
    """Run ``work(folder)`` unless out_dir/manifest.json matches; record its result in the manifest.

    ``work`` trains into the hidden sibling ``.<name>.new/`` (resumed after a kill when it was
    started for the same manifest key and ``tcfg``), which replaces ``out_dir`` only when done,
    removing the old model's ``stale_outputs()`` (its predictions / diagnostics) in the same step.
    """
    if not force and manifest_matches(out_dir / "manifest.json", manifest):
        return {**read_json(out_dir / "manifest.json").get("result", {}), "skipped": True}

    def stale(d: Path) -> bool:
        pending = d / "pending.json"
        if pending.exists() and read_json(pending).get("key") != manifest["key"]:
            return True
        return tcfg is not None and checkpoint_stale(d, tcfg, {}, ())

    stage = begin_staging(out_dir, force, stale)
    write_json(stage / "pending.json", {"key": manifest["key"]})
    result = work(stage)
    write_json(stage / "manifest.json", {**manifest, "result": result})
    (stage / "pending.json").unlink()
    commit_staging(stage, out_dir, stale_outputs())
    return {**result, "skipped": False}


def _ae_arrays(adapter: GripAdapter, store: WindowStore, split: str, batch_size: int = 256):
    """Frozen-predictor graph features (M, T_h, 64), history (M, T_h, 2) and mask (M, T_h) of a split's targets."""
    ids = split_ids(store, split)
    feats, hists, masks = [], [], []
    with torch.no_grad():
        for s in range(0, len(ids), batch_size):
            batch = gather_batch(store, ids[s:s + batch_size])
            out = adapter.predict(batch, "target")
            h, m = history_inputs(batch, out.idx)
            feats.append(out.feature.cpu())
            hists.append(h.cpu())
            masks.append(m.cpu())
    return torch.cat(feats), torch.cat(hists), torch.cat(masks)


class _Rows(Dataset):
    def __init__(self, *tensors: torch.Tensor):
        self.t = tensors

    def __len__(self) -> int:
        return len(self.t[0])

    def __getitem__(self, i: int):
        return tuple(t[i] for t in self.t)


def _train_ae(run_dir: Path, store: WindowStore, out_dir: Path, tcfg: TrainConfig, dev: torch.device,
              quiet: bool, cfg: AEConfig) -> dict:
    """Train the history decoder on the frozen predictor's graph features of the train split."""
    adapter, pmeta = load_predictor(run_dir, str(dev))
    if cfg.feature_dim != adapter.model.feature_dim:
        raise ValueError(f"AE feature_dim {cfg.feature_dim} != the predictor's graph feature {adapter.model.feature_dim}")
    tr = _ae_arrays(adapter, store, "train")
    va = [t.to(dev) for t in _ae_arrays(adapter, store, "val")]
    seed_everything(tcfg.seed)
    dec = HistoryDecoder(cfg).to(dev)

    def loss_fn(model, b):
        f, h, m = (t.to(dev) for t in b)
        return recon_error(model(f), h, m).mean()

    def val_fn(model):
        return {"val_recon": float(recon_error(model(va[0]), va[1], va[2]).mean())}

    meta = {"kind": "ae", "ae_config": cfg.to_dict(), "train_config": tcfg.to_dict(),
            "predictor_hash": pmeta["checkpoint_hash"], "git_commit": git_commit()}
    res = fit(dec, _Rows(*tr), loss_fn, val_fn, out_dir, tcfg, metric="val_recon", meta=meta, desc="ae", quiet=quiet)
    total = count_parameters(adapter.model) + count_parameters(dec)
    return {"best": res["best"], "parameters": total, "decoder_parameters": count_parameters(dec),
            "epochs_run": res["epochs_run"]}


def train_baseline(
    name: str,
    data_dir: str | Path,
    run_dir: str | Path,
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    seed: int = 0,
    device: str = "auto",
    members: int = N_SAMPLES,
    patience: int | None = None,
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Train baseline ``name`` (mu, mc_dropout, ensemble, ae; ``mc-dropout`` is an alias) into RUN_DIR/baselines/<name>/.

    The training budget (epochs, batch size, lr, StepLR) defaults to the stage-1
    predictor's; ``mc_dropout`` trains nothing (it is the stage-1 predictor,
    trained with dropout 0.5 in its decoders) and records its config;
    ``ensemble`` trains ``members`` GripPredictors with seeds 1000 (k + 1) + seed
    (initialisation and shuffle), none of them the stage-1 predictor; ``mu``
    trains the maneuver-based MU (:mod:`satp.models.mu`: K = 4 fixed semantic
    maneuver classes labelled from the true future, so there is no number of
    modes to choose); ``ae`` needs the stage-1 predictor (frozen).

    Returns {"name", "parameters" (total, predictor included), "skipped", ...}; prints the parameter count.
    """
    n = _canon(name)
    if n not in {_canon(t) for t in TRAINABLE}:
        raise ValueError(f"unknown baseline {name!r}; expected one of {TRAINABLE}")
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    store = WindowStore(windows_path(data_dir))
    dev = resolve(device)
    tcfg = _budget(run_dir, epochs, batch_size, lr, seed, patience)
    out = _dir(run_dir, n)
    out.mkdir(parents=True, exist_ok=True)
    dh = data_hash(store.path)
    ppath = run_dir / "predictor" / "best.pt"
    phash = file_hash(ppath) if ppath.exists() else None
    if n == "mc_dropout":
        if phash is None:
            raise FileNotFoundError(f"{ppath}: mc_dropout uses the stage-1 predictor; train it first")
        gcfg = load_checkpoint(ppath)["meta"]["grip_config"]
        if gcfg["dropout"] <= 0 and gcfg.get("graph_dropout", 0) <= 0:
            raise ValueError(f"{ppath}: predictor trained without dropout (GripConfig.dropout = 0)")
        res = {"parameters": count_parameters(GripPredictor(GripConfig(**gcfg))), "samples": N_SAMPLES,
               "rate": DROPOUT_RATE, "predictor_hash": phash, "trained_dropout": gcfg["dropout"]}
        write_json(out / "config.json", res)
        result = {**res, "skipped": False}
    elif n == "mu":
        gcfg = _predictor_grip(run_dir, store.meta)
        mcfg = MUConfig(grip=gcfg, history=int(store.meta["history"]))
        man = make_manifest("baseline-mu", {"windows": dh}, {"mu": mcfg.to_dict(), "train": tcfg.to_dict()})

        def work(folder):
            seed_everything(tcfg.seed)
            return _train_grip_like("mu", MUPredictor(mcfg), store, folder, tcfg, {"mu_config": mcfg.to_dict()},
                                    _mu_batch_loss, dev, quiet)

        result = _manifested(out, man, force, work, tcfg, lambda: predictor_outputs(run_dir, "mu"))
    elif n == "ensemble":
        gcfg = _predictor_grip(run_dir, store.meta)
        for stale in out.glob("member_*"):
            if int(stale.name[7:]) >= members:
                raise ValueError(f"{stale}: ensemble has more members than --members {members}; remove it")
        result = {"members": []}
        for k in range(members):
            kcfg = TrainConfig(**{**tcfg.to_dict(), "seed": 1000 * (k + 1) + seed})
            mdir = out / f"member_{k}"
            man = make_manifest("baseline-ensemble", {"windows": dh}, {"grip": gcfg.to_dict(), "train": kcfg.to_dict()})

            def work(folder, kcfg=kcfg):
                seed_everything(kcfg.seed)
                return _train_grip_like("ensemble", GripPredictor(gcfg), store, folder, kcfg,
                                        {"member_seed": kcfg.seed}, batch_loss, dev, quiet)

            result["members"].append(_manifested(mdir, man, force, work, kcfg,
                                                 lambda: predictor_outputs(run_dir, "ensemble")))
        result["parameters"] = sum(m["parameters"] for m in result["members"])
        result["skipped"] = all(m["skipped"] for m in result["members"])
    else:  # ae
        if phash is None:
            raise FileNotFoundError(f"{ppath}: the AE decodes the stage-1 predictor's feature; train it first")
        acfg = AEConfig(feature_dim=int(load_checkpoint(ppath)["meta"]["grip_config"]["channels"]))
        man = make_manifest("baseline-ae", {"windows": dh, "predictor": phash},
                            {"ae": acfg.to_dict(), "train": tcfg.to_dict()})
        result = _manifested(out, man, force, lambda folder: _train_ae(run_dir, store, folder, tcfg, dev, quiet, acfg),
                             tcfg, lambda: [table_path(run_dir, "diagnostics", "ae", "default")])
    say(f"[baseline {n}] total parameters: {result['parameters']:,}")
    return {"name": n, **result}


# -- diagnose ------------------------------------------------------------------------------
def _collect(runner: Runner, store: WindowStore, ids: np.ndarray, batch_size: int) -> dict[str, np.ndarray]:
    """Run a runner over the target agents of samples ``ids``; concatenated numpy outputs in (sample, slot) order."""
    parts: dict[str, list] = {}
    for s in progress(range(0, len(ids), batch_size), desc=f"diagnose {runner.method}", leave=False):
        batch = gather_batch(store, ids[s:s + batch_size])
        out = runner.fn(batch, "target")
        idx = out["idx"].cpu()
        V = batch["present"].shape[1]
        pw, gw = to_world(batch, PredictorOutput(out["pred_rel"].cpu(), out["pred_rel"], idx))
        rec = {"sample_id": batch["sample_id"].numpy()[(idx // V).numpy()], "slot": (idx % V).numpy(),
               "pred_world": pw, "gt_world": gw}
        rec.update({k: v.detach().cpu().double().numpy() for k, v in out.items() if k not in ("pred_rel", "idx")})
        for k, v in rec.items():
            parts.setdefault(k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}


def _agents(store: WindowStore, sample_id: np.ndarray, slot: np.ndarray) -> pl.DataFrame:
    keys = pl.DataFrame({"sample_id": sample_id.astype(np.int64), "slot": slot.astype(np.int16)}).with_row_index("__k")
    idx = store.index.select(AGENT_COLUMNS).with_columns(pl.col("slot").cast(pl.Int16))
    out = keys.join(idx, on=["sample_id", "slot"], how="left").sort("__k")
    if out.height != keys.height or out["track_id"].null_count():
        raise ValueError(f"{store.path / 'index.parquet'}: {out['track_id'].null_count()} target agents missing")
    return out.select(AGENT_COLUMNS)


def diagnose(run_dir: str | Path, method: str, device: str = "auto", splits: tuple[str, ...] | None = None,
             batch_size: int = 64, data_dir: str | Path | None = None,
             out_dir: str | Path | None = None) -> dict[str, str]:
    """Write a baseline's predictions and diagnostics tables for the target agents of ``splits`` (all by default).

    ``method``: mu (also mu_nmap / mu_entropy: writes predictions ``mu`` and both
    diagnostics), mc_dropout, ensemble or ae (see the module docstring).
    ``data_dir``: whose windows (default: RUN_DIR/run.json's); ``out_dir``: the run
    folder the tables go to (default ``run_dir``; the checkpoints are always read from ``run_dir``).
    Returns {table name: path}.
    """
    m = _canon(method)
    if m not in DIAG_METHODS:
        raise ValueError(f"unknown diagnostic method {method!r}; expected one of {DIAG_METHODS}")
    run_dir = Path(run_dir)
    base = "mu" if m.startswith("mu") else m
    runner = load_runner(run_dir, base, device)
    store = WindowStore(windows_path(data_dir or run_data_dir(run_dir)))
    ids = np.concatenate([store.sample_ids(s) for s in splits]) if splits else store.sample_ids()
    ids = np.sort(ids)
    r = _collect(runner, store, ids, batch_size)
    index = _agents(store, r["sample_id"], r["slot"])
    T = r["pred_world"].shape[1]
    dest = Path(out_dir) if out_dir is not None else run_dir
    meta = {"method": base, "checkpoints": runner.checkpoints, "data_hash": data_hash(store.path),
            "parameters": runner.params, "git_commit": git_commit(), "splits": list(splits or [])}
    if base != "ae":
        meta_p = {**meta, "sigma0_m": SIGMA0}
        out = {f"predictions/{base}": str(write_predictions(dest, base, "default", index, r["pred_world"],
                                                             r["gt_world"], meta_p))}
    else:
        out = {}
    if base == "mu":
        nm = r["nmap"]
        out["diagnostics/mu_nmap"] = str(write_diagnostics(dest, "mu_nmap", "default", "mu", "default", index,
                                                           np.repeat(nm[:, None], T, 1), nm, nm, meta))
        ent = r["ent"]
        out["diagnostics/mu_entropy"] = str(write_diagnostics(dest, "mu_entropy", "default", "mu", "default", index,
                                                              ent, ent.mean(1), ent[:, -1], meta))
    elif base in ("mc_dropout", "ensemble"):
        ent = r["ent"]
        out[f"diagnostics/{base}"] = str(write_diagnostics(dest, base, "default", base, "default", index,
                                                           ent, ent.mean(1), ent[:, -1], meta))
    else:
        rc = r["recon"]
        out["diagnostics/ae"] = str(write_diagnostics(dest, "ae", "default", "predictor", "default", index,
                                                      np.repeat(rc[:, None], T, 1), rc, rc, meta))
    say(f"[diagnose {base}] {len(index)} agents, parameters {runner.params:,}")
    return out
