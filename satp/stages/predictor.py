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
from typing import Callable

import numpy as np
import torch

from satp.contracts.paths import record_path, run_data_dir, write_run_json  # noqa: F401 (re-exported)
from satp.device import resolve
from satp.io import file_hash, git_commit, make_manifest, manifest_matches, read_json, tree_hash, write_json
from satp.models.base import GripAdapter, PredictorOutput, last_observed
from satp.models.grip import GripConfig, GripPredictor, count_parameters
from satp.engine.training import (IndexDataset, TrainConfig, begin_staging, checkpoint_stale, clear_checkpoints,  # noqa: F401
                            commit_staging, fit, load_checkpoint, seed_everything)
from satp.contracts.window_store import WindowStore

BATCH_KEYS = ("features", "hist_xy", "fut_xy", "fut_mask", "present", "target", "origin", "group")


# -- data ---------------------------------------------------------------------------------
def gather_batch(store: WindowStore, ids: np.ndarray | torch.Tensor) -> dict[str, torch.Tensor]:
    """The batch of samples ``ids`` (B,): the keys of a collated WindowsDataset batch.

    Same dtypes, except that hist_xy and fut_xy stay float64 (relative metres), so
    world positions (origin + relative) are exact; the model casts to float32.
    """
    ids = np.asarray(ids.cpu() if isinstance(ids, torch.Tensor) else ids, dtype=np.int64)
    a = store.array
    f32 = {"features"}
    out = {}
    for k in BATCH_KEYS:
        v = np.asarray(a(k)[ids])
        if k in f32:
            v = v.astype(np.float32, copy=False)
        elif k == "group":
            v = v.astype(np.int64)
        out[k] = torch.from_numpy(np.ascontiguousarray(v))
    out["sample_id"] = torch.from_numpy(ids.copy())
    return out


def windows_path(data_dir: str | Path) -> Path:
    return Path(data_dir) / "windows"


def data_hash(windows_dir: str | Path) -> str:
    """The windows' content hash: its manifest key when it has one, else a tree hash of the files."""
    m = Path(windows_dir) / "manifest.json"
    if m.exists():
        key = read_json(m).get("key")
        if key:
            return f"manifest:{key}"
    return f"tree:{tree_hash(windows_dir)}"


def split_ids(store: WindowStore, split: str) -> np.ndarray:
    ids = store.sample_ids(split)
    if len(ids) == 0:
        raise ValueError(f"{store.path / 'samples.parquet'}: no samples with split == '{split}'")
    return ids


# -- per-agent targets and errors ----------------------------------------------------------
def agent_rows(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, C, T, V) -> (N, T, C) rows of flat slot index idx; (B, T, V) -> (N, T); (B, V) -> (N,)."""
    if t.dim() == 4:
        return GripPredictor.pack(t, idx)
    if t.dim() == 3:
        B, T, V = t.shape
        return t.permute(0, 2, 1).reshape(B * V, T).index_select(0, idx)
    return t.reshape(-1).index_select(0, idx)


def packed_hist(batch: dict, idx: torch.Tensor) -> torch.Tensor:
    """(N, T_h, 2) float32 history positions of flat slots ``idx`` relative to their last observed
    position (m; unobserved steps 0), computed in float64: the stage-1 cache's ``hist``."""
    i = idx.cpu()
    last = agent_rows(batch["hist_xy"].double()[:, :, -1:, :], i)
    hist = agent_rows(batch["hist_xy"].double(), i) - last
    hmask = agent_rows(batch["features"][:, 3], i) > 0
    return torch.where(hmask[..., None], hist, 0.0).float().to(idx.device)


