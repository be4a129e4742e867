"""Bring your own predictor: a predictor satp did not train becomes a stage-1 cache.

Two ways in, one result:

* :func:`import_predictions` (``satp import-predictions RUN FILE --name NAME``):
  a Parquet or CSV file keyed by ``dataset, record, track_id, t0_ms, step``
  (the keys of ``satp export-targets``, :mod:`satp.data.targets`; step =
  1..T_f) with ``pred_x, pred_y`` (metres, the record's world frame) and,
  optionally, any number of numeric per-agent feature columns (e.g. an
  embedding of the user's model; the same value on every step row of an agent).
* :func:`cache_python_predictor`: a ``module:Class`` object with
  ``predict(batch)`` (the protocol of :mod:`satp.models.base`, run in-process
  on the same windows).

Either is written to ``RUN_DIR/predictors/<NAME>/`` (``RunLayout.imported``), a
run folder of its own whose ``run.json`` names the run's DATA_DIR:
``cache/`` (the format of :mod:`satp.contracts.cache_store`, written by
:func:`satp.stages.cache.cache_predictor` exactly as for GRIP++: pred, gt,
hist, err; ``graph_features`` holds the user's features repeated over the
T_h history steps, or one all-zero channel when there are none),
``predictions/predictor__default.parquet`` (inside that folder the predictor
is *the* stage-1 predictor, method ``predictor``) and
``predictor_source.json`` (name, source, file hash, feature columns). So
floors, every SA variant that needs no GRIP graph feature, evaluate,
calibrate and report run on it unchanged (:mod:`satp.pipeline.predictors`).

Validation happens before anything is written, each failure one line naming
the file, the column and the first offending rows or keys with their count
(``ValueError``: exit code 2): required columns, types, finite values, steps
1..T_f, duplicate keys, keys missing for a target or matching none. The folder
is written to a temporary sibling and renamed, so a bad file or a crash leaves
the run exactly as it was.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import numpy as np
import polars as pl
import torch

from satp.console import say
from satp.contracts.layout import DataLayout, RunLayout
from satp.contracts.paths import run_data_dir, write_run_json
from satp.contracts.window_store import WindowStore
from satp.data.targets import KEY, target_keys
from satp.engine.batches import agent_rows
from satp.io import atomic_path, file_hash, write_json
from satp.models.base import PredictorOutput, as_predictor_output, last_observed, slot_mask
from satp.stages.cache import cache_predictor

#: The key of one predicted position: a target (``satp export-targets``) and a future step.
PRED_KEY = (*KEY, "step")
VALUES = ("pred_x", "pred_y")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
_KEY_TYPES = {"dataset": pl.String, "record": pl.String, "track_id": pl.String, "t0_ms": pl.Int64,
              "step": pl.Int64}


def check_name(name: str) -> str:
    """A predictor name: letters, digits, ``_ . -`` (<= 64, not starting with a dot); ``predictor`` and ``cv``
    are the built-in ones."""
    if not _NAME.match(name or "") or name in ("predictor", "cv"):
        raise ValueError(f"predictor name {name!r}: use letters, digits, '_', '.', '-' (<= 64 characters, "
                         "not 'predictor' or 'cv')")
    return name


# -- reading and validating a predictions file ------------------------------------------------
def read_file(path: str | Path) -> pl.DataFrame:
    """A predictions file as a frame: CSV when its name ends in .csv, else Parquet."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return pl.read_csv(path, infer_schema_length=10_000) if path.suffix.lower() == ".csv" else pl.read_parquet(path)
    except (pl.exceptions.PolarsError, OSError) as e:
        if isinstance(e, OSError) and e.filename:
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"{path}: not a readable {'CSV' if path.suffix.lower() == '.csv' else 'Parquet'} "
                         f"file ({first})") from e


def _fmt_keys(df: pl.DataFrame, n: int = 3) -> str:
    return "; ".join(", ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}" for k, v in r.items())
                     for r in df.head(n).iter_rows(named=True))


def _rows(mask: pl.Series) -> list[int]:
    return mask.arg_true().head(5).to_list()


