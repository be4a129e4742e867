"""Report section "Guarantees and alarms": what ``satp calibrate`` wrote, as figures and tables.

* coverage against alpha for every method (joint mode, global calibration);
* mean radius against realised coverage (lower at the same coverage is better),
  with the constant-radius floors dashed;
* ROC and precision-recall curves of failure detection on the test split
  (recomputed from predictions and diagnostics with the calibrate stage's
  failure label);
* the operating-point table (thresholds chosen on calib, realised on test);
* the coverage table at alpha = 0.1 (global and Mondrian per agent group);
* the slice table of the self-awareness module with its small-sample flags.

Figures are base64 PNGs (self-contained page). Shift sets (``shift`` true) are
marked: their calibration came from other datasets and the guarantee does not
hold under distribution shift.
"""

from __future__ import annotations

import math
import re
import warnings
from html import escape
from pathlib import Path

import numpy as np
import polars as pl
from matplotlib.figure import Figure

from satp.contracts.methods import DEFAULT_VARIANT, SA_DEFAULT
from satp.report.data import DATASET_DISPLAY, GROUP_DISPLAY, by_test_set, dataset_rank, display, method_rank
from satp.report.figures import COLORS, png_b64
from satp.report.page import img, section

ALPHA = 0.1
NOT_RUN = ('<p class="note">Not computed in this run (run <code>satp calibrate RUN</code>, or add a '
           '<code>[calibrate]</code> table to the pipeline config; it needs a calib split).</p>')


def _label(method: str, variant: str) -> str:
    if method == "constant":
        return f"constant radius ({variant})"
    if variant in (DEFAULT_VARIANT, SA_DEFAULT):
        return display(method)
    return f"{display(method, variant)} [{variant}]"


def _order(pairs) -> list[tuple[str, str]]:
    return sorted(set(pairs), key=lambda p: (p[0] == "constant", p[0] != "sa", method_rank(p[0]), p[1]))


def _fmt(x, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return f"{x:.{nd}f}"


def _datasets(df: pl.DataFrame) -> list[tuple[str, bool]]:
    return sorted(df.select("dataset", "shift").unique().rows(), key=lambda r: dataset_rank(r[0]))


def _ds_title(ds: str, shift: bool) -> str:
    return DATASET_DISPLAY.get(ds, ds) + (" (shift set: no guarantee)" if shift else " (in distribution)")


_CYCLE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f",
          "#aec7e8", "#ffbb78", "#98df8a", "#c5b0d5", "#c49c94"]


def _style(method: str, i: int) -> dict:
    if method == "constant":
        return {"ls": "--", "lw": 1.6, "color": "black"}
    if method == "sa":
        return {"ls": "-", "lw": 2.4, "marker": "o", "ms": 4, "color": COLORS["sa"]}
    return {"ls": "-", "lw": 1.4, "marker": "o", "ms": 3, "color": _CYCLE[i % len(_CYCLE)]}


def figure_pairs(df: pl.DataFrame, sa_variant: str | None) -> list[tuple[str, str]]:
    """(method, variant) drawn in the figures: the primary self-awareness variant, every other method's
    variants, and constant-radius conformal around the predictor (the tables have every row)."""
    pairs = set(df.select("method", "variant").unique().rows())
    sa = [v for m, v in pairs if m == "sa"]
    primary = sa_variant if sa_variant in sa else (SA_DEFAULT if SA_DEFAULT in sa
                                                   else (sorted(sa) or [None])[0])
    keep = [(m, v) for m, v in pairs if (m == "sa" and v == primary) or m not in ("sa", "constant")
            or (m == "constant" and v == "predictor")]
    return _order(keep)


def _legend(fig: Figure, ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    labels = [re.sub(r" \((no learning, )?beyond the paper\)", "", lab) for lab in labels]
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=7.5)


