"""CLI commands of the windows area: ``satp build-windows``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from satp.windows import DEFAULT_NEIGHBOR_RADIUS


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""

    @app.command("build-windows")
    def build_windows_cmd(
        data_dir: Path = typer.Argument(..., help="DATA_DIR holding tracks_2hz/; windows/ is written beside it"),
        history: int = typer.Option(6, help="history frames incl. t0 (6 = 3 s at 2 Hz)"),
        future: int = typer.Option(6, help="future frames (6 = 3 s at 2 Hz)"),
        stride: int = typer.Option(1, help="frames between consecutive t0 of a record"),
        max_agents: int = typer.Option(120, help="V, agent slots per sample"),
        neighbor_radius: float = typer.Option(DEFAULT_NEIGHBOR_RADIUS, help="fixed-graph radius, metres"),
        max_hop: int = typer.Option(2, help="fixed-graph hops"),
        splits: Optional[Path] = typer.Option(None, help="split config, TOML or JSON (see satp.splits)"),
        target_policy: str = typer.Option("full", help="'full' (whole history and future observed) or 't0'"),
        force: bool = typer.Option(False, help="rebuild even when the manifest matches"),
    ) -> None:
        """Cut the 2 Hz tracks into 6 s window samples (DATA_DIR/windows/) with record-level splits.

        Example: satp build-windows runs/demo/data --neighbor-radius 20 --splits splits.toml
        """
        from satp.windows import build_windows

        rep = build_windows(
            data_dir, history=history, future=future, stride=stride, max_agents=max_agents,
            neighbor_radius=neighbor_radius, max_hop=max_hop, splits=splits, target_policy=target_policy,
            force=force,
        )
        keys = ("skipped", "n_records", "n_samples", "samples_per_split", "agents_kept", "agents_dropped",
                "targets", "records_too_short", "seconds")
        typer.echo(json.dumps({k: rep.get(k) for k in keys}, indent=2))
