r"""Self-awareness metrics of Sec. IV-B: cutoff curve, AUCOC and SAS (numpy only).

Inputs are per-agent true errors :math:`e_i` (metres: ADE, FDE or the error at
one future step) and diagnostic scores :math:`s_i` (any unit, higher = the
method expects a larger error), ``i = 1..N``, both arrays of shape (N,).
Everything is computed in float64 from the unrounded values.

Cutoff curve
    Sort the samples by :math:`s` descending and remove the first ``k`` for
    ``k = 0, 1, ..., N-1``; :math:`c_k` is the mean error of the ``N-k``
    samples left, plotted against the removed fraction ``k/N``.

    Ties: within every group of equal scores the errors are replaced by the
    group's mean error before the cumulative computation. That is the
    expected curve under a uniformly random tie-breaking (removing ``j`` of
    the ``m`` members of a group removes ``j`` times their mean in
    expectation), so the result never depends on the input order.

AUCOC
    :math:`\mathrm{AUCOC} = \frac1N \sum_{k=0}^{N-1} c_k`, the area under the
    exact step curve on [0, 1) (metres).

Random and optimal
    :math:`\mathrm{AUCOC}_{random}` is the expected AUCOC of a uniformly random
    order. For every ``k`` the ``N-k`` samples left are a uniform random
    subset, whose expected mean is the mean error, so
    :math:`\mathrm{AUCOC}_{random} = \bar e` exactly (closed form).
    :math:`\mathrm{AUCOC}_{optimal}` is the AUCOC with :math:`s = e`.

SAS (Eq. 3)
    :math:`\mathrm{SAS} = (\mathrm{AUCOC}_{random} - \mathrm{AUCOC})
    / (\mathrm{AUCOC}_{random} - \mathrm{AUCOC}_{optimal})`: 1 for a perfect
    diagnostic, 0 in expectation for a random one (exactly 0 for a constant
    score), negative for a misleading one. The denominator is 0 exactly when
    all errors are equal; SAS is then undefined and returned as NaN with a
    :class:`RuntimeWarning`.

Bootstrap
    :func:`sas_bootstrap` resamples agents with replacement (seeded
    ``numpy.random.Generator``) and returns the percentile 95 % interval of
    SAS. A resample is represented by the counts ``w_i`` of every agent; the
    repeats of one agent are ties, so the AUCOC of a resample has a closed
    form. A sample at position ``p`` (0-based) of the sorted resample counts in
    ``c_0..c_p``, i.e. with weight ``sum_{k<=p} 1/(N-k) = H_N - H_{N-p-1}``
    (harmonic numbers ``H``); averaging that weight over the positions
    ``a_g..b_g-1`` of tie group ``g`` (size ``W_g``, error sum ``S_g``) gives

    .. math:: N\,\mathrm{AUCOC} = \sum_g S_g \Big(H_N
              - \frac{CH_{N-a_g} - CH_{N-b_g}}{W_g}\Big),
              \quad CH_m = \sum_{i<m} H_i,

    vectorised over bootstrap replicates (O(N) per replicate after two sorts).

All functions are O(N log N) (one argsort) and fine for 10 million samples.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = [
    "cutoff_curve",
    "aucoc",
    "aucoc_random",
    "aucoc_optimal",
    "aucoc_worst",
    "sas",
    "sas_bootstrap",
]


def _as_vector(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected shape (N,), got {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name}: empty array (N = 0)")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: {int(bad.sum())} non-finite value(s) (NaN/inf), first at index {i}: {a[i]}")
    return a


def _check(errors, scores) -> tuple[np.ndarray, np.ndarray]:
    e = _as_vector(errors, "errors")
    s = _as_vector(scores, "scores")
    if e.shape != s.shape:
        raise ValueError(f"shape mismatch: errors {e.shape} vs scores {s.shape}")
    return e, s


def _sorted_tie_averaged(e: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Errors sorted by score descending, each tie group replaced by its mean, (N,)."""
    order = np.argsort(-s, kind="stable")
    es, ss = e[order], s[order]
    starts = np.flatnonzero(np.r_[True, np.diff(ss) != 0])
    if starts.size == es.size:
        return es
    sizes = np.diff(np.r_[starts, es.size])
    means = np.add.reduceat(es, starts) / sizes
    return np.repeat(means, sizes)