def _cast(df: pl.DataFrame, src: str) -> tuple[pl.DataFrame, list[str]]:
    """Required columns present and typed, feature columns numeric -> (frame, feature names)."""
    missing = [c for c in (*PRED_KEY, *VALUES) if c not in df.columns]
    if missing:
        raise ValueError(f"{src}: missing column(s) {missing}; a predictions file has columns "
                         f"{', '.join((*PRED_KEY, *VALUES))} (+ optional numeric feature columns)")
    feats = [c for c in df.columns if c not in (*PRED_KEY, *VALUES)]
    out = []
    for c in df.columns:
        to = _KEY_TYPES.get(c, pl.Float64)
        col = df[c]
        if c in feats and not (col.dtype.is_numeric() or col.dtype == pl.Boolean or col.dtype == pl.Null):
            raise ValueError(f"{src}: column '{c}' ({col.dtype}) is not numeric; every column besides "
                             f"{', '.join((*PRED_KEY, *VALUES))} is a per-agent feature and must be a number")
        if to == pl.String and not (col.dtype == pl.String or col.dtype.is_integer()):
            raise ValueError(f"{src}: column '{c}' ({col.dtype}): expected text or integers")
        if to == pl.Int64 and not col.dtype.is_integer():
            raise ValueError(f"{src}: column '{c}' ({col.dtype}): expected integers"
                             + (" (milliseconds)" if c == "t0_ms" else ""))
        try:
            out.append(col.cast(to, strict=True))
        except pl.exceptions.PolarsError as e:
            raise ValueError(f"{src}: column '{c}': cannot read it as {to} ({str(e).splitlines()[0]})") from e
    df = pl.DataFrame(out)
    for c in PRED_KEY:
        nulls = df[c].is_null()
        if nulls.any():
            raise ValueError(f"{src}: rows {_rows(nulls)}: column '{c}': {int(nulls.sum())} null key value(s)")
    return df, feats


