"""CLI of the baselines area: ``satp train baseline``, ``satp diagnose``, ``satp bench-inference``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer

from satp.cli.ddp import NPROC_HELP, maybe_launch
from satp.contracts.methods import BASELINE_DIAGNOSTICS, canonical

BASELINES = tuple(BASELINE_DIAGNOSTICS)  # satp.stages.baselines.REGISTRY's names, without importing torch


def _baseline_name(value: str) -> str:
    """Canonical baseline name; ``mc-dropout`` is accepted as an alias of ``mc_dropout``."""
    name = canonical(value)
    if name not in BASELINES:
        raise typer.BadParameter(f"{value!r}: expected one of {', '.join(BASELINES)}")
    return name


def train_baseline_cmd(
    name: str = typer.Argument(..., callback=_baseline_name,
                               help="Baseline to train: mu, mc_dropout (alias mc-dropout), ensemble or ae."),
    data_dir: Path = typer.Argument(..., help="DATA_DIR with windows/."),
    run: Path = typer.Option(..., "--run", help="RUN_DIR (with predictor/ for mc_dropout and ae)."),
    epochs: Optional[int] = typer.Option(None, help="Epochs (default: the stage-1 predictor's)."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Samples per batch (default: predictor's)."),
    lr: Optional[float] = typer.Option(None, help="Adam learning rate (default: predictor's)."),
    step_size: Optional[int] = typer.Option(None, "--step-size",
                                            help="Epochs between StepLR halvings (default: predictor's)."),
    patience: Optional[int] = typer.Option(None, help="Early-stopping patience, epochs (default: predictor's)."),
    seed: int = typer.Option(0, help="Base seed (ensemble member k >= 1 uses 1000 (k + 1) + seed; member 0 is the predictor)."),
    members: int = typer.Option(5, help="Ensemble members, the stage-1 predictor (member 0) included; >= 2."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Retrain even when the manifest matches."),
    nproc: int = typer.Option(1, "--nproc", help=NPROC_HELP),
) -> None:
    """Train a baseline of Sec. IV-C into RUN_DIR/baselines/<name>/ and print its parameter count.

    mu classifies K = 4 fixed maneuvers (straight, left, right, U-turn or stationary) labelled from the true future.

    Example: satp train baseline ensemble runs/data --run runs/run --epochs 10  (then: satp diagnose runs/run --method ensemble)

    Data-parallel (ensemble only; each member in turn):
    satp train baseline ensemble runs/demo/data --run runs/demo/run --nproc 2
    """
    if nproc > 1 and name != "ensemble":
        raise typer.BadParameter(f"--nproc {nproc}: only ensemble trains data-parallel, not {name}")
    maybe_launch(nproc)
    from satp.engine import distributed
    from satp.stages.baselines import train_baseline

    with distributed.session(device) as dev:
        res = train_baseline(name, data_dir, run, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                             device=dev, members=members, patience=patience, step_size=step_size, force=force)
        if distributed.is_main():
            typer.echo(json.dumps(res, indent=2, default=str))


def diagnose_cmd(
    run_dir: Path = typer.Argument(..., help="RUN_DIR with the trained baseline."),
    method: str = typer.Option(..., "--method", help="mu (= mu_nmap + mu_entropy), mc_dropout (alias mc-dropout), "
                               "ensemble or ae."),
    split: Optional[List[str]] = typer.Option(None, "--split", help="Splits to diagnose (repeatable; default all)."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    batch_size: int = typer.Option(64, "--batch-size", help="Samples per forward pass."),
    data: Optional[Path] = typer.Option(None, "--data", help="DATA_DIR (default: RUN_DIR/run.json's)."),
) -> None:
    """Write a baseline's predictions/ and diagnostics/ tables for the target agents.

    Example: satp diagnose runs/run --method mc_dropout
    """
    from satp.stages.baselines import diagnose

    out = diagnose(run_dir, method, device=device, splits=tuple(split) if split else None,
                   batch_size=batch_size, data_dir=data)
    typer.echo(json.dumps(out, indent=2))


def bench_inference_cmd(
    run_dir: Path = typer.Argument(..., help="RUN_DIR with the predictor and any trained methods."),
    frames: int = typer.Option(200, help="Timed frames (test samples, batch of one) per method and device."),
    threads: int = typer.Option(2, help="torch intra-op threads on the CPU."),
    device: str = typer.Option("auto", help="auto (CPU, plus CUDA when present), cpu or cuda."),
    warmup: int = typer.Option(20, help="Untimed warm-up frames."),
) -> None:
    """Measure parameters and ms per frame of every method; write RUN_DIR/efficiency.parquet.

    Example: satp bench-inference runs/run --frames 200 --threads 2 --device auto
    """
    from satp.eval.bench import bench_inference
    from satp.eval.efficiency import format_ratios

    df = bench_inference(run_dir, frames=frames, threads=threads, device=device, warmup=warmup, quiet=True)
    typer.echo(format_ratios(df))


def register(app: typer.Typer, train_app: typer.Typer) -> None:
    """Add this area's commands: top-level ones to app, satp train X ones to train_app."""
    train_app.command("baseline")(train_baseline_cmd)
    app.command("diagnose")(diagnose_cmd)
    app.command("bench-inference")(bench_inference_cmd)
