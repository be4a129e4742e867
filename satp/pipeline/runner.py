"""One command end to end: TOML run configs, stage caching and resumable runs.

A config in ``pipeline/`` names which data, which stages and which parameters.
Each table of the config is the keyword arguments of one library function, so
the config is validated against those functions' signatures: an unknown key is
an error naming the file, the table and the allowed keys.

``run_pipeline`` runs the enabled stages in order::

    synth -> ingest -> resample -> windows -> predictor -> cache -> sa -> floors -> joint
          -> mu -> mc_dropout -> ensemble -> ae -> evaluate -> calibrate -> replay -> bench -> report

Everything lives under ``--out DIR``: ``DIR/raw`` (synthetic raw CSVs),
``DIR/data`` (DATA_DIR), ``DIR/run`` (RUN_DIR), ``DIR/report``,
``DIR/manifests/<stage>.json`` and ``DIR/run.log``.

Caching: a stage's key hashes its parameters, the keys of the stages it depends
on, the hashes of raw inputs (ingest) and the code version. A stage whose
manifest has the same key is skipped with a one-line message; a changed
parameter re-runs that stage and everything that depends on it, nothing else.
Before a stage runs, ``DIR/manifests/<stage>.started`` records its key; a run
killed mid-stage resumes that stage on the next call (training stages continue
from their last completed epoch) when the key is unchanged, and starts it
afresh (its outputs cleared) when it changed. An ``incremental`` stage
(``predictors``) keeps its outputs when it reruns, unless ``--force`` names it:
its body recomputes only the parts whose own manifests changed and removes
what is stale (:mod:`satp.pipeline.predictors`).
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from satp import console
from satp.contracts.layout import OutLayout
from satp.contracts.paths import record_path
from satp.io import code_version, read_json, write_json
from satp.data.lock import data_folder
from satp.locks import folder_lock
from satp.parallel import shared_engine
from satp.pipeline.eta import progress_text, read_durations, record_duration
from satp.pipeline.config import (PIPELINE_DIR, ConfigError, apply_overrides, find_config, load_config,  # noqa: F401
                                  parse_override, validate_config)
from satp.pipeline.stages import (_BY_NAME, STAGE_NAMES, STAGES, Ctx, Stage, _engine, clear_outputs,  # noqa: F401
                                  downstream, sections)
from satp.pipeline.stages import stage_key as _stage_key
from satp.pipeline.status import status  # noqa: F401  (satp.pipeline.runner.status, as README names it)

log = logging.getLogger("satp.pipeline.runner")


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------
def _setup_logging(out: Path, quiet: bool, verbose: bool) -> list[tuple[logging.Logger, logging.Handler]]:
    """Stage messages and Python warnings to ``out/run.log``; to stderr too unless ``quiet`` (errors always).
    The stages' own status lines (epoch lines, ...) go to ``run.log`` as well, ``quiet`` or not."""
    out.mkdir(parents=True, exist_ok=True)
    fh = _LogFile(OutLayout(out).log)
    fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    fh.setLevel(logging.DEBUG)
    sh = logging.StreamHandler(sys.stderr)
    sh.setFormatter(logging.Formatter("%(message)s"))
    sh.setLevel(logging.ERROR if quiet else logging.DEBUG if verbose else logging.INFO)
    logging.captureWarnings(True)
    added = []
    for lg in (log, logging.getLogger("py.warnings")):
        lg.setLevel(logging.DEBUG)
        lg.propagate = False
        for h in (fh, sh):
            lg.addHandler(h)
            added.append((lg, h))
    _console_log.setLevel(logging.DEBUG)  # the stages' status lines (satp.console.say): the terminal has them already
    _console_log.propagate = False
    _console_log.addHandler(fh)
    added.append((_console_log, fh))
    return added


#: run.log's copy of every status line the stages print (epoch lines, summaries), --quiet or not
_console_log = logging.getLogger("satp.pipeline.console")


