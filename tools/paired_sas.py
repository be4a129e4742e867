"""Paired bootstrap of the SAS difference between two diagnostic methods on a run's test split.

Usage: python tools/paired_sas.py RUN_DIR A B [--n-boot 200] [--seed 0]
A and B are ``method`` or ``method:variant`` (``sa:full-mlp-distance-agent-kin-resid-gbt``, ``floor_gbt``).

Per dataset and error kind (ADE: mean error and score_ade; FDE: final error and score_fde, agents observed at
the last step), the SAS of A and of B (:func:`satp.eval.metrics.sas`, over the same agents) and the percentile
interval (95 %) of SAS(A) - SAS(B) over ``n_boot`` resamples of the agents, the SAME resample for both, so the
interval is that of the difference (two overlapping per-method intervals say little about it); and the share
of resamples in which A is above B. Prints one markdown table.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np
import polars as pl

from satp.eval.evaluate import load_joined
from satp.eval.metrics import sas


def agents(joined: pl.DataFrame, spec: str) -> pl.DataFrame:
    """One row per test agent of the diagnostic ``spec`` (method[:variant]): dataset, sample_id, slot, ade, fde,
    score_ade, score_fde."""
    method, _, variant = spec.partition(":")
    d = joined.filter((pl.col("method") == method) & (pl.col("variant") == (variant or "default")))
    if d.height == 0:
        raise ValueError(f"{spec}: no test rows of that diagnostic")
    return d.unique(["dataset", "sample_id", "slot"]).select("dataset", "sample_id", "slot", "ade", "fde",
                                                              "score_ade", "score_fde")


def paired(e: np.ndarray, a: np.ndarray, b: np.ndarray, n_boot: int, seed: int) -> dict:
    """SAS of scores a and b against errors e (N,), and the paired bootstrap of their difference."""
    rng = np.random.default_rng(seed)
    diffs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(n_boot):
            i = rng.integers(0, len(e), len(e))
            d = sas(e[i], a[i]) - sas(e[i], b[i])
            if np.isfinite(d):
                diffs.append(d)
    diffs = np.asarray(diffs)
    sa, sb = sas(e, a), sas(e, b)
    return {"a": sa, "b": sb, "diff": sa - sb, "lo": float(np.quantile(diffs, 0.025)),
            "hi": float(np.quantile(diffs, 0.975)), "a_above": float((diffs > 0).mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--n-boot", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    try:
        joined = load_joined(args.run)
        ja = agents(joined, args.a)
        jb = agents(joined, args.b).rename({"score_ade": "b_ade", "score_fde": "b_fde"}).drop("ade", "fde")
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    both = ja.join(jb, on=["dataset", "sample_id", "slot"], how="inner").sort("dataset", "sample_id", "slot")
    print(f"| dataset | kind | n | SAS {args.a} | SAS {args.b} | A - B | 95 % paired interval | A above B |")
    print("|---|---|---|---|---|---|---|---|")
    for ds in sorted(both["dataset"].unique().to_list(), key=lambda d: (d != "sind", d)):
        g = both.filter(pl.col("dataset") == ds)
        for kind in ("ade", "fde"):
            k = g.filter(pl.col(kind).is_not_null())
            r = paired(k[kind].to_numpy(), k[f"score_{kind}"].to_numpy(), k[f"b_{kind}"].to_numpy(),
                       args.n_boot, args.seed)
            print(f"| {ds} | {kind.upper()} | {k.height} | {r['a']:.3f} | {r['b']:.3f} | {r['diff']:+.3f} | "
                  f"[{r['lo']:+.3f}, {r['hi']:+.3f}] | {r['a_above']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
