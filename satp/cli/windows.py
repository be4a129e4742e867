"""CLI commands of the windows area: ``satp build-windows``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from satp.cli.ingest import BACKEND_HELP, WORKERS_HELP

#: satp.data.windows.DEFAULT_NEIGHBOR_RADIUS (m), spelled here so that start-up imports no torch;
#: tests/cli/test_startup.py holds every default of this command equal to build_windows's.
DEFAULT_NEIGHBOR_RADIUS = 20.0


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
        splits: Optional[Path] = typer.Option(None, help="split config, TOML or JSON (see satp.data.splits)"),
        target_policy: str = typer.Option("full", help="'full' (whole history and future observed) or 't0'"),
        force: bool = typer.Option(False, help="rebuild even when the manifest matches"),
        allow_empty: bool = typer.Option(False, "--allow-empty",
                                         help="build even when the train or val split gets no sample (test-only data)"),
        wait: bool = typer.Option(False, "--wait", help="when another process is writing DATA_DIR, wait for it "
                                  "(default: exit 2 at once, naming its pid)"),
        backend: str = typer.Option("local", "--backend", help=BACKEND_HELP),
        workers: int = typer.Option(1, "--workers", help=WORKERS_HELP),
    ) -> None:
        """Cut the 2 Hz tracks into 6 s window samples (DATA_DIR/windows/) with train/val/calib/test splits.

        Splits are by record (default) or by time block (mode = "time_block" in the --splits file);
        an empty train or val split is refused unless --allow-empty. One process at a time writes
        DATA_DIR: another one's build or ingest makes this exit 2 (or wait, with --wait).

        Example: satp build-windows runs/data  (then: satp train predictor runs/data --run runs/run)
        """
        import contextlib

        from satp.data.lock import data_folder
        from satp.data.windows import build_windows

        # one writer of DATA_DIR at a time (a missing folder: build_windows says so itself)
        with data_folder(data_dir, wait=wait) if data_dir.is_dir() else contextlib.nullcontext():
            rep = build_windows(
                data_dir, history=history, future=future, stride=stride, max_agents=max_agents,
                neighbor_radius=neighbor_radius, max_hop=max_hop, splits=splits, target_policy=target_policy,
                force=force, require_splits=() if allow_empty else ("train", "val"), backend=backend,
                workers=workers,
            )
        keys = ("skipped", "n_records", "n_samples", "samples_per_split", "agents_kept", "agents_dropped",
                "targets", "records_too_short", "seconds")
        typer.echo(json.dumps({k: rep.get(k) for k in keys}, indent=2))