def cutoff_curve(errors, scores) -> tuple[np.ndarray, np.ndarray]:
    """Cutoff curve: ``fractions = k/N`` and ``curve = c_k`` for k = 0..N-1, both (N,).

    ``c_k`` is the mean error (metres) of the ``N-k`` samples left after
    removing the ``k`` highest-score ones, ties resolved by their expectation
    (see the module docstring).
    """
    e, s = _check(errors, scores)
    n = e.size
    v = _sorted_tie_averaged(e, s)
    suffix = np.cumsum(v[::-1])[::-1]  # sum of v[k:], accurate for the tail
    left = n - np.arange(n, dtype=np.float64)
    return np.arange(n, dtype=np.float64) / n, suffix / left


def aucoc(errors, scores) -> float:
    """Area under the cutoff curve, ``(1/N) sum_k c_k`` (metres)."""
    return float(np.mean(cutoff_curve(errors, scores)[1]))


def aucoc_random(errors) -> float:
    """Expected AUCOC of a uniformly random order: exactly the mean error (metres)."""
    return float(np.mean(_as_vector(errors, "errors")))


def aucoc_optimal(errors) -> float:
    """AUCOC when the score is the true error (the lowest possible, metres)."""
    e = _as_vector(errors, "errors")
    return aucoc(e, e)


def aucoc_worst(errors) -> float:
    """AUCOC of the worst order (score = -error, the highest possible, metres)."""
    e = _as_vector(errors, "errors")
    return aucoc(e, -e)


def _sas_from(rand, method, opt):
    """Eq. 3 elementwise; NaN where the denominator is not positive."""
    rand, method, opt = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (rand, method, opt)))
    den = rand - opt
    out = np.full(den.shape, np.nan)
    ok = den > 0
    out[ok] = (rand[ok] - method[ok]) / den[ok]
    return out


def sas(errors, scores) -> float:
    """Self-awareness score (Eq. 3); NaN with a RuntimeWarning when all errors are equal."""
    e, s = _check(errors, scores)
    r, m, o = aucoc_random(e), aucoc(e, s), aucoc_optimal(e)
    if not r - o > 0:
        warnings.warn(
            f"SAS undefined: all {e.size} errors are equal (AUCOC_random == AUCOC_optimal == {r}); returning NaN",
            RuntimeWarning,
            stacklevel=2,
        )
        return float("nan")
    return float((r - m) / (r - o))


# ---------------------------------------------------------------- bootstrap


def _group_starts(sorted_keys: np.ndarray) -> np.ndarray | None:
    """Start index of every tie group of a sorted key array, or None when all keys differ."""
    starts = np.flatnonzero(np.r_[True, np.diff(sorted_keys) != 0])
    return None if starts.size == sorted_keys.size else starts


def _weighted_aucoc(ew: np.ndarray, w: np.ndarray, starts: np.ndarray | None, ch: np.ndarray, h_n: float, n: int):
    """AUCOC of resamples given in score order (closed form of the module docstring).

    ``ew`` (B, N) float: count * error of each original agent, in score order;
    ``w`` (B, N) int: the counts; ``starts``: tie-group starts (None: no ties);
    ``ch`` (N+1,): cumulative harmonic numbers ``CH(m) = sum_{i<m} H(i)``; ``h_n`` = H(N).
    Returns (B,).
    """
    if starts is not None:
        W, S = np.add.reduceat(w, starts, axis=1), np.add.reduceat(ew, starts, axis=1)
    else:
        W, S = w, ew
    end = np.cumsum(W, axis=1)
    c = ch[n - end]  # CH(N - b_g)
    c_start = np.concatenate([np.full((W.shape[0], 1), ch[n]), c[:, :-1]], axis=1)  # CH(N - a_g)
    q = (c_start - c) / np.maximum(W, 1)  # mean of H(N-p-1) over the group's positions p
    return (h_n * S.sum(axis=1) - np.einsum("bg,bg->b", S, q)) / n


