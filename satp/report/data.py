"""What a report reads from a run: metrics, efficiency, per-agent errors and scores, run facts.

Everything is read columnar (polars / DuckDB through :func:`satp.query.connect`);
a table the run did not write comes back as ``None`` so the page can say
"not computed in this run".
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from satp.contracts.layout import DataLayout, RunLayout
from satp.contracts.methods import is_hybrid
from satp.query import connect, resolve

#: Display names of the methods (column ``method``).
DISPLAY = {
    "sa": "Ours (self-awareness)",
    "mu_nmap": "MU (NMaP)",
    "mu_entropy": "MU (APE/FPE)",
    "mc_dropout": "EU (MC dropout)",
    "ensemble": "EU (deep ensemble)",
    "ae": "AE-based",
    "predictor": "Predictor (GRIP++-style)",
    "joint": "Single-stage (weighting)",
    "mu": "MU predictor",
    "cv": "Constant velocity",
    "floor_speed": "Floor: last-step speed (no learning, beyond the paper)",
    "floor_accel": "Floor: last-step acceleration (no learning, beyond the paper)",
    "floor_path": "Floor: predicted path length (no learning, beyond the paper)",
    "floor_fitted": "Floor: gradient-boosted kinematic regression (beyond the paper)",
    "floor_gbt": "Floor: gradient-boosted trees, L1, on full-history kinematics, neighbours and the predicted path (beyond the paper)",
}
#: Row order of Table I (others follow alphabetically).
METHOD_ORDER = ("mu_nmap", "mu_entropy", "mc_dropout", "ensemble", "ae", "sa", "joint",
                "floor_speed", "floor_accel", "floor_path", "floor_fitted", "floor_gbt")
GROUP_DISPLAY = {
    "small_vehicle": "Small vehicle",
    "big_vehicle": "Big vehicle",
    "pedestrian": "Pedestrian",
    "two_wheeler": "Motorcyclist and bicyclist",
    "unknown": "Unknown",
    "all": "All",
}
DATASET_DISPLAY = {"sind": "SinD", "interaction": "INTERACTION"}


#: The report's name of a hybrid SA variant (``-resid-gbt``: floor_gbt's estimate plus a learned correction), so
#: that no reader takes it for a pure learned module.
HYBRID_DISPLAY = "Hybrid: floor_gbt + learned residual (beyond the paper; not a pure learned module)"


def display(method: str, variant: str | None = None) -> str:
    """The report's name of a method; an unlisted ``floor_*`` is named as a floor; an SA ``variant`` that is a
    hybrid (:func:`satp.contracts.methods.is_hybrid`) is named :data:`HYBRID_DISPLAY`."""
    if method == "sa" and variant is not None and is_hybrid(variant):
        return HYBRID_DISPLAY
    if method not in DISPLAY and method.startswith("floor_"):
        return f"Floor: {method.removeprefix('floor_')} (beyond the paper)"
    return DISPLAY.get(method, method)


def method_rank(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def dataset_rank(dataset: str) -> tuple[int, str]:
    return (0 if dataset == "sind" else 1, dataset)


def split_rank(split: str) -> tuple[int, str]:
    return ({"test": 0, "val": 1, "train": 2}.get(split, 3), split)


def by_test_set(df: pl.DataFrame | None) -> pl.DataFrame | None:
    """``df`` with column ``dataset`` holding the test set (column ``test_set`` of metrics, coverage, alarms,
    slices: :mod:`satp.eval.test_sets`), so every table and figure of the report that is keyed by dataset shows
    one entry per test set. With the default sets (one per dataset, ``test_set = dataset``) nothing changes; a
    table written before test sets existed (no ``test_set``) is returned as it is."""
    if df is None or "test_set" not in df.columns:
        return df
    return df.with_columns(pl.col("test_set").alias("dataset"))


def read_optional(path: Path) -> pl.DataFrame | None:
    """``pl.read_parquet(path)`` or None when the file is absent."""
    return pl.read_parquet(path) if path.exists() else None


def agent_scores(run_dir: Path, split: str = "test") -> pl.DataFrame | None:
    """One row per diagnosed agent: method, variant, pred_method, pred_variant, dataset, split,
    sample_id, slot, agent_group, ade, fde (m, of the diagnosed trajectory), score_ade, score_fde.

    Joins diagnostics with the predictions they name on (sample_id, slot, step);
    None when either table is missing or they do not join.
    """
    if not any((RunLayout(run_dir).predictions).glob("*.parquet")) or not any((RunLayout(run_dir).diagnostics).glob("*.parquet")):
        return None
    con = connect(run_dir)
    try:
        cur = con.sql(
            """
            SELECT d.method, d.variant, d.pred_method, d.pred_variant, d.dataset, d.split,
                   d.sample_id, d.slot, d.agent_group, p.ade, p.fde, d.score_ade, d.score_fde
            FROM diagnostics d JOIN predictions p
              ON p.method = d.pred_method AND p.variant = d.pred_variant
             AND p.sample_id = d.sample_id AND p.slot = d.slot AND p.step = d.step
            WHERE d.step = 1 AND d.split = ?
            ORDER BY d.method, d.variant, d.sample_id, d.slot
            """,
            params=[split],
        )
        df = pl.from_arrow(cur.to_arrow_table())
    finally:
        con.close()
    return df if df.height else None


def agent_steps(run_dir: Path, method: str, variant: str, keys: pl.DataFrame) -> pl.DataFrame:
    """Per-step rows (step, pred_x, pred_y, gt_x, gt_y in world m, err, est in m) of the agents in
    ``keys`` (columns sample_id, slot) for one diagnostic method/variant, ordered by agent and step."""
    con = connect(run_dir)
    try:
        con.register("keys", keys.select("sample_id", "slot").to_arrow())
        cur = con.sql(
            """
            SELECT d.sample_id, d.slot, d.step, p.pred_x, p.pred_y, p.gt_x, p.gt_y, p.err, d.est
            FROM diagnostics d
            JOIN keys k ON k.sample_id = d.sample_id AND k.slot = d.slot
            JOIN predictions p
              ON p.method = d.pred_method AND p.variant = d.pred_variant
             AND p.sample_id = d.sample_id AND p.slot = d.slot AND p.step = d.step
            WHERE d.method = ? AND d.variant = ?
            ORDER BY d.sample_id, d.slot, d.step
            """,
            params=[method, variant],
        )
        return pl.from_arrow(cur.to_arrow_table())
    finally:
        con.close()


def run_facts(run_dir: Path) -> dict:
    """Facts about the run: run.json, data dir, per dataset/split counts, configs and seeds."""
    data_dir, _ = resolve(run_dir)
    run_json = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    counts = None
    if data_dir is not None and (DataLayout(data_dir).windows / "samples.parquet").exists():
        s = pl.read_parquet(DataLayout(data_dir).windows / "samples.parquet")
        counts = (
            s.group_by("dataset", "split")
            .agg(
                pl.col("record").n_unique().alias("records"),
                pl.len().alias("samples"),
                pl.col("n_agents").sum().alias("agents"),
                pl.col("n_targets").sum().alias("targets"),
            )
            .with_columns(
                (pl.col("dataset") != "sind").alias("_d"),
                pl.col("split").replace_strict({"test": 0, "val": 1, "train": 2}, default=3).alias("_s"),
            )
            .sort("_d", "dataset", "_s")
            .drop("_d", "_s")
        )
    configs = {}
    for p in sorted(run_dir.glob("**/config.json")):
        try:
            configs[str(p.relative_to(run_dir))] = json.loads(p.read_text())
        except ValueError:
            configs[str(p.relative_to(run_dir))] = {"error": "not valid JSON"}
    meta = {}
    if data_dir is not None and (DataLayout(data_dir).windows / "meta.json").exists():
        meta = json.loads((DataLayout(data_dir).windows / "meta.json").read_text())
    seeds = find_seeds({"run.json": run_json, **configs})
    return {"run_json": run_json, "data_dir": data_dir, "counts": counts, "configs": configs,
            "windows_meta": meta, "seeds": seeds}


def find_seeds(obj, prefix: str = "") -> dict[str, object]:
    """Every key containing 'seed' in a nested JSON object, as dotted path -> value."""
    out: dict[str, object] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            path = f"{prefix}.{k}" if prefix else str(k)
            if "seed" in str(k).lower() and not isinstance(v, (dict, list)):
                out[path] = v
            else:
                out.update(find_seeds(v, path))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.update(find_seeds(v, f"{prefix}[{i}]"))
    return out
