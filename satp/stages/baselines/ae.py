"""AE (Sec. IV-C): a history decoder on the frozen predictor's graph feature; reconstruction error as the score.

It diagnoses the plain predictor's trajectory: est_t = score_ade = score_fde = the mean
Euclidean reconstruction error of the observed history (m). Checkpoint: RUN_DIR/baselines/ae/.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from satp.contracts.layout import RunLayout
from satp.contracts.outputs import table_path
from satp.contracts.window_store import WindowStore
from satp.device import resolve
from satp.engine.batches import gather_batch, history_inputs, split_ids
from satp.engine.frozen import load_predictor
from satp.engine.runners import Runner
from satp.engine.skip import train_or_skip
from satp.engine.training import TrainConfig, fit, load_checkpoint, seed_everything
from satp.io import file_hash, git_commit, make_manifest
from satp.models.ae import AEConfig, HistoryDecoder, recon_error
from satp.models.base import GripAdapter
from satp.models.grip import count_parameters
from satp.stages.baselines.common import Baseline, Tables, TrainJob



def ae_runner(run_dir: str | Path, device: str = "auto") -> Runner:
    """AE: the predictor's trajectory plus the history reconstruction error of the decoder (m)."""
    dev = resolve(device)
    adapter, pmeta = load_predictor(run_dir, device)
    path = RunLayout(run_dir).baseline("ae") / "best.pt"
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
    res = fit(dec, _Rows(*tr), loss_fn, val_fn, out_dir, tcfg, metric="val_recon", meta=meta, desc="ae", quiet=quiet,
              val_rows=int(len(va[0])))
    total = count_parameters(adapter.model) + count_parameters(dec)
    return {"best": res["best"], "parameters": total, "decoder_parameters": count_parameters(dec),
            "epochs_run": res["epochs_run"]}


def train(job: TrainJob) -> dict:
    """Train the history decoder on the frozen stage-1 predictor's graph features (train split)."""
    ppath = job.layout.predictor_checkpoint()
    if job.predictor_hash is None:
        raise FileNotFoundError(f"{ppath}: the AE decodes the stage-1 predictor's feature; train it first")
    acfg = AEConfig(feature_dim=int(load_checkpoint(ppath)["meta"]["grip_config"]["channels"]))
    man = make_manifest("baseline-ae", {"windows": job.windows_hash, "predictor": job.predictor_hash},
                        {"ae": acfg.to_dict(), "train": job.tcfg.to_dict()})
    return train_or_skip(job.layout.baseline("ae"), man, job.force,
                         lambda folder: _train_ae(job.run_dir, job.store, folder, job.tcfg, job.device, job.quiet, acfg),
                         job.tcfg, lambda: [table_path(job.run_dir, "diagnostics", "ae", "default")])


def tables(r: dict, T: int) -> Tables:
    rc = r["recon"]
    return {"ae": (np.repeat(rc[:, None], T, 1), rc, rc, "predictor")}


def _checkpoints(layout: RunLayout) -> list[Path]:
    p = layout.baseline("ae") / "best.pt"
    return [p] if p.exists() else []


METHOD = Baseline("ae", train, ae_runner, tables, _checkpoints, diagnostics=("ae",), predictions=False,
                  uses_predictor=True)
