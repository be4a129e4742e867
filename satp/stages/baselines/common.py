"""What every trainable baseline shares: its registry entry, the training job, the budget, fitting a GripAdapter.

A baseline is one module of this package that defines ``METHOD = Baseline(...)``;
``satp.stages.baselines.REGISTRY`` lists them. ``Baseline.train(job)`` trains into
``RUN_DIR/baselines/<name>/`` (through :func:`satp.engine.skip.train_or_skip`),
``Baseline.runner(run_dir, device)`` loads it for inference
(:class:`satp.engine.runners.Runner`), and ``Baseline.tables(r, T)`` turns the
runner's outputs over the target agents into the diagnostics tables it writes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from satp.contracts.layout import RunLayout
from satp.contracts.window_store import WindowStore
from satp.engine.batches import data_hash, evaluate, gather_batch, split_ids
from satp.engine.frozen import grip_config_for
from satp.engine.runners import Runner
from satp.engine.training import IndexDataset, TrainConfig, fit, load_checkpoint
from satp.io import file_hash, git_commit
from satp.models.base import GripAdapter
from satp.models.grip import GripConfig, count_parameters


@dataclass(frozen=True)
class TrainJob:
    """Everything a baseline's trainer needs; built once by :func:`satp.stages.baselines.train_baseline`."""

    store: WindowStore
    run_dir: Path
    tcfg: TrainConfig  # the budget: the stage-1 predictor's unless overridden
    device: torch.device
    force: bool
    quiet: bool
    seed: int
    members: int

    @property
    def layout(self) -> RunLayout:
        return RunLayout(self.run_dir)

    @property
    def windows_hash(self) -> str:
        return data_hash(self.store.path)

    @property
    def predictor_hash(self) -> str | None:
        p = self.layout.predictor_checkpoint()
        return file_hash(p) if p.exists() else None


#: One diagnostics table: (est (N, T_f), score_ade (N,), score_fde (N,), pred_method), keyed by its method name.
Tables = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, str]]


@dataclass(frozen=True)
class Baseline:
    """A registry entry: how one baseline is trained, loaded, found on disk and tabulated."""

    name: str  # canonical; its folder is RUN_DIR/baselines/<name>
    train: Callable[[TrainJob], dict]
    runner: Callable[[Path, str], Runner]
    tables: Callable[[dict, int], Tables]
    checkpoints: Callable[[RunLayout], list[Path]]  # the files it loads (empty: not trained)
    diagnostics: tuple[str, ...]  # the diagnostics tables it writes (method names)
    predictions: bool = True  # writes predictions/<name>__default (False: it diagnoses the predictor's)
    uses_predictor: bool = False  # its checkpoints include the stage-1 predictor's
    extra: dict = field(default_factory=dict)  # figures recorded in its predictions' provenance


def entropy_tables(name: str) -> Callable[[dict, int], Tables]:
    """est = H_t, score_ade = APE = mean_t H_t, score_fde = FPE = H_{T_f}, from the runner's ``ent`` (N, T_f)."""
    def tables(r: dict, T: int) -> Tables:
        ent = r["ent"]
        return {name: (ent, ent.mean(1), ent[:, -1], name)}
    return tables


def budget(run_dir: Path, epochs, batch_size, lr, seed, patience=None, step_size=None,
           min_steps: int | None = None) -> TrainConfig:
    """The stage-1 predictor's training budget (epoch cap, batch, lr, StepLR step, early stopping) unless overridden;
    ``min_steps``: the step floor (:class:`TrainConfig`), never inherited from the predictor."""
    base = TrainConfig()
    p = RunLayout(run_dir).predictor_checkpoint()
    if p.exists():
        tc = load_checkpoint(p).get("train_config") or {}
        base = TrainConfig(**{k: v for k, v in tc.items() if k in TrainConfig.__dataclass_fields__ and k != "min_steps"})
    d = base.to_dict()
    d.update({k: v for k, v in dict(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                                    patience=patience, step_size=step_size, min_steps=min_steps).items()
              if v is not None})
    return TrainConfig(**d)


def predictor_grip(run_dir: Path, wmeta: dict) -> GripConfig:
    """The stage-1 predictor's GripConfig (the default one when it is not trained) sized for the windows."""
    p = RunLayout(run_dir).predictor_checkpoint()
    cfg = GripConfig(**load_checkpoint(p)["meta"]["grip_config"]) if p.exists() else None
    return grip_config_for(wmeta, cfg)


def fit_adapter(adapter: GripAdapter, store: WindowStore, out_dir: Path, tcfg: TrainConfig, loss: Callable,
                 meta: dict, desc: str, quiet: bool) -> dict:
    train_ids, val_ids = split_ids(store, "train"), split_ids(store, "val")

    def loss_fn(net, ids):  # net: adapter.model, or its DDP wrapper under torchrun
        return loss(adapter.through(net), gather_batch(store, ids))

    def val_fn(_model):
        r = evaluate(adapter, store, val_ids, batch_size=max(64, tcfg.batch_size))
        return {"val_ade": r["ade"], "val_fde": r["fde"]}

    idx = store.index
    val_rows = int(idx.filter(idx["sample_id"].is_in(val_ids.tolist()) & idx["is_target"]).height)
    return fit(adapter.model, IndexDataset(train_ids), loss_fn, val_fn, out_dir, tcfg, metric="val_ade",
               meta=meta, desc=desc, quiet=quiet, val_rows=val_rows)


def train_grip_like(kind: str, model: nn.Module, store: WindowStore, out_dir: Path, tcfg: TrainConfig,
                     extra_meta: dict, loss: Callable, dev: torch.device, quiet: bool) -> dict:
    wm = store.meta
    radius, max_hop = float(wm["neighbor_radius"]), int(wm["max_hop"])
    meta = {"kind": kind, "grip_config": model.cfg.to_dict(), "train_config": tcfg.to_dict(), "radius": radius,
            "max_hop": max_hop, "data_hash": data_hash(store.path), "git_commit": git_commit(), **extra_meta}
    adapter = GripAdapter(model, radius, max_hop).to(dev)
    res = fit_adapter(adapter, store, out_dir, tcfg, loss, meta, kind, quiet)
    return {"best": res["best"], "parameters": count_parameters(model), "epochs_run": res["epochs_run"]}


