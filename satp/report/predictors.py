"""Report section "Predictors side by side": every predictor of a run, its ADE / FDE and its self-awareness.

Shown when the run holds more than its own predictor and constant velocity
(``RUN_DIR/predictors/<NAME>/``, ``satp import-predictions``); the numbers are
:func:`satp.eval.predictors.predictor_summary`'s. Each imported predictor has its
own full report (``RUN_DIR/predictors/<NAME>/report/index.html``).
"""

from __future__ import annotations

from html import escape
from pathlib import Path

from satp.contracts.layout import RunLayout
from satp.eval.predictors import predictor_summary
from satp.io import read_json
from satp.report.page import section


def predictor_title(run_dir: str | Path) -> str | None:
    """The report title of a run whose stage-1 predictor was brought by the user (None for GRIP++)."""
    src = RunLayout(run_dir).predictor_source
    if not src.exists():
        return None
    name = read_json(src).get("name", Path(run_dir).name)
    return f"{name}: self-awareness report (imported predictor)"


def _num(v, unit: str = "") -> str:
    return "<td class='na'>-</td>" if v is None else f"<td>{v:.3f}{unit}</td>"


def predictors_section(run_dir: str | Path) -> str:
    """The section's HTML; empty when the run has no further predictors."""
    run_dir = Path(run_dir)
    if not RunLayout(run_dir).predictors_root.is_dir():
        return ""
    df = predictor_summary(run_dir)
    test = df.filter(df["split"] == "test")
    if test.height == 0:
        return ""
    rows = []
    for r in test.iter_rows(named=True):  # one row per predictor: presentation only
        sa = r["sa_variant"] or "not computed"
        best = r["sa_best_variant"] or "-"
        rows.append(f"<tr><th class='rowh'>{escape(r['predictor'])}</th><td>{escape(r['source'])}</td>"
                    f"<td>{r['n_agents']}</td>{_num(r['ade'])}{_num(r['fde'])}<td>{escape(sa)}</td>"
                    f"{_num(r['sa_sas_ade'])}{_num(r['sa_sas_fde'])}<td>{escape(best)}</td>"
                    f"{_num(r['sa_best_sas_ade'])}{_num(r['sa_best_sas_fde'])}<td>{escape(r['floor_best'] or '-')}</td>"
                    f"{_num(r['floor_best_sas_ade'])}{_num(r['floor_best_sas_fde'])}</tr>")
    head = ("<thead><tr><th>predictor</th><th>source</th><th>test agents</th><th>ADE (m)</th><th>FDE (m)</th>"
            "<th>SA variant</th><th>SAS ADE</th><th>SAS FDE</th><th>best SA variant</th><th>SAS ADE</th>"
            "<th>SAS FDE</th><th>best no-learning floor</th><th>SAS ADE</th><th>SAS FDE</th></tr></thead>")
    cap = ("<p class='cap'>Every predictor of this run on the test split: its own ADE / FDE, and the "
           "self-awareness module trained on its cache (the paper's variant, else the first trained, and the "
           "variant with the highest mean SAS) beside the best no-learning floor on the same trajectories (all "
           "agents, SAS averaged over the test datasets). "
           "Imported predictors have their own report in <code>predictors/NAME/report/</code>; "
           "<code>satp query RUN \"SELECT * FROM predictor_summary\"</code> has every split.</p>")
    return section("Predictors side by side", cap + f"<table>{head}<tbody>{''.join(rows)}</tbody></table>",
                   "predictors")
