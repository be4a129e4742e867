"""Stage-1 cache: run a frozen predictor over every split and store what stage 2 reads.

:func:`cache_predictor` is generic over any :class:`satp.models.base.Predictor`
(eval mode, no grad). For every target agent of every sample (sample-id order,
then slot) it writes

* ``OUT_CACHE_DIR`` (format of :mod:`satp.contracts.cache_store`): graph_features
  (M, T_h, F) float32 time-major, pred / gt (M, T_f, 2) and hist (M, T_h, 2)
  relative to the agent's last observed position (m; unobserved history steps
  are 0), err (M, T_f) (m, Eq. 1, from those float32 relative positions),
  fut_mask (M, T_f) (the windows' future mask: gt and err are NaN where it is
  False, which only ``target_policy = "t0"`` windows have), and index.parquet;
* ``RUN_DIR/predictions/<method>__<variant>.parquet`` in world metres
  (pred = origin + last observed position + pred_rel, gt = origin + fut_xy,
  err computed in float64; gt and err null at unobserved future steps).

:func:`build_cache` does this for the trained GRIP++ predictor of a run
(``method=predictor``) and writes the constant-velocity baseline's predictions
(``method=cv``) beside it; a matching ``RUN_DIR/cache/manifest.json`` skips it.
:func:`build_cache_for` does the same for another data folder, into another
run folder (inference only: ``satp assess``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import torch

from satp.commit import Commit, settle
from satp.contracts.layout import DataLayout, RunLayout
from satp.console import progress
from satp.contracts.cache_store import CACHE_ARRAYS, FUT_MASK, write_cache
from satp.io import make_manifest, manifest_matches, read_json, write_json
from satp.models.base import Predictor
from satp.models.cv import ConstantVelocity
from satp.contracts.outputs import agent_errors, table_path, write_predictions
from satp.contracts.paths import run_data_dir
from satp.engine.frozen import load_predictor
from satp.engine.runners import frozen_predictor
from satp.engine.batches import agent_rows, data_hash, gather_batch, packed_hist, to_world
from satp.contracts.window_store import WindowStore

INDEX_COLUMNS = ("sample_id", "slot", "track_id", "dataset", "record", "agent_type", "agent_group", "split")


def _batch_arrays(predictor: Predictor, batch: dict) -> dict[str, np.ndarray]:
    out = predictor.predict(batch, "target")
    idx = out.idx.cpu()
    V = batch["present"].shape[1]
    last = agent_rows(batch["hist_xy"].double()[:, :, -1:, :], idx)  # (N, 1, 2)
    seen = agent_rows(batch["fut_mask"], idx).bool()  # (N, T_f): the window's future mask
    gt = torch.where(seen[..., None], agent_rows(batch["fut_xy"].double(), idx) - last, torch.nan)
    pred = out.pred_rel.detach().cpu().float()
    pred_w, gt_w = to_world(batch, out)
    return {
        "graph_features": out.feature.detach().cpu().float().numpy(),
        "pred": pred.numpy(),
        "gt": gt.float().numpy(),
        "hist": packed_hist(batch, idx).numpy(),
        "err": torch.linalg.vector_norm(pred - gt.float(), dim=-1).numpy(),  # NaN where unobserved
        "fut_mask": seen.numpy(),
        "sample_id": batch["sample_id"].numpy()[(idx // V).numpy()],
        "slot": (idx % V).numpy().astype(np.int16),
        "pred_world": pred_w,
        "gt_world": gt_w,
    }


def _agent_index(store: WindowStore, sample_id: np.ndarray, slot: np.ndarray) -> pl.DataFrame:
    keys = pl.DataFrame({"sample_id": sample_id.astype(np.int64), "slot": slot.astype(np.int16)})
    idx = store.index.select(list(INDEX_COLUMNS)).with_columns(pl.col("slot").cast(pl.Int16),
                                                                pl.col("sample_id").cast(pl.Int64))
    df = keys.join(idx, on=["sample_id", "slot"], how="left", maintain_order="left")
    bad = df.filter(pl.col("track_id").is_null())
    if bad.height:
        raise ValueError(f"{store.path / 'index.parquet'}: no row for target agents (sample_id, slot) "
                         f"{bad.select('sample_id', 'slot').head(5).rows()} (column track_id)")
    return df.with_row_index("row").with_columns(pl.col("row").cast(pl.Int64))


def split_metrics(index: pl.DataFrame, pred_world: np.ndarray, gt_world: np.ndarray) -> dict:
    """{split: {ade, fde (m), step_err [T_f] (m), n_agents}} from world positions.

    ``gt_world`` NaN at unobserved future steps: those never count (ADE over each agent's observed
    steps, FDE over the agents observed at the last step, step_err over the agents observed at that
    step; as :func:`satp.engine.batches.evaluate`).
    """
    err = np.linalg.norm(pred_world - gt_world, axis=-1)
    ade, fde = agent_errors(err)
    split = index["split"].to_numpy()
    res = {}
    for s in sorted(set(split.tolist())):
        m = split == s
        e, seen = err[m], ~np.isnan(err[m])
        steps = np.where(seen, e, 0.0).sum(0) / np.maximum(seen.sum(0), 1)
        res[s] = {"ade": float(ade[m].mean()), "fde": float(np.nanmean(fde[m])) if seen[:, -1].any() else float("nan"),
                  "step_err": steps.tolist(), "n_agents": int(m.sum())}
    return res


def cache_predictor(
    predictor: Predictor,
    windows_dir: str | Path,
    out_cache_dir: str | Path | None,
    run_dir: str | Path | None = None,
    method: str = "predictor",
    variant: str = "default",
    batch_size: int = 64,
    meta: dict | None = None,
    quiet: bool = False,
) -> dict:
    """Run ``predictor`` over every sample of ``windows_dir``; write the cache and/or predictions.

    Args:
        out_cache_dir: cache folder to write (None: no cache, e.g. for a baseline without features).
        run_dir: when given, also writes RUN_DIR/predictions/<method>__<variant>.parquet.
        meta: provenance stored in the cache meta.json and the Parquet metadata.

    Returns {"rows": M, "metrics": split_metrics(...), "cache": path|None, "predictions": path|None}.
    """
    store = WindowStore(windows_dir)
    ids = np.sort(store.sample_ids())
    if isinstance(predictor, torch.nn.Module):
        predictor.eval()
    parts: list[dict] = []
    with torch.no_grad():
        for s in progress(range(0, len(ids), batch_size), desc=f"cache {method}", disable=quiet):
            parts.append(_batch_arrays(predictor, gather_batch(store, ids[s:s + batch_size])))
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    index = _agent_index(store, cat["sample_id"], cat["slot"])
    prov = {"method": method, "variant": variant, "windows_hash": data_hash(store.path), **(meta or {})}
    cache_path = None
    if out_cache_dir is not None:
        cmeta = {**prov, "feature_dim": int(cat["graph_features"].shape[-1]), "rows": index.height,
                 "shapes": {k: list(cat[k].shape) for k in CACHE_ARRAYS}, "dtypes": dict.fromkeys(CACHE_ARRAYS, "float32"),
                 "history": int(store.meta["history"]), "future": int(store.meta["future"]),
                 "hz": store.meta.get("hz")}
        cache_path = write_cache(out_cache_dir, {k: cat[k] for k in (*CACHE_ARRAYS, FUT_MASK)}, index, cmeta)
    pred_path = None
    if run_dir is not None:
        pred_path = write_predictions(run_dir, method, variant, index, cat["pred_world"], cat["gt_world"],
                                      metadata=prov)
    return {"rows": index.height, "metrics": split_metrics(index, cat["pred_world"], cat["gt_world"]),
            "cache": str(cache_path) if cache_path else None, "predictions": str(pred_path) if pred_path else None}


def _unstaged(res: dict, root: Path, run_dir: Path) -> dict:
    """``res`` with the paths it names under the staging folder ``root`` named where they are committed."""
    fix = lambda p: str(run_dir / Path(p).relative_to(root)) if p else p  # noqa: E731
    return {**res, "cache": fix(res.get("cache")), "predictions": fix(res.get("predictions"))}


def build_cache(run_dir: str | Path, device: str = "auto", batch_size: int = 64, force: bool = False,
                quiet: bool = False) -> dict:
    """``satp cache RUN_DIR``: cache the run's trained predictor and write predictor + cv predictions.

    Returns {"skipped": bool, "predictor": cache_predictor(...) result, "cv": ..., "manifest": path}.
    """
    run_dir = Path(run_dir)
    return build_cache_for(run_dir, run_data_dir(run_dir), run_dir, device, batch_size, force, quiet)


def build_cache_for(run_dir: str | Path, data_dir: str | Path, out_run_dir: str | Path, device: str = "auto",
                    batch_size: int = 64, force: bool = False, quiet: bool = False) -> dict:
    """Inference only: the frozen predictor of ``run_dir`` over ``data_dir/windows``, written to ``out_run_dir``.

    Writes OUT_RUN_DIR/cache/ (with manifest.json) and OUT_RUN_DIR/predictions/{predictor,cv}__default.parquet
    exactly as :func:`build_cache` does for a run's own data (which is this with data_dir = the run's
    DATA_DIR and out_run_dir = run_dir); nothing in ``run_dir`` is written. Same return value.
    """
    run_dir, out_run_dir = Path(run_dir), Path(out_run_dir)
    if out_run_dir.is_dir():  # a commit a killed writer left half done is finished before the manifest says "skip"
        settle(out_run_dir)
    windows = DataLayout(data_dir).windows
    adapter, pmeta = load_predictor(run_dir, device)
    predictor = frozen_predictor(adapter)  # the online API's path: one function, batch and online
    cache_dir = RunLayout(out_run_dir).cache
    manifest = make_manifest("cache", {"windows": data_hash(windows), "predictor": pmeta["checkpoint_hash"]},
                             {"batch_size": batch_size, "device": adapter.device.type,
                              "inference": "eager" if predictor is adapter else "plan"})
    outputs = [table_path(out_run_dir, "predictions", m) for m in ("predictor", "cv")]
    if not force and manifest_matches(cache_dir / "manifest.json", manifest) and all(p.exists() for p in outputs):
        return {**read_json(cache_dir / "manifest.json").get("result", {}), "skipped": True}
    prov = {"predictor_checkpoint_hash": pmeta["checkpoint_hash"], "predictor_git_commit": pmeta.get("git_commit"),
            "predictor_epoch": pmeta.get("epoch"), "grip_config": pmeta["grip_config"]}
    # the cache (with its manifest) and both predictions tables at one point (satp.commit)
    with Commit(out_run_dir, "cache", hint="satp cache {folder}") as c:
        staged = c.path(cache_dir.relative_to(out_run_dir))
        for m in ("predictor", "cv"):
            c.path(table_path(out_run_dir, "predictions", m).relative_to(out_run_dir))
        res = cache_predictor(predictor, windows, staged, c.root, "predictor", "default", batch_size, prov, quiet)
        cv = cache_predictor(ConstantVelocity(int(pmeta["grip_config"]["future"])), windows, None, c.root, "cv",
                             "default", batch_size, {"baseline": "constant velocity"}, quiet)
        res, cv = (_unstaged(r, c.root, out_run_dir) for r in (res, cv))
        manifest["result"] = {"predictor": res, "cv": cv}
        write_json(staged / "manifest.json", manifest)
        c.commit()
    return {**manifest["result"], "skipped": False, "manifest": str(cache_dir / "manifest.json")}
