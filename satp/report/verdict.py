"""The verdict box and the headline tables, as plain cells rendered to HTML (the report) or Markdown
(``satp report --markdown``, ``docs/results.md``).

Verdict items, per test set (one per dataset by default; :mod:`satp.eval.test_sets`): the pure learned
self-awareness method with the highest SAS (ADE, FDE), whether it beats the strongest floor (the best
``floor_*``); where the run has a hybrid (an SA variant learning a residual on top of floor_gbt,
``-resid-gbt``), the best hybrid against the same floor, as a separate item (it is never counted as a learned
module); whether the predictor beats constant velocity (ADE, FDE); then conformal coverage against its target
and every under-trained method. Each item
names the table behind it (an anchor of the report). Orders between methods follow
:func:`satp.report.results.ordering` (seed-aware).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from html import escape

import polars as pl

from satp.contracts.methods import DEFAULT_VARIANT
from satp.report.data import DATASET_DISPLAY, display, method_rank
from satp.report.results import (
    UNDER_TRAINED, Headline, best, is_floor, is_hybrid, is_learned_sa, ordering, spread, steps_of,
)

#: Anchors of the tables the verdict links to.
ANCHORS = {"sas": "headline-sas", "trajectories": "trajectories", "budget": "budget", "coverage": "coverage"}


@dataclass
class Table:
    """A table as text cells: ``rows[i][j]`` is plain text (escaped when rendered); ``marked`` rows are flagged."""

    title: str
    anchor: str
    header: list[str]
    rows: list[list[str]]
    caption: str = ""
    marked: list[bool] = field(default_factory=list)


def label(method: str, base: str) -> str:
    return display(method, base) + ("" if base == DEFAULT_VARIANT else f" [{base}]")


def _ds(dataset: str) -> str:
    return DATASET_DISPLAY.get(dataset, dataset)


def _seeds(r: dict) -> str:
    return "one seed" if r["n_seeds"] <= 1 else f"{r['n_seeds']} seeds"


def _order_text(better: bool, status: str, what: str) -> str:
    """'beats X (established ...)' / 'does not beat X (...)' for ``what`` = 'X'."""
    verb = f"beats {what}" if better else f"does not beat {what}"
    if status == "one seed":
        return f"{verb} (one seed)"
    if status == "not established":
        return f"{verb} on average, order not established (the seeds' spreads overlap)"
    if status == "within noise":
        return (f"{verb} on average, order not established (every seed is on one side, by less than the test "
                "set's 95 % bootstrap half-interval)")
    return f"{verb} (established: no seed overlaps, by more than the bootstrap half-interval)"


def verdict_items(h: Headline) -> list[tuple[str, str]]:
    """(sentence, anchor of the table behind it) of the verdict box."""
    items: list[tuple[str, str]] = []
    for ds, sp in h.test_splits():
        name = f"{_ds(ds)} ({sp})"
        if h.sas is not None:
            for kind in ("ade", "fde"):
                b = best(h.sas, ds, sp, kind, is_learned_sa)
                f = best(h.sas, ds, sp, kind, is_floor)
                if b is None:
                    items.append((f"{name}, SAS {kind.upper()}: no learned self-awareness method evaluated.",
                                  ANCHORS["sas"]))
                    continue
                text = (f"{name}, SAS {kind.upper()}: best learned self-awareness method "
                        f"{label(b['method'], b['base'])} {spread(b)} ({_seeds(b)})")
                if f is None:
                    text += "; no floor evaluated."
                else:
                    better, status = ordering(b, f)
                    text += (f"; strongest floor {label(f['method'], f['base'])} {spread(f)} ({_seeds(f)}): it "
                             f"{_order_text(better, status, 'the floor')}.")
                items.append((text, ANCHORS["sas"]))
                hb = best(h.sas, ds, sp, kind, is_hybrid)
                if hb is not None:
                    text = (f"{name}, SAS {kind.upper()}, hybrid (floor_gbt's estimate plus a learned correction; not "
                            f"counted as a learned module above): best {label(hb['method'], hb['base'])} {spread(hb)} "
                            f"({_seeds(hb)})")
                    if f is not None:
                        better, status = ordering(hb, f)
                        text += (f"; strongest floor {spread(f)} ({_seeds(f)}): it "
                                 f"{_order_text(better, status, 'the floor')}.")
                    items.append((text if text.endswith(".") else text + ".", ANCHORS["sas"]))
        if h.trajectories is not None:
            t = h.trajectories.filter((pl.col("dataset") == ds) & (pl.col("split") == sp))
            parts = []
            for kind in ("ade", "fde"):
                g = {r["method"]: r for r in t.filter((pl.col("error_kind") == kind)
                                                      & (pl.col("base") == DEFAULT_VARIANT)).iter_rows(named=True)}
                if "predictor" in g and "cv" in g:
                    better, status = ordering(g["predictor"], g["cv"], higher_is_better=False)
                    parts.append(f"{kind.upper()} {spread(g['predictor'])} m against {spread(g['cv'])} m: it "
                                 f"{_order_text(better, status, 'constant velocity')}")
            if parts:
                items.append((f"{name}, the predictor's trajectories: " + "; ".join(parts) + ".",
                              ANCHORS["trajectories"]))
    items += _coverage_items(h)
    items.append(_under_item(h))
    items.append(_seeds_item(h))
    return items


def _seeds_item(h: Headline) -> tuple[str, str]:
    """How many seeds the orders above rest on."""
    if h.sas is None:
        return "Seeds: no self-awareness metrics in this run.", ANCHORS["sas"]
    k = h.sas.group_by("method", "base").agg(pl.col("n_seeds").max()).sort("method", "base")
    multi = k.filter(pl.col("n_seeds") > 1)
    if multi.height == 0:
        return ("Seeds: one seed for every method, so no order above is established across seeds (a single-seed "
                "order can flip with the seed or the CPU).", ANCHORS["sas"])
    names = ", ".join(f"{label(r['method'], r['base'])} ({r['n_seeds']})" for r in multi.iter_rows(named=True))
    return (f"Seeds: {multi.height} of {k.height} methods with several seeds: {names}; the others one seed.",
            ANCHORS["sas"])


def _coverage_items(h: Headline) -> list[tuple[str, str]]:
    if h.coverage is None:
        return [("Conformal coverage: not computed in this run (no coverage.parquet).", ANCHORS["coverage"])]
    target = 1 - h.alpha
    out = []
    for ds in sorted(h.coverage["dataset"].unique().to_list(), key=h.rank):  # per test set
        c = h.coverage.filter(pl.col("dataset") == ds)
        shift = bool(c["shift"].any())
        lo, hi = float(c["min"].min()), float(c["max"].max())
        off = c.filter(((pl.col("min") - target).abs() > 0.02) | ((pl.col("max") - target).abs() > 0.02))
        text = (f"{_ds(ds)} ({'shift set: no guarantee' if shift else 'in distribution'}): joint coverage "
                f"{lo:.3f}-{hi:.3f} over {c.height} methods against the target {target:g} (alpha = {h.alpha:g}); "
                + ("every method within 0.02 of the target." if off.height == 0 else
                   f"{off.height} outside target ± 0.02: "
                   + ", ".join(f"{label(r['method'], r['base'])} {spread(r)}" for r in off.iter_rows(named=True))
                   + "."))
        out.append(("Conformal coverage, " + text, ANCHORS["coverage"]))
    return out


def _under_item(h: Headline) -> tuple[str, str]:
    b = h.budgets
    if b is None:
        return "Training budgets: none recorded in this run.", ANCHORS["budget"]
    ref = b["ref_steps"][0]
    u = b.filter(pl.col("under_trained"))
    if ref is None:
        return "Under-trained methods: unknown (no predictor budget recorded).", ANCHORS["budget"]
    if u.height == 0:
        return (f"Under-trained methods: none (every learned method has at least {UNDER_TRAINED:g} x the "
                f"predictor's {ref:,.0f} optimiser steps).", ANCHORS["budget"])
    names = ", ".join(f"{label(r['method'], r['variant'])} ({r['steps']:,} steps)" for r in u.iter_rows(named=True))
    return (f"Under-trained (fewer than {UNDER_TRAINED:g} x the predictor's {ref:,.0f} optimiser steps), "
            f"{u.height} of {b.height - b.filter(pl.col('method') == 'predictor').height}: {names}; their "
            "SAS says little.", ANCHORS["budget"])


def _cells(t: pl.DataFrame, method: str, base: str, splits) -> tuple[list[str], int]:
    """One headline row's cells (ADE, FDE per (dataset, split), mean [min-max] or '-') and its seed count."""
    cells, n = [], 1
    for ds, sp in splits:
        for kind in ("ade", "fde"):
            r = t.filter((pl.col("method") == method) & (pl.col("base") == base) & (pl.col("dataset") == ds)
                         & (pl.col("split") == sp) & (pl.col("error_kind") == kind))
            cells.append(spread(r.row(0, named=True)) if r.height else "-")
            n = max(n, int(r["n_seeds"].max()) if r.height else 1)
    return cells, n


