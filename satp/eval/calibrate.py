r"""From estimates to guarantees: conformal error bounds, failure alarms and scenario slices of a run.

``calibrate(RUN_DIR)`` reads ``RUN_DIR/predictions`` and ``RUN_DIR/diagnostics``
(every diagnostic names the trajectory it diagnoses in ``pred_method`` /
``pred_variant``; joined on ``(sample_id, slot, step)``), fits on the
``calib`` split and applies to the ``test`` split, for every method and
variant present (self-awareness variants and every baseline) plus the
**constant-radius conformal** floor (``method = "constant"``, estimate
:math:`\hat e \equiv 1`) around every trajectory in ``predictions``
(``variant`` names the trajectory: ``predictor``, ``cv``, ``mu``, ...).

Calibration data
    The calib split must be disjoint from both training stages. Before
    anything is fitted, :func:`check_calibration_rows` refuses a
    ``calib_split`` that a trainer of the run learned from or selected on
    (the predictor, the joint model and the baselines use train and val;
    a self-awareness variant its recorded ``source``: train and val, or val),
    and any calib row whose window overlaps, in the split plan the predictor
    recorded when it was trained (``predictor/config.json`` ->
    ``windows_meta``), a record or time block of a training split.

Which calibration rows a test dataset gets
    A dataset with calib rows of its own is calibrated on them (exchangeable,
    in distribution: the guarantee holds). A test-only dataset (the
    INTERACTION shift set) gets the calib rows of every dataset that has them
    and is marked ``shift = true``: **the conformal guarantee does not hold
    under distribution shift**; its coverage is an empirical check only.

Test sets
    Every table is computed per test set (column ``test_set``), the grouping
    ``satp evaluate`` wrote to ``RUN_DIR/test_sets.parquet``
    (:mod:`satp.eval.test_sets`; without it one set per dataset). A test set
    gets the calibration rows of its dataset (above). It is marked
    ``shift = true`` when its dataset has no calib rows of its own, and also
    when none of its windows shares a location with a calibration window (a
    new intersection of a dataset calibrated elsewhere; the locations come
    from ``DATA_DIR/windows/samples.parquet``). In the real benchmark the calib
    split is GL recordings: the GL test set is in distribution, the EP0 set
    (dataset ``interaction`` too) is a shift set.

Bounds (:mod:`satp.eval.conformal`)
    Normalised split conformal with score :math:`e(t) / \max(\hat e(t), \varepsilon)`
    in the modes ``per_step`` (one quantile per step), ``joint`` (one quantile
    of the agent's maximum score: the tube :math:`r(t) = Q\,\hat e(t)` covers the
    whole future at once) and ``bonferroni`` (per step at ``alpha / T``). The
    quantile is the exact order statistic ``k = ceil((n+1)(1-alpha))``,
    infinite when ``k > n``. Calibration ``global`` (one quantile for all
    agents) and ``mondrian`` (one per agent group).

Failure alarms (:mod:`satp.eval.alarms`)
    **Positive class = failure.** ``failure="fde"`` (default): FDE >
    ``failure_threshold`` metres (2 m, Argoverse's miss threshold; a dict
    ``{agent_group: m, "default": m}`` sets it per group), alarm score
    ``score_fde``; ``"step"``: :math:`e(t) > \tau_t` at any step, with
    ``step_tau`` (T,) metres or by default :math:`\tau_t` =
    ``failure_threshold`` :math:`\cdot\, t / T`, alarm score
    :math:`\max_t \hat e(t)/\tau_t`; ``"top"``: the ``top_p`` fraction of FDEs
    (within each split, and within each group when ``failure_per_group``),
    alarm score ``score_fde``. Recall = flagged failures / failures; false-alarm
    rate = flagged non-failures / non-failures; the operating threshold is the
    highest one with calib recall >= ``recall`` (95 %), chosen on the
    calibration rows of the same group and applied to test.

Slices (:mod:`satp.eval.slices`)
    Per slice (``all``; ``agent_group``; SinD ``crossing`` and ``violation``
    of the track; window ``maneuver`` from the true future) and method: n
    windows, agents and tracks, ADE / FDE of the diagnosed trajectory, SAS of
    ``score_fde`` against FDE with a 95 % bootstrap CI over tracks, failure rate
    and AUROC, and joint coverage / mean radius at ``slice_alpha`` with the
    global quantile and with a Mondrian quantile fitted on the slice's own
    calibration rows. ``few_tracks``: fewer than :data:`MIN_TRACKS` = 30 test
    tracks; ``few_calib``: fewer than ``1/alpha - 1`` calibration rows (the
    Mondrian quantile is infinite).

Outputs (schemas ``bounds``, ``coverage``, ``alarms``, ``slices`` in
``schemas/*.json``): ``RUN_DIR/bounds.parquet`` (test rows; ``alpha`` in
``bounds_alphas``; global calibration), ``RUN_DIR/coverage.parquet``,
``RUN_DIR/alarms.parquet``, ``RUN_DIR/slices.parquet`` and
``RUN_DIR/calibrate.manifest.json`` (inputs and parameters: a matching
manifest skips the work).
"""

from __future__ import annotations

