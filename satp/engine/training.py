"""A small, resumable training loop shared by every model (Adam + StepLR, Sec. III-D).

``fit`` trains for at most ``epochs`` epochs, evaluates a validation metric
after each, stops early when it has not improved for ``patience`` epochs
(``patience=None``: never), keeps the best checkpoint (``best.pt``) and the
last completed epoch
(``last.pt``: model, optimiser, scheduler, RNG states, history), and resumes
from ``last.pt`` after an interruption. The shuffle order of epoch e is drawn
from a generator seeded with (seed, e), and all RNG states are restored on
resume, so an interrupted-and-resumed run reproduces an uninterrupted one on
the CPU.

The budget a model got is part of its result and of ``last.pt``: epochs run,
the best epoch, optimiser steps, samples per epoch, wall seconds and whether
it stopped early (:func:`budget`), so a report can show that methods were
compared on fair, converged training.

Data-parallel training (``torchrun --nproc_per_node=N``): when
``torch.distributed`` is initialised with more than one process, ``fit``
trains with :class:`~torch.nn.parallel.DistributedDataParallel` instead
(:func:`_fit_ddp`; the single-process loop above is untouched). Each step uses
the single-process run's global batch (``batch_size`` samples, drawn by the
same (seed, epoch) permutation), dealt out across the ranks by
:class:`GlobalBatchSampler` (a ``DistributedSampler``; ``set_epoch`` each
epoch); each rank's loss is weighted by its share of the batch, so the
averaged gradient is the global batch's and the loss curve matches one process
(exactly for a per-sample mean loss without batch statistics). Validation,
checkpoints, the log and ``budget.json`` are rank 0's only (the whole
validation set, once: no sample duplicated); its metrics are broadcast so that
every rank takes the same early-stopping decision. BatchNorm: on CUDA the
model's BatchNorm layers become ``SyncBatchNorm`` (batch statistics over the
global batch, as in one process); on the CPU (gloo), where PyTorch has no
SyncBatchNorm, each rank normalises with its own share's statistics and DDP
broadcasts rank 0's running statistics to every rank at the start of each
forward, so rank 0's running statistics are the ones that count: validation
and the checkpoints use them (the loss curve then differs from one process by
the batch-statistics noise of a B/N-sample share, and every share needs >= 2
samples: choose ``batch_size`` so that the last, short batch gives each rank 2).
The checkpoints hold the plain module's ``state_dict`` and load in a single
process.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch import nn
from torch.utils.data import BatchSampler, DataLoader, Dataset, RandomSampler, SequentialSampler
from torch.utils.data.distributed import DistributedSampler

from satp import faults
from satp.contracts.layout import RunLayout
from satp.console import progress, say
from satp.engine import distributed, torch_start
from satp.io import atomic_path, write_json

torch_start.install()  # optimisers without importing torch._dynamo (2.5 s a process): see satp/engine/torch_start.py


@dataclass
class TrainConfig:
    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3
    step_size: int = 10  # StepLR step, epochs
    gamma: float = 0.5
    weight_decay: float = 0.0
    grad_clip: float | None = 5.0
    seed: int = 0
    num_workers: int = 0
    patience: int | None = None  # early stopping: epochs without improvement of the validation metric
    # fair budget (issue 29): keep training epochs past ``epochs``, and never stop early, until at least
    # this many optimiser steps are done (None: no floor; the pipeline sets it to the predictor's steps)
    min_steps: int | None = None

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} = {v!r}: must be an integer >= 1")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise ValueError(f"lr = {self.lr!r}: must be a number > 0")
        if self.patience is not None and (not isinstance(self.patience, int) or self.patience < 1):
            raise ValueError(f"patience = {self.patience!r}: must be an integer >= 1, or None (no early stopping)")
        if self.min_steps is not None and (isinstance(self.min_steps, bool) or not isinstance(self.min_steps, int)
                                           or self.min_steps < 1):
            raise ValueError(f"min_steps = {self.min_steps!r}: must be an integer >= 1, or None (no step floor)")

    def to_dict(self) -> dict:
        """The fields; ``min_steps`` only when set, so configs without it hash and resume as before it existed."""
        d = asdict(self)
        if d["min_steps"] is None:
            del d["min_steps"]
        return d

    def epoch_cap(self, n_samples: int) -> int:
        """Epochs the loop may run on ``n_samples`` training samples: ``epochs``, raised to the epochs that
        ``min_steps`` steps of ``ceil(n_samples / batch_size)`` per epoch need."""
        per_epoch = -(-int(n_samples) // self.batch_size)
        if self.min_steps is None or per_epoch < 1:
            return self.epochs
        return max(self.epochs, -(-self.min_steps // per_epoch))


#: ``min_steps = "predictor"``: the step floor is the stage-1 predictor's optimiser steps (its budget.json)
PREDICTOR_STEPS = "predictor"


def resolve_min_steps(run_dir: str | Path, min_steps: int | str | None) -> int | None:
    """A ``min_steps`` setting as a number: ``"predictor"`` -> the steps in RUN_DIR/predictor/budget.json
    (ValueError naming the file when it is missing); an int or None as given."""
    if min_steps is None or isinstance(min_steps, int) and not isinstance(min_steps, bool):
        return min_steps
    if min_steps != PREDICTOR_STEPS:
        raise ValueError(f"min_steps = {min_steps!r}: expected an integer >= 1, {PREDICTOR_STEPS!r} or None")
    path = RunLayout(run_dir).predictor / "budget.json"
    if not path.exists():
        raise ValueError(f"{path}: no predictor budget, needed for min_steps = {PREDICTOR_STEPS!r} "
                         "(train the predictor first)")
    return max(1, int(json.loads(path.read_text())["steps"]))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])


def save_checkpoint(path: str | Path, obj: dict) -> None:
    """torch.save atomically (temp file, then rename)."""
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    return torch.load(path, map_location=map_location, weights_only=False)


class IndexDataset(Dataset):
    """A Dataset of integer ids (sample ids, cache rows); the loss gathers the batch from memory maps."""

    def __init__(self, ids: np.ndarray):
        self.ids = np.asarray(ids, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i):
        """One id (int), or for a list of positions the (B,) int64 tensor of their ids (a whole batch)."""
        if isinstance(i, (list, tuple, np.ndarray)):
            return torch.from_numpy(self.ids[np.asarray(i, dtype=np.int64)])
        return int(self.ids[i])


CHECKPOINT_FILES = ("best.pt", "last.pt", "train_log.jsonl", "manifest.json", "config.json", "budget.json")


def clear_checkpoints(out_dir: Path) -> None:
    """Delete a training folder's checkpoints, log, manifest and config."""
    for name in CHECKPOINT_FILES:
        (out_dir / name).unlink(missing_ok=True)


