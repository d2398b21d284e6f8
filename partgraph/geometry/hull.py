"""Convex-hull measures that bound the Hausdorff distance between two shapes from below.

For convex bodies K, L with ``L`` inside ``K`` grown by r (the Minkowski sum with
a ball of radius r), monotonicity and Steiner's formula give

* mean width:   ``w(L) <= w(K) + 2 r``;
* surface area: ``S(L) <= S(K) + 2 M(K) r + 4 pi r^2``;
* volume:       ``V(L) <= V(K) + S(K) r + M(K) r^2 + 4/3 pi r^3``;

with ``M = 2 pi w`` the integrated mean curvature. When a rigid motion (mirrors
included) maps part a within distance r of part b and back (two-way Hausdorff
distance r), the hull of each lies in the other's hull grown by r, so these hold
both ways. A pair that violates one of them at r = threshold cannot be within the
threshold: a sound pre-filter for the symmetry tests. All three are invariant
under rigid motions and mirrors, and depend on the surface only through its hull.

A translation keeps directions: the hull's width along any fixed direction d (the
range of ``x . d`` over its vertices) then changes by at most 2 r, for the support
function in d and in -d each moves by at most r. :func:`directional_widths` measures
them along :data:`WIDTH_DIRECTIONS`, a sound pre-filter for translational symmetry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from partgraph.geometry.mesh import unique_rows


@dataclass(frozen=True)
class HullMeasures:
    """``volume`` (units^3), ``area`` (units^2) and ``mean_width`` (units) of the convex
    hull of a point set. Flat sets have volume 0 and twice their polygon's area."""

    volume: float
    area: float
    mean_width: float

    def may_be_within(self, other: HullMeasures, r: float) -> bool:
        """False when no two shapes with these hulls are within Hausdorff distance
        ``r`` of each other (after any rigid motion); True otherwise (maybe)."""
        return _fits_in(self, other, r) and _fits_in(other, self, r)


_SQRT2, _SQRT3 = math.sqrt(0.5), math.sqrt(1.0 / 3.0)
WIDTH_DIRECTIONS = np.array(
    [
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [_SQRT2, _SQRT2, 0.0],
        [_SQRT2, -_SQRT2, 0.0],
        [_SQRT2, 0.0, _SQRT2],
        [_SQRT2, 0.0, -_SQRT2],
        [0.0, _SQRT2, _SQRT2],
        [0.0, _SQRT2, -_SQRT2],
        [_SQRT3, _SQRT3, _SQRT3],
        [_SQRT3, _SQRT3, -_SQRT3],
        [_SQRT3, -_SQRT3, _SQRT3],
        [-_SQRT3, _SQRT3, _SQRT3],
    ]
)
"""(13, 3) unit directions of :func:`directional_widths`: the world axes, the face
diagonals and the body diagonals of the unit cube (one of each +-pair)."""


