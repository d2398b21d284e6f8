"""Distances between parts: exact surface-to-surface distance, point-to-surface
distance and the minimal enclosing (bounding) sphere.

Conventions (shared by the relations stage):

* a part's surface is its triangles (after :func:`partgraph.geometry.mesh.clean_mesh`);
  distances are between surfaces, not solids: a part strictly inside a closed part
  is at the positive distance between the two surfaces;
* two parts whose triangles touch or cross are at distance exactly 0;
* **the bounding-sphere radius of a part** is the radius of the exact minimal
  sphere enclosing all its vertices (:func:`bounding_sphere`). The relations stage
  uses it as the part's scale: adjacency threshold ``0.05 * (r_a + r_b) / 2`` and
  the scale of symmetry fitting errors.

All lengths are in shape units.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import fcl
import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry import vec3
from partgraph.geometry.arrays import column_means, extents, row_norms
from partgraph.geometry.hull import hull_points
from partgraph.geometry.mesh import clean_mesh
from partgraph.geometry.rotation import cross
from partgraph.hierarchy import Box, PartMesh


class DegenerateMeshError(PartgraphError, ValueError):
    """A distance was asked for a mesh with no (non-degenerate) triangles."""


# ---------------------------------------------------------------------------
# Surface to surface (FCL bounding-volume hierarchies, exact triangle-triangle)


def _clean_nonempty(mesh: PartMesh, name: str) -> PartMesh:
    cleaned = clean_mesh(mesh)
    if cleaned.is_empty:
        raise DegenerateMeshError(
            f"{name} has no non-degenerate triangles ({len(mesh.faces)} faces,"
            f" {len(mesh.vertices)} vertices): a surface distance needs a surface"
        )
    return cleaned


def mesh_bvh(mesh: PartMesh) -> fcl.CollisionObject:
    """FCL collision object (OBB-RSS hierarchy) of a cleaned mesh in world frame; build it
    once per part and pass it to :func:`bvh_distance` for every pair."""
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(mesh.vertices, mesh.faces.astype(np.int32))
    model.endModel()
    return fcl.CollisionObject(model, fcl.Transform())


def bvh_distance(
    obj_a: fcl.CollisionObject, obj_b: fcl.CollisionObject
) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact smallest distance (0 when touching or intersecting) between two
    :func:`mesh_bvh` objects, and a closest point (3,) on each."""
    request = fcl.DistanceRequest(enable_nearest_points=True)
    result = fcl.DistanceResult()
    d = fcl.distance(obj_a, obj_b, request, result)
    # FCL reports 0 (or a negative sentinel) once two triangles intersect.
    return (
        max(float(d), 0.0),
        np.array(result.nearest_points[0]),
        np.array(result.nearest_points[1]),
    )


def closest_points(mesh_a: PartMesh, mesh_b: PartMesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Exact smallest surface distance and a pair of closest points (3,), (3,) on
    ``mesh_a`` and ``mesh_b``. Raises :class:`DegenerateMeshError` for an empty mesh."""
    a = mesh_bvh(_clean_nonempty(mesh_a, "mesh_a"))
    b = mesh_bvh(_clean_nonempty(mesh_b, "mesh_b"))
    return bvh_distance(a, b)


def surface_distance(mesh_a: PartMesh, mesh_b: PartMesh) -> float:
    """Exact smallest distance between the triangle surfaces of two meshes.

    0 when any two triangles touch or intersect. Uses FCL's bounding-volume
    hierarchies with exact triangle-triangle distances (double precision).
    Raises :class:`DegenerateMeshError` (a ValueError) when a mesh has no triangles.
    """
    return closest_points(mesh_a, mesh_b)[0]


def pairwise_surface_distances(meshes: list[PartMesh]) -> np.ndarray:
    """(n, n) symmetric matrix of exact surface distances, zero diagonal.

    Builds each mesh's hierarchy once and reuses it for all n (n - 1) / 2 pairs
    (the sibling pairs of one parent). Raises :class:`DegenerateMeshError` naming the
    index of an empty mesh.
    """
    objects = [mesh_bvh(_clean_nonempty(m, f"mesh {i}")) for i, m in enumerate(meshes)]
    n = len(objects)
    out = np.zeros((n, n))
    for i, j in itertools.combinations(range(n), 2):
        out[i, j] = out[j, i] = bvh_distance(objects[i], objects[j])[0]
    return out


# ---------------------------------------------------------------------------
# Point to surface


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(M,) distance of each point (M, 3) to its own triangle (M, 3, 3), float64.

    Inside the triangle's prism the distance is the plane distance; outside it the
    closest point lies on the boundary, so it is the nearest of the three edges.
    """
    p = np.asarray(points, dtype=np.float64)
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    normal = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", normal, normal)
    # Barycentric test of the projection, via signed areas of the sub-triangles.
    inside = nn > 0
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(v - u, p - u), normal) >= 0
    safe_nn = np.where(nn > 0, nn, 1.0)
    plane = np.abs(np.einsum("ij,ij->i", p - a, normal)) / np.sqrt(safe_nn)
    edge = np.minimum.reduce(
        [_point_segment_distance(p, u, v) for u, v in ((a, b), (b, c), (c, a))]
    )
    return np.where(inside, plane, edge)


