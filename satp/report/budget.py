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

from satp.contracts.methods import DEFAULT_VARIANT, split_seed, with_seed
from satp.report.data import display
from satp.report.results import UNDER_TRAINED, budget_rows

COLUMNS = ("method", "variant", "epochs", "max_epochs", "best_epoch", "steps", "samples_per_epoch", "batch_size",
           "lr", "patience", "seconds", "stopped_early", "converged", "metric")


def _method_of(rel: Path) -> tuple[str, str]:
    """(method, variant) of a training folder relative to RUN_DIR. A seed of a multi-seed run stays in the
    variant (``with_seed``), wherever the folder names it: ``sa/concat-lstm-distance-seed1``,
    ``baselines/mu/seed1`` and ``baselines/mu-seed1`` give ``concat-lstm-distance-seed1``, ``seed1``, ``seed1``."""
    seed, parts = None, []
    for p in rel.parts:
        base, s = split_seed(p)
        if s is not None:
            seed = s
            if base == DEFAULT_VARIANT:  # a folder that is only the seed ('seed1')
                continue
        parts.append(base)
    if parts[0] == "baselines":
        method, variant = parts[1], "/".join(parts[2:]) or DEFAULT_VARIANT
    elif parts[0] == "sa":
        method, variant = "sa", parts[1]
    else:
        method, variant = parts[0], "/".join(parts[1:]) or DEFAULT_VARIANT
    return method, with_seed(variant, seed)


def training_budgets(run_dir: str | Path) -> pl.DataFrame | None:
    """One row per training folder of RUN_DIR with a ``budget.json`` (None when there is none); a training still
    in its hidden staging folder (``.<name>.new/``: running, or killed and not yet resumed) is not a result."""
    run_dir = Path(run_dir)
    rows = []
    for f in sorted(run_dir.glob("**/budget.json")):
        if any(part.startswith(".") for part in f.parent.relative_to(run_dir).parts):
            continue
        rec = json.loads(f.read_text())
        method, variant = _method_of(f.parent.relative_to(run_dir))
        rows.append({"method": method, "variant": variant, **{k: rec.get(k) for k in COLUMNS[2:]}})
    return pl.DataFrame(rows, infer_schema_length=None).select(COLUMNS) if rows else None


def render_budgets(df: pl.DataFrame | None) -> str:
    """The budget table (id ``budget``): one row per trained model; a learned method with fewer than half the
    predictor's optimiser steps is marked under-trained (row class ``under``, column 'under-trained')."""
    df = budget_rows(df)
    if df is None:
        return '<p class="note" id="budget">No training budgets recorded in this run.</p>'
    head = ("<tr><th>method</th><th>epochs run / cap</th><th>best epoch</th><th>optimiser steps</th>"
            "<th>vs predictor</th><th>under-trained</th>"
            "<th>batch</th><th>lr</th><th>patience</th><th>wall s</th><th>stopped early</th><th>converged</th></tr>")
    body = []
    for r in df.iter_rows(named=True):  # one row per trained model: presentation only
        name = display(r["method"], r["variant"]) + ("" if r["variant"] == "default" else f" [{r['variant']}]")
        conv = "yes" if r["converged"] else '<b class="bad">no</b>'
        ratio = "-" if not r["ref_steps"] else f"{r['steps'] / r['ref_steps']:.2f}x"
        under = '<b class="bad">yes</b>' if r["under_trained"] else ("-" if r["method"] == "predictor" else "no")
        cls = " class='under'" if r["under_trained"] else ""
        body.append(
            f"<tr data-budget='{escape(r['method'])}|{escape(r['variant'])}'{cls}><td>{escape(name)}</td>"
            f"<td>{r['epochs']} / {r['max_epochs']}</td><td>{r['best_epoch']}</td><td>{r['steps']:,}</td>"
            f"<td>{ratio}</td><td>{under}</td>"
            f"<td>{r['batch_size']}</td><td>{r['lr']:g}</td><td>{r['patience'] or '-'}</td>"
            f"<td>{r['seconds']:.1f}</td><td>{'yes' if r['stopped_early'] else 'no'}</td><td>{conv}</td></tr>")
    cap = ("<p class='cap'>Every learned method's training (MC dropout is the stage-1 predictor, and so is the deep "
           "ensemble's member 0, so the predictor's row is that member's budget; the no-learning "
           "floors train nothing except the fitted floors, gradient-boosted regressions). Converged: the best "
           "validation epoch is before the last, or the validation metric moved less than 1 % over the last five "
           f"epochs. A method marked 'no' was still improving when its epoch cap ended it. Under-trained: fewer "
           f"than {UNDER_TRAINED:g} x the predictor's optimiser steps (column 'vs predictor'; the mean over the "
           "predictor's seeds); such a row's SAS says little about the method.</p>")
    return f"<table class='budget' id='budget'>{head}{''.join(body)}</table>{cap}"
