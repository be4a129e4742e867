r"""Normalised split conformal error bounds for per-step trajectory errors (numpy only).

Inputs (calibration agents ``i = 1..n``, future steps ``t = 1..T``):

- ``err`` (n, T): the true displacement error :math:`e_i(t) \ge 0` of the
  diagnosed method's predicted position at step ``t`` (metres);
- ``est`` (n, T): the method's estimate :math:`\hat e_i(t)` of that error
  (metres, or any positive scale); values below ``eps`` (including negative
  ones) are floored at ``eps``;
- ``mask`` (n, T) bool, optional: ``True`` where the step is observed
  (valid). Entries of ``err`` / ``est`` at invalid steps are ignored and may
  be NaN. ``None`` means every step is valid.

Scores and quantile
    The normalised score is :math:`s_i(t) = e_i(t) / \max(\hat e_i(t), \varepsilon)`
    (dimensionless). :func:`conformal_quantile` returns the exact order
    statistic :math:`s_{(k)}`, ``k = ceil((n+1)(1-alpha))`` (1-based) of the
    sorted scores, and ``inf`` when ``k > n`` (too few calibration rows for
    that ``alpha``: fewer than ``1/alpha - 1``). No interpolation, so the
    split-conformal guarantee :math:`P(s_{n+1} \le q) \ge 1-\alpha` holds for
    exchangeable data, and :math:`\le 1-\alpha+1/(n+1)` when scores have no
    ties. ``(n+1)(1-alpha)`` is computed in floating point; a value within a
    relative ``1e-12`` of an integer is taken as that integer (so ``n = 9,
    alpha = 0.7`` gives ``k = 3``, not the ``4`` that ``10 * (1 - 0.7) =
    3.0000000000000004`` would give).

Modes (:func:`fit_bounds`, returning ``q`` of shape (T,))
    - ``"per_step"``: one quantile per step at level ``alpha``; covers each
      step marginally with probability ``>= 1-alpha``.
    - ``"joint"``: one quantile of the agent score :math:`\max_t s_i(t)`,
      broadcast to (T,); the tube :math:`r(t) = q\,\max(\hat e(t), \varepsilon)`
      covers the whole future at once with probability ``>= 1-alpha``.
    - ``"bonferroni"``: per-step quantiles at level ``alpha / T``; joint
      coverage ``>= 1-alpha`` by the union bound (conservative).

Radius
    :func:`radius` gives :math:`r_i(t) = q(t)\,\max(\hat e_i(t), \varepsilon)`
    (metres, around the diagnosed method's own predicted position).

Constant-radius baseline
    Conformal prediction without an error estimator is the same computation
    with ``est = np.ones_like(err)`` (:math:`\hat e \equiv 1`, which ``eps <= 1``
    leaves unchanged): the scores are the raw errors and ``q`` is a radius in
    metres. A useful estimator gives a smaller mean radius at the same
    coverage.

Masked (partially observed) futures
    ``per_step``: the quantile of step ``t`` uses the ``n_t`` agents valid at
    ``t`` (so ``k`` and possibly ``inf`` depend on ``n_t``). ``joint``: an
    agent's score is the maximum over its valid steps; an agent with no valid
    step is excluded (``n`` = number of agents with at least one valid step).
    ``bonferroni``: per-step as above at ``alpha / T`` with ``T`` the number
    of columns (the horizon the bound covers), whatever the mask.
    :func:`coverage` evaluates only valid cells and agents with at least one
    valid step, with the same exclusion rule.

Mondrian (per-group) calibration
    :func:`fit_mondrian` fits one ``q`` (T,) per group label (the rows of
    that group only) and :func:`radius_mondrian` applies them by group.

Guarantees hold only for calibration and test data that are exchangeable
(same distribution); they do not hold under distribution shift.
"""

from __future__ import annotations

import math
from collections.abc import Hashable

import numpy as np

__all__ = [
    "MODES",
    "conformal_rank",
    "conformal_quantile",
    "normalised_scores",
    "fit_bounds",
    "fit_mondrian",
    "radius",
    "radius_mondrian",
    "coverage",
    "step_coverage",
]

MODES = ("per_step", "joint", "bonferroni")

_REL_TOL = 1e-12


def _ceil_tol(x: np.ndarray | float) -> np.ndarray:
    """``ceil(x)``, treating values within a relative 1e-12 above an integer as that integer."""
    x = np.asarray(x, dtype=np.float64)
    return np.ceil(x - _REL_TOL * np.abs(x)).astype(np.int64)