def _point_segment_distance(p: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    d = v - u
    dd = np.einsum("ij,ij->i", d, d)
    t = np.einsum("ij,ij->i", p - u, d) / np.where(dd > 0, dd, 1.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p - (u + t[:, None] * d), axis=1)


def segments_cross_triangles(
    starts: np.ndarray, ends: np.ndarray, triangles: np.ndarray
) -> np.ndarray:
    """(M,) bool: whether segment k (``starts[k]`` to ``ends[k]``, (M, 3)) provably
    passes through the interior of triangle k (``triangles[k]``, (M, 3, 3)), in
    float64: its two ends strictly on opposite sides of the triangle's plane and the
    line strictly inside the triangle's three edges. A sign is trusted only when its
    triple product exceeds ``1e-9 e^3``, e the extent of the five points (rounding
    errs by about ``1e-15 e^3``), so True proves the two surfaces meet (distance 0);
    touching, grazing and near-degenerate cases give False, and are left to the
    exact distance."""
    p, q = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    points = np.stack([a, b, c, p, q], axis=1)
    tol = 1e-9 * (points.max(axis=1) - points.min(axis=1)).max(axis=1) ** 3

    def side(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Sign (-1, 0, 1) of the triple product [u, v, w]; 0 where it is too small."""
        value = np.einsum("ij,ij->i", cross(u, v), w)
        return np.where(np.abs(value) > tol, np.sign(value), 0.0)

    normal = cross(b - a, c - a)  # [b - a, c - a, x - a] = normal . (x - a)
    height_p = np.einsum("ij,ij->i", normal, p - a)
    height_q = np.einsum("ij,ij->i", normal, q - a)
    across = (np.minimum(height_p, height_q) < -tol) & (np.maximum(height_p, height_q) > tol)
    pa, pb, pc, pq = a - p, b - p, c - p, q - p
    turn_ab, turn_bc, turn_ca = side(pa, pb, pq), side(pb, pc, pq), side(pc, pa, pq)
    inside = (turn_ab != 0) & (turn_ab == turn_bc) & (turn_bc == turn_ca)
    return across & inside


def point_surface_distance(points: np.ndarray, mesh: PartMesh) -> np.ndarray:
    """(M,) unsigned distance of each point (M, 3) to the triangle surface of ``mesh``.

    Open3D's raycasting scene (float32) finds each point's closest triangle; the
    distance to that triangle is then recomputed in float64, so the result is exact
    up to float32's choice between near-tied triangles: ``bench/obb.py`` measured a
    largest error of 3.3e-6 shape units over 429k points near the fixture leaves
    (trimesh's ``closest_point``: 3.2e-5), at about 5x trimesh's speed.
    """
    import open3d as o3d  # heavy import, only needed here

    cleaned = _clean_nonempty(mesh, "mesh")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0)
    # Centre on the mesh so float32 keeps its precision for shapes far from the origin.
    origin = column_means(cleaned.vertices)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor((cleaned.vertices - origin).astype(np.float32)),
        o3d.core.Tensor(cleaned.faces.astype(np.uint32)),
    )
    query = o3d.core.Tensor((pts - origin).astype(np.float32))
    primitive = scene.compute_closest_points(query)["primitive_ids"].numpy().astype(np.int64)
    triangles = cleaned.vertices[cleaned.faces.take(primitive, axis=0)]
    return point_triangle_distance(pts, triangles)


# ---------------------------------------------------------------------------
# Oriented boxes


def faces_near_box(mesh: PartMesh, box: Box, margin: float) -> np.ndarray:
    """(F,) bool: the triangles of ``mesh`` that may come within ``margin`` (shape units)
    of the solid ``box``; every triangle that does is kept (sound, not tight).

    A point within ``margin`` of the box lies in the box grown by ``margin`` along
    each of its axes, so a triangle whose bounding box in the box's frame misses
    that grown box is farther than ``margin`` from everything inside the box."""
    local = (mesh.vertices - np.asarray(box.center)) @ np.asarray(box.rotation)
    half = np.asarray(box.size) / 2.0
    # Relative slack: the box was fitted in floating point.
    reach = (half + margin) * (1.0 + 1e-9) + 1e-12 * (float(half.max()) + margin)
    # Outcodes (Cohen-Sutherland): one bit per side of the grown box a vertex is beyond;
    # a triangle whose three vertices share a bit lies wholly beyond that side.
    codes = np.zeros(len(local), dtype=np.uint8)
    for axis in range(3):  # columns one at a time: reductions over rows of 3 are slow
        codes |= (local[:, axis] < -reach[axis]).astype(np.uint8) << axis
        codes |= (local[:, axis] > reach[axis]).astype(np.uint8) << (axis + 3)
    corner = codes.take(mesh.faces)
    return (corner[:, 0] & corner[:, 1] & corner[:, 2]) == 0


def box_gap(box_a: Box, box_b: Box) -> float:
    """Lower bound (shape units) of the distance between two oriented boxes, so of any
    two surfaces inside them: the largest gap between the boxes' projections onto the
    15 separating axes (the 6 face normals and the 9 edge-direction cross products);
    0 when the boxes overlap."""
    return float(box_gaps([box_a], [box_b])[0])


def box_gaps(boxes_a: Sequence[Box], boxes_b: Sequence[Box]) -> np.ndarray:
    """(P,) :func:`box_gap` of each pair ``(boxes_a[k], boxes_b[k])``, all at once (every
    sibling pair of a parent costs one call, not one each)."""
    axes_a, half_a, center_a = _box_arrays(boxes_a)
    axes_b, half_b, center_b = _box_arrays(boxes_b)
    pairs = cross(axes_a[:, :, None, :], axes_b[:, None, :, :]).reshape(-1, 9, 3)
    norms = np.linalg.norm(pairs, axis=2, keepdims=True)
    # Parallel edge directions give no axis: their cross product is left out (gap -inf).
    usable = norms[..., 0] > 1e-9
    pairs = pairs / np.where(usable[..., None], norms, 1.0)
    axes = np.concatenate([axes_a, axes_b, pairs], axis=1)  # (P, 15, 3)
    reach_a = np.abs(axes @ axes_a.transpose(0, 2, 1)) @ half_a[:, :, None]
    reach_b = np.abs(axes @ axes_b.transpose(0, 2, 1)) @ half_b[:, :, None]
    offset = np.abs(axes @ (center_b - center_a)[:, :, None])
    gaps = (offset - reach_a - reach_b)[..., 0]
    gaps[:, 6:][~usable] = -np.inf
    return np.maximum(gaps.max(axis=1), 0.0)


def _box_arrays(boxes: Sequence[Box]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box axes as rows (P, 3, 3), half extents (P, 3) and centres (P, 3)."""
    rotations = np.array([box.rotation for box in boxes], dtype=np.float64).reshape(-1, 3, 3)
    sizes = np.array([box.size for box in boxes], dtype=np.float64).reshape(-1, 3)
    centers = np.array([box.center for box in boxes], dtype=np.float64).reshape(-1, 3)
    return rotations.transpose(0, 2, 1), sizes / 2.0, centers


# ---------------------------------------------------------------------------
# Minimal enclosing sphere


# The support sets below have at most 5 points: plain float arithmetic on tuples
# (:mod:`partgraph.geometry.vec3`) is several times faster than numpy calls on arrays
# this small.


def _circumsphere(points: list[vec3.Vec]) -> tuple[vec3.Vec, float] | None:
    """Smallest sphere through all of 1-4 points (centre in their affine hull), or
    None when they are affinely dependent (then a smaller subset decides).

    With ``a_i`` the edges from the first point, the centre is ``p0 + sum c_i a_i``
    where ``G c = r`` (``G`` the Gram matrix of the edges, ``r_i = |a_i|^2 / 2``),
    solved by Cramer's rule, written out for each size (the loops cost more than
    the arithmetic); near-singular ``G`` relative to its largest entry is the
    dependent case."""
    p0 = points[0]
    k = len(points) - 1
    if k == 0:
        return p0, 0.0
    a = [vec3.sub(p, p0) for p in points[1:]]
    if k == 1:
        g = vec3.dot(a[0], a[0])
        if g == 0.0:  # the two points coincide
            return None
        coeff = [(0.5 * g) / g]
    elif k == 2:
        g00, g01, g11 = vec3.dot(a[0], a[0]), vec3.dot(a[0], a[1]), vec3.dot(a[1], a[1])
        r0, r1 = 0.5 * g00, 0.5 * g11
        det = g00 * g11 - g01 * g01
        if abs(det) <= 1e-20 * max(abs(g00), abs(g01), abs(g11)) ** 2:
            return None
        coeff = [(r0 * g11 - g01 * r1) / det, (g00 * r1 - r0 * g01) / det]
    else:
        coeff = _cramer3(a)
        if coeff is None:
            return None
    center = tuple(p0[i] + sum(c * u[i] for c, u in zip(coeff, a, strict=True)) for i in range(3))
    return center, max(math.dist(p, center) for p in points)


def _cramer3(a: list[vec3.Vec]) -> list[float] | None:
    """Coefficients of :func:`_circumsphere` for three edges, or None when dependent."""
    g = [[vec3.dot(u, v) for v in a] for u in a]
    r = [0.5 * g[i][i] for i in range(3)]
    det = _det3(g)
    if abs(det) <= 1e-20 * max(abs(v) for row in g for v in row) ** 3:
        return None
    out = []
    for col in range(3):
        swapped = [[r[i] if c == col else g[i][c] for c in range(3)] for i in range(3)]
        out.append(_det3(swapped) / det)
    return out


def _det3(m: list[list[float]]) -> float:
    return (
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    )


def _small_ball(support: list[vec3.Vec], new: vec3.Vec) -> tuple[list[vec3.Vec], vec3.Vec, float]:
    """Minimal ball of ``support`` (<= 4 points) plus ``new``, which must lie on its
    boundary; brute force over the subsets containing ``new``."""
    every = [*support, new]
    scale = max(max(p[i] for p in every) - min(p[i] for p in every) for i in range(3)) or 1.0
    best: tuple[list[vec3.Vec], vec3.Vec, float] | None = None
    for k in range(0, min(len(support), 3) + 1):
        for subset in itertools.combinations(support, k):
            chosen = [*subset, new]
            sphere = _circumsphere(chosen)
            if sphere is None:
                continue
            center, radius = sphere
            if best is not None and radius >= best[2]:
                continue
            if max(math.dist(p, center) for p in every) <= radius + 1e-12 * scale:
                best = (chosen, center, radius)
    if best is None:  # numerically impossible for distinct points; be safe anyway
        lo = [min(p[i] for p in every) for i in range(3)]
        hi = [max(p[i] for p in every) for i in range(3)]
        center = tuple(0.5 * (lo[i] + hi[i]) for i in range(3))
        best = (every, center, max(math.dist(p, center) for p in every))
    return best


SMALL_SPHERE_POINTS = 32
"""Point sets up to this size take :func:`_small_bounding_sphere` (plain floats): a box's
8 corners cost ~40 us there against ~190 us in numpy calls, for the same floats."""


def _small_bounding_sphere(
    candidates: list[vec3.Vec], points: list[vec3.Vec]
) -> tuple[vec3.Vec, float]:
    """:func:`bounding_sphere` in plain floats: the same steps and the same float
    operations in the same order as its numpy path (a sum of three squares adds left
    to right, as numpy's row norms do; the mean adds rows in order, as numpy's column
    sums do), so the same sphere to the last bit."""
    scale = max(max(p[i] for p in candidates) - min(p[i] for p in candidates) for i in range(3))
    scale = scale or 1.0
    count = len(candidates)
    mean = [candidates[0][i] for i in range(3)]
    for p in candidates[1:]:
        mean = [mean[0] + p[0], mean[1] + p[1], mean[2] + p[2]]
    mean = (mean[0] / count, mean[1] / count, mean[2] / count)
    first = _farthest(candidates, mean)[0]
    support, center, radius = [first], first, 0.0
    for _ in range(10 * count + 10):
        far, distance = _farthest(candidates, center)
        if distance <= radius + 1e-12 * scale:
            break
        support, center, radius = _small_ball(support, far)
    return center, _farthest(points, center)[1]


def _farthest(points: list[vec3.Vec], center: vec3.Vec) -> tuple[vec3.Vec, float]:
    """The first point farthest from ``center`` and its distance."""
    best, best_distance = points[0], -1.0
    for p in points:
        distance = vec3.norm(vec3.sub(p, center))
        if distance > best_distance:
            best, best_distance = p, distance
    return tuple(best), best_distance


def bounding_sphere(points: np.ndarray, hull_first: bool = True) -> tuple[np.ndarray, float]:
    """Exact minimal enclosing sphere of ``points`` (N, 3): centre (3,), radius.

    This radius is the project's **bounding-sphere radius** of a part (see the
    module docstring). A pivoting scheme keeps a support set of at most 4 points,
    repeatedly adds the farthest point and re-solves the small problem exactly, so
    the radius grows strictly until every point is inside (to 1e-12 of the
    point-set scale). ``hull_first``: search only the convex hull's vertices, the
    only points that can be on the sphere; False searches the points as given
    (their hull vertices already, or any set when a hull would cost more than the
    search's few passes over it: the same sphere up to rounding). Degenerate input
    (one point, collinear, flat) is fine; an empty array raises ValueError.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("bounding_sphere of an empty point set")
    if not np.all(np.isfinite(pts)):
        raise ValueError("bounding_sphere: points must be finite")
    candidates = hull_points(pts) if hull_first else pts
    if len(pts) <= SMALL_SPHERE_POINTS:
        center, radius = _small_bounding_sphere(candidates.tolist(), pts.tolist())
        return np.array(center), radius
    scale = float(extents(candidates).max()) or 1.0
    # Start from the point farthest from the centroid: it is always on the sphere
    # of some optimal support set, so the search starts close.
    first = candidates[np.argmax(row_norms(candidates, column_means(candidates)))]
    support, center, radius = [tuple(first.tolist())], tuple(first.tolist()), 0.0
    for _ in range(10 * len(candidates) + 10):
        dist = row_norms(candidates, np.array(center))
        far = int(np.argmax(dist))
        if dist[far] <= radius + 1e-12 * scale:
            break
        support, center, radius = _small_ball(support, tuple(candidates[far].tolist()))
    else:
        dist = None
    center = np.array(center)
    # Report the radius that truly contains every input point: the last pass measured
    # it when it ran over them all.
    if dist is not None and candidates is pts:
        return center, float(dist[far])
    return center, float(row_norms(pts, center).max())