def checkpoint_stale(out_dir: Path, cfg: TrainConfig, meta: dict, keys: tuple[str, ...]) -> bool:
    """True when ``out_dir`` holds training state from another config (so it must not be resumed).

    Stale: a log without ``last.pt``, or a ``last.pt`` whose TrainConfig or whose
    ``meta[k]`` for any of ``keys`` differs from the current run's.
    """
    last = out_dir / "last.pt"
    if not last.exists():
        return (out_dir / "train_log.jsonl").exists()
    ck = load_checkpoint(last)
    old = ck.get("meta", {})
    return ck.get("train_config") != cfg.to_dict() or any(old.get(k) != meta[k] for k in keys)


def staging_dir(final: str | Path) -> Path:
    """The hidden sibling ``PARENT/.<name>.new/`` a (re)training writes into before it replaces ``final``."""
    final = Path(final)
    return final.parent / f".{final.name}.new"


def begin_staging(final: str | Path, force: bool, stale: Callable[[Path], bool]) -> Path:
    """The staging folder to train ``final``'s replacement in (created; resumable).

    A staging folder left by a killed run is resumed unless ``force`` or ``stale(staging)``
    (another config's training state), in which case it is emptied. A ``final`` folder that
    holds an unfinished training of the old in-place layout (``last.pt`` but no manifest)
    is moved there to be resumed. ``final`` itself is never touched here.
    """
    final = Path(final)
    work = staging_dir(final)
    if work.exists() and (force or stale(work)):
        shutil.rmtree(work)
    if (not work.exists() and not force and (final / "last.pt").exists()
            and not (final / "manifest.json").exists() and not stale(final)):
        final.rename(work)
    work.mkdir(parents=True, exist_ok=True)
    return work


def remove_outputs(paths: Iterable[str | Path]) -> None:
    """Delete files or folders (the outputs of a model that is being replaced)."""
    for p in paths:
        p = Path(p)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)


