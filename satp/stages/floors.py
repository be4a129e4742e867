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
``floor_gbt``      the strongest floor: gradient-boosted trees with an L1 loss on the full-history
                   per-step kinematics, neighbours and predicted-path shape of
                   :mod:`satp.stages.floor_features`, trained on the same rows (below)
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

``floor_gbt`` is what an engineer would fit without deep learning: the
features of :mod:`satp.stages.floor_features` (speed, signed acceleration and
heading change at every history step, history path length, neighbours within
the graph radius, the nearest one's distance and closing speed, the predicted
speed profile and its change from the speed at t0, predicted path length,
turning, curvature and end point in the agent's frame, agent group; NaN =
undefined, routed by the trees), scikit-learn's
``HistGradientBoostingRegressor`` with ``loss="absolute_error"`` (the
conditional median of the error: an L1 fit, robust to the heavy tail of the
errors) and :data:`GBT_STRONG_PARAMS`, one model per future step, trained on
exactly the stage-2 training rows, on one thread, ``random_state`` = seed.
The choices (L1 against squared loss, one model per step against one model
with the step as a feature, the tree sizes) were made on the stage-2
validation rows of the demo (docs/floors.md).

The fitted floors' regressors are kept in the run: ``RUN_DIR/floors.models.pkl``
(:data:`MODELS_FILE`), committed with the diagnostics and ``floors.manifest.json`` at one
commit point, and described by the manifest's ``models`` entry (:func:`models_record`: format
version, file SHA-256, scikit-learn version, the seed, each method's parameters and the input
hashes they were fitted on). ``satp assess`` and a hybrid SA variant on new data read them
(:func:`trained_models`) when that record matches the run as it is now (same cache and windows
hashes, seed, parameters of this code, scikit-learn version and file hash), and fit them again,
deterministically and with identical results, otherwise. The file is a plain pickle of the run's
own artefact: the run's torch checkpoints are pickles as well (``torch.load(weights_only=False)``),
so reading it trusts nothing the run folder is not trusted with already, and its hash is checked
against the manifest before it is unpickled.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import polars as pl

from satp.commit import Commit, settle
from satp.contracts.layout import RunLayout
from satp.contracts.agents import AGENT_GROUPS
from satp.contracts.cache_store import CacheStore
from satp.console import say
from satp.io import file_hash, make_manifest, manifest_matches, read_json, write_json
from satp.contracts.outputs import agent_errors, write_diagnostics
from satp.contracts.window_store import WindowStore
from satp.stages import floor_features as FF

#: Method names of the floors, in report order.
FLOORS = ("floor_speed", "floor_accel", "floor_path", "floor_fitted", "floor_gbt")
#: The fitted floors (trained on the stage-2 training rows); the others need no training.
FITTED = ("floor_fitted", "floor_gbt")
FEATURES = ("speed", "accel", "heading_change", "curvature", "group", "neighbours", "path_length")
GBT_PARAMS = {"max_iter": 200, "max_leaf_nodes": 31, "learning_rate": 0.1, "early_stopping": False}
#: floor_gbt's regressor (one per future step; chosen on the demo's stage-2 validation rows, docs/floors.md).
GBT_STRONG_PARAMS = {"loss": "absolute_error", "max_iter": 300, "max_leaf_nodes": 63, "learning_rate": 0.05,
                     "min_samples_leaf": 40, "l2_regularization": 1.0, "early_stopping": False}
#: The fitted floors' regressors in a run (RUN_DIR/<MODELS_FILE>; described by floors.manifest.json's ``models``).
MODELS_FILE = RunLayout(".").floors_models.name
#: Version of the kept models' format: a pickled ``{"version", "models": {method: [regressor per step]}}``.
MODELS_VERSION = 1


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


