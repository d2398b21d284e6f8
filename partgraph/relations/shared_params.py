"""StructureNet params of symmetry fits shared between copies, many pairs at once.

A row of 112 slats has 6,216 sibling pairs, nearly all of them in a relative position
an earlier pair was in: their fits come from that pair's (``fit_copies``), and what
is left to do for each is arithmetic on 3-vectors, ``S = C_a G C_a^-1`` and the
params of S. Done one pair at a time in Python floats it costs tens of microseconds
a pair; :func:`shared_params` does it for a whole parent's pending fits with array
operations instead, a few microseconds a pair.

The values are the same floats as the one-pair code
(:func:`~partgraph.relations.symmetry.motion_of_pair`, then
:func:`~partgraph.relations.symmetry.params_of_motion`), not merely close: every sum
and product is written out in the same order on float64 arrays (numpy's element-wise
operations round like Python's floats), and the transcendental functions (atan2, tan) are Python's
``math`` functions on each element.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from partgraph.relations.symmetry import PendingParams, motion_of_pair, params_of_motion

SMALL_BATCH = 16
"""Pending fits of one type below this many are computed one at a time (array
operations cost more than the floats there)."""


def shared_params(pending: Sequence[PendingParams]) -> list[tuple[float, ...]]:
    """The StructureNet params of each pending fit (docs/format.md 2.4.1), in order."""
    groups: dict[str, list[int]] = {}
    for k, p in enumerate(pending):
        groups.setdefault(p.kind, []).append(k)
    out: list[tuple[float, ...]] = [()] * len(pending)
    for kind, rows in groups.items():
        group = [pending[k] for k in rows]
        if len(group) < SMALL_BATCH:
            values = [_one(p) for p in group]
        else:
            values = list(map(tuple, _many(kind, group).tolist()))
        for k, v in zip(rows, values, strict=True):
            out[k] = v
    return out


# ---------------------------------------------------------------------------
# One at a time (plain floats)


def _one(p: PendingParams) -> tuple[float, ...]:
    floats = (p.g_matrix.tolist(), p.g_translation.tolist())
    matrix, translation = motion_of_pair((p.p_a.tolist(), p.t_a.tolist()), floats)
    ca, cb = tuple(p.centroid_a.tolist()), tuple(p.centroid_b.tolist())
    return params_of_motion(p.kind, matrix, translation, ca, cb)


# ---------------------------------------------------------------------------
# Many at once: (K, 3) vectors and (K, 3, 3) matrices (rows), in vec3's order of operations


def _dot(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Dot products along the last axis (..., 3) -> (...)."""
    return (p[..., 0] * q[..., 0] + p[..., 1] * q[..., 1]) + p[..., 2] * q[..., 2]


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (m[:, :, 0] * p[:, None, 0] + m[:, :, 1] * p[:, None, 1]) + m[:, :, 2] * p[:, None, 2]


def _matmul(m: np.ndarray, n: np.ndarray) -> np.ndarray:
    return (m[:, :, 0, None] * n[:, None, 0, :] + m[:, :, 1, None] * n[:, None, 1, :]) + m[
        :, :, 2, None
    ] * n[:, None, 2, :]


def _cross(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            p[:, 1] * q[:, 2] - p[:, 2] * q[:, 1],
            p[:, 2] * q[:, 0] - p[:, 0] * q[:, 2],
            p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0],
        ],
        axis=1,
    )


def _many(kind: str, group: Sequence[PendingParams]) -> np.ndarray:
    """(K, 3 | 6 | 7) params of K pending fits of one ``kind``."""
    # np.array, not np.stack: a third of the cost for thousands of small arrays.
    p_a = np.array([p.p_a for p in group])
    t_a = np.array([p.t_a for p in group])
    g_matrix = np.array([p.g_matrix for p in group])
    g_translation = np.array([p.g_translation for p in group])
    # S = C_a G C_a^-1: M = P G P^T, t = P g + t_a - M t_a.
    matrix = _matmul(_matmul(p_a, g_matrix), p_a.transpose(0, 2, 1))
    translation = (_apply(p_a, g_translation) + t_a) - _apply(matrix, t_a)
    if kind == "TRANS_SYM":
        return translation + 0.0
    ca = np.array([p.centroid_a for p in group])
    cb = np.array([p.centroid_b for p in group])
    mid = (ca + cb) * 0.5
    if kind == "REF_SYM":
        return _reflection_params(matrix, translation, ca, cb, mid) + 0.0
    return _rotation_params(matrix, translation, mid) + 0.0


