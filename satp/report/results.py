"""The run's headline numbers, seed-aware: what the verdict, the headline tables and ``--markdown`` show.

Method roles (generic, so new methods need no code here):

* a *floor* is every diagnostic method whose name starts with ``floor_`` (no deep learning);
* the *predictor* (and constant velocity, ``cv``) are trajectories, not diagnostics;
* a *hybrid* is an SA variant that learns a residual on top of a fitted floor (``-resid-gbt``:
  floor_gbt's estimate plus a learned correction, :func:`satp.contracts.methods.is_hybrid`); it is
  neither a floor nor a pure learned module, and the verdict counts it apart;
* every other diagnostic method is a *learned self-awareness method* (the SA module's variants,
  the single-stage variant, MU, MC dropout, the ensemble, the AE, and whatever is added).

Seeds: a multi-seed run names each seed's variant with :func:`satp.contracts.methods.with_seed`
(``concat-lstm-distance-seed1``, a baseline's ``seed1``); :func:`split_seed` recovers (variant, seed).
A *row* of the headline is one (method, variant without its seed); its value is the mean over
its seeds, with the min-max spread.

Test sets: every headline frame is per *test set* (:mod:`satp.eval.test_sets`); its column ``dataset``
holds the test set's name (:func:`satp.report.data.by_test_set`: the dataset itself with the default
sets, one per dataset), and :meth:`Headline.test_splits` orders them as ``RUN_DIR/test_sets.parquet``
does (``set_order``).

**Ordering rule** (:func:`ordering`): "A ranks above B" is *established* only when every seed of A
is above every seed of B (min over A's seeds > max over B's seeds, so the two spreads do not
overlap), at least one of them has more than one seed, and, where the rows carry the test set's
bootstrap interval (SAS), that gap between the spreads is wider than the larger of the two methods'
95 % half-intervals (mean over seeds): seeds that agree on a gap smaller than the test set's own
sampling noise do not make an order ("within noise"). When both have one seed the order is that
seed's ("one seed"); otherwise it is *not established*.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import polars as pl

from satp.contracts.layout import RunLayout
from satp.contracts.methods import DEFAULT_VARIANT, SA, is_hybrid as _hybrid_variant, split_seed
from satp.eval import test_sets as TS
from satp.report.data import by_test_set

#: Diagnostic methods that were trained by another folder's training (budget.json owner).
TRAINED_BY = {"mu_nmap": "mu", "mu_entropy": "mu", "mc_dropout": "predictor"}
#: A learned method with fewer optimiser steps than this fraction of the predictor's is under-trained.
UNDER_TRAINED = 0.5
TRAJECTORIES = ("predictor", "cv")
SAS_TABLES = ("I", "II", "III", "IV")
KEY = ["method", "base", "dataset", "split", "error_kind"]


def is_floor(method: str, base: str | None = None) -> bool:
    """A no-learning floor (``floor_*``); ``base``: ignored (the predicates of :func:`best` take both)."""
    return method.startswith("floor_")


def is_hybrid(method: str, base: str | None = None) -> bool:
    """An SA variant ``base`` that learns a residual on top of a fitted floor (``-resid-gbt``)."""
    return method == SA and base is not None and _hybrid_variant(base)


def is_learned_sa(method: str, base: str | None = None) -> bool:
    """A pure learned self-awareness method: every diagnostic method but the floors, the hybrids (when ``base``,
    the variant, is given) and the trajectories."""
    return not is_floor(method) and method not in TRAJECTORIES and not is_hybrid(method, base)


def with_seed_columns(df: pl.DataFrame) -> pl.DataFrame:
    """``df`` (column ``variant``) with ``base`` (the variant without its seed suffix) and ``seed`` (Int64, null
    when unsuffixed)."""
    names = df["variant"].unique().to_list()
    parts = {v: split_seed(v) for v in names}  # one call per distinct name, not per row
    return df.with_columns(
        pl.col("variant").replace_strict({v: p[0] for v, p in parts.items()}, return_dtype=pl.String).alias("base"),
        pl.col("variant").replace_strict({v: p[1] for v, p in parts.items()}, return_dtype=pl.Int64).alias("seed"),
    )


def sas_rows(metrics: pl.DataFrame | None) -> pl.DataFrame | None:
    """One row per (method, variant, dataset, split, error_kind in ade/fde) over all agents, from the ADE/FDE
    tables I-IV (a variant in several tables appears once): columns method, variant, base, seed, dataset, split,
    error_kind, sas, n. None when there are none."""
    if metrics is None:
        return None
    m = by_test_set(metrics).filter(pl.col("paper_table").is_in(SAS_TABLES) & (pl.col("agent_group") == "all")
                       & pl.col("error_kind").is_in(["ade", "fde"]))
    if m.height == 0:
        return None
    m = m.unique(subset=["method", "variant", "dataset", "split", "error_kind"], keep="first", maintain_order=True)
    half = ((pl.col("sas_hi") - pl.col("sas_lo")) / 2).alias("half") if {"sas_lo", "sas_hi"} <= set(m.columns) \
        else pl.lit(None, dtype=pl.Float64).alias("half")
    return with_seed_columns(m.select("method", "variant", "dataset", "split", "error_kind", "sas", "n", half))


def over_seeds(df: pl.DataFrame, value: str, keys: list[str] = KEY) -> pl.DataFrame:
    """Mean, min, max and number of seeds of ``value`` per ``keys`` (the seeds are the rows of a key); with a
    ``half`` column (the bootstrap half-interval of each seed's value), its mean over the seeds too."""
    extra = [pl.col("half").mean().alias("half")] if "half" in df.columns else []
    return (df.group_by(keys, maintain_order=True)
            .agg(pl.col(value).mean().alias("mean"), pl.col(value).min().alias("min"),
                 pl.col(value).max().alias("max"), pl.len().alias("n_seeds"),
                 pl.col("seed").sort().alias("seeds"), *extra)
            .sort(keys))


def spread(r: dict, nd: int = 3) -> str:
    """'0.512' for one seed, '0.512 [0.498-0.530]' (mean [min-max]) for several."""
    if r["n_seeds"] <= 1:
        return f"{r['mean']:.{nd}f}"
    return f"{r['mean']:.{nd}f} [{r['min']:.{nd}f}-{r['max']:.{nd}f}]"


def ordering(a: dict, b: dict, higher_is_better: bool = True) -> tuple[bool, str]:
    """(whether a's mean is better than b's, status of that order by the module's ordering rule:
    'established', 'not established' (the seeds disagree: the spreads overlap), 'within noise' (the seeds
    agree, by less than the larger bootstrap half-interval) or 'one seed').

    ``a`` / ``b``: rows of :func:`over_seeds` (mean, min, max, n_seeds; optional ``half``: the mean bootstrap
    half-interval, None or missing when unknown)."""
    sign = 1.0 if higher_is_better else -1.0
    better = sign * a["mean"] > sign * b["mean"]
    if a["n_seeds"] <= 1 and b["n_seeds"] <= 1:
        return better, "one seed"
    hi, lo = (a, b) if better else (b, a)
    gap = hi["min"] - lo["max"] if sign > 0 else lo["min"] - hi["max"]
    if gap <= 0:
        return better, "not established"
    halves = [r.get("half") for r in (a, b) if r.get("half") is not None]
    if halves and gap <= max(halves):
        return better, "within noise"
    return better, "established"


def trajectory_rows(run_dir: Path, split: str = "test") -> pl.DataFrame | None:
    """Mean ADE / FDE (m) per test set of the predictor's and constant velocity's trajectories on ``split``
    (:func:`satp.eval.evaluate.trajectory_errors`): columns method, variant, base, seed, dataset (the test set),
    split, ade, fde, n (agents). None without predictions."""
    from satp.eval.evaluate import trajectory_errors

    if not any(RunLayout(run_dir).predictions.glob(f"{m}__*.parquet") for m in TRAJECTORIES):
        return None
    df = trajectory_errors(run_dir, split).filter(pl.col("method").is_in(TRAJECTORIES))
    if df.height == 0:
        return None
    df = by_test_set(df).drop("test_set")
    return with_seed_columns(df).select("method", "variant", "base", "seed", "dataset", "split", "ade", "fde", "n")


def budget_rows(budgets: pl.DataFrame | None) -> pl.DataFrame | None:
    """The budget table (:func:`satp.report.budget.training_budgets`) with ``under_trained``: a learned method
    (not the predictor) with fewer than :data:`UNDER_TRAINED` x the predictor's optimiser steps (the mean over
    the predictor's seeds); ``ref_steps`` holds that reference."""
    if budgets is None or budgets.height == 0:
        return None
    ref = budgets.filter(pl.col("method") == "predictor")["steps"].mean()
    ref = float(ref) if ref is not None else None
    flag = (pl.lit(False) if ref is None else
            (pl.col("method") != "predictor") & (pl.col("steps") < UNDER_TRAINED * ref))
    return budgets.with_columns(flag.alias("under_trained"), pl.lit(ref, dtype=pl.Float64).alias("ref_steps"))


def budget_owner(method: str, base: str) -> tuple[str, str | None]:
    """(training method, variant or None for all of its variants) of a diagnostic (method, base variant)."""
    if method == SA:
        return ("joint", DEFAULT_VARIANT) if base.endswith("-joint") else (SA, base)
    return TRAINED_BY.get(method, method), None


def steps_of(budgets: pl.DataFrame | None, method: str, base: str) -> tuple[int | None, bool]:
    """(fewest optimiser steps over the seeds / ensemble members that trained ``method`` [``base``], whether any
    of them is under-trained); (None, False) for a floor or a method with no budget recorded."""
    if budgets is None or is_floor(method):
        return None, False
    owner, var = budget_owner(method, base)
    b = budgets.filter(pl.col("method") == owner)
    if var is not None:
        b = b.filter(pl.col("base") == var)
    if b.height == 0:
        return None, False
    return int(b["steps"].min()), bool(b["under_trained"].any())


@dataclass
class Headline:
    """Everything the verdict and the headline tables need, computed once per report."""

    sas: pl.DataFrame | None           # over_seeds of sas_rows: method, base, dataset, split, error_kind, mean...
    trajectories: pl.DataFrame | None  # over_seeds of trajectory_rows, one row per (method, base, dataset, kind)
    budgets: pl.DataFrame | None       # budget_rows, with base / seed
    coverage: pl.DataFrame | None      # coverage at alpha: method, base, dataset, shift, mean/min/max, n_seeds
    alpha: float | None
    set_order: dict[str, int] | None = None  # test set -> position (RUN_DIR/test_sets.parquet); None: by name

    def rank(self, name: str) -> tuple:
        """Sort key of a test set (the ``dataset`` column): its ``set_order``, then SinD first, then by name."""
        from satp.report.data import dataset_rank

        order = self.set_order or {}
        return (order.get(name, len(order)), *dataset_rank(name))

    def test_splits(self) -> list[tuple[str, str]]:
        rows = set()
        for df in (self.sas, self.trajectories):
            if df is not None:
                rows |= set(df.filter(pl.col("split") == "test").select("dataset", "split").unique().rows())
        return sorted(rows, key=lambda r: self.rank(r[0]))


def coverage_rows(run_dir: Path, alpha: float = 0.1) -> tuple[pl.DataFrame | None, float | None]:
    """Joint coverage on the test split at ``alpha`` (else the smallest alpha in the table), global quantile, all
    agents, per (method, base variant, dataset, shift) over seeds; constant-radius rows are dropped."""
    p = RunLayout(run_dir).root / "coverage.parquet"
    if not p.exists():
        return None, None
    cov = by_test_set(pl.read_parquet(p))
    if cov.height == 0:
        return None, None
    a = alpha if (cov["alpha"] - alpha).abs().min() < 1e-9 else float(cov["alpha"].min())
    c = cov.filter(((pl.col("alpha") - a).abs() < 1e-9) & (pl.col("mode") == "joint")
                   & (pl.col("calibration") == "global") & (pl.col("agent_group") == "all")
                   & (pl.col("split") == "test") & (pl.col("method") != "constant"))
    if c.height == 0:
        return None, a
    c = with_seed_columns(c.select("method", "variant", "dataset", "shift", "joint_coverage"))
    out = over_seeds(c, "joint_coverage", ["method", "base", "dataset", "shift"])
    return out, a


def headline(run_dir: Path, metrics: pl.DataFrame | None, budgets: pl.DataFrame | None,
             alpha: float = 0.1) -> Headline:
    """The :class:`Headline` of RUN_DIR."""
    rows = sas_rows(metrics)
    sas = over_seeds(rows, "sas") if rows is not None else None
    traj = trajectory_rows(run_dir)
    if traj is not None:
        long = traj.unpivot(["ade", "fde"], index=["method", "base", "seed", "dataset", "split"],
                            variable_name="error_kind", value_name="err")
        traj = over_seeds(long, "err")
    b = budget_rows(budgets)
    if b is not None:
        b = with_seed_columns(b)
    cov, a = coverage_rows(run_dir, alpha)
    return Headline(sas=sas, trajectories=traj, budgets=b, coverage=cov, alpha=a,
                    set_order=TS.order(TS.read(run_dir)) or None)


def best(sas: pl.DataFrame, dataset: str, split: str, kind: str, which) -> dict | None:
    """The row of highest mean SAS among the (method, base variant) rows with ``which(method, base)`` true (None
    when there is none)."""
    d = sas.filter((pl.col("dataset") == dataset) & (pl.col("split") == split) & (pl.col("error_kind") == kind))
    keep = [i for i, (m, b) in enumerate(zip(d["method"].to_list(), d["base"].to_list())) if which(m, b)]
    d = d[keep]
    d = d.filter(pl.col("mean").is_not_nan())
    if d.height == 0:
        return None
    return d.sort(["mean", "method", "base"], descending=[True, False, False]).row(0, named=True)
