"""Decoding with a trained model: sampling, reconstruction, and writing decoded shapes.

:func:`generate_shapes` draws z ~ N(0, I) from a CPU generator seeded by ``seed`` (same
seed, same shapes on any device, same bytes on disk); :func:`reconstruct_shapes` encodes
shapes and decodes their mean codes; :func:`write_shapes` writes each decoded shape's
hierarchy file (as its part geometry writes it), a box mesh coloured by label (via
:mod:`partgraph.export`) and one PNG grid. ``partgraph sample``, ``reconstruct`` and
``eval`` all decode through here.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from partgraph.export import export_shape, render_preview
from partgraph.hierarchy import Shape
from partgraph_model.data import DatasetError, check_shape
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.parts.base import PartGeometry

PREVIEW_FILE = "preview.png"

ProgressCallback = Callable[[str, int, int], None]
"""progress(stage, done increment, stage total): drives a progress bar."""


def _batches(count: int, batch_size: int | None) -> list[slice]:
    step = max(1, batch_size or count)
    return [slice(start, min(count, start + step)) for start in range(0, count, step)]


@torch.no_grad()
def generate_shapes(
    model: StructureNetVAE,
    count: int,
    seed: int = 0,
    names: Sequence[str] | None = None,
    batch_size: int | None = None,
    progress: ProgressCallback | None = None,
) -> list[Shape]:
    """``count`` shapes decoded from z ~ N(0, I) (drawn on the CPU, so the codes do not
    depend on the device), named ``names`` (default ``sample_0000``...), decoded
    ``batch_size`` at a time (default: all at once)."""
    model.eval()
    names = list(names) if names is not None else [f"sample_{i:04d}" for i in range(count)]
    generator = torch.Generator().manual_seed(seed)
    z = torch.randn(count, model.config.latent, generator=generator)
    out: list[Shape] = []
    for part in _batches(count, batch_size):
        out.extend(model.decode(z[part], names[part]))
        if progress is not None:
            progress("generate", part.stop - part.start, count)
    return out


@torch.no_grad()
def reconstruct_shapes(
    model: StructureNetVAE,
    shapes: Sequence[Shape],
    name_suffix: str = "",
    batch_size: int | None = None,
    progress: ProgressCallback | None = None,
) -> list[Shape]:
    """Encode shapes (labels must be in the model's vocabulary; DatasetError otherwise)
    and decode their mean codes, ``batch_size`` at a time (default: all at once); each
    reconstruction is named after its shape plus ``name_suffix``."""
    model.eval()
    for shape in shapes:
        try:
            check_shape(shape, model.semantics, model.config.max_children)
        except DatasetError as exc:
            raise DatasetError(f"cannot encode: {exc}") from None
    out: list[Shape] = []
    for part in _batches(len(shapes), batch_size):
        chunk = list(shapes[part])
        mu, _ = model.encode(chunk)
        out.extend(model.decode(mu, [f"{s.name}{name_suffix}" for s in chunk]))
        if progress is not None:
            progress("reconstruct", len(chunk), len(shapes))
    return out


def write_shapes(
    geometry: PartGeometry,
    shapes: Sequence[Shape],
    out: str | os.PathLike,
    mesh_format: str = "obj",
    preview: bool = True,
) -> list[Path]:
    """Write ``<name>.json`` (StructureNet format, as the shapes' part ``geometry``
    writes it: ``geometry_of(model)`` for a model's), ``<name>.<mesh_format>`` (leaf
    boxes coloured by label) per shape and ``preview.png`` (a grid of all). Returns the
    paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for shape in shapes:
        written.append(geometry.write_shape(out / f"{shape.name}.json", shape))
        written += export_shape(shape, out / f"{shape.name}.{mesh_format.lstrip('.')}")
    if preview and shapes:
        written.append(render_preview(list(shapes), out / PREVIEW_FILE))
    return written
