"""Tables I-VI of the paper as HTML, computed from a run's ``metrics`` table, with the paper's beside.

Every number in a run table sits in ``<span class="v" data-field=F>`` inside a
``<td data-m="table|method|variant|dataset|split|error_kind|agent_group">``
cell, so a test can check it against the metrics row it came from. AUCOC and
mean errors are metres, printed to 3 decimals like the paper; SAS is unitless.
"""

from __future__ import annotations

import math
from html import escape

import polars as pl

from satp.contracts.methods import split_seed
from satp.report import paper
from satp.report.data import DATASET_DISPLAY, GROUP_DISPLAY, dataset_rank, display, method_rank, split_rank

TABLES = ("I", "II", "III", "IV", "V", "VI")
TITLES = {
    "I": "Table I. Comparison of different methods: AUCOC (m, lower is better) / SAS (higher is better)",
    "II": "Table II. SAS for different input forms and basic models of the error estimation submodule",
    "III": "Table III. SAS for different output forms (error labels) of the self-awareness module",
    "IV": "Table IV. AUCOC (m) / SAS for different training processes",
    "V": "Table V. Results per future step: AUCOC_random / AUCOC_self-awareness / AUCOC_optimal (m) / SAS",
    "VI": "Table VI. SAS for different types of traffic participants",
}
KEY = ("paper_table", "method", "variant", "dataset", "split", "error_kind", "agent_group")
NOT_COMPUTED = '<p class="note">Not computed in this run.</p>'


