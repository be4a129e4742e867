"""Data-parallel training under ``torchrun``: the process group and "rank 0 writes" helpers.

``torchrun --standalone --nproc_per_node=N -m satp train predictor|sa|baseline ...``
starts N copies of the command with ``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE``
set. :func:`session` opens the process group for the command (gloo on the CPU,
nccl on CUDA, where each process takes GPU ``LOCAL_RANK``) and closes it;
:func:`satp.engine.training.fit` then trains with DistributedDataParallel, and
everything that touches the run folder outside ``fit`` (the train-or-skip
decision, the staging folder, manifests, configs, diagnostics) is done by rank
0 alone (:func:`is_main`), with the others waiting at a barrier. Without
``torchrun`` (``WORLD_SIZE`` unset or 1) every helper is a no-op and rank 0 is
the only process.

``satp train ... --nproc N`` starts the same command under torchrun itself
(:func:`launch`); torchrun's own command line cannot carry satp's ``--run``
option (argparse reads it as an abbreviation of torchrun's ``--run-path``).
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from typing import Any, Iterator


def world() -> tuple[int, int] | None:
    """(rank, world size) of an initialised process group of more than one process, else None."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        return dist.get_rank(), dist.get_world_size()
    return None


def is_main() -> bool:
    """True on rank 0, and in a single process."""
    w = world()
    return w is None or w[0] == 0


def barrier() -> None:
    """Wait for every rank (no-op in one process)."""
    if world() is not None:
        import torch.distributed as dist

        dist.barrier()


def broadcast(obj: Any) -> Any:
    """Rank 0's ``obj`` on every rank (a picklable object; in one process: ``obj``)."""
    if world() is None:
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def launched() -> bool:
    """True when this process was started by ``torchrun`` with more than one process (no torch import:
    the CLI asks before it loads anything)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def launch(nproc: int, argv: list[str]) -> int:
    """``torchrun --standalone --nproc_per_node=nproc -m satp *argv`` on this machine; its exit code.

    torchrun's own launcher (rendezvous on a free local port, ``OMP_NUM_THREADS=1``
    per process unless set, every process stopped when one fails), with satp's
    arguments handed over without parsing them.
    """
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import get_args_parser, run

    args = get_args_parser().parse_args(["--standalone", f"--nproc_per_node={int(nproc)}", "-m", "satp"])
    args.training_script_args = list(argv)
    try:
        run(args)
    except ChildFailedError as e:
        failures = list(e.failures.values())
        return int(failures[0].exitcode) if failures and failures[0].exitcode > 0 else 1
    return 0


def strip_nproc(argv: list[str]) -> list[str]:
    """``argv`` without its ``--nproc N`` / ``--nproc=N`` (what the launched processes get)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


@contextmanager
def session(device: str = "auto") -> Iterator[str]:
    """Open the process group for one command when started by ``torchrun``; yields the device to use.

    gloo on the CPU, nccl on CUDA (``device`` auto or cuda: GPU ``LOCAL_RANK``
    of this node). Outside ``torchrun`` it yields ``device`` unchanged.
    """
    if not launched():
        yield device
        return
    import torch
    import torch.distributed as dist

    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if cuda:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if local >= torch.cuda.device_count():
            raise ValueError(f"process {local} of this node has no GPU of its own ({torch.cuda.device_count()} "
                             f"visible): use --nproc {torch.cuda.device_count()} or --device cpu")
        torch.cuda.set_device(local)
        device = f"cuda:{local}"
    dist.init_process_group("nccl" if cuda else "gloo")
    try:
        yield device
    finally:
        dist.destroy_process_group()
