"""The small validation sweep behind floor_gbt's settings (satp.stages.floors.GBT_STRONG_PARAMS).

    PYTHONPATH=. python tools/floor_gbt_sweep.py runs/demo/run [--test]

Every candidate is fitted on exactly the stage-2 training rows of RUN_DIR's cache
(``source_rows(store, "train")``) and ranked by the mean of its ADE and FDE SAS on the
stage-2 validation rows (the val split); ``--test`` also prints the test splits per
dataset (for the record only: the choice is made on validation). Candidates: the loss
(L1 against squared), one model per future step against one model with the step as a
feature, and the tree settings. ``--ablate``: the chosen model on feature subsets
(history kinematics alone, plus neighbours, plus the predicted path). Single thread, seed 0.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from satp.contracts.cache_store import CacheStore
from satp.contracts.layout import RunLayout
from satp.contracts.paths import run_data_dir
from satp.contracts.outputs import agent_errors
from satp.contracts.window_store import WindowStore
from satp.eval.metrics import sas
from satp.stages import floor_features as FF
from satp.stages import floors as F
from satp.stages.sa import source_rows

#: The sweep's starting point; floor_gbt's settings are the best candidate on validation (63 leaves).
BASE = {"loss": "absolute_error", "max_iter": 300, "max_leaf_nodes": 31, "learning_rate": 0.05,
        "min_samples_leaf": 40, "l2_regularization": 1.0, "early_stopping": False}
CANDIDATES = {
    "per-step L1, 31 leaves": ("per_step", BASE),
    "per-step squared": ("per_step", {**BASE, "loss": "squared_error"}),
    "shared, step feature, L1": ("shared", BASE),
    "per-step L1, lr 0.1, 200 it": ("per_step", {**BASE, "learning_rate": 0.1, "max_iter": 200}),
    "per-step L1, 15 leaves": ("per_step", {**BASE, "max_leaf_nodes": 15}),
    "per-step L1, 63 leaves (chosen)": ("per_step", {**BASE, "max_leaf_nodes": 63}),
    "per-step L1, min leaf 20": ("per_step", {**BASE, "min_samples_leaf": 20}),
    "per-step L1, min leaf 100": ("per_step", {**BASE, "min_samples_leaf": 100}),
    "per-step L1, 600 it": ("per_step", {**BASE, "max_iter": 600}),
}
assert CANDIDATES["per-step L1, 63 leaves (chosen)"][1] == F.GBT_STRONG_PARAMS

#: --ablate: the chosen model on feature subsets (prefixes of satp.stages.floor_features.feature_names).
HISTORY = ("speed_", "accel_", "dhead_", "hist_path", "group")  # the independent floor's kind of inputs
ABLATIONS = {
    "all 38 features (floor_gbt)": None,
    "history kinematics + group only": HISTORY,
    "history + neighbours": (*HISTORY, "neighbours", "nearest", "closing", "hist_observed"),
    "history + predicted path": (*HISTORY, "hist_observed", "pspeed", "pred_"),
}


def fit_predict(kind: str, params: dict, X: np.ndarray, err: np.ndarray, fit: np.ndarray) -> np.ndarray:
    if kind == "per_step":
        return F.predict_floor(F.fit_floor(X[fit], err[fit], 0, params, [X.shape[1] - 1]), X)
    from sklearn.ensemble import HistGradientBoostingRegressor
    from threadpoolctl import threadpool_limits

    T = err.shape[1]
    step = np.repeat(np.arange(T, dtype=np.float64)[None], len(X), 0)
    Xs = np.concatenate([np.repeat(X[:, None], T, 1), step[..., None]], -1)  # (M, T, F + 1)
    xf, ef = Xs[fit].reshape(-1, Xs.shape[-1]), err[fit].reshape(-1)
    ok = ~np.isnan(ef)
    with threadpool_limits(limits=1):
        m = HistGradientBoostingRegressor(**params, categorical_features=[X.shape[1] - 1], random_state=0)
        m.fit(xf[ok], ef[ok])
        return np.maximum(m.predict(Xs.reshape(-1, Xs.shape[-1])).reshape(len(X), T), 0.0)


def score(est: np.ndarray, err: np.ndarray, rows: np.ndarray) -> tuple[float, float]:
    ade, fde = agent_errors(err[rows])
    last = ~np.isnan(fde)
    return sas(ade, est[rows].mean(1)), sas(fde[last], est[rows][last, -1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--test", action="store_true", help="also print the test splits (not used to choose)")
    ap.add_argument("--ablate", action="store_true", help="the chosen model on feature subsets instead of the sweep")
    a = ap.parse_args(argv)
    store = CacheStore(RunLayout(a.run_dir).cache)
    windows = WindowStore(run_data_dir(a.run_dir) / "windows")
    t = time.perf_counter()
    X = F.gbt_features(store, windows)
    print(f"features: {X.shape} in {time.perf_counter() - t:.1f} s")
    err = np.asarray(store.array("err"), dtype=np.float64)
    fit, val = source_rows(store, "train", 0)
    idx = store.index.sort("row")
    tests = {d: np.flatnonzero((idx["split"] == "test").to_numpy() & (idx["dataset"] == d).to_numpy())
             for d in sorted(set(idx["dataset"].to_list()))}
    print(f"fit rows {len(fit)}, val rows {len(val)}")
    head = "| candidate | val SAS ADE / FDE | mean | s |" + ("".join(f" test {d} |" for d in tests) if a.test else "")
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    names = FF.feature_names(int(windows.meta["history"]), err.shape[1])
    runs = ({k: ("per_step", F.GBT_STRONG_PARAMS, v) for k, v in ABLATIONS.items()} if a.ablate
            else {k: (*v, None) for k, v in CANDIDATES.items()})
    for name, (kind, params, keep) in runs.items():
        t = time.perf_counter()
        cols = [i for i, n in enumerate(names) if keep is None or n.startswith(keep)]  # group stays last
        est = fit_predict(kind, params, X[:, cols], err, fit)
        s = time.perf_counter() - t
        va, vf = score(est, err, val)
        line = f"| {name} | {va:.3f} / {vf:.3f} | {(va + vf) / 2:.3f} | {s:.0f} |"
        if a.test:
            for rows in tests.values():
                ta, tf = score(est, err, rows)
                line += f" {ta:.3f} / {tf:.3f} |"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
