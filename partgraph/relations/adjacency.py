"""Adjacency between two parts: exact smallest surface distance below a threshold.

The rule (StructureNet paper): parts a and b are adjacent when their smallest
surface-to-surface distance is below ``ratio * (r_a + r_b) / 2``, r the
bounding-sphere radius (:func:`partgraph.geometry.distance.bounding_sphere`).
Distances are exact (FCL triangle-triangle) and 0 for touching or crossing
parts. Pairs whose bounding spheres or boxes are already farther apart than the
threshold are decided without the exact query (both gaps are lower bounds of the
distance). For a near pair the exact query runs on the triangles of each part
that lie near the other's box only (:func:`distance_below`), so its hierarchies
cost what the contact region costs, not what the parts cost. Pairs of copies in the
same relative position (a row of slats) share one query (:func:`shared_distance_below`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from partgraph.geometry.distance import box_gap, box_gaps, bvh_distance, faces_near_box
from partgraph.relations.features import PartGeometry, RelativePosition

LARGE_CONTACT_FACES = 500
"""Near triangles (both parts together) from which a pair is first tested for crossing
and its crop tightened by the nearest vertices (:func:`distance_below`)."""

SMALL_PART_FACES = 64
"""Parts with at most this many triangles enter exact distances whole (see :func:`_faces_near`)."""

CROSSING_EDGES = 512
"""Most edges of one part shot through the other to prove a crossing: a proof is what
saves the exact query, and crossing parts meet along many edges, so a strided few
hundred find it as the thousands do; a pair that does not cross needs the exact
query either way."""


def sphere_gap(a: PartGeometry, b: PartGeometry) -> float:
    """Lower bound (shape units) of the surface distance: the gap between the two
    bounding spheres (0 when they overlap)."""
    gap = np.linalg.norm(a.sphere_center - b.sphere_center) - a.radius - b.radius
    return max(float(gap), 0.0)


def sibling_gaps(parts: Sequence[PartGeometry | None]) -> np.ndarray:
    """(n, n) symmetric lower bounds (shape units) of the surface distance between
    siblings: the larger of the bounding-sphere gap and the box gap of each pair, all
    pairs at once (zero diagonal; rows of parts without geometry are +inf)."""
    n = len(parts)
    gaps = np.full((n, n), np.inf)
    present = [k for k, part in enumerate(parts) if part is not None]
    np.fill_diagonal(gaps, 0.0)
    if len(present) < 2:
        return gaps
    i, j = np.triu_indices(len(present), k=1)
    i, j = np.array(present)[i], np.array(present)[j]
    centers = np.array([p.sphere_center if p is not None else np.zeros(3) for p in parts])
    radii = np.array([p.radius if p is not None else 0.0 for p in parts])
    spheres = np.linalg.norm(centers[i] - centers[j], axis=1) - radii[i] - radii[j]
    boxes = box_gaps([parts[k].box for k in i], [parts[k].box for k in j])
    gaps[i, j] = gaps[j, i] = np.maximum(np.maximum(spheres, boxes), 0.0)
    return gaps


def exact_distance(a: PartGeometry, b: PartGeometry) -> float:
    """Exact smallest surface distance (shape units); 0 when the parts touch or cross."""
    return bvh_distance(a.bvh(), b.bvh())[0]


def distance_below(a: PartGeometry, b: PartGeometry, threshold: float) -> float | None:
    """The exact surface distance when it is below ``threshold``, else None.

    Only triangles within ``threshold`` of the other part's box can be closer than
    ``threshold`` to its surface (which lies inside that box), so the exact query
    runs on those alone: the same minimum whenever it is below the threshold.
    When many triangles are near (``LARGE_CONTACT_FACES``), crossing parts (most
    adjacent pairs) are settled first without it: an edge of one that provably
    passes through the other's surface puts them at 0. Otherwise the nearest pair
    of vertices bounds the distance from above, and only triangles within that
    bound of the other's box can hold the closest points: usually a few dozen, not
    the thousands within the threshold."""
    near_a = _faces_near(a, b, threshold)
    near_b = _faces_near(b, a, threshold) if near_a.any() else near_a[:0]
    if not near_b.any():
        return None
    # Below a few hundred triangles the hierarchies cost less than these shortcuts.
    count_a, count_b = int(near_a.sum()), int(near_b.sum())
    if count_a + count_b >= LARGE_CONTACT_FACES:
        # Into the smaller crop first: its scene costs less, and either proof settles it.
        first, second = ((a, near_a), (b, near_b))[:: 1 if count_b <= count_a else -1]
        if _edges_cross(*first, *second):
            return 0.0
        # Parts that only touch cross neither way; most of those share a vertex.
        corners = _corners_of(a, near_a), _corners_of(b, near_b)
        if _share_a_vertex(*corners) or _edges_cross(*second, *first):
            return 0.0
        bound = _vertex_gap(*corners, threshold)
        if bound == 0.0:  # a shared point: the surfaces touch
            return 0.0
        if bound < threshold:
            near_a, near_b = _faces_near(a, b, bound), _faces_near(b, a, bound)
    distance = bvh_distance(a.bvh_of(near_a), b.bvh_of(near_b))[0]
    return distance if distance < threshold else None


def _faces_near(part: PartGeometry, other: PartGeometry, margin: float) -> np.ndarray:
    """(F,) bool: the part's triangles that may come within ``margin`` of the other's
    box (:func:`~partgraph.geometry.distance.faces_near_box`); all of them for a part
    of at most ``SMALL_PART_FACES``, whose whole hierarchy (built once, for all its
    pairs) costs less than a crop for each pair."""
    if len(part.mesh.faces) <= SMALL_PART_FACES:
        return np.ones(len(part.mesh.faces), dtype=bool)
    return faces_near_box(part.mesh, other.box, margin)


def _vertex_gap(points_a: np.ndarray, points_b: np.ndarray, limit: float) -> float:
    """The smallest distance between a point of ``points_a`` and one of ``points_b``
    ((K, 3) each: two parts' triangle corners, :func:`_corners_of`), or ``limit`` when
    none is closer: two surface points, so an upper bound of the surface distance."""
    if len(points_a) > len(points_b):
        points_a, points_b = points_b, points_a
    gaps, _ = cKDTree(points_b).query(points_a, distance_upper_bound=limit)
    return min(float(gaps.min()), limit)


def _share_a_vertex(points_a: np.ndarray, points_b: np.ndarray) -> bool:
    """Whether a point of ``points_a`` has the coordinates of one of ``points_b`` ((K, 3)
    each: two parts' triangle corners): a point of both surfaces, so distance 0. Rows
    are matched by a hash of their bits, then compared; True is certain, False only
    "not found" (-0.0 against 0.0, or a hash collision hiding a match)."""
    keys_a, keys_b = _row_keys(points_a), _row_keys(points_b)
    hits = np.flatnonzero(np.isin(keys_a, keys_b))
    if len(hits) == 0:
        return False
    order = np.argsort(keys_b)
    found = order[np.searchsorted(keys_b.take(order), keys_a.take(hits))]
    same = points_a.take(hits, axis=0) == points_b.take(found, axis=0)
    return bool((same[:, 0] & same[:, 1] & same[:, 2]).any())


def _row_keys(points: np.ndarray) -> np.ndarray:
    """(N,) uint64 hash of each row's three float64 bit patterns (equal rows, equal keys)."""
    bits = np.ascontiguousarray(points).view(np.uint64)
    return (
        (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15))
        ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F))
        ^ bits[:, 2]
    )