import math
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout, RunLayout
from satp.eval import metrics as M
from satp.contracts.agents import AGENT_GROUPS
from satp.commit import Commit, settle
from satp.contracts.paths import run_data_dir
from satp.eval import alarms as A
from satp.eval import conformal as C
from satp.eval import test_sets as TS
from satp.eval.evaluate import scan_tables
from satp.eval.slices import SLICE_KINDS, sas_cluster_bootstrap, slice_labels
from satp.io import file_hash, make_manifest, manifest_matches, read_json, tree_hash, write_json, write_parquet
from satp.contracts.schemas import load as load_schema
from satp.data.splits import TRAINING_SPLITS, overlaps_splits

__all__ = ["calibrate", "load_rows", "check_calib_split", "check_calibration_rows", "trainer_splits", "summary", "TABLES"]

DEFAULT_ALPHAS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5)
BOUNDS_ALPHAS = (0.1, 0.2)
FAILURES = ("fde", "step", "top")
CONSTANT = "constant"
MIN_TRACKS = 30
TABLES = ("bounds", "coverage", "alarms", "slices")
MANIFEST_NAME = "calibrate.manifest.json"
_JOIN = ["sample_id", "slot", "step"]
_AGENT = ["split", "dataset", "test_set", "sample_id", "slot"]


# ---------------------------------------------------------------- training splits


def trainer_splits(run_dir: str | Path) -> dict[str, tuple[str, ...]]:
    """``{trainer: splits it learned from or selected on}`` for every trainer found in ``RUN_DIR``."""
    run = Path(run_dir)
    out: dict[str, tuple[str, ...]] = {}
    if (RunLayout(run).predictor).is_dir():
        out["predictor"] = TRAINING_SPLITS  # fits on train, best epoch on val (satp.stages.predictor)
    for cfg in sorted((RunLayout(run).sa_root).glob("*/config.json")):
        source = read_json(cfg).get("source", "train")
        out[f"sa/{cfg.parent.name}"] = ("val",) if source == "val" else TRAINING_SPLITS
    if (RunLayout(run).joint).is_dir():
        out["joint"] = TRAINING_SPLITS
    for d in RunLayout(run).joint_seed_dirs():  # [joint] seeds: RUN_DIR/joint-seed<k>, trained like joint/
        out[d.name] = TRAINING_SPLITS
    for b in sorted(p for p in (RunLayout(run).baselines).glob("*") if p.is_dir()):
        out[f"baselines/{b.name}"] = TRAINING_SPLITS  # mc_dropout is the predictor itself
    return out


def check_calib_split(run_dir: str | Path, calib_split: str) -> dict[str, tuple[str, ...]]:
    """Refuse a ``calib_split`` that a trainer of the run learned from or selected on; return the trainers."""
    run = Path(run_dir)
    trained = trainer_splits(run)
    users = [t for t, sp in trained.items() if calib_split in sp]
    if users:
        raise ValueError(
            f"calibrate: split {calib_split!r} was used to train or select {', '.join(users)} "
            f"({run}); conformal bounds and alarm thresholds need rows no training stage saw: give the windows a "
            f"calib split ([windows.splits] records = {{ REC = \"calib\" }}, fractions.calib, or a time-block split) "
            f"and calibrate on it (calib_split='calib')")
    return trained


def check_calibration_rows(run_dir: str | Path, calib_agents: pl.DataFrame, calib_split: str,
                           data_dir: str | Path | None) -> None:
    """Refuse to calibrate on rows a trainer of the run learned from (see the module docstring).

    ``calib_agents``: columns dataset, record, sample_id, slot, track_id of the calibration rows.
    Raises ValueError naming the trainer, split or records.
    """
    run = Path(run_dir)
    trained = check_calib_split(run, calib_split)
    cfg = RunLayout(run).predictor / "config.json"
    if not cfg.exists() or calib_agents.height == 0:
        return
    meta = read_json(cfg).get("windows_meta") or {}
    splits = set().union(*trained.values()) if trained else set(TRAINING_SPLITS)
    recs = calib_agents.select("dataset", "record").unique().sort("dataset", "record").rows()
    blocked = [r for r in recs if (meta.get("assignment") or {}).get(f"{r[0]}/{r[1]}") == "time_block"]
    bad: list[str] = []
    for ds, rec in recs:
        if (ds, rec) not in blocked and overlaps_splits(meta, ds, rec, [0.0], [0.0], splits)[0]:
            bad.append(f"{ds}/{rec} (whole record: {meta['assignment'][f'{ds}/{rec}']})")
    if blocked:
        wdir = DataLayout(data_dir).windows if data_dir is not None else None
        if wdir is None or not (wdir / "index.parquet").exists():
            raise ValueError(f"calibrate: the predictor was trained on time-block splits of {blocked}; without the "
                             f"windows folder the calib rows cannot be checked against them")
        idx = pl.read_parquet(wdir / "index.parquet", columns=["sample_id", "slot", "record", "track_id", "t0"])
        j = calib_agents.join(idx.with_columns(pl.col("slot").cast(pl.Int16)), on=["sample_id", "slot"],
                              how="left", suffix="_w")
        stale = j.filter(pl.col("t0").is_null() | (pl.col("record") != pl.col("record_w"))
                         | (pl.col("track_id") != pl.col("track_id_w")))
        if stale.height:
            raise ValueError(f"calibrate: {stale.height} calib rows do not match {wdir / 'index.parquet'} (windows "
                             f"rebuilt since the diagnostics were written); re-run the pipeline")
        hz, H, F = float(meta.get("hz", 2.0)), int(meta.get("history", 6)), int(meta.get("future", 6))
        for ds, rec in blocked:  # per record
            t0 = j.filter((pl.col("dataset") == ds) & (pl.col("record") == rec))["t0"].to_numpy()
            hit = overlaps_splits(meta, ds, rec, t0 - (H - 1) / hz, t0 + F / hz, splits)
            if hit.any():
                bad.append(f"{ds}/{rec} ({int(hit.sum())} rows in time blocks of {sorted(splits)})")
    if bad:
        raise ValueError(
            f"calibrate: calib rows overlap data the predictor was trained on, in the split plan it recorded "
            f"({cfg}): {'; '.join(bad)}. The windows were re-split after training; retrain (satp run) or "
            f"calibrate on rows held out from training")


