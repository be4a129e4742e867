r"""Failure-detection metrics for error estimates used as alarms (numpy only).

Conventions
    - Inputs are per-agent ``score`` (N,) (any unit; **higher = more likely
      to fail**, e.g. the estimated FDE) and ``failed`` (N,) bool (or 0/1):
      the failure label, e.g. from :func:`label_fde`.
    - **The positive class is failure.** Recall (true-positive rate) is the
      fraction of failures flagged; the false-alarm rate (false-positive
      rate) is the fraction of non-failures flagged; the alarm rate is the
      fraction of all agents flagged; AUPR is the average precision of the
      failure class.
    - An alarm is raised when ``score >= thr``. Thresholds are the distinct
      score values, so tied scores are always flagged together (never split
      by input order): every metric is a deterministic function of the
      (score, label) multiset, and equals scikit-learn's
      (``roc_auc_score`` = Mann-Whitney with mid-ranks, i.e. the trapezoidal
      ROC area; ``average_precision_score`` =
      :math:`\sum_k (R_k - R_{k-1}) P_k` over the distinct thresholds).

NaN policy
    A quantity that is undefined because a class is missing (AUROC, AUPR and
    the false-alarm rate need both classes; recall needs at least one
    failure) is returned as NaN, never an exception. Each such call emits
    exactly one :class:`RuntimeWarning` with a constant message, so Python's
    default filter shows it once per call site rather than once per group;
    silence it with ``warnings.catch_warnings()`` when looping over groups
    that may be one-class.

Everything is vectorised: each metric sorts the scores once (one argsort)
and is O(N log N).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from satp.eval.conformal import _ceil_tol, _floor_tol

__all__ = [
    "roc_curve",
    "pr_curve",
    "auroc",
    "aupr",
    "fpr_at_recall",
    "recall_at_budget",
    "threshold_for_recall",
    "apply_threshold",
    "failure_metrics",
    "label_fde",
    "label_step",
    "label_top",
]

_ONE_CLASS = "undefined for one-class labels (no failures or no non-failures); returning NaN"
_NO_FAILURE = "undefined without any failure; returning NaN"


def _warn(msg: str) -> None:
    warnings.warn(msg, RuntimeWarning, stacklevel=3)


# ---------------------------------------------------------------- validation


def _as_scores(x, name: str = "score") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected shape (N,), got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name}: {int(bad.sum())} non-finite value(s) (NaN/inf), first at index {i}: {a[i]}")
    return a


def _as_labels(x, n: int, name: str = "failed") -> np.ndarray:
    a = np.asarray(x)
    if a.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) like the scores, got {a.shape}")
    if a.dtype == np.bool_:
        return a
    if a.dtype.kind in "iuf" and np.isin(a, (0, 1)).all():
        return a.astype(bool)
    raise ValueError(f"{name}: expected bool or 0/1 labels, got dtype {a.dtype}")


def _check(score, failed) -> tuple[np.ndarray, np.ndarray]:
    s = _as_scores(score)
    return s, _as_labels(failed, s.size)


def _check_fraction(x, name: str, low_open: bool) -> float:
    v = float(x)
    ok = math.isfinite(v) and v <= 1.0 and (v > 0.0 if low_open else v >= 0.0)
    if not ok:
        raise ValueError(f"{name}: expected {'0 <' if low_open else '0 <='} {name} <= 1, got {x!r}")
    return v


def _curve(s: np.ndarray, y: np.ndarray):
    """Cumulative counts at the distinct thresholds, highest first (one argsort).

    Returns ``thr`` (G,) distinct scores descending, ``tp`` (G,) and ``fp``
    (G,) int64: failures / non-failures with ``score >= thr``, and the class
    totals ``P``, ``N``.
    """
    P = int(y.sum())
    N = int(y.size - P)
    if y.size == 0:
        z = np.zeros(0, dtype=np.int64)
        return np.zeros(0), z, z, P, N
    order = np.argsort(-s, kind="stable")
    ss, ys = s[order], y[order]
    ends = np.r_[np.flatnonzero(ss[1:] != ss[:-1]), ss.size - 1]  # last index of each tie group
    tp = np.cumsum(ys, dtype=np.int64)[ends]
    fp = ends.astype(np.int64) + 1 - tp
    return ss[ends], tp, fp, P, N


def _auroc(tp, fp, P, N) -> float:
    tp0 = np.r_[0, tp[:-1]]
    dfp = np.diff(fp, prepend=0)
    # trapezoid: ties between classes count one half (Mann-Whitney with mid-ranks)
    return float((dfp * (tp + tp0)).sum() / (2.0 * P * N))


def _aupr(tp, fp, P) -> float:
    dtp = np.diff(tp, prepend=0)
    return float((dtp * (tp / (tp + fp))).sum() / P)


def _fpr_at(tp, fp, P, N, recall) -> float:
    k = int(_ceil_tol(recall * P))
    i = int(np.searchsorted(tp, k, side="left"))  # first threshold reaching k failures
    return float(fp[i] / N)


def _recall_at(tp, fp, P, n, budget) -> float:
    allowed = int(_floor_tol(budget * n))
    i = int(np.searchsorted(tp + fp, allowed, side="right")) - 1  # lowest threshold within budget
    return float(tp[i] / P) if i >= 0 else 0.0


# ---------------------------------------------------------------- curves


def roc_curve(score, failed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC curve of failure detection: ``fpr``, ``tpr``, ``thresholds``, each (G+1,).

    Point ``j >= 1`` flags ``score >= thresholds[j]`` (distinct scores,
    descending); point 0 is ``(0, 0)`` at threshold ``inf``. Rates are NaN
    (one RuntimeWarning) when a class is missing.
    """
    s, y = _check(score, failed)
    thr, tp, fp, P, N = _curve(s, y)
    if P == 0 or N == 0:
        _warn("ROC curve " + _ONE_CLASS)
    with np.errstate(invalid="ignore", divide="ignore"):
        fpr = np.r_[0, fp] / N if N else np.full(thr.size + 1, np.nan)
        tpr = np.r_[0, tp] / P if P else np.full(thr.size + 1, np.nan)
    return fpr, tpr, np.r_[np.inf, thr]


