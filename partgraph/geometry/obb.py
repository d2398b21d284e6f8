"""Minimum-volume oriented bounding boxes of part geometry.

:func:`fit_obb` fits the box of (near-)minimum volume containing every vertex;
:func:`pca_obb` is the principal-axes box StructureNet's released data used (the
baseline of ``bench/obb.py``).

How :func:`fit_obb` searches (all on the convex hull, in coordinates centred on
the vertex mean):

1. candidates: for every distinct hull face normal, the box with one face flush to
   that hull face and the exact minimum-area rectangle in the orthogonal plane
   (a side of that rectangle is collinear with a silhouette edge of the hull).
   With the full set of ``_FLUSH_FAMILIES`` directions, those whose shadow bound
   (hull shadow area times height, never more than the box) exceeds the best two
   volumes are not solved. If the best of them has the hull's own volume (to
   ``BOX_LIKE_GAP``) the part is a box, to the rounding of its file, and that is
   the optimum (no box is smaller than the hull); otherwise the principal-axes
   frame and the best frames of a fixed global grid of 600 rotations are added as
   starts (the regular tetrahedron's optimum, its circumscribing cube, is flush
   with no hull face);
2. local search: a pattern search over rotations (26 directions, the step halved
   on failure and doubled on success), batched over all starts (coarse), then
   over the best two (fine);
3. polish: exact 2-D re-fits about each box axis while the volume drops (after the
   first round only about the two axes not just solved; on hulls of more than
   ``_CALIPERS_HULL_SIZE`` vertices by rotating calipers on the rim, the vertices
   whose faces straddle the axis, the only ones that can reach the outline); if
   no box face is then flush with a hull face, a 1-D search along O'Rourke's
   edge-flush families (two adjacent box faces each holding a hull edge) and a
   pattern pass in a skewed frame follow the ridges the axis-aligned pattern
   stalls on;
4. large hulls (more than ``REDUCED_HULL_SIZE`` vertices) take the coarse search on
   a reduced hull (the extreme vertices in a fixed set of directions) and the
   fine search there down to step 0.1 / 2**4 only; the rest of the fine search
   (from step 0.1 / 2**6) and the polish run on the full hull, or the fine search
   for very large ones (more than ``POLISH_HULL_SIZE``) on a reduced hull of that
   size. On more than ``_NEAR_HULL_SIZE`` vertices a single-start pattern
   search measures each extent on the vertices that a turn of the next few steps
   can make extreme (a bound on how far a turn moves a vertex along an axis), so
   its extents are those of all the vertices. The box's extents always come from
   the full hull, so containment never depends on the search.

Canonical frame (the same vertices always give the same 12 floats):

* axes sorted by box extent, longest first (``size[0] >= size[1] >= size[2]``);
  extents equal to 1e-9 relative are ordered by the world axis they align with
  best (x before y before z), so symmetric parts stay deterministic;
* sign rule: ``xdir`` and ``ydir`` each point so that their largest-magnitude world
  component is positive (the first such component on a tie);
  ``zdir = cross(xdir, ydir)``, so the frame is right-handed;
* ``center`` is the centre of the box (not the vertex mean).

Degenerate input: every extent is at least ``MIN_THICKNESS_RATIO`` (1e-3) times
the largest extent, and at least ``MIN_THICKNESS`` (1e-6 shape units): a flat
part gets a box 0.1% of its length thick, centred on its plane; a collinear part
a square cross-section of that size; a single point a cube of edge 1e-6. Empty or
non-finite input raises ValueError.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from partgraph.geometry.mesh import triangle_areas
from partgraph.geometry.rotation import (
    axis_angle_to_matrix,
    cross,
    nearest_rotation,
    principal_axes,
    quaternion_to_matrix,
    right_handed,
    signed_axes_frame,
)
from partgraph.hierarchy import Box

MIN_THICKNESS_RATIO = 1e-3
"""Smallest box extent, relative to the largest (flat and collinear parts)."""

MIN_THICKNESS = 1e-6
"""Smallest box extent in shape units (single-point parts)."""

REDUCED_HULL_SIZE = 160
"""Hulls with more vertices are searched on a reduced hull, then re-fitted."""

POLISH_HULL_SIZE = 4000
"""Hulls with more vertices take the polish's pattern search on a reduced hull of
this size (finely tessellated curved parts, whose every vertex is on the hull); the
exact re-fits that follow use every hull vertex."""

_NEAR_HULL_SIZE = 400  # larger hulls: single-start pattern searches prune vertices
_NEAR_WINDOW = 4  # candidates of a pruned pattern search serve a turn of this many steps
_CALIPERS_HULL_SIZE = 1000  # larger hulls: 2-D rectangles by per-axis rotating calipers
_FLAT_RATIO = 1e-9  # a spread below this times the scale counts as zero
_TIE_RATIO = 1e-9  # extents closer than this (relative) are ordered by world axis
BOX_LIKE_GAP = 1e-4
"""A flush box within this fraction of the hull's volume is taken without a search: no
box is smaller than the hull, so it is within that fraction of the optimum (a box part
whose corners were rounded to 6 decimals in its OBJ file is within ~2e-5)."""
_STARTS = 2  # face-flush candidates refined by the local search
_FLUSH_FAMILIES = 64  # most face directions a flush search tries (largest hull area first)
_BOUNDED_AXES = 64  # flush searches with this many directions skip the hopeless ones
_GRID_SIZE = 600  # global rotation grid evaluated for extra starts
_GRID_STARTS = 2
_RIDGE_ROUNDS = 2
_FLUSH_TOL = 5e-4  # an edge this close (relative) to a box face counts as in it
_FINE_STARTS = 2  # coarse results refined by the fine pattern search
_SKEW_LEVEL = 6  # first level of the skewed-frame pass
_GRID_SEPARATION = 0.3  # radians between grid starts
_STEP0 = 0.1  # first pattern-search step, radians; level k uses _STEP0 / 2**k
_COARSE_LEVEL = 3  # coarse search stops below 0.1 / 8 rad; the fine search starts there
_REDUCED_FINE_LEVEL = 4  # on a reduced hull the fine search ends with step 0.1 / 2**4 rad
_FINE_LEVEL = 10  # fine search stops below 0.1 / 2**10 ~ 1e-4 rad (exact re-fits follow)


# ---------------------------------------------------------------------------
# Public API


def fit_obb(vertices: np.ndarray, hull: ConvexHull | None = None) -> Box:
    """Minimum-volume oriented box (canonical frame, see module docstring) that
    contains every vertex of ``vertices`` (N, 3). ``hull``: scipy's convex hull of
    exactly these vertices when the caller has it (the box stage), so it is not
    computed again. Raises ValueError when empty or non-finite."""
    pts = _validated(vertices)
    origin = pts.mean(axis=0)
    x = pts - origin
    scale = float(np.ptp(x.T, axis=1).max())
    if scale == 0.0:
        return _canonical_box(origin, np.eye(3), x)
    hull = _hull(x, scale, hull)
    if hull is None:
        return _canonical_box(origin, _low_rank_frame(x, scale), x)
    rotation = _search(x, hull)
    return _canonical_box(origin, rotation, x.take(hull.vertices, axis=0))


def box_in_frame(vertices: np.ndarray, rotation: np.ndarray) -> Box:
    """The tight box of ``vertices`` (N, 3) with its axes along the columns of
    ``rotation`` (3, 3), in canonical form (e.g. a copy's box from the original's
    frame, :mod:`partgraph.geometry.congruence`). Raises ValueError like :func:`fit_obb`."""
    pts = _validated(vertices)
    origin = pts.mean(axis=0)
    return _canonical_box(origin, np.asarray(rotation, dtype=np.float64), pts - origin)


def pca_obb(vertices: np.ndarray) -> Box:
    """Box aligned with the principal axes of the vertices (N, 3), tight along them
    (StructureNet's PCA box without its centre bug). Same canonical frame and
    minimum thickness as :func:`fit_obb`."""
    pts = _validated(vertices)
    origin = pts.mean(axis=0)
    x = pts - origin
    return _canonical_box(origin, principal_axes(x), x)


def box_contains(box: Box, points: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether every point (N, 3) lies in ``box`` grown by ``tol`` times its largest
    extent on every side."""
    local = (np.asarray(points, dtype=np.float64) - box.center) @ box.rotation
    slack = box.size / 2 + tol * float(box.size.max())
    return bool(np.all(np.abs(local) <= slack))


# ---------------------------------------------------------------------------
# Input, degenerate cases, canonical frame


def _validated(vertices: np.ndarray) -> np.ndarray:
    pts = np.asarray(vertices, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"box fitting needs vertices of shape (N, 3), got {pts.shape}")
    if len(pts) == 0:
        raise ValueError("box fitting needs at least one vertex, got none")
    if not np.all(np.isfinite(pts)):
        raise ValueError("box fitting: vertices contain NaN or infinity")
    return pts


def _hull(x: np.ndarray, scale: float, hull: ConvexHull | None = None) -> ConvexHull | None:
    """3-D hull of centred points (or the given hull of the same points before
    centring: the search uses only its vertex indices, facet normals, areas and
    volume, none of which centring changes), or None when they are flat or collinear."""
    if len(x) < 4:
        return None
    if hull is None:
        try:
            hull = ConvexHull(x)
        except QhullError:  # flat or collinear to qhull's precision
            return None
    # qhull can also succeed on points flat to rounding error and return a sliver;
    # such a hull is thinner than _FLAT_RATIO of the scale everywhere.
    if hull.volume <= _FLAT_RATIO * scale**3:
        normal = np.linalg.svd(x, full_matrices=False)[2][-1]
        if np.ptp(x @ normal) <= _FLAT_RATIO * scale:
            return None
    return hull


def _low_rank_frame(x: np.ndarray, scale: float) -> np.ndarray:
    """Frame for flat or collinear points: exact minimum-area rectangle in the
    plane of a flat part, principal axes for a collinear one."""
    frame = principal_axes(x)
    plane = x @ frame[:, :2]
    if np.ptp(plane[:, 1]) <= _FLAT_RATIO * scale:
        return frame  # collinear: only the first axis matters
    angle = _min_area_rectangle_angle(plane)
    c, s = np.cos(angle), np.sin(angle)
    u = frame[:, 0] * c + frame[:, 1] * s
    v = -frame[:, 0] * s + frame[:, 1] * c
    return right_handed(np.stack([u, v, frame[:, 2]], axis=1))


def _min_area_rectangle_angle(points2d: np.ndarray) -> float:
    """Angle of one side of the minimum-area rectangle of 2-D points (rotating
    calipers over the 2-D hull edges)."""
    try:
        hull = ConvexHull(points2d)
    except QhullError:  # collinear in the plane
        d = points2d[np.argmax(np.linalg.norm(points2d - points2d[0], axis=1))] - points2d[0]
        return float(np.arctan2(d[1], d[0]))
    p = points2d[hull.vertices]
    edges = np.roll(p, -1, axis=0) - p
    edges = edges[np.linalg.norm(edges, axis=1) > 0]
    u = edges / np.linalg.norm(edges, axis=1)[:, None]
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    area = np.ptp(u @ p.T, axis=1) * np.ptp(v @ p.T, axis=1)
    best = u[np.argmin(area)]
    return float(np.arctan2(best[1], best[0]))


def _canonical_box(origin: np.ndarray, rotation: np.ndarray, x: np.ndarray) -> Box:
    """Tight box of centred points ``x`` in ``rotation``'s frame, in canonical form."""
    rotation = nearest_rotation(rotation)
    local = rotation.T @ x.T  # (3, N): numpy reduces long contiguous rows far faster
    lo, hi = local.min(axis=1), local.max(axis=1)
    size = hi - lo
    center = origin + rotation @ ((lo + hi) / 2)
    floor = max(MIN_THICKNESS_RATIO * float(size.max()), MIN_THICKNESS)
    size = np.maximum(size, floor)
    # Order: extent descending; near-equal extents by the world axis they align with.
    align = np.argmax(np.abs(rotation), axis=0)
    rounded = np.round(size / (size.max() * _TIE_RATIO))
    order = np.lexsort((align, -rounded))
    rotation, size = rotation[:, order], size[order]
    frame = signed_axes_frame(rotation[:, 0], rotation[:, 1], tie_decimals=12)
    # "+ 0.0" turns negative zeros into zeros, so written files are byte-stable.
    return Box(center + 0.0, size + 0.0, frame + 0.0)


# ---------------------------------------------------------------------------
# The 3-D search


class _HullData:
    """Hull vertices (h, 3), unique edges (E, 2) as vertex rows, the two faces of
    each edge (E, 2), unit face normals (F, 3) and face areas (F,)."""

    def __init__(self, x: np.ndarray, hull: ConvexHull) -> None:
        rows = np.full(len(x), -1)
        rows[hull.vertices] = np.arange(len(hull.vertices))
        self.points = x.take(hull.vertices, axis=0)
        simplices = rows.take(hull.simplices)
        face, slot = np.nonzero(hull.neighbors > np.arange(len(simplices))[:, None])
        other = hull.neighbors[face, slot]
        # The edge shared with neighbour `slot` is the face minus its vertex `slot`.
        self.edges = np.stack(
            [simplices[face, (slot + 1) % 3], simplices[face, (slot + 2) % 3]], axis=1
        )
        self.edge_faces = np.stack([face, other], axis=1)
        self.normals = hull.equations[:, :3]
        self._hull = hull

    @cached_property
    def edge_normals(self) -> tuple[np.ndarray, np.ndarray]:
        """The unit normals (E, 3) of each edge's first and second face."""
        return tuple(self.normals.take(self.edge_faces[:, k], axis=0) for k in range(2))

    @cached_property
    def areas(self) -> np.ndarray:
        """(F,) face areas (only many-faced hulls' flush searches use them)."""
        return triangle_areas(self._hull.points, self._hull.simplices)


def _reduced_hull(x: np.ndarray, hull: ConvexHull, size: int) -> ConvexHull:
    """Hull of the extreme hull vertices (at most ``size``) in a fixed Fibonacci set of
    ``size // 2`` directions."""
    count = size // 2
    k = np.arange(count) + 0.5
    polar = np.arccos(1 - 2 * k / count)
    azimuth = np.pi * (1 + 5**0.5) * k
    dirs = np.stack(
        [np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1
    )
    extreme = _extreme_rows(dirs, x.take(hull.vertices, axis=0))
    chosen = x[hull.vertices[extreme]]
    try:
        return ConvexHull(chosen)
    except QhullError:
        return ConvexHull(x[hull.vertices])


_PROJECTION_BLOCK = 1 << 16  # entries of one block of projections (fits a core's cache)


def _extreme_rows(dirs: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Sorted distinct rows (K,) of ``points`` (h, 3) that are the first largest or
    smallest along some direction of ``dirs`` (D, 3). Projected a block of
    directions at a time: a (D, h) product of thousands of directions and vertices
    is far slower to write and reduce than cache-sized blocks (same values)."""
    rows = np.ascontiguousarray(points.T)  # (3, h): contiguous rows reduce fast
    step = max(1, _PROJECTION_BLOCK // max(len(points), 1))
    found = []
    for start in range(0, len(dirs), step):
        proj = dirs[start : start + step] @ rows
        found += [proj.argmax(axis=1), proj.argmin(axis=1)]
    return np.unique(np.concatenate(found))


def _search(x: np.ndarray, hull: ConvexHull) -> np.ndarray:
    """Rotation (3, 3) of the smallest box found for centred points with this hull."""
    full = _HullData(x, hull)
    if len(full.points) > REDUCED_HULL_SIZE:
        reduced_hull = _reduced_hull(x, hull, REDUCED_HULL_SIZE)
        search = _HullData(reduced_hull.points, reduced_hull)
    else:
        search = full
    starts, flush_volumes = _flush_candidates(search)
    # No box is smaller than the hull: a flush box of the hull's volume (the part
    # is a box, common for furniture) is optimal, nothing to search.
    if search is full and flush_volumes and flush_volumes[0] <= hull.volume * (1 + BOX_LIKE_GAP):
        return starts[0]
    starts.append(principal_axes(search.points))
    starts.extend(_grid_candidates(search.points))
    # Coarse descent from every start, fine descent from the best only.
    rotations, volumes = _pattern_search_many(
        search.points, np.stack(starts), 0, stop=_COARSE_LEVEL - 1
    )
    # Coarse volumes rank basins only roughly: refine the best few together. On a
    # reduced hull only while the step is coarse: the full hull's pattern search
    # and re-fits take over from there (refined further on the reduced hull, the
    # box comes out the same, more slowly).
    top = np.argsort(volumes, kind="stable")[:_FINE_STARTS]
    stop = None if search is full else _REDUCED_FINE_LEVEL
    rotations, volumes = _pattern_search_many(search.points, rotations[top], _COARSE_LEVEL, stop)
    best = rotations[int(np.argmin(volumes))]
    if search is not full:
        polish = full.points
        if len(polish) > POLISH_HULL_SIZE:
            polish = _reduced_hull(x, hull, POLISH_HULL_SIZE).points
        best, _ = _pattern_search(polish, best, _COARSE_LEVEL + 3)
    return _descend(full, best)


def _descend(data: _HullData, rotation: np.ndarray) -> np.ndarray:
    """From a fine pattern-search result: exact axis re-fits; then, for a box with no face
    flush to a hull face, a search along the edge-flush families (below) and a
    skewed-frame pattern pass, both of which follow ridges the box-aligned
    pattern stalls on."""
    rotation, volume = _axis_refit(data, rotation)
    for _ in range(_RIDGE_ROUNDS):
        families = _flush_edges(data, rotation)
        if families is None:  # a face is flush with a hull face: the axis re-fit is exact
            break
        start = volume
        rotation, volume = _edge_family_search(data.points, rotation, volume, families)
        rotation, volume = _pattern_search(data.points, rotation, _FINE_LEVEL - 4)
        skewed, skewed_volume = _pattern_search(data.points, rotation, _SKEW_LEVEL, skew=_SKEW)
        if skewed_volume < volume:
            rotation, volume = skewed, skewed_volume
        if volume >= start * (1 - 1e-9):
            break
    return rotation


def _flush_edges(data: _HullData, rotation: np.ndarray) -> list[np.ndarray] | None:
    """Per box axis, unit directions (k, 3) of hull edges lying in one of the two
    box faces normal to it; None when some face holds two non-parallel edges
    (it is flush with a hull face)."""
    local = rotation.T @ data.points.T  # (3, h)
    lo, hi = local.min(axis=1), local.max(axis=1)
    tol = _FLUSH_TOL * float((hi - lo).max())
    out = []
    for a in range(3):
        dirs = []
        for side in (lo[a], hi[a]):
            on = np.abs(local[a] - side) <= tol
            inside = on[data.edges[:, 0]] & on[data.edges[:, 1]]
            vec = data.points[data.edges[inside, 1]] - data.points[data.edges[inside, 0]]
            if len(vec) == 0:
                continue
            vec = vec / np.linalg.norm(vec, axis=1)[:, None]
            if np.any(np.linalg.norm(cross(vec, vec[0]), axis=1) > 1e-6):
                return None
            dirs.append(vec[0])
        out.append(np.array(dirs).reshape(-1, 3))
    return out


def _edge_family_search(
    points: np.ndarray, rotation: np.ndarray, volume: float, families: list[np.ndarray]
) -> tuple[np.ndarray, float]:
    """O'Rourke's characterisation: a minimal box has two adjacent faces each
    containing a hull edge. For every pair of box axes (a, b) and hull edges e_a,
    e_b lying in their faces, walk the one-parameter family of frames with
    n_a perpendicular to e_a, n_b = n_a x e_b (so e_b stays in face b), by a
    batched, shrinking 1-D grid around the current frame."""
    bases = []
    for a, b in ((0, 1), (0, 2), (1, 2)):
        for ea in families[a]:
            for eb in families[b]:
                p = rotation[:, a] - ea * (ea @ rotation[:, a])
                if np.linalg.norm(p) < 1e-9:
                    continue
                p /= np.linalg.norm(p)
                bases.append((p, np.cross(ea, p), eb))
    if not bases:
        return rotation, volume
    p, q, eb = (np.array(t) for t in zip(*bases, strict=True))
    center = np.zeros(len(bases))
    width = 0.2
    grid = np.linspace(-1.0, 1.0, 33)
    best_rot, best_vol = rotation, volume
    for _ in range(5):
        theta = center[:, None] + width * grid  # (B, G)
        na = np.cos(theta)[..., None] * p[:, None] + np.sin(theta)[..., None] * q[:, None]
        nb = cross(na, eb[:, None])
        norm = np.linalg.norm(nb, axis=-1, keepdims=True)
        nb = nb / np.where(norm > 1e-12, norm, 1.0)
        frames = np.stack([na, nb, cross(na, nb)], axis=-1)  # (B, G, 3, 3)
        vols = _volumes(points, frames.reshape(-1, 3, 3)).reshape(theta.shape)
        vols[(norm[..., 0] <= 1e-12)] = np.inf
        pick = np.argmin(vols, axis=1)
        center = theta[np.arange(len(theta)), pick]
        k = int(np.argmin(vols[np.arange(len(theta)), pick]))
        if vols[k, pick[k]] < best_vol:
            best_vol = float(vols[k, pick[k]])
            best_rot = frames[k, pick[k]]
        width /= 8
    return nearest_rotation(best_rot), best_vol


def _rotation_grid(count: int) -> np.ndarray:
    """(count, 3, 3) fixed, well-spread rotations (quasi-random unit quaternions
    from a Halton-like sequence; deterministic)."""
    k = np.arange(1, count + 1)
    u = np.stack([(k * g) % 1.0 for g in (0.7548776662466927, 0.5698402909980532, 0.31)], 1)
    q = np.stack(
        [
            np.sqrt(1 - u[:, 0]) * np.sin(2 * np.pi * u[:, 1]),
            np.sqrt(1 - u[:, 0]) * np.cos(2 * np.pi * u[:, 1]),
            np.sqrt(u[:, 0]) * np.sin(2 * np.pi * u[:, 2]),
            np.sqrt(u[:, 0]) * np.cos(2 * np.pi * u[:, 2]),
        ],
        axis=1,
    )
    return quaternion_to_matrix(q)


_GRID = _rotation_grid(_GRID_SIZE)


def _grid_candidates(points: np.ndarray) -> list[np.ndarray]:
    """The best ``_GRID_STARTS`` frames of a fixed global grid of rotations: starts
    in basins that no face-flush box lies in (the regular tetrahedron's cube)."""
    vols = _volumes(points, _GRID)
    # Greedy non-maximum suppression: starts at least _GRID_SEPARATION apart up to
    # the box symmetries (an axis permutation or flip gives the same box), so they
    # fall into different basins.
    chosen: list[np.ndarray] = []
    cos_sep = np.cos(_GRID_SEPARATION)
    for i in np.argsort(vols, kind="stable")[: 20 * _GRID_STARTS]:
        r = _GRID[i]
        # Same box iff every axis of r is parallel to some axis of c.
        if all(np.abs(c.T @ r).max(axis=0).min() < cos_sep for c in chosen):
            chosen.append(r)
            if len(chosen) == _GRID_STARTS:
                break
    return chosen


def _volumes(points: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(B,) box volume of ``points`` (h, 3) in each frame of ``rotations`` (B, 3, 3)."""
    axes = np.swapaxes(rotations, -1, -2).reshape(-1, 3)  # every frame's axes as rows
    return _products(_spans(points, axes).reshape(-1, 3))


def _flush_candidates(data: _HullData) -> tuple[list[np.ndarray], list[float]]:
    """The best ``_STARTS`` frames (and their volumes) with a face flush to a hull
    face and the exact minimum-area rectangle in the face plane."""
    normals = data.normals
    # One axis per parallel family of faces (n and -n give the same boxes).
    flip = np.where(normals[np.arange(len(normals)), np.argmax(np.abs(normals), axis=1)] < 0)
    canon = normals.copy()
    canon[flip] *= -1
    # Dedupe (qhull splits a flat facet into triangles): sort rounded rows, keep the
    # first of each run, in original order.
    key = np.round(canon, 9)
    order = np.lexsort(key.T[::-1])
    new_run = np.r_[True, np.any(key[order][1:] != key[order][:-1], axis=1)]
    firsts = order[new_run]
    if len(firsts) > _FLUSH_FAMILIES:
        # Finely tessellated curved hulls have thousands of face directions: try the
        # directions of the most hull area (a box's optimum is flush with a big face
        # far more often; the local search starts from the grid and PCA too).
        family_area = np.add.reduceat(data.areas[order], np.flatnonzero(new_run))
        top = np.argsort(-family_area, kind="stable")[:_FLUSH_FAMILIES]
        firsts = firsts[top]
    axes = canon[np.sort(firsts)]
    rotations, volumes = _best_rectangles_bounded(data, axes)
    chosen = _distinct_least(volumes)
    return [rotations[i] for i in chosen], [float(volumes[i]) for i in chosen]


def _distinct_least(volumes: np.ndarray) -> list[int]:
    """Indices of the ``_STARTS`` least finite volumes (K,) that differ by more than
    1e-9 relative (different flush faces often give the same box), first on a tie."""
    chosen: list[int] = []
    for i in np.argsort(volumes, kind="stable"):
        if len(chosen) == _STARTS or not np.isfinite(volumes[i]):
            break
        if all(abs(volumes[i] - volumes[j]) > 1e-9 * volumes[j] for j in chosen):
            chosen.append(int(i))
    return chosen


def _best_rectangles_bounded(data: _HullData, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_best_rectangles` where only the ``_STARTS`` least distinct volumes
    matter: the others may come back as inf (with identity frames). No rectangle is
    smaller than the hull's shadow along its axis (half the sum over faces of area
    times |normal . axis|), so an axis whose shadow box exceeds the ``_STARTS``-th
    least volume found among the axes of least shadow box is not solved (worth
    its second call for many axes only)."""
    if len(axes) < _BOUNDED_AXES:
        return _best_rectangles(data, axes)
    shadow = 0.5 * (np.abs(axes @ data.normals.T) @ data.areas)
    bound = shadow * _spans(data.points, axes) * (1 - 1e-6)  # margin for rounding
    order = np.argsort(bound, kind="stable")
    rotations = np.repeat(np.eye(3)[None], len(axes), axis=0)
    volumes = np.full(len(axes), np.inf)
    first = order[: max(_STARTS, len(axes) // 4)]
    rotations[first], volumes[first] = _best_rectangles(data, axes[first])
    least = _distinct_least(volumes)
    worst = volumes[least[-1]] if len(least) == _STARTS else np.inf
    rest = order[len(first) :]
    rest = rest[bound[rest] <= worst]
    if len(rest):
        rotations[rest], volumes[rest] = _best_rectangles(data, axes[rest])
    return rotations, volumes


def _best_rectangles(data: _HullData, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each unit axis (K, 3): the frame (K, 3, 3) with that third axis and the
    minimum-area rectangle of the hull's projection, and its box volume (K,).

    Large hulls: rotating calipers per axis, on the 2-D hull of the rim's
    projection (a few hundred vertices even for a 40k-vertex hull, so the cost
    follows the silhouette); small ones: every silhouette edge against every
    vertex at once."""
    if len(data.points) <= _CALIPERS_HULL_SIZE:
        return _silhouette_rectangles(data, axes)
    rotations = np.repeat(np.eye(3)[None], len(axes), axis=0)
    volumes = np.full(len(axes), np.inf)
    heights = _spans(data.points, axes)
    for k, axis in enumerate(axes):
        found = _min_rectangle(data.points[_rim(data, axis)], axis)
        if found is not None:
            u, area = found
            rotations[k] = np.stack([u, cross(axis, u), axis], axis=1)
            volumes[k] = area * heights[k]
    return rotations, volumes


def _silhouette_rectangles(data: _HullData, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_best_rectangles` for small hulls, all axes at once: the rectangle has a
    side along the projection of a silhouette edge (an edge whose two faces lie on
    opposite sides relative to the axis)."""
    tol = 1e-10
    normals_a, normals_b = data.edge_normals
    front_a = normals_a @ axes.T > tol
    front_b = normals_b @ axes.T > tol
    edge, k = np.nonzero(front_a != front_b)
    vec = data.points.take(data.edges[edge, 1], axis=0) - data.points.take(
        data.edges[edge, 0], axis=0
    )
    vec -= axes[k] * np.einsum("ij,ij->i", vec, axes[k])[:, None]
    length = np.linalg.norm(vec, axis=1)
    ok = length > 1e-12 * (np.ptp(data.points, axis=0).max() or 1.0)
    u = vec[ok] / length[ok, None]
    k = k[ok]
    w = cross(axes[k], u)
    height = _spans(data.points, axes)
    area = np.empty(len(k))
    chunk = max(1, 2_000_000 // max(1, len(data.points)))
    for s in range(0, len(k), chunk):
        sl = slice(s, s + chunk)
        area[sl] = _spans(data.points, u[sl]) * _spans(data.points, w[sl])
    volume = area * height[k]
    rotations = np.repeat(np.eye(3)[None], len(axes), axis=0)
    volumes = np.full(len(axes), np.inf)
    if len(k):
        # Per axis, the pair with the least volume (stable: first on a tie).
        order = np.lexsort((volume, k))
        first = order[np.r_[True, k[order][1:] != k[order][:-1]]]
        kk = k[first]
        rotations[kk] = np.stack([u[first], w[first], axes[kk]], axis=2)
        volumes[kk] = volume[first]
    return rotations, volumes


def _rim(data: _HullData, axis: np.ndarray) -> np.ndarray:
    """(h,) the hull vertices that can project onto the outline along the unit
    ``axis`` (3,): the ends of the edges whose faces straddle it (one facing along
    it or sideways, the other against it or sideways). A vertex extreme in a
    direction orthogonal to the axis has such an edge: the direction is a
    non-negative mix of its faces' normals, so they cannot all face one way; the
    tolerance only adds vertices."""
    facing = data.normals @ axis
    a, b = facing.take(data.edge_faces[:, 0]), facing.take(data.edge_faces[:, 1])
    straddle = (np.minimum(a, b) <= 1e-9) & (np.maximum(a, b) >= -1e-9)
    rim = np.zeros(len(data.points), dtype=bool)
    rim[data.edges[straddle].ravel()] = True
    return rim


def _min_rectangle(points: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, float] | None:
    """(unit side direction (3,), area) of the minimum-area rectangle of ``points``
    (h, 3) projected along the unit ``axis``; None when the projection is collinear."""
    helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
    e1 = cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    plane = np.stack([e1, cross(axis, e1)], axis=1)  # (3, 2)
    flat = points @ plane
    try:
        corners = flat[ConvexHull(flat).vertices]
    except QhullError:
        return None
    sides = np.roll(corners, -1, axis=0) - corners
    length = np.linalg.norm(sides, axis=1)
    ok = length > 1e-12 * (np.ptp(flat, axis=0).max() or 1.0)
    u2 = sides[ok] / length[ok, None]
    w2 = np.stack([-u2[:, 1], u2[:, 0]], axis=1)
    area = _spans(corners, u2) * _spans(corners, w2)
    best = int(np.argmin(area))  # first on a tie
    return plane @ u2[best], float(area[best])


def _products(extents: np.ndarray) -> np.ndarray:
    """(...,) box volumes of extents (..., 3): the three products written out (the same
    floats as ``np.prod`` over the last axis, which costs several times more)."""
    return extents[..., 0] * extents[..., 1] * extents[..., 2]


def _spans(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(D,) extent of ``points`` (h, 3) along each direction (D, 3)."""
    # One product, reduced along whichever axis is longer: numpy reduces the long
    # axis of a narrow array many times slower than a wide one (same values).
    if len(dirs) < len(points):
        proj = dirs @ points.T  # (D, h)
        return proj.max(axis=1) - proj.min(axis=1)
    proj = points @ dirs.T  # (h, D)
    return proj.max(axis=0) - proj.min(axis=0)


def _pattern_directions() -> np.ndarray:
    grid = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1)
    dirs = grid.reshape(-1, 3).astype(np.float64)
    dirs = dirs[np.any(dirs != 0, axis=1)]
    return dirs / np.linalg.norm(dirs, axis=1)[:, None]


_DIRS = _pattern_directions()


def _skew_frames(count: int) -> list[np.ndarray | None]:
    """The identity plus fixed rotations by 0.5 radians about golden-ratio axes."""
    frames: list[np.ndarray | None] = [None]
    for i in range(1, count):
        axis = np.array([np.cos(2.4 * i), np.sin(2.4 * i), 0.5 - i / count])
        axis /= np.linalg.norm(axis)
        frames.append(axis_angle_to_matrix(axis, 0.5))
    return frames


_SKEW = _skew_frames(2)[1]


def _pattern_search(
    points: np.ndarray,
    rotation: np.ndarray,
    level: int,
    stop: int | None = None,
    skew: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """Local descent over rotations from one start (see :func:`_pattern_search_many`),
    with a few numpy calls a step. On large hulls each trial extent is measured on
    the vertices that can be extreme near the current frame only (:class:`_NearSpans`)."""
    stop = _FINE_LEVEL if stop is None else stop
    table, axis_rows = (
        (_STEP_TABLE, _STEP_AXIS_ROWS) if skew is None else _step_rows(skew @ _STEP_TABLE @ skew.T)
    )
    spans = _NearSpans(points) if len(points) > _NEAR_HULL_SIZE else None
    rotation = np.array(rotation, dtype=np.float64)
    volume = float(_volumes(points, rotation[None])[0])
    step = level
    for _ in range(400):
        if step > stop:
            break
        angle = _STEP0 / 2.0**step
        axes = axis_rows[step] @ rotation.T  # every trial frame's axes as rows
        if spans is None:
            vols = _products(_spans(points, axes).reshape(-1, 3))
        else:
            vols = spans.volumes(axes, rotation, angle)
        best = int(np.argmin(vols))
        if vols[best] < volume * (1 - 1e-12):
            rotation, volume = rotation @ table[step, best], float(vols[best])
            if spans is not None:
                spans.turned += angle
            step = max(step - 1, level)
        else:
            step += 1
    return nearest_rotation(rotation), volume


class _NearSpans:
    """Box extents along trial frames near a moving frame, measured on the hull
    vertices (h, 3) that can be extreme there only.

    A frame turned by at most ``phi`` radians from the anchor frame moves a
    vertex's coordinate along an axis by at most ``phi * rho + phi**2 * r`` (``rho``
    its distance from the axis, ``r`` from the origin), so only vertices that close
    to a face of the anchor box can be extreme along that axis; the candidates are
    chosen again once the frame has turned further than ``window`` from the anchor.
    The extents are exactly those of all the vertices."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = points
        self.square = np.einsum("ij,ij->i", points, points)
        self.radius = float(np.sqrt(self.square.max()))
        self.turned = np.inf  # radians turned since the anchor: none chosen yet
        self.window = 0.0
        self.near: list[np.ndarray] = []

    def volumes(self, axes: np.ndarray, rotation: np.ndarray, angle: float) -> np.ndarray:
        """(T,) box volumes of the trial frames whose axes are the rows of ``axes``
        (T * 3, 3), each at most ``angle`` radians from ``rotation`` (3, 3)."""
        if self.turned + angle > self.window:
            self._anchor(rotation, _NEAR_WINDOW * angle)
        extent = np.empty((len(axes) // 3, 3))
        for a, near in enumerate(self.near):
            proj = axes[a::3] @ near
            extent[:, a] = proj.max(axis=1) - proj.min(axis=1)
        return _products(extent)

    def _anchor(self, rotation: np.ndarray, window: float) -> None:
        self.turned, self.window = 0.0, window
        local = rotation.T @ self.points.T  # (3, h)
        self.near = []
        for row in local:
            rho = np.sqrt(np.maximum(self.square - row**2, 0.0))
            # Rounding of the projections is far below the 1e-9 margin.
            slack = window * (rho + rho.max()) + (2 * window**2 + 1e-9) * self.radius
            keep = (row >= row.max() - slack) | (row <= row.min() + slack)
            self.near.append(self.points[keep].T)


def _pattern_search_many(
    points: np.ndarray,
    rotations: np.ndarray,
    level: int,
    stop: int | None = None,
    skew: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local descent over rotations from S starts at once (S, 3, 3): each start
    tries 26 small rotations about its box axes (or the ``skew``-rotated axes) by
    its step ``_STEP0 / 2**level``, moves to the best one that lowers the volume,
    and halves its step when none does, until the level passes ``stop``. Returns
    rotations (S, 3, 3) and volumes (S,). Batching the starts shares the
    per-iteration overhead."""
    stop = _FINE_LEVEL if stop is None else stop
    table, axis_rows = (
        (_STEP_TABLE, _STEP_AXIS_ROWS) if skew is None else _step_rows(skew @ _STEP_TABLE @ skew.T)
    )
    rotations = np.array(rotations, dtype=np.float64)
    volumes = _volumes(points, rotations)
    levels = np.full(len(rotations), level)
    floor = level  # a successful move doubles the step, up to the starting one
    for _ in range(400):
        active = np.flatnonzero(levels <= stop)
        if len(active) == 0:
            break
        current, step = rotations[active], levels[active]
        # Every trial frame's axes as rows (A * 26 * 3, 3), one product for all.
        axes = axis_rows[step] @ current.transpose(0, 2, 1)
        vols = _products(_spans(points, axes.reshape(-1, 3)).reshape(len(active), -1, 3))
        best = np.argmin(vols, axis=1)
        best_vol = vols[np.arange(len(active)), best]
        moved = best_vol < volumes[active] * (1 - 1e-12)
        if moved.any():
            go = active[moved]
            rotations[go] = current[moved] @ table[step[moved], best[moved]]
            volumes[go] = best_vol[moved]
        levels[active] = np.maximum(step + np.where(moved, -1, 1), floor)
    # Products of many small rotations drift from orthogonality by rounding only.
    return nearest_rotation(rotations), volumes


def _step_table() -> np.ndarray:
    """(20, 26, 3, 3): rotations by _STEP0 / 2**level about each
    pattern direction."""
    steps = _STEP0 / 2.0 ** np.arange(20)
    return axis_angle_to_matrix(_DIRS, steps[:, None])


def _step_rows(table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``table`` (L, 26, 3, 3) and its frames' axes as rows (L, 26 * 3, 3)."""
    return table, np.ascontiguousarray(table.swapaxes(-1, -2)).reshape(len(table), -1, 3)


_STEP_TABLE, _STEP_AXIS_ROWS = _step_rows(_step_table())


def _axis_refit(data: _HullData, rotation: np.ndarray) -> tuple[np.ndarray, float]:
    """Re-solve the exact 2-D rectangle about each box axis (all three at once),
    keep the best if it lowers the volume, and repeat a few times. The axis just
    re-solved about (the new frame's third) already has its best rectangle, so
    later rounds re-solve about the other two only."""
    volume = float(_volumes(data.points, rotation[None])[0])
    axes = np.ascontiguousarray(rotation.T)
    for _ in range(4):
        rotations, vols = _best_rectangles(data, axes)
        best = int(np.argmin(vols))
        if not vols[best] < volume * (1 - 1e-9):
            break
        rotation, volume = right_handed(rotations[best]), float(vols[best])
        axes = np.ascontiguousarray(rotation[:, :2].T)
    return rotation, volume
