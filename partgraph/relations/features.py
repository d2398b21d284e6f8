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

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from partgraph.geometry import vec3
from partgraph.geometry.arrays import column_means, extents, row_norms
from partgraph.geometry.congruence import CopyIndex, moved_copy_mismatch
from partgraph.geometry.distance import (
    bounding_sphere,
    mesh_bvh,
    segments_cross_triangles,
)
from partgraph.geometry.hull import HullMeasures, directional_widths, hull_measures
from partgraph.geometry.mesh import (
    clean_mesh,
    remove_unreferenced_vertices,
    unique_rows,
)
from partgraph.geometry.obb import fit_obb
from partgraph.geometry.rotation import principal_frame
from partgraph.geometry.sampling import sample_surface
from partgraph.hierarchy import Box, PartMesh

_CROSSING_TRIES = 64  # hits tested in float64 per crossed_by call
_DIRECT_NEAREST = 400_000  # point-sample pairs above which nearest samples use the KD-tree


def surface_moments(mesh: PartMesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact area-weighted moments of a triangle surface.

    Returns the area, the centroid (3,) and the covariance (3, 3) of a point drawn
    uniformly on the surface (closed-form per triangle, so no sampling noise).
    """
    # Each corner's coordinates (F, 3), gathered with `take` (far faster than fancy
    # indexing on large meshes; the same values).
    corners = [mesh.vertices.take(mesh.faces[:, k], axis=0) for k in range(3)]
    areas = mesh.face_areas
    total = float(areas.sum())
    if total <= 0:
        raise ValueError("surface_moments: the mesh has zero area")
    corner_sum = corners[0] + corners[1] + corners[2]
    centroid = areas @ corner_sum / (3.0 * total)
    # E[x x^T] on a triangle = (sum_i v_i v_i^T + s s^T) / 12 with s the corner sum;
    # the area-weighted sums over triangles as (3, F) @ (F, 3) products.
    second = (areas[:, None] * corner_sum).T @ corner_sum
    for corner in corners:
        second += (areas[:, None] * corner).T @ corner
    return total, centroid, second / (12.0 * total) - np.outer(centroid, centroid)


class PartGeometry:
    """Cached geometry of one part (see the module docstring). Lengths in shape units.

    Always computed: the cleaned ``mesh`` and the bounding sphere (``sphere_center``,
    ``radius``).

    Computed on first use (most parts never enter a symmetry test): ``area`` and the
    area-weighted ``centroid``, the ``hull`` measures (a sound symmetry pre-filter),
    ``frames``, (rotation (3, 3), extents (3,)) pairs for the principal axes and the
    fitted box, the extents being the ranges of the vertices along the frame's axes;
    ``samples`` (S, 3) with unit ``normals`` (S, 3) and their KD-``tree``; the exact
    point-to-surface and surface-to-surface query structures.
    """

    def __init__(
        self,
        mesh: PartMesh,
        samples: int = 256,
        seed: int = 0,
        box: Box | None = None,
        hull: np.ndarray | None = None,
        copy_of: tuple[PartGeometry, np.ndarray, np.ndarray] | None = None,
        copy_mismatch: float = 0.0,
    ) -> None:
        self.mesh = mesh
        self.copy_mismatch = copy_mismatch
        self._box = box
        self._sample_count = samples
        self._seed = seed
        self._scene = None
        self._bvh = None
        self._cropped_faces = 0  # triangles put into crop hierarchies so far
        self._cropped_scene_faces = 0  # and into crop raycasting scenes
        self._distances: dict[bytes, np.ndarray] = {}  # surface_distance_to, by points
        self._copy_floats = None
        self._origin = column_means(mesh.vertices)
        self._given_hull = hull
        self.motion_memo: dict = {}
        """Symmetry errors and scores of motions of this part onto itself (copies'
        motions pulled back onto their reference), by motion; fits and adjacency
        answers of pairs whose first part's reference this is, by relative position."""
        # The moments wait for a symmetry test (most parts never get one); a copy's
        # come from the motion it was made a copy by, even after a join moves it.
        self._moved_from = copy_of
        if copy_of is None:
            self.copy = (self, np.eye(3), np.zeros(3))
            # The sphere and the hull measures depend on the hull only; the sphere's
            # search is exact on all vertices too, and cheaper there than a new hull.
            center, radius = bounding_sphere(self._outline, hull_first=False)
        else:
            reference, matrix, offset = self.copy = copy_of
            # A moved copy: every measure of the surface is the reference's, moved.
            center, radius = matrix @ reference.sphere_center + offset, reference.radius
        self.sphere_center = np.asarray(center, dtype=np.float64)
        self.radius = float(radius)

    @cached_property
    def _moments(self) -> tuple[float, np.ndarray, np.ndarray]:
        """(area, centroid (3,), covariance (3, 3)): :func:`surface_moments`, or for a
        copy its reference's, moved."""
        if self._moved_from is None:
            return surface_moments(self.mesh)
        reference, matrix, offset = self._moved_from
        return (
            reference.area,
            matrix @ reference.centroid + offset,
            matrix @ reference._covariance @ matrix.T,
        )

    @property
    def area(self) -> float:
        """Surface area (shape units squared)."""
        return self._moments[0]

    @property
    def centroid(self) -> np.ndarray:
        """(3,) the area-weighted centroid of the surface."""
        return self._moments[1]

    @property
    def _covariance(self) -> np.ndarray:
        return self._moments[2]

    copy: tuple[PartGeometry, np.ndarray, np.ndarray]
    """(reference, P, t): this part's surface is the reference's moved by ``x -> P x + t``
    (:func:`prepare_siblings`); a part that is no copy is its own reference."""

    copy_mismatch: float
    """How far (shape units) this copy's vertices lie from the reference's moved: the
    errors it shares with its reference's other copies hold to twice that."""

    @property
    def is_copy(self) -> bool:
        return self.copy[0] is not self

    @property
    def copy_floats(self) -> tuple[vec3.Mat, vec3.Vec]:
        """``copy``'s P (rows) and t in plain floats, for the work done once a pair
        (cached until ``copy`` is replaced)."""
        cached = self._copy_floats
        if cached is None or cached[0] is not self.copy:
            _, matrix, offset = self.copy
            rows = tuple(map(tuple, matrix.tolist()))
            cached = self._copy_floats = (self.copy, rows, tuple(offset.tolist()))
        return cached[1], cached[2]

    @cached_property
    def hull(self) -> HullMeasures:
        """Volume, area and mean width of the convex hull (symmetry pre-filter)."""
        return self.copy[0].hull if self.is_copy else hull_measures(self._outline)

    @cached_property
    def reach(self) -> float:
        """The largest distance (shape units) of a point of the part from the origin,
        bounded by its bounding sphere: how far a turn moves it, per unit of turn."""
        return math.hypot(*self.sphere_center.tolist()) + self.radius

    @cached_property
    def widths(self) -> tuple[float, ...]:
        """The 13 :func:`~partgraph.geometry.hull.directional_widths` of the surface, as
        floats (translational-symmetry pre-filter, once a pair; a copy's own, as they
        depend on direction)."""
        return tuple(directional_widths(self._outline).tolist())

    @property
    def _outline(self) -> np.ndarray:
        """Points (H, 3) with the surface's convex hull: the hull vertices the caller
        gave, else all the mesh's vertices."""
        return self.mesh.vertices if self._given_hull is None else self._given_hull

    @cached_property
    def box(self) -> Box:
        """The part's minimum-volume box: the one given, or fitted on first use."""
        return self._box if self._box is not None else fit_obb(self.mesh.vertices)

    @cached_property
    def frames(self) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for rotation in (principal_frame(self._covariance), np.asarray(self.box.rotation)):
            out.append((rotation, extents(self.mesh.vertices @ rotation)))
        return out

    @cached_property
    def _sampled(self) -> tuple[np.ndarray, np.ndarray]:
        if self.is_copy:
            reference, matrix, offset = self.copy
            return reference.samples @ matrix.T + offset, reference.normals @ matrix.T
        points, normals = sample_surface(
            self.mesh, count=self._sample_count, seed=self._seed, with_normals=True
        )
        return np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64)

    @cached_property
    def dense_samples(self) -> np.ndarray:
        """(D, 3) points for errors near a threshold: 4 S more surface samples (another
        seed) plus up to 4 S of the mesh vertices, where a near-miss's largest
        misfit usually is (corners). Vertices are taken in sorted order, so the
        set does not depend on the vertex order. A copy's are its reference's, moved."""
        if self.is_copy:
            reference, matrix, offset = self.copy
            return reference.dense_samples @ matrix.T + offset
        count = 4 * self._sample_count
        points = sample_surface(self.mesh, count=count, seed=self._seed + 1)
        corners = unique_rows(self.mesh.vertices)[0]
        corners = corners[:: max(1, -(-len(corners) // count))]
        return np.concatenate([np.asarray(points, dtype=np.float64), corners])

    @property
    def samples(self) -> np.ndarray:
        return self._sampled[0]

    @property
    def normals(self) -> np.ndarray:
        return self._sampled[1]

    @cached_property
    def tree(self) -> cKDTree:
        return cKDTree(self.samples)

    @cached_property
    def _sample_norms(self) -> np.ndarray:
        return np.einsum("ij,ij->i", self.samples, self.samples)

    @cached_property
    def _scaled_sample_rows(self) -> np.ndarray:
        """(3, S) the samples times -2, as columns (the product in nearest_samples)."""
        return -2.0 * self.samples.T

    def nearest_samples(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (M,) and index (M,) of the sample nearest to each of points (M, 3).
        Up to ``_DIRECT_NEAREST`` point-sample pairs, one pass over all samples (a
        KD-tree query costs ~100 us a call here before its first point, more than a
        pass over a few hundred samples for a few hundred points); the distance is
        then measured to the sample found."""
        if len(points) * len(self.samples) > _DIRECT_NEAREST:
            return self.tree.query(points)
        squared = points @ self._scaled_sample_rows
        squared += self._sample_norms
        index = squared.argmin(axis=1)
        diff = points - self.samples.take(index, axis=0)
        return np.sqrt(np.einsum("ij,ij->i", diff, diff)), index

    # -- exact queries ---------------------------------------------------

    def _raycasting_scene(self):
        if self._scene is None:
            self._scene = self._scene_of(self.mesh.faces)
        return self._scene

    def _scene_of(self, faces: np.ndarray):
        """An Open3D raycasting scene of the triangles ``faces`` (K, 3) of this part."""
        import open3d as o3d  # heavy; only needed once a part gets an exact query

        # Centre the float32 scene on the part so precision does not depend on where
        # the shape sits in space (a crop's triangles get the same float32 corners).
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor((self.mesh.vertices - self._origin).astype(np.float32)),
            o3d.core.Tensor(faces.astype(np.uint32)),
        )
        return scene

    def _crossing_scene(self, near: np.ndarray | None) -> tuple[object, np.ndarray | None]:
        """(scene, rows): a raycasting scene for segments that can reach only the
        triangles ``near`` ((F,) bool), and ``rows``, the part's index of each scene
        triangle (None when the scene is the whole part's). As for :meth:`bvh_of`: a
        crop until the crops would add up to more triangles than the part has, then
        the whole part's scene, built once."""
        count = len(self.mesh.faces) if near is None else int(near.sum())
        if self._scene is not None or self._cropped_scene_faces + count >= len(self.mesh.faces):
            return self._raycasting_scene(), None
        self._cropped_scene_faces += count
        rows = np.flatnonzero(near)
        return self._scene_of(self.mesh.faces.take(rows, axis=0)), rows

    def surface_distance_to(self, points: np.ndarray) -> np.ndarray:
        """(M,) distance of points (M, 3) to this part's surface (closest points found
        by Open3D in float32 coordinates centred on the part: about 1e-7 of the part
        size)."""
        import open3d as o3d

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0)
        # A search measures some motions twice (its direct candidate, tried alone first).
        known = self.remembered_distances(pts)
        if known is not None:
            return known
        query = o3d.core.Tensor((pts - self._origin).astype(np.float32))
        # One thread: the batches are small and the machine is shared.
        found = self._raycasting_scene().compute_closest_points(query, nthreads=1)["points"]
        distances = row_norms(pts - self._origin - found.numpy().astype(np.float64))
        distances.setflags(write=False)
        self._distances[pts.tobytes()] = distances
        return distances

    def remembered_distances(self, points: np.ndarray) -> np.ndarray | None:
        """What :meth:`surface_distance_to` answered for exactly these points (M, 3)
        before, or None."""
        return self._distances.get(np.asarray(points, dtype=np.float64).tobytes())

    def bvh(self):
        """FCL collision object of the cleaned mesh, built once."""
        if self._bvh is None:
            self._bvh = mesh_bvh(self.mesh)
        return self._bvh

    def crossed_by(
        self, starts: np.ndarray, ends: np.ndarray, near: np.ndarray | None = None
    ) -> bool:
        """Whether some segment (``starts[k]`` to ``ends[k]``, (K, 3)) provably crosses
        this part's surface, so the surfaces holding the segments meet it (distance
        0). The raycasting scene finds each segment's first triangle (float32); the
        float64 test :func:`~partgraph.geometry.distance.segments_cross_triangles`
        decides, so a False is only "not proven" and a True is certain. ``near``
        ((F,) bool): the only triangles the segments can reach (those near the box
        that holds them), when known; the scene then holds those alone."""
        import open3d as o3d

        scene, rows = self._crossing_scene(near)
        rays = np.hstack([starts - self._origin, ends - starts]).astype(np.float32)
        hits = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        # The ray parameter runs from 0 to 1 along the segment. Hits near either end
        # are segments ending on the surface (touching), which the float64 test
        # cannot prove; a proof needs one crossing, so a few hits are enough.
        t_hit = hits["t_hit"].numpy()
        hit = np.flatnonzero((t_hit > 1e-4) & (t_hit < 1.0 - 1e-4))[:_CROSSING_TRIES]
        if len(hit) == 0:
            return False
        primitive = hits["primitive_ids"].numpy()[hit].astype(np.int64)
        faces = self.mesh.faces[primitive if rows is None else rows[primitive]]
        triangles = self.mesh.vertices[faces]
        return bool(segments_cross_triangles(starts[hit], ends[hit], triangles).any())

    def bvh_of(self, faces: np.ndarray):
        """FCL collision object of only the triangles ``faces`` ((F,) bool, some True)
        of this part. A hierarchy of a few triangles near a sibling costs far less than
        one of the whole part; once this part's crops would add up to more triangles
        than the part has (a part crossed by many siblings), the whole part's
        hierarchy is built, once, and used from then on. Either gives the same exact
        distance between those triangles and another part's."""
        count = int(faces.sum())
        if self._bvh is not None or self._cropped_faces + count >= len(faces):
            return self.bvh()
        self._cropped_faces += count
        return mesh_bvh(
            remove_unreferenced_vertices(PartMesh(self.mesh.vertices, self.mesh.faces[faces]))
        )


# ---------------------------------------------------------------------------
# Motions and relative positions of copies: keys of shared measurements


def motion_key(
    reference: PartGeometry, matrix: np.ndarray, translation: np.ndarray, step: float = 1e-9
) -> tuple[int, ...]:
    """A motion of the reference onto itself, rounded (to ``step``; translations relative
    to its radius), as a dictionary key."""
    return _rounded_motion(matrix.ravel().tolist(), translation.tolist(), reference, step)


def _rounded_motion(
    entries: Sequence[float], translation: Sequence[float], reference: PartGeometry, step: float
) -> tuple[int, ...]:
    """:func:`motion_key` of a matrix's 9 entries (row by row) and a translation, plain
    floats (every sibling pair has a key): integers, so -0.0 and 0.0 are one key."""
    radius = reference.radius
    rounded = [round(v / step) for v in entries] + [round(v / radius / step) for v in translation]
    return tuple(rounded)


POSITION_STEP = 1e-5
"""Rounding of relative positions (relative to the reference radius) that share a fit or
an adjacency answer: coarser than the rounding of OBJ coordinates, so a row of copies
spaced evenly in the file shares them; the actual difference enters the margins."""


@dataclass(frozen=True)
class RelativePosition:
    """Where b sits relative to a, for a = C_a(r_a) and b = C_b(r_b) copies of references
    r_a and r_b (:attr:`~partgraph.relations.features.PartGeometry.copy`; one part or
    two): ``C_a^-1 C_b`` as ``motion``, its matrix's 9 entries (row by row) then its
    3 translation components, and ``key``, b's reference with that motion rounded to
    :data:`POSITION_STEP`. (Plain floats: every sibling pair has one.)"""

    key: tuple[PartGeometry, tuple[int, ...]]
    motion: tuple[float, ...]

    def distance_to(self, other: RelativePosition) -> float:
        """How far (shape units) b's reference moves between the two positions: a bound
        from its bounding sphere, which holds every one of its vertices."""
        turn = math.dist(self.motion[:9], other.motion[:9])  # Frobenius >= spectral
        return turn * self.key[0].reach + math.dist(self.motion[9:], other.motion[9:])


def relative_position(a: PartGeometry, b: PartGeometry) -> RelativePosition:
    """The pair's :class:`RelativePosition`. Pairs with equal keys and the same r_a are in
    the same relative position, to the rounding of the part files."""
    (p_a, t_a), (p_b, t_b) = a.copy_floats, b.copy_floats
    turn = vec3.transpose(p_a)
    matrix, translation = vec3.matmul(turn, p_b), vec3.apply(turn, vec3.sub(t_b, t_a))
    motion = matrix[0] + matrix[1] + matrix[2] + translation
    key = _rounded_motion(motion[:9], translation, a.copy[0], POSITION_STEP)
    return RelativePosition((b.copy[0], key), motion)


def prepare_siblings(
    meshes: Sequence[PartMesh],
    labels: Sequence[str],
    samples: int = 256,
    seed: int = 0,
    boxes: Sequence[Box | None] | None = None,
    hulls: Sequence[np.ndarray | None] | None = None,
) -> list[PartGeometry | None]:
    """:func:`prepare_part` of each sibling (parallel lists; ``boxes`` and ``hulls`` as
    there), with copies linked: a sibling whose cleaned surface is an earlier one's
    with the same label, moved by a rigid motion or a mirror
    (:class:`~partgraph.geometry.congruence.CopyIndex` with triangles), takes that
    part's measures and samples, moved, and symmetry errors between copies of one
    reference are measured once on the reference, per motion."""
    references: dict[str, CopyIndex] = {}
    parts: list[PartGeometry | None] = []
    for k, (mesh, label) in enumerate(zip(meshes, labels, strict=True)):
        box = boxes[k] if boxes is not None else None
        hull = hulls[k] if hulls is not None else None
        try:
            cleaned = _cleaned(mesh)
            if cleaned is None:
                parts.append(None)
                continue
            index = references.setdefault(label, CopyIndex())
            found = index.find(cleaned.vertices, cleaned.faces)
            if found is None:
                part = PartGeometry(cleaned, samples, seed, box, hull)
                index.add(cleaned.vertices, part, cleaned.faces)
            else:
                matrix, offset, reference, mismatch = found
                copy_of = (reference, matrix, offset)
                part = PartGeometry(cleaned, samples, seed, box, hull, copy_of, mismatch)
        except ValueError as exc:
            raise SiblingError(k, exc) from exc
        parts.append(part)
    return parts


class SiblingError(ValueError):
    """The geometry of sibling ``index`` could not be prepared; the message says why."""

    def __init__(self, index: int, cause: Exception) -> None:
        super().__init__(str(cause))
        self.index = index


def join_copies(
    parts: Sequence[PartGeometry | None],
    source: PartGeometry,
    target: PartGeometry,
    matrix: np.ndarray,
    translation: np.ndarray,
) -> bool:
    """Make ``target`` and every copy of it copies of ``source``'s reference when
    ``x -> M x + t`` carries source's surface onto target's (vertex for vertex within
    ``COPY_TOLERANCE``, triangles corresponding): a motion that
    :func:`prepare_siblings` did not find (a turn of a round part, whose principal
    axes are not distinct), found by a symmetry fit. ``parts``: the siblings, whose
    links are updated. Returns whether it joined them."""
    reference, p_source, t_source = source.copy
    if target.is_copy or target is reference:  # only a class's own reference moves over
        return False
    gap = moved_copy_mismatch(source.mesh, target.mesh, matrix, translation)
    if gap is None:
        return False
    # target = C_new(reference) with C_new = (M, t) o C_source; a copy m = C_m(target)
    # of it becomes C_m o C_new of the reference.
    p_new, t_new = matrix @ p_source, matrix @ t_source + translation
    mismatch = source.copy_mismatch + gap
    for part in parts:
        if part is not None and part.copy[0] is target:
            _, p_part, t_part = part.copy
            part.copy = (reference, p_part @ p_new, p_part @ t_new + t_part)
            part.copy_mismatch += mismatch
    return True


def pair_threshold(a: PartGeometry, b: PartGeometry, ratio: float = 0.05) -> float:
    """Threshold (shape units) of a sibling pair for both relation rules: ``ratio`` x
    the mean bounding-sphere radius (``adj_ratio`` for adjacency, ``sym_ratio`` for the
    symmetry fitting error)."""
    return ratio * (a.radius + b.radius) / 2.0


def prepare_part(
    mesh: PartMesh,
    samples: int = 256,
    seed: int = 0,
    box: Box | None = None,
    hull: np.ndarray | None = None,
) -> PartGeometry | None:
    """Cleaned mesh and cached geometry of one part, or None for a part without area.

    ``box`` is the part's fitted box and ``hull`` (H, 3) its vertices' convex hull
    vertices (:func:`~partgraph.geometry.hull.hull_points`) when the caller already
    has them (the dataset pipeline does); otherwise the sphere is found on all the
    vertices, and the hull is computed only if the symmetry pre-filter needs it.
    ``samples`` surface samples with normals are drawn with ``seed`` when first needed.
    """
    cleaned = _cleaned(mesh)
    return None if cleaned is None else PartGeometry(cleaned, samples, seed, box, hull)


def _cleaned(mesh: PartMesh) -> PartMesh | None:
    """The cleaned mesh, or None when it has no finite geometry with area."""
    cleaned = clean_mesh(mesh)
    if cleaned.is_empty or not np.all(np.isfinite(cleaned.vertices)):
        return None
    if cleaned.face_areas.sum() <= 0:
        return None
    return cleaned