def commit_staging(work: str | Path, final: str | Path, stale_outputs: Iterable[str | Path] = (),
                   writers: dict[Path, Callable[[Path], Any]] | None = None) -> Path:
    """Replace ``final`` by the finished staging folder ``work``, removing ``stale_outputs`` first.

    One :class:`satp.commit.Commit` in the run folder (the nearest folder above ``final`` with
    a run.json): the old model's predictions / diagnostics (``stale_outputs``) go, the new model's
    tables (``writers``: final path -> ``write(staged_path)``, e.g. its diagnostics) come, and the
    new folder is exchanged with the old one, all at one point, so a reader never sees the new model
    beside the old one's tables or without its own, nor no model folder at all; a kill -9 in the
    middle is finished by the next reader or writer of the run folder (:func:`satp.commit.settle`).
    """
    from satp.commit import Commit

    work, final = Path(work).absolute(), Path(final).absolute()
    stale = [Path(p).absolute() for p in stale_outputs]
    new = {Path(p).absolute(): w for p, w in (writers or {}).items()}
    folder = run_root(final)
    if not all(folder in p.parents for p in [*stale, *new]):
        folder = Path(os.path.commonpath([final.parent, *(p.parent for p in [*stale, *new])]))
    final.parent.mkdir(parents=True, exist_ok=True)
    # the new folder in, the old model's tables out, at one point (satp.commit; the folder is never missing)
    with Commit(folder, f"train-{final.relative_to(folder).as_posix().replace('/', '-')}", stage="train",
                of=final.relative_to(folder).as_posix(), hint="satp status {folder}") as c:
        for p in stale:
            c.remove(p.relative_to(folder), label=f"remove:{p.relative_to(folder).as_posix()}")
        for p, write in new.items():
            write(c.path(p.relative_to(folder), label=f"table:{p.name}"))
        c.adopt(final.relative_to(folder), work, label="folder")
        c.commit()
    return final


def run_root(path: str | Path) -> Path:
    """The run folder ``path`` is in (the nearest folder above it with a run.json), else its parent."""
    path = Path(path).absolute()
    for d in path.parents:
        if (d / "run.json").exists():
            return d
    return path.parent


def make_loader(dataset: Dataset, cfg: TrainConfig, epoch: int, shuffle: bool = True) -> DataLoader:
    """A DataLoader whose shuffle order depends only on (seed, epoch)."""
    g = torch.Generator()
    g.manual_seed(cfg.seed * 100_003 + epoch)
    sampler = RandomSampler(dataset, generator=g) if shuffle else None
    if isinstance(dataset, IndexDataset):  # the same batches, each fetched as one tensor: no per-sample Python
        batches = BatchSampler(sampler if sampler is not None else SequentialSampler(dataset), cfg.batch_size, False)
        return DataLoader(dataset, sampler=batches, batch_size=None, num_workers=cfg.num_workers,
                          persistent_workers=False)
    return DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, shuffle=False,
                      num_workers=cfg.num_workers, persistent_workers=False)


