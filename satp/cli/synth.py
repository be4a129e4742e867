"""CLI commands of the synth area: synthetic SinD / INTERACTION raw trees."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

synth_app = typer.Typer(help="Generate synthetic intersection traffic in raw SinD / INTERACTION layouts.\n\n"
                        "Example: satp synth sind runs/raw/sind  (10 one-minute records: enough for train / val / calib / test)", no_args_is_help=True)


@synth_app.command("sind")
def sind(
    out_dir: Path = typer.Argument(..., help="raw tree root; records go to OUT_DIR/<city>/syn_<r>/"),
    records: int = typer.Option(10, help="number of record folders (10: every split of the default fractions "
                                 "0.6 / 0.1 / 0.1 / 0.2 gets a record, 6 / 1 / 1 / 2)"),
    minutes: float = typer.Option(1.0, help="duration of each record (min)"),
    seed: int = typer.Option(0, help="random seed (same seed -> byte-identical files)"),
    city: str = typer.Option("Synthetic", help="city folder name"),
    density: float = typer.Option(1.0, help="arrival-rate multiplier (1 = Tianjin 8_2_1 rates)"),
    plot: Optional[Path] = typer.Option(None, help="write a PNG of the first record's paths"),
) -> None:
    """Write synthetic SinD-layout records (tracks, metas, traffic lights at 9.99 Hz).

    Example: satp synth sind runs/raw/sind --plot runs/raw/sind.png

    (then: satp ingest sind runs/raw/sind --out runs/data)
    """
    from satp.data.synth import SIND_SCENE, synth_sind

    folders = synth_sind(out_dir, records=records, minutes=minutes, seed=seed, city=city, density=density)
    for f in folders:
        typer.echo(str(f))
    if plot is not None and folders:
        from satp.data.synth.plot import plot_sind_record  # matplotlib: only when a plot is asked for

        typer.echo(str(plot_sind_record(folders[0], SIND_SCENE, plot)))


@synth_app.command("interaction")
def interaction(
    out_dir: Path = typer.Argument(..., help="raw tree root; writes OUT_DIR/recorded_trackfiles/<scenario>/"),
    scenario: str = typer.Option("SYN_Intersection_VA", help="scenario folder name"),
    minutes: float = typer.Option(1.0, help="duration (min)"),
    seed: int = typer.Option(0, help="random seed"),
    density: float = typer.Option(1.0, help="arrival-rate multiplier"),
    plot: Optional[Path] = typer.Option(None, help="write a PNG of the paths"),
) -> None:
    """Write a synthetic INTERACTION-layout scenario (10 Hz, other geometry and speeds).

    Example: satp synth interaction runs/raw/interaction --scenario SYN_Intersection_VA --minutes 3 --seed 0
    """
    from satp.data.synth import INTERACTION_SCENE, synth_interaction

    folder = synth_interaction(out_dir, scenario=scenario, minutes=minutes, seed=seed, density=density)
    typer.echo(str(folder))
    if plot is not None:
        from satp.data.synth.plot import plot_interaction  # matplotlib: only when a plot is asked for

        typer.echo(str(plot_interaction(folder, INTERACTION_SCENE, plot)))


def register(app: typer.Typer) -> None:
    """Add ``satp synth sind|interaction`` to the top-level app."""
    app.add_typer(synth_app, name="synth")