def fit_floor(X: np.ndarray, err: np.ndarray, seed: int = 0, params: dict | None = None,
              categorical: list[int] | None = None) -> list:
    """One gradient-boosted regressor per future step: X (N, F) features, err (N, T_f) metres (NaN at
    an unobserved step: that row is left out of that step's model).

    ``params`` default :data:`GBT_PARAMS` (floor_fitted) with the ``group`` column of
    :data:`FEATURES` categorical; floor_gbt passes :data:`GBT_STRONG_PARAMS` and its own column.
    """
    from sklearn.ensemble import HistGradientBoostingRegressor
    from threadpoolctl import threadpool_limits

    cat = [FEATURES.index("group")] if categorical is None else categorical
    seen = ~np.isnan(err)  # an unobserved future step (NaN, target_policy t0) is no training target
    with threadpool_limits(limits=1):
        return [HistGradientBoostingRegressor(**(params or GBT_PARAMS), categorical_features=cat, random_state=seed)
                .fit(X[seen[:, t]], err[seen[:, t], t]) for t in range(err.shape[1])]


def predict_floor(models: list, X: np.ndarray) -> np.ndarray:
    """(M, T_f) estimated error (m), clipped at 0."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return np.maximum(np.stack([m.predict(X) for m in models], axis=1), 0.0)


def gbt_features(store: CacheStore, windows: WindowStore, chunk: int = 8192) -> np.ndarray:
    """floor_gbt's (M, F) feature matrix (:func:`satp.stages.floor_features.gbt_matrix`) of every cache
    row, in row order, reading the windows in chunks of ``chunk`` rows."""
    idx = store.index.sort("row")
    sid, slot = idx["sample_id"].to_numpy(), idx["slot"].to_numpy().astype(np.int64)
    group = idx["agent_group"].replace_strict({g: i for i, g in enumerate(AGENT_GROUPS)}, default=-1).to_numpy()
    pred = np.asarray(store.array("pred"), dtype=np.float64)
    hz, radius = float(windows.meta["hz"]), float(windows.meta["neighbor_radius"])
    f, xy, pres = windows.array("features"), windows.array("hist_xy"), windows.array("present")
    parts = []
    for s in range(0, len(sid), chunk):
        j = slice(s, s + chunk)
        own = np.asarray(f[sid[j], :, :, slot[j]], dtype=np.float64)  # (m, 4, T_h)
        last = np.asarray(f[sid[j], :, -2:, :], dtype=np.float64)  # (m, 4, 2, V): every slot's last two steps
        ok = (last[:, 3, 0] > 0.5) & (last[:, 3, 1] > 0.5)
        pos = np.asarray(xy[sid[j], :, -1, :], dtype=np.float64)
        parts.append(FF.gbt_matrix(own, pos, last[:, :2, 1], ok, np.asarray(pres[sid[j]]), slot[j], pred[j],
                                   group[j], hz, radius))
    T_h, T_f = int(windows.meta["history"]), pred.shape[1]
    return np.concatenate(parts) if parts else np.zeros((0, len(FF.feature_names(T_h, T_f))))


def fit_gbt(X: np.ndarray, err: np.ndarray, seed: int = 0) -> list:
    """floor_gbt: one L1 gradient-boosted regressor per future step on :func:`gbt_features` rows."""
    return fit_floor(X, err, seed, GBT_STRONG_PARAMS, [X.shape[1] - 1])


def floor_matrix(method: str, store: CacheStore, windows: WindowStore,
                 feats: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The (M, F) feature matrix of a fitted floor (:data:`FITTED`) for every cache row (row order);
    ``feats``: :func:`cache_features`' output when already computed (floor_fitted)."""
    if method == "floor_fitted":
        feats = cache_features(store, windows) if feats is None else feats
        return np.stack([feats[k] for k in FEATURES], axis=1)
    if method == "floor_gbt":
        return gbt_features(store, windows)
    raise ValueError(f"{method!r} is not a fitted floor; expected one of {list(FITTED)}")


def fitted_models(method: str, store: CacheStore, X: np.ndarray, seed: int = 0) -> tuple[list, int]:
    """The regressors of a fitted floor trained on exactly the stage-2 training rows of ``store``
    (``satp.stages.sa.source_rows(store, "train")``); X: :func:`floor_matrix`. -> (models, rows)."""
    from satp.stages.sa import source_rows

    fit_rows, _ = source_rows(store, "train", seed)
    err = np.asarray(store.array("err"), dtype=np.float64)[fit_rows]
    fit = fit_gbt if method == "floor_gbt" else fit_floor
    return fit(X[fit_rows], err, seed), len(fit_rows)


