"""Tests of satp.eval.alarms in the style of fd-shifts' metric tests, plus a scikit-learn cross-check."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from satp.eval import alarms as A

FAILED = np.array([0, 0, 1, 0, 1, 1, 0, 0, 1, 0], dtype=bool)  # base rate 0.4


# ------------------------------------------------------------------ fd-shifts-style properties


def test_perfect_score():
    score = np.where(FAILED, 1.0, 0.0) + np.linspace(0, 0.1, FAILED.size)
    assert A.auroc(score, FAILED) == 1.0
    assert A.aupr(score, FAILED) == 1.0
    assert A.fpr_at_recall(score, FAILED, 0.95) == 0.0
    assert A.fpr_at_recall(score, FAILED, 1.0) == 0.0


def test_inverted_score():
    score = np.where(FAILED, 0.0, 1.0)
    assert A.auroc(score, FAILED) == 0.0
    assert A.fpr_at_recall(score, FAILED, 0.95) == 1.0
    # all non-failures rank first: precision at the failures' threshold is 4/10
    assert A.aupr(score, FAILED) == pytest.approx(0.4)


def test_constant_score():
    score = np.full(FAILED.size, 0.3)
    assert A.auroc(score, FAILED) == 0.5
    assert A.aupr(score, FAILED) == pytest.approx(FAILED.mean())
    assert A.fpr_at_recall(score, FAILED) == 1.0
    assert A.recall_at_budget(score, FAILED, 0.5) == 0.0  # the one tie group (all 10) exceeds 5 alarms
    assert A.recall_at_budget(score, FAILED, 1.0) == 1.0


@pytest.mark.parametrize("failed", [np.zeros(6, dtype=bool), np.ones(6, dtype=bool), np.zeros(0, dtype=bool)])
def test_one_class_gives_nan_and_one_warning(failed):
    score = np.arange(failed.size, dtype=float)
    for fn in (A.auroc, A.aupr, A.fpr_at_recall):
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            assert math.isnan(fn(score, failed))
        assert len(w) == 1 and issubclass(w[0].category, RuntimeWarning)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m = A.failure_metrics(score, failed)
    assert len(w) == 1
    assert math.isnan(m["auroc"]) and math.isnan(m["aupr"]) and math.isnan(m["fpr_at_recall"])


def test_no_failures_recall_nan_all_failures_recall_defined():
    score = np.arange(10.0)
    with pytest.warns(RuntimeWarning):
        assert math.isnan(A.recall_at_budget(score, np.zeros(10, dtype=bool), 0.2))
    with pytest.warns(RuntimeWarning):
        assert math.isnan(A.threshold_for_recall(score, np.zeros(10, dtype=bool), 0.9))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # defined: no warning
        assert A.recall_at_budget(score, np.ones(10, dtype=bool), 0.2) == pytest.approx(0.2)


def test_order_invariance_with_ties():
    rng = np.random.default_rng(3)
    score = rng.integers(0, 4, 50).astype(float)
    failed = rng.random(50) < 0.3
    p = rng.permutation(50)
    for fn in (A.auroc, A.aupr, A.fpr_at_recall, A.recall_at_budget):
        assert fn(score, failed) == fn(score[p], failed[p])


# ------------------------------------------------------------------ hand-worked 6-agent case
# score  = [0.9, 0.8, 0.8, 0.5, 0.3, 0.1]
# failed = [  1,   1,   0,   0,   1,   0]     P = 3 failures, N = 3 non-failures
#
# AUROC (Mann-Whitney, ties 1/2): failure 0.9 beats 0.8, 0.5, 0.1 -> 3; failure 0.8 ties 0.8 (1/2) and
#   beats 0.5, 0.1 -> 2.5; failure 0.3 beats 0.1 -> 1.  AUROC = 6.5 / 9 = 13/18.
# Thresholds (flag score >= thr), cumulative (tp, fp):
#   0.9: (1, 0) P=1    R=1/3     0.8: (2, 1) P=2/3  R=2/3     0.5: (2, 2) P=1/2 R=2/3
#   0.3: (3, 2) P=3/5  R=1       0.1: (3, 3) P=1/2  R=1
# AP = sum dR * P = 1/3 * 1 + 1/3 * 2/3 + 0 + 1/3 * 3/5 + 0 = 34/45.
# FPR at recall 0.95: need tp >= ceil(2.85) = 3 -> threshold 0.3, fp = 2 -> 2/3.
# FPR at recall 0.5: need tp >= ceil(1.5) = 2 -> threshold 0.8, fp = 1 -> 1/3.
# Recall at budget (alarm counts 1, 3, 4, 5, 6 at the thresholds above):
#   0.05 -> floor(0.3) = 0 alarms -> recall 0;  1/3 -> 2 alarms -> only 0.9 fits (the 0.8 tie is 2 more) -> 1/3;
#   0.5 -> 3 alarms -> threshold 0.8 -> 2/3.
# threshold_for_recall(2/3): k = ceil(2) = 2nd largest failure score = 0.8; applied to the same data it flags
#   3 agents (2 failures, 1 non-failure): recall 2/3, false-alarm rate 1/3, alarm rate 1/2, precision 2/3.
S6 = np.array([0.9, 0.8, 0.8, 0.5, 0.3, 0.1])
F6 = np.array([1, 1, 0, 0, 1, 0], dtype=bool)


def test_hand_worked_6():
    assert A.auroc(S6, F6) == pytest.approx(13 / 18, abs=1e-15)
    assert A.aupr(S6, F6) == pytest.approx(34 / 45, abs=1e-15)
    assert A.fpr_at_recall(S6, F6, 0.95) == pytest.approx(2 / 3)
    assert A.fpr_at_recall(S6, F6, 0.5) == pytest.approx(1 / 3)
    assert A.recall_at_budget(S6, F6, 0.05) == 0.0
    assert A.recall_at_budget(S6, F6, 1 / 3) == pytest.approx(1 / 3)
    assert A.recall_at_budget(S6, F6, 0.5) == pytest.approx(2 / 3)
    thr = A.threshold_for_recall(S6, F6, 2 / 3)
    assert thr == 0.8
    op = A.apply_threshold(S6, F6, thr)
    assert (op["n"], op["n_failed"], op["n_alarms"]) == (6, 3, 3)
    assert op["recall"] == pytest.approx(2 / 3)
    assert op["false_alarm_rate"] == pytest.approx(1 / 3)
    assert op["alarm_rate"] == 0.5 and op["precision"] == pytest.approx(2 / 3)
    assert A.threshold_for_recall(S6, F6, 1.0) == 0.3
    m = A.failure_metrics(S6, F6, recall=0.95, budget=0.5)
    assert m == pytest.approx(
        {
            "n": 6,
            "n_failed": 3,
            "base_rate": 0.5,
            "auroc": 13 / 18,
            "aupr": 34 / 45,
            "fpr_at_recall": 2 / 3,
            "recall_at_budget": 2 / 3,
        }
    )
    fpr, tpr, thr_roc = A.roc_curve(S6, F6)
    np.testing.assert_allclose(fpr, [0, 0, 1 / 3, 2 / 3, 2 / 3, 1])
    np.testing.assert_allclose(tpr, [0, 1 / 3, 2 / 3, 2 / 3, 1, 1])
    np.testing.assert_array_equal(thr_roc, [np.inf, 0.9, 0.8, 0.5, 0.3, 0.1])
    prec, rec, _ = A.pr_curve(S6, F6)
    np.testing.assert_allclose(prec, [1, 2 / 3, 1 / 2, 3 / 5, 1 / 2])
    np.testing.assert_allclose(rec, [1 / 3, 2 / 3, 2 / 3, 1, 1])


def test_threshold_transfers_to_test_split():
    rng = np.random.default_rng(5)
    n = 4000
    err = rng.lognormal(0, 0.6, n)
    score = err * rng.lognormal(0, 0.3, n)
    failed = A.label_fde(err, 2.0)
    cal, test = slice(0, n // 2), slice(n // 2, None)
    thr = A.threshold_for_recall(score[cal], failed[cal], 0.95)
    op_cal = A.apply_threshold(score[cal], failed[cal], thr)
    assert op_cal["recall"] >= 0.95
    op = A.apply_threshold(score[test], failed[test], thr)
    assert abs(op["recall"] - 0.95) < 0.05 and 0 < op["false_alarm_rate"] < 1
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        op = A.apply_threshold(score, np.zeros(n, dtype=bool), float("nan"))
    assert len(w) == 1 and op["n_alarms"] == 0 and math.isnan(op["recall"]) and math.isnan(op["precision"])
    assert op["false_alarm_rate"] == 0.0


# ------------------------------------------------------------------ labels


def test_label_fde():
    np.testing.assert_array_equal(A.label_fde([1.0, 2.0, 2.5]), [False, False, True])  # strict: 2.0 is no miss
    np.testing.assert_array_equal(A.label_fde([1.0, 1.0], thr=[0.5, 2.0]), [True, False])  # per-agent thresholds
    with pytest.raises(ValueError, match="thr"):
        A.label_fde([1.0, 1.0], thr=[0.5, 2.0, 1.0])


def test_label_step():
    err = np.array([[0.5, 1.0, 3.0], [0.5, 0.5, 0.5], [2.0, np.nan, np.nan]])
    mask = np.isfinite(err)
    tau = np.array([1.0, 1.0, 2.0])
    np.testing.assert_array_equal(A.label_step(err, tau, mask), [True, False, True])
    np.testing.assert_array_equal(A.label_step(err, tau, mask, reduce="none"), [[0, 0, 1], [0, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match="non-finite"):
        A.label_step(err, tau)


def test_label_top():
    err = np.array([5.0, 1.0, 4.0, 2.0, 3.0, 0.0, 9.0, 8.0, 7.0, 6.0])
    # p = 0.2: k = 2 -> errors >= 8
    np.testing.assert_array_equal(np.flatnonzero(A.label_top(err, 0.2)), [6, 7])
    # ties at the boundary are all failures: k = 1 but two agents share the top error
    np.testing.assert_array_equal(A.label_top([3.0, 3.0, 1.0], 0.3), [True, True, False])
    # per group: a = first five (top 40 % = 2 -> 5, 4), b = last five (top 2 -> 9, 8)
    g = np.array(["a"] * 5 + ["b"] * 5)
    np.testing.assert_array_equal(np.flatnonzero(A.label_top(err, 0.4, groups=g)), [0, 2, 6, 7])
    assert A.label_top(err, 1.0).all()
    with pytest.raises(ValueError, match="p"):
        A.label_top(err, 0.0)


@pytest.mark.parametrize(
    "score, failed, match",
    [
        ([0.1, np.nan], [0, 1], "non-finite"),
        ([0.1, 0.2], [0, 2], "0/1"),
        ([0.1, 0.2], [0, 1, 1], "shape"),
        ([[0.1, 0.2]], [[0, 1]], r"shape \(N,\)"),
    ],
)
def test_bad_inputs(score, failed, match):
    with pytest.raises(ValueError, match=match):
        A.auroc(score, failed)


def test_bad_fractions():
    with pytest.raises(ValueError, match="recall"):
        A.fpr_at_recall(S6, F6, 0.0)
    with pytest.raises(ValueError, match="budget"):
        A.recall_at_budget(S6, F6, 1.5)


# ------------------------------------------------------------------ scikit-learn cross-check


@pytest.mark.parametrize("seed", range(8))
def test_matches_sklearn_with_ties(seed):
    skm = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(seed)
    n = int(rng.integers(20, 300))
    score = np.round(rng.normal(size=n), 1)  # many ties
    failed = rng.random(n) < rng.uniform(0.05, 0.6)
    failed[:2] = [True, False]
    score = score + 0.5 * failed * (seed % 2)  # informative for odd seeds
    assert A.auroc(score, failed) == pytest.approx(skm.roc_auc_score(failed, score), abs=1e-12)
    assert A.aupr(score, failed) == pytest.approx(skm.average_precision_score(failed, score), abs=1e-12)
    fpr, tpr, thr = skm.roc_curve(failed, score, drop_intermediate=False)
    for r in (0.5, 0.8, 0.95, 1.0):
        assert A.fpr_at_recall(score, failed, r) == pytest.approx(fpr[np.argmax(tpr >= r)], abs=1e-12)
    ofpr, otpr, othr = A.roc_curve(score, failed)
    np.testing.assert_allclose(ofpr, fpr, atol=1e-12)
    np.testing.assert_allclose(otpr, tpr, atol=1e-12)
    np.testing.assert_array_equal(othr[1:], thr[1:])
