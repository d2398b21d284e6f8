"""Point samples of a shape's leaf boxes, the geometry the generation metrics compare.

Points are uniform over the union of the leaf boxes' surfaces: each of the 6 faces of
every leaf box is one patch, a point picks a patch with probability proportional to its
area, then a uniform position on it. Sampling is deterministic: a shape's samples
depend only on its boxes, ``count`` and ``seed`` (numpy's PCG64 generator).
"""

from __future__ import annotations

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import Box, Shape


class SamplingError(PartgraphError, ValueError):
    """A shape has no box surface to sample; the message names the shape."""


def box_faces(box: Box) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 6 faces of a box as parallelograms ``origin + u * edge_u + v * edge_v``,
    (u, v) in [0, 1]^2: origins (6, 3), edge_u (6, 3), edge_v (6, 3), areas (6,)."""
    half = box.size / 2.0
    axes = box.rotation * box.size  # columns: full-length box edges along x, y, z
    origins, edge_u, edge_v, areas = [], [], [], []
    for normal in range(3):
        u_axis, v_axis = [a for a in range(3) if a != normal]
        for sign in (-1.0, 1.0):
            offset = sign * half[normal] * box.rotation[:, normal]
            corner = (
                -half[u_axis] * box.rotation[:, u_axis] - half[v_axis] * box.rotation[:, v_axis]
            )
            origins.append(box.center + offset + corner)
            edge_u.append(axes[:, u_axis])
            edge_v.append(axes[:, v_axis])
            areas.append(box.size[u_axis] * box.size[v_axis])
    return np.array(origins), np.array(edge_u), np.array(edge_v), np.abs(np.array(areas))


def sample_boxes(
    boxes: list[Box],
    count: int,
    seed: int = 0,
    name: str = "<shape>",
    allow_degenerate: bool = False,
) -> np.ndarray:
    """``count`` points (count, 3) float64 uniformly on the union of the boxes' surfaces.

    Boxes without any surface area (every size ~0 in two axes: segments or points) are a
    :class:`SamplingError`, unless ``allow_degenerate``: then every face gets the same
    weight, so a decoded shape made of collapsed boxes still gets points where its boxes
    are (and scores badly, as it should)."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    faces = [box_faces(b) for b in boxes]
    if not faces:
        raise SamplingError(f"shape {name}: no leaf box to sample")
    origins, edge_u, edge_v, areas = (np.concatenate(parts) for parts in zip(*faces, strict=True))
    total = areas.sum()
    if not np.isfinite(total):
        raise SamplingError(f"shape {name}: the leaf boxes have non-finite surface area")
    if total <= 0:
        if not allow_degenerate:
            raise SamplingError(f"shape {name}: the leaf boxes have no surface area")
        areas, total = np.ones_like(areas), float(len(areas))
    rng = np.random.default_rng(seed)
    face = rng.choice(len(areas), size=count, p=areas / total)
    uv = rng.random((count, 2))
    return origins[face] + uv[:, :1] * edge_u[face] + uv[:, 1:] * edge_v[face]


def sample_box_surface(
    shape: Shape, count: int = 2048, seed: int = 0, allow_degenerate: bool = False
) -> np.ndarray:
    """``count`` points (count, 3) on the surfaces of the shape's leaf boxes; a leaf
    without a box is an error (generated and dataset shapes all carry boxes);
    ``allow_degenerate`` as in :func:`sample_boxes`."""
    boxes = []
    for leaf in shape.leaves():
        if leaf.box is None:
            raise SamplingError(f"shape {shape.name}, part {leaf.id} ({leaf.full_label}): no box")
        boxes.append(leaf.box)
    return sample_boxes(boxes, count, seed, shape.name, allow_degenerate)


def sample_box_surfaces(
    shapes: list[Shape], count: int = 2048, seed: int = 0, allow_degenerate: bool = False
) -> np.ndarray:
    """(N, count, 3) float32 samples of many shapes, each with the same ``seed``."""
    return np.stack([sample_box_surface(s, count, seed, allow_degenerate) for s in shapes]).astype(
        np.float32
    )
