"""No-learning floors: diagnostic scores computed from the history and the predicted trajectory.

Beyond the paper. A learned self-awareness module is worth its parameters
only if it ranks the predictor's errors better than what needs no deep
learning, so every run can score these beside it (Table I, block "no-learning
floors"), written to ``diagnostics`` like every other method (they diagnose
the stage-1 predictor's trajectory, ``pred_method = predictor``):

================== ===========================================================================
method             score (per agent; ``est`` repeats it at every future step)
================== ===========================================================================
``floor_speed``    last-step speed |p(t0) - p(t0 - 0.5 s)| / dt, m/s
``floor_accel``    last-step acceleration |v(t0) - v(t0 - 0.5 s)| / dt, m/s^2
``floor_path``     length of the predicted path from the last observed position, m
``floor_fitted``   a gradient-boosted regression of the per-step error (m) on the hand-made
                   kinematic features below, one model per future step, trained on exactly
                   the cache rows stage 2 trains on (``satp.stages.sa.source_rows(store, "train")``)
================== ===========================================================================

Kinematic features of a cached agent (from ``DATA_DIR/windows/features.npy``,
channels dx, dy (m per step), heading (rad), mask; dt = 1 / hz):
speed, acceleration (as above; 0 where a step is unobserved), heading change
over the last two steps (rad, wrapped to [-pi, pi]), curvature = |heading
change| / distance travelled over those steps (1/m, 0 when standing), agent
group (integer code, categorical), number of other agents observed at t0
within the graph radius, and the predicted path length (m).

The fitted floor uses scikit-learn's ``HistGradientBoostingRegressor``
(squared error, 200 iterations, 31 leaves, learning rate 0.1, no early
stopping, ``random_state`` = seed) on one thread: deterministic for the same
rows on any machine, and OpenMP's spinning threads cannot stall a loaded
2-core machine (measured: 3.6 s for six models on one thread, 98 s with the
default thread count while other work ran).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import RunLayout
from satp.contracts.agents import AGENT_GROUPS
from satp.contracts.cache_store import CacheStore
from satp.console import say
from satp.io import file_hash, make_manifest, manifest_matches, write_json
from satp.contracts.outputs import write_diagnostics
from satp.contracts.window_store import WindowStore

#: Method names of the floors, in report order.
FLOORS = ("floor_speed", "floor_accel", "floor_path", "floor_fitted")
FEATURES = ("speed", "accel", "heading_change", "curvature", "group", "neighbours", "path_length")
GBT_PARAMS = {"max_iter": 200, "max_leaf_nodes": 31, "learning_rate": 0.1, "early_stopping": False}


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def kinematic_features(features: np.ndarray, hist_last: np.ndarray, present: np.ndarray, slot: np.ndarray,
                       pred: np.ndarray, group: np.ndarray, hz: float, radius: float) -> dict[str, np.ndarray]:
    """Per-agent features (see the module docstring); every array (M,).

    Args:
        features: (M, 4, T_h) the agent's input channels dx, dy, heading, mask.
        hist_last: (M, 2, V) positions of every slot of the agent's sample at t0 (m).
        present: (M, V) slots observed at t0.
        slot: (M,) the agent's slot.
        pred: (M, T_f, 2) predicted positions relative to the last observed position (m).
        group: (M,) agent group code.
    """
    dt = 1.0 / hz
    d, head, mask = features[:, :2], features[:, 2], features[:, 3] > 0.5
    v1, v0 = d[:, :, -1], d[:, :, -2]  # m per step at t0 and one step before
    ok1 = mask[:, -1] & mask[:, -2]
    ok0 = ok1 & mask[:, -3]
    speed = np.where(ok1, np.linalg.norm(v1, axis=1), 0.0) / dt
    accel = np.where(ok0, np.linalg.norm(v1 - v0, axis=1), 0.0) / dt ** 2
    dh = np.where(ok0, _wrap(head[:, -1] - head[:, -3]), 0.0)
    travelled = np.where(ok0, np.linalg.norm(v1, axis=1) + np.linalg.norm(v0, axis=1), 0.0)
    curvature = np.where(travelled > 0.05, np.abs(dh) / np.maximum(travelled, 0.05), 0.0)
    own = hist_last[np.arange(len(slot)), :, slot]  # (M, 2)
    dist = np.linalg.norm(hist_last - own[:, :, None], axis=1)  # (M, V)
    near = present & (dist < radius)
    near[np.arange(len(slot)), slot] = False
    steps = np.diff(np.concatenate([np.zeros_like(pred[:, :1]), pred], axis=1), axis=1)
    return {"speed": speed, "accel": accel, "heading_change": dh, "curvature": curvature,
            "group": group.astype(np.float64), "neighbours": near.sum(1).astype(np.float64),
            "path_length": np.linalg.norm(steps, axis=-1).sum(1)}


def cache_features(store: CacheStore, windows: WindowStore, chunk: int = 8192) -> dict[str, np.ndarray]:
    """:func:`kinematic_features` for every cache row (row order), reading the windows in chunks."""
    idx = store.index.sort("row")
    sid, slot = idx["sample_id"].to_numpy(), idx["slot"].to_numpy().astype(np.int64)
    group = idx["agent_group"].replace_strict({g: i for i, g in enumerate(AGENT_GROUPS)}, default=-1).to_numpy()
    pred = np.asarray(store.array("pred"), dtype=np.float64)
    meta = windows.meta
    parts = []
    for s in range(0, len(sid), chunk):
        j = slice(s, s + chunk)
        feats = np.asarray(windows.array("features")[sid[j], :, :, slot[j]], dtype=np.float64)
        hist_last = np.asarray(windows.array("hist_xy")[sid[j], :, -1, :], dtype=np.float64)
        present = np.asarray(windows.array("present")[sid[j]])
        parts.append(kinematic_features(feats, hist_last, present, slot[j], pred[j], group[j],
                                        float(meta["hz"]), float(meta["neighbor_radius"])))
    return {k: np.concatenate([p[k] for p in parts]) for k in FEATURES}


def simple_scores(feats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """floor_speed, floor_accel, floor_path scores (M,) from the features."""
    return {"floor_speed": feats["speed"], "floor_accel": feats["accel"], "floor_path": feats["path_length"]}


def fit_floor(X: np.ndarray, err: np.ndarray, seed: int = 0) -> list:
    """One gradient-boosted regressor per future step: X (N, F) features, err (N, T_f) metres."""
    from sklearn.ensemble import HistGradientBoostingRegressor
    from threadpoolctl import threadpool_limits

    cat = [FEATURES.index("group")]
    with threadpool_limits(limits=1):
        return [HistGradientBoostingRegressor(**GBT_PARAMS, categorical_features=cat, random_state=seed)
                .fit(X, err[:, t]) for t in range(err.shape[1])]


def predict_floor(models: list, X: np.ndarray) -> np.ndarray:
    """(M, T_f) estimated error (m), clipped at 0."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return np.maximum(np.stack([m.predict(X) for m in models], axis=1), 0.0)