def coverage_figure(cov: pl.DataFrame, sa_variant: str | None = None) -> str | None:
    """Realised joint coverage against target 1 - alpha per dataset (global calibration, all agents)."""
    c = cov.filter((pl.col("mode") == "joint") & (pl.col("calibration") == "global") & (pl.col("agent_group") == "all"))
    if c.height == 0:
        return None
    dss = _datasets(c)
    fig = Figure(figsize=(5.6 * len(dss), 5.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(dss)))
    for ax, (ds, shift) in zip(axes, dss):
        d = c.filter(pl.col("dataset") == ds)
        for i, (m, v) in enumerate(figure_pairs(d, sa_variant)):
            g = d.filter((pl.col("method") == m) & (pl.col("variant") == v)).sort("alpha")
            ax.plot(1 - g["alpha"].to_numpy(), g["joint_coverage"].to_numpy(), label=_label(m, v), **_style(m, i))
        t = np.linspace(0.4, 1.0, 2)
        ax.plot(t, t, color="0.3", lw=1, ls=":", label="target 1 - alpha")
        n_cal = int(d["n_calib"].min())
        ax.fill_between(t, t, np.minimum(t + 1.0 / (n_cal + 1), 1.0), color="0.85", zorder=0,
                        label=f"[1-alpha, 1-alpha+1/(n+1)], n = {n_cal}")
        ax.set_xlabel("target coverage 1 - alpha")
        ax.set_ylabel("joint coverage on test (whole 3 s future)")
        ax.set_title(_ds_title(ds, shift), fontsize=10)
        ax.grid(alpha=0.3)
    _legend(fig, axes[0])
    return png_b64(fig)


def radius_figure(cov: pl.DataFrame, sa_variant: str | None = None) -> str | None:
    """Mean radius (m) against realised joint coverage per dataset: the tighter (lower) the better."""
    c = cov.filter((pl.col("mode") == "joint") & (pl.col("calibration") == "global") & (pl.col("agent_group") == "all")
                   & pl.col("mean_radius").is_finite())
    if c.height == 0:
        return None
    dss = _datasets(c)
    fig = Figure(figsize=(5.6 * len(dss), 5.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(dss)))
    for ax, (ds, shift) in zip(axes, dss):
        d = c.filter(pl.col("dataset") == ds)
        for i, (m, v) in enumerate(figure_pairs(d, sa_variant)):
            g = d.filter((pl.col("method") == m) & (pl.col("variant") == v)).sort("alpha")
            ax.plot(g["joint_coverage"].to_numpy(), g["mean_radius"].to_numpy(), label=_label(m, v), **_style(m, i))
        ax.set_xlabel("joint coverage on test")
        ax.set_ylabel("mean radius (m)")
        ax.set_yscale("log")
        ax.set_title(_ds_title(ds, shift), fontsize=10)
        ax.grid(alpha=0.3, which="both")
    _legend(fig, axes[0])
    return png_b64(fig)


def failure_scores(run_dir: Path) -> dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray]] | None:
    """``{(method, variant, test set): (failed, score)}`` of the test agents, with the calibrate stage's label."""
    from satp.eval import calibrate as cal
    from satp.io import read_json

    man = run_dir / cal.MANIFEST_NAME
    if not man.exists():
        return None
    p = read_json(man).get("params", {})
    try:
        rows = cal.load_rows(run_dir, (p.get("test_split", "test"),))
    except (FileNotFoundError, ValueError):
        return None
    out = {}
    for cell in cal._cells(rows.filter(pl.col("method") != cal.CONSTANT)):
        ds = cell["agents"]["test_set"].to_numpy().astype(str)  # per test set, as the tables (by_test_set)
        for d in sorted(set(ds.tolist()), key=dataset_rank):
            sel = ds == d
            out[(cell["method"], cell["variant"], d)] = cal.failure_labels(
                cell, sel, p.get("failure", "fde"), p.get("failure_threshold", 2.0), p.get("step_tau"),
                p.get("top_p", 0.1), p.get("failure_per_group", False))
    return out


def roc_pr_figure(scores: dict, dataset: str, shift: bool, pairs: list[tuple[str, str]] | None = None) -> str | None:
    """ROC (left) and precision-recall (right) of failure detection on one dataset's test agents."""
    from satp.eval.alarms import pr_curve, roc_curve

    keys = [(m, v) for (m, v, d) in scores if d == dataset and (pairs is None or (m, v) in pairs)]
    if not keys:
        return None
    fig = Figure(figsize=(11, 5.4), layout="constrained")
    ax_r, ax_p = fig.subplots(1, 2)
    for i, (m, v) in enumerate(_order(keys)):
        failed, score = scores[(m, v, dataset)]
        if failed.all() or not failed.any():
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            fpr, tpr, _ = roc_curve(score, failed)
            prec, rec, _ = pr_curve(score, failed)
        st = _style(m, i)
        lab = f"{_label(m, v)} (base rate {failed.mean():.2f})"
        ax_r.plot(fpr, tpr, label=lab, color=st["color"], lw=st["lw"])
        ax_p.plot(np.r_[0, rec], np.r_[prec[0], prec], label=lab, color=st["color"], lw=st["lw"])
    ax_r.plot([0, 1], [0, 1], color="0.5", ls=":", lw=1, label="random")
    ax_r.set_xlabel("false-alarm rate (non-failures flagged)")
    ax_r.set_ylabel("failure recall")
    ax_p.set_xlabel("failure recall")
    ax_p.set_ylabel("precision (failures among alarms)")
    for ax, t in ((ax_r, "ROC"), (ax_p, "precision-recall")):
        ax.set_title(f"{_ds_title(dataset, shift)}: {t}", fontsize=10)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    _legend(fig, ax_r)
    return png_b64(fig)


