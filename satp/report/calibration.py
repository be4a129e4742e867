"""The raw estimate's calibration: mean estimated error against mean true error (m) per future step.

SAS ranks agents by their estimates and ignores the estimates' scale: a module whose estimate is a third of
the true error scores the same SAS as a calibrated one. This table shows the scale, for the methods whose
estimate is an error in metres (:data:`METRE_METHODS`: the SA module's variants and the fitted floors that
predict the per-step error), on the test split.
"""

from __future__ import annotations

from html import escape
from pathlib import Path

import polars as pl

from satp.contracts.layout import RunLayout
from satp.query import connect
from satp.report.data import DATASET_DISPLAY, dataset_rank, method_rank

#: Diagnostic methods whose per-step estimate ``est`` is an error in metres.
METRE_METHODS = ("sa", "floor_fitted", "floor_gbt")


def step_calibration(run_dir: Path, split: str = "test") -> pl.DataFrame | None:
    """Per (method, variant, dataset, step): mean estimate ``est`` and mean true error ``err`` (m) of the
    diagnosed trajectories' steps, and ``n`` (agent-steps). None without diagnostics of :data:`METRE_METHODS`."""
    diag = RunLayout(run_dir).diagnostics
    if not diag.is_dir() or not any(any(diag.glob(f"{m}__*.parquet")) for m in METRE_METHODS):
        return None
    con = connect(run_dir)
    try:
        marks = ", ".join("?" for _ in METRE_METHODS)
        cur = con.sql(
            f"""
            SELECT d.method, d.variant, d.dataset, d.step, avg(d.est) AS est, avg(p.err) AS err, count(*) AS n
            FROM diagnostics d JOIN predictions p
              ON p.method = d.pred_method AND p.variant = d.pred_variant
             AND p.sample_id = d.sample_id AND p.slot = d.slot AND p.step = d.step
            WHERE d.split = ? AND d.method IN ({marks}) AND d.est IS NOT NULL AND p.err IS NOT NULL
            GROUP BY ALL ORDER BY ALL
            """,
            params=[split, *METRE_METHODS],
        )
        df = pl.from_arrow(cur.to_arrow_table())
    finally:
        con.close()
    return df if df.height else None


def _overall(rows) -> tuple[float, float]:
    """(mean estimate, mean error) over every agent-step of a row's per-step groups (weighted by ``n``)."""
    rows = list(rows)
    n = sum(r["n"] for r in rows)
    return sum(r["est"] * r["n"] for r in rows) / n, sum(r["err"] * r["n"] for r in rows) / n


def overall_calibration(run_dir: Path) -> list[dict]:
    """One dict per (method, variant, dataset): mean estimate and mean error (m) over every test agent-step."""
    df = step_calibration(run_dir)
    if df is None:
        return []
    g = (df.group_by("method", "variant", "dataset")
         .agg(((pl.col("est") * pl.col("n")).sum() / pl.col("n").sum()).alias("est"),
              ((pl.col("err") * pl.col("n")).sum() / pl.col("n").sum()).alias("err")))
    return sorted(g.iter_rows(named=True), key=lambda r: (method_rank(r["method"]), r["variant"],
                                                          dataset_rank(r["dataset"])))


def calibration_html(run_dir: Path) -> str:
    """The calibration table (id ``calibration``): one row per (method, variant, dataset), per step
    'estimate / true error' in m, and the ratio of the mean estimate to the mean error at the last step (FDE)."""
    df = step_calibration(run_dir)
    title = "<h3 id='calibration'>Raw estimate against the true error (m), per future step</h3>"
    if df is None:
        return title + '<p class="note">Not computed in this run (no error estimates in metres).</p>'
    steps = sorted(df["step"].unique().to_list())
    last = steps[-1]
    head = ("<tr><th>method</th><th>dataset</th>" + "".join(f"<th>step {k} ({0.5 * k:.1f} s)</th>" for k in steps)
            + f"<th>estimate / error at step {last}</th><th>all steps: mean estimate / mean error</th></tr>")
    keys = sorted(df.select("method", "variant", "dataset").unique().rows(),
                  key=lambda k: (method_rank(k[0]), k[1], dataset_rank(k[2])))
    body = []
    for m, v, ds in keys:
        g = {r["step"]: r for r in df.filter((pl.col("method") == m) & (pl.col("variant") == v)
                                             & (pl.col("dataset") == ds)).iter_rows(named=True)}
        cells = "".join(f"<td>{g[k]['est']:.2f} / {g[k]['err']:.2f}</td>" if k in g else "<td>-</td>" for k in steps)
        r = g.get(last)
        ratio = "-" if r is None or not r["err"] else f"{r['est'] / r['err']:.2f}x"
        name = m if v == "default" else f"{m} [{v}]"
        est, err = _overall(g.values())
        body.append(f"<tr data-cal='{escape(m)}|{escape(v)}|{escape(ds)}'><th class='rowh'>{escape(name)}</th>"
                    f"<td>{escape(DATASET_DISPLAY.get(ds, ds))}</td>{cells}<td><b>{ratio}</b></td>"
                    f"<td>{est:.2f} / {err:.2f} m ({est / err:.2f}x)</td></tr>")
    cap = ("<p class='cap'>Test split, mean over agent-steps: the method's raw estimate / the true error of the "
           "trajectory it diagnoses, in metres. SAS (Tables I-V) depends only on the order of the estimates, not on "
           "their scale, so it cannot show this: a ratio below 1 means the raw estimate underestimates the error "
           "(and a radius of ê metres would cover far less than it claims). The conformal bounds rescale ê by a "
           "calibrated quantile (section Guarantees and alarms), which is what to use as a distance.</p>")
    return f"{title}<table class='calib'><thead>{head}</thead><tbody>{''.join(body)}</tbody></table>{cap}"
