"""Latent-space interpolation between two shapes (StructureNet, section 6.3).

Full interpolation: encode A and B (mean of z), decode ``(1 - t) z_A + t z_B`` for
``steps`` values of t evenly spaced in [0, 1]; the first and last steps are the
reconstructions of A and B.

Partial interpolation (``part``): only the feature of one part subtree changes. A and B
are encoded bottom-up as usual, recording the feature of the subtree rooted at the part
with the given label in each; then A is encoded again with that subtree's feature
replaced by ``(1 - t) f_A + t f_B``, so the rest of A is re-encoded around it, and the
resulting code is decoded. The first step is A's reconstruction.

The encoder pass with a replaced feature (:func:`encode_with_feature`) is a small
adapter over :class:`~partgraph_model.network.model.StructureNetVAE`'s batch encoder, here
because the model exposes only whole-shape encoding; a test keeps it equal to
:meth:`StructureNetVAE.encode` when nothing is replaced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from partgraph.errors import PartgraphError
from partgraph.export import export_shape, render_preview
from partgraph.hierarchy import Part, Shape
from partgraph_model.data import collate
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.parts.registry import geometry_of


class InterpolationError(PartgraphError, ValueError):
    """Interpolation cannot run; the message names the shape, the part and the reason."""


def find_part(shape: Shape, label: str) -> Part:
    """The first part in preorder whose full label or local label is ``label``."""
    for part in shape.parts():
        if label in (part.full_label, part.label):
            return part
    labels = sorted({p.full_label for p in shape.parts()})
    raise InterpolationError(
        f"shape {shape.name}: no part labelled {label!r}; its labels are {labels}"
    )


@torch.no_grad()
def encode_with_feature(
    model: StructureNetVAE,
    shape: Shape,
    node: int | None = None,
    feature: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Encode one shape, optionally replacing the subtree feature of part ``node`` (its
    preorder id) by ``feature`` (F,). Returns (mu (Z,), logvar (Z,), the feature the
    node had before replacement (F,), or None without ``node``)."""
    batch = collate(model.shape_arrays([shape])).to(model.device)
    seen: Tensor | None = None

    def swap(feats: Tensor, nodes: Tensor) -> Tensor:
        nonlocal seen
        if node is None:
            return feats
        hit = torch.nonzero(nodes == node).flatten()
        if hit.numel() == 0:
            return feats
        seen = feats[hit[0]].clone()
        if feature is None:
            return feats
        return feats.index_copy(0, hit[:1], feature.to(feats)[None])

    mu, logvar = model.encode_batch(batch, feature_hook=swap)
    return mu[0], logvar[0], seen


def steps_between(steps: int) -> np.ndarray:
    """``steps`` interpolation weights t in [0, 1], endpoints included."""
    if steps < 2:
        raise InterpolationError(f"need at least 2 steps (the two endpoints), got {steps}")
    return np.linspace(0.0, 1.0, steps)


@torch.no_grad()
def interpolate_codes(
    model: StructureNetVAE, a: Shape, b: Shape, steps: int = 8, part: str | None = None
) -> Tensor:
    """Codes (steps, Z) along the interpolation from A to B (module docstring)."""
    ts = torch.as_tensor(steps_between(steps), dtype=torch.float32, device=model.device)
    if part is None:
        mu, _ = model.encode([a, b])
        return (1 - ts)[:, None] * mu[0] + ts[:, None] * mu[1]
    node_a, node_b = find_part(a, part), find_part(b, part)
    _, _, feat_a = encode_with_feature(model, a, node_a.id)
    _, _, feat_b = encode_with_feature(model, b, node_b.id)
    codes = []
    for t in ts:
        mixed = (1 - t) * feat_a + t * feat_b
        codes.append(encode_with_feature(model, a, node_a.id, mixed)[0])
    return torch.stack(codes)


@dataclass(frozen=True)
class Interpolation:
    """The decoded steps and where they were written."""

    shapes: list[Shape]
    weights: np.ndarray
    files: list[Path]


def interpolate(
    model: StructureNetVAE,
    a: Shape,
    b: Shape,
    out: str | os.PathLike,
    steps: int = 8,
    part: str | None = None,
    mesh_format: str = "obj",
) -> Interpolation:
    """Decode the interpolation and write ``step_XX.json`` (StructureNet format), the box
    mesh ``step_XX.<mesh_format>`` of every step and one PNG strip ``interpolation.png``."""
    model.eval()
    codes = interpolate_codes(model, a, b, steps, part)
    weights = steps_between(steps)
    names = [f"step_{k:02d}" for k in range(steps)]
    shapes = model.decode(codes, names)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    geometry = geometry_of(model)
    for shape in shapes:
        files.append(geometry.write_shape(out / f"{shape.anno_id}.json", shape))
        if any(p.box is not None for p in shape.leaves()):
            files.extend(export_shape(shape, out / f"{shape.anno_id}.{mesh_format}"))
    what = f"{part} of " if part else ""
    titles = [f"t={t:.2f}" for t in weights]
    titles[0] = f"{what}{a.name} (t=0)"
    titles[-1] = f"{what}{b.name} (t=1)" if part is None else f"{b.name}'s {part} (t=1)"
    files.append(
        render_preview(shapes, out / "interpolation.png", titles=titles, columns=len(shapes))
    )
    return Interpolation(shapes, weights, files)