def fmt(x, field: str = "") -> str:
    """How a value is printed: n as an integer, everything else to 3 decimals, NaN/None as 'n/a'."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if field == "n":
        return str(int(x))
    return f"{float(x):.3f}"


def _v(row: dict, field: str) -> str:
    return f'<span class="v" data-field="{field}">{fmt(row[field], field)}</span>'


def _cell(row: dict, table: str) -> str:
    sas = _v(row, "sas")
    ci = f'<span class="ci">95% CI [{_v(row, "sas_lo")}, {_v(row, "sas_hi")}]</span>'
    n = f'n = {_v(row, "n")}'
    if table in ("I", "IV"):
        main = f'{_v(row, "aucoc")}/{sas}'
        n = f'mean error {_v(row, "mean_error")} m, {n}'
    elif table == "V":
        main = f'{_v(row, "aucoc_random")}/{_v(row, "aucoc")}/{_v(row, "aucoc_optimal")}/{sas}'
    else:
        main = sas
    key = "|".join(escape(str(row[k])) for k in KEY)
    return f'<td data-m="{key}"><span class="main">{main}</span>{ci}<span class="ci">{n}</span></td>'


def parse_variant(variant: str) -> dict[str, str]:
    """``<fusion>-<estimator>-<label>[-suffix]`` -> parts; unknown forms give {'variant': variant}."""
    parts = variant.split("-")
    if len(parts) >= 3:
        return {"fusion": parts[0], "estimator": parts[1], "label": parts[2], "suffix": "-".join(parts[3:])}
    return {"variant": variant}


def _row_header(table: str, r: dict, many_methods: bool) -> list[str]:
    """Header cells of a row: its label column(s)."""
    name = display(r["method"], r["variant"])
    var = "" if r["variant"] == "default" else r["variant"]
    pv = parse_variant(r["variant"])
    if table == "II":
        fus = {"gf": "GF", "add": "add", "concat": "concat"}.get(pv.get("fusion", ""), pv.get("fusion", var))
        est = {"none": "-", "mlp": "MLP", "conv": "Conv", "lstm": "LSTM"}.get(pv.get("estimator", ""), pv.get("estimator", ""))
        tail = f' ({pv["label"]}{"-" + pv["suffix"] if pv.get("suffix") else ""})' if pv.get("label") not in (None, "distance") or pv.get("suffix") else ""
        return [escape(fus), escape(est + tail)]
    if table == "III":
        lab = pv.get("label", var).capitalize()
        rest = f' ({pv["fusion"]}-{pv["estimator"]}{"-" + pv["suffix"] if pv.get("suffix") else ""})' if "fusion" in pv else ""
        return [escape(lab + rest)]
    if table == "IV":
        single = r["method"] == "joint" or split_seed(r["variant"])[0].endswith("-joint")  # a seed's too
        proc = "Single-stage (weighting)" if single else "Two-stage (ours)" if r["method"] == "sa" else name
        return [escape(proc + (f" [{var}]" if var else ""))]
    if table == "V":
        step = r["error_kind"].removeprefix("step")
        label = f"{step} ({0.5 * int(step):.1f} s)" if step.isdigit() else r["error_kind"]
        return [escape(label + (f" - {name}" if many_methods else ""))]
    if table == "VI":
        g = GROUP_DISPLAY.get(r["agent_group"], r["agent_group"])
        return [escape(g + (f" - {name}" if many_methods else ""))]
    label = name + (f" [{var}]" if var else "")
    if r["agent_group"] != "all":
        label += f" ({GROUP_DISPLAY.get(r['agent_group'], r['agent_group'])})"
    return [escape(label)]


def _col_label(dataset: str, split: str) -> str:
    d = DATASET_DISPLAY.get(dataset, dataset)
    return d if split == "test" else f"{d} ({split})"


def _sorted_rows(df: pl.DataFrame, table: str) -> list[tuple]:
    keys = df.select("method", "variant", "agent_group", "error_kind" if table == "V" else pl.lit("").alias("k")).unique().rows()
    order = {"small_vehicle": 0, "big_vehicle": 1, "pedestrian": 2, "two_wheeler": 3, "unknown": 4}

    def rank(k):
        m, v, g, e = k
        step = int(e[4:]) if e.startswith("step") and e[4:].isdigit() else 0
        pv = parse_variant(v)
        fus = {"gf": 0, "add": 1, "concat": 2}.get(pv.get("fusion", ""), 3)
        est = {"none": 0, "mlp": 1, "conv": 2, "lstm": 3}.get(pv.get("estimator", ""), 4)
        lab = {"velocity": 0, "position": 1, "distance": 2}.get(pv.get("label", ""), 3)
        return (method_rank(m), fus, est, lab, v, order.get(g, 9), g, step, e)

    return sorted(keys, key=rank)


def render_table(metrics: pl.DataFrame | None, table: str) -> str:
    """HTML of one of this run's Tables I-VI, or a 'not computed' note."""
    if metrics is None:
        return NOT_COMPUTED
    df = metrics.filter(pl.col("paper_table") == table)
    if table != "VI":
        df = df.filter(pl.col("agent_group") == "all") if (df["agent_group"] == "all").any() else df
    if table != "V":
        df = df.filter(pl.col("error_kind").is_in(["ade", "fde"]))
    if df.height == 0:
        return NOT_COMPUTED
    colsets = sorted(df.select("dataset", "split").unique().rows(), key=lambda r: (dataset_rank(r[0]), split_rank(r[1])))
    kinds = ["ade", "fde"] if table != "V" else [None]
    many = df["method"].n_unique() > 1 or df["variant"].n_unique() > 1
    lookup = {}
    for r in df.iter_rows(named=True):
        k = (r["method"], r["variant"], r["agent_group"], r["error_kind"] if table == "V" else "")
        lookup[(k, r["dataset"], r["split"], r["error_kind"] if table != "V" else None)] = r
    head_names = {"II": ["Input", "basic model"], "III": ["Error label"], "IV": ["Training process"],
                  "V": ["Moment"], "VI": ["Type"]}.get(table, ["Method"])
    h1 = "".join(f'<th rowspan="{2 if table != "V" else 1}">{h}</th>' for h in head_names)
    h1 += "".join(f'<th colspan="{len(kinds)}">{escape(_col_label(d, s))}</th>' for d, s in colsets)
    h2 = "" if table == "V" else "<tr>" + "".join("<th>ADE</th><th>FDE</th>" for _ in colsets) + "</tr>"
    body = []
    for k in _sorted_rows(df, table):
        first = lookup.get(next(((k, d, s, e) for d, s in colsets for e in kinds if (k, d, s, e) in lookup)))
        cells = "".join(f"<th class='rowh'>{c}</th>" for c in _row_header(table, first, many))
        for d, s in colsets:
            for e in kinds:
                r = lookup.get((k, d, s, e))
                cells += _cell(r, table) if r else '<td class="na">-</td>'
        body.append(f"<tr>{cells}</tr>")
    return f'<table class="run" data-table="{table}"><thead><tr>{h1}</tr>{h2}</thead><tbody>{"".join(body)}</tbody></table>'


