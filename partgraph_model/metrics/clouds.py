"""Metrics of point-cloud models (``partgraph eval`` on a ``--geometry pc`` run).

The box metrics (:mod:`partgraph_model.metrics`) apply unchanged to everything that is
structure (matching, E_H, E_R) and to the structure consistency of the boxes of the
decoded clouds (E_rc, E_gc, on
:func:`~partgraph_model.parts.cloud_model.cloud_boxes`). What changes is the geometry:

* ``E_P``: mean over matched node pairs (every level, root included) of the non-squared
  chamfer between the two nodes' clouds, ``(mean_a min_b |a - b| + mean_b min_a |a - b|)
  / 2`` (the metrics' convention), instead of between box samples;
* generation metrics compare samples of the leaf clouds: a sample picks a leaf with
  probability proportional to the surface area of the leaf's box (each cloud is uniform
  on its own part, so this makes the union about uniform on the shape), then one of that
  leaf's points.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from partgraph.hierarchy import Shape
from partgraph_model.metrics.reconstruction import (
    ReconstructionErrors,
    reconstruction_errors,
    top_down_matching,
)
from partgraph_model.ops.nearest import chamfer
from partgraph_model.parts.cloud_data import PointCloudDataError

PROTOCOL = (
    "point clouds: E_P = mean non-squared chamfer between matched nodes' clouds;"
    " generation metrics on leaf-cloud samples (leaf picked by its box's area)"
)


def _cloud(shape: Shape, part) -> np.ndarray:
    if part.points is None:
        raise PointCloudDataError(
            f"shape {shape.name}, part {part.id} ({part.full_label}): no points"
        )
    return np.asarray(part.points, dtype=np.float64)


def euclidean_chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Non-squared chamfer of cloud pairs (..., P, 3), (..., Q, 3) -> (...,) float64."""
    ta, tb = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    return chamfer(ta, tb, squared=False, reduction="mean").numpy()


def cloud_geometry_error(inp: Shape, rec: Shape, matching: dict[int, int]) -> float:
    """E_P on clouds: mean non-squared chamfer over the matched node pairs."""
    in_parts, rec_parts = inp.parts(), rec.parts()
    pairs = list(matching.items())
    a = [_cloud(inp, in_parts[i]) for i, _ in pairs]
    b = [_cloud(rec, rec_parts[j]) for _, j in pairs]
    if len({x.shape for x in a}) > 1 or len({x.shape for x in b}) > 1:
        return float(
            np.mean([euclidean_chamfer(x[None], y[None])[0] for x, y in zip(a, b, strict=True)])
        )
    return float(euclidean_chamfer(np.stack(a), np.stack(b)).mean())


def cloud_reconstruction_errors(inp: Shape, rec: Shape, matcher=None) -> ReconstructionErrors:
    """The box metrics' :class:`ReconstructionErrors` with E_P measured on the clouds."""
    errors = reconstruction_errors(inp, rec, matcher)
    matching = top_down_matching(inp, rec, matcher)
    return dataclasses.replace(errors, e_p=cloud_geometry_error(inp, rec, matching))


def sample_leaf_clouds(shape: Shape, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points (count, 3) from the union of the leaf clouds (module docstring)."""
    leaves = shape.leaves()
    clouds = [_cloud(shape, leaf) for leaf in leaves]
    area = np.array([
        0.0 if leaf.box is None else 2 * (leaf.box.size[0] * leaf.box.size[1]
                                          + leaf.box.size[1] * leaf.box.size[2]
                                          + leaf.box.size[0] * leaf.box.size[2])
        for leaf in leaves
    ])  # fmt: skip
    if not np.isfinite(area).all() or area.sum() <= 0:
        area = np.ones(len(leaves))  # collapsed parts: equal shares, scored as they are
    rng = np.random.default_rng(seed)
    which = rng.choice(len(leaves), size=count, p=area / area.sum())
    out = np.empty((count, 3))
    for k, cloud in enumerate(clouds):
        hit = np.flatnonzero(which == k)
        out[hit] = cloud[rng.integers(0, len(cloud), size=len(hit))]
    return out


def sample_leaf_cloud_shapes(
    shapes: list[Shape], count: int = 2048, seed: int = 0, allow_degenerate: bool = False
) -> np.ndarray:
    """(N, count, 3) float32 leaf-cloud samples of many shapes (the signature of
    :func:`partgraph_model.metrics.sampling.sample_box_surfaces`)."""
    return np.stack([sample_leaf_clouds(s, count, seed) for s in shapes]).astype(np.float32)
