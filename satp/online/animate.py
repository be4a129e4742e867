"""A self-contained HTML animation of a replay: no server, no CDN (inline JSON, SVG and a small JS player).

Per predicting step: every reported agent's position (dot), predicted
trajectory (blue line), its uncertainty as circles at the predicted points
(the conformal radius r(t) when the run is calibrated, else the error estimate
est(t), metres; none for the plain uncalibrated predictor), failure alarms in
red and, after the fact, the true future (green dashes, the record's own grid
positions from :func:`satp.data.resample.resample_frame`). World metres, y up.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
import polars as pl

from satp.io import atomic_path

MAX_STEPS = 600

_PAGE = """<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;margin:12px}} svg{{border:1px solid #ccc;background:#fafafa}}
#info{{font-size:13px;color:#333}} .legend span{{margin-right:14px;font-size:13px}}</style></head>
<body><h3>{title}</h3>
<div class="legend"><span style="color:#1f5fbf">&#9644; prediction</span>
<span style="color:#1f5fbf">&#9711; {circle}</span><span style="color:#d62728">&#9679; alarm</span>
<span style="color:#2ca02c">- - ground truth</span><span style="color:#777">&#9679; agent at t0</span></div>
<div><button id="play">play</button> <input id="slider" type="range" min="0" max="0" value="0" style="width:60%">
<span id="info"></span></div>
<svg id="scene" width="900" height="700" viewBox="{vb}" preserveAspectRatio="xMidYMid meet"></svg>
<script>
const D = {data};
const svg = document.getElementById("scene"), slider = document.getElementById("slider");
const info = document.getElementById("info"), NS = "http://www.w3.org/2000/svg";
slider.max = D.steps.length - 1;
const sw = D.scale;
function el(name, attrs) {{ const e = document.createElementNS(NS, name);
  for (const k in attrs) e.setAttribute(k, attrs[k]); return e; }}
function pts(a) {{ return a.map(p => p[0] + "," + (-p[1])).join(" "); }}
function draw(i) {{
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const s = D.steps[i]; if (!s) return;
  let alarms = 0;
  for (const a of s.agents) {{
    const col = a.alarm ? "#d62728" : "#1f5fbf"; if (a.alarm) alarms++;
    const gt = D.gt[a.id]; const g = [];
    if (gt) for (let j = 0; j <= D.T; j++) {{ const p = gt[s.k + j - gt[0] + 1]; if (p) g.push(p); }}
    if (g.length > 1) svg.appendChild(el("polyline", {{points: pts(g), fill: "none", stroke: "#2ca02c",
      "stroke-width": sw, "stroke-dasharray": (3 * sw) + "," + (2 * sw)}}));
    if (a.r) a.pred.forEach((p, j) => {{ if (isFinite(a.r[j])) svg.appendChild(el("circle", {{cx: p[0], cy: -p[1],
      r: Math.max(a.r[j], 0), fill: col, "fill-opacity": 0.06, stroke: col, "stroke-opacity": 0.35,
      "stroke-width": sw * 0.5}})); }});
    svg.appendChild(el("polyline", {{points: pts([a.pos].concat(a.pred)), fill: "none", stroke: col,
      "stroke-width": sw * 1.5}}));
    svg.appendChild(el("circle", {{cx: a.pos[0], cy: -a.pos[1], r: sw * 2.5, fill: a.alarm ? col : "#777"}}));
  }}
  info.textContent = "t0 = " + s.t0.toFixed(2) + " s, " + s.agents.length + " agents, " + alarms + " alarms";
}}
slider.oninput = () => draw(+slider.value);
let timer = null;
document.getElementById("play").onclick = function () {{
  if (timer) {{ clearInterval(timer); timer = null; this.textContent = "play"; return; }}
  this.textContent = "pause";
  timer = setInterval(() => {{ slider.value = (+slider.value + 1) % D.steps.length; draw(+slider.value); }},
                      1000 / D.hz);
}};
draw(0);
</script></body></html>
"""


def _round(a: np.ndarray) -> list:
    return np.round(np.asarray(a, dtype=np.float64), 2).tolist()


def _ground_truth(tracks: pl.DataFrame, hz: float) -> dict:
    """{track_id: [k0, [x, y] or None, ...]}: the record's grid positions (k0 = first grid index)."""
    from satp.data.resample import resample_frame

    g = resample_frame(tracks, hz).select("track_id", "frame", "x", "y")
    out = {}
    for (tid,), d in g.partition_by(["track_id"], as_dict=True).items():
        f = d["frame"].to_numpy()
        xy = np.full((int(f.max() - f.min()) + 1, 2), np.nan)
        xy[f - f.min()] = d.select("x", "y").to_numpy()
        out[str(tid)] = [int(f.min()), *[None if np.isnan(p[0]) else _round(p) for p in xy]]
    return out


def write_animation(path: str | Path, tracks: pl.DataFrame, results: list, hz: float, title: str = "replay",
                    max_steps: int = MAX_STEPS) -> Path:
    """Write the page for the predicting ``results`` (StepResult list) of a replay of ``tracks``; returns the path."""
    path = Path(path)
    if len(results) > max_steps:
        results = [results[i] for i in np.linspace(0, len(results) - 1, max_steps).round().astype(int)]
    steps, allxy = [], [tracks.select("x", "y").to_numpy()]
    for r in results:
        circ = r.radius if r.radius is not None else r.est
        ags = []
        for i in range(r.n):
            a = {"id": str(r.track_id[i]), "pos": _round(r.position[i]), "pred": _round(r.pred[i]),
                 "alarm": bool(r.alarm[i]) if r.alarm is not None else False}
            if circ is not None:
                a["r"] = [x if np.isfinite(x) else None for x in _round(np.minimum(circ[i], 1e4))]
            ags.append(a)
            allxy.append(r.pred[i])
        steps.append({"t0": float(r.t0), "k": int(round(r.t0 * hz)), "agents": ags})
    xy = np.concatenate(allxy)
    lo, hi = xy.min(0) - 5.0, xy.max(0) + 5.0
    span = float(max(hi - lo))
    vb = f"{lo[0]:.2f} {-hi[1]:.2f} {hi[0] - lo[0]:.2f} {hi[1] - lo[1]:.2f}"
    T = results[0].pred.shape[1] if results else 0
    circle = ("conformal radius" if results and results[0].radius is not None else
              "error estimate" if results and results[0].est is not None else "(no estimate)")
    data = {"steps": steps, "gt": _ground_truth(tracks, hz), "T": T, "hz": hz, "scale": round(span / 600.0, 4)}
    page = _PAGE.format(title=html.escape(title), vb=vb, circle=circle,
                        data=json.dumps(data, separators=(",", ":")).replace("</", "<\\/"))
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path
