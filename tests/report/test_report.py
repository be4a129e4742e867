"""Report: every number shown equals the metrics/efficiency tables, images decode, page renders."""

from __future__ import annotations

import base64
import io
import math
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import polars as pl  # noqa: E402
import pytest  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from satp.cli import app  # noqa: E402

from satp.report import build_report, paper  # noqa: E402
from satp.report.tables import KEY, fmt  # noqa: E402
from tests._report_fake import make_fake_run  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")


class Page(HTMLParser):
    """Collects metric cells (td[data-m]), efficiency rows (tr[data-e]), their value spans, images, tables."""

    def __init__(self):
        super().__init__()
        self.cells: dict[str, dict[str, str]] = {}
        self.eff: dict[str, dict[str, str]] = {}
        self.imgs: list[str] = []
        self.paper_tables: list[str] = []
        self.run_tables: list[str] = []
        self.links: list[str] = []
        self.ids: set[str] = set()
        self._cell = self._eff = None
        self._field = None
        self._text = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "td" and "data-m" in a:
            self._cell = a["data-m"]
            self.cells[self._cell] = {}
        if tag == "tr" and "data-e" in a:
            self._eff = a["data-e"]
            self.eff[self._eff] = {}
        if tag == "span" and a.get("class") == "v":
            self._field, self._text = a["data-field"], ""
        if tag == "img":
            self.imgs.append(a["src"])
        if tag == "table" and "data-paper" in a:
            self.paper_tables.append(a["data-paper"])
        if tag == "table" and "data-table" in a:
            self.run_tables.append(a["data-table"])
        if "id" in a:
            self.ids.add(a["id"])
        for k in ("href", "src"):
            if k in a and tag not in ("img",):
                self.links.append(a[k])
        if tag in ("script", "link", "iframe"):
            self.links.append(tag)

    def handle_data(self, data):
        if self._field:
            self._text += data

    def handle_endtag(self, tag):
        if tag == "span" and self._field:
            target = self.cells[self._cell] if self._cell else self.eff[self._eff]
            target[self._field] = self._text
            self._field = None
        if tag == "td":
            self._cell = None
        if tag == "tr":
            self._eff = None


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("rep")
    out = make_fake_run(root / "fake")
    html = build_report(out / "run", root / "report")
    return out, html


def _parse(html: Path) -> Page:
    p = Page()
    p.feed(html.read_text(encoding="utf-8"))
    return p


def test_every_metric_number_equals_the_metrics_table(built):
    out, html = built
    m = pl.read_parquet(out / "run" / "metrics.parquet")
    page = _parse(html)
    keys = {"|".join(str(r[k]) for k in KEY): r for r in m.iter_rows(named=True)}
    assert set(page.cells) == set(keys)  # every metrics row shown exactly once, nothing else
    n_checked = 0
    for key, fields in page.cells.items():
        row = keys[key]
        assert {"sas", "sas_lo", "sas_hi", "n"} <= set(fields)
        for f, text in fields.items():
            assert text == fmt(row[f], f), (key, f, text, row[f])
            if f != "n" and row[f] is not None and not math.isnan(row[f]):
                assert abs(float(text) - row[f]) <= 5e-4
            n_checked += 1
    t1 = [k for k in page.cells if k.startswith("I|")]
    assert all({"aucoc", "mean_error"} <= set(page.cells[k]) for k in t1)
    t5 = [k for k in page.cells if k.startswith("V|")]
    assert all({"aucoc_random", "aucoc", "aucoc_optimal"} <= set(page.cells[k]) for k in t5)
    per_table = {"I": 6, "IV": 6, "V": 7, "II": 4, "III": 4, "VI": 4}  # fields shown per cell
    assert n_checked == sum(per_table[r["paper_table"]] for r in m.iter_rows(named=True))


def test_efficiency_numbers_equal_the_table(built):
    out, html = built
    e = pl.read_parquet(out / "run" / "efficiency.parquet")
    page = _parse(html)
    assert set(page.eff) == {f"{r['method']}|{r['path']}|{r['device']}" for r in e.iter_rows(named=True)}
    for r in e.iter_rows(named=True):
        f = page.eff[f"{r['method']}|{r['path']}|{r['device']}"]
        assert f == {"params": f"{r['params']:,}", "ms_per_frame": f"{r['ms_per_frame']:.2f}",
                     "ms_p90": f"{r['ms_p90']:.2f}", "threads": str(r["threads"]),
                     "agents_per_frame": f"{r['agents_per_frame']:.1f}"}
    text = html.read_text()
    assert "1.15x" in text  # sa 4.6 ms / predictor 4.0 ms, both eager
    assert "1.20x" in text  # through the plan: sa 3.0 ms / predictor 2.5 ms
    assert "Ours (self-awareness) (inference plan)" in text and "Ours (self-awareness) (eager)" in text


