"""Copies among point sets and meshes: is one another moved by a rigid motion or a
mirror (a translation and a signed axis permutation, or a turn through the principal
axes), or by a given motion?

Furniture repeats parts: four legs, rows of slats, left and right arms mirrored
through the x = 0 plane. Two stages use that:

* boxes: a copy's minimum-volume box is the original's box moved the same way, so
  the box stage fits each distinct hull once (:class:`CopyIndex` over hull
  vertices) and copies get congruent boxes, not the boxes of two searches;
* symmetry: between copies of one part, a candidate motion pulled back onto the
  original has the same fitting error up to the copies' mismatch, measured once
  (:func:`partgraph.relations.features.prepare_siblings`; copies must also have
  corresponding triangles; :func:`moved_copy_mismatch` checks a motion a symmetry
  fit found, e.g. a turn of a round part).

The 48 signed permutations are tried first, and the sorted coordinate columns rule
out most of them before any point is matched. A set turned by any other motion (the
legs of a swivel base, 72 degrees apart) is found through its principal axes when
they are distinct (a spread of the variances of at least ``PRINCIPAL_GAP``): each of
the eight sign choices of the axes gives a rough motion, a least-squares fit on the
points it pairs makes it exact. Both sets, centred on their means, must match point
for point within ``COPY_TOLERANCE`` times their size, or ``COPY_FLOOR`` for small
sets (the rounding of OBJ coordinates); callers get the actual mismatch.
"""

from __future__ import annotations

from collections.abc import Iterator
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from partgraph.geometry.arrays import column_means, extents, row_norms
from partgraph.geometry.mesh import sorted_corners
from partgraph.geometry.rotation import signed_permutations
from partgraph.hierarchy import PartMesh

COPY_TOLERANCE = 1e-5
"""Largest vertex mismatch of a copy (centred coordinates), relative to the set's largest
extent: OBJ files hold about 6 decimals, so copies differ by their rounding (5e-7
shape units, 1e-5 of a part 5 cm long)."""

COPY_FLOOR = 2e-6
"""Smallest vertex mismatch allowed a copy whatever its size (shape units): each of two
copies' coordinates is rounded by up to 5e-7, so their vertices differ by up to ~1.7e-6
however small the part; without this floor, parts under a few centimetres (screws,
connectors) were never copies."""


def copy_limit(tolerance: float, extent: float) -> float:
    """Largest vertex mismatch (shape units) of a copy of a set of largest ``extent``."""
    return max(tolerance * extent, COPY_FLOOR)


PRINCIPAL_GAP = 1e-2
"""Smallest gap between two variances along the principal axes, relative to the largest,
for a turned copy to be sought through them (closer variances leave the axes
ill-defined: a round part, whose turned copies the signed permutations or the
symmetry search relate)."""

_SIGNED, _ = signed_permutations()
# The identity first: translated copies are the most common and cost one comparison.
_ORDER = np.argsort([0 if np.array_equal(m, np.eye(3)) else 1 for m in _SIGNED], kind="stable")
_SIGNED = _SIGNED[_ORDER]
# Each one's entries (row, column, sign), as plain ints: the column test below runs them all.
_SIGNED_ENTRIES = [
    tuple((int(i), int(j), int(m[i, j])) for i, j in zip(*np.nonzero(m), strict=True))
    for m in _SIGNED
]
_AXIS_SIGNS = np.array([np.diag([x, y, z]) for x in (1, -1) for y in (1, -1) for z in (1, -1)])