def make_optimizer(params, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam for ``params``, with the fused kernel where PyTorch has one (CPU, CUDA; one kernel for every
    parameter instead of ~10 operators each: 20.6 -> 1.9 ms a step for the predictor's 496,302 parameters
    on this machine's CPU, 1 thread, issue 33)."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
    return torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused or None)


def fit(
    model: nn.Module,
    train_set: Dataset,
    loss_fn: Callable[[nn.Module, dict], torch.Tensor],
    val_fn: Callable[[nn.Module], dict[str, float]],
    out_dir: str | Path,
    cfg: TrainConfig,
    metric: str = "val_loss",
    params: list[nn.Parameter] | None = None,
    meta: dict[str, Any] | None = None,
    desc: str = "train",
    quiet: bool = False,
    on_epoch_start: Callable[[nn.Module, int], None] | None = None,
    val_rows: int | None = None,
) -> dict:
    """Train ``model`` and keep the best checkpoint by ``val_fn(model)[metric]`` (lower is better).

    Args:
        loss_fn: batch -> scalar loss (the model is in train mode).
        val_fn: evaluates the model (it should switch to eval mode and back is done here).
        params: parameters to optimise (default: all with requires_grad).
        meta: stored in both checkpoints (config, data hash, git commit, ...).
        on_epoch_start: called as (model, epoch) before each epoch's first batch (e.g. to refit
            normalisation buffers, which the checkpoints then hold).
        val_rows: agent rows ``val_fn`` validates on, recorded in ``budget.json`` (the fair-budget rule:
            a method with fewer steps than the predictor must have stopped on >= 5,000 of them).

    ``cfg.min_steps``: the loop runs past ``cfg.epochs`` (up to :meth:`TrainConfig.epoch_cap`) and early
    stopping waits until that many optimiser steps are done.

    Returns: {"best": {...metrics of the best epoch}, "history": [...], "epochs_run": int
    (in this call), "budget": :func:`budget` of the whole training}.

    Under ``torchrun`` (``torch.distributed`` initialised, world size > 1): :func:`_fit_ddp`.
    """
    if (world := distributed.world()) is not None:
        return _fit_ddp(model, train_set, loss_fn, val_fn, out_dir, cfg, metric, params, meta, desc, quiet,
                        on_epoch_start, *world, val_rows=val_rows)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = params if params is not None else [p for p in model.parameters() if p.requires_grad]
    opt, sched, history, best, start, stopped = _start(model, params, cfg, out / "last.pt", "cpu",
                                                       None if quiet else f"[{desc}] resuming")
    cap = cfg.epoch_cap(len(train_set))
    for epoch in range(start, cap):
        if stopped:
            break
        if on_epoch_start is not None:
            on_epoch_start(model, epoch)
        model.train()
        loader = make_loader(train_set, cfg, epoch)
        t0 = time.perf_counter()
        total, n = 0.0, 0
        bar = progress(loader, desc=f"{desc} {epoch + 1}/{cap}", leave=False, disable=quiet)
        for batch in bar:
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model, batch)
            loss.backward()
            if cfg.grad_clip:
                nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            total += float(loss.detach())
            n += 1
            bar.set_postfix(loss=f"{total / n:.4f}")
        sched.step()
        model.eval()
        with torch.no_grad():
            val = val_fn(model)
        rec = {"epoch": epoch + 1, "train_loss": total / max(n, 1), **val,
               "seconds": time.perf_counter() - t0, "samples": len(train_set), "steps": n}
        history.append(rec)
        improved, stopped = _early_stop(rec, best, metric, cfg, history)
        if improved:
            best = dict(rec)
        _commit_epoch(out, model.state_dict(), opt, sched, {"rng": _rng_state()}, rec, history, best, improved,
                      stopped, cfg, meta, metric, desc, quiet, val_rows=val_rows, cap=cap)
    return {"best": best, "history": history, "epochs_run": len(history) - start,
            "budget": budget(history, best, cfg, stopped, metric, val_rows, cap)}


def _commit_epoch(out: Path, state: dict, opt, sched, extra: dict, rec: dict, history: list[dict], best: dict,
                  improved: bool, stopped: bool, cfg: TrainConfig, meta: dict | None, metric: str, desc: str,
                  quiet: bool, world: int | None = None, val_rows: int | None = None,
                  cap: int | None = None) -> None:
    """Write what one finished epoch leaves on disk, in both loops of :func:`fit`: ``best.pt`` when it
    ``improved``, ``last.pt`` (with ``extra``: the RNG state(s), under DDP the world size), the log line,
    ``budget.json``, and the status lines (``world``: the DDP process count, named in them)."""
    if improved:
        save_checkpoint(out / "best.pt", {"model": state, "epoch": rec["epoch"], "metrics": rec,
                                          "meta": meta or {}, "train_config": cfg.to_dict()})
    save_checkpoint(out / "last.pt", {"model": state, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                                      "epoch": rec["epoch"] - 1, "history": history, "best": best, "meta": meta or {},
                                      "train_config": cfg.to_dict(), "stopped_early": stopped, **extra})
    with open(out / "train_log.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")
    faults.point(f"train.epoch:{rec['epoch']}")
    procs = f" ({world} processes)" if world else ""
    if not quiet:
        say(f"[{desc}] epoch {rec['epoch']}/{cap or cfg.epochs}{procs} " +
            " ".join(f"{k}={v:.4f}" for k, v in rec.items() if isinstance(v, float)))
    write_json(out / "budget.json", {"desc": desc, "metric": metric, **({"world_size": world} if world else {}),
                                     **budget(history, best, cfg, stopped, metric, val_rows, cap)})
    if stopped:
        say(f"[{desc}] stopped early after epoch {rec['epoch']}: no improvement of {metric} for "
            f"{cfg.patience} epochs (best epoch {best['epoch']})")