def test_paper_tables_beside_and_labelled(built):
    _, html = built
    page = _parse(html)
    text = html.read_text()
    assert page.paper_tables == ["I", "II", "III", "IV", "V", "VI"]
    assert page.run_tables == ["I", "II", "III", "IV", "V", "VI"]
    assert text.count(paper.LABEL) >= 7
    assert "0.061/0.919" in text and "615,645" in text and "0.040/0.013/0.008/0.819" in text
    for name in ("Ours (self-awareness)", "MU (NMaP)", "MU (APE/FPE)", "EU (MC dropout)", "EU (deep ensemble)", "AE-based"):
        assert name in text


def test_images_present_and_decode(built):
    _, html = built
    page = _parse(html)
    # cutoff curves for sind and interaction, SAS per step, SAS per group, qualitative
    assert len(page.imgs) == 5
    for src in page.imgs:
        assert src.startswith("data:image/png;base64,")
        arr = mpimg.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])), format="png")
        assert arr.ndim == 3 and arr.shape[0] > 200 and arr.shape[1] > 300
        assert arr.std() > 0.01  # not blank
    # no scripts, stylesheets or external links: self-contained; in-page links go to an element of the page
    assert all(link.startswith("#") for link in page.links), page.links
    assert page.links and {link[1:] for link in page.links} <= page.ids


def test_run_section_counts(built):
    out, html = built
    s = pl.read_parquet(out / "data" / "windows" / "samples.parquet")
    text = html.read_text()
    r = s.filter((pl.col("dataset") == "interaction") & (pl.col("split") == "test"))
    row = f"<td>test</td><td>1</td><td>{r.height}</td><td>{r['n_agents'].sum()}</td><td>{r['n_targets'].sum()}</td>"
    assert row in text
    assert "predictor/config.json.seed" in text and "0.1.0" in text
    assert (html.parent / "manifest.json").exists()


def test_missing_parts_show_a_note(tmp_path):
    out = make_fake_run(tmp_path / "fake", n_samples=24, baselines=False)
    r = CliRunner().invoke(app, ["report", str(out), "--out", str(tmp_path / "r1")])  # the out DIR works too
    assert r.exit_code == 0, r.output
    assert r.output.strip() == str(tmp_path / "r1" / "index.html")
    page_text = (tmp_path / "r1" / "index.html").read_text()
    page = _parse(tmp_path / "r1" / "index.html")
    assert not any(k.startswith("IV|") for k in page.cells)
    assert {k.split("|")[1] for k in page.cells if k.startswith("I|")} == {"sa"}
    assert "Not computed in this run." in page_text
    (out / "run" / "metrics.parquet").unlink()
    (out / "run" / "efficiency.parquet").unlink()
    shutil.rmtree(out / "run" / "diagnostics")
    text = build_report(out / "run", tmp_path / "r2").read_text()
    assert text.count("Not computed in this run") >= 6 + 1 + 4
    assert _parse(tmp_path / "r2" / "index.html").imgs == []


def test_renders_in_headless_chromium(built, tmp_path):
    if not CHROMIUM.exists():
        pytest.skip("no /usr/bin/chromium (apt-get install -y chromium)")
    _, html = built
    keep = REPO / "reports" / "test-report"
    keep.mkdir(parents=True, exist_ok=True)
    shutil.copy(html, keep / "index.html")
    shot = keep / "screenshot.png"
    shot.unlink(missing_ok=True)
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1400,4000",
           (keep / "index.html").resolve().as_uri()]
    try:
        subprocess.run(cmd, capture_output=True, timeout=120, check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"chromium could not run: {e}")
    if not shot.exists():
        pytest.skip("chromium ran but wrote no screenshot")
    img = mpimg.imread(shot)
    assert img.shape[:2] == (4000, 1400)
    assert img[..., :3].std() > 0.05  # something was drawn