def directional_widths(points: np.ndarray) -> np.ndarray:
    """(13,) widths (shape units) of points (N, 3) along :data:`WIDTH_DIRECTIONS`: the
    range of ``x . d``, the same for the points, their hull and any surface with
    these vertices."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(x) == 0:
        raise ValueError("directional_widths: no points")
    projected = WIDTH_DIRECTIONS @ x.T  # (13, N): contiguous rows reduce fast
    return projected.max(axis=1) - projected.min(axis=1)


def may_be_translates(widths_a: Sequence[float], widths_b: Sequence[float], r: float) -> bool:
    """False when no translation maps a shape with :func:`directional_widths`
    ``widths_a`` within Hausdorff distance ``r`` of one with ``widths_b``; True
    otherwise (maybe). The relative slack of 1e-9 absorbs rounding, as below. (Fastest
    on tuples of floats: the relations stage asks it for every sibling pair.)"""
    gap = max([abs(x - y) for x, y in zip(widths_a, widths_b, strict=True)])
    return bool(gap <= 2.0 * r * (1.0 + 1e-9) + 1e-12)


def _fits_in(inner: HullMeasures, outer: HullMeasures, r: float) -> bool:
    """Whether ``inner``'s measures allow it inside ``outer`` grown by ``r``; a relative
    slack of 1e-9 absorbs rounding."""
    curvature = 2.0 * math.pi * outer.mean_width
    bounds = (
        (inner.mean_width, outer.mean_width + 2.0 * r),
        (inner.area, outer.area + 2.0 * curvature * r + 4.0 * math.pi * r**2),
        (
            inner.volume,
            outer.volume + outer.area * r + curvature * r**2 + 4.0 / 3.0 * math.pi * r**3,
        ),
    )
    return all(value <= bound * (1.0 + 1e-9) + 1e-12 for value, bound in bounds)


def _mean_width_3d(hull: ConvexHull) -> float:
    """Mean width of a 3-D hull: ``sum over edges of length x exterior angle / (4 pi)``.
    Each triangle edge is seen from its two facets; coplanar facets add nothing."""
    normals = hull.equations[:, :3]
    total = 0.0
    for slot in range(3):
        other = hull.neighbors[:, slot]
        # The edge opposite vertex `slot` of each simplex, counted from the lower index.
        mine = np.arange(len(other)) < other
        a = hull.simplices[mine, (slot + 1) % 3]
        b = hull.simplices[mine, (slot + 2) % 3]
        length = np.linalg.norm(hull.points.take(a, axis=0) - hull.points.take(b, axis=0), axis=1)
        cos = np.einsum("ij,ij->i", normals[mine], normals.take(other[mine], axis=0))
        total += float(np.sum(length * np.arccos(np.clip(cos, -1.0, 1.0))))
    return total / (4.0 * math.pi)


def _flat_measures(x: np.ndarray) -> HullMeasures:
    """Measures of a (nearly) flat or collinear centred point set, in its best plane."""
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    plane = x @ vt[:2].T
    try:
        polygon = ConvexHull(plane)
    except QhullError:  # collinear: a segment, mean width half its length
        length = float(np.ptp(x @ vt[0]))
        return HullMeasures(0.0, 0.0, length / 2.0)
    # In 2-D qhull's `volume` is the area and `area` the perimeter.
    return HullMeasures(0.0, 2.0 * float(polygon.volume), float(polygon.area) / 4.0)


def convex_hull(points: np.ndarray) -> ConvexHull | None:
    """qhull's 3-D convex hull of points (N, 3), or None when there are at most 4 points
    or they are flat or collinear to qhull's precision."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(x) <= 4:
        return None
    try:
        return ConvexHull(x)
    except QhullError:
        return None


def hull_points(points: np.ndarray, hull: ConvexHull | None = None) -> np.ndarray:
    """The vertices (H, 3) of the convex hull of points (N, 3), in qhull's order; all
    distinct points when the hull is flat or collinear, and all points when there
    are at most 4. ``hull``: their :func:`convex_hull` when the caller has it. The
    hull of a union is the hull of its parts' hull points, so a parent's hull
    never needs its children's full vertex arrays."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(x) <= 4:
        return x
    hull = hull if hull is not None else convex_hull(x)
    return x.take(hull.vertices, axis=0) if hull is not None else unique_rows(x)[0]


def hull_measures(vertices: np.ndarray) -> HullMeasures:
    """:class:`HullMeasures` of points (N, 3) (shape units)."""
    x = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(x) == 0:
        raise ValueError("hull_measures: no points")
    x = x - x.mean(axis=0)
    try:
        hull = ConvexHull(x)
    except QhullError:
        return _flat_measures(x)
    if hull.volume <= 1e-12 * max(float(np.ptp(x, axis=0).max()), 1e-300) ** 3:
        return _flat_measures(x)  # a sliver qhull accepted: flat to rounding
    return HullMeasures(float(hull.volume), float(hull.area), _mean_width_3d(hull))
