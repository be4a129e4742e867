"""A small, resumable training loop shared by every model (Adam + StepLR, Sec. III-D).

``fit`` trains for ``epochs`` epochs, evaluates a validation metric after each,
keeps the best checkpoint (``best.pt``) and the last completed epoch
(``last.pt``: model, optimiser, scheduler, RNG states, history), and resumes
from ``last.pt`` after an interruption. The shuffle order of epoch e is drawn
from a generator seeded with (seed, e), and all RNG states are restored on
resume, so an interrupted-and-resumed run reproduces an uninterrupted one on
the CPU.
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, RandomSampler

from satp.console import progress, say
from satp.io import atomic_path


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
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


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

    def __getitem__(self, i: int) -> int:
        return int(self.ids[i])


CHECKPOINT_FILES = ("best.pt", "last.pt", "train_log.jsonl", "manifest.json", "config.json")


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


def make_loader(dataset: Dataset, cfg: TrainConfig, epoch: int, shuffle: bool = True) -> DataLoader:
    """A DataLoader whose shuffle order depends only on (seed, epoch)."""
    g = torch.Generator()
    g.manual_seed(cfg.seed * 100_003 + epoch)
    sampler = RandomSampler(dataset, generator=g) if shuffle else None
    return DataLoader(dataset, batch_size=cfg.batch_size, sampler=sampler, shuffle=False,
                      num_workers=cfg.num_workers, persistent_workers=False)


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
) -> dict:
    """Train ``model`` and keep the best checkpoint by ``val_fn(model)[metric]`` (lower is better).

    Args:
        loss_fn: batch -> scalar loss (the model is in train mode).
        val_fn: evaluates the model (it should switch to eval mode and back is done here).
        params: parameters to optimise (default: all with requires_grad).
        meta: stored in both checkpoints (config, data hash, git commit, ...).

    Returns: {"best": {...metrics of the best epoch}, "history": [...], "epochs_run": int}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    params = params if params is not None else [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=max(1, cfg.step_size), gamma=cfg.gamma)
    history: list[dict] = []
    best: dict | None = None
    start = 0
    last_path = out / "last.pt"
    if last_path.exists():
        ck = load_checkpoint(last_path)
        if ck.get("train_config") == cfg.to_dict():
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optimizer"])
            sched.load_state_dict(ck["scheduler"])
            _set_rng_state(ck["rng"])
            history, best, start = ck["history"], ck["best"], ck["epoch"] + 1
            if not quiet:
                say(f"[{desc}] resuming after epoch {start} of {cfg.epochs}")
    if start == 0:
        seed_everything(cfg.seed)
    log = out / "train_log.jsonl"
    for epoch in range(start, cfg.epochs):
        model.train()
        loader = make_loader(train_set, cfg, epoch)
        t0 = time.perf_counter()
        total, n = 0.0, 0
        bar = progress(loader, desc=f"{desc} {epoch + 1}/{cfg.epochs}", leave=False, disable=quiet)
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
               "seconds": time.perf_counter() - t0, "samples": len(train_set)}
        history.append(rec)
        if best is None or val[metric] < best[metric]:
            best = dict(rec)
            save_checkpoint(out / "best.pt", {"model": model.state_dict(), "epoch": epoch + 1, "metrics": rec,
                                              "meta": meta or {}, "train_config": cfg.to_dict()})
        save_checkpoint(last_path, {"model": model.state_dict(), "optimizer": opt.state_dict(),
                                    "scheduler": sched.state_dict(), "rng": _rng_state(), "epoch": epoch,
                                    "history": history, "best": best, "meta": meta or {},
                                    "train_config": cfg.to_dict()})
        with open(log, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if not quiet:
            say(f"[{desc}] epoch {epoch + 1}/{cfg.epochs} " +
                " ".join(f"{k}={v:.4f}" for k, v in rec.items() if isinstance(v, float)))
    return {"best": best, "history": history, "epochs_run": cfg.epochs - start}
