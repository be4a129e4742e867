"""CLI commands of the report area: ``satp report`` and ``satp query``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from satp.query import VIEW_HELP, VIEWS


def report(
    run_dir: Path = typer.Argument(..., help="RUN_DIR (or the pipeline's out DIR with run/ inside)"),
    out: Optional[Path] = typer.Option(None, "--out", help="output folder; index.html is written inside"),
    markdown: Optional[Path] = typer.Option(None, "--markdown", help="also (or only) write the results as "
                                            "Markdown to this file (e.g. docs/results.md)"),
) -> None:
    """Write a self-contained HTML report (verdict, Tables I-VI beside the paper's, figures, efficiency) and/or
    the results as Markdown.

    Example: satp report runs/run --out runs/report (add --markdown results.md for the Markdown results)
    """
    if out is None and markdown is None:
        raise ValueError("give --out DIR (HTML report) and/or --markdown FILE")
    if out is not None:
        from satp.report import build_report

        typer.echo(str(build_report(run_dir, out)))
    if markdown is not None:
        from satp.report.markdown import write_markdown

        typer.echo(str(write_markdown(run_dir, markdown)))


def query(
    path: Path = typer.Argument(..., help="a data dir, a run dir or the pipeline's out dir"),
    sql: Optional[str] = typer.Argument(None, help=f"SQL over the views {', '.join(VIEWS)}"),
    fmt: str = typer.Option("table", "--format", help="table, csv or json"),
    show_schema: bool = typer.Option(False, "--schema", help="list the views and their columns"),
) -> None:
    """Run DuckDB SQL over the Parquet tables a run has written.

    Views (those whose files exist; `--schema` lists their columns):

    VIEWS_HELP

    Example: satp query runs/demo "SELECT method, error_kind, round(sas, 3) AS sas FROM metrics WHERE paper_table = 'I'"
    """
    from satp.query import query as run_query
    from satp.query import schema

    if show_schema:
        typer.echo(schema(path))
        return
    if not sql:
        raise typer.BadParameter("give an SQL string or --schema", param_hint="SQL")
    try:
        typer.echo(run_query(path, sql, fmt))
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e


query.__doc__ = query.__doc__.replace("VIEWS_HELP", "\n\n    ".join(f"{v}: {VIEW_HELP[v]}" for v in VIEWS))


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("report")(report)
    app.command("query")(query)