def operating_table(alarms: pl.DataFrame) -> str:
    a = alarms.filter(pl.col("agent_group") == "all")
    if a.height == 0:
        return '<p class="note">No alarm rows.</p>'
    rows = []
    for ds, shift in _datasets(a):
        d = a.filter(pl.col("dataset") == ds)
        for m, v in _order(d.select("method", "variant").rows()):
            r = d.filter((pl.col("method") == m) & (pl.col("variant") == v)).row(0, named=True)
            key = escape(f"{m}|{v}|{ds}")
            rows.append(
                f"<tr data-a='{key}'><th class='rowh'>{escape(_ds_title(ds, shift))}</th>"
                f"<th class='rowh'>{escape(_label(m, v))}</th><td>{r['n']}</td><td>{_fmt(r['base_rate'])}</td>"
                f"<td>{_fmt(r['auroc'])}</td><td>{_fmt(r['aupr'])}</td><td>{_fmt(r['fpr_at_recall'])}</td>"
                f"<td>{_fmt(r['recall_at_budget'])}</td><td>{_fmt(r['threshold'])}</td>"
                f"<td>{_fmt(r['test_recall'])}</td><td>{_fmt(r['test_false_alarm_rate'])}</td>"
                f"<td>{_fmt(r['test_alarm_rate'])}</td></tr>")
    r0 = a.row(0, named=True)
    return ("<table><thead><tr><th>dataset</th><th>method</th><th>n</th><th>failure rate</th><th>AUROC</th>"
            f"<th>AUPR</th><th>FPR at {100 * r0['target_recall']:g}% recall</th>"
            f"<th>recall at {100 * r0['budget']:g}% budget</th><th>threshold (calib)</th><th>test recall</th>"
            "<th>test false-alarm rate</th><th>test alarm rate</th></tr></thead><tbody>" + "".join(rows)
            + "</tbody></table>"
            f"<p class='cap'>Failure: {escape(r0['failure'])}; positive class = failure. AUROC / AUPR / FPR at "
            f"recall / recall at budget are on the test split. The threshold is the highest score whose recall on the "
            f"calibration split reaches {100 * r0['target_recall']:g}%; test recall and false-alarm rate are what it "
            "achieves on the test split. Per-group rows are in <code>alarms.parquet</code>.</p>")


def _ci(row: dict) -> str:
    """The coverage's bootstrap interval over test tracks, '[lo, hi]' ('-' where absent)."""
    lo, hi = row.get("joint_coverage_lo"), row.get("joint_coverage_hi")
    return "-" if lo is None or hi is None else f"[{_fmt(lo)}, {_fmt(hi)}]"


