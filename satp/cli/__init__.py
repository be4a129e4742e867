"""satp command line: a thin typer layer over library functions.

Each area keeps its commands in its own module (``satp/cli/<area>.py``) with a
``register(app)`` function; the logic lives in the library modules, which a
notebook or a test calls directly.

Errors a user can cause (a bad path, a bad config, a missing prerequisite
stage, an unknown method, unusable input) are raised by the library as
``ValueError`` (``ConfigError``, ``IngestError``, ...) or ``OSError``
(``FileNotFoundError``, a full disk, a permission); every command turns them
into one line ``error: ...`` on stderr and exit code 2. ``--verbose`` (before
or after the command name) shows the traceback instead. Anything else is a bug
and keeps its traceback. Usage errors (an unknown option, a missing argument, a
bad option value) are one line too, ``error: satp CMD: <what> (see `satp CMD
--help`)``, exit code 2, never click's boxed panel.

Start-up imports only typer and the contracts' names: each command imports its
library (torch, polars, matplotlib, ...) when it runs, so ``satp --help``,
``satp query`` and ``satp status`` never load torch (tests/cli/test_startup.py).
"""

from __future__ import annotations

import functools
import importlib
import sys
from typing import Callable, Optional

import typer
from typer.core import TyperGroup

try:  # typer >= 0.22 vendors its own click
    from typer._click import exceptions as cx
except ImportError:  # pragma: no cover - older typer on the real click
    from click import exceptions as cx

from satp import __version__

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)
_state = {"verbose": False}

#: ``satp --help`` lists the commands in the order a user runs them (others follow).
COMMAND_ORDER = ("synth", "ingest", "resample", "build-windows", "train", "cache", "diagnose", "evaluate",
                 "calibrate", "bench-inference", "replay", "report", "export-targets",
                 "import-predictions", "assess", "query", "status", "run", "demo")


def usage_line(e: cx.UsageError) -> str:
    """A usage error as one line: ``satp CMD: <what> (see `satp CMD --help`)``."""
    path = e.ctx.command_path if e.ctx is not None else "satp"
    return f"{path}: {' '.join(e.format_message().split())} (see `{path} --help`)"


class _PipelineOrder(TyperGroup):
    def list_commands(self, ctx) -> list[str]:
        names = super().list_commands(ctx)
        rank = {n: i for i, n in enumerate(COMMAND_ORDER)}
        return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode: bool = True, **extra):
        """click's main, with every usage error printed as one line ``error: ...`` (exit code 2)."""
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except cx.NoArgsIsHelpError as e:  # `satp` / `satp train` alone: the help, as click does
            e.show()
            sys.exit(e.exit_code)
        except cx.UsageError as e:
            typer.echo(f"error: {usage_line(e)}", err=True)
            sys.exit(2)
        except cx.ClickException as e:
            typer.echo(f"error: {' '.join(e.format_message().split())}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            typer.echo("aborted", err=True)
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)


app = typer.Typer(
    name="satp",
    cls=_PipelineOrder,
    help="Self-aware trajectory prediction: ingest SinD/INTERACTION, build windows, train the "
    "GRIP++-style predictor and the self-awareness module, evaluate (AUCOC, SAS) and report.\n\n"
    "Commands are listed in pipeline order; `satp run` does all of them from one config.\n\n"
    "Example: satp demo --out runs/demo",
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"satp {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                           help="print the version and exit"),
    verbose: bool = typer.Option(False, "--verbose", help="show tracebacks of errors"),
) -> None:
    """Self-aware trajectory prediction (see `satp COMMAND --help`)."""
    _state["verbose"] = verbose


def user_errors(fn: Callable) -> Callable:
    """Wrap a command: a user error becomes ``error: <message>`` and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except USER_ERRORS as e:
            if _state["verbose"] or kwargs.get("verbose") or "--verbose" in sys.argv[1:]:
                raise
            typer.echo(f"error: {_one_line(e)}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def _one_line(e: BaseException) -> str:
    msg = str(e) or type(e).__name__
    if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
        msg = f"{e.filename}: {msg}"
    if isinstance(e, OSError) and (e.errno == 28 or "no space left on device" in msg.lower()):  # ENOSPC
        msg += " (the disk is full: free space and re-run; finished stages are kept)"
    return " ".join(msg.split())


_AREAS = ["run", "synth", "ingest", "windows", "train", "evaluate", "calibrate", "report", "assess", "status", "replay",
          "predictors"]

for _area in _AREAS:
    importlib.import_module(f"satp.cli.{_area}").register(app)


def _wrap_all(typer_app: typer.Typer) -> None:
    for cmd in typer_app.registered_commands:
        cmd.callback = user_errors(cmd.callback)
    for grp in typer_app.registered_groups:
        _wrap_all(grp.typer_instance)


_wrap_all(app)


#: the commands that train data-parallel under ``torchrun`` (:mod:`satp.engine.distributed`)
DISTRIBUTED = (("train", "predictor"), ("train", "sa"), ("train", "baseline"))


def main() -> None:
    from satp.engine.distributed import launched

    if launched():  # started by torchrun with several processes
        words = tuple(a for a in sys.argv[1:] if not a.startswith("-"))[:2]
        if words not in DISTRIBUTED:
            typer.echo(f"error: under torchrun only `satp {'`, `satp '.join(' '.join(d) for d in DISTRIBUTED)}` "
                       f"train data-parallel; run `satp {' '.join(words)}` without torchrun", err=True)
            raise SystemExit(2)
    app()
