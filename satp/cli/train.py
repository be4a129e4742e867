"""``satp train ...`` and the stage commands around training.

The ``train`` sub-app gathers the commands of three areas, each in its own module:
``train_predictor`` (train predictor, cache), ``train_sa`` (train sa, train joint),
``train_baselines`` (train baseline, diagnose, bench-inference).
"""

import importlib

import typer

train_app = typer.Typer(help="Train the predictor, the self-awareness module or a baseline.\n\n"
                        "Example: satp train predictor runs/data --run runs/run --epochs 10",
                        no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
    for mod in ("train_predictor", "train_sa", "train_baselines"):
        importlib.import_module(f"satp.cli.{mod}").register(app, train_app)