def _floor_tol(x: np.ndarray | float) -> np.ndarray:
    """``floor(x)``, treating values within a relative 1e-12 below an integer as that integer."""
    x = np.asarray(x, dtype=np.float64)
    return np.floor(x + _REL_TOL * np.abs(x)).astype(np.int64)


# ---------------------------------------------------------------- validation


def _check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha: expected a number in (0, 1), got {alpha!r}") from None
    if not (math.isfinite(a) and 0.0 < a < 1.0):
        raise ValueError(f"alpha: expected 0 < alpha < 1, got {alpha!r}")
    return a


def _check_eps(eps) -> float:
    e = float(eps)
    if not (math.isfinite(e) and e > 0.0):
        raise ValueError(f"eps: expected a finite value > 0, got {eps!r}")
    return e


def _check_mode(mode) -> str:
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    return mode


def _as_matrix(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected shape (n, T), got {a.shape}")
    return a


def _check_mask(mask, shape: tuple[int, ...]) -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise ValueError(f"mask: expected a bool array, got dtype {m.dtype}")
    if m.shape != shape:
        raise ValueError(f"mask: expected shape {shape}, got {m.shape}")
    return m


def _check_finite(a: np.ndarray, valid: np.ndarray, name: str) -> None:
    bad = valid & ~np.isfinite(a)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: {int(bad.sum())} non-finite value(s) (NaN/inf) at valid steps, first at index {idx}: {a[idx]}"
        )


def _check_nonneg(a: np.ndarray, valid: np.ndarray, name: str) -> None:
    bad = valid & (a < 0)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}: {int(bad.sum())} negative value(s), first at index {idx}: {a[idx]}")


def _check_pair(err, est, mask, err_name="err", est_name="est"):
    e = _as_matrix(err, err_name)
    s = _as_matrix(est, est_name)
    if e.shape != s.shape:
        raise ValueError(f"shape mismatch: {err_name} {e.shape} vs {est_name} {s.shape}")
    m = _check_mask(mask, e.shape)
    _check_finite(e, m, err_name)
    _check_nonneg(e, m, err_name)
    _check_finite(s, m, est_name)
    return e, s, m


# ---------------------------------------------------------------- quantile


def conformal_rank(n, alpha) -> np.ndarray | int:
    """1-based rank ``k = ceil((n+1)(1-alpha))`` of the conformal quantile among ``n`` scores.

    ``n`` may be an int or an int array (vectorised); ``k > n`` means the
    quantile is infinite. See the module docstring for the rounding rule.
    """
    a = _check_alpha(alpha)
    n_arr = np.asarray(n)
    if n_arr.dtype.kind not in "iu" or (n_arr < 0).any():
        raise ValueError(f"n: expected non-negative integer(s), got {n!r}")
    k = _ceil_tol((n_arr.astype(np.float64) + 1.0) * (1.0 - a))
    return int(k) if k.ndim == 0 else k


def conformal_quantile(scores, alpha) -> float:
    """Split-conformal quantile: the order statistic ``s_(k)``, ``k = ceil((n+1)(1-alpha))``.

    ``scores`` (n,) finite (any unit; the result has the same unit), ``n >= 0``;
    ``0 < alpha < 1``. Returns ``inf`` when ``k > n`` (e.g. ``n = 8, alpha =
    0.1``; ``n = 9, alpha = 0.1`` gives the maximum). Exact, no interpolation.
    """
    a = _check_alpha(alpha)
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"scores: expected shape (n,), got {s.shape}")
    _check_finite(s, np.ones(s.shape, dtype=bool), "scores")
    n = s.size
    k = conformal_rank(n, a)
    if k > n:
        return float("inf")
    return float(np.partition(s, k - 1)[k - 1])


def _columnwise_quantile(scores: np.ndarray, valid: np.ndarray, alpha: float) -> np.ndarray:
    """Per-column conformal quantile over the valid entries, (T,); inf where k_t > n_t."""
    n_t = valid.sum(axis=0)
    k_t = conformal_rank(n_t, alpha)
    if scores.shape[0] == 0:
        return np.full(scores.shape[1], np.inf)
    srt = np.sort(np.where(valid, scores, np.inf), axis=0)  # invalid entries sort last
    ok = k_t <= n_t
    row = np.clip(k_t - 1, 0, scores.shape[0] - 1)
    q = srt[row, np.arange(scores.shape[1])]
    return np.where(ok, q, np.inf)


def normalised_scores(err, est, eps: float = 1e-3) -> np.ndarray:
    r"""Normalised scores :math:`e / \max(\hat e, \varepsilon)`, same shape as the inputs (dimensionless).

    ``err`` (n, T) finite, non-negative (metres); ``est`` (n, T) finite (metres);
    ``eps > 0`` (metres) floors the estimate.
    """
    e, s, _ = _check_pair(err, est, None)
    return e / np.maximum(s, _check_eps(eps))


