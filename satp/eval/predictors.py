"""Every predictor of a run side by side: ADE / FDE and self-awareness results per predictor.

A run holds its own stage-1 predictor (``RUN_DIR/predictions/predictor__default.parquet``:
GRIP++, or an imported one when the run was built from a file), constant velocity
(``cv``) and any further predictors ``RUN_DIR/predictors/<NAME>/`` (:mod:`satp.stages.imported`,
each a run folder of its own with its own SA variants, metrics and calibration).
:func:`predictor_summary` is the table the run's report (:mod:`satp.report.predictors`)
and ``satp query`` (view ``predictor_summary``) show.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from satp.contracts.layout import RunLayout
from satp.contracts.methods import SA, SA_DEFAULT
from satp.io import read_json


def _predictions_summary(path: Path, label: str) -> pl.DataFrame:
    """Per split: agents, mean ADE and FDE (m) of a predictions table (one row per agent at ``step`` 1).

    The means are numpy's pairwise sums over the agents in file order, so equal tables give equal
    numbers to the last bit (a parallel group-by's summation order varies with the scheduler: one
    unit in the last place between two equal tables, seen under load).
    """
    df = pl.read_parquet(path, columns=["split", "step", "ade", "fde"]).filter(pl.col("step") == 1)
    rows = [{"split": split, "n_agents": g.height, "ade": float(np.mean(g["ade"].to_numpy())),
             "fde": float(np.mean(g["fde"].to_numpy()))}
            for (split,), g in df.group_by("split", maintain_order=True)]
    schema = {"split": df.schema["split"], "n_agents": pl.UInt32, "ade": pl.Float64, "fde": pl.Float64}
    return pl.DataFrame(rows, schema=schema).with_columns(pl.lit(label).alias("predictor"))


def _sas(t: pl.DataFrame, method: str, variant: str, what: str) -> pl.DataFrame:
    """One row per split: {what}_variant (or method), mean SAS over datasets for ADE and FDE."""
    r = t.filter((pl.col("method") == method) & (pl.col("variant") == variant))
    name = variant if what.startswith("sa") else method
    return r.group_by("split").agg(
        pl.lit(name).alias(f"{what}_variant" if what.startswith("sa") else what),
        pl.col("sas").filter(pl.col("error_kind") == "ade").mean().alias(f"{what}_sas_ade"),
        pl.col("sas").filter(pl.col("error_kind") == "fde").mean().alias(f"{what}_sas_fde"))


def _sa_of(run: Path, label: str) -> pl.DataFrame | None:
    """A run's self-awareness results on the test split (all agents; SAS averaged over test sets): the
    paper's SA variant (else the first), the best SA variant and the best no-learning floor by mean SAS."""
    m = RunLayout(run).metrics
    if not m.exists():
        return None
    df = pl.read_parquet(m)
    df = df.rename({"table": "paper_table"}) if "table" in df.columns else df
    t = df.filter(((pl.col("method") == SA) | pl.col("method").str.starts_with("floor_"))
                  & (pl.col("agent_group") == "all") & pl.col("error_kind").is_in(["ade", "fde"])) \
        .unique(["method", "variant", "dataset", *(["test_set"] if "test_set" in df.columns else []), "split",
                 "error_kind"], keep="first", maintain_order=True)  # one row per test set
    if t.height == 0:
        return None
    mean = t.group_by("method", "variant").agg(pl.col("sas").mean()).sort("sas", "method", "variant",
                                                                          descending=[True, False, False],
                                                                          nulls_last=True)
    parts = []
    sa = mean.filter(pl.col("method") == SA)
    if sa.height:
        vs = sorted(sa["variant"].to_list())
        parts += [_sas(t, SA, SA_DEFAULT if SA_DEFAULT in vs else vs[0], "sa"), _sas(t, SA, sa["variant"][0], "sa_best")]
    fl = mean.filter(pl.col("method") != SA)
    if fl.height:
        parts.append(_sas(t, fl["method"][0], fl["variant"][0], "floor_best"))
    if not parts:
        return None
    out = parts[0]
    for p in parts[1:]:
        out = out.join(p, on="split", how="full", coalesce=True)
    return out.with_columns(pl.lit(label).alias("predictor"))


def _dtype(c: str):
    if c == "n_agents":
        return pl.Int64
    return pl.String if c in ("predictor", "source", "split", "floor_best") or c.endswith("variant") else pl.Float64


def predictor_summary(run_dir: str | Path) -> pl.DataFrame:
    """One row per predictor of RUN_DIR and split: predictor (``predictor`` = the run's own, ``cv``, then each
    imported NAME), source, n_agents, ade, fde (m, mean over the split's target agents), and the SA results on
    the test split (all agents, SAS averaged over the test datasets): the paper's variant (``sa_variant``,
    ``sa_sas_ade``, ``sa_sas_fde``; the first trained when the paper's is absent), the best SA variant by mean
    SAS (``sa_best_*``) and the best no-learning floor (``floor_best``, ``floor_best_sas_*``); null where not
    computed."""
    run_dir = Path(run_dir)
    lay = RunLayout(run_dir)
    parts, sas = [], []
    own = lay.table("predictions", "predictor")
    own_src = read_json(lay.predictor_source).get("source", "file") if lay.predictor_source.exists() else "built-in"
    if own.exists():
        parts.append(_predictions_summary(own, "predictor").with_columns(pl.lit(own_src).alias("source")))
        s = _sa_of(run_dir, "predictor")
        if s is not None:
            sas.append(s)
    cv = lay.table("predictions", "cv")
    if cv.exists():
        parts.append(_predictions_summary(cv, "cv").with_columns(pl.lit("built-in").alias("source")))
    for name in RunLayout(run_dir).imported_names():
        sub = lay.imported(name)
        p = RunLayout(sub).table("predictions", "predictor")
        if not p.exists():
            continue
        src = read_json(RunLayout(sub).predictor_source).get("source", "file")
        parts.append(_predictions_summary(p, name).with_columns(pl.lit(src).alias("source")))
        s = _sa_of(sub, name)
        if s is not None:
            sas.append(s)
    cols = ["predictor", "source", "split", "n_agents", "ade", "fde", "sa_variant", "sa_sas_ade", "sa_sas_fde",
            "sa_best_variant", "sa_best_sas_ade", "sa_best_sas_fde", "floor_best", "floor_best_sas_ade",
            "floor_best_sas_fde"]
    if not parts:
        return pl.DataFrame(schema={c: _dtype(c) for c in cols})
    df = pl.concat(parts, how="diagonal_relaxed")
    if sas:
        df = df.join(pl.concat(sas, how="diagonal_relaxed"), on=["predictor", "split"], how="left")
    for c in cols:
        if c not in df.columns:
            df = df.with_columns(pl.lit(None, dtype=_dtype(c)).alias(c))
    order = {"predictor": 0, "cv": 1}
    return df.select(cols).with_columns(pl.col("n_agents").cast(pl.Int64)).sort(
        pl.col("predictor").replace_strict(order, default=2, return_dtype=pl.Int64), "predictor", "split")