def _reflection_params(
    matrix: np.ndarray, t: np.ndarray, ca: np.ndarray, cb: np.ndarray, mid: np.ndarray
) -> np.ndarray:
    """(K, 6) plane point and normal (:func:`params_of_motion` of REF_SYM)."""
    # I - M = 2 n n^T: n is its longest column (the first on a tie), normalised.
    columns = (np.eye(3) - matrix).transpose(0, 2, 1)  # [k, column, row]
    lengths = _dot(columns, columns)
    best = np.argmax(lengths, axis=1)
    rows = np.arange(len(matrix))
    n = columns[rows, best] * (1.0 / np.sqrt(lengths[rows, best]))[:, None]
    # Oriented from a to b; between coincident centroids, by its largest component.
    largest = n[rows, np.argmax(np.abs(n), axis=1)]
    coincident = np.all(np.abs(ca - cb) <= 1e-8 + 1e-5 * np.abs(cb), axis=1)
    flip = (_dot(n, cb - ca) < 0) | ((largest < 0) & coincident)
    n = np.where(flip[:, None], n * -1.0, n)
    offset = _dot(t, n) / 2.0
    point = mid - n * (_dot(n, mid) - offset)[:, None]
    return np.concatenate([point, n], axis=1)


def _rotation_params(matrix: np.ndarray, t: np.ndarray, mid: np.ndarray) -> np.ndarray:
    """(K, 7) pivot, axis and angle (:func:`params_of_motion` of ROT_SYM)."""
    m = matrix
    w = np.stack(
        [m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], axis=1
    )
    cos = np.minimum(np.maximum(((m[:, 0, 0] + m[:, 1, 1]) + m[:, 2, 2] - 1.0) / 2.0, -1.0), 1.0)
    sin = np.sqrt(_dot(w, w)) / 2.0
    angle = np.array([math.atan2(s, c) for s, c in zip(sin.tolist(), cos.tolist(), strict=True)])
    turned = sin > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):  # the other rows are replaced below
        axis = w * (1.0 / (2.0 * sin))[:, None]
    still = ~turned & (cos > 0)
    axis[still], angle[still] = (0.0, 0.0, 1.0), 0.0
    half = ~turned & ~(cos > 0)
    if half.any():
        axis[half], angle[half] = _half_turn_axes(m[half], cos[half]), math.pi
    across = t - axis * _dot(t, axis)[:, None]
    cot = np.array([1.0 / math.tan(x / 2.0) if x > 1e-9 else 0.0 for x in angle.tolist()])
    pivot = (across + _cross(axis, across) * cot[:, None]) * 0.5
    pivot = pivot + axis * _dot(mid - pivot, axis)[:, None]
    return np.concatenate([pivot, axis, angle[:, None]], axis=1)


def _half_turn_axes(m: np.ndarray, cos: np.ndarray) -> np.ndarray:
    """(K, 3) unit axes of half-turns (K, 3, 3) (``axis_angle_of``'s branch at angle pi):
    the longest column of the symmetric part minus cos I, its largest component positive."""
    xy, xz, yz = (
        (m[:, 0, 1] + m[:, 1, 0]) / 2.0,
        (m[:, 0, 2] + m[:, 2, 0]) / 2.0,
        (m[:, 1, 2] + m[:, 2, 1]) / 2.0,
    )
    columns = np.stack(  # [k, column, component]
        [
            np.stack([m[:, 0, 0] - cos, xy, xz], axis=1),
            np.stack([xy, m[:, 1, 1] - cos, yz], axis=1),
            np.stack([xz, yz, m[:, 2, 2] - cos], axis=1),
        ],
        axis=1,
    )
    lengths = _dot(columns, columns)
    rows = np.arange(len(m))
    best = np.argmax(lengths, axis=1)
    axis = columns[rows, best] * (1.0 / np.sqrt(lengths[rows, best]))[:, None]
    lead = axis[rows, np.argmax(np.abs(axis), axis=1)]
    return np.where((lead > 0)[:, None], axis, axis * -1.0)