def cluster_mean_ci(values, clusters, n_boot: int = 200, seed: int = 0,
                    level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``, resampling whole clusters with replacement.

    ``values`` (N,) finite (e.g. 0/1 coverage per agent); ``clusters`` (N,)
    labels (tracks: a track's agents overlap in time and are not independent).
    Each replicate draws as many clusters as there are, with replacement, and
    takes the mean over all their members. Seeded ``numpy.random.default_rng(seed)``;
    ``(nan, nan)`` for N = 0 or ``n_boot <= 0``.
    """
    v = np.asarray(values, dtype=np.float64)
    c = np.asarray(clusters)
    if v.ndim != 1 or c.shape != v.shape:
        raise ValueError(f"values, clusters: expected equal shapes (N,), got {v.shape}, {c.shape}")
    if not np.isfinite(v).all():
        raise ValueError("values: non-finite values")
    if n_boot <= 0 or v.size == 0:
        return float("nan"), float("nan")
    inv = np.unique(c, return_inverse=True)[1].reshape(v.size)
    k = int(inv.max()) + 1
    tot, cnt = np.bincount(inv, weights=v, minlength=k), np.bincount(inv, minlength=k).astype(np.float64)
    draws = np.random.default_rng(seed).integers(0, k, size=(n_boot, k))
    means = tot[draws].sum(axis=1) / cnt[draws].sum(axis=1)
    lo, hi = np.percentile(means, [50 * (1 - level), 100 - 50 * (1 - level)])
    return float(lo), float(hi)


def sas_bootstrap(errors, scores, n_boot: int = 200, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval (default 95 %) of SAS, resampling agents with replacement.

    Seeded with ``numpy.random.default_rng(seed)``; resamples whose errors are
    all equal (SAS undefined) are dropped. Returns ``(nan, nan)`` when no
    resample has a defined SAS or ``n_boot == 0``. Memory ~ 5 * N * chunk
    floats; replicates are processed in chunks of about 2**22 / N.
    """
    e, s = _check(errors, scores)
    if n_boot <= 0:
        return float("nan"), float("nan")
    n = e.size
    rng = np.random.default_rng(seed)
    harm = np.r_[0.0, np.cumsum(1.0 / np.arange(1, n + 1, dtype=np.float64))]  # H(0..N)
    ch = np.r_[0.0, np.cumsum(harm[:-1])]  # CH(m) = sum_{i<m} H(i), m = 0..N
    o_s = np.argsort(-s, kind="stable")
    g_s = _group_starts(s[o_s])
    o_e = np.argsort(-e, kind="stable")
    g_e = _group_starts(e[o_e])
    chunk = max(1, min(n_boot, (1 << 22) // n))
    out = []
    for lo in range(0, n_boot, chunk):
        b = min(chunk, n_boot - lo)
        idx = rng.integers(0, n, size=(b, n))
        w = np.stack([np.bincount(r, minlength=n) for r in idx])  # (b, N) counts, per replicate
        ew = w * e[None, :]
        m = _weighted_aucoc(ew[:, o_s], w[:, o_s], g_s, ch, harm[n], n)
        opt = _weighted_aucoc(ew[:, o_e], w[:, o_e], g_e, ch, harm[n], n)
        rand = ew.sum(axis=1) / n
        # all errors of a resample equal <=> its optimal equals its mean (up to rounding)
        val = _sas_from(rand, m, opt)
        val[~(rand - opt > 1e-12 * np.maximum(np.abs(rand), 1e-300))] = np.nan
        out.append(val)
    vals = np.concatenate(out)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return float("nan"), float("nan")
    q = 100.0 * (1.0 - level) / 2.0
    lo_, hi_ = np.percentile(vals, [q, 100.0 - q])
    return float(lo_), float(hi_)
