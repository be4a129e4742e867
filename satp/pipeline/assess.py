"""``satp assess``: how well does a trained run know its errors on a recording it has never seen?

``assess(RUN, RAW, dataset, OUT)`` takes a trained run (a ``satp run`` out
folder or its ``run/`` folder) and a raw SinD or INTERACTION recording, and
runs every trained method of the run on it, **training nothing**:

``OUT/data/``      the recording ingested, resampled and windowed with the run's own
                   settings (hz, max_gap, history, future, max_agents, graph radius and
                   hops, target policy), every sample in split ``test``
``OUT/run/``       ``run.json`` (data_dir -> OUT/data; ``assessment``: the trained run,
                   its checkpoint hashes, the settings), ``cache/`` (the frozen
                   predictor's stage-1 cache of the new data), ``joint/cache/``,
                   ``predictions/``, ``diagnostics/`` (usual schemas), ``metrics.parquet``
                   (Tables I-VI of the new data's test split)
``OUT/report/``    ``index.html``, titled with the data's name
``OUT/manifests/`` ``<step>.json`` per step: hashes of the raw input, the run's
                   checkpoints, the settings and the code; a step whose key is unchanged
                   is skipped, so a second call recomputes nothing
``OUT/assess.json`` the last call: status and seconds per step, settings, fit checks;
``OUT/assess.log`` one line per step and call.

Steps: ingest -> resample -> windows -> fit -> predictor -> sa -> floors -> joint
-> mu -> mc_dropout -> ensemble -> ae -> evaluate -> report (methods the run did
not train are skipped as ``disabled``). ``satp query OUT`` sees every view.
The no-learning floors of :mod:`satp.stages.floors` are computed on the new data; the
fitted floors use the regressions the trained run's floors stage kept (``RUN_DIR/floors.models.pkl``)
when their record matches the run, else they are fitted again, deterministically, on the
trained run's own training rows (never on the new data): the same estimates either way.

A recording that does not fit the run stops with a ``ValueError`` naming what
does not fit (the CLI prints it as ``error: ...``, exit code 2):

* its frame rate cannot be put on the run's grid (raw samples further apart
  than the run's ``resample.max_gap``, or timestamps not in milliseconds);
* no agent is observed long enough for one window (history + future frames);
* its coordinates are not in the run's metres: the models see positions
  relative to each sample's origin only (windows are translation-normalised, so
  an absolute offset such as INTERACTION's x ~ 1000 m is harmless), so what is
  checked is the scale of motion in that frame, the 95th percentile of an
  agent's movement per grid step, against the run's training windows
  (:data:`~satp.pipeline.assess_fit.SCALE_FACTOR`: accepted within 1/20 to 20 times; centimetres, pixels
  or degrees fall outside).

Settings (``overrides``, ``--set TABLE.KEY=VALUE`` as in ``satp run``):
:data:`OVERRIDABLE` may be changed; :data:`FIXED` are refused unless equal to
the trained value, because the trained models would not match them.

Modules: :mod:`satp.pipeline.assess_run` (the trained run and its settings),
:mod:`satp.pipeline.assess_fit` (the fit checks), :mod:`satp.pipeline.assess_steps`
(the step table); this one runs the steps. Every path of OUT comes from
:mod:`satp.contracts.layout` (``OutLayout``, ``DataLayout``, ``RunLayout``).
"""

from __future__ import annotations

import time
from pathlib import Path

from satp import console
from satp.contracts.layout import OutLayout
from satp.contracts.paths import RUN_JSON_VERSION, record_path
from satp.io import code_version, make_manifest, manifest_matches, read_json, write_json
from satp.pipeline.assess_fit import (SCALE_FACTOR, check_frame_rate, check_length, check_scale,  # noqa: F401
                                      ingest_notes, motion_scale, reference_scale, windows_scale)
from satp.pipeline.assess_run import (DATASETS, FIXED, OVERRIDABLE, TrainedRun, apply_settings,  # noqa: F401
                                      open_run, trained_settings)
from satp.pipeline.assess_steps import STEP_NAMES, STEPS, AssessCtx, Step, data_name, report_title  # noqa: F401
from satp.pipeline.stages import clear_outputs


def _log(out: Path, msg: str) -> None:
    """One line to OUT/assess.log (timestamped) and to the terminal unless quiet."""
    out.mkdir(parents=True, exist_ok=True)
    with open(OutLayout(out).assess_log, "a", encoding="utf-8") as f:
        f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")
    console.say(msg)


def _run_step(c: AssessCtx, step: Step, force: bool) -> tuple[str, float]:
    """Run one step unless its manifest key matches and its outputs exist; -> (status, seconds)."""
    man_path = OutLayout(c.out).manifest(step.name)
    if not step.enabled(c):
        clear_outputs([*step.to_clear(c), man_path])
        return "disabled", 0.0
    inputs = {**{d: c.keys[d] for d in step.deps if d in c.keys}, **step.inputs(c)}
    manifest = make_manifest(f"assess-{step.name}", inputs, step.params(c))
    c.keys[step.name] = manifest["key"]
    if not force and manifest_matches(man_path, manifest) and all(p.exists() for p in step.outputs(c)):
        c.results[step.name] = read_json(man_path).get("result", {})
        _log(c.out, f"[{step.name}] up to date, skipped")
        return "skipped", 0.0
    man_path.unlink(missing_ok=True)
    clear_outputs(step.to_clear(c))
    _log(c.out, f"[{step.name}] running")
    t0 = time.perf_counter()
    try:
        c.results[step.name] = manifest["result"] = step.body(c)
    except BaseException as e:
        _log(c.out, f"[{step.name}] FAILED after {time.perf_counter() - t0:.1f} s: {type(e).__name__}: {e}")
        raise
    seconds = time.perf_counter() - t0
    manifest["seconds"] = round(seconds, 3)
    write_json(man_path, manifest)
    _log(c.out, f"[{step.name}] done in {seconds:.1f} s")
    return "ran", seconds


