"""The verdict box, the headline tables with seed spreads, the budget flags, the raw-estimate calibration, the
replay latency and ``satp report --markdown`` on a fake 3-seed run (tests/report/_seeded_fake.py)."""

from __future__ import annotations

import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from satp.cli import app
from satp.contracts.methods import split_seed
from satp.report import build_report
from satp.report.results import ordering
from tests._report_fake import SA, make_fake_run
from tests.report._seeded_fake import BUDGETS, LATENCY_PRED, UNDER, make_seeded_run


class Rows(HTMLParser):
    """Text of every <tr> (cells joined by '|') per table id, row classes and attributes, section order, links."""

    def __init__(self):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.row_attrs: dict[str, list[dict]] = {}
        self.sections: list[str] = []
        self.links: list[str] = []
        self.ids: set[str] = set()
        self._t = None
        self._row = None
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "section":
            self.sections.append(a.get("id", ""))
        if tag == "a" and a.get("href", "").startswith("#"):
            self.links.append(a["href"][1:])
        if tag == "table":
            self._t = a.get("id") or f"table{len(self.tables)}"
            self.tables[self._t], self.row_attrs[self._t] = [], []
        if tag == "tr" and self._t:
            self._row = []
            self.row_attrs[self._t].append(a)
        if tag in ("td", "th") and self._row is not None:
            self._cell = ""

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        if tag == "tr" and self._row is not None:
            self.tables[self._t].append(self._row)
            self._row = None
        if tag == "table":
            self._t = None


@pytest.fixture(scope="module")
def seeded(tmp_path_factory):
    root = tmp_path_factory.mktemp("seeded")
    out = make_seeded_run(root / "fake")
    html = build_report(out / "run", root / "report")
    p = Rows()
    p.feed(html.read_text())
    return out, html, p


def _sas(out: Path) -> pl.DataFrame:
    """Table I-IV SAS rows of the test split, all agents, with the variant's base and seed (independent of
    satp.report.results: split_seed per row)."""
    m = pl.read_parquet(out / "run" / "metrics.parquet").filter(
        pl.col("paper_table").is_in(["I", "II", "III", "IV"]) & (pl.col("agent_group") == "all")
        & pl.col("error_kind").is_in(["ade", "fde"]) & (pl.col("split") == "test"))
    m = m.unique(["method", "variant", "dataset", "error_kind"])
    return m.with_columns(pl.Series("base", [split_seed(v)[0] for v in m["variant"]]))


def _stats(df: pl.DataFrame, method: str, base: str, ds: str, kind: str) -> tuple[float, float, float, int]:
    g = df.filter((pl.col("method") == method) & (pl.col("base") == base) & (pl.col("dataset") == ds)
                  & (pl.col("error_kind") == kind))["sas"]
    return float(g.mean()), float(g.min()), float(g.max()), g.len()


# ------------------------------------------------------------------ the ordering rule


