"""HTML scaffolding of the report: inline CSS, sections, images as data URIs (no network)."""

from __future__ import annotations

import json
from html import escape

CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:0;background:#f6f7f9;color:#1d232b}
main{max-width:1360px;margin:0 auto;padding:18px 28px 60px}
h1{font-size:26px;margin:8px 0 4px} h2{font-size:20px;margin:34px 0 8px;border-bottom:2px solid #d5dae1;padding-bottom:4px}
h3{font-size:15px;margin:18px 0 6px}
p.meta{color:#4a5563;margin:2px 0 14px;font-size:13px}
p.note{color:#8a5a00;background:#fff6e0;border-left:4px solid #f0b400;padding:6px 10px;margin:6px 0;font-size:13px}
p.cap{font-size:12.5px;color:#4a5563;margin:4px 0 12px;max-width:1100px}
table{border-collapse:collapse;font-size:12.5px;background:#fff;margin:4px 0}
th,td{border:1px solid #cfd5dd;padding:4px 7px;text-align:center;vertical-align:top}
thead th{background:#e9edf2} th.rowh{text-align:left;background:#f3f5f8;font-weight:600;white-space:nowrap}
td .main{display:block;font-weight:600;font-variant-numeric:tabular-nums;white-space:nowrap}
td .ci{display:block;font-size:10.5px;color:#5d6875;white-space:nowrap}
td.na{color:#9aa3ad}
tr.na>td,tr.na>th{color:#9aa3ad;background:#f1f2f4}
tr.under>td,tr.under>th{background:#fdeeee}
b.bad{color:#b00020}
section.verdict{background:#fff;border:2px solid #2d5f8a;border-radius:6px;padding:4px 18px 8px;margin:12px 0 18px}
section.verdict h2{border:none;margin:10px 0 4px} section.verdict li{margin:3px 0;font-size:13.5px}
.pair{display:flex;flex-wrap:wrap;gap:22px;align-items:flex-start}
.pair>div{min-width:0}
.lbl{font-size:11.5px;font-weight:700;text-transform:uppercase;letter-spacing:.04em;color:#2d5f8a;margin:2px 0}
.paperbox .lbl{color:#7a6a3a}
table.paper{background:#fbf8ef;color:#4f4a3c} table.paper thead th{background:#f1ead6}
img{max-width:100%;background:#fff;border:1px solid #d5dae1;margin:4px 0}
details{margin:6px 0} summary{cursor:pointer;font-size:13px;font-weight:600}
pre{background:#fff;border:1px solid #d5dae1;padding:8px;font-size:11.5px;overflow:auto;max-height:380px}
table.kv th{text-align:left;background:#f3f5f8}
"""


def section(title: str, body: str, anchor: str = "") -> str:
    a = f' id="{escape(anchor)}"' if anchor else ""
    return f"<section{a}><h2>{escape(title)}</h2>{body}</section>"


def img(b64: str | None, alt: str, note: str = "Not computed in this run.") -> str:
    if b64 is None:
        return f'<p class="note">{escape(note)}</p>'
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{b64}">'


def kv_table(pairs: list[tuple[str, object]]) -> str:
    rows = "".join(f"<tr><th>{escape(str(k))}</th><td style='text-align:left'>{escape(str(v))}</td></tr>" for k, v in pairs)
    return f'<table class="kv"><tbody>{rows}</tbody></table>'


def json_details(name: str, obj) -> str:
    return f"<details><summary>{escape(name)}</summary><pre>{escape(json.dumps(obj, indent=2, sort_keys=True, default=str))}</pre></details>"


def page(title: str, meta: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{escape(title)}</title><style>{CSS}</style></head>"
        f"<body><main><h1>{escape(title)}</h1><p class=\"meta\">{meta}</p>{body}</main></body></html>\n"
    )
