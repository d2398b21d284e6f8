"""Checkpoints: weights, optimiser, scheduler and RNG state in one file, loaded safely.

A checkpoint is a ``torch.save`` file holding only tensors, numbers, strings, lists and
dicts (the model configuration is a JSON string), read back with
``torch.load(weights_only=True)``: loading never runs code from the file. Writes are
atomic (temporary file + rename).
"""

from __future__ import annotations

import json
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from partgraph.errors import PartgraphError
from partgraph.io.atomic import write_atomic
from partgraph_model.model import ModelConfig, StructureNetVAE

FORMAT = "partgraph.structurenet-box"
VERSION = 1


class CheckpointError(PartgraphError, ValueError):
    """A checkpoint file is missing, unreadable, unsafe or not a partgraph checkpoint."""


def save_checkpoint(
    path: str | os.PathLike,
    model: StructureNetVAE,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    epoch: int = 0,
    state: dict | None = None,
) -> Path:
    """Write ``path`` atomically. ``epoch``: the number of epochs completed; ``state``:
    JSON-serialisable training state (best validation loss, ...). The torch RNG states
    are saved so a resumed run draws the same numbers as an uninterrupted one."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.config.to_json(),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "epoch": int(epoch),
        "state": json.dumps(state or {}, sort_keys=True),
        "rng_cpu": torch.get_rng_state(),
        "rng_cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        payload["scheduler"] = scheduler.state_dict()
    return write_atomic(path, lambda f: torch.save(payload, f))


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint onto the CPU with ``weights_only=True``; CheckpointError naming
    the file and the reason when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, OSError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"checkpoint {path} cannot be loaded safely: {reason}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a partgraph StructureNet checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"checkpoint {path} has version {payload.get('version')}, expected {VERSION}"
        )
    for key in ("config", "model", "epoch", "state"):
        if key not in payload:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    return payload


def model_from_checkpoint(
    payload: dict, device: torch.device | str = "cpu", path: str | os.PathLike = "<checkpoint>"
) -> StructureNetVAE:
    """Rebuild the model of a loaded checkpoint (weights must match its config)."""
    try:
        from partgraph_model.pointcloud.geometry import build_model

        config = ModelConfig.from_dict(json.loads(payload["config"]))
        model = build_model(config)  # box or point-cloud parts, as the config says
        model.load_state_dict(payload["model"])
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {path}: the weights do not match its config: {exc}"
        ) from None
    return model.to(device)


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> StructureNetVAE:
    """A model in eval mode from a checkpoint file."""
    return model_from_checkpoint(load_checkpoint(path), device, path).eval()


def restore_rng(payload: dict) -> None:
    """Set the torch RNGs to the state saved in a checkpoint."""
    torch.set_rng_state(payload["rng_cpu"])
    if payload.get("rng_cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(payload["rng_cuda"])
