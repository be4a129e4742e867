"""CLI commands of the evaluate area (placeholder until the area's issue lands)."""

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
