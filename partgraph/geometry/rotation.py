"""Rotations in numpy: quaternions, axis-angle (Rodrigues), signed permutations, frames.

Conventions (shared with the torch counterparts in :mod:`partgraph_model.ops.rotation`):

* a rotation matrix R (3, 3) acts on column vectors, ``x' = R x``; its columns are the
  rotated coordinate axes (a box's xdir, ydir, zdir); proper rotations have det +1;
* quaternions are unit 4-vectors in the order (w, x, y, z), scalar first: the order of
  the model's 10-float box (docs/format.md, section 2.12). q and -q are the same
  rotation; conversions to a quaternion return the one with w >= 0;
* angles are in radians, right-hand rule about the axis;
* a frame is a rotation matrix whose columns are chosen axes (principal axes, box axes).

Functions take single arrays or batches with leading dimensions ``...`` where stated.
Written boxes, relations and fixtures depend on the last bit of these formulas
(evaluation order included): change one only with a byte comparison of a dataset
build and of the generated fixtures before and after.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from partgraph.geometry import vec3

# ---------------------------------------------------------------------------
# Vectors and frames


def unit_vector(vector: np.ndarray) -> np.ndarray:
    """``vector`` (n,) divided by its length; ValueError when that is below 1e-12 or not
    finite (a zero direction read from a file)."""
    v = np.asarray(vector, dtype=np.float64)
    length = np.linalg.norm(v)
    if not np.isfinite(length) or length < 1e-12:
        raise ValueError(f"cannot normalise a zero or non-finite vector {v!r}")
    return v / length


def orthonormal_frame(xdir: np.ndarray, ydir: np.ndarray | None = None) -> np.ndarray:
    """Right-handed frame (3, 3), columns x, y, z = x × y, from directions (3,).

    x is ``xdir`` normalised; y is the part of ``ydir`` orthogonal to x (Gram-Schmidt,
    so slightly non-orthogonal box axes read from files still give a rotation), or,
    without ``ydir``, that of the world axis least aligned with x. ValueError when
    ``xdir`` or the orthogonal part of ``ydir`` is shorter than 1e-12 or not finite.
    """
    x = unit_vector(xdir)
    if ydir is None:
        ydir = np.eye(3)[np.argmin(np.abs(x))]
    y = np.asarray(ydir, dtype=np.float64)
    y = unit_vector(y - x * np.dot(x, y))
    return np.stack([x, y, np.cross(x, y)], axis=1)


def right_handed(frame: np.ndarray) -> np.ndarray:
    """``frame`` (3, 3) orthogonal, with its third column negated when det < 0."""
    if np.linalg.det(frame) < 0:
        frame = frame.copy()
        frame[:, 2] = -frame[:, 2]
    return frame


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The orthogonal matrix U V^T nearest ``matrix`` (..., 3, 3) (SVD M = U S V^T),
    made right-handed (:func:`right_handed`) for a single (3, 3) matrix. Removes the
    rounding drift of products of many rotations."""
    u, _, vt = np.linalg.svd(matrix)
    nearest = u @ vt
    return right_handed(nearest) if nearest.ndim == 2 else nearest


def signed_axes_frame(
    xdir: np.ndarray, ydir: np.ndarray, *, tie_decimals: int | None
) -> np.ndarray:
    """Frame (3, 3) with columns x, y, x × y, each of ``xdir`` and ``ydir`` (3,)
    (orthonormal) negated unless its largest-magnitude component is positive.

    The one sign rule of the project's frames. ``tie_decimals``: magnitudes are rounded
    to that many decimals before the largest is picked, so components equal up to
    rounding count as tied and the first wins (box frames: the same box from
    differently rounded vertices gets the same signs); None compares the exact values
    (principal frames). The two differ only for axes with two components equal in
    magnitude to within 10**-tie_decimals.
    """
    pair = np.array([xdir, ydir], dtype=np.float64)  # (2, 3)
    magnitudes = np.abs(pair) if tie_decimals is None else np.round(np.abs(pair), tie_decimals)
    # Plain floats from here: numpy's per-call cost is most of the work on 3-vectors.
    x, y = (
        axis if axis[row.index(max(row))] > 0 else [-v for v in axis]
        for axis, row in zip(pair.tolist(), magnitudes.tolist(), strict=True)
    )
    z = vec3.cross(x, y)
    return np.array([[x[i], y[i], z[i]] for i in range(3)])


def principal_axes(centred: np.ndarray) -> np.ndarray:
    """Right-handed principal axes (3, 3) (columns, variance descending) of centred
    points (N, 3), from their SVD.

    The axes keep the signs the SVD gives them, except the third, negated when needed
    to make the frame right-handed; fewer than 3 points are completed by
    :func:`orthonormal_frame`. :func:`partgraph.geometry.obb.fit_obb` starts a search
    here and canonicalises only the box it ends with: signs decide its tie-breaks.
    For a frame with canonical signs use :func:`principal_frame`.
    """
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    frame = np.zeros((3, 3))
    frame[:, : len(vt)] = vt.T
    if len(vt) < 3:
        try:
            frame = orthonormal_frame(frame[:, 0], frame[:, 1] if len(vt) > 1 else None)
        except ValueError:  # the second axis is parallel to the first
            frame = orthonormal_frame(frame[:, 0])
    return right_handed(frame)


def principal_frame(covariance: np.ndarray) -> np.ndarray:
    """Right-handed frame (3, 3) of the eigenvectors of a covariance (3, 3), largest
    variance first, signed by :func:`signed_axes_frame` on exact magnitudes."""
    values, vectors = np.linalg.eigh(covariance)
    frame = vectors[:, np.argsort(values)[::-1]]
    return signed_axes_frame(frame[:, 0], frame[:, 1], tie_decimals=None)


