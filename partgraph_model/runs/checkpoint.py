"""Checkpoints of the VAE: weights, optimiser, scheduler and RNG state in one file.

The file format, its safe loading and the run folder's names are
:mod:`partgraph_model.runs.folder`'s (:data:`~partgraph_model.runs.folder.VAE_RUN`); the
model configuration is stored as a JSON string, and the part geometry it names
(:mod:`partgraph_model.parts`) rebuilds the model.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from partgraph_model.network.model import ModelConfig, StructureNetVAE
from partgraph_model.parts.registry import geometry_of
from partgraph_model.runs.folder import (
    VAE_RUN,
    CheckpointError,
    find_checkpoint,
    load_checkpoint_file,
    save_checkpoint_file,
)

_RENAMED_MODULES = {"box_encoder.": "geometry_encoder.", "box_decoder.": "geometry_decoder."}
"""Weights of checkpoints written before the part-geometry modules were renamed."""


def save_checkpoint(
    path: str | os.PathLike,
    model: StructureNetVAE,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    epoch: int = 0,
    state: dict | None = None,
    rng_cuda: list[torch.Tensor] | None = None,
) -> Path:
    """Write ``path`` atomically. ``epoch``: the number of epochs completed; ``state``:
    JSON-serialisable training state (best validation loss, ...). The torch RNG states
    are saved so a resumed run draws the same numbers as an uninterrupted one;
    ``rng_cuda``: the CUDA states to save (default: every device's)."""
    if rng_cuda is None:
        rng_cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []
    payload = {
        "config": model.config.to_json(),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "epoch": int(epoch),
        "state": json.dumps(state or {}, sort_keys=True),
        "rng_cpu": torch.get_rng_state(),
        "rng_cuda": rng_cuda,
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        payload["scheduler"] = scheduler.state_dict()
    return save_checkpoint_file(path, VAE_RUN, payload)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint onto the CPU safely; CheckpointError naming the file and the
    reason when it cannot be used."""
    payload = load_checkpoint_file(path, VAE_RUN)
    for key in ("config", "model", "epoch", "state"):
        if key not in payload:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    return payload


def _current_names(weights: dict) -> dict:
    out = {}
    for key, value in weights.items():
        for old, new in _RENAMED_MODULES.items():
            if key.startswith(old):
                key = new + key[len(old) :]
        out[key] = value
    return out


def model_from_checkpoint(
    payload: dict, device: torch.device | str = "cpu", path: str | os.PathLike = "<checkpoint>"
) -> StructureNetVAE:
    """Rebuild the model of a loaded checkpoint (weights must match its config)."""
    try:
        config = ModelConfig.from_dict(json.loads(payload["config"]))
        model = geometry_of(config).model_from_config(config)
        model.load_state_dict(_current_names(payload["model"]))
    except (ValueError, TypeError, KeyError, RuntimeError) as exc:
        raise CheckpointError(
            f"checkpoint {path}: the weights do not match its config: {exc}"
        ) from None
    return model.to(device)


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> StructureNetVAE:
    """A model in eval mode from a checkpoint file."""
    return model_from_checkpoint(load_checkpoint(path), device, path).eval()


def load_run_model(run: str | os.PathLike, device: torch.device | str = "cpu") -> StructureNetVAE:
    """The model of a run folder (its best checkpoint, else its last) or checkpoint file."""
    return load_model(find_checkpoint(run, VAE_RUN), device)


def restore_rng(payload: dict) -> None:
    """Set the torch RNGs to the state saved in a checkpoint."""
    torch.set_rng_state(payload["rng_cpu"])
    if payload.get("rng_cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(payload["rng_cuda"])
