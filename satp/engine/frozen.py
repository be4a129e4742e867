"""Build models from their checkpoints and freeze them: the one place a trained model is loaded.

Every loader returns a model in eval mode with ``requires_grad`` off, on the
resolved device, plus the checkpoint's meta and the checkpoint file's SHA-256
(``checkpoint_hash``), which every table made from it records.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from satp.contracts.layout import RunLayout
from satp.contracts.methods import SA_DEFAULT, parse_variant
from satp.device import resolve
from satp.engine.training import load_checkpoint
from satp.io import file_hash
from satp.models.base import GripAdapter
from satp.models.grip import GripConfig, GripPredictor
from satp.models.mu import MUConfig, MUPredictor
from satp.models.sa import SAConfig, SAModule


def freeze(model: nn.Module, device: torch.device) -> nn.Module:
    """``model`` on ``device`` in eval mode with every parameter's gradient off."""
    model.to(device).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    return model


def grip_config_for(meta: dict, config: GripConfig | None = None) -> GripConfig:
    """GripConfig with num_node, max_hop and future taken from the windows meta.json."""
    d = (config or GripConfig()).to_dict()
    d.update(num_node=int(meta["max_agents"]), max_hop=int(meta["max_hop"]), future=int(meta["future"]))
    return GripConfig(**d)


def build_adapter(cfg: GripConfig, radius: float, max_hop: int) -> GripAdapter:
    return GripAdapter(GripPredictor(cfg), radius, max_hop)


def load_predictor(run_dir: str | Path, device: str = "auto", which: str = "best") -> tuple[GripAdapter, dict]:
    """Load RUN_DIR/predictor/<which>.pt as a frozen GripAdapter in eval mode.

    Returns (adapter, meta): meta holds grip_config, train_config, data_hash,
    git_commit, radius, max_hop, windows_meta, epoch, metrics, checkpoint, checkpoint_hash.
    """
    path = RunLayout(run_dir).predictor_checkpoint(which)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no predictor checkpoint; run `satp train predictor DATA_DIR --run {run_dir}`")
    dev = resolve(device)
    ck = load_checkpoint(path, map_location=dev)
    meta = dict(ck["meta"])
    meta.update(epoch=ck.get("epoch"), metrics=ck.get("metrics"), checkpoint=str(path),
                checkpoint_hash=file_hash(path))
    adapter = build_adapter(GripConfig(**meta["grip_config"]), meta["radius"], meta["max_hop"])
    adapter.model.load_state_dict(ck["model"])
    return freeze(adapter, dev), meta


def load_grip_checkpoint(path: Path, dev: torch.device, cls=GripPredictor) -> tuple[GripAdapter, dict]:
    """A baseline's GripPredictor (or ``cls=MUPredictor``) checkpoint as a frozen GripAdapter, with its meta."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing; run `satp train baseline ...` first")
    ck = load_checkpoint(path, map_location=dev)
    meta = ck["meta"]
    model = MUPredictor(MUConfig.from_dict(meta["mu_config"])) if cls is MUPredictor else \
        GripPredictor(GripConfig(**meta["grip_config"]))
    model.load_state_dict(ck["model"])
    adapter = freeze(GripAdapter(model, float(meta["radius"]), int(meta["max_hop"])), dev)
    return adapter, {**meta, "checkpoint_hash": file_hash(path)}


def load_sa(run_dir: str | Path, variant: str = SA_DEFAULT, device: str = "auto",
            which: str = "best", folder: str | Path | None = None) -> SAModule:
    """A trained module in eval mode with frozen parameters (joint variants: the SA half of RUN_DIR/joint).

    ``folder``: read the checkpoint from there instead (a staging folder being committed)."""
    joint = parse_variant(variant)["joint"]
    ckdir = Path(folder) if folder is not None else RunLayout(run_dir).sa(variant)
    path = ckdir / f"{which}.pt"
    if not path.exists():
        cmd = "satp train joint DATA_DIR --run RUN_DIR" if joint else f"satp train sa {run_dir}"
        raise FileNotFoundError(f"{path}: no SA checkpoint for variant {variant}; run `{cmd}`")
    dev = resolve(device)
    ck = load_checkpoint(path, map_location=dev)
    module = SAModule(SAConfig(**ck["meta"]["sa_config"]))
    state = ck["model"]
    if joint:
        state = {k[3:]: v for k, v in state.items() if k.startswith("sa.")}
    module.load_state_dict(state)
    return freeze(module, dev)


def load_joint_adapter(run_dir: str | Path, device: str = "auto", variant: str | None = None):
    """The predictor half of RUN_DIR/joint/best.pt as a frozen GripAdapter in eval mode (``variant``: a
    ``-joint`` SA variant naming whose model: ``...-joint-seed<k>`` reads RUN_DIR/joint-seed<k>/best.pt).

    Returns (adapter, meta): meta is the checkpoint's (grip_config, sa_config, lambda, radius (m),
    max_hop, variant, ...) plus checkpoint_hash. Its SA half is :func:`load_sa` of the ``-joint`` variant.
    """
    path = (RunLayout(run_dir).sa(variant) if variant else RunLayout(run_dir).joint) / "best.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no joint checkpoint; run `satp train joint DATA_DIR --run {run_dir}`")
    dev = resolve(device)
    ck = load_checkpoint(path, map_location=dev)
    meta = {**ck["meta"], "checkpoint_hash": file_hash(path)}
    adapter = build_adapter(GripConfig(**meta["grip_config"]), meta["radius"], meta["max_hop"])
    adapter.load_state_dict({k[len("adapter."):]: v for k, v in ck["model"].items() if k.startswith("adapter.")})
    return freeze(adapter, dev), meta
