"""Tests of satp.eval.metrics: worked example, properties (hypothesis), ties, bootstrap, input checks."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from satp.eval import metrics as M

# ------------------------------------------------------------------ worked example
# errors e = [4, 1, 3, 0, 2], scores s = [0.9, 0.2, 0.5, 0.1, 0.5] (one tie at 0.5).
# Sorted by s descending: 4 | (3, 2) tied -> 2.5, 2.5 | 1 | 0; total 10.
#   c0 = 10/5 = 2, c1 = 6/4 = 1.5, c2 = 3.5/3 = 7/6, c3 = 1/2, c4 = 0/1 = 0
#   AUCOC = (2 + 1.5 + 7/6 + 0.5 + 0) / 5 = 31/30
# random = mean = 2; optimal (4,3,2,1,0): 2, 1.5, 1, 0.5, 0 -> 1
# worst (0,1,2,3,4): 2, 2.5, 3, 3.5, 4 -> 3;  SAS = (2 - 31/30) / (2 - 1) = 29/30
E5 = np.array([4.0, 1.0, 3.0, 0.0, 2.0])
S5 = np.array([0.9, 0.2, 0.5, 0.1, 0.5])


def test_worked_example_curve():
    frac, curve = M.cutoff_curve(E5, S5)
    assert frac.dtype == np.float64 and curve.dtype == np.float64
    np.testing.assert_allclose(frac, [0, 0.2, 0.4, 0.6, 0.8], rtol=0, atol=1e-15)
    np.testing.assert_allclose(curve, [2.0, 1.5, 7 / 6, 0.5, 0.0], rtol=0, atol=1e-15)


def test_worked_example_scalars():
    assert M.aucoc(E5, S5) == pytest.approx(31 / 30, abs=1e-15)
    assert M.aucoc_random(E5) == 2.0
    assert M.aucoc_optimal(E5) == pytest.approx(1.0, abs=1e-15)
    assert M.aucoc_worst(E5) == pytest.approx(3.0, abs=1e-15)
    assert M.sas(E5, S5) == pytest.approx(29 / 30, abs=1e-15)


def test_worked_example_tie_order_irrelevant():
    # swapping the two tied samples (or any permutation) changes nothing
    for p in itertools.permutations(range(5)):
        p = list(p)
        assert M.sas(E5[p], S5[p]) == pytest.approx(29 / 30, abs=1e-14)


# ------------------------------------------------------------------ strategies
errors_st = st.lists(st.integers(0, 1000), min_size=2, max_size=40).map(lambda v: np.array(v, float) / 10.0)


@st.composite
def errors_scores(draw, tied=False):
    e = draw(errors_st)
    lo, hi = (-3, 3) if tied else (-10**6, 10**6)
    s = np.array(draw(st.lists(st.integers(lo, hi), min_size=e.size, max_size=e.size)), float)
    return e, s


def _varied(e):
    return np.ptp(e) > 0


# ------------------------------------------------------------------ properties
@settings(max_examples=150, deadline=None)
@given(errors_st)
def test_true_errors_give_sas_one(e):
    assume(_varied(e))
    assert M.sas(e, e) == 1.0


@settings(max_examples=150, deadline=None)
@given(errors_scores(tied=True), st.sampled_from(["affine", "cube", "exp"]))
def test_invariant_to_increasing_transform(es, kind):
    e, s = es
    assume(_varied(e))
    f = {"affine": lambda x: 2 * x + 7, "cube": lambda x: x**3 + 5 * x, "exp": lambda x: np.exp(x / 4)}[kind]
    assert M.sas(e, f(s)) == M.sas(e, s)


@settings(max_examples=150, deadline=None)
@given(errors_st)
def test_negative_errors_give_negative_sas(e):
    assume(_varied(e))
    assert M.sas(e, -e) < 0


@settings(max_examples=150, deadline=None)
@given(errors_scores())
def test_aucoc_between_optimal_and_worst(es):
    e, s = es
    a = M.aucoc(e, s)
    assert M.aucoc_optimal(e) <= a + 1e-12
    assert a <= M.aucoc_worst(e) + 1e-12


@settings(max_examples=150, deadline=None)
@given(errors_st, st.floats(-1e6, 1e6, allow_nan=False))
def test_constant_score_gives_sas_zero(e, c):
    assume(_varied(e))
    assert M.sas(e, np.full(e.size, c)) == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(errors_scores(tied=True), st.randoms(use_true_random=False))
def test_shuffled_ties_give_same_sas(es, rnd):
    e, s = es
    assume(_varied(e))
    p = list(range(e.size))
    rnd.shuffle(p)
    assert M.sas(e[p], s[p]) == pytest.approx(M.sas(e, s), rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(M.cutoff_curve(e[p], s[p])[1], M.cutoff_curve(e, s)[1], rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 100), min_size=1, max_size=6))
def test_random_closed_form_equals_average_over_all_permutations(v):
    e = np.array(v, float)
    n = e.size
    mean_aucoc = np.mean([M.aucoc(e, np.array(p, float)) for p in itertools.permutations(range(n))])
    assert M.aucoc_random(e) == pytest.approx(mean_aucoc, rel=1e-12, abs=1e-12)


def test_ties_equal_expected_curve_over_tie_breaks():
    # the tie-averaged curve is the mean of the curves of every tie-breaking order
    e = np.array([5.0, 0.0, 2.0, 7.0, 1.0, 3.0])
    s = np.array([1.0, 0.0, 0.0, 2.0, 0.0, 1.0])  # ReLU-like: three exact zeros
    curves = []
    for p in itertools.permutations(range(6)):
        eps = np.array(p, float) * 1e-9  # break ties in every order
        curves.append(M.cutoff_curve(e, s + eps)[1])
    np.testing.assert_allclose(M.cutoff_curve(e, s)[1], np.mean(curves, axis=0), rtol=1e-12)


def test_mean_sas_of_random_scores_is_about_zero():
    rng = np.random.default_rng(0)
    e = rng.gamma(2.0, 1.0, size=200)
    vals = [M.sas(e, rng.random(200)) for _ in range(500)]
    assert abs(np.mean(vals)) < 0.02


# ------------------------------------------------------------------ undefined / bad input
def test_all_equal_errors_give_nan_with_warning():
    with pytest.warns(RuntimeWarning, match="all 4 errors are equal"):
        assert np.isnan(M.sas(np.full(4, 1.5), np.arange(4.0)))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(M.sas([2.0], [1.0]))


@pytest.mark.parametrize(
    "errors, scores, match",
    [
        ([1.0, np.nan], [1.0, 2.0], r"errors: 1 non-finite .* index 1"),
        ([1.0, 2.0], [np.inf, 2.0], r"scores: 1 non-finite .* index 0"),
        ([1.0, 2.0, 3.0], [1.0, 2.0], r"shape mismatch: errors \(3,\) vs scores \(2,\)"),
        ([[1.0, 2.0]], [[1.0, 2.0]], r"errors: expected shape \(N,\)"),
        ([], [], r"errors: empty"),
    ],
)
def test_bad_input_rejected(errors, scores, match):
    with pytest.raises(ValueError, match=match):
        M.sas(errors, scores)
    with pytest.raises(ValueError, match=match):
        M.sas_bootstrap(errors, scores, n_boot=3)


def test_aucoc_random_rejects_nan():
    with pytest.raises(ValueError, match="errors: 1 non-finite"):
        M.aucoc_random([np.nan, 1.0])


# ------------------------------------------------------------------ bootstrap
def _naive_bootstrap(e, s, n_boot, seed):
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, e.size, size=(n_boot, e.size))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        vals = np.array([M.sas(e[i], s[i]) for i in idx])
    vals = vals[np.isfinite(vals)]
    return tuple(np.percentile(vals, [2.5, 97.5]))


@pytest.mark.parametrize("seed", [0, 7])
def test_bootstrap_matches_naive_resampling(seed):
    rng = np.random.default_rng(3)
    e = np.round(rng.gamma(2.0, 1.0, size=60), 1)  # rounded: ties in errors too
    s = np.round(e + rng.normal(0, 1.0, size=60), 0)  # and in scores
    lo, hi = M.sas_bootstrap(e, s, n_boot=300, seed=seed)
    nlo, nhi = _naive_bootstrap(e, s, 300, seed)
    assert lo == pytest.approx(nlo, abs=1e-10)
    assert hi == pytest.approx(nhi, abs=1e-10)
    assert lo < M.sas(e, s) < hi


def test_bootstrap_deterministic_and_seeded():
    rng = np.random.default_rng(1)
    e = rng.random(100)
    s = e + rng.normal(0, 0.3, 100)
    a = M.sas_bootstrap(e, s, n_boot=100, seed=5)
    assert a == M.sas_bootstrap(e, s, n_boot=100, seed=5)
    assert a != M.sas_bootstrap(e, s, n_boot=100, seed=6)


def test_bootstrap_undefined_cases():
    assert all(np.isnan(M.sas_bootstrap([1.0, 1.0, 1.0], [0.0, 1.0, 2.0], n_boot=20)))
    assert all(np.isnan(M.sas_bootstrap([1.0, 2.0], [0.0, 1.0], n_boot=0)))
    # perfect diagnostic: every defined resample has SAS 1
    lo, hi = M.sas_bootstrap(np.arange(10.0), np.arange(10.0), n_boot=50)
    assert lo == pytest.approx(1.0, abs=1e-9) and hi == pytest.approx(1.0, abs=1e-9)


# -- cluster bootstrap of a mean (coverage intervals) ----------------------------------------------


def test_cluster_mean_ci_equals_a_loop_over_replicates():
    v = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    c = np.array(["a", "a", "b", "c", "c", "d", "e"])
    lo, hi = M.cluster_mean_ci(v, c, n_boot=500, seed=7)
    uniq = ["a", "b", "c", "d", "e"]
    draws = np.random.default_rng(7).integers(0, 5, size=(500, 5))
    means = []
    for row in draws:  # one replicate: the members of every drawn cluster, duplicates kept
        members = np.concatenate([v[c == uniq[k]] for k in row])
        means.append(members.mean())
    assert (lo, hi) == tuple(np.percentile(means, [2.5, 97.5]))


def test_cluster_mean_ci_hand_worked_and_degenerate_cases():
    # two clusters of two: replicate means are 1 (aa), 1/2 (ab, ba) or 0 (bb)
    lo, hi = M.cluster_mean_ci([1, 1, 0, 0], ["a", "a", "b", "b"], n_boot=4000, seed=0)
    assert (lo, hi) == (0.0, 1.0)
    assert M.cluster_mean_ci([0.9] * 6, [1, 1, 2, 3, 3, 3], n_boot=50) == pytest.approx((0.9, 0.9))
    assert all(np.isnan(M.cluster_mean_ci([], [], n_boot=10)))
    assert all(np.isnan(M.cluster_mean_ci([1.0], [0], n_boot=0)))
    with pytest.raises(ValueError, match="equal shapes"):
        M.cluster_mean_ci([1.0, 0.0], [0], n_boot=10)
    with pytest.raises(ValueError, match="non-finite"):
        M.cluster_mean_ci([np.nan], [0], n_boot=10)


def test_cluster_mean_ci_is_wider_when_clusters_are_correlated():
    rng = np.random.default_rng(1)
    per_cluster = rng.random(40) < 0.9  # 40 tracks of 25 agents, each track all covered or all missed
    v = np.repeat(per_cluster, 25).astype(float)
    tracks = np.repeat(np.arange(40), 25)
    lo_c, hi_c = M.cluster_mean_ci(v, tracks, n_boot=400, seed=0)
    lo_i, hi_i = M.cluster_mean_ci(v, np.arange(v.size), n_boot=400, seed=0)
    assert lo_c <= v.mean() <= hi_c and hi_c - lo_c > 3 * (hi_i - lo_i)