def _fit(e: np.ndarray, s: np.ndarray, m: np.ndarray, alpha: float, mode: str, eps: float) -> np.ndarray:
    """fit_bounds on validated arrays."""
    T = e.shape[1]
    with np.errstate(invalid="ignore"):  # NaN at invalid steps is allowed
        sc = np.where(m, e / np.maximum(np.where(m, s, 1.0), eps), 0.0)
    if mode == "per_step":
        return _columnwise_quantile(sc, m, alpha)
    if mode == "bonferroni":
        return _columnwise_quantile(sc, m, alpha / T) if T else np.zeros(0)
    # joint: max over valid steps; agents without a valid step are excluded
    keep = m.any(axis=1)
    agent = np.where(m, sc, -np.inf).max(axis=1, initial=-np.inf)[keep]
    return np.full(T, conformal_quantile(agent, alpha))


def fit_bounds(err_cal, est_cal, alpha, mode: str = "joint", eps: float = 1e-3, mask=None) -> np.ndarray:
    r"""Conformal multipliers ``q`` (T,) from calibration errors and estimates.

    ``err_cal`` (n, T) true errors (metres, ``>= 0``), ``est_cal`` (n, T)
    estimates (metres), ``0 < alpha < 1``, ``mode`` one of ``"per_step"``,
    ``"joint"`` (default), ``"bonferroni"``, ``eps > 0`` (metres), ``mask``
    (n, T) bool of valid steps or ``None``. ``q`` is dimensionless (metres per
    metre of estimate; plain metres for the constant-radius baseline
    ``est_cal = 1``); an entry is ``inf`` where there are too few calibration
    rows. Use :func:`radius` to turn ``q`` into radii. See the module
    docstring for the modes and the mask rules.
    """
    a = _check_alpha(alpha)
    mode = _check_mode(mode)
    eps = _check_eps(eps)
    e, s, m = _check_pair(err_cal, est_cal, mask, "err_cal", "est_cal")
    return _fit(e, s, m, a, mode, eps)


def _group_key(g) -> Hashable:
    return g.item() if isinstance(g, np.generic) else g


def fit_mondrian(
    err_cal, est_cal, groups_cal, alpha, mode: str = "joint", eps: float = 1e-3, mask=None
) -> dict[Hashable, np.ndarray]:
    """Mondrian (per-group) conformal multipliers: ``{group: q (T,)}``.

    ``groups_cal`` (n,) labels (str or int) of the calibration agents; every
    group is fitted with :func:`fit_bounds` on its own rows, so the coverage
    guarantee holds within each group. Keys are the distinct labels as
    Python scalars, in sorted order. Other arguments as :func:`fit_bounds`.
    """
    a = _check_alpha(alpha)
    mode = _check_mode(mode)
    eps = _check_eps(eps)
    e, s, m = _check_pair(err_cal, est_cal, mask, "err_cal", "est_cal")
    g = np.asarray(groups_cal)
    if g.shape != (e.shape[0],):
        raise ValueError(f"groups_cal: expected shape ({e.shape[0]},), got {g.shape}")
    labels, inv = np.unique(g, return_inverse=True)
    return {_group_key(lab): _fit(e[inv == j], s[inv == j], m[inv == j], a, mode, eps) for j, lab in enumerate(labels)}


def radius(est, q, eps: float = 1e-3) -> np.ndarray:
    r"""Bound radii :math:`r_i(t) = q(t)\,\max(\hat e_i(t), \varepsilon)`, (m, T) metres.

    ``est`` (m, T) finite estimates (metres) of the test agents, ``q`` (T,)
    from :func:`fit_bounds` (``inf`` entries give ``inf`` radii), ``eps > 0``.
    For the constant-radius baseline pass ``est = np.ones((m, T))``.
    """
    s = _as_matrix(est, "est")
    _check_finite(s, np.ones(s.shape, dtype=bool), "est")
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != (s.shape[1],):
        raise ValueError(f"q: expected shape ({s.shape[1]},), got {qa.shape}")
    if np.isnan(qa).any() or (qa < 0).any():
        raise ValueError(f"q: expected values >= 0 (inf allowed), got {qa}")
    return qa[None, :] * np.maximum(s, _check_eps(eps))