def pr_curve(score, failed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision-recall curve of the failure class: ``precision``, ``recall``, ``thresholds``, each (G,).

    Point ``j`` flags ``score >= thresholds[j]`` (distinct scores,
    descending), so recall increases. Recall is NaN (one RuntimeWarning)
    without failures.
    """
    s, y = _check(score, failed)
    thr, tp, fp, P, _ = _curve(s, y)
    if P == 0:
        _warn("PR curve " + _NO_FAILURE)
        return tp / np.maximum(tp + fp, 1), np.full(thr.size, np.nan), thr
    return tp / (tp + fp), tp / P, thr


# ---------------------------------------------------------------- scalar metrics


def auroc(score, failed) -> float:
    """Area under the ROC curve of failure detection (ties count 1/2); NaN for one-class labels.

    0.5 for a constant score, 1 when every failure scores above every
    non-failure, 0 for the inverted order. Equals ``roc_auc_score(failed, score)``.
    """
    s, y = _check(score, failed)
    _, tp, fp, P, N = _curve(s, y)
    if P == 0 or N == 0:
        _warn("AUROC " + _ONE_CLASS)
        return float("nan")
    return _auroc(tp, fp, P, N)


def aupr(score, failed) -> float:
    r"""Average precision of the failure class, :math:`\sum_k (R_k - R_{k-1}) P_k`; NaN for one-class labels.

    Equals ``average_precision_score(failed, score)``; the base rate for a
    constant score, 1 for a perfect one. (scikit-learn returns 1.0 / 0.0 for
    all-failure / no-failure labels; here both are NaN, like AUROC.)
    """
    s, y = _check(score, failed)
    _, tp, fp, P, N = _curve(s, y)
    if P == 0 or N == 0:
        _warn("AUPR " + _ONE_CLASS)
        return float("nan")
    return _aupr(tp, fp, P)


def fpr_at_recall(score, failed, recall: float = 0.95) -> float:
    """False-alarm rate at the highest threshold whose failure recall is ``>= recall``.

    ``0 < recall <= 1``. NaN for one-class labels. Same as
    ``fpr[argmax(tpr >= recall)]`` on scikit-learn's full ROC curve.
    """
    r = _check_fraction(recall, "recall", low_open=True)
    s, y = _check(score, failed)
    _, tp, fp, P, N = _curve(s, y)
    if P == 0 or N == 0:
        _warn("FPR at recall " + _ONE_CLASS)
        return float("nan")
    return _fpr_at(tp, fp, P, N, r)


def recall_at_budget(score, failed, budget: float = 0.05) -> float:
    """Failure recall when at most ``budget`` of all agents may be flagged (alarm rate, not FPR).

    Uses the lowest threshold whose alarm count ``#{score >= thr}`` is
    ``<= floor(budget * N)``; a tie group is never split, so the realised
    alarm rate can be below the budget (0 alarms, recall 0, if even the top
    tie group is too large). ``0 <= budget <= 1``. NaN without failures.
    """
    b = _check_fraction(budget, "budget", low_open=False)
    s, y = _check(score, failed)
    _, tp, fp, P, _ = _curve(s, y)
    if P == 0:
        _warn("recall at budget " + _NO_FAILURE)
        return float("nan")
    return _recall_at(tp, fp, P, s.size, b)


# ---------------------------------------------------------------- operating points


def threshold_for_recall(score_cal, failed_cal, recall: float = 0.95) -> float:
    """Highest threshold ``thr`` with calibration recall ``>= recall`` when flagging ``score >= thr``.

    That is the ``k``-th largest failure score, ``k = ceil(recall * P)``
    (``0 < recall <= 1``). Apply it to other data with
    :func:`apply_threshold`. NaN without failures (flags nothing when applied).
    """
    r = _check_fraction(recall, "recall", low_open=True)
    s, y = _check(score_cal, failed_cal)
    thr, tp, _, P, _ = _curve(s, y)
    if P == 0:
        _warn("threshold for recall " + _NO_FAILURE)
        return float("nan")
    k = int(_ceil_tol(r * P))
    return float(thr[int(np.searchsorted(tp, k, side="left"))])


def apply_threshold(score, failed, thr: float) -> dict[str, float | int]:
    """Realised operating point of the alarm ``score >= thr`` on (test) data.

    Returns ``n``, ``n_failed``, ``n_alarms`` (ints) and ``recall``
    (flagged failures / failures; NaN without failures), ``false_alarm_rate``
    (flagged non-failures / non-failures; NaN without non-failures),
    ``alarm_rate`` (flagged / all; NaN for N = 0), ``precision`` (failures /
    flagged; NaN without alarms, no warning) and ``threshold``. At most one
    RuntimeWarning (for the missing-class NaNs). A NaN threshold flags nothing.
    """
    s, y = _check(score, failed)
    t = float(thr)
    flag = s >= t
    n, P = s.size, int(y.sum())
    N = n - P
    a = int(flag.sum())
    tp = int((flag & y).sum())
    nan = float("nan")
    if P == 0 or N == 0:
        _warn("recall or false-alarm rate " + _ONE_CLASS)
    return {
        "n": n,
        "n_failed": P,
        "n_alarms": a,
        "recall": tp / P if P else nan,
        "false_alarm_rate": (a - tp) / N if N else nan,
        "alarm_rate": a / n if n else nan,
        "precision": tp / a if a else nan,
        "threshold": t,
    }


def failure_metrics(score, failed, recall: float = 0.95, budget: float = 0.05) -> dict[str, float | int]:
    """All scalar metrics of one (method, dataset, group) cell with one sort and at most one warning.

    Returns ``n``, ``n_failed`` (ints), ``base_rate``, ``auroc``, ``aupr``,
    ``fpr_at_recall`` (at ``recall``), ``recall_at_budget`` (at ``budget``),
    with the conventions and NaN policy of the module docstring.
    """
    r = _check_fraction(recall, "recall", low_open=True)
    b = _check_fraction(budget, "budget", low_open=False)
    s, y = _check(score, failed)
    _, tp, fp, P, N = _curve(s, y)
    nan = float("nan")
    both = P > 0 and N > 0
    if not both:
        _warn("failure metrics " + _ONE_CLASS)
    return {
        "n": int(s.size),
        "n_failed": P,
        "base_rate": P / s.size if s.size else nan,
        "auroc": _auroc(tp, fp, P, N) if both else nan,
        "aupr": _aupr(tp, fp, P) if both else nan,
        "fpr_at_recall": _fpr_at(tp, fp, P, N, r) if both else nan,
        "recall_at_budget": _recall_at(tp, fp, P, s.size, b) if P else nan,
    }


# ---------------------------------------------------------------- failure labels


def label_fde(fde, thr=2.0) -> np.ndarray:
    """Failure label ``fde > thr`` (N,) bool; ``thr`` metres, a scalar or (N,) (e.g. per agent group).

    2 m is Argoverse's miss threshold.
    """
    f = _as_scores(fde, "fde")
    t = np.asarray(thr, dtype=np.float64)
    if t.ndim > 1 or (t.ndim == 1 and t.shape != f.shape):
        raise ValueError(f"thr: expected a scalar or shape {f.shape}, got {t.shape}")
    if np.isnan(t).any():
        raise ValueError("thr: NaN threshold")
    return f > t


def label_step(err, tau, mask=None, reduce: str = "any") -> np.ndarray:
    """Per-step failure ``err[:, t] > tau[t]``; ``reduce="any"``: (N,) failed at any valid step, ``"none"``: (N, T).

    ``err`` (N, T) metres, ``tau`` (T,) metres, ``mask`` (N, T) bool of valid
    steps or ``None``. Invalid steps never fail (an agent without valid
    steps gets ``False``; drop such agents before scoring); their ``err``
    may be NaN.
    """
    e = np.asarray(err, dtype=np.float64)
    if e.ndim != 2:
        raise ValueError(f"err: expected shape (N, T), got {e.shape}")
    ta = np.asarray(tau, dtype=np.float64)
    if ta.shape != (e.shape[1],):
        raise ValueError(f"tau: expected shape ({e.shape[1]},), got {ta.shape}")
    if np.isnan(ta).any():
        raise ValueError("tau: NaN threshold")
    if mask is None:
        m = np.ones(e.shape, dtype=bool)
    else:
        m = np.asarray(mask)
        if m.dtype != np.bool_ or m.shape != e.shape:
            raise ValueError(f"mask: expected a bool array of shape {e.shape}, got {m.dtype} {m.shape}")
    bad = m & ~np.isfinite(e)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"err: {int(bad.sum())} non-finite value(s) at valid steps, first at {idx}")
    if reduce not in ("any", "none"):
        raise ValueError(f"reduce: expected 'any' or 'none', got {reduce!r}")
    with np.errstate(invalid="ignore"):
        cell = m & (np.where(m, e, -np.inf) > ta[None, :])
    return cell.any(axis=1) if reduce == "any" else cell


def label_top(err_agent, p: float, groups=None) -> np.ndarray:
    """Failure label for the top fraction ``p`` of errors (N,) bool (``p = 0.1``: top 10 %).

    ``k = ceil(p * n)`` and the label is ``err >= `` the ``k``-th largest
    error, so at least ``k`` agents fail (more when errors tie at the
    boundary). With ``groups`` (N,) the top fraction is taken within each
    group. ``0 < p <= 1``. One lexsort.
    """
    q = _check_fraction(p, "p", low_open=True)
    e = _as_scores(err_agent, "err_agent")
    n = e.size
    if n == 0:
        return np.zeros(0, dtype=bool)
    if groups is None:
        inv = np.zeros(n, dtype=np.int64)
    else:
        g = np.asarray(groups)
        if g.shape != (n,):
            raise ValueError(f"groups: expected shape ({n},), got {g.shape}")
        inv = np.unique(g, return_inverse=True)[1].reshape(n)
    order = np.lexsort((-e, inv))  # by group, then error descending
    sizes = np.bincount(inv)
    starts = np.cumsum(sizes) - sizes
    k = _ceil_tol(q * sizes)
    has = sizes > 0
    thr = np.full(sizes.size, np.inf)
    thr[has] = e[order][starts[has] + k[has] - 1]
    return e >= thr[inv]
