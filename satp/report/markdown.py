"""A run's results as Markdown (``satp report RUN --markdown FILE``): what ``docs/results.md`` is generated from.

The document holds the provenance (run folder, the commit that wrote the document and the one that timed the
run when ``efficiency.parquet`` recorded it, the machine: CPU model and cores, the seeds, the date), the
verdict, the headline tables (predictor against constant velocity; every learned self-awareness method,
baseline and floor with SAS ADE / FDE per test split, mean and min-max spread over seeds, optimiser steps),
the training budgets and the coverage at alpha = 0.1. Every number is read from the run's tables.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path

import polars as pl

from satp.contracts.layout import RunLayout
from satp.eval.evaluate import read_metrics
from satp.io import atomic_path, git_commit, read_parquet_metadata
from satp.report.budget import training_budgets
from satp.report.calibration import overall_calibration
from satp.report.data import run_facts
from satp.report.results import Headline, headline, spread
from satp.report.verdict import _md_cell, headline_tables, label, table_md, verdict_items


def cpu_model() -> str:
    """This machine's CPU model (``/proc/cpuinfo``'s 'model name', else :func:`platform.processor`)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _seeds_line(h: Headline, recorded: dict) -> str:
    """The seeds: those recorded in run.json and the config.json files, then the methods with several."""
    multi = []
    if h.sas is not None:
        s = h.sas.filter(pl.col("n_seeds") > 1).select("method", "base", "seeds").unique(["method", "base"])
        for r in s.sort("method", "base").iter_rows(named=True):
            seeds = ", ".join("run seed" if x is None else str(x) for x in r["seeds"])
            multi.append(f"{label(r['method'], r['base'])}: {seeds}")
    rec = ", ".join(f"{k} = {v}" for k, v in sorted(recorded.items())) or "none recorded"
    if not multi:
        return f"{rec}; every method trained with one seed (one seed: no spread)"
    return f"{rec}; several seeds: " + "; ".join(multi) + "; every other method one seed"


def provenance(run_dir: Path, h: Headline, date: str) -> list[tuple[str, str]]:
    """(field, value) rows of the document's provenance table."""
    eff = RunLayout(run_dir).efficiency
    meta = read_parquet_metadata(eff) if eff.exists() else {}
    rows = [("run", str(run_dir.resolve())), ("document generated (UTC)", date),
            ("commit (code that wrote this document)", git_commit())]
    if meta.get("git_commit"):
        rows.append(("commit that timed the run (efficiency.parquet)", str(meta["git_commit"])))
    rows.append(("machine (this document)", f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} "
                                            f"{platform.machine()}"))
    if eff.exists():
        e = pl.read_parquet(eff).select("device", "threads").unique().sort("device")
        devs = ", ".join(f"{r['device']} ({r['threads']} threads)" for r in e.iter_rows(named=True))
        rows.append(("machine (the run's timings)", f"{meta.get('machine', 'unknown')}; {devs}"))
    rows.append(("seeds", _seeds_line(h, run_facts(run_dir)["seeds"])))
    return rows


def _coverage_md(h: Headline) -> list[str]:
    if h.coverage is None:
        return ["Not computed in this run.", ""]
    lines = [f"Joint coverage on the test split, global quantile, alpha = {h.alpha:g} (target {1 - h.alpha:g}).", "",
             "| dataset | method | joint coverage | seeds |", "|---|---|---|---|"]
    for r in h.coverage.sort("dataset", "method", "base").iter_rows(named=True):
        ds = f"{r['dataset']}{' (shift set: no guarantee)' if r['shift'] else ''}"
        lines.append(f"| {ds} | {_md_cell(label(r['method'], r['base']))} | {spread(r)} | {r['n_seeds']} |")
    return lines + [""]


def _budget_md(h: Headline) -> list[str]:
    b = h.budgets
    if b is None:
        return ["No training budgets recorded in this run.", ""]
    lines = ["| model | epochs / cap | best epoch | optimiser steps | vs predictor | under-trained | wall s |",
             "|---|---|---|---|---|---|---|"]
    for r in b.iter_rows(named=True):
        ratio = "-" if not r["ref_steps"] else f"{r['steps'] / r['ref_steps']:.2f}x"
        under = "**yes**" if r["under_trained"] else ("-" if r["method"] == "predictor" else "no")
        lines.append(f"| {_md_cell(label(r['method'], r['variant']))} | {r['epochs']} / {r['max_epochs']} | "
                     f"{r['best_epoch']} | {r['steps']:,} | {ratio} | {under} | {r['seconds']:.0f} |")
    return lines + ["", "Under-trained: fewer than half the predictor's optimiser steps.", ""]


def _calibration_md(run_dir: Path) -> list[str]:
    rows = overall_calibration(run_dir)
    if not rows:
        return ["Not computed in this run (no error estimates in metres).", ""]
    lines = ["Mean over every test agent-step; SAS ignores this scale (ratio below 1: the raw estimate "
             "underestimates the error; the conformal radius rescales it).", "",
             "| method | dataset | mean estimate (m) | mean error (m) | estimate / error |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {_md_cell(label(r['method'], r['variant']))} | {r['dataset']} | {r['est']:.3f} | "
                     f"{r['err']:.3f} | {r['est'] / r['err']:.2f}x |")
    return lines + [""]


def results_markdown(run_dir: str | Path, date: str | None = None) -> str:
    """The Markdown document of RUN_DIR (or a pipeline out DIR with ``run/`` inside)."""
    run_dir = Path(run_dir)
    if (run_dir / "run").is_dir() and not (run_dir / "run.json").exists():
        run_dir = run_dir / "run"
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: no such run directory")
    date = date or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    h = headline(run_dir, read_metrics(RunLayout(run_dir).metrics), training_budgets(run_dir))
    lines = ["# Results", "", f"Generated from the run's tables by `satp report {run_dir} --markdown FILE`; do not "
             "edit by hand.", "", "| | |", "|---|---|"]
    lines += [f"| {_md_cell(k)} | {_md_cell(v)} |" for k, v in provenance(run_dir, h, date)]
    lines += ["", "## Verdict", ""] + [f"- {t}" for t, _ in verdict_items(h)] + [""]
    lines += ["## Headline", ""]
    for t in headline_tables(h):
        lines += table_md(t)
    lines += ["## Training budgets", ""] + _budget_md(h)
    lines += ["## Conformal coverage", ""] + _coverage_md(h)
    lines += ["## Raw estimate against the true error", ""] + _calibration_md(run_dir)
    return "\n".join(lines).rstrip() + "\n"


def write_markdown(run_dir: str | Path, path: str | Path) -> Path:
    """Write :func:`results_markdown` to ``path`` atomically; return it."""
    path = Path(path)
    text = results_markdown(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
