"""Chamfer distances between point clouds, as full matrices computed in chunks (torch).

Two reductions are pinned here and used everywhere in the metrics:

* ``squared`` (the point-cloud generation literature, Achlioptas et al. 2018, Yang et
  al. 2019): ``mean_a min_b |a - b|^2 + mean_b min_a |a - b|^2`` (sum of the two means);
* ``euclidean`` (non-squared, the StructureNet paper's E_P / quality / coverage):
  ``(mean_a min_b |a - b| + mean_b min_a |a - b|) / 2`` (average of the two means), so a
  pair of shapes inside the unit sphere has a value in [0, 2].

Both come out of one pass: a nearest-neighbour minimum of squared distances is also the
square of the non-squared minimum (sqrt is monotone), so each block of squared distances
is reduced once and both matrices are filled from the same minima.

A block of ``ca x cb`` shape pairs is reduced over both point axes by
:func:`partgraph_model.ops.nearest.block_minima`: its squared distances come out of one
GEMM of 5-vectors (the norms folded in), a tile of at most CPU_TILE_ELEMENTS at a time on
a CPU (so both minima are taken while it is in cache) and the whole block on a GPU. The
block size is chosen so that ``ca * cb * P * Q`` stays under ``max_elements``. Runs on
whatever device the points are moved to (CPU or CUDA).

``backend="auto"`` takes the GEMM blocks on CPU too: on two cores they measured 2 to 4
times faster per pair than the exact KD-tree search (scipy ``cKDTree``, one tree a cloud,
each query's points spread over threads; bench/eval_metrics.py), which stays selectable.
The exception: torch's two threads can stall when other work loads the cores, where the
KD-tree's do not (one such run measured the GEMM 1.5 times slower). Both give the same
distances (the KD-tree in float64, the GEMM to float32 rounding).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from partgraph_model.ops.nearest import block_minima, exact_squared_distances, reduce_chamfer
from partgraph_model.runs.device import resolve_device

DEFAULT_MAX_ELEMENTS = 1 << 25
"""Squared distances held at once by one block (128 MiB in float32)."""

CPU_TILE_ELEMENTS = 1 << 20
"""Squared distances a CPU makes at once within a block (4 MiB in float32: a tile stays
in cache while both minima are taken; smaller tiles lose more to per-call overhead than
they gain); a GPU makes the whole block at once."""


@dataclass(frozen=True)
class ChamferMatrices:
    """Both reductions of the chamfer distance, each (A, B) float64 numpy, row i = cloud i
    of the first set, column j = cloud j of the second (see the module docstring)."""

    squared: np.ndarray
    euclidean: np.ndarray


def _as_clouds(points: np.ndarray | Tensor, what: str) -> Tensor:
    t = torch.as_tensor(points)
    if t.ndim != 3 or t.shape[2] != 3 or t.shape[1] == 0:
        raise ValueError(
            f"{what}: expected point clouds (N, P, 3) with P > 0, got {tuple(t.shape)}"
        )
    if not torch.isfinite(t).all():
        raise ValueError(f"{what}: point clouds contain non-finite values")
    return t


def _reduce(a_to_b: Tensor, b_to_a: Tensor) -> tuple[Tensor, Tensor]:
    """Per-point squared minima (..., P), (..., Q) -> (squared, euclidean) chamfer (...,)."""
    squared = reduce_chamfer(a_to_b, b_to_a)
    return squared, reduce_chamfer(a_to_b, b_to_a, squared=False, reduction="mean")


def block_shape(p: int, q: int, max_elements: int, rows: int, cols: int) -> tuple[int, int]:
    """Rows and columns of shape pairs per block so ``ca * cb * p * q <= max_elements``
    (at least one pair), squarish so both clouds' norms are reused."""
    pairs = max(1, max_elements // (p * q))
    side = max(1, int(np.sqrt(pairs)))
    ca = min(rows, side)
    cb = min(cols, max(1, pairs // ca))
    return ca, cb


BACKENDS = ("auto", "gemm", "kdtree")


def _symmetrize(m: ChamferMatrices) -> ChamferMatrices:
    """Mirror the upper triangle onto the lower one; zero diagonal."""
    n = m.squared.shape[0]
    upper = np.triu(np.ones((n, n), dtype=bool), 1)
    out = []
    for x in (m.squared, m.euclidean):
        x = np.where(upper, x, x.T)
        np.fill_diagonal(x, 0.0)
        out.append(x)
    return ChamferMatrices(*out)


def _gemm_matrices(
    ta: Tensor,
    tb: Tensor,
    symmetric: bool,
    max_elements: int,
    progress: Callable[[int], None] | None,
) -> ChamferMatrices:
    n_a, n_b = ta.shape[0], tb.shape[0]
    tile = min(max_elements, CPU_TILE_ELEMENTS) if ta.device.type == "cpu" else max_elements
    squared = np.zeros((n_a, n_b))
    euclidean = np.zeros((n_a, n_b))
    ca, cb = block_shape(ta.shape[1], tb.shape[1], max_elements, n_a, n_b)
    if symmetric:
        ca = cb = min(ca, cb)  # square blocks tile the upper triangle exactly
    with torch.no_grad():
        for i in range(0, n_a, ca):
            for j in range(i if symmetric else 0, n_b, cb):
                sq, eu = _reduce(*block_minima(ta[i : i + ca], tb[j : j + cb], tile))
                rows, cols = sq.shape
                squared[i : i + rows, j : j + cols] = sq.double().cpu().numpy()
                euclidean[i : i + rows, j : j + cols] = eu.double().cpu().numpy()
                if progress is not None:
                    diagonal = symmetric and i == j  # counts its upper triangle only
                    progress(rows * (rows + 1) // 2 if diagonal else rows * cols)
    return ChamferMatrices(squared, euclidean)


def _kdtree_matrices(
    a: np.ndarray,
    b: np.ndarray,
    symmetric: bool,
    threads: int,
    progress: Callable[[int], None] | None,
) -> ChamferMatrices:
    trees_b = [cKDTree(x) for x in b]
    trees_a = trees_b if symmetric else [cKDTree(x) for x in a]
    n_a, n_b = len(a), len(b)
    squared = np.zeros((n_a, n_b))
    euclidean = np.zeros((n_a, n_b))
    for i in range(n_a):
        for j in range(i if symmetric else 0, n_b):
            # scipy splits each query's points over ``threads`` native threads.
            d1 = trees_b[j].query(a[i], workers=threads)[0]
            d2 = trees_a[i].query(b[j], workers=threads)[0]
            sq, eu = _reduce(torch.from_numpy(d1 * d1), torch.from_numpy(d2 * d2))
            squared[i, j], euclidean[i, j] = float(sq), float(eu)
        if progress is not None:
            progress(n_b - i if symmetric else n_b)
    return ChamferMatrices(squared, euclidean)


def chamfer_matrices(
    a: np.ndarray | Tensor,
    b: np.ndarray | Tensor | None = None,
    device: str | torch.device | None = None,
    dtype: torch.dtype = torch.float32,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
    progress: Callable[[int], None] | None = None,
    backend: str = "auto",
    threads: int | None = None,
) -> ChamferMatrices:
    """Chamfer distances between every cloud of ``a`` (A, P, 3) and every cloud of ``b``
    (B, Q, 3), or of ``a`` with itself when ``b`` is None (then only the upper triangle is
    computed and mirrored; the diagonal is 0).

    ``backend``: ``gemm`` (dense blocks on ``device``; ``dtype`` float32 is accurate to
    ~1e-6 absolute on squared distances of unit-scale clouds, float64 for reference
    values), ``kdtree`` (exact, float64, CPU, ``threads`` workers, default all cores) or
    ``auto`` (``gemm``; module docstring). ``progress`` is called with the
    number of shape pairs finished after each block or row.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown chamfer backend {backend!r}; expected one of {BACKENDS}")
    dev = resolve_device(device)
    ta = _as_clouds(a, "first set")
    symmetric = b is None
    tb = ta if symmetric else _as_clouds(b, "second set")
    if backend == "auto":
        backend = "gemm"
    if backend == "kdtree":
        na, nb = ta.double().cpu().numpy(), tb.double().cpu().numpy()
        threads = threads or os.cpu_count() or 1
        out = _kdtree_matrices(na, nb, symmetric, threads, progress)
    else:
        ta, tb = ta.to(device=dev, dtype=dtype), tb.to(device=dev, dtype=dtype)
        out = _gemm_matrices(ta, tb, symmetric, max_elements, progress)
    return _symmetrize(out) if symmetric else out


def chamfer_pair(a: np.ndarray | Tensor, b: np.ndarray | Tensor) -> tuple[float, float]:
    """(squared, euclidean) chamfer of two clouds (P, 3), (Q, 3), in float64 by direct
    differences (no norm expansion): the reference the matrix code is tested against."""
    ta = torch.as_tensor(a, dtype=torch.float64)
    tb = torch.as_tensor(b, dtype=torch.float64)
    d = exact_squared_distances(ta, tb)
    sq, eu = _reduce(d.amin(1), d.amin(0))
    return float(sq), float(eu)
