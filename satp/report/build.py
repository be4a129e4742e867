"""``build_report(run_dir, out_dir)``: one self-contained HTML page about a run.

The page (``out_dir/index.html``, inline CSS, figures as base64 PNG, no
network) shows the run's data and configuration, Tables I-VI computed from
``metrics.parquet`` with the paper's values beside them, the cutoff curves
(Fig. 4), SAS per future step and per agent group, a Fig. 5-like qualitative
figure, parameters and time per frame from ``efficiency.parquet``, and the
conformal bounds, failure alarms and scenario slices of ``satp calibrate``
(section "Guarantees and alarms", :mod:`satp.report.guarantees`).
Anything the run did not produce is shown as "not computed in this run".
``out_dir/manifest.json`` records the input hashes.
"""

from __future__ import annotations

import datetime as _dt
from html import escape
from pathlib import Path

import numpy as np
import polars as pl

import satp
from satp.contracts.layout import DataLayout, RunLayout
from satp.contracts.methods import SA_DEFAULT, split_seed
from satp.eval.efficiency import with_paths
from satp.eval.evaluate import read_metrics
from satp.contracts.paths import run_data_dir
from satp.commit import Commit, consistent_read, settle
from satp.io import (
    file_hash, git_commit, make_manifest, read_parquet_metadata, tree_hash, write_json,
)
from satp.report import figures, paper
from satp.report.guarantees import guarantees_section
from satp.report.budget import render_budgets, training_budgets
from satp.report.data import (
    DATASET_DISPLAY, METHOD_ORDER, agent_scores, by_test_set, agent_steps, dataset_rank, display, method_rank, read_optional,
    run_facts,
)
from satp.report.page import img, json_details, kv_table, page, section
from satp.report.calibration import calibration_html
from satp.report.results import headline
from satp.report.verdict import headline_section, verdict_html
from satp.report.predictors import predictor_title, predictors_section
from satp.report.tables import NOT_COMPUTED, TABLES, TITLES, render_paper, render_table
from satp.contracts.window_store import WindowStore

DEFAULT_SA = SA_DEFAULT
N_CASES = 2  # per selection rule: flagged most, flagged least, largest true error


def primary_sa_variant(metrics: pl.DataFrame | None, scores: pl.DataFrame | None) -> str | None:
    """The self-awareness variant shown in Table I and the figures."""
    if metrics is not None:
        v = metrics.filter((pl.col("paper_table") == "I") & (pl.col("method") == "sa"))["variant"].unique().sort()
        if len(v):
            return DEFAULT_SA if DEFAULT_SA in v.to_list() else v[0]
    if scores is not None:
        v = scores.filter(pl.col("method") == "sa")["variant"].unique().sort()
        if len(v):
            return DEFAULT_SA if DEFAULT_SA in v.to_list() else v[0]
    return None


def curve_methods(metrics: pl.DataFrame | None, scores: pl.DataFrame, sa_variant: str | None) -> list[tuple[str, str]]:
    """(method, variant) pairs drawn in the cutoff figures: Table I's rows, the self-awareness module first; of a
    multi-seed method, one seed (the unsuffixed one, else the lowest)."""
    have = set(scores.select("method", "variant").unique().rows())
    if metrics is not None and metrics.filter(pl.col("paper_table") == "I").height:
        pairs = set(metrics.filter(pl.col("paper_table") == "I").select("method", "variant").unique().rows()) & have
    else:
        pairs = {(m, v) for m, v in have if m != "sa" or v == sa_variant}
    first: dict[tuple[str, str], tuple[int, str]] = {}  # one seed per (method, variant without seed): the lowest
    for m, v in pairs:
        base, seed = split_seed(v)
        key = (-1 if seed is None else seed, v)
        if (m, base) not in first or key < first[(m, base)]:
            first[(m, base)] = key
    pairs = {(m, k[1]) for (m, _), k in first.items()}
    return sorted(pairs, key=lambda p: (p[0] != "sa", method_rank(p[0]), p[1]))


# ------------------------------------------------------------------ sections


