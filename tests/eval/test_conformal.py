"""Tests of satp.eval.conformal: exact order statistics, hand-worked modes, masks, Mondrian, coverage."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from satp.eval import conformal as C

INF = float("inf")

# ------------------------------------------------------------------ the quantile


@pytest.mark.parametrize(
    "n, alpha, k",
    [
        (9, 0.1, 9),  # the maximum
        (8, 0.1, None),  # k = ceil(9 * 0.9) = 9 > 8: infinite
        (0, 0.1, None),  # no calibration data: infinite
        (19, 0.1, 18),
        (99, 0.1, 90),
        (94, 0.1, 86),  # ceil(85.5)
        (1, 0.5, 1),
        (3, 0.5, 2),
        (4, 0.5, 3),  # ceil(2.5)
        (9, 0.7, 3),  # 10 * (1 - 0.7) = 3.0000000000000004 in floating point: still k = 3
        (4, 0.4, 3),  # 5 * 0.6
        (18, 0.05, None),  # ceil(19 * 0.95) = 19 > 18
        (19, 0.05, 19),
    ],
)
def test_order_statistic(n, alpha, k):
    rng = np.random.default_rng(n)
    scores = rng.permutation(np.arange(1.0, n + 1))  # sorted scores are 1..n, so s_(k) = k
    q = C.conformal_quantile(scores, alpha)
    if k is None:
        assert q == INF
    else:
        assert C.conformal_rank(n, alpha) == k
        assert q == float(k)


def test_n9_gives_max_and_n8_inf_on_real_scores():
    rng = np.random.default_rng(0)
    s9 = rng.lognormal(size=9)
    assert C.conformal_quantile(s9, 0.1) == s9.max()
    assert C.conformal_quantile(s9[:8], 0.1) == INF


def test_no_interpolation():
    # np.quantile(.., 0.9) interpolates to 9.1 for scores 1..10; the conformal quantile is s_(10) = 10
    s = np.arange(1.0, 11.0)
    assert C.conformal_quantile(s, 0.1) == 10.0
    assert np.quantile(s, 0.9) < 10.0


def test_ties_and_rank_vectorised():
    assert C.conformal_quantile([2.0, 2.0, 2.0, 1.0], 0.4) == 2.0
    np.testing.assert_array_equal(C.conformal_rank(np.array([0, 8, 9, 99]), 0.1), [1, 9, 9, 90])


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan"), float("inf"), "a", None])
def test_bad_alpha(alpha):
    with pytest.raises(ValueError, match="alpha"):
        C.conformal_quantile([1.0, 2.0], alpha)


@pytest.mark.parametrize(
    "scores, match",
    [([1.0, float("nan")], "non-finite"), ([1.0, float("inf")], "non-finite"), ([[1.0, 2.0]], r"shape \(n,\)")],
)
def test_bad_scores(scores, match):
    with pytest.raises(ValueError, match=match):
        C.conformal_quantile(scores, 0.1)


def test_bad_inputs_fit():
    e = np.ones((4, 2))
    with pytest.raises(ValueError, match="mode"):
        C.fit_bounds(e, e, 0.1, mode="marginal")
    with pytest.raises(ValueError, match="eps"):
        C.fit_bounds(e, e, 0.1, eps=0.0)
    with pytest.raises(ValueError, match="shape mismatch"):
        C.fit_bounds(e, np.ones((4, 3)), 0.1)
    with pytest.raises(ValueError, match="negative"):
        C.fit_bounds(-e, e, 0.1)
    est = np.ones((4, 2))
    est[0, 1] = np.nan
    with pytest.raises(ValueError, match=r"est_cal: 1 non-finite.*\(0, 1\)"):
        C.fit_bounds(e, est, 0.1)
    with pytest.raises(ValueError, match="mask: expected a bool"):
        C.fit_bounds(e, e, 0.1, mask=np.ones((4, 2), dtype=int))
    with pytest.raises(ValueError, match=r"shape \(n, T\)"):
        C.fit_bounds(np.ones(4), np.ones(4), 0.1)


# ------------------------------------------------------------------ hand-worked modes
# n = 4 agents, T = 2 steps, alpha = 0.4  ->  k = ceil(5 * 0.6) = 3.
# est is chosen so that the scores s = err / est are exact:
#   err = [[1, 6], [4, 1], [1.5, 8], [4, 1]],  est = [[1, 2], [2, 1], [0.5, 4], [1, 1]]
#   s   = [[1, 3], [2, 1], [3,   2], [4, 1]]
# per_step:   step 0 sorted 1 2 3 4 -> s_(3) = 3;  step 1 sorted 1 1 2 3 -> s_(3) = 2   => q = [3, 2]
# joint:      max_t s = [3, 2, 3, 4], sorted 2 3 3 4 -> s_(3) = 3                         => q = [3, 3]
# bonferroni: alpha / T = 0.2, k = ceil(5 * 0.8) = 4 -> step 0: 4, step 1: 3              => q = [4, 3]
ERR4 = np.array([[1.0, 6.0], [4.0, 1.0], [1.5, 8.0], [4.0, 1.0]])
EST4 = np.array([[1.0, 2.0], [2.0, 1.0], [0.5, 4.0], [1.0, 1.0]])


def test_normalised_scores_hand():
    np.testing.assert_array_equal(C.normalised_scores(ERR4, EST4), [[1, 3], [2, 1], [3, 2], [4, 1]])
    # floor at eps: est 0 and negative both become eps
    np.testing.assert_array_equal(C.normalised_scores([[1.0, 1.0]], [[0.0, -3.0]], eps=0.5), [[2.0, 2.0]])


@pytest.mark.parametrize("mode, q", [("per_step", [3, 2]), ("joint", [3, 3]), ("bonferroni", [4, 3])])
def test_modes_hand(mode, q):
    got = C.fit_bounds(ERR4, EST4, 0.4, mode=mode)
    assert got.shape == (2,) and got.dtype == np.float64
    np.testing.assert_array_equal(got, q)


def test_modes_infinite_with_too_few_rows():
    # alpha = 0.1 with n = 4: k = ceil(4.5) = 5 > 4 for every mode
    for mode in C.MODES:
        np.testing.assert_array_equal(C.fit_bounds(ERR4, EST4, 0.1, mode=mode), [INF, INF])


def test_radius_hand_and_eps():
    q = np.array([3.0, 2.0])
    est = np.array([[1.0, 0.5], [0.0, 2.0]])
    np.testing.assert_array_equal(C.radius(est, q, eps=0.25), [[3.0, 1.0], [0.75, 4.0]])
    np.testing.assert_array_equal(C.radius(est, [INF, 2.0]), [[INF, 1.0], [INF, 4.0]])
    with pytest.raises(ValueError, match="q: expected shape"):
        C.radius(est, [1.0])
    with pytest.raises(ValueError, match="q: expected values >= 0"):
        C.radius(est, [1.0, np.nan])


def test_constant_radius_baseline_is_est_one():
    # with est = 1 the scores are the raw errors and q is a radius in metres
    ones = np.ones_like(ERR4)
    # step 0 errors sorted 1 1.5 4 4 -> 4; step 1 errors sorted 1 1 6 8 -> 6
    np.testing.assert_array_equal(C.fit_bounds(ERR4, ones, 0.4, mode="per_step"), [4.0, 6.0])
    # joint: max errors [6, 4, 8, 4] sorted 4 4 6 8 -> 6
    q = C.fit_bounds(ERR4, ones, 0.4, mode="joint")
    np.testing.assert_array_equal(C.radius(np.ones((3, 2)), q), np.full((3, 2), 6.0))


# ------------------------------------------------------------------ masks
# Same data; agent 2's step 1 is unobserved (its err there is NaN), and a fifth agent has no valid step.
#   per_step: step 0 valid {1, 2, 3, 4} (n0 = 4, k = 3) -> 3;  step 1 valid {3, 1, 1} (n1 = 3, k = ceil(2.4) = 3) -> 3
#   joint: agent scores [3, 2, 3 (step 0 only), 4], agent 5 excluded (n = 4) -> 3
#   bonferroni (alpha / 2 = 0.2): step 0 k = 4 -> 4; step 1 k = ceil(3.2) = 4 > 3 -> inf
def _masked():
    err = np.vstack([ERR4, [[np.nan, np.nan]]])
    err[2, 1] = np.nan
    est = np.vstack([EST4, [[np.nan, 1.0]]])
    mask = np.isfinite(err)
    return err, est, mask


@pytest.mark.parametrize("mode, q", [("per_step", [3, 3]), ("joint", [3, 3]), ("bonferroni", [4, INF])])
def test_masked_modes_hand(mode, q):
    err, est, mask = _masked()
    np.testing.assert_array_equal(C.fit_bounds(err, est, 0.4, mode=mode, mask=mask), q)


def test_nan_at_valid_step_rejected():
    err, est, _mask = _masked()
    with pytest.raises(ValueError, match="err_cal: 3 non-finite"):
        C.fit_bounds(err, est, 0.4)


def test_all_masked():
    err, est, _ = _masked()
    none = np.zeros(err.shape, dtype=bool)
    for mode in C.MODES:
        np.testing.assert_array_equal(C.fit_bounds(err, est, 0.4, mode=mode, mask=none), [INF, INF])
    cov = C.coverage(err, np.ones_like(err), mask=none)
    assert cov["n"] == 0 and all(math.isnan(v) for k, v in cov.items() if k != "n")


# ------------------------------------------------------------------ Mondrian
# groups a = agents {0, 1, 2}, b = agents {3, 4, 5}; alpha = 0.5: k = ceil(4 * 0.5) = 2 of 3.
#   a: est 1, joint scores = max errors [1, 3, 2] -> sorted 1 2 3 -> 2
#   b: est 2, errors [[2, 8], [4, 4], [6, 2]] -> scores max [4, 2, 3] -> sorted 2 3 4 -> 3
def test_mondrian_hand():
    err = np.array([[1.0, 0.5], [3.0, 1.0], [2.0, 2.0], [2.0, 8.0], [4.0, 4.0], [6.0, 2.0]])
    est = np.r_[np.ones((3, 2)), 2 * np.ones((3, 2))]
    groups = np.array(["a", "a", "a", "b", "b", "b"])
    qg = C.fit_mondrian(err, est, groups, 0.5, mode="joint")
    assert list(qg) == ["a", "b"] and all(type(k) is str for k in qg)
    np.testing.assert_array_equal(qg["a"], [2.0, 2.0])
    np.testing.assert_array_equal(qg["b"], [3.0, 3.0])
    # per_step, group b: step 0 scores 1 2 3 -> 2; step 1 scores 4 2 1 -> 2
    np.testing.assert_array_equal(C.fit_mondrian(err, est, groups, 0.5, mode="per_step")["b"], [2.0, 2.0])
    # integer labels become Python ints
    qi = C.fit_mondrian(err, est, np.array([0, 0, 0, 1, 1, 1]), 0.5)
    assert list(qi) == [0, 1] and type(next(iter(qi))) is int

    r = C.radius_mondrian(np.ones((3, 2)), np.array(["b", "a", "b"]), qg)
    np.testing.assert_array_equal(r, [[3, 3], [2, 2], [3, 3]])
    with pytest.raises(ValueError, match="no calibrated multiplier.*'c'"):
        C.radius_mondrian(np.ones((2, 2)), ["a", "c"], qg)
    r = C.radius_mondrian(np.ones((2, 2)), ["a", "c"], qg, missing="inf")
    np.testing.assert_array_equal(r, [[2, 2], [INF, INF]])
    with pytest.raises(ValueError, match="groups_cal"):
        C.fit_mondrian(err, est, groups[:5], 0.5)


# ------------------------------------------------------------------ coverage


def test_coverage_hand():
    # agent 0 covered at both steps; agent 1 misses step 1; agent 2 covered (err == r counts as covered)
    err = np.array([[1.0, 1.0], [1.0, 3.0], [2.0, 2.0]])
    r = np.array([[1.0, 2.0], [2.0, 2.0], [2.0, 2.0]])
    cov = C.coverage(err, r)
    assert cov["n"] == 3
    assert cov["joint_coverage"] == pytest.approx(2 / 3)
    assert cov["mean_step_coverage"] == pytest.approx(5 / 6)
    assert cov["mean_radius"] == pytest.approx(11 / 6)
    assert cov["median_radius"] == 2.0
    assert cov["area"] == pytest.approx(np.pi * (5 + 8 + 8) / 3)
    np.testing.assert_allclose(C.step_coverage(err, r), [1.0, 2 / 3])


def test_coverage_inf_radius():
    err = np.array([[1.0, 100.0], [5.0, 1.0]])
    r = np.array([[1.0, INF], [1.0, 1.0]])
    cov = C.coverage(err, r)
    assert cov["joint_coverage"] == 0.5  # the inf cell covers; agent 1 misses step 0
    assert cov["mean_step_coverage"] == 0.75
    assert cov["mean_radius"] == INF and cov["area"] == INF
    assert cov["median_radius"] == 1.0  # 1 of 4 cells infinite
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cov = C.coverage(err, np.full((2, 2), INF))
    assert cov["joint_coverage"] == 1.0 and cov["mean_step_coverage"] == 1.0
    assert cov["mean_radius"] == cov["median_radius"] == cov["area"] == INF


def test_coverage_masked():
    err, _est, mask = _masked()  # 5 agents; agent 4 has no valid step
    r = np.full(err.shape, 3.5)
    # valid errors: [1, 6], [4, 1], [1.5, -], [4, 1]; covered (<= 3.5): [y, n], [n, y], [y, -], [n, y]
    cov = C.coverage(err, r, mask=mask)
    assert cov["n"] == 4
    assert cov["joint_coverage"] == 0.25
    assert cov["mean_step_coverage"] == pytest.approx(4 / 7)
    assert cov["mean_radius"] == 3.5
    assert cov["area"] == pytest.approx(np.pi * 3.5**2 * 7 / 4)
    np.testing.assert_allclose(C.step_coverage(err, r, mask=mask), [2 / 4, 2 / 3])
    r[2, 1] = r[4, 0] = np.nan  # NaN radii at invalid steps are ignored
    assert C.coverage(err, r, mask=mask) == cov
    r[0, 0] = np.nan
    with pytest.raises(ValueError, match=r"r: 1 NaN or negative.*\(0, 0\)"):
        C.coverage(err, r, mask=mask)


# ------------------------------------------------------------------ synthetic heteroscedastic errors

ALPHA = 0.1
N_CAL = 94  # k = ceil(95 * 0.9) = 86: expected coverage 86/95 = 0.9053, inside [0.9, 0.9 + 1/95]
N_TEST = 400
T = 6
N_SPLITS = 200


def _heteroscedastic(seed: int = 0, n: int = N_CAL + N_TEST):
    """x ~ U(0, 1), sigma = 0.1 + 2x, e(t) = sigma * (t/T) * Rayleigh, est = sigma * (t/T) * lognormal(0, 0.3)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(size=n)
    sigma = 0.1 + 2.0 * x
    growth = np.arange(1, T + 1) / T
    z = rng.standard_normal((n, T, 2))
    err = sigma[:, None] * growth[None, :] * np.sqrt((z**2).sum(-1))
    est = sigma[:, None] * growth[None, :] * rng.lognormal(0.0, 0.3, size=(n, 1))
    return err, est


