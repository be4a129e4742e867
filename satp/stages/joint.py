"""Single-stage training (Table IV): predictor and self-awareness module trained together.

The joint model is a stage-1 trainer: ``JointModel`` holds a GripAdapter and an SAModule and
is trained on the windows with loss = trajectory loss + lambda * SA loss. Its predictor half
is loaded by :func:`satp.engine.frozen.load_joint_adapter`, its SA half by ``load_sa`` of the
``-joint`` variant; both write their tables like the two-stage ones.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import nn

from satp.contracts.cache_store import CacheStore
from satp.contracts.layout import RunLayout
from satp.contracts.methods import DEFAULT_VARIANT, variant_name, with_seed
from satp.contracts.outputs import outputs_of, table_path
from satp.contracts.paths import write_run_json
from satp.contracts.window_store import WindowStore
from satp.device import resolve
from satp.engine.batches import data_hash, gather_batch, masked_errors, split_ids, windows_path
from satp.engine.frozen import build_adapter, grip_config_for, load_sa
from satp.engine.training import (IndexDataset, TrainConfig, begin_staging, checkpoint_stale, commit_staging, fit,
                                  load_checkpoint, resolve_min_steps, seed_everything)
from satp.io import file_hash, git_commit, make_manifest, manifest_matches, read_json, write_json
from satp.models.sa import SAConfig, SAModule, count_parameters, sa_loss
from satp.stages.cache import cache_predictor
from satp.stages.sa import NORM_ROWS, _prov, _write_diag, cache_hash



NORM_SAMPLES = 2_000  # joint: window samples whose target agents refit the buffers before each epoch


class JointModel(nn.Module):
    """The GRIP++ adapter and an SA module trained together (Eq. 4)."""

    def __init__(self, adapter: nn.Module, sa: SAModule):
        super().__init__()
        self.adapter = adapter
        self.sa = sa

    def losses(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (L_tp: mean Euclidean error of the targets (m), L_sa: Eq. 2 against the detached live error)."""

        out = self.adapter.predict(batch, "target")
        err, mask = masked_errors(out, batch)
        m = mask.to(err.dtype)
        l_tp = (err * m).sum() / m.sum().clamp(min=1.0)
        est = self.sa(out.feature, out.pred_rel)
        return l_tp, sa_loss(est, err.detach()[..., None], mask)


