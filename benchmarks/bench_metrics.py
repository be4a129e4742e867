"""Time satp.eval.metrics against a plain numpy argsort of the same scores (baseline, same run).

Usage: .venv/bin/python benchmarks/bench_metrics.py [--max-n 10000000]
Prints seconds and the ratio to one ``np.argsort`` of N float64 scores.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from satp.eval import metrics as M


def _t(fn, *a, **k) -> float:
    t0 = time.perf_counter()
    fn(*a, **k)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--max-n", type=int, default=10_000_000)
    ap.add_argument("--n-boot", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = 100_000
    while n <= args.max_n:
        e = rng.gamma(2.0, 1.0, n)
        s = np.maximum(e + rng.normal(0, 1.0, n), 0.0)  # ReLU-like: many tied zeros
        base = _t(np.argsort, -s, kind="stable")
        t_sas = _t(M.sas, e, s)
        print(f"N={n:>9}  argsort {base:7.3f} s  sas {t_sas:7.3f} s  ratio {t_sas / base:5.1f}")
        if n <= 1_000_000:
            t_b = _t(M.sas_bootstrap, e, s, n_boot=args.n_boot, seed=0)
            print(f"{'':12}sas_bootstrap n_boot={args.n_boot}: {t_b:7.3f} s  ratio {t_b / base:6.1f}")
        n *= 10


if __name__ == "__main__":
    main()