def _corners_of(part: PartGeometry, faces: np.ndarray) -> np.ndarray:
    """The distinct vertices (K, 3) of the part's triangles ``faces`` ((F,) bool), in
    vertex order (a mask, not a sort: the same rows as ``np.unique`` of the indices)."""
    used = np.zeros(len(part.mesh.vertices), dtype=bool)
    used[part.mesh.faces[faces].ravel()] = True
    return part.mesh.vertices.take(np.flatnonzero(used), axis=0)


def _edges_cross(a: PartGeometry, faces: np.ndarray, b: PartGeometry, faces_b: np.ndarray) -> bool:
    """Whether an edge of a's triangles ``faces`` ((F,) bool) provably crosses b's surface,
    of which only the triangles ``faces_b`` can be reached (those near a's box, which
    holds every edge of a).
    Each edge is taken from the triangle that runs it from its lower vertex index to
    its higher: once on a consistently wound closed mesh, with no sort. At most
    ``CROSSING_EDGES`` of them, evenly strided, are tried: parts that cross do so
    along many edges, and an edge not tried only leaves the pair to the exact
    query, which also gives 0."""
    corners = a.mesh.faces[faces]
    edges = np.concatenate([corners[:, [0, 1]], corners[:, [1, 2]], corners[:, [2, 0]]])
    edges = edges[edges[:, 0] < edges[:, 1]]
    edges = edges[:: max(1, -(-len(edges) // CROSSING_EDGES))]
    vertices = a.mesh.vertices
    return b.crossed_by(
        vertices.take(edges[:, 0], axis=0), vertices.take(edges[:, 1], axis=0), faces_b
    )


def adjacency_distance(
    a: PartGeometry,
    b: PartGeometry,
    threshold: float,
    gap: float | None = None,
    position: RelativePosition | None = None,
) -> float | None:
    """The exact distance when it is below ``threshold``, else None (not adjacent).
    ``gap``: the pair's :func:`sibling_gaps` entry when the caller has it;
    ``position``: the pair's :func:`~partgraph.relations.features.relative_position`,
    to share the answer with pairs in the same position (:func:`shared_distance_below`)."""
    if gap is None:
        gap = max(sphere_gap(a, b), box_gap(a.box, b.box))
    if gap >= threshold:
        return None
    if position is None:
        return distance_below(a, b, threshold)
    return shared_distance_below(a, b, threshold, position)


SHARED_REACH = 1e-3
"""How far past the threshold (relative to it) the first pair in a relative position is
measured (:func:`shared_distance_below`): far more than copies' mismatch, so a "not
adjacent" holds for the later pairs too."""


def shared_distance_below(
    a: PartGeometry, b: PartGeometry, threshold: float, position: RelativePosition
) -> float | None:
    """:func:`distance_below`, shared between pairs in the same relative position (as
    symmetry fits are, :func:`~partgraph.relations.symmetry.fit_copies`): with
    a = C_a(r_a), b = C_b(r_b) and equal ``C_a^-1 C_b``, two pairs differ by one
    motion of both parts, so their distances are one, up to what the copies'
    mismatch and the positions' difference move the surfaces (a distance moves by
    at most as much). Rows of slats and grids of legs measure each spacing once.

    The first pair is measured to (1 + ``SHARED_REACH``) x the threshold, where its
    distance is exact; a later pair takes that answer (and distance) when its margin
    cannot carry it across the threshold, and is measured on its own otherwise."""
    reference = a.copy[0]
    key = ("adjacency", *position.key, round(threshold / reference.radius, 9))
    reach = threshold * (1.0 + SHARED_REACH)
    known = reference.motion_memo.get(key)
    if known is None:
        distance = distance_below(a, b, reach)
        reference.motion_memo[key] = (distance, a.copy_mismatch + b.copy_mismatch, position)
        return distance if distance is not None and distance < threshold else None
    distance, measured, shared = known
    # The stored pair lies `measured` from r_a, r_b in its position, this one its own
    # mismatch from them in a position `distance_to` away; 1e-12: the distance's rounding.
    margin = a.copy_mismatch + b.copy_mismatch + measured + position.distance_to(shared)
    margin += 1e-12 * reach
    if distance is None:  # at least `reach` apart
        if reach - margin >= threshold:
            return None
    elif abs(distance - threshold) > margin:
        return distance if distance < threshold else None
    return distance_below(a, b, threshold)
