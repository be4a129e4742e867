"""CLI of the predictor area: ``satp train predictor`` and ``satp cache``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from satp.cli.ddp import NPROC_HELP, maybe_launch


def _summary(res: dict) -> str:
    return json.dumps(res, indent=2, default=str)


def train_predictor_cmd(
    data_dir: Path = typer.Argument(..., help="DATA_DIR with windows/ (from `satp build-windows`)."),
    run: Path = typer.Option(..., "--run", help="RUN_DIR to write predictor/ and run.json into."),
    epochs: int = typer.Option(10, help="Training epochs (the cap when --patience is given)."),
    patience: int = typer.Option(None, help="Early stopping: epochs without val ADE improvement (default: none)."),
    batch_size: int = typer.Option(32, "--batch-size", help="Samples per batch."),
    lr: float = typer.Option(1e-3, help="Adam learning rate."),
    seed: int = typer.Option(0, help="Seed of the initialisation, shuffling and dropout."),
    step_size: int = typer.Option(10, "--step-size", help="StepLR step (epochs)."),
    gamma: float = typer.Option(0.5, help="StepLR decay factor."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Retrain even when the manifest matches."),
    nproc: int = typer.Option(1, "--nproc", help=NPROC_HELP),
) -> None:
    """Train the GRIP++-style predictor on DATA_DIR/windows (resumes after an interruption).

    Example: satp train predictor runs/data --run runs/run --epochs 10  (then: satp cache runs/run)

    Data-parallel (DDP; gloo on the CPU, nccl on CUDA), the same global batch:
    satp train predictor runs/demo/data --run runs/demo/run --nproc 2
    """
    maybe_launch(nproc)
    from satp.engine import distributed
    from satp.stages.predictor import train_predictor

    with distributed.session(device) as dev:
        res = train_predictor(data_dir, run, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                              device=dev, step_size=step_size, gamma=gamma, patience=patience, force=force)
        res.pop("history", None)
        if distributed.is_main():
            typer.echo(_summary(res))


def cache_cmd(
    run_dir: Path = typer.Argument(..., help="RUN_DIR with a trained predictor/."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    batch_size: int = typer.Option(64, "--batch-size", help="Samples per forward pass."),
    force: bool = typer.Option(False, "--force", help="Rebuild even when the manifest matches."),
) -> None:
    """Run the frozen predictor over every split; write RUN_DIR/cache and predictor/cv predictions.

    Example: satp cache runs/run  (then: satp train sa runs/run)
    """
    from satp.stages.cache import build_cache

    res = build_cache(run_dir, device=device, batch_size=batch_size, force=force)
    short = {k: (v["metrics"] if isinstance(v, dict) and "metrics" in v else v) for k, v in res.items()}
    typer.echo(_summary(short))


def register(app: typer.Typer, train_app: typer.Typer) -> None:
    """Add this area's commands: ``satp cache`` to app, ``satp train predictor`` to train_app."""
    train_app.command("predictor")(train_predictor_cmd)
    app.command("cache")(cache_cmd)
