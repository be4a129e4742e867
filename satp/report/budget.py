"""The training budget of every learned method, shown beside Table I.

Each training folder holds ``budget.json`` (written by ``satp.engine.training.fit``):
epochs run of the cap, best epoch, optimiser steps, batch size, learning
rate, early-stopping patience, wall seconds, whether it stopped early and
whether it converged (best epoch before the last, or a flat validation curve
over the last five epochs). A reader sees whether the comparison was fair.
"""

from __future__ import annotations

import json
from html import escape
from pathlib import Path

import polars as pl

from satp.report.data import display

COLUMNS = ("method", "variant", "epochs", "max_epochs", "best_epoch", "steps", "samples_per_epoch", "batch_size",
           "lr", "patience", "seconds", "stopped_early", "converged", "metric")


def _method_of(rel: Path) -> tuple[str, str]:
    parts = rel.parts
    if parts[0] == "baselines":
        return parts[1], parts[2] if len(parts) > 2 else "default"
    if parts[0] == "sa":
        return "sa", parts[1]
    return parts[0], "default"


def training_budgets(run_dir: str | Path) -> pl.DataFrame | None:
    """One row per training folder of RUN_DIR with a ``budget.json`` (None when there is none)."""
    run_dir = Path(run_dir)
    rows = []
    for f in sorted(run_dir.glob("**/budget.json")):
        rec = json.loads(f.read_text())
        method, variant = _method_of(f.parent.relative_to(run_dir))
        rows.append({"method": method, "variant": variant, **{k: rec.get(k) for k in COLUMNS[2:]}})
    return pl.DataFrame(rows, infer_schema_length=None).select(COLUMNS) if rows else None


def render_budgets(df: pl.DataFrame | None) -> str:
    if df is None or df.height == 0:
        return '<p class="note">No training budgets recorded in this run.</p>'
    head = ("<tr><th>method</th><th>epochs run / cap</th><th>best epoch</th><th>optimiser steps</th>"
            "<th>batch</th><th>lr</th><th>patience</th><th>wall s</th><th>stopped early</th><th>converged</th></tr>")
    body = []
    for r in df.iter_rows(named=True):  # one row per trained model: presentation only
        name = display(r["method"]) + ("" if r["variant"] == "default" else f" [{r['variant']}]")
        conv = "yes" if r["converged"] else '<b class="bad">no</b>'
        body.append(
            f"<tr data-budget='{escape(r['method'])}|{escape(r['variant'])}'><td>{escape(name)}</td>"
            f"<td>{r['epochs']} / {r['max_epochs']}</td><td>{r['best_epoch']}</td><td>{r['steps']:,}</td>"
            f"<td>{r['batch_size']}</td><td>{r['lr']:g}</td><td>{r['patience'] or '-'}</td>"
            f"<td>{r['seconds']:.1f}</td><td>{'yes' if r['stopped_early'] else 'no'}</td><td>{conv}</td></tr>")
    cap = ("<p class='cap'>Every learned method's training (MC dropout is the stage-1 predictor, and so is the deep "
           "ensemble's member 0, so the predictor's row is that member's budget; the no-learning "
           "floors train nothing except the fitted floor, a gradient-boosted regression). Converged: the best "
           "validation epoch is before the last, or the validation metric moved less than 1 % over the last five "
           "epochs. A method marked 'no' was still improving when its epoch cap ended it.</p>")
    return f"<table class='budget'>{head}{''.join(body)}</table>{cap}"