def _clear_after(c: AssessCtx, i: int) -> None:
    """After a failed step ``i``: remove what later steps wrote for earlier inputs (OUT never mixes two recordings)."""
    for step in STEPS[i + 1:]:
        clear_outputs([*step.to_clear(c), OutLayout(c.out).manifest(step.name)])
    if i <= STEP_NAMES.index("predictor"):
        clear_outputs([c.run_layout.run_json])


def _record(c: AssessCtx) -> dict:
    """The ``assessment`` entry of OUT/run/run.json: which trained run, checkpoints and settings were used."""
    return {"trained_run": record_path(c.trained.run, c.run), "raw": record_path(c.raw, c.run),
            "dataset": c.dataset, "checkpoints": c.trained.checkpoints, "settings": c.settings,
            "code_version": code_version()}


def write_assessment_json(c: AssessCtx) -> None:
    """Write OUT/run/run.json (data_dir -> OUT/data, plus :func:`_record`) unless it already says exactly that."""
    path = c.run_layout.run_json
    want = {"version": RUN_JSON_VERSION, "data_dir": record_path(c.data, c.run), "assessment": _record(c)}
    if path.exists() and read_json(path) == want:
        return
    write_json(path, want)  # one replace: run.json is never missing nor without its assessment


def assess(
    run: str | Path,
    raw: str | Path,
    dataset: str,
    out: str | Path,
    overrides: list[str] | tuple[str, ...] = (),
    name: str | None = None,
    device: str = "auto",
    force: bool = False,
    quiet: bool = False,
) -> dict:
    """Assess the trained run ``run`` on the raw recording ``raw`` into ``out`` (see the module docstring).

    Args:
        run: a RUN_DIR or a ``satp run`` out folder (read only).
        raw: the raw folder, as ``satp ingest <dataset>`` takes it (read only).
        dataset: ``sind`` or ``interaction`` (the raw layout).
        overrides: ``TABLE.KEY=VALUE`` (:data:`OVERRIDABLE`; :data:`FIXED` keys are refused).
        name: the data's name in the report title (default: its locations or folder name).
        force: recompute every step. quiet: nothing on the terminal (OUT/assess.log keeps every line).

    Returns {"status": {step: ran|skipped|disabled}, "seconds": {step: s}, "results": {step: result},
    "settings", "out", "data", "run", "report" (paths), "name", "notes" (ingest notes)}.
    Raises ValueError / OSError with one line when the inputs or the recording do not fit.
    """
    if dataset not in DATASETS:
        raise ValueError(f"--dataset {dataset!r}: expected one of {', '.join(DATASETS)}")
    raw, out = Path(raw), Path(out)
    if not raw.exists():
        raise FileNotFoundError(f"{raw}: no such raw folder")
    trained = open_run(run)
    from satp.commit import settle

    settle(trained.run)  # read as one state: a commit a killed writer left half done is finished first
    if trained.data is not None:
        settle(trained.data)
    if OutLayout(out).data.is_dir():
        settle(OutLayout(out).data)
    if out.resolve() == trained.run.resolve() or trained.run.resolve() in out.resolve().parents:
        raise ValueError(f"--out {out}: inside the trained run {trained.run}; give a folder of its own")
    base, sources = trained_settings(trained)
    settings = apply_settings(base, overrides, sources)
    c = AssessCtx(trained, raw, dataset, out, settings, device, name)
    status: dict[str, str] = {}
    seconds: dict[str, float] = {}
    with console.quiet(quiet):
        _log(out, f"satp {code_version()} assess {trained.run} on {raw} ({dataset}) -> {out}")
        for item in overrides:
            _log(out, f"override: --set {item}")
        try:
            for i, step in enumerate(STEPS):
                if step.name == "predictor":
                    write_assessment_json(c)
                status[step.name] = "failed"
                status[step.name], seconds[step.name] = _run_step(c, step, force)
        except BaseException:
            _clear_after(c, i)
            raise
        finally:
            _write_summary(c, status, seconds, sources)
        _log(out, "assess finished: " + ", ".join(f"{k}={v}" for k, v in status.items()))
    return {"status": status, "seconds": seconds, "results": c.results, "settings": settings, "out": str(out),
            "data": str(c.data), "run": str(c.run), "report": str(OutLayout(out).report_index), "name": data_name(c),
            "notes": c.results.get("ingest", {}).get("notes", [])}


def _write_summary(c: AssessCtx, status: dict, seconds: dict, sources: dict) -> None:
    """OUT/assess.json: the last call (trained run, settings and their sources, status, seconds, results)."""
    write_json(OutLayout(c.out).assess_json, {
        "trained_run": c.rel(c.trained.run), "raw": c.rel(c.raw), "dataset": c.dataset, "name": data_name(c),
        "checkpoints": c.trained.checkpoints, "settings": c.settings, "settings_source": sources,
        "status": status, "seconds": {k: round(v, 3) for k, v in seconds.items()}, "results": c.results,
    })


__all__ = ["assess", "open_run", "trained_settings", "apply_settings", "check_frame_rate", "check_length",
           "check_scale", "motion_scale", "reference_scale", "windows_scale", "ingest_notes", "STEP_NAMES",
           "OVERRIDABLE", "FIXED", "TrainedRun", "data_name", "report_title"]
