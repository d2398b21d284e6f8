"""Copies among point sets: is one set another moved by a translation and a signed
axis permutation (a mirror or a quarter/half turn about the world axes)?

Furniture repeats parts: four legs, rows of slats, left and right arms mirrored
through the x = 0 plane. A copy's minimum-volume box is the original's box moved
the same way, so the box stage fits each distinct hull once and gives every copy
the moved frame (:class:`CopyIndex`); copies then get congruent boxes, not boxes of
two independent searches. Only the 48 signed permutations are tried: they cover
world-axis mirrors and quarter turns, and cost 48 nearest-neighbour queries at most.

Point sets here are small (convex hull vertices, H of a few hundred), and the test
is strict: both sets, centred on their means, match vertex for vertex within
``tolerance`` times their size in both directions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from partgraph.geometry.rotation import signed_permutations

COPY_TOLERANCE = 1e-9
"""Largest vertex mismatch of a copy, relative to the set's largest extent."""

_SIGNED, _ = signed_permutations()
# The identity first: translated copies are the most common and cost one comparison.
_ORDER = np.argsort([0 if np.array_equal(m, np.eye(3)) else 1 for m in _SIGNED], kind="stable")
_SIGNED = _SIGNED[_ORDER]


class _Entry:
    """A registered point set: centred points (H, 3), sorted radii (H,), a KD-tree."""

    def __init__(self, points: np.ndarray, value) -> None:
        self.centred = points - points.mean(axis=0)
        self.radii = np.sort(np.linalg.norm(self.centred, axis=1))
        self.scale = float(np.ptp(points, axis=0).max())
        self.value = value
        self._tree: cKDTree | None = None

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.centred)
        return self._tree


def copy_transform(
    source: np.ndarray, target: np.ndarray, tolerance: float = COPY_TOLERANCE
) -> np.ndarray | None:
    """The signed permutation P (3, 3) with ``target - mean(target)`` equal to
    ``(source - mean(source)) @ P.T`` as point sets (each point within ``tolerance``
    x the largest extent of a point of the other), or None. ``source`` (H, 3) and
    ``target`` (H', 3) are point sets in any order."""
    return _match(_Entry(np.asarray(source, dtype=np.float64), None), target, tolerance)


def _match(entry: _Entry, target: np.ndarray, tolerance: float) -> np.ndarray | None:
    points = np.asarray(target, dtype=np.float64)
    if points.shape != entry.centred.shape or len(points) == 0:
        return None
    centred = points - points.mean(axis=0)
    limit = tolerance * max(entry.scale, 1e-300)
    # Distances to the mean do not change under any of the candidate motions.
    if np.abs(np.sort(np.linalg.norm(centred, axis=1)) - entry.radii).max() > limit:
        return None
    back = cKDTree(centred)
    for matrix in _SIGNED:
        moved = entry.centred @ matrix.T
        if back.query(moved, distance_upper_bound=2 * limit)[0].max() > limit:
            continue
        # Both ways, so near-duplicate vertices cannot hide an unmatched one.
        if entry.tree.query(centred @ matrix, distance_upper_bound=2 * limit)[0].max() <= limit:
            return matrix.copy()
    return None


class CopyIndex:
    """Point sets seen so far, each with a value (e.g. its fitted box), looked up by
    copy: :meth:`find` returns (P, value) of the first registered set that the
    query is a copy of (:func:`copy_transform`), or None."""

    def __init__(self, tolerance: float = COPY_TOLERANCE) -> None:
        self.tolerance = tolerance
        self._by_size: dict[int, list[_Entry]] = {}

    def add(self, points: np.ndarray, value) -> None:
        entry = _Entry(np.asarray(points, dtype=np.float64), value)
        self._by_size.setdefault(len(entry.centred), []).append(entry)

    def find(self, points: np.ndarray):
        for entry in self._by_size.get(len(points), []):
            matrix = _match(entry, points, self.tolerance)
            if matrix is not None:
                return matrix, entry.value
        return None