def train_joint(
    data_dir: str | Path,
    run_dir: str | Path,
    lam: float = 0.1,
    epochs: int = 10,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "auto",
    step_size: int = 10,
    gamma: float = 0.5,
    grip_config=None,
    sa_config: SAConfig | None = None,
    patience: int | None = None,
    min_steps: int | str | None = None,
    name_seed: bool = False,
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Single-stage training (Table IV): GRIP++ + SA module with L = L_tp + lam * L_sa (Eq. 4).

    The SA label is the live predictor's per-step error, detached; L_sa's gradient does reach
    the predictor through its feature and trajectory (that is what the paper compares). The
    SA module's input normalisation is the two-stage module's, fitted the same way
    (:meth:`SAModule.fit_normalisation` on the predictor's features, predictions and errors of
    training rows: up to :data:`NORM_ROWS` agents), refitted before every epoch because the
    predictor changes while it trains; the checkpoints hold the buffers of their epoch. So
    Table IV compares the training processes and nothing else.
    Best checkpoint: lowest val L_tp + lam * L_sa. Writes RUN_DIR/joint/ (best.pt, last.pt,
    train_log.jsonl, manifest.json, cache/), predictions/joint__default.parquet (world metres)
    and diagnostics/sa__<fusion>-<estimator>-<label>-joint.parquet (pred_method joint).
    ``min_steps``: at least that many optimiser steps (``"predictor"``: the stage-1 predictor's, from
    RUN_DIR/predictor/budget.json; :class:`~satp.engine.training.TrainConfig`).
    ``name_seed``: one seed of a multi-seed run (``[joint] seeds``): the model goes to RUN_DIR/joint-seed<k>/
    (:meth:`~satp.contracts.layout.RunLayout.joint_dir`), its tables are predictions/joint__seed<k>.parquet and
    diagnostics/sa__<fusion>-<estimator>-<label>-joint-seed<k>.parquet (pred_variant seed<k>), and its commit
    replaces only that seed's model and tables.
    """

    data_dir, run_dir = Path(data_dir), Path(run_dir)
    # every argument is checked before anything in RUN_DIR is touched
    dev = resolve(device)
    tcfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, step_size=step_size, gamma=gamma, seed=seed,
                       patience=patience, min_steps=resolve_min_steps(run_dir, min_steps))
    store = WindowStore(windows_path(data_dir))
    wm = store.meta
    gcfg = grip_config_for(wm, grip_config)
    base = (sa_config or SAConfig()).to_dict()
    base.update(feature_dim=gcfg.channels, history=int(wm["history"]), future=int(wm["future"]))
    scfg = SAConfig(**base)
    tag = seed if name_seed else None  # the seed in the names (None: the single-seed names)
    variant = with_seed(variant_name(scfg.fusion, scfg.estimator, scfg.label, joint=True), tag)
    pvariant = with_seed(DEFAULT_VARIANT, tag)  # the trajectories' variant: default, or seed<k>
    dhash = data_hash(store.path)
    radius, max_hop = float(wm["neighbor_radius"]), int(wm["max_hop"])
    out = RunLayout(run_dir).joint_dir(tag)
    manifest = make_manifest("joint", {"windows": dhash}, {"grip": gcfg.to_dict(), "sa": scfg.to_dict(),
                                                           "train": tcfg.to_dict(), "lambda": lam, "radius": radius})
    diag_path = RunLayout(run_dir).diagnostics / f"sa__{variant}.parquet"
    pred_path = table_path(run_dir, "predictions", "joint", pvariant)

    def write_outputs(joint: JointModel, result: dict, model_dir: Path, tables: Path) -> dict:
        """The joint model's cache (``model_dir/cache``), predictions and diagnostics (under ``tables``, laid out
        as RUN_DIR) and ``model_dir/manifest.json`` with the full result (paths named where they are committed).
        The diagnostics come from the SA half as :func:`diagnose_sa` loads it, so the table is the entry points'."""
        ck_hash = file_hash(model_dir / "best.pt")
        cres = cache_predictor(joint.adapter, store.path, model_dir / "cache", tables, "joint", pvariant,
                               meta={"joint_checkpoint_hash": ck_hash, "lambda": lam}, quiet=quiet)
        diag = _write_diag(load_sa(run_dir, variant, device, folder=model_dir), CacheStore(model_dir / "cache"),
                           tables, variant, "joint", _prov(variant, cache_hash(model_dir / "cache"), model_dir, seed))
        result = {**result, "predictions": str(pred_path), "metrics": cres["metrics"], "best_checkpoint_hash": ck_hash,
                  **diag, "diagnostics": str(diag_path), "outputs_written": True}
        write_json(model_dir / "manifest.json", {**manifest, "result": result})
        return result

    if not force and manifest_matches(out / "manifest.json", manifest) and (out / "best.pt").exists():
        write_run_json(run_dir, data_dir)
        res = read_json(out / "manifest.json").get("result", {})
        if not (res.get("outputs_written") and diag_path.exists() and pred_path.exists()):
            # killed between the swap and the outputs: write them from the committed model
            joint = JointModel(build_adapter(gcfg, radius, max_hop), SAModule(scfg)).to(dev)
            joint.load_state_dict(load_checkpoint(out / "best.pt", map_location=dev)["model"])
            res = write_outputs(joint.eval(), res, out, run_dir)
        return {**res, "skipped": True}
    meta = {"grip_config": gcfg.to_dict(), "sa_config": scfg.to_dict(), "train_config": tcfg.to_dict(),
            "data_hash": dhash, "lambda": lam, "radius": radius, "max_hop": max_hop, "variant": variant,
            "git_commit": git_commit()}
    write_run_json(run_dir, data_dir)
    # train beside the old model (RUN_DIR/.joint.new/, resumable); it replaces joint/ when done
    work = begin_staging(out, force, lambda d: checkpoint_stale(d, tcfg, meta,
                                                                ("grip_config", "sa_config", "data_hash", "lambda")))
    seed_everything(seed)
    train_ids, val_ids = split_ids(store, "train"), split_ids(store, "val")
    sa = SAModule(scfg)
    joint = JointModel(build_adapter(gcfg, radius, max_hop), sa).to(dev)
    norm_ids = np.sort(np.random.default_rng(seed).permutation(train_ids)[:NORM_SAMPLES])

    @torch.no_grad()
    def refit_normalisation(m: JointModel, epoch: int) -> None:
        """The two-stage module's normalisation, on the current predictor (eval mode: no BN update)."""

        m.eval()
        feats, preds, errs = [], [], []
        for s in range(0, len(norm_ids), 256):
            b = gather_batch(store, norm_ids[s:s + 256])
            out = m.adapter.predict(b, "target")
            err, mask = masked_errors(out, b)
            keep = mask.all(1)
            feats.append(out.feature[keep]), preds.append(out.pred_rel[keep]), errs.append(err[keep])
        label = torch.cat(errs)[:NORM_ROWS, :, None].expand(-1, -1, scfg.out_dim)  # L_sa's label: the live error
        m.sa.fit_normalisation(torch.cat(feats)[:NORM_ROWS], torch.cat(preds)[:NORM_ROWS], label)

    def loss_fn(m: JointModel, ids) -> torch.Tensor:
        l_tp, l_sa = m.losses(gather_batch(store, ids))
        return l_tp + lam * l_sa

    def val_fn(m: JointModel) -> dict:
        tp = sa_l = 0.0
        for s in range(0, len(val_ids), max(64, batch_size)):
            ids = val_ids[s:s + max(64, batch_size)]
            a, b = m.losses(gather_batch(store, ids))
            tp, sa_l = tp + float(a) * len(ids), sa_l + float(b) * len(ids)
        tp, sa_l = tp / len(val_ids), sa_l / len(val_ids)
        return {"val_loss": tp + lam * sa_l, "val_tp": tp, "val_sa": sa_l}

    idx = store.index
    val_rows = int(idx.filter(idx["sample_id"].is_in(val_ids.tolist()) & idx["is_target"]).height)
    res = fit(joint, IndexDataset(train_ids), loss_fn, val_fn, work, tcfg, metric="val_loss", meta=meta,
              desc="joint", quiet=quiet, on_epoch_start=refit_normalisation, val_rows=val_rows)
    joint.load_state_dict(load_checkpoint(work / "best.pt", map_location=dev)["model"])
    joint.eval()
    result = {"variant": variant, "best": res["best"], "history": res["history"], "epochs_run": res["epochs_run"],
              "parameters": {"predictor": count_parameters(joint.adapter), "sa": count_parameters(sa)},
              "best_checkpoint_hash": file_hash(work / "best.pt")}
    # the new model's cache (in its staging folder), predictions and diagnostics (in a hidden folder beside the
    # run's tables) are made first; they, the folder swap and the removal of the old model's tables are one commit
    tmp = run_dir / f".{out.name}-outputs.new"
    shutil.rmtree(tmp, ignore_errors=True)
    result = write_outputs(joint, result, work, tmp)
    staged = {p: tmp / p.relative_to(run_dir) for p in (pred_path, diag_path)}
    stale = [*outputs_of(run_dir, "joint", pvariant),  # this seed's tables only (the others' models stay)
             *sorted((RunLayout(run_dir).diagnostics).glob(f"sa__*-{with_seed('joint', tag)}.parquet"))]
    stale = list(dict.fromkeys(stale))
    commit_staging(work, out, stale, {final: (lambda to, src=src: os.replace(src, to)) for final, src in staged.items()})
    shutil.rmtree(tmp, ignore_errors=True)
    return {**result, "skipped": False, "manifest": str(out / "manifest.json")}
