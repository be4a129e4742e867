"""CLI of the assess area: ``satp assess`` (a trained run on a new recording, no retraining)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def assess_cmd(
    run: Path = typer.Argument(..., help="the trained run: a `satp run` out folder or its run/ folder (read only)"),
    raw: Path = typer.Argument(..., help="the new raw recording, as `satp ingest` takes it (read only)"),
    dataset: str = typer.Option(..., "--dataset", help="raw layout: sind or interaction"),
    out: Path = typer.Option(..., "--out", help="folder for everything assess writes (data/, run/, report/, manifests/)"),
    set_: list[str] = typer.Option([], "--set", help="override a windowing setting, TABLE.KEY=VALUE: windows.stride, "
                                   "resample.max_gap, evaluate.n_boot, evaluate.seed (history, future, max_agents, "
                                   "hz and the graph are fixed by the trained models); repeatable"),
    name: Optional[str] = typer.Option(None, "--name", help="the data's name in the report title "
                                       "(default: the scenario / city names)"),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda"),
    force: bool = typer.Option(False, "--force", help="recompute every step even when its manifest matches"),
    quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal (OUT/assess.log keeps every line)"),
) -> None:
    """Assess a trained run on a recording it has never seen (nothing is retrained).

    Ingests, resamples and windows RAW with the run's own settings (every
    sample in split test), runs the frozen predictor, every self-awareness
    variant and every baseline of the run on it, evaluates Tables I, V and VI
    and writes OUT/report/index.html; `satp query OUT` sees every view.
    Re-running with the same inputs recomputes nothing. A recording that does
    not fit the run (frame rate, too short for one window, not in metres)
    stops with one line saying what does not fit.

    Example: satp assess runs/demo DR_DEU_Roundabout_OF --dataset interaction --out runs/assess_of
    """
    from satp.pipeline.assess import assess
    from satp.eval.evaluate import headline, read_metrics

    res = assess(run, raw, dataset, out, overrides=set_, name=name, device=device, force=force, quiet=quiet)
    for note in res["notes"]:
        typer.echo(f"note: {note}", err=True)
    metrics = read_metrics(Path(res["run"]) / "metrics.parquet")
    if metrics is not None:
        typer.echo(headline(metrics))
    ran = [k for k, v in res["status"].items() if v == "ran"]
    typer.echo(f"steps run: {', '.join(ran) or 'none (everything up to date)'}")
    report = Path(res["report"])
    typer.echo(f"report: {report}" if report.exists() else f"done: {out}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("assess")(assess_cmd)
