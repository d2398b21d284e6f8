"""The point clouds of shape abstraction: what the point encoder sees, and how points are
assigned to boxes.

* :func:`shape_cloud` is a dataset shape's surface cloud with each point's leaf: the
  leaves' rows of the dataset npz (``<root>/<cat>_geo/<id>.npz``) when there is one,
  else points sampled on the leaf boxes' surfaces (area-weighted).
* :func:`sample_input` draws an encoder input from such a cloud: a random subset
  (with replacement when the cloud has fewer points), optionally a partial view (the
  half facing away from a viewpoint removed) and Gaussian noise.
* :func:`normalize_cloud` is the dataset's normalisation applied to a raw cloud.
* :func:`box_surface_distances` and :func:`nearest_leaf` assign points to leaf boxes.

Units are the dataset's (shapes inside the unit sphere). Randomness comes only from
the torch generator (or numpy seed) passed in, so the same seed gives the same clouds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from partgraph.errors import PartgraphError
from partgraph.hierarchy import Box, Shape
from partgraph.io.structurenet import geo_dir
from partgraph_model.metrics.sampling import box_faces, sample_boxes
from partgraph_model.parts.cloud_data import read_part_clouds

MIN_VISIBLE = 32
"""A partial view keeps at least this many points (the nearest to the viewer) so a
thin shape seen edge-on still gives the encoder something."""


class CloudError(PartgraphError, ValueError):
    """A point cloud cannot be abstracted; the message names the file or shape and why."""


@dataclass(frozen=True)
class ShapeCloud:
    """A shape's surface points (M, 3) float32 and the node id of each point's leaf (M,)."""

    points: np.ndarray
    leaf: np.ndarray


def shape_cloud(
    shape: Shape, root: str | os.PathLike, pool: int = 10_000, seed: int = 0
) -> ShapeCloud:
    """The surface cloud of a dataset shape: every leaf's npz cloud, or (no npz) ``pool``
    points on the leaf boxes' surfaces, drawn with ``seed``."""
    npz = geo_dir(root, shape.category) / f"{shape.name}.npz"
    leaves = shape.leaves()
    if npz.is_file():
        clouds = read_part_clouds(npz, shape)
        ids = np.array([leaf.id for leaf in leaves])
        points = clouds[ids].reshape(-1, 3)
        leaf = np.repeat(ids, clouds.shape[1])
        return ShapeCloud(np.ascontiguousarray(points, dtype=np.float32), leaf)
    return box_cloud(shape, pool, seed)


def box_cloud(shape: Shape, count: int, seed: int = 0) -> ShapeCloud:
    """``count`` points uniform on the union of the leaf boxes' surfaces (each leaf gets
    a multinomial share by area), labelled by leaf."""
    leaves = shape.leaves()
    areas = np.array([box_faces(leaf.box)[3].sum() for leaf in leaves])
    if not np.isfinite(areas).all() or areas.sum() <= 0:
        areas = np.ones(len(leaves))
    rng = np.random.default_rng(seed)
    counts = rng.multinomial(count, areas / areas.sum())
    points, labels = [], []
    for k, (leaf, n) in enumerate(zip(leaves, counts, strict=True)):
        if n:
            points.append(sample_boxes([leaf.box], int(n), seed * 1009 + k, shape.name, True))
            labels.append(np.full(n, leaf.id))
    return ShapeCloud(np.concatenate(points).astype(np.float32), np.concatenate(labels))


def subset_indices(size: int, count: int, generator: torch.Generator) -> Tensor:
    """``count`` indices into ``size`` points: distinct when ``size >= count``, else drawn
    with replacement."""
    if size >= count:
        return torch.randperm(size, generator=generator)[:count]
    return torch.randint(size, (count,), generator=generator)


def random_view(generator: torch.Generator) -> Tensor:
    """A viewing direction (3,), uniform on the unit sphere."""
    v = torch.randn(3, generator=generator, dtype=torch.float64)
    return (v / v.norm().clamp_min(1e-12)).float()


def visible_indices(points: Tensor, view: Tensor) -> Tensor:
    """Indices of the points of ``points`` (M, 3) on the half of the cloud facing a viewer
    in direction ``view`` (3,): those with ``(p - mean) . view >= 0``; at least
    :data:`MIN_VISIBLE` (the most forward ones) when the half holds fewer."""
    depth = (points - points.mean(0)) @ view
    keep = torch.nonzero(depth >= 0).flatten()
    if len(keep) < min(MIN_VISIBLE, len(points)):
        keep = depth.topk(min(MIN_VISIBLE, len(points))).indices.sort().values
    return keep


def sample_input(
    points: Tensor,
    count: int,
    generator: torch.Generator,
    noise: float = 0.0,
    partial: bool = False,
) -> tuple[Tensor, Tensor]:
    """An encoder input (count, 3) from a surface cloud ``points`` (M, 3) and the index
    into ``points`` of each input point (count,). ``partial``: a viewpoint is drawn and
    the hidden half removed first (:func:`visible_indices`); ``noise``: the standard
    deviation of Gaussian noise added to every coordinate (shape units)."""
    candidates = torch.arange(len(points))
    if partial:
        candidates = visible_indices(points, random_view(generator))
    index = candidates[subset_indices(len(candidates), count, generator)]
    out = points[index]
    if noise > 0:
        out = out + noise * torch.randn(out.shape, generator=generator, dtype=out.dtype)
    return out, index


def normalize_cloud(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The dataset's normalisation of a raw cloud (N, 3): centre on the mean point (for
    uniform surface samples: the area-weighted centroid PartNet centres on), then scale
    so the farthest point is at radius 1. Returns the normalised cloud, the centre (3,)
    and the scale: ``normalised = (points - centre) * scale``."""
    centre = points.mean(axis=0)
    radius = float(np.linalg.norm(points - centre, axis=1).max())
    if not np.isfinite(radius) or radius <= 1e-12:
        raise CloudError("the points all coincide: the cloud has no extent to normalise")
    return ((points - centre) / radius).astype(np.float32), centre, 1.0 / radius


def box_surface_distances(points: Tensor, boxes: list[Box]) -> Tensor:
    """Distances (N, L) from points (N, 3) to the surfaces of ``boxes``: outside a box the
    distance to the solid, inside it the distance to the nearest face."""
    dtype = torch.float64
    centres = torch.as_tensor(np.stack([b.center for b in boxes]), dtype=dtype)
    rotations = torch.as_tensor(np.stack([b.rotation for b in boxes]), dtype=dtype)
    half = torch.as_tensor(np.stack([b.size for b in boxes]), dtype=dtype) / 2
    rel = points.to(dtype)[:, None, :] - centres[None]  # (N, L, 3)
    local = torch.einsum("nlk,lkj->nlj", rel, rotations).abs()  # box-frame |coordinates|
    excess = local - half[None]
    outside = excess.clamp_min(0).norm(dim=-1)
    inside = (-excess).amin(dim=-1).clamp_min(0)
    return torch.where(excess.amax(dim=-1) > 0, outside, inside)


def nearest_leaf(points: np.ndarray | Tensor, shape: Shape) -> np.ndarray:
    """Node id (N,) of the leaf whose box surface is nearest each point (N, 3); ties go
    to the leaf first in preorder."""
    leaves = shape.leaves()
    distances = box_surface_distances(torch.as_tensor(np.asarray(points)), [p.box for p in leaves])
    ids = np.array([leaf.id for leaf in leaves])
    return ids[distances.argmin(dim=1).numpy()]
