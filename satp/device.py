"""Device selection: ``--device auto`` runs on CUDA when available, else CPU."""

from __future__ import annotations

import torch


def resolve(device: str = "auto") -> torch.device:
    """'auto' -> cuda if available else cpu; 'cpu'/'cuda'/'cuda:N' as given (error if unavailable)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"--device {device}: CUDA is not available on this machine; use --device cpu or auto")
    return dev