def _start(model: nn.Module, params, cfg: TrainConfig, last_path: Path, map_location, resume_msg: str | None,
           msg_tail: str = "", rank: int = 0) -> tuple:
    """Adam + StepLR for ``params``, resumed from ``last_path`` when it was
    written with the same TrainConfig (model, optimiser, scheduler, RNG, history); seeded when fresh.
    Under DDP each ``rank`` takes its own RNG state back (rank 0's when the world was smaller).

    Returns (opt, sched, history, best, start epoch, stopped early); ``resume_msg`` is said on resuming.
    """
    opt = make_optimizer(params, cfg)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.step_size), gamma=cfg.gamma)
    history: list[dict] = []
    best: dict | None = None
    start, stopped = 0, False
    if last_path.exists():
        ck = load_checkpoint(last_path, map_location=map_location)
        if ck.get("train_config") == cfg.to_dict():
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
            ranks = ck.get("rng_ranks") or [ck["rng"]]
            _set_rng_state(ranks[rank] if rank < len(ranks) else ck["rng"])
            history, best, start = ck["history"], ck["best"], ck["epoch"] + 1
            stopped = bool(ck.get("stopped_early", False))
            if resume_msg:
                say(f"{resume_msg} after epoch {start} of {cfg.epochs}{msg_tail}")
    if start == 0:
        seed_everything(cfg.seed)
    return opt, sched, history, best, start, stopped


def _early_stop(rec: dict, best: dict | None, metric: str, cfg: TrainConfig,
                history: list[dict] | None = None) -> tuple[bool, bool]:
    """-> (this epoch improved ``metric`` on the best so far, training stops: ``cfg.patience`` epochs without,
    and, with ``cfg.min_steps``, at least that many optimiser steps done over ``history``)."""
    improved = best is None or rec[metric] < best[metric]
    enough = cfg.min_steps is None or sum(h.get("steps", 0) for h in (history or [rec])) >= cfg.min_steps
    return improved, (not improved and enough and cfg.patience is not None
                      and rec["epoch"] - int(best["epoch"]) >= cfg.patience)