def test_ordering_rule_exact_cases():
    one = lambda v: {"mean": v, "min": v, "max": v, "n_seeds": 1}  # noqa: E731
    many = lambda lo, hi: {"mean": (lo + hi) / 2, "min": lo, "max": hi, "n_seeds": 3}  # noqa: E731
    assert ordering(one(0.7), one(0.6)) == (True, "one seed")
    assert ordering(one(0.5), one(0.6)) == (False, "one seed")
    assert ordering(many(0.70, 0.80), many(0.50, 0.69)) == (True, "established")
    assert ordering(many(0.50, 0.69), many(0.70, 0.80)) == (False, "established")
    assert ordering(many(0.60, 0.80), many(0.50, 0.70)) == (True, "not established")  # overlap: 0.60 <= 0.70
    assert ordering(many(0.60, 0.80), one(0.69)) == (True, "not established")
    assert ordering(many(0.71, 0.80), one(0.70)) == (True, "established")
    assert ordering(many(0.70, 0.80), many(0.60, 0.70)) == (True, "not established")  # min == max: not apart
    # lower is better (trajectory errors): 1.0-1.2 m against 1.3-1.5 m is an established win
    assert ordering(many(1.0, 1.2), many(1.3, 1.5), higher_is_better=False) == (True, "established")
    assert ordering(many(1.0, 1.4), many(1.3, 1.5), higher_is_better=False) == (True, "not established")
    # seeds that agree by less than the test set's bootstrap half-interval make no order
    noisy = lambda lo, hi, half: {**many(lo, hi), "half": half}  # noqa: E731
    assert ordering(noisy(0.71, 0.80, 0.02), one(0.70)) == (True, "within noise")  # gap 0.01 <= 0.02
    assert ordering(noisy(0.71, 0.80, 0.005), {**one(0.70), "half": 0.02}) == (True, "within noise")  # the larger
    assert ordering(noisy(0.73, 0.80, 0.02), {**one(0.70), "half": 0.02}) == (True, "established")  # 0.03 > 0.02
    assert ordering(noisy(0.71, 0.80, None), one(0.70)) == (True, "established")  # no interval: the seeds' rule
    assert ordering(noisy(0.60, 0.69, 0.02), one(0.70)) == (False, "within noise")


# ------------------------------------------------------------------ verdict


def test_verdict_is_first_and_every_item_links_to_a_table(seeded):
    _, html, p = seeded
    assert p.sections[0] == "verdict" and p.sections[1] == "headline"
    text = html.read_text()
    box = text[text.index("<section id='verdict'"):text.index("</section>")]
    links = re.findall(r"href='#([\w-]+)'", box)
    assert set(links) == {"headline-sas", "trajectories", "coverage", "budget"}
    assert set(links) <= p.ids
    assert box.count("<li>") == 2 * 3 + 2 + 1 + 1  # per test split: ADE, FDE, trajectories; 2 coverage; budget; seeds
    assert (f"Seeds: 2 of 15 methods with several seeds: MU (NMaP) (3), Ours (self-awareness) [{SA}] (3); the "
            "others one seed.") in box


def test_verdict_numbers_equal_the_tables(seeded):
    out, html, _ = seeded
    text = html.read_text()
    box = text[text.index("<section id='verdict'"):text.index("</section>")]
    sas = _sas(out)
    learned = sas.filter(~pl.col("method").str.starts_with("floor_"))
    floors = sas.filter(pl.col("method").str.starts_with("floor_"))
    for ds, name in (("sind", "SinD"), ("interaction", "INTERACTION")):
        for kind in ("ade", "fde"):
            def top(df):
                g = (df.filter((pl.col("dataset") == ds) & (pl.col("error_kind") == kind))
                     .group_by("method", "base").agg(pl.col("sas").mean().alias("m"), pl.col("sas").min().alias("lo"),
                                                     pl.col("sas").max().alias("hi"), pl.len().alias("k"))
                     .sort("m", descending=True))
                return g.row(0, named=True)
            b, f = top(learned), top(floors)
            line = next(x for x in box.split("<li>") if x.startswith(f"{name} (test), SAS {kind.upper()}:"))
            bval = f"{b['m']:.3f}" + (f" [{b['lo']:.3f}-{b['hi']:.3f}]" if b["k"] > 1 else "")
            assert f" {bval} (" in line, (line, bval)
            assert f"{f['m']:.3f} (one seed)" in line
            verb = "beats the floor" if b["m"] > f["m"] else "does not beat the floor"
            assert f"it {verb}" in line
    # predictor against constant velocity, from the predictions tables
    for ds, name in (("sind", "SinD"), ("interaction", "INTERACTION")):
        line = next(x for x in box.split("<li>") if x.startswith(f"{name} (test), the predictor"))
        for kind in ("ade", "fde"):
            vals = []
            for m in ("predictor", "cv"):
                pr = pl.read_parquet(out / "run" / "predictions" / f"{m}__default.parquet").filter(
                    (pl.col("step") == 1) & (pl.col("dataset") == ds))
                vals.append(float(pr[kind].mean()))
            assert f"{kind.upper()} {vals[0]:.3f} m against {vals[1]:.3f} m: it beats constant velocity" in line
    assert "INTERACTION (shift set: no guarantee): joint coverage 0.800-0.915 over 3 methods against the target 0.9" in box
    assert "2 outside target ± 0.02: MU (NMaP) 0.800, Ours (self-awareness) [concat-lstm-distance] 0.880." in box
    assert "SinD (in distribution): joint coverage 0.890-0.910 over 3 methods" in box
    assert "every method within 0.02 of the target." in box