# ---------------------------------------------------------------- loading


def load_rows(run_dir: str | Path, splits: tuple[str, ...]) -> pl.DataFrame:
    """Per-step rows of ``splits`` for every diagnostic and the constant-radius floor of every trajectory.

    Columns: method, variant, pred_method, pred_variant, split, dataset, test_set, record, track_id,
    sample_id, slot, agent_group, step, est, score_fde, err (m), fde (m); a test row appears once per test
    set of its window (``RUN_DIR/test_sets.parquet``; without it ``test_set = dataset``), other rows have
    ``test_set = dataset``. Raises ValueError naming a diagnostic whose trajectory rows are missing.
    """
    run = Path(run_dir)
    keep = pl.col("split").is_in(list(splits))
    pred = (scan_tables(run, "predictions", "predictions").filter(keep)
            .select(pl.col("method").alias("pred_method"), pl.col("variant").alias("pred_variant"), "split",
                    "dataset", "record", "track_id", *_JOIN, "agent_group", "err", "fde")).collect()
    pkeys = ["pred_method", "pred_variant", *_JOIN]
    dup = pred.group_by(pkeys).len().filter(pl.col("len") > 1)
    if dup.height:
        raise ValueError(f"{run / 'predictions'}: {dup.height} duplicated (method, variant, sample_id, slot, step) "
                         f"key(s), first: {dup.sort(pkeys).row(0)[:-1]}")
    pred = TS.attach(pred, TS.read(run))  # one copy of a test row per test set of its window
    diag = (scan_tables(run, "diagnostics", "diagnostics").filter(keep)
            .select("method", "variant", "pred_method", "pred_variant", *_JOIN, "est", "score_fde")).collect()
    joined = diag.join(pred, on=pkeys, how="left")
    missing = joined.filter(pl.col("record").is_null())  # err is null at an unobserved step
    if missing.height:
        f = missing.sort(["method", "variant", *_JOIN]).row(0, named=True)
        raise ValueError(f"{run / 'diagnostics'}: {missing.height} row(s) have no trajectory in predictions; first: "
                         f"method={f['method']} variant={f['variant']} needs pred_method={f['pred_method']} "
                         f"pred_variant={f['pred_variant']} sample_id={f['sample_id']} slot={f['slot']}")
    label = pl.when(pl.col("pred_variant") == "default").then(pl.col("pred_method")).otherwise(
        pl.format("{}:{}", "pred_method", "pred_variant"))
    const = pred.with_columns(pl.lit(CONSTANT).alias("method"), label.alias("variant"), pl.lit(1.0).alias("est"),
                              pl.lit(1.0).alias("score_fde"))
    cols = ["method", "variant", "pred_method", "pred_variant", "split", "dataset", "test_set", "record", "track_id",
            "sample_id", "slot", "agent_group", "step", "est", "score_fde", "err", "fde"]
    return pl.concat([joined.select(cols), const.select(cols)])


def _cells(rows: pl.DataFrame) -> list[dict[str, Any]]:
    """One dict per (method, variant): agent frame (one row per agent) and err / est (n, T) arrays."""
    out = []
    rows = rows.sort(["method", "variant", *_AGENT, "step"])
    for (m, v), g in rows.partition_by(["method", "variant"], as_dict=True, maintain_order=True).items():
        T = int(g["step"].max())
        agg = g.group_by(_AGENT, maintain_order=True).agg(
            pl.col("record", "track_id", "agent_group", "pred_method", "pred_variant", "score_fde", "fde").first(),
            pl.col("err"), pl.col("est"), pl.col("step"))
        bad = agg.filter(pl.col("step").list.len() != T)
        if bad.height:
            r = bad.row(0, named=True)
            raise ValueError(f"{m}/{v}: {bad.height} agent(s) without all {T} future steps; first sample_id "
                             f"{r['sample_id']} slot {r['slot']}")
        err = agg["err"].list.to_array(T).to_numpy().astype(np.float64)
        if np.isnan(err).any():  # null err: a future step the windows did not observe (target_policy t0)
            r = agg.filter(pl.Series(np.isnan(err).any(1))).row(0, named=True)
            raise ValueError(f"{m}/{v}: {int(np.isnan(err).any(1).sum())} agent(s) with unobserved future steps "
                             f"(windows built with target_policy t0; first sample_id {r['sample_id']} slot "
                             f"{r['slot']}): conformal bounds and alarms need whole futures; calibrate a "
                             "target_policy full run")
        est = agg["est"].list.to_array(T).to_numpy().astype(np.float64)
        out.append({"method": m, "variant": v, "pred_method": agg["pred_method"][0],
                    "pred_variant": agg["pred_variant"][0], "agents": agg.drop("err", "est", "step"),
                    "err": err, "est": est})
    return out


