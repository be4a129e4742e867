"""Evaluation: join predictions and diagnostics and compute the metrics of Tables I-VI.

Reads ``RUN_DIR/predictions/*.parquet`` and ``RUN_DIR/diagnostics/*.parquet``
(schemas ``predictions`` / ``diagnostics``), joins every diagnostics row
``(method, variant)`` with the predictions of its ``(pred_method,
pred_variant)`` on ``(sample_id, slot, step)``, keeps ``split == 'test'`` of
every dataset present (the in-distribution test split and each test-only shift
set) and writes ``RUN_DIR/metrics.parquet`` (schema ``metrics``) plus
``RUN_DIR/metrics.manifest.json``.

Every row is computed per *test set* (column ``test_set``, beside ``dataset``):
``test_sets`` (``[evaluate] test_sets``, :mod:`satp.eval.test_sets`) groups the
test windows: one set per dataset by default (``test_set = dataset``), one per
location, or named sets. The assignment is written to
``RUN_DIR/test_sets.parquet``, which ``satp calibrate`` and the report read.

Rows (``agent_group = 'all'`` except Table VI):

* I: every diagnostic method's default variant (``default``; for ``sa``
  ``concat-lstm-distance``), plus every variant that matches no other table,
  error kinds ``ade`` (error ADE vs ``score_ade``) and ``fde`` (FDE vs
  ``score_fde``);
* II: sa ``<fusion>-<estimator>-distance``, fusion in gf/add/concat,
  estimator in none/mlp/conv/lstm;
* III: sa ``concat-lstm-<label>``, label in velocity/position/distance;
* IV: sa ``concat-lstm-distance`` (two-stage) and ``concat-lstm-distance-joint``;
* V: sa default, ``step1..stepT``: the error at step k vs ``est`` at step k;
* VI: sa default, ade and fde per ``agent_group`` (every group present).

Errors are in metres; ``mean_error`` is the mean error of the method's own
trajectories on those agents (equal to ``aucoc_random`` by definition). An
unobserved future step (``target_policy = "t0"`` windows: ``err`` null in the
predictions) never counts: ADE is over each agent's observed steps, an agent
unobserved at its last step has no FDE row, a step-k row only the agents
observed at step k (``n`` counts what was used).
"""

from __future__ import annotations

import warnings
import zlib
from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import DataLayout, RunLayout
from satp.eval import metrics as M
from satp.console import progress
from satp.commit import Commit, settle
from satp.io import file_hash, make_manifest, manifest_matches, write_json, write_parquet
from satp.contracts.methods import METHOD_ORDER, SA, SA_DEFAULT, SA_JOINT, TABLE_II, TABLE_III, split_seed  # noqa: F401
from satp.contracts.schemas import load as load_schema
from satp.contracts.paths import run_data_dir
from satp.eval import test_sets as TS

MANIFEST_NAME = "metrics.manifest.json"
SPLIT = "test"
_GROUP_KEYS = ["method", "variant", "dataset", "test_set", "error_kind", "agent_group"]
_JOIN = ["sample_id", "slot", "step"]


def tables_for(method: str, variant: str) -> list[str]:
    """The ADE/FDE tables (of I-IV) that a (method, variant) belongs to, for agent_group 'all'."""
    if method != SA:
        return ["I"]
    if split_seed(variant)[0] == SA_JOINT:  # the single-stage model, one seed of it too: Table IV
        return ["IV"]
    out = []
    if variant == SA_DEFAULT:
        out.append("I")
    if variant in TABLE_II:
        out.append("II")
    if variant in TABLE_III:
        out.append("III")
    if variant in (SA_DEFAULT, SA_JOINT):
        out.append("IV")
    return out or ["I"]


def _files(run_dir: Path, sub: str) -> list[Path]:
    files = sorted((run_dir / sub).glob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"{run_dir / sub}: no parquet files (expected {sub}/<method>__<variant>.parquet)")
    return files


def scan_tables(run_dir: Path, sub: str, schema_name: str) -> pl.LazyFrame:
    """Every ``RUN_DIR/<sub>/*.parquet`` (predictions or diagnostics), validated against its schema and conformed."""
    return _scan_valid(_files(run_dir, sub), schema_name)


def _scan_valid(files: list[Path], schema_name: str) -> pl.LazyFrame:
    schema = load_schema(schema_name)
    frames = []
    for f in files:
        lf = pl.scan_parquet(f)
        schema.validate(lf, source=str(f))
        frames.append(schema.conform(lf))
    return pl.concat(frames)


