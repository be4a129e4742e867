"""Typed access to window batches: gather, pack per agent, targets, errors, world coordinates.

A *batch* is the dict :func:`gather_batch` returns for sample ids (B,): the
window arrays of :mod:`satp.contracts.window_store` as tensors (features
(B, C, T_h, V) float32, hist_xy (B, T_h, V, 2) and fut_xy (B, T_f, V, 2) float64
relative metres, masks, origin (B, 2) world metres, group, sample_id). Agents
are addressed by flat slot index ``idx = b * V + v``; ``agent_rows`` packs
any per-slot tensor to (N, ...) rows of those agents. Every stage, model
wrapper and benchmark builds on these functions; none of them imports a stage.
:class:`WindowsDataset` is the same samples as a torch ``Dataset`` (one item a
sample, for a ``DataLoader``); it lives here, not beside the format in
:mod:`satp.contracts.window_store`, so that the data stages import no torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from satp.contracts.layout import DataLayout
from satp.contracts.window_store import WindowStore
from satp.io import read_json, tree_hash
from satp.models.base import GripAdapter, PredictorOutput, last_observed
from satp.models.grip import GripPredictor


BATCH_KEYS = ("features", "hist_xy", "fut_xy", "fut_mask", "present", "target", "origin", "group")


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
    return DataLayout(data_dir).windows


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

    pred = origin + last observed relative position + pred_rel; gt = origin + fut_xy, NaN where
    the future step is unobserved (``fut_mask``; only under ``target_policy = "t0"``), so that no
    writer can count a step without ground truth as an error.
    """
    idx = out.idx.cpu()
    V = batch["present"].shape[1]
    b = (idx // V).numpy()
    origin = batch["origin"].double().numpy()[b][:, None, :]
    last = agent_rows(last_observed(batch).double()[:, :, None, :], idx).numpy()
    fut = agent_rows(batch["fut_xy"].double(), idx).numpy()
    pred = origin + last + out.pred_rel.detach().cpu().double().numpy()
    seen = agent_rows(batch["fut_mask"].cpu(), idx).bool().numpy()
    return pred, np.where(seen[..., None], origin + fut, np.nan)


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


def history_inputs(batch: dict, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """-> hist (N, T_h, 2) history positions relative to the last observed one (m), mask (N, T_h) observed."""
    dev = idx.device
    h = agent_rows(batch["hist_xy"].to(dev, torch.float32), idx)  # (N, T_h, 2)
    mask = agent_rows(batch["features"][:, 3].to(dev), idx) > 0.5  # (N, T_h)
    return h - h[:, -1:], mask


class WindowsDataset(Dataset):
    """A torch Dataset over (a split of) a windows folder; one item = one sample.

    Items are dicts of tensors: features (4, T_h, V) float32, hist_xy (2, T_h, V),
    fut_xy (2, T_f, V) float32 (relative metres), fut_mask (T_f, V), present (V,),
    target (V,), origin (2,) float64, group (V,) int64, sample_id () int64.
    """

    def __init__(self, store: WindowStore | str | Path, split: str | None = None, ids: np.ndarray | None = None):
        self.store = store if isinstance(store, WindowStore) else WindowStore(store)
        self.ids = np.asarray(ids if ids is not None else self.store.sample_ids(split), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        s = int(self.ids[i])
        a = self.store.array
        return {
            "features": torch.from_numpy(np.array(a("features")[s], dtype=np.float32)),
            "hist_xy": torch.from_numpy(np.array(a("hist_xy")[s], dtype=np.float32)),
            "fut_xy": torch.from_numpy(np.array(a("fut_xy")[s], dtype=np.float32)),
            "fut_mask": torch.from_numpy(np.array(a("fut_mask")[s])),
            "present": torch.from_numpy(np.array(a("present")[s])),
            "target": torch.from_numpy(np.array(a("target")[s])),
            "origin": torch.from_numpy(np.array(a("origin")[s])),
            "group": torch.from_numpy(np.array(a("group")[s], dtype=np.int64)),
            "sample_id": torch.tensor(s, dtype=torch.int64),
        }
