"""How much does a calibrated run's test coverage move with the records it happens to test on?

Usage: python tools/coverage_check.py RUN_DIR [--alpha 0.1] [--mode joint] [--boot 1000] [--detail METHOD:VARIANT ...]

For every method and variant of ``RUN_DIR/coverage.parquet``'s in-distribution
rows (global calibration, agent group ``all``), on the datasets that have calib
rows of their own:

- the test coverage ``calibrate`` reports (fit on calib, applied to test);
- a 95 % interval for it from a bootstrap over test *tracks* (a track's agents
  and windows overlap in time, so agents are not independent; resampling
  tracks keeps them together), with the calibration fixed;
- per test record: the coverage on that record alone;
- leave-one-record-out over the calib and test records pooled: each record
  tested on the quantile fitted on all the others. If records are exchangeable
  its mean is 1 - alpha (up to 1/(n+1)); its spread across records is what a
  test split of a few records can show by chance.

Nothing here changes a result; it reads the run's tables with the library's
own conformal functions (satp.eval.conformal).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import polars as pl

from satp.eval import conformal as C
from satp.eval.calibrate import _cells, load_rows


def _covered(err: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(n,) bool: every step of the agent within its radius (joint coverage per agent)."""
    return (err <= r).all(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--alpha", type=float, default=0.1)
    ap.add_argument("--mode", default="joint")
    ap.add_argument("--eps", type=float, default=1e-3)
    ap.add_argument("--boot", type=int, default=1000)
    ap.add_argument("--detail", nargs="*", default=[], help="method:variant to list per left-out record")
    a = ap.parse_args()
    rows = load_rows(a.run, ("calib", "test"))
    cal_ds = set(rows.filter(pl.col("split") == "calib")["dataset"].unique().to_list())
    rows = rows.filter(pl.col("dataset").is_in(sorted(cal_ds)))
    rng = np.random.default_rng(0)
    print(f"alpha {a.alpha}, mode {a.mode}; datasets {sorted(cal_ds)}; target coverage {1 - a.alpha:.2f}")
    print(f"{'method':34s} {'test':>6s} {'95% CI (tracks)':>16s}  per test record          "
          f"LORO mean [min, max] over records")
    for cell in _cells(rows):
        ag = cell["agents"]
        split = ag["split"].to_numpy()
        rec = ag["record"].to_numpy().astype(str)
        trk = np.char.add(np.char.add(rec, "/"), ag["track_id"].to_numpy().astype(str))
        err, est = cell["err"], cell["est"]
        c, t = split == "calib", split == "test"
        q = C.fit_bounds(err[c], est[c], a.alpha, a.mode, a.eps)
        cov = _covered(err[t], C.radius(est[t], q, a.eps))
        # bootstrap over test tracks, calibration fixed
        tt = trk[t]
        uniq, inv = np.unique(tt, return_inverse=True)
        hit, cnt = np.bincount(inv, weights=cov, minlength=len(uniq)), np.bincount(inv, minlength=len(uniq))
        draws = rng.integers(0, len(uniq), size=(a.boot, len(uniq)))
        boot = hit[draws].sum(1) / cnt[draws].sum(1)
        lo, hi = np.percentile(boot, [2.5, 97.5])
        per_rec = {r: float(cov[rec[t] == r].mean()) for r in sorted(set(rec[t]))}
        # leave one record out over calib + test records
        pool = c | t
        loro, loro_rec = [], sorted(set(rec[pool]))
        for r in loro_rec:
            fit, app = pool & (rec != r), pool & (rec == r)
            qr = C.fit_bounds(err[fit], est[fit], a.alpha, a.mode, a.eps)
            loro.append(float(_covered(err[app], C.radius(est[app], qr, a.eps)).mean()))
        name = f"{cell['method']}:{cell['variant']}"
        recs = " ".join(f"{k}={v:.3f}" for k, v in per_rec.items())
        print(f"{name:34s} {cov.mean():6.3f} [{lo:.3f}, {hi:.3f}]  {recs:24s} "
              f"{np.mean(loro):.3f} [{min(loro):.3f}, {max(loro):.3f}] ({len(loro)} records)")
        if name in a.detail:
            roles = {r: ("calib" if (c & (rec == r)).any() else "test") for r in loro_rec}
            print("    leave one record out: " + ", ".join(f"{r} ({roles[r]}) {v:.3f}" for r, v in zip(loro_rec, loro)))


if __name__ == "__main__":
    main()
