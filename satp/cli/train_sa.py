"""CLI of the self-awareness area: ``satp train sa`` (stage 2) and ``satp train joint`` (Table IV)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from satp.cli.ddp import NPROC_HELP, maybe_launch


def _echo(res: dict) -> None:
    res = {k: v for k, v in res.items() if k != "history"}
    typer.echo(json.dumps(res, indent=2, default=str))


def train_sa_cmd(
    run_dir: Path = typer.Argument(..., help="RUN_DIR with cache/ (from `satp cache RUN_DIR`)."),
    fusion: str = typer.Option("concat", help="Fusion: concat (paper), add, gf (graph feature only) or full (beyond "
                               "the paper: whole graph feature + agent-frame inputs + kinematics into one MLP; with "
                               "--estimator mlp --frame agent --kinematics)."),
    estimator: str = typer.Option("lstm", help="Error-estimation model: lstm (paper), mlp, conv or none."),
    label: str = typer.Option("distance", help="Output form: distance (paper), position or velocity."),
    source: str = typer.Option("train", help="Rows stage 2 learns from: train (paper) or val (kfold: not implemented)."),
    epochs: int = typer.Option(30, help="Training epochs."),
    batch_size: int = typer.Option(256, "--batch-size", help="Agents per batch."),
    lr: float = typer.Option(1e-3, help="Adam learning rate."),
    step_size: int = typer.Option(10, "--step-size", help="StepLR step (epochs)."),
    gamma: float = typer.Option(0.5, help="StepLR decay factor."),
    seed: int = typer.Option(0, help="Seed of the initialisation and shuffling."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    select: str = typer.Option("sas", help="Best checkpoint by validation sas (default) or loss (Eq. 2)."),
    frame: str = typer.Option("world", help="Beyond the paper: 'agent' rotates the inputs into the agent's heading frame."),
    kinematics: bool = typer.Option(False, "--kinematics", help="Beyond the paper: the agent's own history as an input."),
    patience: int = typer.Option(None, help="Early stopping: epochs without improvement (default: none)."),
    no_graph: bool = typer.Option(False, "--no-graph", help="Fusion full: zero the graph feature (the -nograph ablation)."),
    residual: str = typer.Option(None, "--residual", help="Fusion full: 'floor_gbt' = the hybrid (-resid-gbt): "
                                 "floor_gbt's estimate plus a learned correction (not a pure learned module)."),
    min_steps: str = typer.Option(None, "--min-steps", help="Train at least N optimiser steps, or 'predictor': the "
                                  "predictor's steps (epochs past --epochs; early stopping waits)."),
    force: bool = typer.Option(False, "--force", help="Retrain even when the manifest matches."),
    nproc: int = typer.Option(1, "--nproc", help=NPROC_HELP),
) -> None:
    """Train the self-awareness module on the frozen predictor's cache; write its diagnostics.

    Example: satp train sa runs/run --fusion concat --estimator lstm --label distance --epochs 30  (then: satp evaluate runs/run)

    Data-parallel: satp train sa runs/demo/run --nproc 2 (or torchrun --standalone --nproc_per_node=2 -m satp train sa runs/demo/run)
    """
    maybe_launch(nproc)
    from satp.engine import distributed
    from satp.stages.sa import train_sa

    with distributed.session(device) as dev:
        res = train_sa(run_dir, fusion=fusion, estimator=estimator, label=label, source=source, epochs=epochs,
                       batch_size=batch_size, lr=lr, step_size=step_size, gamma=gamma, seed=seed, device=dev,
                       select=select, frame=frame, kinematics=kinematics, patience=patience, graph=not no_graph,
                       residual=residual, min_steps=int(min_steps) if min_steps and min_steps.isdigit() else min_steps, force=force)
        if distributed.is_main():
            _echo(res)


def train_joint_cmd(
    data_dir: Path = typer.Argument(..., help="DATA_DIR with windows/."),
    run: Path = typer.Option(..., "--run", help="RUN_DIR to write joint/, predictions and diagnostics into."),
    lam: float = typer.Option(0.1, "--lambda", help="Weight of L_sa in L = L_tp + lambda * L_sa (Eq. 4)."),
    epochs: int = typer.Option(10, help="Training epochs."),
    batch_size: int = typer.Option(32, "--batch-size", help="Samples per batch."),
    lr: float = typer.Option(1e-3, help="Adam learning rate."),
    seed: int = typer.Option(0, help="Seed of the initialisation, shuffling and dropout."),
    device: str = typer.Option("auto", help="auto (CUDA if available, else CPU), cpu or cuda."),
    force: bool = typer.Option(False, "--force", help="Retrain even when the manifest matches."),
) -> None:
    """Single-stage variant: train the predictor and the SA module together (Table IV).

    Example: satp train joint runs/data --run runs/run --lambda 0.1 --epochs 10
    """
    from satp.stages.joint import train_joint

    _echo(train_joint(data_dir, run, lam=lam, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed,
                      device=device, force=force))


def register(app: typer.Typer, train_app: typer.Typer) -> None:
    """Add ``satp train sa`` and ``satp train joint`` to train_app."""
    train_app.command("sa")(train_sa_cmd)
    train_app.command("joint")(train_joint_cmd)