# ---------------------------------------------------------------- failure labels


def _thresholds(groups: np.ndarray, failure_threshold) -> np.ndarray:
    """Per-agent failure threshold (metres) from a number or ``{group: m, "default": m}``."""
    if isinstance(failure_threshold, dict):
        bad = sorted(set(failure_threshold) - set(AGENT_GROUPS) - {"default"})
        if bad:
            raise ValueError(f"failure_threshold: unknown group(s) {bad}; expected {list(AGENT_GROUPS)} or 'default'")
        default = float(failure_threshold.get("default", 2.0))
        out = np.full(groups.shape, default)
        for g, t in failure_threshold.items():  # per group
            out[groups == g] = float(t)
        return out
    return np.full(groups.shape, float(failure_threshold))


def failure_labels(cell: dict, sel: np.ndarray, failure: str, failure_threshold, step_tau, top_p: float,
                   per_group: bool) -> tuple[np.ndarray, np.ndarray]:
    """(failed (n,), alarm score (n,)) of the agents ``sel`` of a cell (module docstring)."""
    a = cell["agents"].filter(pl.Series(sel))
    groups = a["agent_group"].to_numpy().astype(str)
    err, est = cell["err"][sel], cell["est"][sel]
    if failure == "fde":
        return A.label_fde(err[:, -1], _thresholds(groups, failure_threshold)), a["score_fde"].to_numpy()
    if failure == "top":
        return A.label_top(err[:, -1], top_p, groups if per_group else None), a["score_fde"].to_numpy()
    T = err.shape[1]
    if step_tau is not None:
        tau = np.broadcast_to(np.asarray(step_tau, dtype=np.float64), (len(groups), T))
    else:
        tau = _thresholds(groups, failure_threshold)[:, None] * (np.arange(1, T + 1) / T)[None, :]
    failed = (err > tau).any(axis=1)
    return failed, (est / tau).max(axis=1) if len(groups) else np.zeros(0)


def _failure_name(failure: str, failure_threshold, step_tau, top_p: float, per_group: bool) -> str:
    if failure == "top":
        return f"top {100 * top_p:g}% FDE{' per group' if per_group else ''}"
    thr = (", ".join(f"{k} {v:g} m" for k, v in sorted(failure_threshold.items()))
           if isinstance(failure_threshold, dict) else f"{float(failure_threshold):g} m")
    if failure == "fde":
        return f"FDE > {thr}"
    return f"e(t) > {list(step_tau)} m" if step_tau is not None else f"e(t) > ({thr}) * t/T"


# ---------------------------------------------------------------- tables


