"""``satp run`` and ``satp demo``: the whole pipeline from one TOML config."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from satp.pipeline.config import PIPELINE_DIR
from satp.pipeline.stages import STAGE_NAMES

_STAGES = ", ".join(STAGE_NAMES)


def _finish(res: dict, out: Path, until: str | None = None) -> None:
    """Print the headline SAS table (when evaluated), how many seeds it rests on, and where the report stands."""
    from satp.eval.evaluate import headline, read_metrics, seeds_line

    metrics = read_metrics(out / "run" / "metrics.parquet")
    if metrics is not None and res["status"].get("evaluate") in ("ran", "skipped"):
        typer.echo(headline(metrics))
        typer.echo(seeds_line(metrics))
    typer.echo(report_line(res, out, until))


def report_line(res: dict, out: Path, until: str | None = None) -> str:
    """``report: PATH``, or why this run has none: the config has no [report], --until stopped before it."""
    report, state = Path(res["report"]), res["status"].get("report")
    if state in ("ran", "skipped") and report.exists():
        return f"report: {report}"
    if state == "disabled":
        return f"done: {out} (no report: this config has no [report] table)"
    if state == "out of range":
        why = f"--until {until}" if until else "--from / --until"
        old = f"; {report} is from an earlier run and was not updated" if report.exists() else ""
        return f"done: {out} (stopped after stage {_last_ran(res) or '-'}, as {why} asked; report not built{old})"
    return f"done: {out}"


def _last_ran(res: dict) -> str | None:
    done = [k for k, v in res["status"].items() if v in ("ran", "skipped")]
    return done[-1] if done else None


def register(app: typer.Typer) -> None:
    @app.command("run")
    def run_cmd(
        config: Path = typer.Argument(..., help="pipeline TOML, e.g. pipeline/demo.toml (or a bare name: demo)"),
        out: Optional[Path] = typer.Option(None, "--out", help="folder for everything the run writes (default runs/<config name>)"),
        from_stage: Optional[str] = typer.Option(None, "--from", help=f"first stage to run ({_STAGES})"),
        until: Optional[str] = typer.Option(None, "--until", help="last stage to run"),
        force: list[str] = typer.Option([], "--force", help="re-run this stage and everything downstream (repeatable)"),
        set_: list[str] = typer.Option([], "--set", help="override a config value, TABLE.KEY=VALUE, the value read as "
                                       "TOML (a bare path needs no quotes); repeatable"),
        report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="where the HTML report goes (default OUT/report)"),
        quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal (run.log keeps everything)"),
        verbose: bool = typer.Option(False, "--verbose", help="debug messages, and tracebacks of errors"),
        wait: bool = typer.Option(False, "--wait", help="when another process is writing OUT (or OUT/data), wait "
                                  "for it (default: exit 2 at once, naming its pid)"),
    ) -> None:
        """Run the stages of a pipeline config; unchanged stages are skipped, killed runs resume.

        Ends by printing the headline SAS table, its seeds and the report's path. Every config value is
        checked (type and range) before the first stage; one run at a time writes OUT (another
        one exits 2 naming its pid, or waits with --wait). `satp status OUT` shows where it stands.

        Example: satp run pipeline/smoke.toml --out runs/smoke --set predictor.epochs=3 --force sa
        """
        from satp.pipeline.runner import run_pipeline

        out = out or Path("runs") / config.stem
        res = run_pipeline(config, out, from_stage, until, force, quiet, verbose, report_dir, overrides=set_, wait=wait)
        _finish(res, out, until)

    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(Path("runs/demo"), "--out", help="folder for everything the demo writes"),
        report_dir: Optional[Path] = typer.Option(None, "--report-dir", help="where the HTML report goes (default OUT/report)"),
        config: Path = typer.Option(PIPELINE_DIR / "demo.toml", "--config", help="the pipeline config to run"),
        set_: list[str] = typer.Option([], "--set", help="override a config value, TABLE.KEY=VALUE"),
        quiet: bool = typer.Option(False, "--quiet", help="only errors on the terminal"),
    ) -> None:
        """Run pipeline/demo.toml (synthetic SinD- and INTERACTION-format data, every method of Table I).

        It trains every learned method with one seed (the run seed; pipeline/converged.toml trains 3), so no
        order between two methods is established across seeds. Ends by printing the headline SAS table, the
        seeds line ("seeds: one seed for every method ...") and the report's path.

        Example: satp demo --out runs/demo
        """
        from satp.pipeline.runner import run_pipeline

        res = run_pipeline(config, out, quiet=quiet, report_dir=report_dir, overrides=set_)
        _finish(res, out)