def test_verdict_names_every_under_trained_method(seeded):
    _, html, _ = seeded
    text = html.read_text()
    box = text[text.index("<section id='verdict'"):text.index("</section>")]
    assert ("Under-trained (fewer than 0.5 x the predictor&#x27;s 600 optimiser steps), 2 of 10: "
            "EU (deep ensemble) [member_1] (250 steps), Ours (self-awareness) [gf-none-distance] (100 steps)") in box


def test_single_seed_run_says_one_seed(tmp_path):
    out = make_fake_run(tmp_path / "fake", n_samples=24)
    text = build_report(out / "run", tmp_path / "r").read_text()
    box = text[text.index("<section id='verdict'"):text.index("</ul>")]
    assert box.count("(one seed)") >= 4 and box.count("; no floor evaluated.") == 4
    assert "(established" not in box and "not established" not in box
    assert "[" not in re.sub(r"\[(table|[\w-]+)\]", "", box)  # no spreads
    assert "Training budgets: none recorded in this run." in box
    assert "Conformal coverage: not computed in this run" in box
    assert "Seeds: one seed for every method, so no order above is established across seeds" in box


# ------------------------------------------------------------------ headline and budget tables


def test_headline_shows_mean_and_spread_over_seeds(seeded):
    out, _, p = seeded
    sas = _sas(out)
    rows = {r[0]: r for r in p.tables["headline-sas"][1:]}
    cols = p.tables["headline-sas"][0]
    assert cols == ["method", "kind", "SinD ADE", "SinD FDE", "INTERACTION ADE", "INTERACTION FDE", "seeds",
                    "optimiser steps"]
    for (m, base), name in ((("sa", SA), f"Ours (self-awareness) [{SA}]"), (("mu_nmap", "default"), "MU (NMaP)"),
                            (("floor_fitted", "default"),
                             "Floor: gradient-boosted kinematic regression (beyond the paper)")):
        r = rows[name]
        for j, (ds, kind) in enumerate((("sind", "ade"), ("sind", "fde"), ("interaction", "ade"),
                                        ("interaction", "fde"))):
            mean, lo, hi, n = _stats(sas, m, base, ds, kind)
            want = f"{mean:.3f}" if n == 1 else f"{mean:.3f} [{lo:.3f}-{hi:.3f}]"
            assert r[2 + j] == want, (name, ds, kind)
        assert r[6] == ("1" if m == "floor_fitted" else "3")
    assert rows[f"Ours (self-awareness) [{SA}]"][7] == "650"  # fewest steps over its three seeds
    assert rows["MU (NMaP)"][7] == "400"
    assert rows["EU (deep ensemble)"][7] == "250 (under-trained)"
    assert rows["Floor: last-step speed (no learning, beyond the paper)"][1] == "floor (no deep learning)"
    assert not any(k.endswith("-seed1]") or k.endswith("[seed1]") for k in rows)  # seeds are folded into rows
    marked = [r[0] for r, a in zip(p.tables["headline-sas"][1:], p.row_attrs["headline-sas"][1:])
              if a.get("class") == "under"]
    assert marked == ["EU (deep ensemble)", "Ours (self-awareness) [gf-none-distance]"]


