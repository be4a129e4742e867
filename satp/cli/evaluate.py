"""CLI commands of the evaluate area: ``satp evaluate`` (metrics of Tables I-VI).

``register`` is the place where further evaluate-area commands (e.g.
``bench-inference``) are added.
"""

from __future__ import annotations

from pathlib import Path

import typer


def evaluate_cmd(
    run_dir: Path = typer.Argument(..., help="run folder with predictions/ and diagnostics/"),
    n_boot: int = typer.Option(200, "--n-boot", help="bootstrap replicates for the SAS 95% CI (0: none)"),
    seed: int = typer.Option(0, "--seed", help="bootstrap seed"),
) -> None:
    """Compute AUCOC / SAS for Tables I-VI and write RUN_DIR/metrics.parquet.

    Joins RUN_DIR/diagnostics with the predictions they diagnose, evaluates the
    test split of every dataset present and prints the SAS headline.

    Example: satp evaluate runs/run --n-boot 200 --seed 0  (then: satp calibrate runs/run)
    """
    from satp.eval.evaluate import evaluate, headline

    df = evaluate(run_dir, n_boot=n_boot, seed=seed)
    typer.echo(headline(df))
    typer.echo(f"wrote {run_dir / 'metrics.parquet'} ({df.height} rows)")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("evaluate")(evaluate_cmd)