class GlobalBatchSampler(DistributedSampler):
    """This rank's share of each global batch of the single-process run (a batch sampler).

    The permutation of epoch e is the one :func:`make_loader` draws (a generator seeded with
    ``seed * 100_003 + e``; ``set_epoch(e)`` selects it), cut into global batches of
    ``batch_size``; rank r takes the r-th of ``num_replicas`` consecutive slices of each. A rank
    whose slice of the last, short batch is empty repeats that batch's last sample with weight 0,
    so every rank runs the same number of steps. ``shares[i]`` = (real samples of this rank,
    samples of the global batch) of step i of the current epoch.
    """

    def __init__(self, dataset: Dataset, batch_size: int, seed: int, num_replicas: int, rank: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed * 100_003)
        self.batch_size = batch_size
        self.shares: list[tuple[int, int]] = []

    def _batches(self) -> list[list[int]]:
        g = torch.Generator()
        g.manual_seed(self.seed + self.epoch)
        perm = torch.randperm(len(self.dataset), generator=g).tolist()
        out, self.shares = [], []
        for i in range(0, len(perm), self.batch_size):
            chunk = perm[i:i + self.batch_size]
            per = -(-len(chunk) // self.num_replicas)
            mine = chunk[self.rank * per:(self.rank + 1) * per]
            self.shares.append((len(mine), len(chunk)))
            out.append(mine or chunk[-1:])
        return out

    def __iter__(self):
        return iter(self._batches())

    def __len__(self) -> int:
        return -(-len(self.dataset) // self.batch_size)


def _fit_ddp(model, train_set, loss_fn, val_fn, out_dir, cfg: TrainConfig, metric, params, meta, desc, quiet,
             on_epoch_start, rank: int, world: int, val_rows: int | None = None) -> dict:
    """:func:`fit` on ``world`` processes with DistributedDataParallel (see the module docstring).

    ``loss_fn`` gets the DDP-wrapped model: it must run the forward pass through it (the gradient
    all-reduce hooks on that forward).
    """
    import torch.distributed as dist

    out = Path(out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    dev = next(model.parameters()).device
    params = params if params is not None else [p for p in model.parameters() if p.requires_grad]
    dist.barrier()
    opt, sched, history, best, start, stopped = _start(model, params, cfg, out / "last.pt", dev,
                                                       None if quiet or rank else f"[{desc}] resuming",
                                                       f" ({world} processes)", rank)
    if dev.type == "cuda":
        model = nn.SyncBatchNorm.convert_sync_batchnorm(model)
    # find_unused_parameters: which parameters a batch uses can depend on the batch (the predictor's
    # per-group heads); DDP then marks the others ready instead of waiting for their gradients forever
    # (torch_start.ddp: DistributedDataParallel's own constructor, without importing torch._dynamo: ~2 CPU-s a rank)
    wrapped = torch_start.ddp(model, device_ids=[dev.index] if dev.type == "cuda" else None,
                              find_unused_parameters=True)
    sampler = GlobalBatchSampler(train_set, cfg.batch_size, cfg.seed, world, rank)
    cap = cfg.epoch_cap(len(train_set))
    for epoch in range(start, cap):
        if stopped:
            break
        if on_epoch_start is not None:
            on_epoch_start(model, epoch)
        model.train()
        sampler.set_epoch(epoch)
        loader = DataLoader(train_set, batch_sampler=sampler, num_workers=cfg.num_workers)
        t0 = time.perf_counter()
        total, n = 0.0, 0
        bar = progress(loader, desc=f"{desc} {epoch + 1}/{cap}", leave=False, disable=quiet or rank != 0)
        for batch in bar:
            mine, whole = sampler.shares[n]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(wrapped, batch)
            (loss * (mine * world / whole)).backward()  # DDP averages over ranks: the global batch's mean
            if cfg.grad_clip:
                nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            step = torch.tensor([float(loss.detach()) * mine / whole], dtype=torch.float64, device=dev)
            dist.all_reduce(step)
            total += float(step)
            n += 1
            bar.set_postfix(loss=f"{total / n:.4f}")
        sched.step()
        msg = [None]
        if rank == 0:
            model.eval()
            with torch.no_grad():
                msg = [val_fn(model)]
        dist.broadcast_object_list(msg, src=0)
        val = msg[0]
        rec = {"epoch": epoch + 1, "train_loss": total / max(n, 1), **val,
               "seconds": time.perf_counter() - t0, "samples": len(train_set), "steps": n}
        history.append(rec)
        improved, stopped = _early_stop(rec, best, metric, cfg, history)
        if improved:
            best = dict(rec)
        rngs = [None] * world  # every rank's RNG state: a resumed run draws what an uninterrupted one would
        dist.all_gather_object(rngs, _rng_state())
        if rank == 0:
            _commit_epoch(out, model.state_dict(), opt, sched, {"rng": rngs[0], "rng_ranks": rngs, "world_size": world},
                          rec, history, best, improved, stopped, cfg, meta, metric, desc, quiet, world,
                          val_rows=val_rows, cap=cap)
    dist.barrier()  # rank 0's checkpoints are on disk before any rank returns
    return {"best": best, "history": history, "epochs_run": len(history) - start,
            "budget": budget(history, best, cfg, stopped, metric, val_rows, cap)}


def budget(history: list[dict], best: dict | None, cfg: TrainConfig, stopped_early: bool,
           metric: str = "val_loss", val_rows: int | None = None, cap: int | None = None) -> dict:
    """What a training got: epochs run (of the ``max_epochs`` cap), best epoch, optimiser steps, wall seconds.

    ``max_epochs``: ``cap`` (the loop's, :meth:`TrainConfig.epoch_cap`) or ``cfg.epochs``; ``min_steps``: the
    step floor it trained under (None: none); ``val_rows``: the validation set's agent rows (None: not recorded).
    A report marks a method under-trained against the predictor's ``steps`` (issue 29's rule: at least the
    predictor's steps, or stopped early on >= 5,000 validation rows with patience >= 10).

    ``converged``: the best epoch is not the last one (the validation metric
    stopped improving), or ``metric`` moved by less than 1 % of its level over
    the last five epochs (a flat curve).
    """
    epochs = len(history)
    best_epoch = int(best["epoch"]) if best else 0
    vals = [h.get(metric) for h in history[-5:]]
    flat = (len(vals) == 5 and all(v is not None for v in vals)
            and max(vals) - min(vals) <= 0.01 * max(abs(v) for v in vals))
    return {"epochs": epochs, "max_epochs": cap or cfg.epochs, "best_epoch": best_epoch,
            "steps": int(sum(h.get("steps", 0) for h in history)), "samples_per_epoch": int(history[-1]["samples"])
            if history else 0, "seconds": round(float(sum(h["seconds"] for h in history)), 3),
            "batch_size": cfg.batch_size, "lr": cfg.lr, "patience": cfg.patience, "stopped_early": stopped_early,
            "converged": bool(best_epoch < epochs or flat), "min_steps": cfg.min_steps, "val_rows": val_rows}
