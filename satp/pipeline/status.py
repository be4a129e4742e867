"""Where a pipeline ``--out`` folder stands: every stage's state and the methods the run holds.

:func:`status` reads ``DIR/manifests/<stage>.json`` (done, with its key),
``<stage>.started`` (begun, not finished) and ``<stage>.failed`` (the error),
and recomputes each stage's key from the config the way ``satp run`` would
(:func:`satp.pipeline.stages.stage_key`: parameters, the keys of the stages it
depends on, raw input hashes, the code version). A stage is

- ``done``: its manifest's key is what the current config and code give;
- ``stale``: done, but with another key (a parameter, an input or the code
  changed): the next ``satp run`` re-runs it;
- ``failed``: its last attempt raised (the error is shown);
- ``running``: begun, and a process holds the out folder's lock now;
- ``interrupted``: begun, nobody holds the lock (killed): the next run
  resumes it when the key is unchanged, else starts it afresh;
- ``disabled``: the config does not enable it;
- ``not run``: none of these files.

The config is the one given (``config=``, ``--config``), else the one the
run recorded in its manifests (``run.config``, relative to ``manifests/``,
with the run's ``--set`` overrides). Without either, done stages are shown as
``done`` unchecked. It also lists ``DIR/run/predictions`` and
``DIR/run/diagnostics`` (method, variant, rows), and the same two of every further predictor of the run
(``[predictors.NAME]``, bring your own: ``DIR/run/predictors/NAME/``, a run folder of its own).

A running stage shows how long it has been running (from its ``.started``
file) and the run's start separately. A ``satp assess`` out folder (with
``assess.json``) is shown as its steps (:func:`assess_status`), not as a
pipeline whose stages were never run.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from satp.contracts.layout import OutLayout, RunLayout
from satp.contracts.paths import resolve_recorded
from satp.io import read_json
from satp.locks import holder_if_locked
from satp.pipeline.config import PIPELINE_DIR, find_config, load_config, read_config
from satp.pipeline.stages import STAGES, Ctx, stage_key

STATES = ("done", "stale", "failed", "running", "interrupted", "disabled", "not run")


def _read(path: Path) -> dict | None:
    try:
        return read_json(path)
    except (OSError, ValueError):
        return None


def _recorded_run(man: Path) -> dict | None:
    """The ``run`` record (config, overrides) of the newest manifest that has one."""
    files = sorted((p for p in man.glob("*") if p.suffix in (".json", ".started", ".failed")),
                   key=lambda p: p.stat().st_mtime, reverse=True)
    for p in files:
        rec = _read(p)
        if isinstance(rec, dict) and isinstance(rec.get("run"), dict) and rec["run"].get("config"):
            return rec["run"]
    return None


def _config(man: Path, config: str | Path | None, overrides: list[str] | None) -> tuple[Path | None, list[str], str]:
    if config is not None:
        return find_config(config), list(overrides or []), "given"
    rec = _recorded_run(man)
    if rec is None:
        return None, [], "none recorded"
    path = resolve_recorded(rec["config"], man)
    if not path.exists() and (PIPELINE_DIR / Path(rec["config"]).name).exists():
        path = PIPELINE_DIR / Path(rec["config"]).name  # the folder moved: a shipped config of that name
    if not path.exists():
        return None, [], f"recorded {rec['config']} (missing)"
    return path, list(overrides if overrides is not None else rec.get("overrides", [])), "recorded in the manifests"


def _outputs(folder: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    rows = []
    for p in sorted(q for q in folder.glob("*.parquet") if q.is_file()) if folder.is_dir() else []:
        method, _, variant = p.stem.partition("__")
        try:
            n = pq.read_metadata(p).num_rows
        except (OSError, ValueError):
            n = None
        rows.append({"method": method, "variant": variant or "default", "rows": n, "file": p.name})
    return rows


def _extra_predictors(run: Path) -> list[dict[str, Any]]:
    """The further predictors of RUN_DIR (``RUN_DIR/predictors/NAME/``, the ``predictors`` stage or
    ``satp import-predictions``): [{"name", "predictions", "diagnostics"}] sorted by name, each list as
    :func:`_outputs` gives it."""
    root = RunLayout(run).predictors_root
    subs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    return [{"name": p.name, "predictions": _outputs(RunLayout(p).predictions),
             "diagnostics": _outputs(RunLayout(p).diagnostics)} for p in subs]


def _why(done: dict, want: dict) -> str:
    """What differs between a stage's recorded manifest and the one the current config and code give."""
    what = []
    if done.get("params") != want.get("params"):
        what.append("its parameters changed")
    if done.get("inputs") != want.get("inputs"):
        ups = sorted(k for k in set(done.get("inputs", {})) | set(want.get("inputs", {}))
                     if done.get("inputs", {}).get(k) != want.get("inputs", {}).get(k))
        what.append(f"its inputs changed ({', '.join(ups)})")
    if done.get("code_version") != want.get("code_version"):
        what.append(f"the code changed ({done.get('code_version')} -> {want.get('code_version')})")
    return "; ".join(what) or "its key changed"