def test_budget_table_marks_under_trained(seeded):
    _, _, p = seeded
    rows = p.tables["budget"]
    assert rows[0][3:6] == ["optimiser steps", "vs predictor", "under-trained"]
    attrs = p.row_attrs["budget"][1:]
    got = {a["data-budget"]: (r[3], r[4], r[5], a.get("class")) for r, a in zip(rows[1:], attrs)}
    assert len(got) == len(BUDGETS)
    for key, (steps, ratio, under, cls) in got.items():
        method, variant = key.split("|")
        base = variant.removesuffix("-seed1").removesuffix("-seed2")
        is_under = (method, base) in UNDER
        assert (under == "yes") == is_under and (cls == "under") == is_under, key
        assert under == ("-" if method == "predictor" else "yes" if is_under else "no")
        assert ratio == f"{int(steps.replace(',', '')) / 600:.2f}x"
    assert got["mu|seed2"][0] == "420" and got[f"sa|{SA}-seed1"][0] == "700"  # seed folders keep their seed


# ------------------------------------------------------------------ calibration, replay, CSS


def test_raw_estimate_calibration_per_step(seeded):
    out, _, p = seeded
    cal = next(t for t in p.tables.values() if t and t[0][0] == "method" and t[0][-2].startswith("estimate / error"))
    pr = pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet")
    d = pl.read_parquet(out / "run" / "diagnostics" / f"sa__{SA}.parquet")
    j = d.join(pr.select("sample_id", "slot", "step", "err"), on=["sample_id", "slot", "step"])
    row = next(r for r in cal[1:] if r[0] == f"sa [{SA}]" and r[1] == "SinD")
    g = j.filter(pl.col("dataset") == "sind").group_by("step").agg(pl.col("est").mean(), pl.col("err").mean()).sort("step")
    assert row[2:8] == [f"{e:.2f} / {r:.2f}" for e, r in g.select("est", "err").rows()]
    last = g.row(-1, named=True)
    assert row[8] == f"{last['est'] / last['err']:.2f}x"
    s = j.filter(pl.col("dataset") == "sind")
    est, err = float(s["est"].mean()), float(s["err"].mean())
    assert row[9] == f"{est:.2f} / {err:.2f} m ({est / err:.2f}x)"
    assert {r[0].split(" [")[0] for r in cal[1:]} == {"sa", "floor_fitted"}  # estimates in metres only


def test_replay_latency_over_predicting_frames(seeded):
    _, _, p = seeded
    t = next(v for v in p.tables.values() if v and v[0][:5] == ["record", "method", "raw frames", "empty",
                                                                  "predicting frames"])
    r = t[1]
    assert r[2:6] == ["100", "42", "58", f"{LATENCY_PRED['agents_mean']:.1f}"]
    assert r[6:10] == ["46.70", "55.50", "61.00", "70.00"]  # not the all-frames p50 of 0.14 ms


def test_flagged_slice_rows_are_grey():
    from satp.report.guarantees import slice_table
    from satp.report.page import CSS

    rules = {sel.strip(): body for sels, body in re.findall(r"([^{}]+)\{([^}]*)\}", CSS) for sel in sels.split(",")}
    assert "color:#9aa3ad" in rules["tr.na>td"] and "color:#9aa3ad" in rules["tr.na>th"]
    base = {"method": "sa", "variant": SA, "dataset": "sind", "shift": False, "slice_kind": "agent_group",
            "n_windows": 5, "ade": 0.5, "fde": 1.0, "sas_fde": 0.4, "sas_fde_lo": 0.1, "sas_fde_hi": 0.6,
            "failure_rate": 0.1, "auroc": 0.7, "n_calib": 3, "coverage_global": 0.9, "radius_global": 2.0,
            "coverage_mondrian": 0.9, "radius_mondrian": 2.0, "alpha": 0.1, "failure": "fde > 2 m"}
    sl = pl.DataFrame([{**base, "slice": "pedestrian", "n_tracks": 4, "flag": "fewer than 30 tracks"},
                       {**base, "slice": "small_vehicle", "n_tracks": 40, "flag": ""}])
    html = slice_table(sl, "sa", SA)
    p = Rows()
    p.feed(html)
    classes = {r[2]: a.get("class") for r, a in zip(p.tables["table0"][1:], p.row_attrs["table0"][1:])}
    assert classes == {"Pedestrian": "na", "Small vehicle": None}