def load_joined(run_dir: str | Path) -> pl.DataFrame:
    """Per-step test rows of every diagnostic with its trajectory's errors.

    Columns: method, variant, dataset, record, sample_id, slot, step, agent_group,
    est, score_ade, score_fde, err, ade, fde (errors in metres). Raises
    ValueError naming the diagnostic when its trajectory rows are missing or
    duplicated.
    """
    run_dir = Path(run_dir)
    diag = (
        scan_tables(run_dir, "diagnostics", "diagnostics")
        .filter(pl.col("split") == SPLIT)
        .select("method", "variant", "pred_method", "pred_variant", "dataset", "record", *_JOIN,
                "agent_group", "est", "score_ade", "score_fde")
    )
    pred = (
        scan_tables(run_dir, "predictions", "predictions")
        .filter(pl.col("split") == SPLIT)
        .select(pl.col("method").alias("pred_method"), pl.col("variant").alias("pred_variant"),
                *_JOIN, "err", "ade", "fde")
    ).collect()
    pkeys = ["pred_method", "pred_variant", *_JOIN]
    dup = pred.group_by(pkeys).len().filter(pl.col("len") > 1)
    if dup.height:
        raise ValueError(f"{run_dir / 'predictions'}: {dup.height} duplicated (method, variant, sample_id, slot, "
                         f"step) key(s), first: {dup.sort(pkeys).row(0)[:-1]}")
    joined = diag.collect().join(pred, on=pkeys, how="left")
    missing = joined.filter(pl.col("ade").is_null())  # err is null at an unobserved step; ade never
    if missing.height:
        first = missing.sort(["method", "variant", *_JOIN]).row(0, named=True)
        raise ValueError(
            f"{run_dir / 'diagnostics'}: {missing.height} test row(s) have no trajectory in predictions; first: "
            f"method={first['method']} variant={first['variant']} needs pred_method={first['pred_method']} "
            f"pred_variant={first['pred_variant']} sample_id={first['sample_id']} slot={first['slot']} "
            f"step={first['step']}"
        )
    return joined.drop("pred_method", "pred_variant")


def _long_rows(joined: pl.DataFrame) -> pl.DataFrame:
    """One row per (group key, agent or agent-step) with columns error, score; deterministic order."""
    keys = ["method", "variant", "dataset", "test_set", "sample_id", "slot"]
    agents = joined.group_by(keys).agg(pl.col("agent_group", "ade", "fde", "score_ade", "score_fde").first())
    kinds = [
        agents.select(*keys, "agent_group", pl.lit(k).alias("error_kind"),
                      pl.col(k).alias("error"), pl.col(f"score_{k}").alias("score"))
        for k in ("ade", "fde")
    ]
    per_agent = pl.concat(kinds)
    parts = [per_agent.with_columns(pl.lit("all").alias("agent_group"))]
    is_def = (pl.col("method") == SA) & (pl.col("variant") == SA_DEFAULT)
    parts.append(per_agent.filter(is_def))  # Table VI: real groups
    steps = joined.filter(is_def).select(
        *keys, pl.lit("all").alias("agent_group"),
        pl.format("step{}", pl.col("step")).alias("error_kind"), pl.col("err").alias("error"),
        pl.col("est").alias("score"),
    )
    parts.append(steps)
    cols = [*_GROUP_KEYS, "sample_id", "slot", "error", "score"]
    # an unobserved step (err null) or an agent unobserved at its last step (fde null) has no error
    return (pl.concat([p.select(cols) for p in parts]).filter(pl.col("error").is_not_null())
            .sort([*_GROUP_KEYS, "sample_id", "slot"]))


def _row_seed(seed: int, key: tuple) -> int:
    """A per-row bootstrap seed that depends only on the global seed and the row key."""
    crc = zlib.crc32("|".join(map(str, key)).encode())
    return int(np.random.SeedSequence([seed, crc]).generate_state(1)[0])