def floor_estimates(methods, store: CacheStore, windows: WindowStore, models: dict | None = None,
                    seed: int = 0, fitted: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """({method: est (M, T_f) metres or score}, {fitted floor: training rows}) for every cache row of
    ``store`` (row order) and the floors ``methods``.

    A fitted floor uses ``models[method]`` when given (``satp assess``: the trained run's regressors
    on new data; training rows then 0), else it is fitted on ``store``'s own stage-2 training rows;
    ``fitted``, when given, receives {fitted floor: its regressors} either way.
    """
    T = int(store.array("err").shape[1])
    feats = cache_features(store, windows) if set(methods) - {"floor_gbt"} else None
    out, n_fit = {}, {}
    for m in methods:
        if m in FITTED:
            X = floor_matrix(m, store, windows, feats)
            if models and m in models:
                mod, n_fit[m] = models[m], 0
            else:
                mod, n_fit[m] = fitted_models(m, store, X, seed)
            if fitted is not None:
                fitted[m] = mod
            out[m] = predict_floor(mod, X)
        else:
            out[m] = np.repeat(simple_scores(feats)[m][:, None], T, 1)
    return out, n_fit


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

    run_dir = Path(run_dir)
    bad = sorted(set(methods) - set(FLOORS))
    if bad:
        raise ValueError(f"unknown floor(s) {bad}; expected some of {list(FLOORS)}")
    settle(run_dir)  # a commit a killed writer left half done is finished before its manifest says "skip"
    store = CacheStore(RunLayout(run_dir).cache)
    windows = WindowStore(run_data_dir(run_dir) / "windows")
    mpath = RunLayout(run_dir).floors_manifest
    manifest = make_manifest("floors", _inputs(run_dir, store, windows),
                             {"methods": list(methods), "seed": seed, "gbt": GBT_PARAMS,
                              **({"gbt_strong": GBT_STRONG_PARAMS} if "floor_gbt" in methods else {})})
    paths = {m: RunLayout(run_dir).diagnostics / f"{m}__default.parquet" for m in methods}
    if not force and manifest_matches(mpath, manifest) and all(p.exists() for p in paths.values()):
        return {m: str(p) for m, p in paths.items()}
    index = store.index.sort("row")
    meta = {"stage": "floors", "manifest_key": manifest["key"]}
    fitted: dict = {}
    est, n_fit = floor_estimates(methods, store, windows, None, seed, fitted)
    with Commit(run_dir, "floors", hint="satp train floors {folder}") as c:  # tables, models, manifest at one point
        for m in methods:
            c.path(paths[m].relative_to(run_dir))
            e = est[m]
            if m in FITTED:
                feats = FF.feature_names(int(windows.meta["history"]), e.shape[1]) if m == "floor_gbt" else list(FEATURES)
                params = _params(m)
                say(f"[floors] {m}: {n_fit[m]} training rows, {e.shape[1]} models, {len(feats)} features")
                write_diagnostics(c.root, m, "default", "predictor", "default", index, e, e.mean(1), e[:, -1],
                                  {**meta, "features": feats, "fit_rows": int(n_fit[m]), "gbt": params, "seed": seed})
            else:
                write_diagnostics(c.root, m, "default", "predictor", "default", index, e, e[:, 0], e[:, 0],
                                  {**meta, "features": list(FEATURES)})
        if fitted:
            staged = c.path(MODELS_FILE)
            with open(staged, "wb") as f:
                pickle.dump({"version": MODELS_VERSION, "models": fitted}, f, protocol=pickle.HIGHEST_PROTOCOL)
            manifest["models"] = models_record(fitted, manifest["inputs"], seed, file_hash(staged))
        else:
            c.remove(MODELS_FILE)  # no fitted floor this time: no models of an earlier commit stay beside it
        write_json(c.path(mpath.relative_to(run_dir)), manifest)
        c.commit()
    return {m: str(p) for m, p in paths.items()}


def _params(method: str) -> dict:
    return GBT_STRONG_PARAMS if method == "floor_gbt" else GBT_PARAMS


def _sklearn_version() -> str:
    import sklearn

    return sklearn.__version__


def models_record(fitted: dict, inputs: dict, seed: int, sha256: str) -> dict:
    """floors.manifest.json's ``models`` entry: what RUN_DIR/:data:`MODELS_FILE` holds and was fitted on.

    {"file", "version" (:data:`MODELS_VERSION`), "sha256" (of the file), "sklearn" (its version),
    "seed", "methods", "params": {method: regressor parameters}, "inputs": the cache and windows hashes}.
    """
    return {"file": MODELS_FILE, "version": MODELS_VERSION, "sha256": sha256, "sklearn": _sklearn_version(),
            "seed": int(seed), "methods": sorted(fitted), "params": {m: _params(m) for m in sorted(fitted)},
            "inputs": dict(inputs)}


def trained_models(run_dir: str | Path, methods, seed: int = 0) -> dict[str, list]:
    """{fitted floor: the regressors RUN_DIR's floors stage kept} for those of ``methods`` whose record
    (:func:`models_record`) matches the run now: the same cache and windows hashes, seed, parameters
    (this code's :data:`GBT_PARAMS` / :data:`GBT_STRONG_PARAMS`), scikit-learn version and file SHA-256.
    A method missing here must be fitted again (:func:`fitted_models`: the same regressors, deterministically);
    an older run without kept models, or one whose record does not match, gives {}."""
    from satp.contracts.paths import run_data_dir

    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    want = [m for m in methods if m in FITTED]
    try:
        rec = read_json(lay.floors_manifest).get("models") if want else None
    except (OSError, ValueError):
        return {}
    if not rec or rec.get("version") != MODELS_VERSION or rec.get("sklearn") != _sklearn_version() \
            or rec.get("seed") != int(seed):
        return {}
    ok = [m for m in want if m in rec.get("methods", []) and rec.get("params", {}).get(m) == _params(m)]
    path = lay.floors_models
    if not ok or not path.is_file() or not CacheStore.exists(lay.cache):
        return {}
    try:
        windows = WindowStore(run_data_dir(run_dir) / "windows")
    except FileNotFoundError:
        return {}
    if _inputs(run_dir, CacheStore(lay.cache), windows) != rec.get("inputs") or file_hash(path) != rec.get("sha256"):
        return {}
    with open(path, "rb") as f:
        kept = pickle.load(f)  # the run's own artefact, its hash checked above (module docstring)
    return {m: kept["models"][m] for m in ok}


def run_models(run_dir: str | Path, methods, seed: int = 0) -> tuple[dict[str, list], dict[str, str]]:
    """({fitted floor: regressors}, {fitted floor: "kept" | "fitted again"}) of RUN_DIR for ``methods``:
    the kept models where they match (:func:`trained_models`), else fitted again on exactly RUN_DIR's
    stage-2 training rows (:func:`fitted_models`), never on other data."""
    from satp.contracts.paths import run_data_dir

    want = [m for m in methods if m in FITTED]
    models = trained_models(run_dir, want, seed)
    how = {m: "kept" for m in models}
    rest = [m for m in want if m not in models]
    if rest:
        store = CacheStore(RunLayout(run_dir).cache)
        windows = WindowStore(run_data_dir(run_dir) / "windows")
        for m in rest:
            models[m], _ = fitted_models(m, store, floor_matrix(m, store, windows), seed)
            how[m] = "fitted again"
    return models, how


def feature_table(run_dir: str | Path) -> pl.DataFrame:
    """The kinematic features of every cache row with its split and errors (for notebooks and checks)."""
    from satp.contracts.paths import run_data_dir

    run_dir = Path(run_dir)
    store = CacheStore(RunLayout(run_dir).cache)
    feats = cache_features(store, WindowStore(run_data_dir(run_dir) / "windows"))
    ade, fde = agent_errors(np.asarray(store.array("err"), dtype=np.float64))  # NaN: unobserved (t0)
    idx = store.index.sort("row")
    return idx.with_columns(*[pl.Series(k, v) for k, v in feats.items()],
                            pl.Series("ade", ade), pl.Series("fde", fde).fill_nan(None))


# -- floor_gbt's estimate as an input of a learned module (the hybrid, issue 29) -------------------
#: Record folds of the cross-fitted floor_gbt estimate on the stage-2 training rows (fewer when there are
#: fewer training records; at least 2).
CROSSFIT_FOLDS = 5


def record_folds(groups: np.ndarray, k: int = CROSSFIT_FOLDS) -> np.ndarray:
    """Fold (0..k'-1) of every row, whole groups (records) per fold: scikit-learn's ``GroupKFold`` (the
    largest groups first, each to the fold with the fewest rows so far; deterministic), with
    k' = min(k, number of groups). ``groups``: (N,) any hashable labels. A single group is a ValueError
    (no row could get an estimate from a model that did not see its record)."""
    from sklearn.model_selection import GroupKFold

    n = len(np.unique(groups))
    if n < 2:
        raise ValueError(f"cross-fitting by record needs >= 2 training records, found {n}")
    k = min(k, n)
    fold = np.full(len(groups), -1, dtype=np.int64)
    for f, (_, held) in enumerate(GroupKFold(n_splits=k).split(np.zeros(len(groups)), groups=groups)):
        fold[held] = f
    return fold


def crossfit_gbt(X: np.ndarray, err: np.ndarray, fold: np.ndarray, seed: int = 0) -> np.ndarray:
    """Out-of-fold floor_gbt estimates (N, T_f) m: the rows of fold f predicted by :func:`fit_gbt`
    (floor_gbt's exact settings) fitted on the rows of every other fold. X (N, F), err (N, T_f), fold (N,)."""
    out = np.zeros(err.shape, dtype=np.float64)
    for f in np.unique(fold):
        held = fold == f
        out[held] = predict_floor(fit_gbt(X[~held], err[~held], seed), X[held])
    return out


def gbt_hybrid_inputs(store: CacheStore, windows: WindowStore, seed: int = 0,
                      folds: int = CROSSFIT_FOLDS) -> dict[str, np.ndarray]:
    """floor_gbt's per-step estimate of every cache row (row order) as a learned module's input:

    * the stage-2 training rows (``satp.stages.sa.source_rows(store, "train")``): out of fold, cross-fitted by
      record (:func:`record_folds` over (dataset, record); each fold's models fitted on the other folds'
      rows), so no training row's estimate comes from a model that saw its record (an in-sample estimate
      is biased low on the rows the trees fitted);
    * every other row: floor_gbt fitted on all the training rows, the model the floor's own row reports
      (:func:`fitted_models`).

    Returns est (M, T_f) float64 m, fold (M,) int64 (-1: not a training row), fit_rows (the training rows).
    """
    from satp.stages.sa import source_rows

    X = gbt_features(store, windows)
    fit_rows, _ = source_rows(store, "train", seed)
    err = np.asarray(store.array("err"), dtype=np.float64)
    idx = store.index.sort("row")
    groups = (idx["dataset"] + "/" + idx["record"]).to_numpy()[fit_rows]
    fold = np.full(len(idx), -1, dtype=np.int64)
    fold[fit_rows] = record_folds(groups, folds)
    models, _ = fitted_models("floor_gbt", store, X, seed)
    est = predict_floor(models, X)
    est[fit_rows] = crossfit_gbt(X[fit_rows], err[fit_rows], fold[fit_rows], seed)
    return {"est": est, "fold": fold, "fit_rows": fit_rows}


def gbt_on_new_rows(run_dir: str | Path, store: CacheStore, windows: WindowStore, seed: int = 0) -> np.ndarray:
    """floor_gbt of RUN_DIR (fitted on its stage-2 training rows: the kept models when they match, else fitted
    again, :func:`run_models`), applied to every row of another cache ``store`` (row order): (M, T_f) m (the
    hybrid's input on new data, ``satp assess``)."""
    models, _ = run_models(run_dir, ["floor_gbt"], seed)
    return predict_floor(models["floor_gbt"], gbt_features(store, windows))