# ------------------------------------------------------------------ markdown


def test_markdown_document(seeded, tmp_path):
    out, _, p = seeded
    f = tmp_path / "docs" / "results.md"
    r = CliRunner().invoke(app, ["report", str(out), "--markdown", str(f)])
    assert r.exit_code == 0, r.output
    assert r.output.strip() == str(f)
    text = f.read_text()
    from satp.io import git_commit
    from satp.report.markdown import cpu_model

    assert f"| commit (code that wrote this document) | {git_commit()} |" in text
    assert f"{cpu_model()}, " in text and " cores, " in text
    assert re.search(r"\| document generated \(UTC\) \| \d{4}-\d\d-\d\d \d\d:\d\d:\d\d \|", text)
    assert (f"| seeds | predictor/config.json.seed = 1, run.json.seed = 0, sa/{SA}/config.json.seed = 2; several "
            f"seeds: MU (NMaP): run seed, 1, 2; Ours (self-awareness) [{SA}]: run seed, 1, 2; every other method "
            "one seed |") in text
    # the same headline rows as the HTML table, as Markdown rows
    for row in p.tables["headline-sas"][1:] + p.tables["trajectories"][1:]:
        cells = [c.replace("|", "\\|") for c in row]
        if "(under-trained)" in row[-1]:
            cells[0] = f"**{cells[0]}**"
        assert "| " + " | ".join(cells) + " |" in text, row
    for sec in ("## Verdict", "## Headline", "## Training budgets", "## Conformal coverage",
                "## Raw estimate against the true error"):
        assert sec in text
    pr = pl.read_parquet(out / "run" / "predictions" / "predictor__default.parquet")
    d = pl.read_parquet(out / "run" / "diagnostics" / f"sa__{SA}.parquet").filter(pl.col("dataset") == "interaction")
    j = d.join(pr.select("sample_id", "slot", "step", "err"), on=["sample_id", "slot", "step"])
    est, err = float(j["est"].mean()), float(j["err"].mean())
    assert (f"| Ours (self-awareness) [{SA}] | interaction | {est:.3f} | {err:.3f} | {est / err:.2f}x |") in text
    assert text.count("\n- ") == 2 * 3 + 2 + 1 + 1


def test_markdown_needs_an_output_and_a_run(tmp_path):
    r = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert r.exit_code == 2 and "give --out DIR" in r.output
    r = CliRunner().invoke(app, ["report", str(tmp_path / "nope"), "--markdown", str(tmp_path / "x.md")])
    assert r.exit_code == 2 and "no such run directory" in r.output
    assert not (tmp_path / "x.md").exists()


def test_markdown_single_seed_run(tmp_path):
    from satp.report.markdown import results_markdown

    out = make_fake_run(tmp_path / "fake", n_samples=24, baselines=False)
    text = results_markdown(out / "run", date="2026-01-01 00:00:00")
    assert (f"| seeds | predictor/config.json.seed = 1, run.json.seed = 0, sa/{SA}/config.json.seed = 2; every "
            "method trained with one seed (one seed: no spread) |") in text
    assert "| document generated (UTC) | 2026-01-01 00:00:00 |" in text
    assert "No training budgets recorded in this run." in text
    assert np.isfinite(float(re.search(r"\| Ours \(self-awareness\) \[[\w-]+\] \| learned \| ([\d.]+) \|",
                                       text).group(1)))
