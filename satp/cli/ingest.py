"""CLI commands of the ingest area: ``satp ingest sind|interaction`` and ``satp resample``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

BACKEND_HELP = ("where the per-record work runs: local (this machine; --workers > 1: a process pool), "
                "dask or ray (pip install 'satp[dask]' / 'satp[ray]'); same output either way")
WORKERS_HELP = "worker processes (local: 1 = in this process; dask / ray: a local cluster of this size)"

ingest_app = typer.Typer(help="Ingest raw SinD / INTERACTION CSVs into the canonical tables.\n\n"
                         "Example: satp ingest sind runs/raw/sind --out runs/data", no_args_is_help=True)


JSON_HELP = "print the summary as one JSON object (the machine form) instead of sentences"


def _run(fn, *args, as_json: bool = False, **kw) -> None:
    from satp.data.ingest import IngestError

    try:
        out = fn(*args, **kw)
    except (IngestError, FileNotFoundError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    typer.echo(json.dumps(out, sort_keys=True) if as_json else summary_text(out, args[-1] if "out" not in kw else kw["out"]))


def summary_text(res: dict, where) -> str:
    """The sentences ``satp ingest`` / ``satp resample`` print (``--json``: the dict itself)."""
    if "dataset" in res:  # ingest
        head = (f"{res['dataset']}: up to date, skipped (the raw files and settings match the last ingest into "
                f"{where}; --force re-ingests)" if res.get("skipped") else
                f"{res['dataset']}: {res['records']} record(s), {res['files']} file(s): {res['rows_read']} rows read, "
                f"{res['rows_written']} written, {res['rows_rejected']} rejected, {res.get('rows_repaired', 0)} "
                f"repaired -> {where}")
        lines = [head]
        if res.get("records_skipped"):
            lines.append(f"records not ingested: {', '.join(map(str, res['records_skipped']))} (why: {res['report']})")
        lines.append(f"report: {res['report']}")
        return "\n".join(lines)
    if res.get("skipped"):  # resample
        return (f"resample: up to date, skipped (the tracks and settings match the last resample of {where}; "
                "--force recomputes)")
    return (f"resample: {res['records']} record(s), {res['rows_in']} rows -> {res['rows_out']} rows on the "
            f"{res['hz']:g} Hz grid (no interpolation across gaps > {res['max_gap']:g} s) in {where}/tracks_2hz")


@ingest_app.command("sind")
def sind(
    raw_dir: Path = typer.Argument(..., help="SinD download: city folders of record folders, or one record folder"),
    out: Path = typer.Option(..., "--out", help="DATA_DIR to write tables and ingest_report.json into"),
    force: bool = typer.Option(False, help="re-ingest even when the manifest matches"),
    strict: bool = typer.Option(False, "--strict", help="stop (exit 2) at the first unusable record instead of "
                                "skipping it and ingesting the others"),
    wait: bool = typer.Option(False, "--wait", help="when another process is writing DATA_DIR, wait for it "
                              "(default: exit 2 at once, naming its pid)"),
    backend: str = typer.Option("local", "--backend", help=BACKEND_HELP),
    workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Ingest SinD tracks, metadata and traffic lights into DATA_DIR.

    RAW_DIR may be your SinD download; `satp synth sind runs/raw/sind` writes one. A record
    that cannot be read (missing column, unparseable file) is skipped, said here and in
    DATA_DIR/ingest_report.json, unless --strict; exit code 2 when nothing could be ingested.
    Prints what was read, written, rejected and repaired (--json: the same as one JSON object).

    Example: satp ingest sind runs/raw/sind --out runs/data
    """
    from satp.data.ingest import ingest_sind

    _run(ingest_sind, raw_dir, out, as_json=as_json, force=force, strict=strict, wait=wait, backend=backend, workers=workers)


@ingest_app.command("interaction")
def interaction(
    raw_dir: Path = typer.Argument(..., help="INTERACTION root, recorded_trackfiles/ or one scenario folder"),
    out: Path = typer.Option(..., "--out", help="DATA_DIR to write tables and ingest_report.json into"),
    force: bool = typer.Option(False, help="re-ingest even when the manifest matches"),
    strict: bool = typer.Option(False, "--strict", help="stop (exit 2) at the first unusable record instead of "
                                "skipping it and ingesting the others"),
    wait: bool = typer.Option(False, "--wait", help="when another process is writing DATA_DIR, wait for it "
                              "(default: exit 2 at once, naming its pid)"),
    backend: str = typer.Option("local", "--backend", help=BACKEND_HELP),
    workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Ingest INTERACTION vehicle/pedestrian track files into DATA_DIR.

    RAW_DIR may be your INTERACTION download; `satp synth interaction runs/raw/interaction` writes one.
    A scenario file that cannot be read is skipped and reported, unless --strict; files
    without agent_type get 'unknown' (counted).

    Example: satp ingest interaction runs/raw/interaction --out runs/data
    """
    from satp.data.ingest import ingest_interaction

    _run(ingest_interaction, raw_dir, out, as_json=as_json, force=force, strict=strict, wait=wait, backend=backend,
         workers=workers)


def resample_cmd(
    data_dir: Path = typer.Argument(..., help="DATA_DIR holding tracks/"),
    hz: float = typer.Option(2.0, "--hz", help="grid rate in Hz (t = k / hz)"),
    max_gap: float = typer.Option(0.5, "--max-gap", help="no interpolation across raw gaps longer than this (s)"),
    force: bool = typer.Option(False, help="recompute even when the manifest matches"),
    wait: bool = typer.Option(False, "--wait", help="when another process is writing DATA_DIR, wait for it "
                              "(default: exit 2 at once, naming its pid)"),
    backend: str = typer.Option("local", "--backend", help=BACKEND_HELP),
    workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Resample DATA_DIR/tracks onto a t = k / hz grid into DATA_DIR/tracks_2hz.

    Example: satp resample runs/data  (then: satp build-windows runs/data)
    """
    from satp.data.resample import resample

    _run(resample, data_dir, as_json=as_json, hz=hz, max_gap=max_gap, force=force, wait=wait, backend=backend, workers=workers)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.add_typer(ingest_app, name="ingest", help="Ingest raw SinD / INTERACTION CSVs (sind, interaction).\n\n"
                   "Example: satp ingest sind runs/raw/sind --out runs/data")
    app.command("resample", help=None)(resample_cmd)