def _inputs(run_dir: Path, store: CacheStore, windows: WindowStore) -> dict[str, str]:
    from satp.engine.batches import data_hash

    return {"cache_err": file_hash(store.path / "err.npy"), "cache_pred": file_hash(store.path / "pred.npy"),
            "cache_index": file_hash(store.path / "index.parquet"),
            "windows": data_hash(windows.path)}


def run_floors(run_dir: str | Path, methods: list[str] | tuple[str, ...] = FLOORS, seed: int = 0,
               force: bool = False) -> dict[str, str]:
    """Write the floors' diagnostics for every cache row of RUN_DIR; return {method: path}.

    Skipped (outputs kept) when ``RUN_DIR/floors.manifest.json`` matches the
    cache, the windows, the methods and the seed.
    """
    from satp.contracts.paths import run_data_dir
    from satp.stages.sa import source_rows

    run_dir = Path(run_dir)
    bad = sorted(set(methods) - set(FLOORS))
    if bad:
        raise ValueError(f"unknown floor(s) {bad}; expected some of {list(FLOORS)}")
    store = CacheStore(RunLayout(run_dir).cache)
    windows = WindowStore(run_data_dir(run_dir) / "windows")
    mpath = RunLayout(run_dir).floors_manifest
    manifest = make_manifest("floors", _inputs(run_dir, store, windows),
                             {"methods": list(methods), "seed": seed, "gbt": GBT_PARAMS})
    paths = {m: RunLayout(run_dir).diagnostics / f"{m}__default.parquet" for m in methods}
    if not force and manifest_matches(mpath, manifest) and all(p.exists() for p in paths.values()):
        return {m: str(p) for m, p in paths.items()}
    feats = cache_features(store, windows)
    err = np.asarray(store.array("err"), dtype=np.float64)
    T = err.shape[1]
    index = store.index.sort("row")
    scores = simple_scores(feats)
    meta = {"stage": "floors", "manifest_key": manifest["key"], "features": list(FEATURES)}
    for m in methods:
        if m == "floor_fitted":
            fit_rows, _ = source_rows(store, "train", seed)
            X = np.stack([feats[k] for k in FEATURES], axis=1)
            models = fit_floor(X[fit_rows], err[fit_rows], seed)
            est = predict_floor(models, X)
            say(f"[floors] fitted floor: {len(fit_rows)} training rows, {T} models")
            write_diagnostics(run_dir, m, "default", "predictor", "default", index, est, est.mean(1), est[:, -1],
                              {**meta, "fit_rows": int(len(fit_rows)), "gbt": GBT_PARAMS, "seed": seed})
        else:
            s = scores[m]
            write_diagnostics(run_dir, m, "default", "predictor", "default", index, np.repeat(s[:, None], T, 1),
                              s, s, meta)
    write_json(mpath, manifest)
    return {m: str(p) for m, p in paths.items()}


def feature_table(run_dir: str | Path) -> pl.DataFrame:
    """The kinematic features of every cache row with its split and errors (for notebooks and checks)."""
    from satp.contracts.paths import run_data_dir

    run_dir = Path(run_dir)
    store = CacheStore(RunLayout(run_dir).cache)
    feats = cache_features(store, WindowStore(run_data_dir(run_dir) / "windows"))
    err = np.asarray(store.array("err"), dtype=np.float64)
    idx = store.index.sort("row")
    return idx.with_columns(*[pl.Series(k, v) for k, v in feats.items()],
                            pl.Series("ade", err.mean(1)), pl.Series("fde", err[:, -1]))
