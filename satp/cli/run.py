"""``satp run`` and ``satp demo``: the whole pipeline from one TOML config."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from satp.pipeline import PIPELINE_DIR, STAGE_NAMES

_STAGES = ", ".join(STAGE_NAMES)


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run_cmd(
        config: Path = typer.Argument(..., help="pipeline TOML, e.g. pipeline/demo.toml"),
        out: Optional[Path] = typer.Option(None, "--out", help="folder for everything the run writes (default runs/<config name>)"),
        from_stage: Optional[str] = typer.Option(None, "--from", help=f"first stage to run ({_STAGES})"),
        until: Optional[str] = typer.Option(None, "--until", help="last stage to run"),
        force: list[str] = typer.Option([], "--force", help="re-run this stage and everything downstream (repeatable)"),
        report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="where the HTML report goes (default OUT/report)"),
        quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal (the log file keeps everything)"),
        verbose: bool = typer.Option(False, "--verbose", help="debug messages too"),
    ) -> None:
        """Run the stages of a pipeline config; unchanged stages are skipped, killed runs resume.

        Example: satp run pipeline/smoke.toml --out runs/smoke --force sa
        """
        from satp.pipeline import run_pipeline

        res = run_pipeline(config, out or Path("runs") / config.stem, from_stage, until, force, quiet, verbose,
                           report_dir)
        typer.echo(f"stages: {res['status']}")

    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(Path("runs/demo"), "--out", help="folder for everything the demo writes"),
        report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="where the HTML report goes (default OUT/report)"),
        quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal"),
    ) -> None:
        """Run pipeline/demo.toml (synthetic SinD- and INTERACTION-format data, every method of Table I).

        Ends by printing the report's path and the headline SAS table.

        Example: satp demo --out runs/demo
        """
        from satp.pipeline import run_pipeline

        res = run_pipeline(PIPELINE_DIR / "demo.toml", out, quiet=quiet, report_dir=report_dir)
        metrics = out / "run" / "metrics.parquet"
        if metrics.exists():
            import polars as pl

            from satp.evaluate import headline

            typer.echo(headline(pl.read_parquet(metrics)))
        typer.echo(f"report: {res['report']}")