def headline_tables(h: Headline) -> list[Table]:
    """The trajectories table (predictor and constant velocity, ADE / FDE in m) and the SAS table (every
    diagnostic method: learned, baselines, floors; SAS ADE / FDE per test split; seeds; fewest optimiser steps)."""
    out = []
    splits = h.test_splits()
    seed_note = ("Values with several seeds: mean [min-max] over the seeds (variants named with a -seedN suffix); "
                 "one value: one seed. ")
    if h.trajectories is not None:
        t = h.trajectories
        keys = sorted(t.select("method", "base").unique().rows(), key=lambda k: (k[0] != "predictor", k))
        rows = []
        for m, base in keys:
            cells, n = _cells(t, m, base, splits)
            rows.append([label(m, base), *cells, str(n)])
        out.append(Table("Trajectories: mean ADE / FDE (m, lower is better)", ANCHORS["trajectories"],
                         ["method"] + [f"{_ds(ds)} {k}" for ds, _ in splits for k in ("ADE", "FDE")] + ["seeds"],
                         rows, seed_note + "Test split, every target agent once."))
    if h.sas is not None:
        s = h.sas.filter(pl.col("split") == "test")
        keys = sorted(s.select("method", "base").unique().rows(),
                      key=lambda k: (is_floor(k[0]), method_rank(k[0]), k[1]))
        rows, marked = [], []
        for m, base in keys:
            steps, under = steps_of(h.budgets, m, base)
            cells, n = _cells(s, m, base, splits)
            kind = ("floor (no deep learning)" if is_floor(m) else
                    "hybrid (floor_gbt + learned residual)" if is_hybrid(m, base) else "learned")
            row = [label(m, base), kind, *cells]
            row += [str(n), "-" if steps is None else f"{steps:,}" + (" (under-trained)" if under else "")]
            rows.append(row)
            marked.append(under)
        out.append(Table("Self-awareness: SAS ADE / FDE (higher is better)", ANCHORS["sas"],
                         ["method", "kind"] + [f"{_ds(ds)} {k}" for ds, _ in splits for k in ("ADE", "FDE")]
                         + ["seeds", "optimiser steps"], rows,
                         seed_note + "Test split, all agents. Optimiser steps: the fewest over the method's seeds "
                         "(and ensemble members; MU's NMaP and entropy share the MU predictor's training, MC dropout "
                         "is the predictor's). Ordering rule: A ranks above B only when every seed of A is above "
                         "every seed of B by more than the larger of their 95 % bootstrap half-intervals; "
                         "otherwise the order is not established.", marked))
    return out


