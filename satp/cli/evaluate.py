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
    test_sets: str = typer.Option("dataset", "--test-sets",
                                  help="one test set per 'dataset' or per 'location' (named sets: [evaluate.test_sets] "
                                       "of a pipeline config)"),
) -> None:
    """Compute AUCOC / SAS for Tables I-VI and write RUN_DIR/metrics.parquet.

    Joins RUN_DIR/diagnostics with the predictions they diagnose, evaluates the
    test split per test set (default: one per dataset; --test-sets location: one per
    location, e.g. each INTERACTION scenario), writes RUN_DIR/test_sets.parquet
    (which satp calibrate and satp report follow) and prints the SAS headline.

    Example: satp evaluate runs/run --n-boot 200 --seed 0  (then: satp calibrate runs/run)
    """
    from satp.eval.evaluate import evaluate, headline

    if test_sets not in ("dataset", "location"):
        raise typer.BadParameter(f"expected 'dataset' or 'location', got {test_sets!r}", param_hint="--test-sets")
    df = evaluate(run_dir, n_boot=n_boot, seed=seed, test_sets=test_sets)
    typer.echo(headline(df))
    typer.echo(f"wrote {run_dir / 'metrics.parquet'} ({df.height} rows)")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("evaluate")(evaluate_cmd)