class _LogFile(logging.FileHandler):
    """run.log; a write that fails (a full disk) is dropped instead of printing a traceback per line."""

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 (logging's name)
        pass


_clear = clear_outputs


def _will_run(ahead: list[Stage], forced: set[str], lay: OutLayout, states: dict[str, str]) -> list[str]:
    """The stages of ``ahead`` (the one starting now first) that will run, as far as is known now: forced, without a
    done manifest, or downstream of one that runs (its inputs' keys change). See :mod:`satp.pipeline.eta`."""
    running = {n for n, v in states.items() if v == "ran"} | {ahead[0].name}
    out = [ahead[0].name]
    for st in ahead[1:]:
        if st.name in forced or not lay.manifest(st.name).exists() or running & set(st.deps):
            running.add(st.name)
            out.append(st.name)
    return out


def run_pipeline(
    config: str | Path,
    out: str | Path,
    from_stage: str | None = None,
    until: str | None = None,
    force: tuple[str, ...] | list[str] = (),
    quiet: bool = False,
    verbose: bool = False,
    report_dir: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
    wait: bool | float = False,
) -> dict:
    """Run a pipeline config's stages under ``out`` (see :func:`_run_pipeline` for the arguments).

    The config (with ``overrides``) is validated first, every value against
    its function's annotation and range (nothing runs on an error). Then the
    run holds the locks of ``out`` and ``out/data`` (:mod:`satp.locks`) to the
    end: another process writing either makes this raise
    :class:`satp.locks.FolderBusy` ("DIR is being written by pid N (since
    ...)") unless ``wait`` (True, or seconds) lets it wait.
    """
    for s in [from_stage, until, *force]:
        if s is not None and s not in STAGE_NAMES:
            raise ConfigError(f"unknown stage '{s}'; stages: {', '.join(STAGE_NAMES)}")
    cfg = load_config(Path(config), overrides)
    with folder_lock(Path(out), wait=wait), data_folder(OutLayout(out).data, wait=wait), shared_engine():
        return _run_pipeline(config, cfg, out, from_stage, until, force, quiet, verbose, report_dir, overrides)


def _run_pipeline(
    config: str | Path,
    cfg: dict,
    out: str | Path,
    from_stage: str | None = None,
    until: str | None = None,
    force: tuple[str, ...] | list[str] = (),
    quiet: bool = False,
    verbose: bool = False,
    report_dir: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> dict:
    """Run a pipeline config's stages under ``out`` (holding its locks: :func:`run_pipeline`).

    ``overrides``: ``TABLE.KEY=VALUE`` strings applied on top of the file
    (:func:`apply_overrides`); they change the stage keys like an edit of the
    file would, and are written to ``run.log`` and to each stage's manifest.
    ``quiet``: nothing on the terminal but errors (progress bars, epoch lines
    and warnings go to ``run.log`` only).

    Returns {"status": {stage: 'ran'|'skipped'|'disabled'|'out of range'|'failed'},
    "timings", "out", "report"}. A failing stage is logged (``run.log`` names it
    and its error, ``manifests/<stage>.failed`` records it) and its exception
    is re-raised. ``cfg``: the config as :func:`load_config` read and validated it.
    """
    cfg_path = Path(config)
    out = Path(out)
    run_cfg = cfg.get("run", {})
    ctx = Ctx(config_path=cfg_path, config=cfg, out=out,
              report_dir=Path(report_dir) if report_dir else OutLayout(out).report,
              device=run_cfg.get("device", "auto"), seed=int(run_cfg.get("seed", 0)))
    handlers = _setup_logging(out, quiet, verbose)
    lay = OutLayout(out)
    man_dir = lay.manifests
    man_dir.mkdir(parents=True, exist_ok=True)
    lo = STAGE_NAMES.index(from_stage) if from_stage else 0
    hi = STAGE_NAMES.index(until) if until else len(STAGE_NAMES) - 1
    forced: set[str] = set()
    for f in force:  # a forced stage re-runs with everything downstream of it
        forced |= {f} | downstream(f)
    states: dict[str, str] = {}
    timings: dict[str, float] = {}
    keys: dict[str, str] = {}
    t_all = time.perf_counter()
    log.info(f"satp {code_version()} pipeline {cfg_path} -> {out}")
    for item in overrides:
        log.info(f"override: --set {item}")
    failed: tuple[str, BaseException] | None = None
    run_rec = {"config": record_path(find_config(cfg_path).resolve(), man_dir), "overrides": list(overrides)}
    current = STAGE_NAMES[0]
    durations = read_durations(man_dir)
    todo = [s for i, s in enumerate(STAGES) if lo <= i <= hi and s.enabled(ctx)]
    try:
        for i, stage in enumerate(STAGES):
            current = stage.name
            if not stage.enabled(ctx):
                states[stage.name] = "disabled"
                continue
            manifest = _stage_key(ctx, stage, keys)
            keys[stage.name] = manifest["key"]
            manifest["run"] = run_rec  # which config made it: `satp status` recomputes the keys from it
            done_path = lay.manifest(stage.name)
            if not (lo <= i <= hi):
                states[stage.name] = "out of range"
                continue
            done = done_path.exists() and read_json(done_path).get("key") == manifest["key"]
            if done and stage.name not in forced:
                states[stage.name] = "skipped"
                lay.failed(stage.name).unlink(missing_ok=True)  # e.g. an input unreadable last time
                log.info(f"[{stage.name}] up to date, skipped")
                continue
            started = lay.started(stage.name)
            resumable = (started.exists() and read_json(started).get("key") == manifest["key"]
                         and stage.name not in forced)
            if not resumable and (not stage.incremental or stage.name in force):
                _clear(stage.outputs(ctx))  # an incremental stage not forced itself reuses what is unchanged
            done_path.unlink(missing_ok=True)
            write_json(started, manifest)
            where = progress_text(todo.index(stage) + 1, len(todo), time.perf_counter() - t_all,
                                  _will_run(todo[todo.index(stage):], forced, lay, states), durations)
            log.info(f"[{stage.name}] {'resuming' if resumable else 'running'}: {stage.help} ({where})")
            t0 = time.perf_counter()
            lay.failed(stage.name).unlink(missing_ok=True)
            try:
                with console.quiet(quiet), console.copy_to(_console_log.info):
                    stage.run(ctx)
            except BaseException as e:
                failed = (stage.name, e)
                states[stage.name] = "failed"
                log.error(f"[{stage.name}] FAILED after {time.perf_counter() - t0:.1f} s: {type(e).__name__}: {e}")
                try:  # on a full disk this may fail too: the stage's own error is the one to report
                    write_json(lay.failed(stage.name), {**manifest, "error": f"{type(e).__name__}: {e}"})
                except OSError as e2:
                    log.error(f"[{stage.name}] could not record the failure in {man_dir}: {e2}")
                raise
            timings[stage.name] = time.perf_counter() - t0
            record_duration(man_dir, durations, stage.name, timings[stage.name])
            manifest["seconds"] = round(timings[stage.name], 3)
            manifest["overrides"] = [o for o in overrides if o.split(".")[0].strip() in sections(stage.name)]
            write_json(done_path, manifest)
            started.unlink(missing_ok=True)
            states[stage.name] = "ran"
            log.info(f"[{stage.name}] done in {timings[stage.name]:.1f} s")
    except BaseException as e:
        if failed is None:  # outside a stage body: e.g. hashing the stage's raw inputs (an unreadable file)
            failed = (current, e)
            states[current] = "failed"
            log.error(f"[{current}] FAILED before it started: {type(e).__name__}: {e}")
            try:
                write_json(lay.failed(current), {"stage": current, "run": run_rec,
                                                            "error": f"{type(e).__name__}: {e}"})
            except OSError as e2:
                log.error(f"[{current}] could not record the failure in {man_dir}: {e2}")
        raise
    finally:
        summary = ", ".join(f"{k}={v}" for k, v in states.items())
        if failed:
            log.error(f"pipeline FAILED at stage {failed[0]} after {time.perf_counter() - t_all:.1f} s: {summary}")
        else:
            log.info(f"pipeline finished in {time.perf_counter() - t_all:.1f} s: {summary}")
        logging.captureWarnings(False)
        for lg, h in handlers:
            lg.removeHandler(h)
            h.close()
    return {"status": states, "timings": timings, "out": str(out), "report": str(ctx.report_dir / "index.html")}
