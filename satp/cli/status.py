"""``satp status``: where a pipeline out folder stands (logic: :func:`satp.pipeline.status.status`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""

    @app.command("status")
    def status_cmd(
        out: Path = typer.Argument(..., help="a `satp run --out` folder"),
        config: Optional[Path] = typer.Option(None, "--config", help="compare with this config (default: the one "
                                              "the run recorded in DIR/manifests, with its --set overrides)"),
        set_: list[str] = typer.Option([], "--set", help="override a value of --config, TABLE.KEY=VALUE (repeatable)"),
        as_json: bool = typer.Option(False, "--json", help="print the status as JSON"),
    ) -> None:
        """List every stage of a pipeline out folder as done / stale / failed / running / interrupted /
        disabled / not run, and the methods and variants the run holds (run/predictions, run/diagnostics).

        Stale: done, but its parameters, inputs or the code changed, so the next `satp run` re-runs it.

        Example: satp status runs/smoke --config pipeline/smoke.toml
        """
        from satp.pipeline.status import format_status, status

        st = status(out, config, set_ if (config is not None or set_) else None)
        typer.echo(json.dumps(st, indent=2, default=str) if as_json else format_status(st))