def _running(started: Path, lock: dict) -> str:
    """'for 3 min 12 s (since 14:02:11), by pid N': the stage's own start (its .started file), not the run's."""
    try:
        t0 = started.stat().st_mtime
    except OSError:
        return f"by pid {lock.get('pid', '?')} (run since {lock.get('since', '?')})"
    secs = max(0.0, time.time() - t0)
    took = f"{int(secs // 60)} min {int(secs % 60)} s" if secs >= 60 else f"{secs:.0f} s"
    return (f"for {took} (since {time.strftime('%H:%M:%S', time.localtime(t0))}), by pid {lock.get('pid', '?')} "
            f"(run since {lock.get('since', '?')})")


def assess_status(out: str | Path) -> dict:
    """The steps of a ``satp assess`` out folder (OUT/assess.json: its last call) and the methods it holds.

    Each step is ``done`` (with its seconds; ``skipped``: up to date in that call), ``disabled`` (the
    trained run has no such method), ``failed`` or ``not run`` (after a failed step). The trained run's
    checkpoints are not re-hashed here: a new ``satp assess`` does that and skips what is up to date.
    """
    out = Path(out)
    lay = OutLayout(out)
    rec = read_json(lay.assess_json)
    steps = []
    for name, state in rec.get("status", {}).items():
        secs = rec.get("seconds", {}).get(name)
        if state in ("ran", "skipped") and lay.manifest(name).exists():
            took = f"{secs:.1f} s" if state == "ran" and isinstance(secs, (int, float)) else "up to date in that call"
            steps.append({"stage": name, "state": "done", "detail": took})
        elif state == "failed":
            steps.append({"stage": name, "state": "failed", "detail": "failed in the last call (see assess.log)"})
        elif state == "disabled":
            steps.append({"stage": name, "state": "disabled", "detail": "the trained run has no such method"})
        else:
            steps.append({"stage": name, "state": "not run", "detail": ""})
    run = OutLayout(out).run
    return {"out": str(out), "kind": "assess", "config": None,
            "config_source": f"satp assess of {rec.get('trained_run', '?')} on {rec.get('raw', '?')} "
                              f"({rec.get('dataset', '?')})",
            "overrides": [], "lock": holder_if_locked(out), "stages": steps,
            "predictions": _outputs(RunLayout(run).predictions), "diagnostics": _outputs(RunLayout(run).diagnostics),
            "predictors": _extra_predictors(run)}