# ---------------------------------------------------------------------------
# Quaternions


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) (w, x, y, z).

    Not normalised here (callers with raw 4-vectors normalise first, e.g. with
    :func:`unit_vector`): dividing by a norm of 1 +- 1 ulp would move the last bit.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    lead = tuple(range(q.ndim - 1))
    w, x, y, z = q.transpose(q.ndim - 1, *lead)  # (4, ...)
    entries = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    # np.array and transpose, not np.stack and moveaxis: fast for one quaternion.
    return np.array(entries).transpose(*(i + 1 for i in lead), 0).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) (w, x, y, z), w >= 0, of a rotation matrix (3, 3)."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd's method: branch on the largest diagonal term for stability.
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


# ---------------------------------------------------------------------------
# Axis-angle (Rodrigues)


def skew(vector: np.ndarray) -> np.ndarray:
    """Cross-product matrices K (..., 3, 3) of vectors (..., 3): ``K u = v × u``."""
    v = np.asarray(vector, dtype=np.float64)
    lead = tuple(range(v.ndim - 1))
    x, y, z = v.transpose(v.ndim - 1, *lead)  # (3, ...)
    zero = np.zeros(v.shape[:-1])
    entries = [zero, -z, y, z, zero, -x, -y, x, zero]
    # As in quaternion_to_matrix: np.array and transpose are fast for one vector.
    return np.array(entries).transpose(*(i + 1 for i in lead), 0).reshape(*v.shape[:-1], 3, 3)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays that broadcast, by components (np.cross costs
    ~30 us a call on small arrays, and the relation and box searches call it often)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def axis_angle_to_matrix(axis: np.ndarray, angle: float | np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) by ``angle`` radians about unit ``axis`` (right-hand rule),
    Rodrigues' formula R = I + sin(a) K + (1 - cos(a)) K²; ``axis`` (..., 3) and
    ``angle`` (scalar or array) broadcast against the axes' leading dimensions."""
    k = skew(axis)
    a = np.asarray(angle, dtype=np.float64)
    a = a[..., None, None] if a.ndim else a[()]  # a scalar broadcasts as it is
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def rotation_vector_to_matrix(rotation_vector: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) by the rotation vector (3,) (axis times angle in radians): the
    exponential map; the identity for a vector shorter than 1e-15."""
    angle = float(np.linalg.norm(rotation_vector))
    if angle < 1e-15:
        return np.eye(3)
    return axis_angle_to_matrix(rotation_vector / angle, angle)


def matrix_to_axis_angle(rotation: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis (3,) and angle in [0, pi] radians of a rotation matrix (3, 3).

    At angle 0 the axis is +z. At angle pi the axis sign is free; it is chosen with its
    largest component positive so the result is deterministic.
    """
    axis, angle = axis_angle_of(np.asarray(rotation, dtype=np.float64).tolist())
    return np.array(axis), angle


def axis_angle_of(m: vec3.Mat) -> tuple[vec3.Vec, float]:
    """:func:`matrix_to_axis_angle` of a rotation given as rows of floats (3x3), in
    plain floats (called once per symmetric sibling pair)."""
    w = (m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1])
    cos = min(max((m[0][0] + m[1][1] + m[2][2] - 1.0) / 2.0, -1.0), 1.0)
    sin = vec3.norm(w) / 2.0
    angle = math.atan2(sin, cos)
    if sin > 1e-6:
        return vec3.scale(w, 1.0 / (2.0 * sin)), angle
    if cos > 0:
        return (0.0, 0.0, 1.0), 0.0
    # Angle ~pi: the symmetric part is cos I + (1 - cos) u u^T, so every column of
    # sym - cos I is a multiple of u; the longest is the best conditioned. Written out
    # (half-turns are the commonest rotation between siblings).
    xy, xz, yz = (m[0][1] + m[1][0]) / 2.0, (m[0][2] + m[2][0]) / 2.0, (m[1][2] + m[2][1]) / 2.0
    outer = [
        [m[0][0] - cos, xy, xz],
        [xy, m[1][1] - cos, yz],
        [xz, yz, m[2][2] - cos],
    ]
    axis = vec3.unit(vec3.longest_column(outer))
    return (axis if axis[vec3.largest_component(axis)] > 0 else vec3.scale(axis, -1.0)), math.pi


def coordinate_rotation(axis: int, angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` radians about world axis ``axis`` (0, 1, 2 = x, y,
    z), entries cos and sin exactly (Rodrigues' formula rounds 1 - (1 - cos))."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = (axis + 1) % 3, (axis + 2) % 3
    rotation = np.eye(3)
    rotation[i, i], rotation[i, j], rotation[j, i], rotation[j, j] = c, -s, s, c
    return rotation


# ---------------------------------------------------------------------------
# Signed permutations (the symmetries of a box)


def signed_permutations() -> tuple[np.ndarray, np.ndarray]:
    """The 48 signed permutation matrices D (48, 3, 3) and their axis pairings
    (48, 3) ints: column i of D has its one non-zero entry, +-1, in row ``rows[i]``.

    Order: permutations ``rows`` in :func:`itertools.permutations` order of (0, 1, 2);
    within one, the column signs in :func:`itertools.product` order of (+1, -1), the
    first column's sign varying slowest.
    """
    mats, rows = [], []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            d = np.zeros((3, 3))
            d[list(perm), [0, 1, 2]] = signs
            mats.append(d)
            rows.append(perm)
    return np.array(mats), np.array(rows)


def proper_signed_permutations() -> np.ndarray:
    """The 24 signed permutation matrices with det +1 (24, 3, 3): the rotations that map
    a box onto itself, in the order of :func:`signed_permutations`."""
    mats, _ = signed_permutations()
    return mats[np.linalg.det(mats) > 0]
