"""Device selection: ``--device auto`` runs on CUDA when available, else CPU."""

from __future__ import annotations

import torch


def resolve(device: str = "auto") -> torch.device:
    """'auto' -> cuda if available else cpu; 'cpu'/'cuda'/'cuda:N' as given (ValueError if unavailable)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise ValueError(f"--device {device}: not a device; use auto, cpu, cuda or cuda:N") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine; use --device cpu or auto")
    return dev
