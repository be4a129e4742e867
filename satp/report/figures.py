"""The report's figures (matplotlib, Agg, no pyplot state), each returned as base64 PNG.

* :func:`cutoff_figure` - the paper's Fig. 4 per dataset: cutoff curves (mean
  remaining error in m against the removed fraction) for ADE and FDE, with the
  random and optimal curves and every method's;
* :func:`sas_step_figure` - SAS per future step (Table V rows);
* :func:`sas_group_figure` - SAS per agent group (Table VI rows);
* :func:`qualitative_figure` - the paper's Fig. 5: history (slate gray,
  dotted), ground truth (black), prediction (red), and the yellow region
  formed by circles of the estimated error (m) around each predicted point.
"""

from __future__ import annotations

import base64
import io
import re

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from PIL import Image  # noqa: E402
from PIL.PngImagePlugin import PngInfo  # noqa: E402

from satp.contracts.methods import split_seed  # noqa: E402
from satp.eval.metrics import cutoff_curve  # noqa: E402
from satp.report import paper  # noqa: E402
from satp.report.data import DATASET_DISPLAY, GROUP_DISPLAY, display, split_rank  # noqa: E402

#: Points drawn per curve at most (curves of millions of agents are subsampled evenly).
MAX_POINTS = 1500
YELLOW = "#ffe98a"  # opaque, so overlapping circles read as one region
COLORS = {"sa": "#d62728", "mu_nmap": "#9467bd", "mu_entropy": "#8c564b", "mc_dropout": "#1f77b4",
          "ensemble": "#2ca02c", "ae": "#ff7f0e", "joint": "#e377c2"}
#: Fig. 4: one colour per method family; the variants (and members) of a family differ by line style.
FAMILY_COLORS = {"sa": "#d62728", "joint": "#e377c2", "mu": "#9467bd", "mc_dropout": "#1f77b4",
                 "ensemble": "#2ca02c", "ae": "#ff7f0e", "floor": "#8c564b"}
#: Colours of families not listed above, in order of first appearance.
EXTRA_COLORS = ("#17becf", "#bcbd22", "#7f7f7f", "#1a55a0", "#a05a2c", "#006d5b")
LINE_STYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (8, 2)), (0, (1, 1)), (0, (3, 1, 3, 3)),
               (0, (6, 1, 1, 1)), (0, (2, 3)))


def family(method: str, variant: str) -> str:
    """The method family of a Fig. 4 series: ``floor`` (every ``floor_*``), ``mu`` (MU's NMaP and entropy),
    ``joint`` (the single-stage SA variant), else the method itself (``sa``, ``mc_dropout``, ...)."""
    if method.startswith("floor_"):
        return "floor"
    if method.startswith("mu_"):
        return "mu"
    if method == "joint" or (method == "sa" and split_seed(variant)[0].endswith("-joint")):  # a seed's too
        return "joint"
    return method


def series_styles(methods: list[tuple[str, str]]) -> dict[tuple[str, str], dict]:
    """(method, variant) -> matplotlib kwargs (color, ls, lw): the family's colour, the i-th line style for the
    i-th series of that family (in the order given). Distinct families never share a colour, and no two series
    share a (colour, line style) pair while a family has at most ``len(LINE_STYLES)`` series."""
    out, seen, extra = {}, {}, iter(EXTRA_COLORS * 4)
    colors = dict(FAMILY_COLORS)
    for m, v in methods:
        fam = family(m, v)
        if fam not in colors:
            colors[fam] = next(extra)
        i = seen.get(fam, 0)
        seen[fam] = i + 1
        out[(m, v)] = {"color": colors[fam], "ls": LINE_STYLES[i % len(LINE_STYLES)],
                       "lw": 2.2 if fam == "sa" and i == 0 else 1.5}
    return out