class _Entry:
    """A registered point set: centred points (H, 3), sorted radii (H,), a KD-tree, and
    optionally the triangles (F, 3) over the points."""

    def __init__(self, points: np.ndarray, value, faces: np.ndarray | None = None) -> None:
        self.mean = column_means(points)
        self.centred = points - self.mean
        self.faces = faces
        self.radii = np.sort(row_norms(self.centred))
        self.scale = float(extents(points).max())
        self.value = value
        self._tree: cKDTree | None = None

    # Lazily: most queries fail on the radii first.
    @cached_property
    def columns(self) -> np.ndarray:
        """Each coordinate's values, sorted: a signed permutation permutes (and negates)
        these columns, so they rule out most permutations before any point query."""
        return np.sort(self.centred, axis=0)

    @cached_property
    def order(self) -> np.ndarray:
        """(H,) the rows of the centred points in lexicographic order."""
        return np.lexsort(self.centred.T[::-1])

    @cached_property
    def principal(self) -> tuple[np.ndarray, np.ndarray]:
        """Variances (3,) ascending and principal axes (3, 3) (columns) of the points."""
        return np.linalg.eigh(self.centred.T @ self.centred / len(self.centred))

    @cached_property
    def sorted_rows(self) -> np.ndarray:
        """(H, 3) the centred points in lexicographic order."""
        return self.centred.take(self.order, axis=0)

    @cached_property
    def sweep(self) -> np.ndarray:
        """(H,) the rows of the centred points in :func:`_sweep_order`."""
        return _sweep_order(self.centred)

    @cached_property
    def swept_rows(self) -> np.ndarray:
        """(H, 3) the centred points in :func:`_sweep_order`."""
        return self.centred.take(self.sweep, axis=0)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.centred)
        return self._tree


def copy_transform(
    source: np.ndarray, target: np.ndarray, tolerance: float = COPY_TOLERANCE
) -> np.ndarray | None:
    """The orthogonal P (3, 3) (a signed permutation when one fits) with ``target -
    mean(target)`` equal to ``(source - mean(source)) @ P.T`` as point sets (each
    point within ``tolerance`` x the largest extent of a point of the other), or None.
    ``source`` (H, 3) and ``target`` (H', 3) are point sets in any order."""
    index = CopyIndex(tolerance)
    index.add(source, None)
    found = index.find(target)
    return None if found is None else found[0]


def moved_copy_mismatch(
    source: PartMesh,
    target: PartMesh,
    matrix: np.ndarray,
    translation: np.ndarray,
    tolerance: float = COPY_TOLERANCE,
) -> float | None:
    """The largest vertex mismatch (shape units) when ``x -> M x + t`` carries
    ``source``'s surface onto ``target``'s: the moved vertices match the target's one
    to one within ``tolerance`` x the source's largest extent, and the triangles
    correspond through that matching (any motion, not only the signed permutations
    :class:`CopyIndex` tries); None otherwise."""
    if source.vertices.shape != target.vertices.shape or len(source.faces) != len(target.faces):
        return None
    query = _Entry(np.asarray(target.vertices, dtype=np.float64), None, target.faces)
    moved = source.vertices @ np.asarray(matrix).T + np.asarray(translation) - query.mean
    limit = copy_limit(tolerance, float(extents(source.vertices).max()))
    found = _correspondence(moved, query, limit)
    count = len(target.vertices)
    if found is None or not np.array_equal(
        _face_set(found[0][source.faces], count), _face_set(target.faces, count)
    ):
        return None
    return found[1]


def _face_set(faces: np.ndarray, vertex_count: int) -> np.ndarray:
    """Triangles (F, 3) over ``vertex_count`` vertices as a sorted array, one entry per
    triangle's set of vertices (winding ignored): equal arrays, equal triangle sets.
    Three indices below 2**21 make one int64 key (a 1-D sort, not a lexsort)."""
    rows = sorted_corners(faces)
    if vertex_count < 2**21:
        return np.sort((rows[:, 0] * vertex_count + rows[:, 1]) * vertex_count + rows[:, 2])
    return rows[np.lexsort(rows.T[::-1])]


