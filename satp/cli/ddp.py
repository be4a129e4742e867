"""``--nproc N`` of the training commands: the command re-runs itself under torchrun."""

from __future__ import annotations

import sys

import typer

NPROC_HELP = ("Processes to train on data-parallel (DDP: gloo on the CPU, nccl on CUDA, one GPU each); "
              "the same global batch as one process.")


def maybe_launch(nproc: int) -> None:
    """With ``nproc > 1`` outside torchrun: run this command on ``nproc`` processes, exit with its code."""
    from satp.engine import distributed

    if nproc < 1:
        raise typer.BadParameter(f"--nproc {nproc}: expected >= 1")
    if nproc > 1 and not distributed.launched():
        raise typer.Exit(distributed.launch(nproc, distributed.strip_nproc(sys.argv[1:])))
