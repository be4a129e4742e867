"""satp command line: a thin typer layer over library functions.

Each area keeps its commands in its own module (``satp/cli/<area>.py``) with a
``register(app)`` function; the logic lives in the library modules, which a
notebook or a test calls directly.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="satp",
    help="Self-aware trajectory prediction: ingest SinD/INTERACTION, build windows, train the "
    "GRIP++-style predictor and the self-awareness module, evaluate (AUCOC, SAS) and report.\n\n"
    "Example: satp demo --out runs/demo",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

_AREAS = ["ingest", "synth", "windows", "train", "evaluate", "report", "run"]

for _area in _AREAS:
    importlib.import_module(f"satp.cli.{_area}").register(app)


def main() -> None:
    app()