def _matches(
    entry: _Entry, query: _Entry, tolerance: float
) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """Each (P, index, mismatch) with P as in :func:`copy_transform` taking ``entry``
    onto ``query`` (for each entry point the row of ``query`` it lands on, and the
    largest distance between matched points), the cheapest first. A symmetric set
    has several: a box's corners match under 8 signed permutations, and only some
    carry its triangles onto the copy's (a mirrored copy's diagonals run the other
    way under a translation)."""
    if query.centred.shape != entry.centred.shape or len(query.centred) == 0:
        return
    limit = copy_limit(tolerance, entry.scale)
    # Distances to the mean do not change under any of the candidate motions.
    if np.abs(query.radii - entry.radii).max() > limit:
        return
    in_order = query.centred - entry.centred
    matched = bool(np.abs(in_order).max() <= limit)  # translated, vertices in the same order
    if matched:
        yield np.eye(3), np.arange(len(query.centred)), _largest(in_order)
    # can[s][i, j]: query coordinate i can be s x entry coordinate j, s = +1, -1 (a turn
    # by 45 degrees, which no signed permutation makes, fails here for all of them).
    q, e = query.columns, entry.columns  # column by column (see partgraph.geometry.arrays)
    same = [[np.abs(q[:, i] - e[:, j]).max() <= limit for j in range(3)] for i in range(3)]
    flipped = [[np.abs(q[:, i] + e[::-1, j]).max() <= limit for j in range(3)] for i in range(3)]
    can = {1: same, -1: flipped}
    # _SIGNED[0] is the identity, already yielded for vertices in the same order.
    for k in range(1 if matched else 0, len(_SIGNED)):
        if not all(can[sign][i][j] for i, j, sign in _SIGNED_ENTRIES[k]):
            continue
        matrix = _SIGNED[k]
        found = _correspondence(entry.centred @ matrix.T, query, limit)
        if found is not None:
            matched = True
            yield matrix.copy(), *found
    if not matched:
        yield from _principal_matches(entry, query, limit)


def _principal_matches(
    entry: _Entry, query: _Entry, limit: float
) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """:func:`_matches` for any motion, through the principal axes (module docstring):
    nothing when the axes are too close to tell apart or no motion matches."""
    values, frame = entry.principal
    query_values, query_frame = query.principal
    spread = float(values[-1])
    # Moving each point by at most `limit` changes each variance by at most about
    # 2 x radius x limit.
    slack = 4.0 * float(entry.radii[-1]) * limit
    if spread <= 0.0 or np.diff(values).min() < PRINCIPAL_GAP * spread:
        return
    if np.abs(values - query_values).max() > slack:
        return
    rough_limit = 1e-2 * max(entry.scale, 1e-300)
    for signs in _AXIS_SIGNS:
        rough = query_frame @ signs @ frame.T
        gap, index = query.tree.query(entry.centred @ rough.T, distance_upper_bound=rough_limit)
        if gap.max() > rough_limit or len(np.unique(index)) != len(index):
            continue
        # The orthogonal M (of rough's handedness) that best maps the pairs found.
        u, _, vt = np.linalg.svd(entry.centred.T @ query.centred[index])
        turn = vt.T @ u.T
        if np.linalg.det(turn) * np.linalg.det(rough) < 0:
            turn = vt.T @ np.diag([1.0, 1.0, -1.0]) @ u.T
        found = _correspondence(entry.centred @ turn.T, query, limit)
        if found is not None:
            yield turn, *found


def _correspondence(
    moved: np.ndarray, query: _Entry, limit: float
) -> tuple[np.ndarray, float] | None:
    """(index, mismatch): for each moved point (H, 3) the row of ``query`` within
    ``limit`` of it, and the largest such distance, when the two sets match one to
    one; else None. Both sorted along a sweep first, where a few rows out of line
    are paired among themselves (:func:`_swept_correspondence`); then
    lexicographically (each coordinate within ``limit``: copies whose coordinates
    round alike line up); then nearest neighbours both ways."""
    found = _swept_correspondence(moved, query, limit)
    if found is not None:
        return found
    order = np.lexsort(moved.T[::-1])
    gaps = np.abs(moved.take(order, axis=0) - query.sorted_rows)
    if gaps.max() <= limit:
        index = np.empty(len(moved), dtype=np.int64)
        index[order] = query.order
        return index, _largest(gaps)
    gap, index = query.tree.query(moved, distance_upper_bound=2 * limit)
    if gap.max() > limit:
        return None
    # Every query row hit once: one to one, so no row is left unmatched. Otherwise
    # (near-duplicate vertices) both ways, so a duplicate cannot hide an unmatched one.
    if np.bincount(index, minlength=len(query.centred)).max() > 1:
        if cKDTree(moved).query(query.centred, distance_upper_bound=2 * limit)[0].max() > limit:
            return None
    return index, float(gap.max())


SWAPPED_ROWS = 128
"""Most rows out of line in sweep order that :func:`_swept_correspondence` pairs among
themselves (all against all); more go to the nearest-neighbour search."""


