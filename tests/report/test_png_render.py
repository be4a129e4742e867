"""png_b64 renders a constrained figure with one draw: the layout runs once, at the PNG's dpi, and the
pixels and the axes positions are those of matplotlib's own savefig path (which draws twice); the opaque
image is stored as RGB."""

from __future__ import annotations

import base64
import io

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.layout_engine import ConstrainedLayoutEngine  # noqa: E402
from PIL import Image  # noqa: E402

import satp.report.figures as F  # noqa: E402
from satp.report.data import agent_scores  # noqa: E402
from tests.report._seeded_fake import make_seeded_run  # noqa: E402


def _savefig_b64(fig: Figure, dpi: int = 110) -> str:
    """What png_b64 did before: savefig with the layout engine on."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _render(monkeypatch, render, make) -> tuple[Figure, str, int, float]:
    """Call the figure function ``make`` with ``png_b64`` replaced by ``render``; return the figure it drew,
    the PNG, the number of Figure.draw calls and the figure's dpi before rendering."""
    seen: dict = {}
    draws = []
    draw = Figure.draw

    def counting(self, renderer):
        draws.append(self)
        return draw(self, renderer)

    def spy(fig, dpi=110):
        seen["fig"], seen["dpi"] = fig, fig.dpi
        return render(fig, dpi)

    monkeypatch.setattr(Figure, "draw", counting)
    monkeypatch.setattr(F, "png_b64", spy)
    png = make()
    monkeypatch.setattr(Figure, "draw", draw)
    return seen["fig"], png, len(draws), seen["dpi"]


def _pixels(png: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(png))))


def _cases() -> list[dict]:
    rng = np.random.default_rng(3)
    out = []
    for i in range(4):  # two rows of three panels, two of them switched off; equal-aspect axes
        hist = np.cumsum(rng.normal(0.8, 0.3, (6, 2)), axis=0)
        gt = hist[-1] + np.cumsum(rng.normal(0.9, 0.4, (6, 2)), axis=0)
        pred = gt + rng.normal(0, 0.5 + i, (6, 2))
        out.append({"title": f"case {i}: sample {10 * i}", "hist": hist, "gt": gt, "pred": pred,
                    "est": np.linspace(0.2, 1.5 + i, 6)})
    return out


def test_one_draw_same_pixels_and_layout_as_savefig(tmp_path, monkeypatch):
    scores = agent_scores(make_seeded_run(tmp_path / "fake", n_samples=24) / "run")
    pairs = sorted(set(scores.select("method", "variant").unique().rows()))
    png_b64 = F.png_b64
    for make in (lambda: F.cutoff_figure(scores, "sind", pairs), lambda: F.qualitative_figure(_cases())):
        fig, png, draws, dpi = _render(monkeypatch, png_b64, make)
        ref_fig, ref_png, ref_draws, _ = _render(monkeypatch, _savefig_b64, make)
        assert draws == 1 and ref_draws == 2  # savefig's hidden layout draw is gone
        got, ref = _pixels(png), _pixels(ref_png)
        assert got.shape == ref.shape[:2] + (3,) and ref.shape[2] == 4 and (ref[..., 3] == 255).all()
        assert np.array_equal(got, ref[..., :3])  # the same pixels, alpha (all opaque) dropped
        pos = [ax.get_position().bounds for ax in fig.axes]
        assert pos == [ax.get_position().bounds for ax in ref_fig.axes]  # the constrained layout's result
        assert all(p != ax.get_subplotspec().get_position(fig).bounds  # the layout moved every axes
                   for p, ax in zip(pos, fig.axes))
        assert isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine)  # handed back as it came
        assert fig.dpi == dpi == 100.0


def test_a_transparent_figure_keeps_its_alpha_and_one_without_engine_renders_as_savefig():
    def fig(layout: str | None, alpha: float) -> Figure:  # one per rendering: a second layout may move it
        f = Figure(figsize=(3, 2), layout=layout)
        f.patch.set_alpha(alpha)
        f.subplots().plot([0, 1], [1, 0])
        return f

    got, ref = _pixels(F.png_b64(fig("constrained", 0.0))), _pixels(_savefig_b64(fig("constrained", 0.0)))
    assert got.shape == ref.shape == (220, 330, 4) and (ref[..., 3] == 0).any()
    assert np.array_equal(got, ref)
    f = fig(None, 1.0)
    got, ref = _pixels(F.png_b64(f)), _pixels(_savefig_b64(fig(None, 1.0)))
    assert got.shape == (220, 330, 3) and np.array_equal(got, ref[..., :3]) and (ref[..., 3] == 255).all()
    assert f.get_layout_engine() is None and f.dpi == 100.0
