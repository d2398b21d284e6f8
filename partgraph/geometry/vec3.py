"""3-vectors and 3x3 matrices as plain Python floats (tuples, nested lists).

For code that runs once per sibling pair on a single vector or matrix (symmetry
params, motion keys): a numpy call on a 3-element array costs about a microsecond
of overhead, many times the arithmetic, while float arithmetic on tuples costs
tens of nanoseconds. Batched work stays in numpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

Vec = tuple[float, float, float]
Mat = Sequence[Sequence[float]]  # rows, e.g. ``ndarray.tolist()`` of a (3, 3) array


def add(p: Vec, q: Vec) -> Vec:
    return (p[0] + q[0], p[1] + q[1], p[2] + q[2])


def sub(p: Vec, q: Vec) -> Vec:
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def scale(p: Vec, s: float) -> Vec:
    return (p[0] * s, p[1] * s, p[2] * s)


def dot(p: Vec, q: Vec) -> float:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def cross(p: Vec, q: Vec) -> Vec:
    return (p[1] * q[2] - p[2] * q[1], p[2] * q[0] - p[0] * q[2], p[0] * q[1] - p[1] * q[0])


def norm(p: Vec) -> float:
    return math.sqrt(dot(p, p))


def unit(p: Vec) -> Vec:
    return scale(p, 1.0 / norm(p))


def largest_component(p: Vec) -> int:
    """Index of the component of largest magnitude (the first on a tie)."""
    best = 0
    for i in (1, 2):
        if abs(p[i]) > abs(p[best]):
            best = i
    return best


def longest_column(m: Mat) -> Vec:
    """The column of ``m`` (3x3 rows) with the largest squared length (the first on a
    tie): the best-conditioned multiple of u when every column is one (rank one)."""
    columns = [(m[0][c], m[1][c], m[2][c]) for c in range(3)]
    lengths = [dot(col, col) for col in columns]
    return columns[lengths.index(max(lengths))]


def transpose(m: Mat) -> tuple[Vec, Vec, Vec]:
    return ((m[0][0], m[1][0], m[2][0]), (m[0][1], m[1][1], m[2][1]), (m[0][2], m[1][2], m[2][2]))


def apply(m: Mat, p: Vec) -> Vec:
    """The product ``m p`` of a 3x3 matrix (rows) and a vector."""
    return (dot(m[0], p), dot(m[1], p), dot(m[2], p))


def matmul(m: Mat, n: Mat) -> tuple[Vec, Vec, Vec]:
    """The product ``m n`` of two 3x3 matrices (rows)."""
    (a, b, c), (d, e, f), (g, h, i) = n
    return tuple(  # type: ignore[return-value]
        [(x * a + y * d + z * g, x * b + y * e + z * h, x * c + y * f + z * i) for x, y, z in m]
    )