def _run_section(run_dir: Path, facts: dict, date: str) -> str:
    out = [kv_table([
        ("run directory", run_dir.resolve()),
        ("data directory", facts["data_dir"].resolve() if facts["data_dir"] else "none (run.json has no data_dir)"),
        ("satp version", satp.__version__),
        ("git commit", git_commit()),
        ("report date (UTC)", date),
    ])]
    c = facts["counts"]
    if c is not None:
        rows = "".join(
            f"<tr><th class='rowh'>{escape(DATASET_DISPLAY.get(r['dataset'], r['dataset']))}</th><td>{escape(r['split'])}</td>"
            f"<td>{r['records']}</td><td>{r['samples']}</td><td>{r['agents']}</td><td>{r['targets']}</td></tr>"
            for r in c.iter_rows(named=True)
        )
        out.append("<h3>Data (window samples of 6 s at 2 Hz)</h3><table><thead><tr><th>dataset</th><th>split</th>"
                   "<th>records</th><th>samples</th><th>agents</th><th>target agents</th></tr></thead>"
                   f"<tbody>{rows}</tbody></table>")
    else:
        out.append('<p class="note">No windows folder found: data counts not available.</p>')
    if facts["seeds"]:
        out.append("<h3>Seeds</h3>" + kv_table(sorted(facts["seeds"].items())))
    out.append("<h3>Configuration</h3>")
    out.append(json_details("run.json", facts["run_json"]))
    if facts["windows_meta"]:
        out.append(json_details("windows/meta.json", facts["windows_meta"]))
    for name, cfg in facts["configs"].items():
        out.append(json_details(name, cfg))
    return section("The run", "".join(out), "run")


def _tables_section(metrics: pl.DataFrame | None, budgets: pl.DataFrame | None = None, after_v: str = "") -> str:
    parts = []
    for t in TABLES:
        ours = render_table(metrics, t)
        parts.append(
            f"<h3>{escape(TITLES[t])}</h3><div class='pair'><div><p class='lbl'>This run</p>{ours}</div>"
            f"<div class='paperbox'><p class='lbl'>{paper.LABEL} (SinD / VA test sets)</p>{render_paper(t)}</div></div>"
        )
        if t == "I":
            parts.append(f"<h3>Training budgets of the methods in Table I</h3>{render_budgets(budgets)}")
        if t == "V" and after_v:
            parts.append(after_v)
    cap = ("<p class='cap'>Cells of this run: AUCOC (m) / SAS as in the paper, then the bootstrap 95% CI of SAS, "
           "the mean error of the method's own trajectories and the number of agents. The paper's values were "
           "measured on the real SinD and INTERACTION VA data and are shown for reference only. In a multi-seed "
           "run each seed's variant (<code>-seedN</code>) is its own row here; the Headline section folds them "
           "into one row per method (mean [min-max]).</p>")
    return section("Tables I-VI", cap + "".join(parts), "tables")


def replay_latency(folder: Path) -> dict:
    """The latency of one replay folder over the frames that predicted: the ``predicting_steps`` statistics of
    ``latency.parquet``'s metadata (:func:`satp.online.replay.replay`), with ``frames_all`` (raw frames streamed),
    ``empty`` (frames where nothing was predicted) and ``over`` ('predicting' or, for a file without those
    statistics, 'all': every frame, empty ones included)."""
    lat = pl.read_parquet(folder / "latency.parquet").row(0, named=True)
    pred = read_parquet_metadata(folder / "latency.parquet").get("predicting_steps")
    out = dict(lat, frames_all=int(lat["frames"]), over="all", empty=None)
    if isinstance(pred, dict) and "frames" in pred:
        out.update({k: pred[k] for k in ("p50_ms", "p95_ms", "p99_ms", "max_ms", "agents_mean") if k in pred},
                   frames=int(pred["frames"]), over="predicting", empty=int(lat["frames"]) - int(pred["frames"]))
    return out


def _ms(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.2f}"


