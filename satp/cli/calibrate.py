"""CLI command of the calibrate area: ``satp calibrate`` (conformal bounds, failure alarms, slices)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--{name}: expected comma-separated numbers, got {text!r}") from None


def calibrate_cmd(
    run_dir: Path = typer.Argument(..., help="run folder with predictions/ and diagnostics/ (or a pipeline --out)"),
    alphas: str = typer.Option("0.05,0.1,0.2,0.3,0.4,0.5", "--alphas", help="miscoverage levels, comma-separated"),
    modes: str = typer.Option("per_step,joint,bonferroni", "--modes", help="conformal modes, comma-separated"),
    bounds_alphas: str = typer.Option("0.1,0.2", "--bounds-alphas", help="levels written to bounds.parquet"),
    failure: str = typer.Option("fde", "--failure", help="failure label: fde (FDE > threshold), step, top"),
    failure_threshold: float = typer.Option(2.0, "--failure-threshold", help="failure threshold, metres"),
    top_p: float = typer.Option(0.1, "--top-p", help="failure = top fraction of FDEs (--failure top)"),
    recall: float = typer.Option(0.95, "--recall", help="failure recall the alarm threshold reaches on calib"),
    budget: float = typer.Option(0.05, "--budget", help="alarm budget (fraction of agents) for recall at budget"),
    n_boot: int = typer.Option(200, "--n-boot", help="bootstrap replicates (over tracks) of the slice SAS"),
    seed: int = typer.Option(0, "--seed", help="bootstrap seed"),
    calib_split: str = typer.Option("calib", "--calib-split", help="split to calibrate on (never train or val)"),
    data_dir: Optional[Path] = typer.Option(None, "--data", help="DATA_DIR (default: the run's run.json)"),
    force: bool = typer.Option(False, "--force", help="recompute even when the manifest matches"),
) -> None:
    """Conformal error bounds, failure alarms and scenario slices of every method of a run.

    Fits on the calib split (held out from both training stages; refused when a
    trainer used it) and applies to the test split and the shift set (where the
    guarantee does not hold). Writes RUN_DIR/bounds.parquet, coverage.parquet,
    alarms.parquet and slices.parquet and prints coverage at alpha = 0.1.

    Example: satp calibrate runs/run --alphas 0.05,0.1,0.2 --failure-threshold 2.0  (then: satp report runs/run --out runs/report)
    """
    from satp.eval.calibrate import calibrate, summary

    if (run_dir / "run").is_dir() and not (run_dir / "run.json").exists():
        run_dir = run_dir / "run"
    res = calibrate(run_dir, alphas=_floats(alphas, "alphas"), modes=[m.strip() for m in modes.split(",") if m.strip()],
                    bounds_alphas=_floats(bounds_alphas, "bounds-alphas"), failure=failure,
                    failure_threshold=failure_threshold, top_p=top_p, recall=recall, budget=budget, n_boot=n_boot,
                    seed=seed, calib_split=calib_split, data_dir=data_dir, force=force)
    a = 0.1 if (res["coverage"]["alpha"] - 0.1).abs().min() < 1e-9 else float(res["coverage"]["alpha"].min())
    typer.echo(summary(res["coverage"], res["alarms"], a))
    typer.echo(outcome_lines(res))


def outcome_lines(res: dict) -> str:
    """What calibrate did: wrote the tables, or skipped (up to date, and why), and the methods it left out."""
    if res["skipped"]:
        lines = ["up to date, skipped: the tables were made from the same predictions, diagnostics and settings "
                 "(calibrate.manifest.json matches); --force recomputes them"]
        lines += [f"kept {p} ({res[name].height} rows)" for name, p in res["paths"].items()]
    else:
        lines = [f"wrote {p} ({res[name].height} rows)" for name, p in res["paths"].items()]
    lines += [f"not calibrated: {s}" for s in res["skipped_methods"]]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("calibrate")(calibrate_cmd)
