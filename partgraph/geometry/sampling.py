"""Area-uniform surface samples of parts (StructureNet's per-node point clouds).

Every sample is drawn from the *cleaned* surface
(:func:`partgraph.geometry.mesh.clean_mesh`): welded vertices, no degenerate and
no duplicate triangles, so a double-sided triangle (stored twice with opposite
winding, as PartNet does) is sampled once, not at double density.

Reproducibility: the same mesh and seed give the same bytes. For a whole shape
each node's generator is seeded from ``(seed, node id)``
(``numpy.random.default_rng([seed, id])``), so a node's samples do not depend on
which other nodes are sampled or in which order.

Points are float64, in shape units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry.mesh import clean_mesh
from partgraph.geometry.rotation import cross
from partgraph.hierarchy import PartMesh, Shape


class ZeroAreaError(PartgraphError, ValueError):
    """A mesh to sample has no surface (no triangles, or all of zero area)."""


def sample_surface(
    mesh: PartMesh,
    count: int = 1000,
    seed: int | np.random.Generator = 0,
    with_normals: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """``count`` points (count, 3) uniformly distributed by area on the cleaned
    surface of ``mesh``; with ``with_normals`` also their unit triangle normals
    (count, 3), oriented by the kept triangle's winding.

    ``seed`` is an int or a ``numpy.random.Generator`` (which is advanced).
    Raises :class:`ZeroAreaError` (a ValueError) when the mesh has no area and
    ValueError for a negative ``count``.
    """
    if count < 0:
        raise ValueError(f"sample count must be >= 0, got {count}")
    cleaned = clean_mesh(mesh)
    areas = cleaned.face_areas
    total = float(areas.sum())
    if not total > 0.0:
        raise ZeroAreaError(
            f"cannot sample a surface of zero area ({len(mesh.faces)} faces,"
            f" {len(cleaned.faces)} non-degenerate)"
        )
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    # Inverse CDF over the cumulative areas: exactly `count` draws, area-weighted.
    # clean_mesh keeps only triangles of positive area, so the CDF is strictly
    # increasing and every draw lands on a triangle with area.
    cdf = np.cumsum(areas)
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(areas) - 1)
    # Uniform point in a triangle: fold the unit square onto the lower triangle.
    u, v = rng.random((count, 2)).T
    outside = u + v > 1.0
    u, v = np.where(outside, 1.0 - u, u)[:, None], np.where(outside, 1.0 - v, v)[:, None]
    # `take` gathers rows several times faster than fancy indexing (same values).
    corners = cleaned.faces.take(face, axis=0)  # (count, 3)
    a, b, c = (cleaned.vertices.take(corners[:, k], axis=0) for k in range(3))
    ab, ac = b - a, c - a
    points = a + u * ab + v * ac
    if not with_normals:
        return points
    normals = cross(ab, ac)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals


def sample_shape(
    shape: Shape, count: int = 1000, seed: int = 0, meshes: Sequence[PartMesh] | None = None
) -> np.ndarray:
    """(N_nodes, count, 3) samples of every node in preorder id order; a node's
    samples come from the union of its subtree's meshes (an internal node covers
    its descendants' surfaces and any geometry of its own).

    Node ``i`` uses ``numpy.random.default_rng([seed, i])``; ``meshes`` optionally
    gives each node's (cleaned) subtree mesh by part id
    (:func:`~partgraph.geometry.mesh.clean_subtree_meshes`). Raises ValueError
    naming the shape and part when a node has no surface.
    """
    if seed < 0:
        raise ValueError(f"shape {shape.name}: seed must be >= 0, got {seed}")
    parts = shape.parts()
    out = np.empty((len(parts), count, 3))
    for part in parts:
        try:
            mesh = meshes[part.id] if meshes is not None else part.subtree_mesh()
            out[part.id] = sample_surface(mesh, count, np.random.default_rng([seed, part.id]))
        except ZeroAreaError as error:
            raise ZeroAreaError(
                f"shape {shape.name}, part {part.id} ({part.full_label}): {error}"
            ) from error
    return out