def coverage_table(cov: pl.DataFrame, alpha: float) -> str:
    c = cov.filter((pl.col("mode") == "joint") & (pl.col("agent_group") == "all")
                   & ((pl.col("alpha") - alpha).abs() < 1e-9))
    if c.height == 0:
        return f'<p class="note">No coverage rows at alpha = {alpha:g}.</p>'
    rows = []
    for ds, shift in _datasets(c):
        d = c.filter(pl.col("dataset") == ds)
        for m, v in _order(d.select("method", "variant").rows()):
            g = {r["calibration"]: r for r in d.filter((pl.col("method") == m) & (pl.col("variant") == v))
                 .iter_rows(named=True)}
            cells = "".join(f"<td>{_fmt(g[k]['joint_coverage'])}</td><td>{_ci(g[k])}</td>"
                            f"<td>{_fmt(g[k]['mean_radius'], 2)}</td>"
                            f"<td>{_fmt(g[k]['area'], 1)}</td>" if k in g else "<td>-</td>" * 4 for k in ("global",))
            mo = g.get("mondrian")
            cells += (f"<td>{_fmt(mo['joint_coverage'])}</td><td>{_fmt(mo['mean_finite_radius'], 2)}</td>"
                      f"<td>{100 * mo['inf_fraction']:.1f}%</td>" if mo else "<td>-</td>" * 3)
            n = next(iter(g.values()))
            key = escape(f"{m}|{v}|{ds}")
            rows.append(f"<tr data-c='{key}'><th class='rowh'>{escape(_ds_title(ds, shift))}</th>"
                        f"<th class='rowh'>{escape(_label(m, v))}</th><td>{n['n']}</td><td>{n['n_calib']}</td>"
                        f"{cells}</tr>")
    return ("<table><thead><tr><th rowspan='2'>dataset</th><th rowspan='2'>method</th><th rowspan='2'>n test</th>"
            "<th rowspan='2'>n calib</th><th colspan='4'>global quantile</th><th colspan='3'>Mondrian (per agent "
            "group)</th></tr><tr><th>joint coverage</th><th>95% interval (tracks)</th><th>mean radius (m)</th>"
            "<th>area (m²)</th>"
            "<th>joint coverage</th><th>mean finite radius (m)</th><th>infinite</th></tr></thead><tbody>"
            + "".join(rows) + "</tbody></table>"
            f"<p class='cap'>Joint mode at alpha = {alpha:g} (target {1 - alpha:g}): one quantile of "
            "max_t e(t)/ê(t), so the tube r(t) = Q ê(t) holds the whole 3 s future at once. Area = Σ_t π r(t)², "
            "mean over agents. The 95% interval resamples the test tracks with the calibration fixed (a track's "
            "agents overlap in time and move together): it shows how much a coverage on a few test records moves "
            "by chance, so a coverage outside 1 - alpha ± 0.02 whose interval holds 1 - alpha is not evidence of a "
            "broken guarantee. Mondrian: one quantile per agent group; a group with fewer than 1/alpha - 1 calibration "
            "agents gets an infinite radius (column infinite: share of cells), so its mean radius is over the finite "
            "bounds. Constant radius = conformal without an estimator (ê ≡ 1): a useful estimator gives "
            "a smaller radius at the same coverage. Per-step and Bonferroni modes, every alpha and every group are "
            "in <code>coverage.parquet</code>.</p>")


def slice_table(sl: pl.DataFrame, method: str, variant: str) -> str:
    s = sl.filter((pl.col("method") == method) & (pl.col("variant") == variant))
    if s.height == 0:
        return '<p class="note">No slice rows.</p>'
    kinds = {k: i for i, k in enumerate(("all", "agent_group", "crossing", "violation", "maneuver"))}
    rows = []
    for ds, shift in _datasets(s):
        d = s.filter(pl.col("dataset") == ds).with_columns(
            pl.col("slice_kind").replace_strict(kinds, default=9, return_dtype=pl.Int64).alias("_k")).sort("_k", "slice")
        for r in d.iter_rows(named=True):
            name = GROUP_DISPLAY.get(r["slice"], r["slice"]) if r["slice_kind"] == "agent_group" else r["slice"]
            flag = escape(r["flag"]) if r["flag"] else ""
            cls = " class='na'" if r["flag"] else ""
            key = escape(f"{ds}|{r['slice_kind']}|{r['slice']}")
            rows.append(
                f"<tr data-s='{key}'{cls}>"
                f"<th class='rowh'>{escape(_ds_title(ds, shift))}</th><th class='rowh'>{escape(r['slice_kind'])}</th>"
                f"<th class='rowh'>{escape(name)}</th><td>{r['n_windows']}</td><td>{r['n_tracks']}</td>"
                f"<td>{_fmt(r['ade'], 2)} / {_fmt(r['fde'], 2)}</td>"
                f"<td>{_fmt(r['sas_fde'])}<span class='ci'>[{_fmt(r['sas_fde_lo'])}, {_fmt(r['sas_fde_hi'])}]</span></td>"
                f"<td>{_fmt(r['failure_rate'])}</td><td>{_fmt(r['auroc'])}</td><td>{r['n_calib']}</td>"
                f"<td>{_fmt(r['coverage_global'])} / {_fmt(r['radius_global'], 2)}</td>"
                f"<td>{_fmt(r['coverage_mondrian'])} / {_fmt(r['radius_mondrian'], 2)}</td>"
                f"<td style='text-align:left'>{flag}</td></tr>")
    r0 = s.row(0, named=True)
    return ("<table><thead><tr><th>dataset</th><th>kind</th><th>slice</th><th>windows</th><th>tracks</th>"
            "<th>ADE / FDE (m)</th><th>SAS (FDE) [95% CI over tracks]</th><th>failure rate</th><th>failure AUROC</th>"
            "<th>n calib</th><th>coverage / radius (m), global</th><th>coverage / radius (m), Mondrian</th>"
            "<th>flag</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
            f"<p class='cap'>{escape(_label(method, variant))}, test split. Crossing type and signal violation are "
            "SinD's per-track labels (vehicles only); the maneuver is per window, from the true future heading change "
            "(straight under 30°, left / right turns, U-turn or stationary: net displacement under 2 m or a turn of "
            f"135° or more). Coverage: joint mode at alpha = {r0['alpha']:g} with the global quantile and with a "
            "Mondrian quantile fitted on the slice's own calibration rows. Failure: "
            f"{escape(r0['failure'])}. Grey rows are flagged: fewer than 30 tracks, or fewer than 1/alpha - 1 "
            "calibration rows (the Mondrian quantile is infinite); they say little. Every method's slices are in "
            "<code>slices.parquet</code>.</p>")


