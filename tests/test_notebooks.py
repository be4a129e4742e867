"""Every notebook under notebooks/ runs end to end (cells executed in order) on a fake run.

Point ``SATP_TEST_RUN`` at a real run (e.g. the smoke run's out dir) to run them there instead.
"""

from __future__ import annotations

import os
import runpy
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import polars as pl  # noqa: E402
import pytest  # noqa: E402

from satp.eval import metrics as M  # noqa: E402
from tests._report_fake import SA, make_fake_run  # noqa: E402

NB = Path(__file__).resolve().parents[1] / "notebooks"


@pytest.fixture(scope="module")
def run_path(tmp_path_factory):
    if os.environ.get("SATP_TEST_RUN"):
        return Path(os.environ["SATP_TEST_RUN"])
    return make_fake_run(tmp_path_factory.mktemp("nb") / "fake", n_samples=30)


def _cells(path: Path) -> list[str]:
    """The code cells of a jupytext percent-format notebook."""
    cells, cur, kind = [], [], None
    for line in path.read_text().splitlines():
        if line.startswith("# %%"):
            if kind == "code" and cur:
                cells.append("\n".join(cur))
            cur, kind = [], ("markdown" if "[markdown]" in line else "code")
        elif kind == "code":
            cur.append(line)
    if kind == "code" and cur:
        cells.append("\n".join(cur))
    return cells


def test_notebooks_are_percent_format():
    nbs = sorted(NB.glob("*.py"))
    assert nbs, "no notebooks"
    for nb in nbs:
        text = nb.read_text()
        assert "format_name: percent" in text and "# %%" in text
        assert len(_cells(nb)) >= 3


def test_errors_vs_estimates_runs_end_to_end(run_path, tmp_path, monkeypatch):
    monkeypatch.setenv("SATP_RUN", str(run_path))
    monkeypatch.setenv("SATP_NOTEBOOK_OUT", str(tmp_path / "figs"))
    monkeypatch.delenv("SATP_SA_VARIANT", raising=False)
    ns: dict = {"__name__": "__main__"}
    for code in _cells(NB / "errors_vs_estimates.py"):  # cell by cell, like a kernel
        exec(compile(code, "errors_vs_estimates.py", "exec"), ns)
    plt.close("all")
    for name in ("fde_scatter.png", "error_per_step.png", "cutoff_fde.png"):
        img = mpimg.imread(tmp_path / "figs" / name)
        assert img.shape[0] > 100 and img[..., :3].std() > 0.01
    if os.environ.get("SATP_TEST_RUN"):
        assert ns["summary"]
        return
    assert ns["SA"] == SA
    p = pl.read_parquet(run_path / "run" / "predictions" / "predictor__default.parquet").filter(pl.col("step") == 1)
    d = pl.read_parquet(run_path / "run" / "diagnostics" / f"sa__{SA}.parquet").filter(pl.col("step") == 1)
    a = p.join(d.select("sample_id", "slot", "score_fde", "score_ade"), on=["sample_id", "slot"])
    assert sorted(ns["summary"]) == sorted(a["dataset"].unique().to_list())
    for ds, s in ns["summary"].items():
        g = a.filter(pl.col("dataset") == ds)
        assert s["n"] == g.height
        assert s["sas_fde"] == pytest.approx(M.sas(g["fde"].to_numpy(), g["score_fde"].to_numpy()), rel=1e-12)
        assert s["mean_fde_m"] == pytest.approx(g["fde"].mean(), rel=1e-12)


def test_notebook_runs_as_a_script(run_path, tmp_path, monkeypatch):
    """runpy (what `python notebooks/errors_vs_estimates.py` does) gives the same summary."""
    monkeypatch.setenv("SATP_RUN", str(run_path))
    monkeypatch.delenv("SATP_NOTEBOOK_OUT", raising=False)
    monkeypatch.chdir(tmp_path)
    ns = runpy.run_path(str(NB / "errors_vs_estimates.py"), run_name="__main__")
    plt.close("all")
    assert ns["summary"]
    for name in ("fde_scatter.png", "error_per_step.png", "cutoff_fde.png"):  # saved by default
        assert (tmp_path / "reports" / "notebook" / name).stat().st_size > 1000
    if not os.environ.get("SATP_TEST_RUN"):  # the fake module's estimates are informative
        assert all(0.5 < v["sas_fde"] <= 1.0 for v in ns["summary"].values())


def test_jupytext_reads_the_notebooks():
    jupytext = pytest.importorskip("jupytext")
    for nb in sorted(NB.glob("*.py")):
        book = jupytext.read(nb)
        code = [c for c in book.cells if c.cell_type == "code"]
        assert len(code) == len(_cells(nb))
        assert any(c.cell_type == "markdown" for c in book.cells)
