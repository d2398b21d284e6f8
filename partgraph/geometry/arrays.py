"""Reductions over point arrays (N, 3), column by column.

numpy reduces a C-ordered (N, 3) array along its short axis, or along its long axis
three columns at once, 10-15x slower than it runs three passes over single columns
(30k points: ``np.linalg.norm(x, axis=1)`` 2 ms, ``np.ptp(x, axis=0)`` 2.4 ms, against
0.15 ms each by columns). These give the same floats as the numpy calls they name,
so outputs do not move.
"""

from __future__ import annotations

import numpy as np


def row_norms(vectors: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """(N,) length of each row of ``vectors`` (N, 3), less ``origin`` (3,) when given:
    the floats of ``np.linalg.norm(vectors - origin, axis=1)`` (the squares added left
    to right, as its reduction of three adds them)."""
    columns = (vectors[:, k] for k in range(3))
    if origin is not None:
        o = np.asarray(origin, dtype=np.float64).tolist()
        columns = (column - o[k] for k, column in enumerate(columns))
    x, y, z = (np.multiply(c, c) for c in columns)
    x += y
    x += z
    return np.sqrt(x, out=x)


def extents(points: np.ndarray) -> np.ndarray:
    """(3,) largest minus smallest coordinate of points (N, 3), N >= 1, per axis:
    ``np.ptp(points, axis=0)``."""
    return np.array([float(np.ptp(points[:, k])) for k in range(3)])


def column_means(points: np.ndarray) -> np.ndarray:
    """(3,) mean of points (N, 3), N >= 1: the floats of ``points.mean(axis=0)``, whose
    outer-axis sum adds the rows in order (a running sum; a single column's ``sum``
    adds pairwise, to other floats)."""
    return np.array([float(np.cumsum(points[:, k])[-1]) for k in range(3)]) / len(points)
