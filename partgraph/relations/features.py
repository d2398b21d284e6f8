"""Per-part geometry the relation tests share, computed once a part.

A :class:`PartGeometry` holds a part's cleaned mesh and everything the symmetry
and adjacency tests ask of it again and again: the area-weighted centroid, the
bounding sphere (the project's part radius), candidate frames (the fitted box and
the exact area-weighted principal axes), surface samples with normals and a
KD-tree over them, and lazily built exact queries (Open3D closest points for
point-to-surface distances, an FCL hierarchy for surface-to-surface distances).

Everything here depends only on the surface, not on vertex order or
tessellation, except the samples, which are drawn with a fixed seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from partgraph.geometry.distance import _bvh_object, bounding_sphere
from partgraph.geometry.mesh import clean_mesh, triangle_areas
from partgraph.hierarchy import Box, PartMesh


def surface_moments(mesh: PartMesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact area-weighted moments of a triangle surface.

    Returns the area, the centroid (3,) and the covariance (3, 3) of a point drawn
    uniformly on the surface (closed-form per triangle, so no sampling noise).
    """
    tri = mesh.vertices[mesh.faces]
    areas = triangle_areas(mesh.vertices, mesh.faces)
    total = float(areas.sum())
    if total <= 0:
        raise ValueError("surface_moments: the mesh has zero area")
    corner_sum = tri.sum(axis=1)
    centroid = (areas[:, None] * corner_sum).sum(axis=0) / (3.0 * total)
    # E[x x^T] on a triangle = (sum_i v_i v_i^T + s s^T) / 12 with s the corner sum.
    outer = np.einsum("fki,fkj->fij", tri, tri) + np.einsum("fi,fj->fij", corner_sum, corner_sum)
    second = np.einsum("f,fij->ij", areas, outer) / (12.0 * total)
    return total, centroid, second - np.outer(centroid, centroid)


def principal_frame(covariance: np.ndarray) -> np.ndarray:
    """Right-handed rotation (3, 3) whose columns are the principal axes, largest
    variance first; each axis signed so its largest component is positive."""
    values, vectors = np.linalg.eigh(covariance)
    frame = vectors[:, np.argsort(values)[::-1]]
    for i in range(2):
        col = frame[:, i]
        if col[np.argmax(np.abs(col))] < 0:
            frame[:, i] = -col
    frame[:, 2] = np.cross(frame[:, 0], frame[:, 1])
    return frame


@dataclass(eq=False)
class PartGeometry:
    """Cached geometry of one part (see the module docstring). Lengths in shape units.

    ``spreads`` (3,) are the standard deviations of the surface along its principal
    axes, largest first: like ``area`` and ``radius`` they are unchanged by any
    rigid motion or mirror, so two parts whose values differ cannot be symmetric.
    ``frames`` holds (rotation (3, 3), extents (3,)) pairs: the extents are the
    ranges of the vertices along the frame's axes, used to pair up axes of two
    parts before trying the frame-to-frame transforms.
    """

    mesh: PartMesh
    area: float
    centroid: np.ndarray
    spreads: np.ndarray
    sphere_center: np.ndarray
    radius: float
    frames: list[tuple[np.ndarray, np.ndarray]]
    samples: np.ndarray
    normals: np.ndarray
    tree: cKDTree
    _scene: object | None = field(default=None, repr=False)
    _bvh: object | None = field(default=None, repr=False)
    _origin: np.ndarray | None = field(default=None, repr=False)

    # -- exact queries ---------------------------------------------------

    def _raycasting_scene(self):
        if self._scene is None:
            import open3d as o3d  # heavy; only needed once a part gets an exact query

            # Centre the float32 scene on the part so precision does not depend on
            # where the shape sits in space.
            self._origin = self.mesh.vertices.mean(axis=0)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(
                o3d.core.Tensor((self.mesh.vertices - self._origin).astype(np.float32)),
                o3d.core.Tensor(self.mesh.faces.astype(np.uint32)),
            )
            self._scene = scene
        return self._scene

    def surface_distance_to(self, points: np.ndarray) -> np.ndarray:
        """(M,) distance of points (M, 3) to this part's surface (closest points found
        by Open3D in float32 coordinates centred on the part: about 1e-7 of the part
        size)."""
        import open3d as o3d

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0)
        scene = self._raycasting_scene()
        query = o3d.core.Tensor((pts - self._origin).astype(np.float32))
        # One thread: the batches are small and the machine is shared.
        found = scene.compute_closest_points(query, nthreads=1)["points"].numpy()
        return np.linalg.norm(pts - self._origin - found.astype(np.float64), axis=1)

    def bvh(self):
        """FCL collision object of the cleaned mesh, built once."""
        if self._bvh is None:
            self._bvh = _bvh_object(self.mesh)
        return self._bvh


def prepare_part(
    mesh: PartMesh, samples: int = 256, seed: int = 0, box: Box | None = None
) -> PartGeometry | None:
    """Cleaned mesh and cached geometry of one part, or None for a part without area.

    ``box`` is the part's fitted box when the caller already has it (the dataset
    pipeline does); otherwise it is fitted here. ``samples`` surface samples with
    normals are drawn with ``seed``.
    """
    from partgraph.geometry.obb import fit_obb
    from partgraph.geometry.sampling import sample_surface

    cleaned = clean_mesh(mesh)
    if cleaned.is_empty or not np.all(np.isfinite(cleaned.vertices)):
        return None
    area, centroid, covariance = surface_moments(cleaned)
    if area <= 0:
        return None
    sphere_center, radius = bounding_sphere(cleaned.vertices)
    frames = []
    for rotation in (principal_frame(covariance), (box or fit_obb(cleaned.vertices)).rotation):
        proj = cleaned.vertices @ rotation
        frames.append((np.asarray(rotation), np.ptp(proj, axis=0)))
    points, normals = sample_surface(cleaned, count=samples, seed=seed, with_normals=True)
    points = np.asarray(points, dtype=np.float64)
    return PartGeometry(
        mesh=cleaned,
        area=area,
        centroid=centroid,
        spreads=np.sqrt(np.clip(np.sort(np.linalg.eigvalsh(covariance))[::-1], 0.0, None)),
        sphere_center=np.asarray(sphere_center, dtype=np.float64),
        radius=float(radius),
        frames=frames,
        samples=points,
        normals=np.asarray(normals, dtype=np.float64),
        tree=cKDTree(points),
    )
