"""Stage 2: train the self-awareness module on the frozen predictor's cache; the joint variant.

``train_sa(RUN_DIR, fusion, estimator, label, source)`` reads only
``RUN_DIR/cache`` (graph features, predicted and true future positions, Eq. 1
errors: :mod:`satp.contracts.cache_store`); the predictor's weights are never loaded, so
they stay frozen by construction (and the optimiser only sees the module's
parameters). It writes

``RUN_DIR/sa/<variant>/`` best.pt, last.pt (resumable), train_log.jsonl,
config.json, manifest.json (cache hash + params; a matching one skips training)
``RUN_DIR/diagnostics/sa__<variant>.parquet`` (schema diagnostics) for every cached agent.

Variants (:func:`variant_name`): ``<fusion>-<estimator>-<label>`` (e.g. the
paper's ``concat-lstm-distance``), with ``-src_val`` when the module learns
from the validation split's (out-of-sample) errors instead of the training
split's, and ``-joint`` for the single-stage model of :func:`train_joint`.

Rows a variant learns from (``source``):

* ``train`` (the paper's): cache rows of split train; validation loss and the
  best checkpoint on split val.
* ``val``: cache rows of split val, divided in time: the last 20 % of every
  val record's samples (by t0) are held out for the validation loss / best
  checkpoint, and fitting uses only the samples whose window ends at least
  one window length (history + future, 6 s) before the first held-out
  window starts, so no fitted window overlaps or touches a held-out one
  (never a sample-level split: windows of stride 1 overlap in time and
  would leak). The predictor chose its best epoch on val, so these errors
  are out-of-sample for the weights, not for that choice.
* ``kfold``: not implemented (it needs k predictors on k-1 folds of the
  training records, and their graph-feature spaces differ from the deployed
  predictor's, so the module would be trained on features it never sees at
  test time); asking for it raises a clear error.

The hybrid (``residual = "floor_gbt"``, ``-resid-gbt``, :mod:`satp.models.sa`): floor_gbt's estimate plus a
learned correction. floor_gbt's estimate on the fit rows is out of fold, cross-fitted by record
(:func:`hybrid_floor`): an in-sample estimate of a tree model on its own training rows is biased low and would
teach the correction the wrong offset; every other row gets floor_gbt fitted on all the fit rows (the model
the floor's own row reports). It has no online runner (the online API has no floor_gbt).

Diagnostics: est_t = the module's per-step Euclidean error estimate (m,
:func:`satp.models.sa.step_estimates`), score_ade = mean_t est_t, score_fde =
est_{T_f}; pred_method/pred_variant = predictor/default (joint: joint/default).
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import torch

from satp.contracts.layout import RunLayout
from satp import faults
from satp.console import progress, say
from satp.contracts.cache_store import CacheStore
from satp.contracts.methods import SA_DEFAULT, SOURCES, parse_variant, variant_name, with_seed
from satp.device import resolve
from satp.engine import distributed
from satp.io import file_hash, git_commit, make_manifest, params_hash, write_json
from satp.models.sa import (SAConfig, SAModule, count_parameters, make_label, sa_loss, scores,
                            step_estimates)
from satp.contracts.outputs import agent_errors, write_diagnostics
from satp.engine.skip import train_or_skip
from satp.engine.frozen import load_sa
from satp.engine.training import (IndexDataset, TrainConfig, fit, load_checkpoint, resolve_min_steps,
                                  seed_everything)
from satp.contracts.outputs import table_path

NORM_ROWS = 100_000  # rows sampled to fit the normalisation buffers
VAL_HOLDOUT = 0.2  # source=val: fraction of val samples held out for the validation loss


# -- names and folders --------------------------------------------------------------------
def sa_dir(run_dir: str | Path, variant: str) -> Path:
    return RunLayout(run_dir).sa_root / variant


def cache_hash(cache_dir: str | Path) -> str:
    """Hash of a cache: its meta.json (predictor checkpoint + windows hashes), err.npy and index."""
    c = Path(cache_dir)
    return params_hash({n: file_hash(c / n) for n in ("meta.json", "err.npy", "index.parquet")})


# -- data ---------------------------------------------------------------------------------
def gather_rows(store: CacheStore, rows, label: str, device: torch.device | str = "cpu",
                floor: np.ndarray | None = None) -> dict:
    """-> feature (N,T_h,F), pred, gt (N,T_f,2), hist (N,T_h,2), err (N,T_f), label (N,T_f,D) float32
    tensors on ``device``, and mask (N,T_f) bool of the steps whose label is known, or None when all are;
    with ``floor`` (M, T_f) m, per cache row (a hybrid's floor estimates, :func:`hybrid_floor`), also
    ``floor`` (N, T_f) float32, those of ``rows``.

    A future step the windows did not observe (cache ``fut_mask``, ``target_policy = "t0"``) has no
    error: its gt is replaced by the prediction (err and label 0) and the mask leaves it out of the
    loss (a velocity label also needs the step before).
    """
    r = np.asarray(rows.cpu() if isinstance(rows, torch.Tensor) else rows, dtype=np.int64)
    t = {k: torch.from_numpy(np.ascontiguousarray(store.array(a)[r], dtype=np.float32)).to(device)
         for k, a in (("feature", "graph_features"), ("pred", "pred"), ("gt", "gt"), ("hist", "hist"),
                      ("err", "err"))}
    seen = store.fut_mask(r)
    t["mask"] = None
    if not seen.all():
        m = torch.from_numpy(seen).to(device)
        t["gt"] = torch.where(m[..., None], t["gt"], t["pred"])
        t["err"] = torch.where(m, t["err"], 0.0)
        if label == "velocity":
            m = m & torch.cat([torch.ones_like(m[:, :1]), m[:, :-1]], 1)
        t["mask"] = m
    t["label"] = t["err"][..., None] if label == "distance" else make_label(t["pred"], t["gt"], label)
    if floor is not None:
        t["floor"] = torch.from_numpy(np.ascontiguousarray(floor[r], dtype=np.float32)).to(device)
    return t


def run_module(module: SAModule, b: dict) -> torch.Tensor:
    """The module's output (N, T_f, D) on a :func:`gather_rows` batch (a hybrid reads its ``floor``)."""
    return module(b["feature"], b["pred"], b["hist"], b.get("floor"))


# -- the hybrid's floor input (residual = "floor_gbt") ------------------------------------------
def hybrid_floor(run_dir: str | Path, store: CacheStore, seed: int = 0) -> np.ndarray:
    """floor_gbt's per-step estimate (M, T_f) float64 m of every row of RUN_DIR's cache, as a hybrid's input:
    cross-fitted by record on the stage-2 training rows, the all-training-rows model elsewhere
    (:func:`satp.stages.floors.gbt_hybrid_inputs`; ``seed``: the regressors' ``random_state``, the floors
    stage's run seed). Computed once per (cache, windows, floor_gbt settings, folds, seed) and kept in
    ``RUN_DIR/sa/.floor_gbt/`` (est.npy, fold.npy, manifest.json), so every seed and variant reads the same."""
    from satp.contracts.paths import run_data_dir
    from satp.contracts.window_store import WindowStore
    from satp.engine.batches import data_hash
    from satp.io import atomic_path, manifest_matches
    from satp.stages import floors

    run_dir = Path(run_dir)
    wdir = run_data_dir(run_dir) / "windows"
    folder = RunLayout(run_dir).sa_root / ".floor_gbt"
    manifest = make_manifest("sa.floor_gbt", {"cache": cache_hash(store.path), "windows": data_hash(wdir)},
                             {"gbt": floors.GBT_STRONG_PARAMS, "folds": floors.CROSSFIT_FOLDS, "seed": seed})
    if manifest_matches(folder / "manifest.json", manifest) and (folder / "est.npy").exists():
        return np.load(folder / "est.npy")
    say(f"[sa] floor_gbt estimates for the hybrid: cross-fitting by record ({floors.CROSSFIT_FOLDS} folds at most)")
    got = floors.gbt_hybrid_inputs(store, WindowStore(wdir), seed)
    with atomic_path(folder) as tmp:
        tmp.mkdir(parents=True)
        np.save(tmp / "est.npy", got["est"])
        np.save(tmp / "fold.npy", got["fold"])
        write_json(tmp / "manifest.json", {**manifest, "folds_used": int(got["fold"].max() + 1),
                                           "fit_rows": int(len(got["fit_rows"]))})
    return got["est"]


def time_block_holdout(samples: pl.DataFrame, frac: float, hz: float, history: int, future: int) -> pl.DataFrame:
    """Per record: the last ``frac`` of the samples (by t0, s) held out, the fitted ones ending a window earlier.

    ``samples``: columns sample_id, record, t0. Returns sample_id, part ("fit" | "hold" | "gap").
    A window spans [t0 - (history - 1) / hz, t0 + future / hz]; a fitted window ends at least
    W = (history + future) / hz seconds before the first held-out window starts.
    """
    W = (history + future) / hz
    span_before, span_after = (history - 1) / hz, future / hz
    cut = (samples.group_by("record").agg(pl.col("t0").sort().get(
        (pl.len() * (1 - frac)).floor().cast(pl.Int64).clip(0, pl.len() - 1)).alias("cut")))
    return samples.join(cut, on="record").select(
        "sample_id",
        pl.when(pl.col("t0") >= pl.col("cut")).then(pl.lit("hold"))
        .when(pl.col("t0") + span_after + W <= pl.col("cut") - span_before).then(pl.lit("fit"))
        .otherwise(pl.lit("gap")).alias("part"))


def source_rows(store: CacheStore, source: str, seed: int = 0,
                samples: pl.DataFrame | None = None) -> tuple[np.ndarray, np.ndarray]:
    """-> (fit rows, validation rows) of the cache for a stage-2 ``source`` (module docstring).

    ``samples`` (source=val): the windows' samples table (sample_id, record, t0) for the time blocks;
    by default read from the run's windows (the cache's parent run).
    """
    idx = store.index
    where = store.path / "index.parquet"
    if source == "kfold":
        raise NotImplementedError(
            "source=kfold is not implemented: it needs k predictors trained on k-1 folds of the training "
            "records, whose feature spaces differ from the deployed predictor's; use source=train or val")
    if source not in SOURCES:
        raise ValueError(f"source {source!r}; expected one of {SOURCES}")
    split = idx["split"].to_numpy()
    rows = idx["row"].to_numpy()
    if source == "train":
        fit_rows, val_rows = rows[split == "train"], rows[split == "val"]
    else:
        v = split == "val"
        sids = np.unique(idx["sample_id"].to_numpy()[v])
        if len(sids) < 2:
            raise ValueError(f"{where}: source=val needs >= 2 val samples (column split), found {len(sids)}")
        meta = store.meta
        if samples is None:
            from satp.contracts.paths import run_data_dir

            samples = pl.read_parquet(run_data_dir(store.path.parent) / "windows" / "samples.parquet")
        hz = float(meta["hz"])  # the windows rate, recorded in the cache meta.json
        parts = time_block_holdout(samples.filter(pl.col("sample_id").is_in(sids.tolist()))
                                   .select("sample_id", "record", "t0"), VAL_HOLDOUT, hz,
                                   int(meta["history"]), int(meta["future"]))
        part = idx.select("sample_id").join(parts, on="sample_id", how="left")["part"].to_numpy()
        fit_rows, val_rows = rows[v & (part == "fit")], rows[v & (part == "hold")]
    for name, r in (("fit", fit_rows), ("validation", val_rows)):
        if len(r) == 0:
            raise ValueError(f"{where}: no cache rows for the {name} set of source={source} (column split)")
    return np.sort(fit_rows), np.sort(val_rows)


# -- estimates ----------------------------------------------------------------------------
@torch.no_grad()
def estimate(module: SAModule, store: CacheStore, rows: np.ndarray | None = None, batch_size: int = 8192,
             quiet: bool = True, floor: np.ndarray | None = None) -> np.ndarray:
    """Per-step error estimates est (M, T_f) float64 (metres) of cache ``rows`` (all rows when None);
    ``floor``: a hybrid's floor estimates of every cache row (:func:`hybrid_floor`)."""
    rows = np.arange(len(store)) if rows is None else np.asarray(rows)
    dev = next(module.parameters()).device
    module.eval()
    outs = []
    for s in progress(range(0, len(rows), batch_size), desc="sa estimate", disable=quiet):
        b = gather_rows(store, rows[s:s + batch_size], "distance", dev, floor)
        outs.append(step_estimates(run_module(module, b), module.cfg.label)
                    .double().cpu().numpy())
    return np.concatenate(outs) if outs else np.zeros((0, store.array("err").shape[1]))


@torch.no_grad()
def mean_loss(module: SAModule, store: CacheStore, rows: np.ndarray, batch_size: int = 8192,
              floor: np.ndarray | None = None) -> float:
    """Eq. 2 averaged over ``rows`` (metres)."""
    dev = next(module.parameters()).device
    tot = 0.0
    for s in range(0, len(rows), batch_size):
        b = gather_rows(store, rows[s:s + batch_size], module.cfg.label, dev, floor)
        tot += float(sa_loss(run_module(module, b), b["label"], b["mask"])) * len(b["err"])
    return tot / max(len(rows), 1)


def _val_sas(module: SAModule, store: CacheStore, rows: np.ndarray, floor: np.ndarray | None = None) -> float:
    """Mean of the ADE and FDE SAS (Eq. 3) over cache ``rows``; 0 when undefined."""
    from satp.eval.metrics import sas

    est = estimate(module, store, rows, floor=floor)
    ade, fde = agent_errors(np.asarray(store.array("err")[rows], dtype=np.float64))  # NaN: unobserved
    last = ~np.isnan(fde)
    v = 0.5 * (sas(ade, est.mean(1)) + sas(fde[last], est[last, -1]))
    return float(v) if np.isfinite(v) else 0.0


def summarise(est: np.ndarray, err: np.ndarray, split: np.ndarray) -> dict:
    """Per split: SAS for ADE and FDE (satp.eval.metrics.sas) and the mean est / err per step (m)."""
    try:
        from satp.eval.metrics import sas
    except ImportError:  # metrics area not present
        sas = None
    out = {}
    ade, fde = agent_errors(err)  # err NaN at unobserved steps: they never count
    for s in sorted(set(split.tolist())):
        m = split == s
        e, z = err[m], est[m]
        seen = ~np.isnan(e)
        sa, sf = scores(torch.from_numpy(z))
        last = seen[:, -1]
        rec = {"n_agents": int(m.sum()), "est_step_mean": z.mean(0).round(4).tolist(),
               "err_step_mean": (np.where(seen, e, 0.0).sum(0) / np.maximum(seen.sum(0), 1)).round(4).tolist()}
        if sas is not None and m.sum() > 1:
            rec["sas_ade"] = float(sas(ade[m], sa.numpy()))
            rec["sas_fde"] = float(sas(fde[m][last], sf.numpy()[last])) if last.sum() > 1 else float("nan")
        out[s] = rec
    return out


def _write_diag(module: SAModule | None, store: CacheStore, run_dir: Path, variant: str, pred_method: str,
                metadata: dict, est: np.ndarray | None = None, floor: np.ndarray | None = None,
                to: Path | None = None) -> dict:
    """Diagnose every cache row (or write the estimates ``est`` of all of them, in row order);
    pred_method/pred_variant from the cache meta (method/variant) when recorded; ``floor``: a hybrid's;
    ``to``: the staged path of a commit (the table's place in ``run_dir`` is still what is returned)."""
    est = estimate(module, store, floor=floor) if est is None else est
    sa, sf = scores(torch.from_numpy(est))
    index = store.index.sort("row")
    pm, pv = store.meta.get("method", pred_method), store.meta.get("variant", "default")
    path = write_diagnostics(run_dir, "sa", variant, pm, pv, index, est, sa.numpy(), sf.numpy(),
                             metadata=metadata, to=to)
    return {"diagnostics": str(path),
            "summary": summarise(est, np.asarray(store.array("err"), dtype=np.float64), index["split"].to_numpy())}


# -- load / save --------------------------------------------------------------------------


# -- stage 2 ------------------------------------------------------------------------------
def train_sa(
    run_dir: str | Path,
    fusion: str = "concat",
    estimator: str = "lstm",
    label: str = "distance",
    source: str = "train",
    epochs: int = 30,
    batch_size: int = 256,
    lr: float = 1e-3,
    seed: int = 0,
    device: str = "auto",
    step_size: int = 10,
    gamma: float = 0.5,
    config: SAConfig | None = None,
    select: str = "sas",
    frame: str = "world",
    kinematics: bool = False,
    patience: int | None = None,
    graph: bool = True,
    residual: str | None = None,
    floor_seed: int | None = None,
    min_steps: int | str | None = None,
    name_seed: bool = False,
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Train one SA variant on RUN_DIR/cache and write its diagnostics (module docstring).

    The Eq. 2 validation loss is logged every epoch; the best checkpoint is the epoch with
    the highest mean validation SAS (ADE and FDE) when ``select="sas"`` (default), or the
    lowest validation loss with ``select="loss"``. Measured on the smoke pipeline, the L1
    loss favours a near-constant early epoch (test SAS ~0) while later epochs rank errors
    well (test SAS 0.65), because the val errors' level differs from the in-sample train errors'.

    Args:
        config: module sizes (fusion/estimator/label and feature_dim/steps are set from the
            other arguments and the cache); None = the paper's.
        fusion: also ``"full"`` (beyond the paper: the whole graph feature, agent-frame history and
            prediction and kinematics into one MLP, :mod:`satp.models.sa`; with estimator ``mlp``,
            frame ``agent``, kinematics true); ``graph=False``: its zeroed-graph ablation (``-nograph``).
        min_steps: train at least this many optimiser steps (epochs past ``epochs``, early stopping
            held until then; :class:`~satp.engine.training.TrainConfig`); ``"predictor"``: the stage-1
            predictor's steps (RUN_DIR/predictor/budget.json), the fair-budget rule of issue 29.
        residual: ``"floor_gbt"`` (fusion ``full`` only; suffix ``-resid-gbt``): a *hybrid*, not a pure learned
            module: its estimate is floor_gbt's per-step estimate plus a learned correction, floor_gbt's estimate
            also an input (:mod:`satp.models.sa`). The training rows' floor estimates are cross-fitted by record
            (:func:`hybrid_floor`), every other row's come from floor_gbt fitted on all training rows.
        floor_seed: floor_gbt's ``random_state`` for a hybrid (default ``seed``; the pipeline passes the run seed,
            the floors stage's).
        name_seed: the variant's name carries ``-seed<seed>`` (:func:`satp.contracts.methods.with_seed`;
            one seed of a multi-seed run, ``[sa] seeds``).

    Returns {"variant", "skipped", "parameters", "best" (val_loss in m), "history",
    "diagnostics" (path), "summary" ({split: sas_ade, sas_fde, est/err per step}), "manifest"}.
    """
    run_dir = Path(run_dir)
    # every argument is checked before anything in RUN_DIR is touched
    dev = resolve(device)
    tcfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, step_size=step_size, gamma=gamma, seed=seed,
                       patience=patience, min_steps=resolve_min_steps(run_dir, min_steps))
    if select not in ("sas", "loss"):
        raise ValueError(f"select {select!r}; expected 'sas' or 'loss'")
    variant = with_seed(variant_name(fusion, estimator, label, source, frame=frame, kinematics=kinematics,
                                     graph=graph, residual=residual), seed if name_seed else None)
    store = CacheStore(RunLayout(run_dir).cache)
    shp = store.meta.get("shapes", {})
    T_h, F = (shp.get("graph_features") or list(store.array("graph_features").shape))[1:]
    base = (config or SAConfig()).to_dict()
    base.update(fusion=fusion, estimator=estimator, label=label, feature_dim=int(F), history=int(T_h),
                future=int(store.array("err").shape[1]), frame=frame, kinematics=kinematics, graph=graph,
                residual=residual)
    cfg = SAConfig(**base)
    chash = cache_hash(store.path)
    out = sa_dir(run_dir, variant)
    floor = None
    inputs = {"cache": chash}
    if residual is not None:
        floor_seed = seed if floor_seed is None else int(floor_seed)
        floor = hybrid_floor(run_dir, store, floor_seed)
        inputs["floor"] = hashlib.sha256(np.ascontiguousarray(floor).tobytes()).hexdigest()
    manifest = make_manifest("sa", inputs, {"variant": variant, "source": source, "sa": cfg.to_dict(),
                                            "train": tcfg.to_dict(), "select": select})
    meta = {"sa_config": cfg.to_dict(), "variant": variant, "source": source, "cache_hash": chash, "select": select,
            "cache_meta": store.meta, "git_commit": git_commit()}
    if residual is not None:
        meta["floor_seed"] = floor_seed
    diag = table_path(run_dir, "diagnostics", "sa", variant)
    seed_everything(seed)
    fit_rows, val_rows = source_rows(store, source, seed)  # raises for source kfold: before anything is touched
    est_of_best: list[np.ndarray] = []

    def work(folder: Path) -> dict:
        module = SAModule(cfg)
        norm_rows = np.sort(np.random.default_rng(seed).permutation(fit_rows)[:NORM_ROWS])
        nb = gather_rows(store, norm_rows, label, floor=floor)
        module.fit_normalisation(nb["feature"], nb["pred"], nb["label"], nb["hist"], nb.get("floor"))
        module.to(dev)
        n_params = count_parameters(module)
        if not quiet:
            say(f"[sa {variant}] module parameters: {n_params:,}; fit rows {len(fit_rows)}, val rows "
                f"{len(val_rows)}")

        def loss_fn(m: SAModule, rows) -> torch.Tensor:
            b = gather_rows(store, rows, label, dev, floor)
            return sa_loss(run_module(m, b), b["label"], b["mask"])

        def val_fn(m: SAModule) -> dict:
            rec = {"val_loss": mean_loss(m, store, val_rows, floor=floor)}
            if select == "sas":
                rec["val_neg_sas"] = -_val_sas(m, store, val_rows, floor)
            return rec

        res = fit(module, IndexDataset(fit_rows), loss_fn, val_fn, folder, tcfg,
                  metric="val_neg_sas" if select == "sas" else "val_loss",
                  params=list(module.parameters()), meta=meta, desc=f"sa {variant}", quiet=quiet,
                  val_rows=len(val_rows))
        w = distributed.world()
        faults.point(f"sa.trained:rank{w[0] if w else 0}")  # a test holds a rank here: the commit must wait for it
        est_of_best.append(estimate(load_sa(run_dir, variant, device, folder=folder), store, floor=floor))
        if distributed.is_main():
            write_json(folder / "config.json", {k: v for k, v in meta.items() if k != "git_commit"})
        return {"variant": variant, "parameters": n_params, "best": res["best"], "history": res["history"],
                "epochs_run": res["epochs_run"], "fit_rows": int(len(fit_rows)), "val_rows": int(len(val_rows)),
                "best_checkpoint_hash": file_hash(folder / "best.pt"), "diagnostics": str(diag),
                "summary": summarise(est_of_best[0], np.asarray(store.array("err"), dtype=np.float64),
                                     store.index.sort("row")["split"].to_numpy())}

    # trains beside the old module (RUN_DIR/sa/.<variant>.new/, resumable); it replaces sa/<variant>/ when done,
    # and its diagnostics replace the old module's in the same commit (a reader sees the old module with its
    # table or the new one with its own; a folder of an older version without them gets them on the rerun)
    written: dict = {}

    def new_outputs(stage: Path) -> dict:
        def write(to: Path) -> None:
            written.update(_write_diag(None, store, run_dir, variant, "predictor", _prov(variant, chash, stage, seed),
                                       est=est_of_best[0], to=to))
        return {diag: write}

    result = train_or_skip(out, manifest, force, work, tcfg, lambda: [diag],
                           stale_meta=(meta, ("sa_config", "cache_hash", "source", "select")), require="best.pt",
                           new_outputs=new_outputs)
    if not distributed.is_main():  # under torchrun: rank 0 writes the diagnostics
        return {**result, "manifest": str(out / "manifest.json")}
    if result["skipped"]:
        if not Path(result.get("diagnostics", "")).exists():
            result.update(_write_diag(load_sa(run_dir, variant, device), store, run_dir, variant, "predictor",
                                      _prov(variant, chash, out, seed), floor=floor))
        return {**result, "manifest": str(out / "manifest.json")}
    result.update(written)
    return {**result, "manifest": str(out / "manifest.json")}


def _prov(variant: str, chash: str, ckpt_dir: Path, seed: int) -> dict:
    return {"variant": variant, "cache_hash": chash, "seed": seed,
            "checkpoint_hash": file_hash(ckpt_dir / "best.pt"), "git_commit": git_commit()}


def diagnose_sa(run_dir: str | Path, variant: str = SA_DEFAULT, device: str = "auto") -> dict:
    """(Re)write RUN_DIR/diagnostics/sa__<variant>.parquet from a trained variant's best checkpoint.

    Two-stage variants read RUN_DIR/cache (pred_method predictor); joint ones RUN_DIR/joint/cache
    (pred_method joint). Returns {"diagnostics": path, "summary": {split: ...}}.
    """
    run_dir = Path(run_dir)
    joint = parse_variant(variant)["joint"]
    cdir = RunLayout(run_dir).sa(variant) / "cache" if joint else RunLayout(run_dir).cache
    return diagnose_cache(run_dir, variant, cdir, run_dir, device)


def diagnose_cache(run_dir: str | Path, variant: str, cache_dir: str | Path, out_run_dir: str | Path,
                   device: str = "auto") -> dict:
    """Inference only: a trained variant of ``run_dir`` on any stage-1 cache, nothing trained or written in run_dir.

    Loads the variant's best checkpoint (RUN_DIR/sa/<variant>/ or, for ``-joint``, RUN_DIR/joint/),
    estimates the error (m) at every future step of every row of ``cache_dir`` and writes
    OUT_RUN_DIR/diagnostics/sa__<variant>.parquet (pred_method / pred_variant from the cache's meta).
    :func:`diagnose_sa` is this with the run's own cache and out_run_dir = run_dir.
    Returns {"diagnostics": path, "summary": {split: sas_ade, sas_fde, est/err per step}}.
    """
    run_dir, cdir = Path(run_dir), Path(cache_dir)
    joint = parse_variant(variant)["joint"]
    ckdir = RunLayout(run_dir).sa(variant) if joint else sa_dir(run_dir, variant)
    store = CacheStore(cdir)
    ck = load_checkpoint(ckdir / "best.pt") if (ckdir / "best.pt").exists() else None
    seed = ck["train_config"]["seed"] if ck is not None else 0
    module = load_sa(run_dir, variant, device)
    floor = None
    if module.cfg.residual:
        floor = _floor_for(run_dir, store, out_run_dir, (ck or {}).get("meta", {}).get("floor_seed", seed))
    return _write_diag(module, store, Path(out_run_dir), variant, "joint" if joint else "predictor",
                       _prov(variant, cache_hash(cdir), ckdir, seed), floor=floor)


def _floor_for(run_dir: str | Path, store: CacheStore, out_run_dir: str | Path, seed: int) -> np.ndarray:
    """A hybrid's floor input for every row of ``store``: RUN_DIR's own cache -> :func:`hybrid_floor`; another
    cache (``satp assess``: OUT_RUN_DIR's, its windows beside it) -> RUN_DIR's floor_gbt, fitted on its stage-2
    training rows (the floors stage's kept models when they match, else fitted again;
    :func:`satp.stages.floors.gbt_on_new_rows`), never on the new data."""
    from satp.contracts.paths import run_data_dir
    from satp.contracts.window_store import WindowStore
    from satp.stages.floors import gbt_on_new_rows

    own = CacheStore(RunLayout(run_dir).cache)
    if Path(store.path).resolve() == Path(own.path).resolve():
        return hybrid_floor(run_dir, own, seed)
    return gbt_on_new_rows(run_dir, store, WindowStore(run_data_dir(out_run_dir) / "windows"), seed)


def remove_sa(run_dir: str | Path, variant: str) -> None:
    """Delete RUN_DIR/sa/<variant> (tests and --force flows)."""
    shutil.rmtree(sa_dir(run_dir, variant), ignore_errors=True)


# -- single-stage (joint) training, Table IV ------------------------------------------------


