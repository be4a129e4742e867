"""CLI command of the online area: ``satp replay`` (stream a raw recording through a trained run)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def replay_cmd(
    run_dir: Path = typer.Argument(..., help="run folder (or a pipeline --out) with a trained predictor"),
    raw_record: Path = typer.Argument(..., help="a raw SinD record folder or an INTERACTION vehicle_tracks_NNN.csv"),
    method: str = typer.Option("sa", "--method", help="sa, predictor, mu_nmap, mu_entropy, mc_dropout, ensemble, ae"),
    variant: Optional[str] = typer.Option(None, "--variant", help="SA variant (default concat-lstm-distance)"),
    out: Optional[Path] = typer.Option(None, "--out", help="output folder (default RUN_DIR/../replay/<record>)"),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto"),
    threads: int = typer.Option(2, "--threads", help="torch intra-op threads"),
    alpha: float = typer.Option(0.1, "--alpha", help="miscoverage level of the conformal radius"),
    mondrian: bool = typer.Option(False, "--mondrian", help="one conformal multiplier per agent group"),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", help="stop after this many raw frames"),
    no_html: bool = typer.Option(False, "--no-html", help="skip the animation"),
) -> None:
    """Stream a raw recording frame by frame through the online self-aware predictor.

    Feeds the record at its raw rate (the online resampler runs), times every
    step and writes DIR/latency.parquet (p50/p95/p99/max ms), DIR/predictions.parquet
    and DIR/replay.html (a self-contained animation: predictions, error circles or
    conformal radii, alarms, ground truth).

    Example: satp replay runs/run runs/raw/sind/Synthetic/syn_10 --method sa --out runs/replay
    """
    from satp.online.replay import replay

    if not run_dir.exists():
        raise FileNotFoundError(f"{run_dir}: no such run folder")
    if (run_dir / "run").is_dir() and not (run_dir / "run.json").exists():
        run_dir = run_dir / "run"
    check_variant(run_dir, method, variant)
    res = replay(run_dir, raw_record, method=method, variant=variant, out_dir=out, device=device, threads=threads,
                 alpha=alpha, max_frames=max_frames, animate=not no_html, mondrian=mondrian)
    r = res["latency"].row(0, named=True)
    p = res["predicting"]
    typer.echo(f"{res['dataset']}/{res['record']}: {r['frames']} frames, {r['agents_mean']:.1f} agents/frame, "
               f"{r['method']} {r['variant']} on {r['device']} ({r['threads']} threads)")
    typer.echo(f"all steps:        p50 {r['p50_ms']:.2f}  p95 {r['p95_ms']:.2f}  p99 {r['p99_ms']:.2f}  "
               f"max {r['max_ms']:.2f} ms")
    typer.echo(f"predicting steps: p50 {p['p50_ms']:.2f}  p95 {p['p95_ms']:.2f}  p99 {p['p99_ms']:.2f}  "
               f"max {p['max_ms']:.2f} ms ({p['frames']} steps, {p['agents_mean']:.1f} agents)")
    for name, path in res["paths"].items():
        typer.echo(f"wrote {path}")


def trained_sa_variants(run_dir: Path) -> list[str]:
    """The SA variants RUN_DIR has a trained checkpoint of (two-stage ones, then the joint one and one per
    joint seed, ``...-joint-seed<k>``)."""
    from satp.contracts.layout import RunLayout
    from satp.contracts.methods import SA_JOINT, split_seed, with_seed

    lay = RunLayout(run_dir)
    names = sorted(p.parent.name for p in lay.sa_root.glob("*/best.pt") if not p.parent.name.startswith("."))
    seeds = [with_seed(SA_JOINT, split_seed(d.name)[1]) for d in lay.joint_seed_dirs() if (d / "best.pt").exists()]
    return names + ([SA_JOINT] if (lay.joint / "best.pt").exists() else []) + seeds


def check_variant(run_dir: Path, method: str, variant: str | None) -> None:
    """A ``--variant`` the run has not trained: ValueError listing the ones it has."""
    from satp.contracts.methods import SA, canonical

    if variant is None or canonical(method) != SA:
        return
    have = trained_sa_variants(run_dir)
    joint = variant.endswith("-joint") and any(v.endswith("-joint") for v in have)
    if variant not in have and not joint:
        raise ValueError(f"--variant {variant}: {run_dir} has no trained SA variant of that name; "
                         f"trained: {', '.join(have) or 'none (run `satp train sa` first)'}")


def register(app: typer.Typer) -> None:
    """Add this area's commands to the top-level app."""
    app.command("replay")(replay_cmd)
