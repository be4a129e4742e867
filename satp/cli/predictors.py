"""CLI of bring-your-own-predictor: ``satp export-targets`` and ``satp import-predictions``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def export_targets_cmd(
    path: Path = typer.Argument(..., help="a data dir, a run dir or a `satp run` out dir"),
    out: Path = typer.Option(..., "--out", help="the targets file: Parquet, or CSV when it ends in .csv"),
) -> None:
    """Write every target agent of every window (all splits) with its world-frame history: what a predictor
    of your own must answer (schema schemas/targets.json; no ground truth in it).

    Example: satp export-targets runs/demo --out targets.parquet
    """
    from satp.data.targets import export_targets
    from satp.query import resolve

    data, _ = resolve(path)
    if data is None:
        raise FileNotFoundError(f"{path}: no data folder (windows/) found")
    res = export_targets(data, out)
    splits = ", ".join(f"{k} {v}" for k, v in res["splits"].items())
    typer.echo(f"{res['path']}: {res['rows']} target agents ({splits})")


def import_predictions_cmd(
    run: Path = typer.Argument(..., help="the run: a `satp run` out folder or its run/ folder"),
    file: Path = typer.Argument(..., help="Parquet or CSV: dataset, record, track_id, t0_ms, step, pred_x, pred_y "
                                "(+ numeric per-agent feature columns)"),
    name: str = typer.Option(..., "--name", help="the predictor's name (RUN/predictors/NAME, the report's title)"),
    assess: bool = typer.Option(True, "--assess/--no-assess", help="then run floors, the SA variants, evaluate, "
                                "calibrate and the report on it (default) or only import"),
    report: Optional[Path] = typer.Option(None, "--report", help="report folder (default RUN/predictors/NAME/report)"),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda"),
    force: bool = typer.Option(False, "--force", help="replace a predictor of that name"),
    quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal"),
) -> None:
    """Import a predictor's trajectories for the targets of `satp export-targets` and assess its
    self-awareness like the built-in predictor's. A bad file (missing or extra keys, duplicates, NaN, steps
    outside 1..6) stops with one line and leaves the run as it was.

    Example: satp import-predictions runs/demo ca.parquet --name const-accel
    """
    import contextlib

    from satp import console
    from satp.locks import folder_lock
    from satp.pipeline.predictors import assess_predictor
    from satp.stages.imported import import_predictions

    # a `satp run` out folder has one writer at a time: hold its lock as `satp run` does
    out_dir = next((d for d in (run, run.parent) if (d / "manifests").is_dir() and (d / "run").is_dir()), None)
    with folder_lock(out_dir) if out_dir else contextlib.nullcontext(), console.quiet(quiet):
        res = import_predictions(run, file, name, force=force, quiet=quiet)
        test = res["metrics"].get("test")
        if test:
            typer.echo(f"{name}: test ADE {test['ade']:.3f} m, FDE {test['fde']:.3f} m ({test['n_agents']} agents)")
        if not assess:
            typer.echo(f"imported: {res['folder']}")
            return
        out = assess_predictor(Path(res["folder"]).parent.parent, name, report_dir=report, device=device, quiet=quiet)
    for note in out["notes"]:
        typer.echo(f"note: {note}", err=True)
    typer.echo(f"report: {out['report']}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("export-targets")(export_targets_cmd)
    app.command("import-predictions")(import_predictions_cmd)