def _replay_section(run_dir: Path, copies: dict[str, bytes]) -> str:
    """Online replays (RUN_DIR/replay/<record>/, ``satp replay``): each animation is copied beside the report
    (``replay/<record>.html``, self-contained; put in ``copies``, which the report's commit writes) and linked,
    with its per-frame latency over the frames that predicted (frames with nothing to predict are counted,
    not timed). Each replay folder is read as one state (its own commit: :func:`satp.commit.consistent_read`)."""
    rows = []
    for folder in sorted(p for p in RunLayout(run_dir).replay_root.glob("*") if (p / "latency.parquet").exists()):
        def read(folder=folder):
            page = folder / "replay.html"
            return replay_latency(folder), page.read_bytes() if page.exists() else None

        lat, animation = consistent_read(folder, read)
        link = "-"
        if animation is not None:
            copies[f"replay/{folder.name}.html"] = animation
            link = f"<a href='replay/{escape(folder.name)}.html'>animation</a>"
        empty = "not recorded (all frames timed)" if lat["empty"] is None else str(lat["empty"])
        rows.append(f"<tr data-r='{escape(folder.name)}'><th class='rowh'>{escape(folder.name)}</th>"
                    f"<td>{escape(str(lat['method']))} {escape(str(lat['variant']))}</td><td>{lat['frames_all']}</td>"
                    f"<td>{empty}</td><td>{lat['frames']}</td><td>{lat['agents_mean']:.1f}</td>"
                    f"<td>{_ms(lat['p50_ms'])}</td><td>{_ms(lat['p95_ms'])}</td><td>{_ms(lat['p99_ms'])}</td>"
                    f"<td>{_ms(lat['max_ms'])}</td><td>{escape(str(lat['device']))}, {lat['threads']} threads</td>"
                    f"<td>{link}</td></tr>")
    if not rows:
        return ""
    body = ("<p>A raw record streamed frame by frame through the online API (<code>satp.online</code>; "
            "predicted paths, conformal radii, alarms, then the true future). Latency of every "
            "<code>.step</code> that predicted, in ms, on this run's machine; frames where no agent had enough "
            "history to predict return at once and are counted (column 'empty'), not timed.</p>"
            "<table class='eff'><thead><tr><th>record</th><th>method</th><th>raw frames</th><th>empty</th>"
            "<th>predicting frames</th><th>agents predicted/frame</th><th>p50</th><th>p95</th><th>p99</th>"
            "<th>max</th><th>device</th><th></th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
    return section("Online replay", body, "replay")


def _efficiency_section(eff: pl.DataFrame | None) -> str:
    if eff is None or eff.height == 0:
        body = NOT_COMPUTED
    else:
        eff = with_paths(eff)
        rank = {"predictor": -1, **{m: i for i, m in enumerate(METHOD_ORDER)}}
        eff = eff.with_columns(pl.col("method").replace_strict(rank, default=99, return_dtype=pl.Int64).alias("_r"),
                               (pl.col("path") == "eager").alias("_e"))
        eff = eff.sort("_r", "method", "_e", "device").drop("_r", "_e")
        planned = set(eff.filter(pl.col("path") == "plan")["method"].to_list())
        base = {(r["device"], r["path"]): r["ms_per_frame"]
                for r in eff.filter(pl.col("method") == "predictor").iter_rows(named=True)}
        rows = []
        for r in eff.iter_rows(named=True):
            ref = base.get((r["device"], r["path"]))
            ratio = r["ms_per_frame"] / ref if ref else None
            pp = paper.TABLE_I.get(r["method"])
            key = escape(f"{r['method']}|{r['path']}|{r['device']}")
            name = display(r["method"]) + (" (inference plan)" if r["path"] == "plan" else
                                           " (eager)" if r["method"] in planned else "")
            rows.append(
                f"<tr data-e='{key}'><th class='rowh'>{escape(name)}</th>"
                f"<td><span class='v' data-field='params'>{r['params']:,}</span></td>"
                f"<td><span class='v' data-field='ms_per_frame'>{r['ms_per_frame']:.2f}</span></td>"
                f"<td><span class='v' data-field='ms_p90'>{r['ms_p90']:.2f}</span></td>"
                f"<td>{'-' if ratio is None else f'{ratio:.2f}x'}</td>"
                f"<td>{escape(r['device'])}</td><td><span class='v' data-field='threads'>{r['threads']}</span></td>"
                f"<td><span class='v' data-field='agents_per_frame'>{r['agents_per_frame']:.1f}</span></td>"
                f"<td class='paperv'>{'-' if pp is None else f'{pp[1]:,}'}</td><td class='paperv'>{'-' if pp is None else f'{pp[2]:.2f}'}</td></tr>"
            )
        body = ("<table class='eff'><thead><tr><th rowspan='2'>Method</th><th colspan='7'>This run</th>"
                f"<th colspan='2'>{paper.LABEL} (RTX 2080 SUPER)</th></tr><tr><th>parameters</th><th>ms/frame (median)</th>"
                "<th>ms/frame (p90)</th><th>vs predictor</th><th>device</th><th>threads</th><th>agents/frame</th>"
                "<th>parameters</th><th>ms/frame</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
                "<p class='cap'>One frame = one test sample with all its agents, batch of one, trajectories and "
                "diagnostics. Parameters include the predictor. <em>Inference plan</em>: the frozen predictor "
                "(and the SA module's graph-feature Seq2Seq) through <code>satp.models.fast</code>, the path the "
                "online API runs, the same function to float rounding; <em>eager</em>: the modules themselves, "
                "the only path of the baselines. Each ratio is to the predictor on the same path.</p>")
    return section("Parameters and time per frame", body, "efficiency")


def _select_cases(scores: pl.DataFrame, sa_variant: str) -> pl.DataFrame:
    """Agents to draw: the N_CASES flagged most / least by the module's FDE estimate and the largest true FDE."""
    s = scores.filter((pl.col("method") == "sa") & (pl.col("variant") == sa_variant))
    most = s.sort("score_fde", "fde", descending=True).head(N_CASES).with_columns(pl.lit("flagged most").alias("why"))
    least = s.sort("score_fde", "fde").head(N_CASES).with_columns(pl.lit("flagged least").alias("why"))
    taken = pl.concat([most, least]).select("sample_id", "slot")
    worst = (s.join(taken, on=["sample_id", "slot"], how="anti").sort("fde", descending=True).head(N_CASES)
             .with_columns(pl.lit("largest true error").alias("why")))
    return pl.concat([most, least, worst])


def _qualitative(run_dir: Path, data_dir: Path | None, scores: pl.DataFrame | None, sa_variant: str | None) -> str:
    if scores is None or sa_variant is None or data_dir is None or not (DataLayout(data_dir).windows / "meta.json").exists():
        return '<p class="note">Not computed in this run (needs self-awareness diagnostics, predictions and windows).</p>'
    cases_df = _select_cases(scores, sa_variant)
    steps = agent_steps(run_dir, "sa", sa_variant, cases_df)
    store = WindowStore(DataLayout(data_dir).windows)
    hist_xy, feats, origin = store.array("hist_xy"), store.array("features"), store.array("origin")
    cases = []
    for r in cases_df.iter_rows(named=True):
        st = steps.filter((pl.col("sample_id") == r["sample_id"]) & (pl.col("slot") == r["slot"]))
        s, v = int(r["sample_id"]), int(r["slot"])
        mask = np.asarray(feats[s, 3, :, v]) > 0.5
        hist = (np.asarray(hist_xy[s, :, :, v]).T + np.asarray(origin[s])[None, :])[mask]
        cases.append({
            "title": f"{r['why']}: sample {s}, slot {v} ({r['agent_group'].replace('_', ' ')})\n"
                     f"estimated FDE {r['score_fde']:.2f} m, true FDE {r['fde']:.2f} m",
            "hist": hist,
            "pred": st.select("pred_x", "pred_y").to_numpy(),
            "gt": st.select("gt_x", "gt_y").to_numpy(),
            "est": st["est"].to_numpy(),
        })
    cap = (f"<p class='cap'>Test agents of the self-awareness module [{escape(sa_variant)}]: the {N_CASES} it flags "
           f"most and least (estimated FDE) and the {N_CASES} other agents with the largest true FDE. Slate gray dotted: "
           "history; black: ground truth; red: prediction; yellow: circles of the estimated error at each predicted "
           "step (interpolated between steps). World metres.</p>")
    return img(figures.qualitative_figure(cases), "qualitative cases (Fig. 5)") + cap


def _figures_section(run_dir: Path, facts: dict, metrics, scores, sa_variant) -> str:
    out = ["<h3>Cutoff curves (Fig. 4)</h3>"]
    if scores is None:
        out.append('<p class="note">Not computed in this run (no predictions joined with diagnostics).</p>')
    else:
        methods = curve_methods(metrics, scores, sa_variant)
        for ds in sorted(scores["dataset"].unique().to_list(), key=dataset_rank):
            out.append(img(figures.cutoff_figure(scores, ds, methods), f"cutoff curves {ds}"))
        ref = methods[0] if methods else None
        out.append("<p class='cap'>Test split. Agents are removed in descending order of each method's score; the "
                   "curve is the mean error of those left. Random (the mean error) and optimal (score = true error) "
                   f"are for the trajectories diagnosed by {escape(display(ref[0])) if ref else '-'}; methods that "
                   "diagnose their own trajectories (MU, MC dropout, ensemble) start at their own mean error. One colour "
                   "per method family (floors brown), one line style per variant; a multi-seed method is drawn "
                   "for one seed (its spread is in the headline table).</p>")
    out.append("<h3>SAS per future step</h3>")
    out.append(img(figures.sas_step_figure(metrics), "SAS per step"))
    out.append("<h3>SAS per agent group</h3>")
    out.append(img(figures.sas_group_figure(metrics), "SAS per agent group"))
    out.append("<h3>Qualitative cases (Fig. 5)</h3>")
    out.append(_qualitative(run_dir, facts["data_dir"], scores, sa_variant))
    return section("Figures", "".join(out), "figures")


def _manifest(run_dir: Path) -> dict:
    inputs = {}
    for name in ("metrics.parquet", "efficiency.parquet", "run.json", "coverage.parquet", "alarms.parquet",
                 "slices.parquet"):
        if (run_dir / name).exists():
            inputs[name] = file_hash(run_dir / name)
    for name in ("predictions", "diagnostics"):
        if (run_dir / name).is_dir():
            inputs[name] = tree_hash(run_dir / name)
    return make_manifest("report", inputs, {"n_cases": N_CASES})


def build_report(run_dir: str | Path, out_dir: str | Path, title: str | None = None) -> Path:
    """Write ``out_dir/index.html`` (self-contained) and ``out_dir/manifest.json``; return the HTML path.

    ``run_dir``: a RUN_DIR (``run.json``, ``predictions/``, ``diagnostics/``,
    ``metrics.parquet``, ``efficiency.parquet``) or a pipeline out directory
    with ``run/`` inside. ``title``: the page's title and heading (default: the run's kind;
    ``satp assess`` names the data and the trained run).
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    if (run_dir / "run").is_dir() and not (run_dir / "run.json").exists():
        run_dir = run_dir / "run"
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no such run directory")
    data = run_data_dir(run_dir, required=False)
    settle(run_dir)  # one state of each folder: a commit a killed writer left half done is finished first
    if data is not None:
        settle(data)
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    facts = run_facts(run_dir)
    copies: dict[str, bytes] = {}  # replay/<record>.html beside the page (_replay_section)
    metrics = by_test_set(read_metrics(RunLayout(run_dir).metrics))
    eff = read_optional(RunLayout(run_dir).efficiency)
    scores = agent_scores(run_dir)
    sa_variant = primary_sa_variant(metrics, scores)
    budgets = training_budgets(run_dir)
    head = headline(run_dir, metrics, budgets)
    body = (verdict_html(head) + headline_section(head)
            + _run_section(run_dir, facts, date) + _tables_section(metrics, budgets, calibration_html(run_dir))
            + _efficiency_section(eff)
            + _figures_section(run_dir, facts, metrics, scores, sa_variant) + guarantees_section(run_dir, sa_variant)
            + _replay_section(run_dir, copies) + predictors_section(run_dir))
    meta = (f"Run <code>{escape(str(run_dir))}</code> · satp {escape(satp.__version__)} · commit "
            f"{escape(git_commit()[:12])} · {date} UTC · self-contained, opens from disk")
    html = page(title or predictor_title(run_dir) or "Self-aware trajectory prediction: run report", meta, body)
    out = out_dir / "index.html"
    with Commit(out_dir, "report", hint="satp report {folder}") as c:  # the page, its copies, its manifest at one point
        for rel, data in copies.items():
            c.path(rel).write_bytes(data)
        c.path("index.html").write_text(html, encoding="utf-8")
        write_json(c.path("manifest.json"), _manifest(run_dir))
        c.commit()
    return out