def rel_targets(batch: dict, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-> gt (N, T_f, 2) true future positions relative to the last observed one (m), mask (N, T_f) bool."""
    dev = idx.device
    fut = agent_rows(batch["fut_xy"].to(dev), idx)  # (N, T_f, 2)
    last = agent_rows(last_observed(batch).to(dev)[:, :, None, :], idx)  # (N, 1, 2)
    mask = agent_rows(batch["fut_mask"].to(dev), idx).bool()
    return fut - last, mask


def masked_errors(out: PredictorOutput, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """-> err (N, T_f) Euclidean error per step (m, Eq. 1), mask (N, T_f) of valid steps."""
    gt, mask = rel_targets(batch, out.idx)
    err = torch.sqrt(((out.pred_rel - gt.to(out.pred_rel.dtype)) ** 2).sum(-1) + 1e-12)
    return err, mask


def batch_loss(adapter: GripAdapter, batch: dict) -> torch.Tensor:
    """Mean Euclidean distance (m) over the valid future steps of the batch's target agents."""
    out = adapter.predict(batch, "target")
    err, mask = masked_errors(out, batch)
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def to_world(batch: dict, out: PredictorOutput) -> tuple[np.ndarray, np.ndarray]:
    """-> pred_world, gt_world (N, T_f, 2) float64 world metres.

    pred = origin + last observed relative position + pred_rel; gt = origin + fut_xy.
    """
    idx = out.idx.cpu()
    V = batch["present"].shape[1]
    b = (idx // V).numpy()
    origin = batch["origin"].double().numpy()[b][:, None, :]
    last = agent_rows(last_observed(batch).double()[:, :, None, :], idx).numpy()
    fut = agent_rows(batch["fut_xy"].double(), idx).numpy()
    pred = origin + last + out.pred_rel.detach().cpu().double().numpy()
    return pred, origin + fut


@torch.no_grad()
def evaluate(predictor, store: WindowStore, ids: np.ndarray, batch_size: int = 64) -> dict:
    """ADE, FDE (m) and per-step mean error over the target agents of samples ``ids``."""
    tot = None
    cnt = None
    ade_sum, fde_sum, n_ag, n_fde = 0.0, 0.0, 0, 0
    for s in range(0, len(ids), batch_size):
        batch = gather_batch(store, ids[s:s + batch_size])
        out = predictor.predict(batch, "target")
        err, mask = masked_errors(out, batch)
        err, m = err.double().cpu(), mask.double().cpu()
        tot = err.mul(m).sum(0) if tot is None else tot + err.mul(m).sum(0)
        cnt = m.sum(0) if cnt is None else cnt + m.sum(0)
        valid = m.sum(1) > 0
        ade_sum += float((err.mul(m).sum(1)[valid] / m.sum(1)[valid]).sum())
        n_ag += int(valid.sum())
        last_ok = m[:, -1] > 0
        fde_sum += float(err[last_ok, -1].sum())
        n_fde += int(last_ok.sum())
    steps = (tot / cnt.clamp(min=1)).tolist() if tot is not None else []
    return {"ade": ade_sum / max(n_ag, 1), "fde": fde_sum / max(n_fde, 1), "step_err": steps, "n_agents": n_ag}


# -- model construction --------------------------------------------------------------------
def grip_config_for(meta: dict, config: GripConfig | None = None) -> GripConfig:
    """GripConfig with num_node, max_hop and future taken from the windows meta.json."""
    d = (config or GripConfig()).to_dict()
    d.update(num_node=int(meta["max_agents"]), max_hop=int(meta["max_hop"]), future=int(meta["future"]))
    return GripConfig(**d)


def build_adapter(cfg: GripConfig, radius: float, max_hop: int) -> GripAdapter:
    return GripAdapter(GripPredictor(cfg), radius, max_hop)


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
    pdir = run_dir / "predictor"
    manifest = make_manifest("predictor", {"windows": dhash},
                             {"grip": cfg.to_dict(), "train": tcfg.to_dict(), "radius": radius})
    if not force and manifest_matches(pdir / "manifest.json", manifest) and (pdir / "best.pt").exists():
        write_run_json(run_dir, data_dir)
        old = read_json(pdir / "manifest.json")
        return {**old.get("result", {}), "skipped": True, "manifest": str(pdir / "manifest.json")}
    meta = {"grip_config": cfg.to_dict(), "train_config": tcfg.to_dict(), "data_hash": dhash,
            "git_commit": git_commit(), "radius": radius, "max_hop": max_hop, "windows_meta": wm,
            "data_dir": record_path(data_dir, pdir)}
    write_run_json(run_dir, data_dir)
    # train beside the old model (RUN_DIR/.predictor.new/, resumable); it replaces predictor/ when done
    work = begin_staging(pdir, force, lambda d: checkpoint_stale(d, tcfg, meta, ("grip_config", "data_hash")))
    seed_everything(seed)
    adapter = build_adapter(cfg, radius, max_hop).to(dev)
    train_ids, val_ids = split_ids(store, "train"), split_ids(store, "val")

    def loss_fn(_model, ids):
        return batch_loss(adapter, gather_batch(store, ids))

    def val_fn(_model):
        r = evaluate(adapter, store, val_ids, batch_size=max(64, batch_size))
        return {"val_ade": r["ade"], "val_fde": r["fde"]}

    t0 = time.perf_counter()
    res = fit(adapter.model, IndexDataset(train_ids), loss_fn, val_fn, work, tcfg, metric="val_ade",
              meta=meta, desc="predictor", quiet=quiet)
    wall = time.perf_counter() - t0
    train_s = sum(h["seconds"] for h in res["history"][-res["epochs_run"]:]) if res["epochs_run"] else 0.0
    result = {"best": res["best"], "history": res["history"], "parameters": count_parameters(adapter.model),
              "epochs_run": res["epochs_run"], "wall_s": wall,
              "samples_per_s": res["epochs_run"] * len(train_ids) / train_s if train_s else None,
              "best_checkpoint_hash": file_hash(work / "best.pt")}
    manifest["result"] = result
    write_json(work / "config.json", {k: v for k, v in meta.items() if k != "git_commit"})
    write_json(work / "manifest.json", manifest)
    commit_staging(work, pdir, [*predictor_outputs(run_dir), *predictor_outputs(run_dir, "mc_dropout")])
    return {**result, "skipped": False, "manifest": str(pdir / "manifest.json")}


def predictor_outputs(run_dir: str | Path, method: str = "predictor") -> list[Path]:
    """The tables made from ``method``'s trajectories: predictions/<method>__*.parquet and every
    diagnostics table whose pred_method is ``method`` (they go when that model is replaced)."""
    import pyarrow.parquet as pq

    run_dir = Path(run_dir)
    out = sorted((run_dir / "predictions").glob(f"{method}__*.parquet"))
    for p in sorted((run_dir / "diagnostics").glob("*.parquet")):
        try:
            pm = set(pq.read_table(p, columns=["pred_method"]).column("pred_method").to_pylist())
        except Exception:  # unreadable: leave it to `satp evaluate` to report
            continue
        if method in pm:
            out.append(p)
    return out


def load_predictor(run_dir: str | Path, device: str = "auto", which: str = "best") -> tuple[GripAdapter, dict]:
    """Load RUN_DIR/predictor/<which>.pt as a frozen GripAdapter in eval mode.

    Returns (adapter, meta): meta holds grip_config, train_config, data_hash,
    git_commit, radius, max_hop, windows_meta, epoch, metrics, checkpoint, checkpoint_hash.
    """
    path = Path(run_dir) / "predictor" / f"{which}.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no predictor checkpoint; run `satp train predictor DATA_DIR --run {run_dir}`")
    dev = resolve(device)
    ck = load_checkpoint(path, map_location=dev)
    meta = dict(ck["meta"])
    meta.update(epoch=ck.get("epoch"), metrics=ck.get("metrics"), checkpoint=str(path),
                checkpoint_hash=file_hash(path))
    adapter = build_adapter(GripConfig(**meta["grip_config"]), meta["radius"], meta["max_hop"])
    adapter.model.load_state_dict(ck["model"])
    adapter.to(dev).eval()
    for p in adapter.parameters():
        p.requires_grad_(False)
    return adapter, meta


def predictor_frame_fn(model: GripAdapter, meta: dict | None = None, device: str | torch.device = "auto",
                       all_slots: bool = False) -> Callable[[dict], PredictorOutput]:
    """A callable(batch_of_one) -> PredictorOutput that predicts every present agent of a frame.

    Eval mode, no grad; ``all_slots=True`` decodes all V slots (GRIP++'s way) for comparison.
    ``meta`` is accepted for symmetry with :func:`load_predictor` and unused.
    """
    dev = resolve(device) if isinstance(device, str) else device
    model = model.to(dev).eval()

    def frame(batch: dict) -> PredictorOutput:
        with torch.no_grad():
            out = model.predict(batch, "present", all_slots=all_slots)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        return out

    return frame


def remove_predictor(run_dir: str | Path) -> None:
    """Delete RUN_DIR/predictor (used by tests and `--force` flows)."""
    shutil.rmtree(Path(run_dir) / "predictor", ignore_errors=True)
