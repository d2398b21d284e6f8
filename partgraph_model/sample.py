"""Sampling and reconstruction with a trained run, and writing decoded shapes.

``sample_shapes`` draws z ~ N(0, I) from a generator seeded by ``seed`` (same seed, same
shapes, same bytes on disk); ``reconstruct`` encodes a shape and decodes the mean code.
``write_shapes`` writes StructureNet-format JSON, a box mesh per shape coloured by label
(via :mod:`partgraph.export`) and one PNG grid.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch

from partgraph.export import export_shape, render_preview
from partgraph.hierarchy import Shape
from partgraph_model.checkpoint import CheckpointError, load_model
from partgraph_model.data import DatasetError, check_shape
from partgraph_model.model import StructureNetVAE
from partgraph_model.pointcloud.geometry import write_decoded_shape
from partgraph_model.train import BEST, LAST

PREVIEW_FILE = "preview.png"


def run_checkpoint(run: str | os.PathLike) -> Path:
    """The checkpoint of a run folder (``best.pt``, else ``last.pt``), or a checkpoint
    file given directly."""
    run = Path(run)
    if run.is_file():
        return run
    for name in (BEST, LAST):
        if (run / name).is_file():
            return run / name
    raise CheckpointError(f"{run} holds no checkpoint ({BEST} or {LAST})")


def load_run_model(run: str | os.PathLike, device: torch.device | str = "cpu") -> StructureNetVAE:
    return load_model(run_checkpoint(run), device)


def sample_shapes(
    model: StructureNetVAE, count: int, seed: int = 0, prefix: str = "sample"
) -> list[Shape]:
    """``count`` shapes decoded from z ~ N(0, I) (drawn on the CPU, so the codes do not
    depend on the device)."""
    generator = torch.Generator().manual_seed(seed)
    z = torch.randn(count, model.config.latent, generator=generator)
    return model.decode(z, names=[f"{prefix}_{i:04d}" for i in range(count)])


def reconstruct(model: StructureNetVAE, shapes: Sequence[Shape]) -> list[Shape]:
    """Encode shapes (labels must be in the model's vocabulary) and decode their mean codes."""
    for shape in shapes:
        try:
            check_shape(shape, model.semantics, model.config.max_children)
        except DatasetError as exc:
            raise DatasetError(f"cannot encode: {exc}") from None
    with torch.no_grad():
        mu, _ = model.encode(shapes)
    return model.decode(mu, names=[f"{s.name}_recon" for s in shapes])


def write_shapes(
    shapes: Sequence[Shape],
    out: str | os.PathLike,
    mesh_format: str = "obj",
    preview: bool = True,
) -> list[Path]:
    """Write ``<name>.json`` (StructureNet format), ``<name>.<mesh_format>`` (leaf boxes
    coloured by label) per shape and ``preview.png`` (a grid of all). Returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for shape in shapes:
        written.append(write_decoded_shape(out / f"{shape.name}.json", shape))
        written += export_shape(shape, out / f"{shape.name}.{mesh_format.lstrip('.')}")
    if preview and shapes:
        written.append(render_preview(list(shapes), out / PREVIEW_FILE))
    return written