def _metric_row(e: np.ndarray, s: np.ndarray, n_boot: int, seed: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # undefined SAS is reported as null below
        val = M.sas(e, s)
        lo, hi = M.sas_bootstrap(e, s, n_boot=n_boot, seed=seed)
    nan_none = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
    return {
        "n": int(e.size),
        "mean_error": float(np.mean(e)),
        "aucoc_random": M.aucoc_random(e),
        "aucoc": M.aucoc(e, s),
        "aucoc_optimal": M.aucoc_optimal(e),
        "sas": nan_none(val),
        "sas_lo": nan_none(lo),
        "sas_hi": nan_none(hi),
    }


def _tables_of_key(method: str, variant: str, kind: str, group: str) -> list[str]:
    if group != "all":
        return ["VI"]
    if kind.startswith("step"):
        return ["V"]
    return tables_for(method, variant)


def compute_metrics(joined: pl.DataFrame, n_boot: int = 200, seed: int = 0) -> pl.DataFrame:
    """The metrics table (schema ``metrics``) from :func:`load_joined`'s frame, sorted rows.

    SAS is null where it is undefined (all errors equal); ``sas_lo/hi`` are
    null when ``n_boot == 0``. A frame without column ``test_set`` (no test sets attached:
    :func:`satp.eval.test_sets.attach`) is grouped per dataset (``test_set = dataset``). A row's
    bootstrap seed depends on (method, variant, test set, error kind, agent group), so a run with one
    set per dataset gets the numbers it got before test sets existed.
    """
    if "test_set" not in joined.columns:
        joined = joined.with_columns(pl.col("dataset").alias("test_set"))
    long = _long_rows(joined)
    groups = long.partition_by(_GROUP_KEYS, as_dict=True, maintain_order=True)
    rows = []
    for key, g in progress(groups.items(), desc="evaluate", unit="group", disable=None):
        method, variant, dataset, test_set, kind, group = key
        seed_key = (method, variant, test_set, kind, group)
        stats = _metric_row(g["error"].to_numpy(), g["score"].to_numpy(), n_boot, _row_seed(seed, seed_key))
        for table in _tables_of_key(method, variant, kind, group):
            rows.append({"paper_table": table, "method": method, "variant": variant, "dataset": dataset,
                         "test_set": test_set, "split": SPLIT, "error_kind": kind, "agent_group": group, **stats})
    schema = load_schema("metrics")
    df = pl.DataFrame(rows, schema=schema.polars_schema())
    df = df.sort(["paper_table", "method", "variant", "dataset", "test_set", "split", "error_kind", "agent_group"])
    schema.validate(df, source="metrics")
    undefined = df.filter(pl.col("sas").is_null())
    if undefined.height:
        first = undefined.select(_GROUP_KEYS).row(0)
        warnings.warn(f"{undefined.height} metric row(s) have undefined SAS (all errors equal, stored as null); "
                      f"first: {first}", RuntimeWarning, stacklevel=2)
    return df


def _inputs(run_dir: Path, data_dir: Path | None) -> dict[str, str]:
    files = _files(run_dir, "predictions") + _files(run_dir, "diagnostics")
    out = {str(f.relative_to(run_dir)): file_hash(f) for f in files}
    if data_dir is not None and (DataLayout(data_dir).windows / "samples.parquet").exists():
        out["data:windows/samples.parquet"] = file_hash(DataLayout(data_dir).windows / "samples.parquet")
    return out


def evaluate(run_dir: str | Path, n_boot: int = 200, seed: int = 0, test_sets: TS.Spec = TS.DEFAULT,
             data_dir: str | Path | None = None) -> pl.DataFrame:
    """Compute and write ``RUN_DIR/metrics.parquet`` and ``RUN_DIR/test_sets.parquet``; return the metrics.

    ``test_sets``: how the test windows are grouped (:mod:`satp.eval.test_sets`: ``"dataset"``,
    ``"location"`` or a table of named sets); ``data_dir``: DATA_DIR for the windows' locations (default:
    run.json's). Skips the work when ``RUN_DIR/metrics.manifest.json`` matches the input file hashes,
    ``n_boot``, ``seed`` and ``test_sets``. The Parquet key-value metadata holds the same provenance.
    """
    run_dir = Path(run_dir)
    test_sets = TS.check_spec(test_sets)
    data = Path(data_dir) if data_dir is not None else (
        run_data_dir(run_dir, required=False) if TS.needs_location(test_sets) else None)
    out = RunLayout(run_dir).metrics
    params = {"n_boot": int(n_boot), "seed": int(seed), "split": SPLIT, "test_sets": test_sets}
    settle(run_dir)  # its inputs as one state: a commit a killed writer left half done is finished first
    manifest = make_manifest("evaluate", _inputs(run_dir, data if TS.needs_location(test_sets) else None), params)
    if out.exists() and RunLayout(run_dir).test_sets.exists() and manifest_matches(run_dir / MANIFEST_NAME, manifest):
        return read_metrics(out)
    joined = load_joined(run_dir)
    sets = TS.assign(joined.select("sample_id", "dataset", "record"), test_sets, data)
    df = compute_metrics(TS.attach(joined, sets), n_boot=n_boot, seed=seed)
    meta = {"stage": "evaluate", "inputs": manifest["inputs"], "params": params, "manifest_key": manifest["key"],
            "code_version": manifest["code_version"]}
    with Commit(run_dir, "evaluate", hint="satp evaluate {folder}") as c:  # test sets + metrics + manifest at one point
        write_parquet(sets.to_arrow().cast(load_schema("test_sets").arrow_schema()),
                      c.path(RunLayout(run_dir).test_sets.name), metadata=meta)
        write_parquet(df.to_arrow().cast(load_schema("metrics").arrow_schema()), c.path(out.name), metadata=meta)
        write_json(c.path(MANIFEST_NAME), manifest)
        c.commit()
    return df


def trajectory_errors(run_dir: str | Path, split: str = SPLIT) -> pl.DataFrame:
    """Mean ADE / FDE (m) of every trajectory in ``RUN_DIR/predictions`` (predictor, cv, ...) per test set.

    Columns method, variant, dataset, test_set, split, ade, fde, n (target agents, each once). The sets are
    ``RUN_DIR/test_sets.parquet``'s (one per dataset without it). An agent whose last step is unobserved has
    no FDE (``target_policy = "t0"``) and is left out of that mean only.
    """
    run_dir = Path(run_dir)
    pred = (scan_tables(run_dir, "predictions", "predictions").filter(pl.col("split") == split)
            .group_by("method", "variant", "dataset", "sample_id", "slot").agg(pl.col("ade", "fde").first())
            .collect())
    pred = TS.attach(pred, TS.read(run_dir) if split == SPLIT else None)
    return (pred.group_by("method", "variant", "dataset", "test_set")
            .agg(pl.col("ade").mean(), pl.col("fde").mean(), pl.len().alias("n"))
            .with_columns(pl.lit(split).alias("split"))
            .select("method", "variant", "dataset", "test_set", "split", "ade", "fde", "n")
            .sort("method", "variant", "dataset", "test_set"))


def read_metrics(path: str | Path) -> pl.DataFrame | None:
    """``metrics.parquet`` as a frame (None when absent); old runs' column ``table`` is read as ``paper_table``."""
    path = Path(path)
    if not path.exists():
        return None
    df = pl.read_parquet(path)
    return df.rename({"table": "paper_table"}) if "table" in df.columns else df


def _label(method: str, variant: str) -> str:
    if variant == "default" or (method == SA and variant == SA_DEFAULT):
        return method
    return f"{method}[{variant}]"


def seeds_line(metrics_df: pl.DataFrame) -> str:
    """How many seeds the metrics rest on, one line for the terminal: every method with one seed (the demo), or
    the methods with several (variants named ``...-seed<k>`` / ``seed<k>``, :func:`split_seed`) and their count."""
    seeds: dict[tuple[str, str], set] = {}
    for m, v in metrics_df.select("method", "variant").unique().iter_rows():
        base, seed = split_seed(v)
        seeds.setdefault((m, base), set()).add(seed)
    multi = sorted((k, len(s)) for k, s in seeds.items() if len(s) > 1)
    if not multi:
        return ("seeds: one seed for every method (no spread: an order between two methods may flip with the "
                "seed or the CPU)")
    return "seeds: " + ", ".join(f"{_label(*k)} {n}" for k, n in multi) + "; every other method one seed"


def headline(metrics_df: pl.DataFrame) -> str:
    """Compact text table: Table I rows, method x test set, cells 'SAS ADE / SAS FDE'."""
    t = metrics_df.filter((pl.col("paper_table") == "I") & (pl.col("agent_group") == "all")
                          & pl.col("error_kind").is_in(["ade", "fde"]))
    if t.height == 0:
        return "(no Table I rows)"
    if "test_set" in t.columns:  # a run written before test sets: per dataset
        t = t.with_columns(pl.col("test_set").alias("dataset"))
    datasets = sorted(t["dataset"].unique().to_list())
    fmt = lambda x: "   nan" if x is None else f"{0.0 if abs(x) < 5e-4 else x:6.3f}"  # noqa: E731
    cells: dict[tuple[str, str], dict[str, dict[str, str]]] = {}
    for r in t.iter_rows(named=True):  # a few dozen rows: presentation only
        cells.setdefault((r["method"], r["variant"]), {}).setdefault(r["dataset"], {})[r["error_kind"]] = fmt(r["sas"])
    order = lambda mv: (METHOD_ORDER.index(mv[0]) if mv[0] in METHOD_ORDER else len(METHOD_ORDER), mv)  # noqa: E731
    keys = sorted(cells, key=order)
    w = max(len("method"), *(len(_label(*k)) for k in keys))
    cw = [max(15, len(d)) for d in datasets]
    lines = ["SAS ADE / SAS FDE (test split)",
             f"{'method':<{w}}  " + "  ".join(f"{d:>{c}}" for d, c in zip(datasets, cw))]
    for k in keys:
        vals = [cells[k].get(d, {}) for d in datasets]
        lines.append(f"{_label(*k):<{w}}  " + "  ".join(
            f"{v.get('ade', '-'):>6} / {v.get('fde', '-'):>6}".rjust(c) for v, c in zip(vals, cw)))
    return "\n".join(lines)