def status(out: str | Path, config: str | Path | None = None, overrides: list[str] | None = None) -> dict:
    """The state of every stage of the pipeline out folder ``out``, and the methods and variants it holds.

    Returns {"out", "config", "config_source", "overrides", "lock" (holder or None), "stages": [{"stage",
    "state", "detail"}], "predictions": [{"method", "variant", "rows", "file"}], "diagnostics": [...],
    "predictors": [{"name", "predictions": [...], "diagnostics": [...]}] (the further predictors' tables)}.
    Raises FileNotFoundError when ``out`` is no pipeline out folder.
    """
    out = Path(out)
    lay = OutLayout(out)
    man = lay.manifests
    run = lay.run
    if OutLayout(out).assess_json.exists() and config is None:
        return assess_status(out)
    if not man.is_dir():
        raise FileNotFoundError(f"{man}: missing; {out} is no pipeline out folder "
                                f"(run `satp run CONFIG --out {out}` first)")
    cfg_path, ovr, source = _config(man, config, overrides)
    if cfg_path is None:
        cfg = None
    elif source == "given":  # checked as `satp run` would check it
        cfg = load_config(cfg_path, ovr)
    else:  # the run checked it when it ran; read only (checking it would import every stage function, torch too)
        cfg = read_config(cfg_path, ovr)[1]
    ctx = None
    if cfg is not None:
        run_cfg = cfg.get("run", {})
        ctx = Ctx(config_path=cfg_path, config=cfg, out=out, report_dir=lay.report,
                  device=run_cfg.get("device", "auto"), seed=int(run_cfg.get("seed", 0)))
    lock = holder_if_locked(out)
    keys: dict[str, str] = {}
    stages = []
    for st in STAGES:
        done, started, failed = (_read(p) if p.exists() else None
                                 for p in (lay.manifest(st.name), lay.started(st.name), lay.failed(st.name)))
        expected, want = None, {}
        if ctx is not None:
            if not st.enabled(ctx):
                stages.append({"stage": st.name, "state": "disabled", "detail": "not enabled by the config"})
                continue
            want = stage_key(ctx, st, keys)
            expected = keys[st.name] = want["key"]
        again = "" if expected is None or started is None else (
            "; the next run resumes it" if (started or {}).get("key") == expected
            else "; the next run starts it afresh (its key changed)")
        if failed is not None:
            state, detail = "failed", f"{failed.get('error', '?')}{again}"
        elif started is not None:
            if lock is not None:
                state, detail = "running", _running(lay.started(st.name), lock)
            else:
                state, detail = "interrupted", f"begun, not finished, nobody running{again}"
        elif done is not None:
            secs = done.get("seconds")
            took = f"{secs:.1f} s" if isinstance(secs, (int, float)) else ""
            if expected is None:
                state, detail = "done", f"{took} (not checked: no config)".strip()
            elif done.get("key") == expected:
                state, detail = "done", took
            else:
                state, detail = "stale", f"{_why(done, want)} since it ran; the next run re-runs it"
        else:
            state, detail = "not run", ""
        stages.append({"stage": st.name, "state": state, "detail": detail})
    return {"out": str(out), "kind": "pipeline", "config": str(cfg_path) if cfg_path else None, "config_source": source,
            "overrides": ovr, "lock": lock, "stages": stages,
            "predictions": _outputs(RunLayout(run).predictions), "diagnostics": _outputs(RunLayout(run).diagnostics),
            "predictors": _extra_predictors(run)}


def format_status(st: dict) -> str:
    """The text ``satp status`` prints."""
    if st.get("kind") == "assess":
        lines = [f"{st['out']}: an assessment: {st['config_source']}; the steps of its last call:"]
    else:
        lines = [f"{st['out']}: config {st['config'] or '-'} ({st['config_source']})"
                 + (f", --set {' '.join(st['overrides'])}" if st["overrides"] else "")]
    if st["lock"] is not None:
        lines.append(f"being written by pid {st['lock'].get('pid', '?')} (since {st['lock'].get('since', '?')})")
    w = max(len(s["stage"]) for s in st["stages"]) if st["stages"] else 5
    for s in st["stages"]:
        lines.append(f"  {s['stage']:<{w}}  {s['state']:<11}  {s['detail']}".rstrip())
    for where, tables in [("", st), *((f" of predictor {p['name']}", p) for p in st.get("predictors", []))]:
        for kind in ("predictions", "diagnostics"):
            items = tables[kind]
            lines.append(f"{kind}{where}: " + (", ".join(f"{r['method']}/{r['variant']} ({r['rows']} rows)"
                                                         for r in items) if items else "none"))
    return "\n".join(lines)


__all__ = ["status", "assess_status", "format_status", "STATES"]
