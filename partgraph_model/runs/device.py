"""Choosing the torch device at run time (CUDA when there is one, else the CPU), and
keeping training repeatable on it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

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


@contextmanager
def deterministic_algorithms() -> Iterator[None]:
    """Run the block with torch's deterministic implementations where there are some
    (a warning, not an error, where there are none), then restore the caller's setting.

    Why: with 2 CPU threads some kernel of the point-cloud model's backward pass (its
    rows are thousands of floats wide) otherwise adds in a thread-dependent order, and
    two runs with the same seed ended a few last bits apart. The box model's results are
    the same either way.
    """
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)