def validate(df: pl.DataFrame, keys: pl.DataFrame, future: int, src: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Check a predictions frame against the target agents and align it with them.

    Args:
        df: the file's rows (:func:`read_file`).
        keys: the M target agents in cache order (:func:`satp.data.targets.target_keys`).
        future: T_f, the steps every target must have (1..T_f).
        src: the file's name, for messages.

    Returns pred_world (M, T_f, 2) float64 metres, features (M, F) float64, the feature column names.
    Raises ValueError (one line naming the file, column and first offending rows / keys and their count).
    """
    df, feats = _cast(df, src)
    for c in (*VALUES, *feats):
        bad = df[c].is_null() | ~df[c].is_finite()
        if bad.any():
            raise ValueError(f"{src}: rows {_rows(bad)}: column '{c}': {int(bad.sum())} value(s) that are not "
                             "finite numbers (NaN, inf or empty)")
    bad = (df["step"] < 1) | (df["step"] > future)
    if bad.any():
        raise ValueError(f"{src}: rows {_rows(bad)}: column 'step': {int(bad.sum())} value(s) outside 1..{future} "
                         f"(first: {df['step'].filter(bad).head(3).to_list()})")
    dup = df.filter(pl.struct(list(PRED_KEY)).is_duplicated())
    if dup.height:
        first = dup.unique(list(PRED_KEY), maintain_order=True)
        raise ValueError(f"{src}: {first.height} duplicate key(s) ({', '.join(PRED_KEY)}), {dup.height} rows; "
                         f"first: {_fmt_keys(first)}")
    want = keys.select(pl.int_range(pl.len(), dtype=pl.Int64).alias("__agent"), *KEY) \
        .join(pl.DataFrame({"step": np.arange(1, future + 1, dtype=np.int64)}), how="cross")
    missing = want.join(df, on=list(PRED_KEY), how="anti")
    extra = df.join(want, on=list(PRED_KEY), how="anti")
    if missing.height or extra.height:
        parts = []
        if missing.height:
            parts.append(f"{missing.height} target key(s) missing ({missing['__agent'].n_unique()} agents; every target "
                         f"of `satp export-targets` needs steps 1..{future}), first: "
                         f"{_fmt_keys(missing.sort('__agent', 'step').select(PRED_KEY))}")
        if extra.height:
            parts.append(f"{extra.height} key(s) match no target window, first: {_fmt_keys(extra.select(PRED_KEY))}")
        raise ValueError(f"{src}: " + "; ".join(parts))
    joined = want.join(df, on=list(PRED_KEY), how="left").sort("__agent", "step")
    M = keys.height
    pred = np.stack([joined[c].to_numpy().reshape(M, future) for c in VALUES], axis=-1).astype(np.float64)
    if feats:
        per = joined.group_by("__agent").agg(*[pl.col(c).n_unique().alias(c) for c in feats]).sort("__agent")
        for c in feats:
            varying = per.filter(pl.col(c) > 1)
            if varying.height:
                first = keys[varying["__agent"].head(3).to_list()].select(KEY)
                raise ValueError(f"{src}: column '{c}': differs between the steps of {varying.height} target(s), "
                                 f"first: {_fmt_keys(first)}; a feature column is per agent (the same value on "
                                 "every step row)")
        F = np.stack([joined[c].to_numpy().reshape(M, future)[:, 0] for c in feats], axis=1).astype(np.float64)
    else:
        F = np.zeros((M, 0))
    return pred, F, feats


# -- serving aligned trajectories as a Predictor ---------------------------------------------
class TablePredictor:
    """World-frame trajectories per target agent (cache order) served as a :class:`satp.models.base.Predictor`.

    Args:
        sample_id, slot: (M,) the target agents (sorted by sample, then slot).
        pred_world: (M, T_f, 2) predicted positions, world metres.
        features: (M, F) per-agent features; served as (N, T_h, max(F, 1)) repeated over the history steps
            (F = 0: one all-zero channel, so the SA module's feature path is a constant).
        V, history: slots per sample and T_h of the windows.
    """

    def __init__(self, sample_id: np.ndarray, slot: np.ndarray, pred_world: np.ndarray, features: np.ndarray,
                 V: int, history: int):
        self.V, self.history = int(V), int(history)
        self.flat = np.asarray(sample_id, dtype=np.int64) * self.V + np.asarray(slot, dtype=np.int64)
        if np.any(np.diff(self.flat) <= 0):
            raise ValueError("TablePredictor: target agents must be sorted by sample, then slot, without repeats")
        self.pred_world = np.asarray(pred_world, dtype=np.float64)
        f = np.asarray(features, dtype=np.float32)
        self.features = f if f.shape[1] else np.zeros((len(f), 1), np.float32)
        self.feature_dim = int(self.features.shape[1])

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput:
        idx = slot_mask(batch, slots).reshape(-1).nonzero(as_tuple=False).squeeze(1)
        V = batch["present"].shape[1]
        b = (idx // V).numpy()
        flat = batch["sample_id"].numpy()[b] * self.V + (idx % V).numpy()
        rows = np.searchsorted(self.flat, flat)
        ok = (rows < len(self.flat)) & (self.flat[np.minimum(rows, len(self.flat) - 1)] == flat)
        if not ok.all():
            raise ValueError(f"TablePredictor: no trajectory for {int((~ok).sum())} agent(s) of the batch")
        last = agent_rows(last_observed(batch).double()[:, :, None, :], idx)  # (N, 1, 2) relative to origin
        origin = batch["origin"].double()[torch.from_numpy(b)][:, None, :]
        pred_rel = torch.from_numpy(self.pred_world[rows]) - origin - last
        feat = torch.from_numpy(np.repeat(self.features[rows][:, None, :], self.history, axis=1))
        return PredictorOutput(pred_rel, feat, idx)


# -- writing a predictor's folder ------------------------------------------------------------
def _resolve_run(run_dir: str | Path) -> Path:
    run_dir = Path(run_dir)
    if (run_dir / "run").is_dir() and not (run_dir / "run.json").exists():  # a pipeline --out DIR
        run_dir = run_dir / "run"
    if not (run_dir / "run.json").exists():
        raise FileNotFoundError(f"{run_dir / 'run.json'}: missing; RUN must be a run folder (or a `satp run` "
                                "--out folder) whose run.json names its data folder")
    return run_dir


def _write(run_dir: Path, name: str, predictor, source: dict, force: bool, batch_size: int, quiet: bool) -> dict:
    data_dir = run_data_dir(run_dir)
    windows = DataLayout(data_dir).windows
    dest = RunLayout(run_dir).imported(name)
    if dest.exists() and not force:
        raise ValueError(f"{dest}: predictor {name!r} exists already; give --force to replace it (its "
                         "self-awareness results go with it)")
    with atomic_path(dest) as tmp:
        tmp.mkdir(parents=True)
        write_run_json(tmp, data_dir)  # tmp is dest's sibling: the same relative path
        res = cache_predictor(predictor, windows, RunLayout(tmp).cache, tmp, "predictor", "default", batch_size,
                              {"predictor_name": name, **{k: v for k, v in source.items() if k != "metrics"}}, quiet)
        write_json(RunLayout(tmp).predictor_source, {**source, "name": name, "rows": res["rows"],
                                                     "metrics": res["metrics"]})
    return {"name": name, "folder": str(dest), "rows": res["rows"], "metrics": res["metrics"],
            "features": source.get("features", [])}


def import_predictions(run_dir: str | Path, file: str | Path, name: str, force: bool = False,
                       batch_size: int = 256, quiet: bool = False) -> dict:
    """``satp import-predictions RUN FILE --name NAME``: validate FILE and write RUN/predictors/NAME/.

    Returns {"name", "folder", "rows" (M target agents), "metrics" ({split: ade, fde, step_err, n_agents},
    metres), "features" (column names)}. Nothing is written when FILE fails validation (module docstring).
    """
    check_name(name)
    run_dir = _resolve_run(run_dir)
    store = WindowStore(DataLayout(run_data_dir(run_dir)).windows)
    keys = target_keys(store)
    future = int(store.meta["future"])
    pred, feats, names = validate(read_file(file), keys, future, str(file))
    predictor = TablePredictor(keys["sample_id"].to_numpy(), keys["slot"].to_numpy(), pred, feats,
                               store.array("present").shape[1], int(store.meta["history"]))
    source = {"source": "file", "file": Path(file).name, "file_hash": file_hash(file), "features": names}
    res = _write(run_dir, name, predictor, source, force, batch_size, quiet)
    if not quiet:
        say(f"[import {name}] {res['rows']} target agents, {len(names)} feature column(s) -> {res['folder']}")
    return res


# -- a Python predictor: ``module:Class`` ----------------------------------------------------
def load_class(spec: str, kwargs: dict | None = None):
    """Instantiate ``module:Class`` (or ``module:function``) with ``kwargs``; one-line errors."""
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"predictor {spec!r}: expected 'module:Class', e.g. 'satp.models.cv:ConstantVelocity'")
    try:
        obj = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"predictor {spec!r}: cannot load it ({e})") from e
    try:
        return obj(**(kwargs or {}))
    except TypeError as e:
        raise ValueError(f"predictor {spec!r}: cannot build it with {kwargs or {}} ({e})") from e


class ProtocolPredictor:
    """Any object with ``predict(batch)`` (:mod:`satp.models.base`) as a full Predictor for the cache writer."""

    def __init__(self, obj, future: int, history: int):
        self.obj, self.future, self.history = obj, int(future), int(history)
        if isinstance(obj, torch.nn.Module):
            obj.eval()  # the cache writer runs it under no_grad
        self.feature_dim = int(getattr(obj, "feature_dim", 0) or 0)

    def predict(self, batch: dict, slots: str = "target") -> PredictorOutput:
        out = self.obj.predict(batch)
        return as_predictor_output(out, batch, "target", self.future, self.history)


def cache_python_predictor(run_dir: str | Path, spec: str, name: str, kwargs: dict | None = None,
                           force: bool = False, batch_size: int = 256, quiet: bool = False) -> dict:
    """Run ``module:Class`` in-process over the run's windows and write RUN/predictors/NAME/ (as
    :func:`import_predictions` does for a file). Same return value."""
    check_name(name)
    run_dir = _resolve_run(run_dir)
    store = WindowStore(DataLayout(run_data_dir(run_dir)).windows)
    obj = load_class(spec, kwargs)
    if not callable(getattr(obj, "predict", None)):
        raise ValueError(f"predictor {spec!r}: the object has no predict(batch) method")
    predictor = ProtocolPredictor(obj, int(store.meta["future"]), int(store.meta["history"]))
    source = {"source": "python", "class": spec, "kwargs": kwargs or {}, "features": []}
    return _write(run_dir, name, predictor, source, force, batch_size, quiet)