def png_b64(fig: Figure, dpi: int = 110) -> str:
    """Render ``fig`` to PNG at ``dpi`` and return it base64-encoded (ASCII), with one draw.

    ``savefig`` draws a figure that has a layout engine (ours are constrained) twice: once with
    rendering disabled, to run the layout, then again to render, running the layout again. Here the
    layout runs once, at ``dpi`` on the canvas that renders (so its text measures are the drawing's),
    and the figure is drawn without the engine to raw RGBA, which PIL encodes: as RGB when every pixel
    is opaque (our white figures), else RGBA; zlib level 3. The pixels are savefig's (checked on every
    figure of a smoke run, the GL benchmark and the report tests' fake runs;
    tests/report/test_png_render.py), the PNG about 8 % smaller. ``fig`` keeps the layout (axes
    positions) and gets its engine and dpi back.
    """
    engine, dpi0 = fig.get_layout_engine(), fig.dpi
    canvas = FigureCanvasAgg(fig)  # the renderer the layout measures text with is the one that draws it
    raw = io.BytesIO()
    try:
        fig.set_dpi(dpi)
        if engine is not None:
            engine.execute(fig)
            with matplotlib.rc_context({"figure.autolayout": False, "figure.constrained_layout.use": False}):
                fig.set_layout_engine(None)  # None, not "none": a placeholder engine would still cost a draw
        fig.savefig(raw, format="raw", dpi=dpi)
        r = canvas.get_renderer()
        size = (int(r.width), int(r.height))
    finally:
        if engine is not None:
            fig.set_layout_engine(engine)
        fig.set_dpi(dpi0)
    img = Image.frombuffer("RGBA", size, raw.getvalue(), "raw", "RGBA", 0, 1)
    if np.frombuffer(raw.getbuffer(), np.uint8)[3::4].min() == 255:
        img = img.convert("RGB")
    info = PngInfo()
    info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")  # as savefig
    buf = io.BytesIO()
    img.save(buf, format="png", dpi=(dpi, dpi), pnginfo=info, compress_level=3)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _thin(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if x.size <= MAX_POINTS:
        return x, y
    i = np.unique(np.linspace(0, x.size - 1, MAX_POINTS).round().astype(np.int64))
    return x[i], y[i]


def _label(method: str, variant: str) -> str:
    return display(method, variant) + ("" if variant == "default" else f" [{variant}]")


def cutoff_figure(scores: pl.DataFrame, dataset: str, methods: list[tuple[str, str]]) -> str | None:
    """Fig. 4 for one dataset as base64 PNG (:func:`cutoff_fig`); None when no method has agents there."""
    fig = cutoff_fig(scores, dataset, methods)
    return None if fig is None else png_b64(fig)


def cutoff_fig(scores: pl.DataFrame, dataset: str, methods: list[tuple[str, str]]) -> Figure | None:
    """Fig. 4 for one dataset: ADE and FDE panels, the legend below them (outside the axes).

    ``scores``: :func:`satp.report.data.agent_scores` rows. Random (the mean
    error, exactly) and optimal are drawn for the trajectories the first
    listed method diagnoses (the predictor's, for the self-awareness module);
    methods that diagnose their own trajectories start at their own mean error.
    Colours and line styles: :func:`series_styles`.
    """
    d = scores.filter(pl.col("dataset") == dataset)
    present = [(m, v) for m, v in methods if d.filter((pl.col("method") == m) & (pl.col("variant") == v)).height]
    if not present:
        return None
    styles = series_styles(present)
    fig = Figure(figsize=(11, 4.6 + 0.2 * ((len(present) + 2 + 2) // 3)), layout="constrained")
    axes = fig.subplots(1, 2)
    ref = d.filter((pl.col("method") == present[0][0]) & (pl.col("variant") == present[0][1]))
    for ax, kind in zip(axes, ("ade", "fde")):
        e = ref[kind].to_numpy()
        fr, opt = cutoff_curve(e, e)
        ax.plot(*_thin(fr, opt), color="0.35", ls="--", lw=1.2, label="optimal", alpha=0.7)
        ax.axhline(float(e.mean()), color="0.55", ls=":", lw=1.2, label="random")
        for m, v in present:
            g = d.filter((pl.col("method") == m) & (pl.col("variant") == v))
            fr, c = cutoff_curve(g[kind].to_numpy(), g[f"score_{kind}"].to_numpy())
            lab = re.sub(r" \((no learning, )?beyond the paper\)", "", _label(m, v))
            ax.plot(*_thin(fr, c), label=lab, **styles[(m, v)])
        ax.set_xlabel("fraction of agents removed (highest score first)")
        ax.set_ylabel(f"mean {kind.upper()} of the remaining agents (m)")
        ax.set_title(f"{DATASET_DISPLAY.get(dataset, dataset)} - {kind.upper()} (n = {ref.height})")
        ax.set_xlim(0, 1)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=7.5)
    return fig


def sas_step_figure(metrics: pl.DataFrame | None) -> str | None:
    """SAS (with 95 % CI) against the future horizon (s) for each dataset, Table V rows."""
    if metrics is None:
        return None
    df = metrics.filter((pl.col("paper_table") == "V") & pl.col("error_kind").str.starts_with("step"))
    if df.height == 0:
        return None
    df = df.with_columns(pl.col("error_kind").str.slice(4).cast(pl.Int64).alias("k")).sort("k")
    fig = Figure(figsize=(7.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for (m, v, ds, sp), g in sorted(df.group_by("method", "variant", "dataset", "split"), key=lambda t: (t[0][0], t[0][2], split_rank(t[0][3]))):
        t = g["k"].to_numpy() * 0.5
        y = g["sas"].to_numpy().astype(float)
        lo, hi = g["sas_lo"].to_numpy().astype(float), g["sas_hi"].to_numpy().astype(float)
        lab = f"{DATASET_DISPLAY.get(ds, ds)}{'' if sp == 'test' else f' ({sp})'} - {_label(m, v)}"
        ax.errorbar(t, y, yerr=[np.abs(y - lo), np.abs(hi - y)], marker="o", capsize=3, label=lab)
    for d, style in (("SinD", "s"), ("VA", "^")):
        ax.plot([0.5 * k for k in paper.TABLE_V], [paper.TABLE_V[k][d][3] for k in paper.TABLE_V], ls="--",
                marker=style, color="0.6", lw=1, label=f"paper, on its data ({d})")
    ax.set_xlabel("future horizon (s)")
    ax.set_ylabel("SAS (per-step error vs estimate)")
    ax.set_title("SAS per future step (Table V)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return png_b64(fig)


def sas_group_figure(metrics: pl.DataFrame | None) -> str | None:
    """Grouped bars of SAS (with 95 % CI) per agent group, for ADE and FDE per dataset (Table VI)."""
    if metrics is None:
        return None
    df = metrics.filter((pl.col("paper_table") == "VI") & (pl.col("agent_group") != "all") & pl.col("error_kind").is_in(["ade", "fde"]))
    if df.height == 0:
        return None
    groups = [g for g in GROUP_DISPLAY if g in set(df["agent_group"])]
    series = sorted(df.select("dataset", "split", "error_kind").unique().rows(), key=lambda r: (r[0] != "sind", r[0], split_rank(r[1]), r[2]))
    fig = Figure(figsize=(9, 4.2), layout="constrained")
    ax = fig.subplots()
    w = 0.8 / len(series)
    x = np.arange(len(groups))
    for i, (ds, sp, kind) in enumerate(series):
        s = df.filter((pl.col("dataset") == ds) & (pl.col("split") == sp) & (pl.col("error_kind") == kind))
        by = {r["agent_group"]: r for r in s.iter_rows(named=True)}
        y = np.array([by[g]["sas"] if g in by and by[g]["sas"] is not None else np.nan for g in groups], dtype=float)
        lo = np.array([by[g]["sas_lo"] if g in by and by[g]["sas_lo"] is not None else np.nan for g in groups], dtype=float)
        hi = np.array([by[g]["sas_hi"] if g in by and by[g]["sas_hi"] is not None else np.nan for g in groups], dtype=float)
        err = np.nan_to_num(np.vstack([np.abs(y - lo), np.abs(hi - y)]))
        lab = f"{DATASET_DISPLAY.get(ds, ds)}{'' if sp == 'test' else f' ({sp})'} {kind.upper()}"
        ax.bar(x + (i - (len(series) - 1) / 2) * w, np.nan_to_num(y), w * 0.95, yerr=err, capsize=3, label=lab)
    ax.set_xticks(x, [GROUP_DISPLAY[g] for g in groups])
    ax.set_ylabel("SAS")
    ax.set_title("SAS per agent group (Table VI)")
    ax.axhline(0, color="k", lw=0.8)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    return png_b64(fig)


def _tube(px: np.ndarray, py: np.ndarray, r: np.ndarray, per_seg: int = 8) -> list[Circle]:
    """Circles of radius r (m) around each point, interpolated between points, (T,) inputs."""
    t = np.linspace(0, px.size - 1, (px.size - 1) * per_seg + 1)
    xi, yi, ri = (np.interp(t, np.arange(px.size), a) for a in (px, py, r))
    return [Circle((a, b), max(c, 0.0)) for a, b, c in zip(xi, yi, ri)]


def qualitative_figure(cases: list[dict]) -> str | None:
    """Fig. 5: one panel per case.

    Each case: ``title``; ``hist`` (T_h', 2) observed history (world m);
    ``pred``, ``gt`` (T_f, 2) world m; ``est`` (T_f,) estimated error (m).
    The last history point is joined to the first predicted and true points.
    """
    if not cases:
        return None
    ncol = 3
    nrow = (len(cases) + ncol - 1) // ncol
    fig = Figure(figsize=(4.3 * ncol, 4.1 * nrow + 0.5), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrow, ncol)).ravel()
    for ax, c in zip(axes, cases):
        h, p, g, est = c["hist"], c["pred"], c["gt"], c["est"]
        last = h[-1:] if len(h) else p[:1]
        pp, gg = np.vstack([last, p]), np.vstack([last, g])
        rr = np.r_[0.0, est]
        ax.add_collection(PatchCollection(_tube(pp[:, 0], pp[:, 1], rr), facecolor=YELLOW, edgecolor="none", zorder=1))
        ax.plot(h[:, 0], h[:, 1], ls=":", marker=".", color="slategray", lw=2, zorder=3, label="history")
        ax.plot(gg[:, 0], gg[:, 1], color="black", marker=".", lw=2, zorder=4, label="ground truth")
        ax.plot(pp[:, 0], pp[:, 1], color="red", marker=".", lw=2, zorder=5, label="prediction")
        allx = np.r_[h[:, 0], pp[:, 0] - rr, pp[:, 0] + rr, gg[:, 0]]
        ally = np.r_[h[:, 1], pp[:, 1] - rr, pp[:, 1] + rr, gg[:, 1]]
        cx, cy = (allx.max() + allx.min()) / 2, (ally.max() + ally.min()) / 2
        half = max(allx.max() - allx.min(), ally.max() - ally.min(), 4.0) / 2 * 1.1
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy - half, cy + half)
        ax.set_aspect("equal")
        ax.set_title(c["title"], fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
    for ax in axes[len(cases):]:
        ax.set_axis_off()
    handles, labels = axes[0].get_legend_handles_labels()
    handles.append(Circle((0, 0), 1, facecolor=YELLOW))
    labels.append("estimated error (self-awareness)")
    fig.legend(handles, labels, loc="outside lower center", ncol=4)
    return png_b64(fig)