def _nan_none(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _seed(seed: int, key: tuple) -> int:
    crc = zlib.crc32("|".join(map(str, key)).encode())
    return int(np.random.SeedSequence([seed, crc]).generate_state(1)[0])


def _seed_key(base: dict) -> tuple:
    """The bootstrap key of a row's ``base``: its values with the test set in the dataset's place (so a run
    with one test set per dataset draws what it drew before test sets existed)."""
    return (base["test_set"], *(v for k, v in base.items() if k not in ("dataset", "test_set")))


def _test_sets(tset: np.ndarray, ds: np.ndarray) -> list[tuple[str, str]]:
    """(test set, its dataset) of the test agents, sorted by test set."""
    return sorted(set(zip(tset.tolist(), ds.tolist())))


def _sources(cal_ds: np.ndarray, test_datasets: list[str]) -> dict[str, tuple[np.ndarray, bool]]:
    """Test dataset -> (mask of the calib rows used, shift): its own calib rows, else all (shift)."""
    have = set(cal_ds.tolist())
    return {d: ((cal_ds == d), False) if d in have else (np.ones(len(cal_ds), dtype=bool), True)
            for d in test_datasets}


def _coverage_rows(cell, sel_c, sel_t, shift, alphas, modes, eps, base, n_boot: int = 200,
                   seed: int = 0) -> list[dict]:
    err_c, est_c, err_t, est_t = cell["err"][sel_c], cell["est"][sel_c], cell["err"][sel_t], cell["est"][sel_t]
    g_c = cell["agents"]["agent_group"].to_numpy()[sel_c].astype(str)
    g_t = cell["agents"]["agent_group"].to_numpy()[sel_t].astype(str)
    a_t = cell["agents"].filter(pl.Series(sel_t))
    # the bootstrap's clusters (tracks) as integer codes in the labels' sorted order, once: the same clusters in the
    # same order as the "record/track_id" strings, without sorting strings for each of the rows below
    track = np.unique((a_t["record"] + "/" + a_t["track_id"]).to_numpy(), return_inverse=True)[1].reshape(-1)
    groups = [g for g in AGENT_GROUPS if (g_t == g).any()]
    masks = {"all": np.ones(len(g_t), bool), **{g: g_t == g for g in groups}}
    err_g = {g: err_t[m] for g, m in masks.items()}
    track_g = {g: track[m] for g, m in masks.items()}
    n_cal_g = {g: len(g_c) if g == "all" else int((g_c == g).sum()) for g in masks}
    rows = []
    for alpha in alphas:
        for mode in modes:
            q = C.fit_bounds(err_c, est_c, alpha, mode, eps)
            r_glob = C.radius(est_t, q, eps)
            qm = C.fit_mondrian(err_c, est_c, g_c, alpha, mode, eps) if len(g_c) else {}
            r_mond = C.radius_mondrian(est_t, g_t, qm, eps, missing="inf")
            for calib, r in (("global", r_glob), ("mondrian", r_mond)):
                for g, m in masks.items():
                    n_cal = len(g_c) if calib == "global" else n_cal_g[g]
                    r_g = r[m]
                    fin = np.isfinite(r_g)
                    # the calibration fixed, the test tracks resampled: how much the coverage moves with them
                    lo, hi = M.cluster_mean_ci(np.all(err_g[g] <= r_g, axis=1).astype(float), track_g[g], n_boot,
                                               _seed(seed, (*_seed_key(base), alpha, mode, calib, g)))
                    rows.append({**base, "agent_group": g, "alpha": float(alpha), "mode": mode, "calibration": calib,
                                 "shift": shift, "n_calib": n_cal, **C.coverage(err_g[g], r_g),
                                 "joint_coverage_lo": _nan_none(lo), "joint_coverage_hi": _nan_none(hi),
                                 "inf_fraction": float(1.0 - fin.mean()) if fin.size else 0.0,
                                 "mean_finite_radius": float(r_g[fin].mean()) if fin.any() else None})
    return rows


def _alarm_rows(cell, sel_c, sel_t, shift, failed_c, score_c, failed_t, score_t, recall, budget, base) -> list[dict]:
    g_c = cell["agents"]["agent_group"].to_numpy()[sel_c].astype(str)
    g_t = cell["agents"]["agent_group"].to_numpy()[sel_t].astype(str)
    rows = []
    for g in ("all", *[g for g in AGENT_GROUPS if (g_t == g).any()]):
        mt = np.ones(len(g_t), bool) if g == "all" else g_t == g
        mc = np.ones(len(g_c), bool) if g == "all" else g_c == g
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # one-class groups give NaN by design
            fm = A.failure_metrics(score_t[mt], failed_t[mt], recall, budget)
            thr = A.threshold_for_recall(score_c[mc], failed_c[mc], recall) if mc.any() else float("nan")
            op = A.apply_threshold(score_t[mt], failed_t[mt], thr)
        rows.append({**base, "agent_group": g, "shift": shift, "n": fm["n"], "n_failed": fm["n_failed"],
                     "base_rate": _nan_none(fm["base_rate"]), "auroc": _nan_none(fm["auroc"]),
                     "aupr": _nan_none(fm["aupr"]), "fpr_at_recall": _nan_none(fm["fpr_at_recall"]),
                     "recall_at_budget": _nan_none(fm["recall_at_budget"]), "target_recall": float(recall),
                     "budget": float(budget), "n_calib": int(mc.sum()), "n_calib_failed": int(failed_c[mc].sum()),
                     "threshold": _nan_none(thr), "test_recall": _nan_none(op["recall"]),
                     "test_false_alarm_rate": _nan_none(op["false_alarm_rate"]),
                     "test_alarm_rate": _nan_none(op["alarm_rate"]), "test_precision": _nan_none(op["precision"])})
    return rows


def _slice_rows(cell, labels, sel_c, sel_t, shift, failed_c, failed_t, alpha, eps, n_boot, seed, base) -> list[dict]:
    ag = cell["agents"]
    lab_c, lab_t = labels.filter(pl.Series(sel_c)), labels.filter(pl.Series(sel_t))
    err_c, est_c, err_t, est_t = cell["err"][sel_c], cell["est"][sel_c], cell["err"][sel_t], cell["est"][sel_t]
    a_t = ag.filter(pl.Series(sel_t))
    score_t = a_t["score_fde"].to_numpy()
    q_glob = C.fit_bounds(err_c, est_c, alpha, "joint", eps)
    r_glob = C.radius(est_t, q_glob, eps)
    track = (a_t["record"] + "/" + a_t["track_id"]).to_numpy()
    sample = a_t["sample_id"].to_numpy()
    fde, ade = err_t[:, -1], err_t.mean(axis=1)
    n_min = min_calibration_rows(alpha)
    rows = []
    for kind in SLICE_KINDS:
        vt = np.full(len(sample), "all", dtype=object) if kind == "all" else lab_t[kind].to_numpy()
        vc = np.full(len(err_c), "all", dtype=object) if kind == "all" else lab_c[kind].to_numpy()
        values = sorted({v for v in vt.tolist() if v is not None})
        for val in values:  # per slice
            m, mc = vt == val, vc == val
            n_tr = len(np.unique(track[m]))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # undefined SAS / one-class AUROC are null
                sas = M.sas(fde[m], score_t[m]) if m.sum() > 1 else float("nan")
                lo, hi = sas_cluster_bootstrap(fde[m], score_t[m], track[m], n_boot,
                                               _seed(seed, (*_seed_key(base), kind, val)))
                auroc = A.auroc(score_t[m], failed_t[m])
            q_m = C.fit_bounds(err_c[mc], est_c[mc], alpha, "joint", eps)
            cg = C.coverage(err_t[m], r_glob[m])
            cm = C.coverage(err_t[m], C.radius(est_t[m], q_m, eps))
            n_cal = int(mc.sum())
            flags = []
            if n_tr < MIN_TRACKS:
                flags.append(f"fewer than {MIN_TRACKS} tracks ({n_tr})")
            if n_cal < n_min:
                flags.append(f"fewer than {n_min} calibration rows ({n_cal}): Mondrian quantile infinite")
            rows.append({**base, "shift": shift, "slice_kind": kind, "slice": str(val), "alpha": float(alpha),
                         "mode": "joint", "n_windows": int(len(np.unique(sample[m]))), "n_agents": int(m.sum()),
                         "n_tracks": n_tr, "ade": float(ade[m].mean()), "fde": float(fde[m].mean()),
                         "sas_fde": _nan_none(sas), "sas_fde_lo": _nan_none(lo), "sas_fde_hi": _nan_none(hi),
                         "failure_rate": float(failed_t[m].mean()), "auroc": _nan_none(auroc), "n_calib": n_cal,
                         "coverage_global": cg["joint_coverage"], "coverage_mondrian": cm["joint_coverage"],
                         "radius_global": cg["mean_radius"], "radius_mondrian": cm["mean_radius"],
                         "few_tracks": n_tr < MIN_TRACKS, "few_calib": n_cal < n_min, "flag": "; ".join(flags)})
    return rows


def min_calibration_rows(alpha: float) -> int:
    """Smallest n with a finite conformal quantile at ``alpha`` (k = ceil((n+1)(1-alpha)) <= n; 9 at 0.1)."""
    ns = np.arange(0, int(math.ceil(2.0 / alpha)) + 2)
    return int(ns[C.conformal_rank(ns, alpha) <= ns][0])


def _bounds_frames(cell, sel_t, sel_c, alphas, modes, eps: float, key: tuple) -> list[tuple[tuple, pl.DataFrame]]:
    """bounds.parquet's rows of one cell and test set: ((method, variant, alpha, mode, *key), frame) per level and
    mode, each frame one row per (test agent, step) in the cell's agent order."""
    a = cell["agents"].filter(pl.Series(sel_t))
    T = cell["est"].shape[1]
    rep = lambda c: np.repeat(a[c].to_numpy(), T)  # noqa: E731
    agents = pl.DataFrame({
        "sample_id": rep("sample_id"), "slot": rep("slot"), "step": np.tile(np.arange(1, T + 1, dtype=np.int8), len(a)),
        "dataset": rep("dataset"), "test_set": rep("test_set"), "split": rep("split"), "agent_group": rep("agent_group"),
        "method": cell["method"], "variant": cell["variant"]})
    err_c, est_c, est_t = cell["err"][sel_c], cell["est"][sel_c], cell["est"][sel_t]
    out = []
    for alpha in alphas:
        for mode in modes:
            r = C.radius(est_t, C.fit_bounds(err_c, est_c, alpha, mode, eps), eps)
            out.append(((cell["method"], cell["variant"], float(alpha), mode, *key), agents.with_columns(
                alpha=pl.lit(float(alpha)), mode=pl.lit(mode), radius=pl.Series(r.ravel()))))
    return out


def _table(name: str, rows: list[dict] | pl.DataFrame, sort: list[str]) -> pl.DataFrame:
    schema = load_schema(name)
    df = rows if isinstance(rows, pl.DataFrame) else pl.DataFrame(rows, schema=schema.polars_schema(), strict=False)
    df = schema.conform(df).sort(sort)
    schema.validate(df, source=name)
    return df


# ---------------------------------------------------------------- entry point


def _inputs(run: Path, data_dir: Path | None) -> dict[str, str]:
    files = sorted((RunLayout(run).predictions).glob("*.parquet")) + sorted((RunLayout(run).diagnostics).glob("*.parquet"))
    files += [RunLayout(run).predictor / "config.json"] + sorted((RunLayout(run).sa_root).glob("*/config.json"))
    files += [RunLayout(run).test_sets]  # the test sets satp evaluate defined (absent: one per dataset)
    out = {str(f.relative_to(run)): file_hash(f) for f in files if f.exists()}
    if data_dir is not None:
        for name in ("vehicle_meta",):
            if (data_dir / name).is_dir():
                out[f"data:{name}"] = tree_hash(data_dir / name)
        w = DataLayout(data_dir).windows / "manifest.json"
        if w.exists():
            out["data:windows"] = str(read_json(w).get("key"))
    return out


def _read_outputs(run: Path) -> dict[str, pl.DataFrame]:
    return {t: pl.read_parquet(run / f"{t}.parquet") for t in TABLES}


def calibrate(
    run_dir: str | Path,
    alphas: tuple[float, ...] | list[float] = DEFAULT_ALPHAS,
    modes: tuple[str, ...] | list[str] = C.MODES,
    bounds_alphas: tuple[float, ...] | list[float] = BOUNDS_ALPHAS,
    failure: str = "fde",
    failure_threshold: float | dict[str, float] = 2.0,
    step_tau: list[float] | None = None,
    top_p: float = 0.1,
    failure_per_group: bool = False,
    recall: float = 0.95,
    budget: float = 0.05,
    slice_alpha: float = 0.1,
    eps: float = 1e-3,
    n_boot: int = 200,
    seed: int = 0,
    calib_split: str = "calib",
    test_split: str = "test",
    data_dir: str | Path | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Fit conformal bounds and alarm thresholds on ``calib_split``, evaluate on ``test_split``; write the tables.

    Args:
        run_dir: the RUN_DIR (predictions/, diagnostics/, predictor/config.json, run.json).
        alphas: miscoverage levels of the coverage table (each in (0, 1)).
        modes: conformal modes (per_step, joint, bonferroni).
        bounds_alphas: levels written to bounds.parquet (a subset keeps it small).
        failure, failure_threshold, step_tau, top_p, failure_per_group: the failure label (module docstring).
        recall: failure recall the calibrated alarm threshold must reach on calib (and fpr_at_recall's level).
        budget: alarm budget (fraction of all agents) of recall_at_budget.
        slice_alpha: level of the slice table's coverage columns (joint mode).
        eps: floor of the estimates (metres).
        n_boot, seed: the per-track bootstrap of the slice SAS and of the test coverage.
        calib_split, test_split: split names (calib_split must be held out from every trainer).
        data_dir: DATA_DIR (default: run.json's) for vehicle meta and windows (slices, checks).
        force: recompute even when the manifest matches.

    Returns ``{"bounds", "coverage", "alarms", "slices": polars frames, "skipped": bool, "skipped_methods": [...],
    "paths": {table: path}}``.
    """
    run = Path(run_dir)
    alphas = tuple(C._check_alpha(a) for a in alphas)
    bounds_alphas = tuple(C._check_alpha(a) for a in bounds_alphas)
    slice_alpha = C._check_alpha(slice_alpha)
    modes = tuple(C._check_mode(m) for m in modes)
    if failure not in FAILURES:
        raise ValueError(f"failure: expected one of {FAILURES}, got {failure!r}")
    if calib_split == test_split:
        raise ValueError(f"calib_split and test_split are both {calib_split!r}")
    data = Path(data_dir) if data_dir is not None else run_data_dir(run, required=False)
    params = {"alphas": list(alphas), "modes": list(modes), "bounds_alphas": list(bounds_alphas), "failure": failure,
              "failure_threshold": failure_threshold, "step_tau": step_tau, "top_p": top_p,
              "failure_per_group": failure_per_group, "recall": recall, "budget": budget, "slice_alpha": slice_alpha,
              "eps": eps, "n_boot": n_boot, "seed": seed, "calib_split": calib_split, "test_split": test_split}
    settle(run)  # its inputs as one state: a commit a killed writer left half done is finished first
    manifest = make_manifest("calibrate", _inputs(run, data), params)
    paths = {t: run / f"{t}.parquet" for t in TABLES}
    if not force and all(p.exists() for p in paths.values()) and manifest_matches(run / MANIFEST_NAME, manifest):
        return {**_read_outputs(run), "skipped": True, "skipped_methods": read_json(run / MANIFEST_NAME).get(
            "skipped_methods", []), "paths": {k: str(v) for k, v in paths.items()}}
    check_calib_split(run, calib_split)
    rows = load_rows(run, (calib_split, test_split))
    cal_agents = rows.filter((pl.col("split") == calib_split) & (pl.col("step") == 1)).select(
        "dataset", "record", "sample_id", "slot", "track_id").unique().sort("sample_id", "slot")
    if cal_agents.height == 0:
        raise ValueError(f"calibrate: no rows of split {calib_split!r} in {run / 'diagnostics'}; give the windows a "
                         f"calib split ([windows.splits] records = {{ REC = \"calib\" }} or fractions.calib) and "
                         f"diagnose it (satp diagnose RUN --method M writes every split)")
    check_calibration_rows(run, cal_agents, calib_split, data)
    agents = rows.filter(pl.col("step") == 1).select("dataset", "record", "track_id", "sample_id", "slot").unique()
    labels_all = slice_labels(data, agents)
    samples = DataLayout(data).windows / "samples.parquet" if data is not None else None
    locs = TS.locations(data) if samples is not None and samples.exists() else None
    fname = _failure_name(failure, failure_threshold, step_tau, top_p, failure_per_group)
    cov, alarm, sl, bounds, skipped = [], [], [], [], []
    for cell in _cells(rows):  # per method / variant
        ag = cell["agents"]
        split = ag["split"].to_numpy()
        is_c, is_t = split == calib_split, split == test_split
        key = f"{cell['method']}/{cell['variant']}"
        if not is_c.any() or not is_t.any():
            skipped.append(f"{key} (no {calib_split if not is_c.any() else test_split} rows)")
            continue
        labels = ag.select("sample_id", "slot", "agent_group").join(labels_all.drop("dataset", "record", "track_id"),
                                                     on=["sample_id", "slot"], how="left", maintain_order="left")
        ds = ag["dataset"].to_numpy().astype(str)
        tset = ag["test_set"].to_numpy().astype(str)
        loc = (None if locs is None else
               ag.select("sample_id").join(locs, on="sample_id", how="left", maintain_order="left")["location"]
               .to_numpy())
        sources = _sources(ds[is_c], sorted(set(ds[is_t].tolist())))
        for t, d in _test_sets(tset[is_t], ds[is_t]):  # per test set
            src, shift = sources[d]
            sel_c = is_c.copy()
            sel_c[is_c] = src
            sel_t = is_t & (tset == t)
            if loc is not None and not shift:  # a location no calibration window comes from: a shift set
                shift = set(loc[sel_t].tolist()).isdisjoint(loc[sel_c].tolist())  # (np.isin on objects: 4 s a call)
            base = {"dataset": d, "test_set": t, "split": test_split, "method": cell["method"],
                    "variant": cell["variant"], "pred_method": cell["pred_method"],
                    "pred_variant": cell["pred_variant"]}
            crow = _coverage_rows(cell, sel_c, sel_t, shift, alphas, modes, eps, base, n_boot, seed)
            cov.extend(crow)
            bounds.extend(_bounds_frames(cell, sel_t, sel_c, bounds_alphas, modes, eps, (d, t)))
            fc, sc = failure_labels(cell, sel_c, failure, failure_threshold, step_tau, top_p, failure_per_group)
            ft, st = failure_labels(cell, sel_t, failure, failure_threshold, step_tau, top_p, failure_per_group)
            if cell["method"] != CONSTANT:
                alarm.extend(_alarm_rows(cell, sel_c, sel_t, shift, fc, sc, ft, st, recall, budget,
                                         {**base, "failure": fname}))
            sl.extend(_slice_rows(cell, labels, sel_c, sel_t, shift, fc, ft, slice_alpha, eps, n_boot, seed,
                                  {**base, "failure": fname}))
    if not cov:
        raise ValueError(f"calibrate: no method has both {calib_split} and {test_split} rows: {skipped}")
    tables = {
        "coverage": _table("coverage", cov, ["dataset", "test_set", "method", "variant", "calibration", "mode",
                                             "alpha", "agent_group"]),
        "alarms": _table("alarms", alarm, ["dataset", "test_set", "method", "variant", "agent_group"]),
        "slices": _table("slices", sl, ["dataset", "test_set", "method", "variant", "slice_kind", "slice"]),
        # the frames in the table's order first (each is sorted inside): sorting 650,000 shuffled rows by these 9 keys
        # took 5 s, nearly sorted ones 0.3 s (the smoke run, 2026-12-24)
        "bounds": _table("bounds", pl.concat([f for _, f in sorted(bounds, key=lambda b: b[0])]),
                         ["method", "variant", "alpha", "mode", "dataset", "test_set", "sample_id", "slot", "step"]),
    }
    manifest["skipped_methods"] = skipped
    meta = {"stage": "calibrate", "inputs": manifest["inputs"], "params": params, "manifest_key": manifest["key"],
            "code_version": manifest["code_version"]}
    with Commit(run, "calibrate", hint="satp calibrate {folder}") as c:  # the 4 tables + manifest at one point
        for t in TABLES:
            write_parquet(tables[t].to_arrow().cast(load_schema(t).arrow_schema()), c.path(paths[t].name),
                          metadata=meta)
        write_json(c.path(MANIFEST_NAME), manifest)
        c.commit()
    return {**tables, "skipped": False, "skipped_methods": skipped, "paths": {k: str(v) for k, v in paths.items()}}


def summary(coverage: pl.DataFrame, alarms: pl.DataFrame, alpha: float = 0.1) -> str:
    """Text: joint coverage and mean radius at ``alpha`` (global, all agents) and failure AUROC, per method."""
    c = coverage.filter((pl.col("mode") == "joint") & (pl.col("calibration") == "global")
                        & (pl.col("agent_group") == "all") & ((pl.col("alpha") - alpha).abs() < 1e-9))
    key = ["dataset", "test_set", "method", "variant"]  # one line per test set (the dataset by default)
    if "test_set" not in coverage.columns or "test_set" not in alarms.columns:  # tables written before test sets
        c, alarms = (df.with_columns(pl.col("dataset").alias("test_set")) for df in (c, alarms))
    a = alarms.filter(pl.col("agent_group") == "all").select(*key, "auroc", "test_recall", "test_false_alarm_rate")
    t = c.join(a, on=key, how="left").sort(key)
    lines = [f"joint coverage at alpha = {alpha:g} (target {1 - alpha:g}), mean radius (m), failure AUROC; "
             f"shift = no guarantee under distribution shift",
             f"{'dataset':<20} {'method':<12} {'variant':<30} {'cover':>6} {'radius':>7} {'AUROC':>6}"]
    fmt = lambda x: "     -" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:6.3f}"  # noqa: E731
    for r in t.iter_rows(named=True):  # one line per method: presentation only
        ds = r["test_set"] + (" (shift)" if r["shift"] else "")
        lines.append(f"{ds:<20} {r['method']:<12} {r['variant']:<30} {fmt(r['joint_coverage'])} "
                     f"{r['mean_radius']:7.3f} {fmt(r['auroc'])}")
    return "\n".join(lines)