# ------------------------------------------------------------------ renderers


def table_html(t: Table) -> str:
    head = "".join(f"<th>{escape(c)}</th>" for c in t.header)
    body = []
    for i, row in enumerate(t.rows):
        cls = " class='under'" if i < len(t.marked) and t.marked[i] else ""
        cells = f"<th class='rowh'>{escape(row[0])}</th>" + "".join(f"<td>{escape(c)}</td>" for c in row[1:])
        body.append(f"<tr{cls}>{cells}</tr>")
    return (f"<h3>{escape(t.title)}</h3><table id='{t.anchor}' class='headline'><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table><p class='cap'>{escape(t.caption)}</p>")


def verdict_html(h: Headline) -> str:
    """The verdict box (``<section id="verdict">``): one line per item, each linking to its table."""
    lis = "".join(f"<li>{escape(text)} <a href='#{a}'>[table]</a></li>" for text, a in verdict_items(h))
    return (f"<section id='verdict' class='verdict'><h2>Verdict</h2><ul>{lis}</ul>"
            "<p class='cap'>Learned self-awareness methods: every diagnostic method except the floors "
            "(<code>floor_*</code>, no deep learning) and the hybrids (<code>-resid-gbt</code>: floor_gbt's "
            "estimate plus a learned correction, reported apart). Orders are established only when every seed of one "
            "method is above every seed of the other.</p></section>")


def headline_section(h: Headline) -> str:
    tables = headline_tables(h)
    if not tables:
        return ""
    return ("<section id='headline'><h2>Headline</h2>" + "".join(table_html(t) for t in tables) + "</section>")


def _md_cell(c: str) -> str:
    return c.replace("|", "\\|")


def table_md(t: Table) -> list[str]:
    lines = [f"### {t.title}", "", "| " + " | ".join(map(_md_cell, t.header)) + " |",
             "|" + "---|" * len(t.header)]
    for i, row in enumerate(t.rows):
        cells = [_md_cell(c) for c in row]
        if i < len(t.marked) and t.marked[i]:
            cells[0] = f"**{cells[0]}**"
        lines.append("| " + " | ".join(cells) + " |")
    return lines + ["", t.caption, ""]