def _swept_correspondence(
    moved: np.ndarray, query: _Entry, limit: float
) -> tuple[np.ndarray, float] | None:
    """:func:`_correspondence` without a search, when the sets match row for row in
    :func:`_sweep_order`, each pair within ``limit`` (distance, as the search's),
    except at most ``SWAPPED_ROWS`` rows (near ties along the sweep that rounding
    reordered), which must then pair one to one among themselves; None otherwise
    (not a copy, or too many rows out of line: the search decides)."""
    order = _sweep_order(moved)
    rows, targets = moved.take(order, axis=0), query.swept_rows
    distances = _lengths(rows - targets)
    off = np.flatnonzero(distances > limit)
    if len(off) > SWAPPED_ROWS:
        return None
    partner = np.arange(len(rows))
    if len(off):
        close = _lengths(rows[off, None, :] - targets[None, off, :]) <= limit
        if (close.sum(axis=0) != 1).any() or (close.sum(axis=1) != 1).any():
            return None
        partner[off] = off[close.argmax(axis=1)]
        distances[off] = _lengths(rows[off] - targets[partner[off]])
    index = np.empty(len(moved), dtype=np.int64)
    index[order] = query.sweep[partner]
    return index, float(distances.max())


_SWEEP = (1.0, 0.7548776662466927, 0.5698402909980532)
"""A direction with no rational relation between its components (powers of the plastic
number): a mesh's vertices on a grid share x, y or z values by the thousand, but
almost never a value along this."""


def _sweep_order(points: np.ndarray) -> np.ndarray:
    """(H,) the rows of points (H, 3) in order along :data:`_SWEEP`. Copies' vertices
    line up in this order: rounding moves a vertex by ~1e-7 of the part, which swaps
    it only with one as close along the sweep, where a lexicographic order swaps
    every pair of rows that tie in x (a column of a grid). Written out per
    coordinate, so the keys are the same floats on every machine."""
    x, y, z = _SWEEP
    keys = points[:, 0] * x + points[:, 1] * y + points[:, 2] * z
    return np.argsort(keys, kind="stable")


def _lengths(differences: np.ndarray) -> np.ndarray:
    """(...) the lengths (shape units) of difference vectors (..., 3)."""
    return np.sqrt(np.einsum("...j,...j->...", differences, differences))


def _largest(differences: np.ndarray) -> float:
    """The largest length (shape units) among difference vectors (H, 3)."""
    return float(_lengths(differences).max())


class CopyIndex:
    """Point sets (or meshes) seen so far, each with a value (e.g. its fitted box),
    looked up by copy: :meth:`find` returns (P, t, value, mismatch) of the first
    registered set that the query is a copy of (``query = P registered + t``, see
    :func:`copy_transform`; with faces, the triangles must correspond too; mismatch:
    the largest distance between matched centred points, shape units), or None."""

    def __init__(self, tolerance: float = COPY_TOLERANCE) -> None:
        self.tolerance = tolerance
        self._by_size: dict[tuple[int, int], list[_Entry | tuple]] = {}

    def add(self, points: np.ndarray, value, faces: np.ndarray | None = None) -> None:
        # Kept raw until a query of the same size comes: most sets never get one.
        self._by_size.setdefault(_size(points, faces), []).append((points, value, faces))

    def find(self, points: np.ndarray, faces: np.ndarray | None = None):
        entries = self._by_size.get(_size(points, faces), [])
        if not entries:
            return None
        query = _Entry(np.asarray(points, dtype=np.float64), None, faces)
        wanted = None  # the query's face set, once a vertex match needs it
        for k, entry in enumerate(entries):
            if isinstance(entry, tuple):
                entry = entries[k] = _Entry(np.asarray(entry[0], dtype=np.float64), *entry[1:])
            for matrix, index, mismatch in _matches(entry, query, self.tolerance):
                if faces is not None:
                    if wanted is None:
                        wanted = _face_set(faces, len(points))
                    if not np.array_equal(_face_set(index[entry.faces], len(points)), wanted):
                        continue  # the vertices match, the triangles do not: try the next
                return matrix, query.mean - matrix @ entry.mean, entry.value, mismatch
        return None


def _size(points: np.ndarray, faces: np.ndarray | None) -> tuple[int, int]:
    return len(points), -1 if faces is None else len(faces)