def _splits(mode: str):
    err, est = _heteroscedastic()
    rng = np.random.default_rng(1)
    ones = np.ones_like(est)
    out = {"joint": [], "step": [], "radius": [], "const_joint": [], "const_radius": []}
    for _ in range(N_SPLITS):
        p = rng.permutation(err.shape[0])
        cal, test = p[:N_CAL], p[N_CAL:]
        q = C.fit_bounds(err[cal], est[cal], ALPHA, mode=mode)
        cov = C.coverage(err[test], C.radius(est[test], q))
        qc = C.fit_bounds(err[cal], ones[cal], ALPHA, mode=mode)
        covc = C.coverage(err[test], C.radius(ones[test], qc))
        out["joint"].append(cov["joint_coverage"])
        out["step"].append(cov["mean_step_coverage"])
        out["radius"].append(cov["mean_radius"])
        out["const_joint"].append(covc["joint_coverage"])
        out["const_radius"].append(covc["mean_radius"])
    return {k: np.asarray(v) for k, v in out.items()}


def _mean_se(v):
    return v.mean(), v.std(ddof=1) / np.sqrt(v.size)


@pytest.fixture(scope="module")
def joint_splits():
    return _splits("joint")


def test_joint_coverage_band(joint_splits):
    lo, hi = 1 - ALPHA, 1 - ALPHA + 1 / (N_CAL + 1)
    for key in ("joint", "const_joint"):
        m, se = _mean_se(joint_splits[key])
        assert lo - 3 * se <= m <= hi + 3 * se, (key, m, se)


def test_joint_radius_below_constant(joint_splits):
    assert np.isfinite(joint_splits["radius"]).all()
    assert joint_splits["radius"].mean() < joint_splits["const_radius"].mean()


def test_per_step_coverage_band():
    s = _splits("per_step")
    lo, hi = 1 - ALPHA, 1 - ALPHA + 1 / (N_CAL + 1)
    m, se = _mean_se(s["step"])
    assert lo - 3 * se <= m <= hi + 3 * se, (m, se)
    assert s["radius"].mean() < s["const_radius"].mean()


def test_bonferroni_is_conservative():
    # alpha / T = 1/60 needs n >= 59 rows; with n = 94: k = ceil(95 * 59/60) = 94, the maximum
    s = _splits("bonferroni")
    m, se = _mean_se(s["joint"])
    assert m >= 1 - ALPHA - 3 * se
