"""Choosing the torch device at run time: CUDA when there is one, else the CPU."""

from __future__ import annotations

import torch

from partgraph.errors import PartgraphError


class DeviceError(PartgraphError, ValueError):
    """The requested device cannot be used on this machine."""


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """``auto`` or None: CUDA when available, else CPU; otherwise the named device
    (``cpu``, ``cuda``, ``cuda:1``...), refused with :class:`DeviceError` when it is a
    CUDA device and CUDA is not available."""
    if name is None or name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise DeviceError(f"unknown device {name!r}: {exc}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"device {str(name)!r} requested but CUDA is not available")
    return device
