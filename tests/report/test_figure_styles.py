"""Fig. 4: one colour per method family, one line style per variant, the legend outside the axes; the
notebook's FDE scatter stops at quantile limits."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
import polars as pl  # noqa: E402

from satp.report.data import agent_scores  # noqa: E402
from satp.report.figures import FAMILY_COLORS, cutoff_fig, family, series_styles  # noqa: E402
from tests._report_fake import SA, make_fake_run  # noqa: E402
from tests.report._seeded_fake import make_seeded_run  # noqa: E402

NB = Path(__file__).resolve().parents[2] / "notebooks" / "errors_vs_estimates.py"
SERIES = [("sa", SA), ("sa", "concat-lstm-distance-agent-kin"), ("sa", "concat-lstm-distance-agent"),
          ("sa", "gf-none-distance"), ("sa", "concat-lstm-distance-joint"), ("mu_nmap", "default"),
          ("mu_entropy", "default"), ("mc_dropout", "default"), ("ensemble", "default"), ("ae", "default"),
          ("floor_speed", "default"), ("floor_accel", "default"), ("floor_path", "default"),
          ("floor_fitted", "default"), ("floor_gbt", "default")]


def test_fifteen_series_one_colour_per_family_one_style_per_variant():
    st = series_styles(SERIES)
    assert len(st) == 15
    pairs = {(s["color"], str(s["ls"])) for s in st.values()}
    assert len(pairs) == 15  # no two series look alike
    by_family: dict[str, set[str]] = {}
    for (m, v), s in st.items():
        by_family.setdefault(family(m, v), set()).add(s["color"])
    assert all(len(c) == 1 for c in by_family.values())  # a family has one colour
    colours = [next(iter(c)) for c in by_family.values()]
    assert len(set(colours)) == len(colours)  # families never share one
    assert set(by_family) == {"sa", "joint", "mu", "mc_dropout", "ensemble", "ae", "floor"}
    assert st[("floor_fitted", "default")]["color"] == FAMILY_COLORS["floor"] != FAMILY_COLORS["sa"]
    assert st[("sa", SA)]["ls"] == "-" and st[("sa", "concat-lstm-distance-agent-kin")]["ls"] == "--"
    assert series_styles([("new_method", "default")])[("new_method", "default")]["color"] not in FAMILY_COLORS.values()


def test_cutoff_legend_is_outside_the_axes(tmp_path):
    out = make_seeded_run(tmp_path / "fake", n_samples=24)
    scores = agent_scores(out / "run")
    pairs = sorted(set(scores.select("method", "variant").unique().rows()))
    fig = cutoff_fig(scores, "sind", pairs)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    r = canvas.get_renderer()
    (legend,) = fig.legends
    lb = legend.get_window_extent(r)
    assert len(legend.get_texts()) == len(pairs) + 2  # every series, optimal and random
    for ax in fig.axes:
        ab = ax.get_window_extent(r)
        assert not lb.overlaps(ab), (lb, ab)
        assert ax.get_legend() is None
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    sa0 = lines[f"Ours (self-awareness) [{SA}]"]
    assert sa0.get_color() == FAMILY_COLORS["sa"]


def test_notebook_scatter_uses_quantile_limits(tmp_path, monkeypatch):
    out = make_fake_run(tmp_path / "fake", n_samples=40)
    f = out / "run" / "diagnostics" / f"sa__{SA}.parquet"
    d = pl.read_parquet(f)
    top = d.sort("score_fde", descending=True).row(0, named=True)
    hit = (pl.col("sample_id") == top["sample_id"]) & (pl.col("slot") == top["slot"])
    d = d.with_columns(pl.when(hit).then(pl.col("score_fde") * 1000).otherwise(pl.col("score_fde")).alias("score_fde"))
    d.write_parquet(f)  # one estimate 1000x off
    monkeypatch.setenv("SATP_RUN", str(out))
    monkeypatch.setenv("SATP_NOTEBOOK_OUT", str(tmp_path / "figs"))
    monkeypatch.delenv("SATP_SA_VARIANT", raising=False)
    ns: dict = {"__name__": "__main__"}
    exec(compile(NB.read_text(), str(NB), "exec"), ns)
    plt.close("all")
    a = ns["agents"]
    x = np.sort(a["score_fde"].to_numpy())
    y = np.sort(a["fde"].to_numpy())
    want_x = float(x[int(np.floor(0.99 * (x.size - 1)))]) * 1.05  # numpy's 'lower' quantile, by hand
    want_y = float(y[int(np.floor(0.99 * (y.size - 1)))]) * 1.05
    (x0, x1), (y0, y1) = ns["scatter_limits"]
    assert (x0, y0) == (0.0, 0.0)
    assert x1 == want_x and y1 == want_y
    assert x1 < x.max() / 100  # the outlier does not set the axis
    assert ns["n_out"] == int(((a["score_fde"] > want_x) | (a["fde"] > want_y)).sum()) >= 1
    assert os.path.getsize(tmp_path / "figs" / "fde_scatter.png") > 1000


def test_every_floor_is_named_as_a_floor():
    from satp.report.data import display

    assert display("floor_gbt").startswith("Floor: gradient-boosted trees")
    assert display("floor_new") == "Floor: new (beyond the paper)"
    assert display("sa") == "Ours (self-awareness)" and display("something") == "something"
