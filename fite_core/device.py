"""Where tensors live: CUDA when present, else the CPU."""

from __future__ import annotations

import torch


def default_device() -> torch.device:
    """CUDA when present, else CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a :class:`torch.device`; None (or ``"auto"``) = :func:`default_device`."""
    if device is None or str(device) == "auto":
        return default_device()
    return torch.device(device)
