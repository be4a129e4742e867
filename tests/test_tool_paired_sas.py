"""tools/paired_sas.py: the paired bootstrap of a SAS difference (same resample for both methods)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from satp.eval.metrics import sas

TOOL = Path(__file__).resolve().parents[1] / "tools" / "paired_sas.py"


def _tool():
    spec = importlib.util.spec_from_file_location("paired_sas", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_identical_scores_differ_by_exactly_zero():
    e = np.random.default_rng(0).gamma(2.0, 1.0, 300)
    s = e + np.random.default_rng(1).normal(0, 1, 300)
    r = _tool().paired(e, s, s, n_boot=50, seed=0)
    assert (r["diff"], r["lo"], r["hi"], r["a_above"]) == (0.0, 0.0, 0.0, 0.0)
    assert r["a"] == r["b"] == sas(e, s)


def test_the_oracle_is_above_a_noisy_score_in_every_resample():
    e = np.random.default_rng(0).gamma(2.0, 1.0, 300)
    noisy = e + np.random.default_rng(1).normal(0, 2, 300)
    r = _tool().paired(e, e, noisy, n_boot=50, seed=0)
    assert r["a"] == 1.0 and r["diff"] == 1.0 - sas(e, noisy)
    assert 0 < r["lo"] <= r["diff"] <= r["hi"] and r["a_above"] == 1.0
