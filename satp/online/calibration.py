"""A run's calibration, for the online predictor: the joint conformal multiplier Q and the alarm threshold.

Read from what ``satp calibrate`` wrote (:mod:`satp.eval.calibrate`): when
``RUN_DIR/coverage.parquet`` exists, Q is refitted exactly as the stage fits it
(:func:`satp.eval.conformal.fit_bounds`, mode ``joint``, global calibration, the
calib split's rows of the method/variant from ``predictions`` and
``diagnostics``, with the stage's ``eps``): the dataset's own calib rows, or
all calib rows for a dataset without any (``shift = True``: the guarantee
does not hold there). The tube is r(t) = Q * max(est(t), eps) metres and
covers a whole future with probability >= 1 - alpha. The alarm threshold is
the ``threshold`` column of ``RUN_DIR/alarms.parquet`` (agent_group ``all``,
the dataset's row); an agent is flagged when its ``score_fde`` = est(T_f) >= it.
The plain predictor gets the constant-radius tube (method ``constant``: est = 1, r = Q m).
``mondrian=True``: one Q per agent group (:func:`satp.eval.conformal.fit_mondrian`,
the stage's ``mondrian`` calibration), so the tube covers with probability
>= 1 - alpha within each group; a group without calibration rows gets an
infinite radius, the conformal answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from satp.io import read_json


@dataclass
class Calibration:
    """alpha; q (dimensionless; metres for the constant tube); eps (m); shift: the dataset had no calib rows;
    threshold: alarm threshold on score_fde (NaN = none); dataset: whose rows; n_calib: calibration agents."""

    alpha: float
    q: float
    eps: float
    shift: bool
    threshold: float
    dataset: str | None
    n_calib: int
    q_group: dict | None = None  # Mondrian: {agent_group: q}; None = one global q

    def radius(self, est: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
        """(N, T_f) metres from est (N, T_f) metres (:func:`satp.eval.conformal.radius`); with a Mondrian
        calibration each agent's group's q (``groups`` (N,) agent_group labels)."""
        from satp.eval.conformal import radius, radius_mondrian

        if not est.size:
            return np.zeros(est.shape)
        if self.q_group is None:
            return radius(est, np.full(est.shape[1], self.q), self.eps)
        if groups is None:
            raise ValueError("a Mondrian calibration needs the agents' groups")
        q_by = {g: np.full(est.shape[1], q) for g, q in self.q_group.items()}
        return radius_mondrian(est, np.asarray(groups).astype(str), q_by, self.eps, missing="inf")

    def alarm(self, est: np.ndarray) -> np.ndarray:
        """(N,) bool: score_fde = est[:, -1] >= threshold (never with a NaN threshold)."""
        if math.isnan(self.threshold):
            return np.zeros(est.shape[0], dtype=bool)
        return est[:, -1] >= self.threshold


def load_calibration(run_dir: str | Path, method: str, variant: str, dataset: str | None = None,
                     alpha: float = 0.1, mondrian: bool = False) -> Calibration | None:
    """The calibration of (method, variant) for ``dataset`` (None: the first with calib rows); None when uncalibrated.

    ``method`` / ``variant`` are the diagnostics table's names; the plain predictor is
    ``("constant", "predictor")``.
    """
    from satp.eval import conformal as C
    from satp.eval.calibrate import MANIFEST_NAME, load_rows

    run = Path(run_dir)
    if not (run / "coverage.parquet").exists():
        return None
    man = run / MANIFEST_NAME
    params = read_json(man).get("params", {}) if man.exists() else {}
    eps = float(params.get("eps", 1e-3))
    calib = params.get("calib_split", "calib")
    rows = load_rows(run, (calib,)).filter((pl.col("method") == method) & (pl.col("variant") == variant))
    if rows.height == 0:
        return None
    have = sorted(set(rows["dataset"].unique().to_list()))
    ds = dataset if dataset is not None else have[0]
    shift = ds not in have
    if not shift:
        rows = rows.filter(pl.col("dataset") == ds)
    rows = rows.sort(["dataset", "sample_id", "slot", "step"])
    T = int(rows["step"].max())
    err = rows["err"].to_numpy().reshape(-1, T)
    est = rows["est"].to_numpy().reshape(-1, T)
    q = float(C.fit_bounds(err, est, alpha, "joint", eps)[0])
    q_group = None
    if mondrian:
        groups = rows["agent_group"].to_numpy()[::T].astype(str)
        q_group = {str(g): float(v[0]) for g, v in C.fit_mondrian(err, est, groups, alpha, "joint", eps).items()}
    thr = float("nan")
    if (run / "alarms.parquet").exists():
        a = pl.read_parquet(run / "alarms.parquet").filter(
            (pl.col("method") == method) & (pl.col("variant") == variant) & (pl.col("agent_group") == "all")
            & (pl.col("dataset") == ds))
        if a.height and a["threshold"][0] is not None:
            thr = float(a.sort("failure")["threshold"][0])
    return Calibration(float(alpha), q, eps, shift, thr, ds, err.shape[0], q_group)