def radius_mondrian(est, groups, q_by_group, eps: float = 1e-3, missing: str = "raise") -> np.ndarray:
    """Radii (m, T) metres with each agent's group multiplier from :func:`fit_mondrian`.

    ``groups`` (m,) labels of the test agents. A label absent from
    ``q_by_group`` raises ``ValueError`` (``missing="raise"``, default) or
    gets an infinite radius (``missing="inf"``, the conformal answer for a
    group with no calibration data).
    """
    if missing not in ("raise", "inf"):
        raise ValueError(f"missing: expected 'raise' or 'inf', got {missing!r}")
    s = _as_matrix(est, "est")
    g = np.asarray(groups)
    if g.shape != (s.shape[0],):
        raise ValueError(f"groups: expected shape ({s.shape[0]},), got {g.shape}")
    out = np.full(s.shape, np.inf)
    labels, inv = np.unique(g, return_inverse=True)
    absent = [_group_key(lab) for lab in labels if _group_key(lab) not in q_by_group]
    if absent and missing == "raise":
        raise ValueError(f"groups: no calibrated multiplier for group(s) {absent}; known: {list(q_by_group)}")
    for j, lab in enumerate(labels):
        key = _group_key(lab)
        if key in q_by_group:
            sel = inv == j
            out[sel] = radius(s[sel], q_by_group[key], eps)
    return out


# ---------------------------------------------------------------- coverage


def _check_err_radius(err, r, mask):
    e = _as_matrix(err, "err")
    ra = _as_matrix(r, "r")
    if e.shape != ra.shape:
        raise ValueError(f"shape mismatch: err {e.shape} vs r {ra.shape}")
    m = _check_mask(mask, e.shape)
    _check_finite(e, m, "err")
    _check_nonneg(e, m, "err")
    bad = m & (np.isnan(ra) | (ra < 0))
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"r: {int(bad.sum())} NaN or negative radius value(s) at valid steps, first at {idx}: {ra[idx]}"
        )
    return e, ra, m


def step_coverage(err, r, mask=None) -> np.ndarray:
    """Per-step coverage (T,): fraction of the agents valid at step t with ``err <= r``; NaN where none is valid."""
    e, ra, m = _check_err_radius(err, r, mask)
    n_t = m.sum(axis=0)
    cov_t = (m & (e <= ra)).sum(axis=0)
    out = np.full(e.shape[1], np.nan)
    np.divide(cov_t, n_t, out=out, where=n_t > 0)
    return out


def coverage(err, r, mask=None) -> dict[str, float | int]:
    r"""Coverage and size of bounds on test agents.

    ``err`` (m, T) true errors (metres), ``r`` (m, T) radii (metres, ``inf``
    allowed), ``mask`` (m, T) bool of valid steps or ``None``. A cell is
    covered when ``err <= r`` (closed ball; an infinite radius always
    covers). Agents with no valid step are excluded. Returns a dict:

    - ``n`` (int): number of agents evaluated; the other entries are floats;
    - ``joint_coverage``: fraction of agents covered at every valid step;
    - ``mean_step_coverage``: fraction of valid (agent, step) cells covered
      (without a mask: the mean over steps of the per-step coverage);
    - ``mean_radius``, ``median_radius``: over the valid cells (metres);
      ``inf`` as soon as an infinite radius enters (the median only if at
      least half of them are infinite);
    - ``area``: mean over agents of :math:`\sum_t \pi r_t^2` over the valid
      steps (metres²), ``inf`` if any radius is infinite.

    With no agent evaluated everything but ``n = 0`` is NaN (no warning).
    """
    e, ra, m = _check_err_radius(err, r, mask)
    keep = m.any(axis=1)
    n = int(keep.sum())
    if n == 0:
        nan = float("nan")
        return {
            "n": 0,
            "joint_coverage": nan,
            "mean_step_coverage": nan,
            "mean_radius": nan,
            "median_radius": nan,
            "area": nan,
        }
    e, ra, m = e[keep], ra[keep], m[keep]
    covered = (e <= ra) | ~m  # invalid cells never fail an agent
    rv = ra[m]
    any_inf = bool(np.isinf(rv).any())
    if any_inf:
        mean_r = float("inf")
        n_inf = int(np.isinf(rv).sum())
        median_r = float("inf") if 2 * n_inf >= rv.size else float(np.median(rv))
        area = float("inf")
    else:
        mean_r = float(rv.mean())
        median_r = float(np.median(rv))
        area = float((np.pi * np.where(m, ra, 0.0) ** 2).sum(axis=1).mean())
    return {
        "n": n,
        "joint_coverage": float(covered.all(axis=1).mean()),
        "mean_step_coverage": float((covered & m).sum() / m.sum()),
        "mean_radius": mean_r,
        "median_radius": median_r,
        "area": area,
    }