def guarantees_section(run_dir: Path, sa_variant: str | None = None) -> str:
    """The "Guarantees and alarms" section of the report (a note when ``satp calibrate`` has not run). The
    coverage table carries the anchor ``coverage`` (the verdict links to it)."""
    paths = {t: run_dir / f"{t}.parquet" for t in ("coverage", "alarms", "slices")}
    if not paths["coverage"].exists():
        return section("Guarantees and alarms", NOT_RUN.replace("<p ", "<p id='coverage' ", 1), "guarantees")
    cov = by_test_set(pl.read_parquet(paths["coverage"]))
    al, sl = (by_test_set(pl.read_parquet(paths[t])) if paths[t].exists() else None for t in ("alarms", "slices"))
    alpha = ALPHA if (cov["alpha"] - ALPHA).abs().min() < 1e-9 else float(cov["alpha"].min())
    out = ["<p class='cap'>Conformal error bounds and failure alarms fitted on the calib split (held out from both "
           "training stages) and evaluated on the test split. Split conformal guarantees coverage of at least "
           "1 - alpha only when calibration and test data are exchangeable: <b>on the shift set (another dataset, "
           "calibrated on this one's calib split) the guarantee does not hold under distribution shift</b>; its "
           "numbers are an empirical check only.</p>",
           "<h3>Coverage against alpha</h3>", img(coverage_figure(cov, sa_variant), "coverage against alpha"),
           "<p class='cap'>Joint mode, global quantile, all agents. Methods on the diagonal (inside the grey band, "
           "the finite-sample range) are calibrated. Figures show the primary self-awareness variant, every other "
           "method and constant-radius conformal around the predictor's trajectories (black, dashed); the tables "
           "have every variant and floor.</p>",
           "<h3>Radius against coverage</h3>", img(radius_figure(cov, sa_variant), "radius against coverage"),
           "<p class='cap'>Each point is one alpha. Lower is tighter at the same coverage; black dashed: "
           "constant-radius conformal around the predictor's trajectories.</p>",
           f"<h3 id='coverage'>Bounds at alpha = {alpha:g}</h3>", coverage_table(cov, alpha)]
    if al is None or sl is None:
        out.append('<p class="note">Failure alarms and scenario slices: not computed in this run.</p>')
        return section("Guarantees and alarms", "".join(out), "guarantees")
    out.append("<h3>Failure detection</h3>")
    scores = failure_scores(run_dir)
    if scores:
        for ds, shift in _datasets(al):
            out.append(img(roc_pr_figure(scores, ds, shift, figure_pairs(al, sa_variant)), f"ROC and PR {ds}"))
        out.append("<p class='cap'>Test split; failure = the label of the operating-point table, each method on "
                   "the trajectories it diagnoses (their base rates differ).</p>")
    out += ["<h3>Operating points</h3>", operating_table(al)]
    sa = sa_variant or (sl.filter(pl.col("method") == "sa")["variant"].unique().sort().to_list() or [None])[0]
    if sa is not None and sl.filter((pl.col("method") == "sa") & (pl.col("variant") == sa)).height:
        out += ["<h3>Scenario slices</h3>", slice_table(sl, "sa", sa)]
    elif sl.height:
        m, v = _order(sl.select("method", "variant").rows())[0]
        out += ["<h3>Scenario slices</h3>", slice_table(sl, m, v)]
    return section("Guarantees and alarms", "".join(out), "guarantees")
