"""Stage 1: train the GRIP++-style predictor (Sec. III-A, III-D) and load it back.

``train_predictor(DATA_DIR, RUN_DIR)`` trains on the windows of
``DATA_DIR/windows`` (train split), validates ADE/FDE on the val split after
every epoch (best checkpoint: lowest val ADE) and writes

``RUN_DIR/run.json``  {"data_dir": relative to RUN_DIR} (see :mod:`satp.contracts.paths`)
``RUN_DIR/predictor/`` best.pt, last.pt (resumable), config.json,
train_log.jsonl, manifest.json (skips the stage when it matches).

Loss: the mean Euclidean distance (metres) between predicted and true future
positions relative to the last observed position, over the valid future
steps of the *target* agents only (the ADE the model is judged by). Positions
are the cumulative sums of the predicted per-step displacements.

Batches are gathered from the memory-mapped windows with one fancy index per
array (:func:`gather_batch`); the DataLoader only shuffles sample ids, so there
is no per-sample Python work in the training loop.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path


from satp.contracts.layout import RunLayout
from satp.contracts.paths import record_path, write_run_json
from satp.device import resolve
from satp.engine import distributed
from satp.io import file_hash, git_commit, make_manifest, write_json
from satp.models.simple import GRUPredictor
from satp.models.grip import GripConfig, count_parameters
from satp.engine.skip import train_or_skip
from satp.engine.frozen import build_adapter, grip_config_for
from satp.engine.training import (IndexDataset, TrainConfig, load_checkpoint, fit, seed_everything)
from satp.contracts.outputs import outputs_of
from satp.contracts.window_store import WindowStore
from satp.engine.batches import batch_loss, data_hash, evaluate, gather_batch, split_ids, windows_path

# -- data ---------------------------------------------------------------------------------


# -- per-agent targets and errors ----------------------------------------------------------


# -- model construction --------------------------------------------------------------------


def train_predictor(
    data_dir: str | Path,
    run_dir: str | Path,
    epochs: int = 10,
    batch_size: int = 32,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "auto",
    config: GripConfig | None = None,
    step_size: int = 10,
    gamma: float = 0.5,
    grad_clip: float | None = 5.0,
    patience: int | None = None,
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Train the predictor on DATA_DIR/windows; see the module docstring for outputs.

    Returns {"skipped": bool, "best": metrics of the best epoch (val_ade, val_fde in m),
    "history": [...], "parameters": int, "manifest": path, "samples_per_s": float}.
    """
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    # every argument is checked before anything in RUN_DIR is touched
    dev = resolve(device)
    tcfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, step_size=step_size, gamma=gamma,
                       grad_clip=grad_clip, seed=seed, patience=patience)
    store = WindowStore(windows_path(data_dir))
    wm = store.meta
    cfg = grip_config_for(wm, config)
    dhash = data_hash(store.path)
    radius, max_hop = float(wm["neighbor_radius"]), int(wm["max_hop"])
    pdir = RunLayout(run_dir).predictor
    manifest = make_manifest("predictor", {"windows": dhash},
                             {"grip": cfg.to_dict(), "train": tcfg.to_dict(), "radius": radius})
    meta = {"grip_config": cfg.to_dict(), "train_config": tcfg.to_dict(), "data_hash": dhash,
            "git_commit": git_commit(), "radius": radius, "max_hop": max_hop, "windows_meta": wm,
            "data_dir": record_path(data_dir, pdir)}
    if distributed.is_main():
        write_run_json(run_dir, data_dir)

    def work(folder: Path) -> dict:
        seed_everything(seed)
        adapter = build_adapter(cfg, radius, max_hop).to(dev)
        train_ids, val_ids = split_ids(store, "train"), split_ids(store, "val")

        def loss_fn(net, ids):  # net: adapter.model, or its DDP wrapper under torchrun
            return batch_loss(adapter.through(net), gather_batch(store, ids))

        def val_fn(_model):
            r = evaluate(adapter, store, val_ids, batch_size=max(64, batch_size))
            return {"val_ade": r["ade"], "val_fde": r["fde"]}

        t0 = time.perf_counter()
        idx = store.index
        val_rows = int(idx.filter(idx["sample_id"].is_in(val_ids.tolist()) & idx["is_target"]).height)
        res = fit(adapter.model, IndexDataset(train_ids), loss_fn, val_fn, folder, tcfg, metric="val_ade",
                  meta=meta, desc="predictor", quiet=quiet, val_rows=val_rows)
        wall = time.perf_counter() - t0
        train_s = sum(h["seconds"] for h in res["history"][-res["epochs_run"]:]) if res["epochs_run"] else 0.0
        if distributed.is_main():
            write_json(folder / "config.json", {k: v for k, v in meta.items() if k != "git_commit"})
        return {"best": res["best"], "history": res["history"], "parameters": count_parameters(adapter.model),
                "epochs_run": res["epochs_run"], "wall_s": wall,
                "samples_per_s": res["epochs_run"] * len(train_ids) / train_s if train_s else None,
                "best_checkpoint_hash": file_hash(folder / "best.pt")}

    # trains beside the old model (RUN_DIR/.predictor.new/, resumable); it replaces predictor/ when done
    result = train_or_skip(pdir, manifest, force, work, tcfg,
                           # MC dropout samples this predictor and the ensemble's member 0 is it
                           lambda: [*outputs_of(run_dir), *outputs_of(run_dir, "mc_dropout"),
                                    *outputs_of(run_dir, "ensemble")],
                           stale_meta=(meta, ("grip_config", "data_hash")), require="best.pt")
    return {**result, "manifest": str(pdir / "manifest.json")}


def remove_predictor(run_dir: str | Path) -> None:
    """Delete RUN_DIR/predictor (used by tests and `--force` flows)."""
    shutil.rmtree(RunLayout(run_dir).predictor, ignore_errors=True)


def train_gru_predictor(windows_dir: str | Path, out_dir: str | Path, epochs: int = 5, batch_size: int = 32,
                        lr: float = 1e-3, seed: int = 0, hidden: int = 64, device: str = "auto",
                        quiet: bool = False) -> tuple[GRUPredictor, dict]:
    """Train a :class:`GRUPredictor` on the train split (best checkpoint by val ADE, m) in ``out_dir``.

    Returns (the best model in eval mode, fit's result dict).
    """
    store = WindowStore(windows_dir)
    dev = resolve(device)
    seed_everything(seed)
    model = GRUPredictor(hidden=hidden, future=int(store.meta["future"])).to(dev)
    tr, va = split_ids(store, "train"), split_ids(store, "val")
    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed)
    res = fit(model, IndexDataset(tr), lambda m, ids: batch_loss(m, gather_batch(store, ids)),
              lambda m: {"val_ade": evaluate(m, store, va)["ade"]}, out_dir, cfg, metric="val_ade",
              meta={"hidden": hidden, "future": model.future}, desc="gru predictor", quiet=quiet)
    model.load_state_dict(load_checkpoint(Path(out_dir) / "best.pt", map_location=dev)["model"])
    return model.eval(), res
