"""CLI commands of the train_predictor area (placeholder until the area's issue lands)."""

import typer


def register(app: typer.Typer, train_app: typer.Typer) -> None:
    """Add this area's commands: top-level ones to app, satp train X ones to train_app."""