# ------------------------------------------------------------------ the paper's tables


def _p(x) -> str:
    return "-" if x is None else f"{x:.3f}"


def _paper_head(first: list[str], extra: tuple[str, ...] = ()) -> str:
    h = "".join(f'<th rowspan="2">{c}</th>' for c in first)
    x = "".join(f'<th rowspan="2">{c}</th>' for c in extra)
    return (f'<thead><tr>{h}<th colspan="2">SinD</th><th colspan="2">VA</th>{x}</tr><tr>'
            '<th>ADE</th><th>FDE</th><th>ADE</th><th>FDE</th></tr></thead>')


def render_paper(table: str) -> str:
    """HTML of the paper's own Table ``table`` (paper, on its data)."""
    rows = []
    if table == "I":
        head = _paper_head(["Method"], ("params", "ms/frame"))
        for m, (cells, params, ms) in paper.TABLE_I.items():
            rows.append(f"<tr><th class='rowh'>{escape(display(m))}</th>" + "".join(f"<td>{a:.3f}/{s:.3f}</td>" for a, s in cells)
                        + f"<td>{params:,}</td><td>{ms:.2f}</td></tr>")
    elif table == "II":
        head = _paper_head(["Input", "basic model"])
        for (f, e), v in paper.TABLE_II.items():
            rows.append(f"<tr><th class='rowh'>{ {'gf': 'GF'}.get(f, f)}</th><th class='rowh'>{ {'none': '-', 'mlp': 'MLP', 'conv': 'Conv', 'lstm': 'LSTM'}[e]}</th>"
                        + "".join(f"<td>{_p(x)}</td>" for x in v) + "</tr>")
    elif table == "III":
        head = _paper_head(["Error label"])
        for lab, v in paper.TABLE_III.items():
            rows.append(f"<tr><th class='rowh'>{lab.capitalize()}</th>" + "".join(f"<td>{_p(x)}</td>" for x in v) + "</tr>")
    elif table == "IV":
        head = _paper_head(["Training process"])
        for m, v in paper.TABLE_IV.items():
            name = {"joint": "Weighting (single-stage)", "sa": "Two-stage (ours)"}[m]
            rows.append(f"<tr><th class='rowh'>{name}</th>" + "".join(f"<td>{a:.3f}/{s:.3f}</td>" for a, s in v) + "</tr>")
    elif table == "V":
        head = "<thead><tr><th>Moment</th><th>SinD</th><th>VA</th></tr></thead>"
        for step, v in paper.TABLE_V.items():
            rows.append(f"<tr><th class='rowh'>{step} ({0.5 * step:.1f} s)</th>"
                        + "".join("<td>" + "/".join(f"{x:.3f}" for x in v[d]) + "</td>" for d in ("SinD", "VA")) + "</tr>")
    elif table == "VI":
        head = _paper_head(["Type"])
        for g, v in paper.TABLE_VI.items():
            rows.append(f"<tr><th class='rowh'>{GROUP_DISPLAY[g]}</th>" + "".join(f"<td>{_p(x)}</td>" for x in v) + "</tr>")
    else:
        raise ValueError(f"no paper table {table}")
    return f'<table class="paper" data-paper="{table}">{head}<tbody>{"".join(rows)}</tbody></table>'
