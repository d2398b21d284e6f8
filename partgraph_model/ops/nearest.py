"""Squared distances, nearest neighbours and chamfer distances between point sets (torch).

Point sets are ``a`` (..., P, 3) and ``b`` (..., Q, 3) in the units of the shape; leading
dimensions broadcast. Squared distances are in squared units.

Distance matrices come from the expansion ``|a|^2 + |b|^2 - 2 a.b``: one batched matrix
product instead of a (..., P, Q, 3) difference tensor. It rounds to about 1e-7 (float32)
of the squared norms and can dip below 0, so it serves searches and gradient-free costs;
:func:`nearest` and :func:`chamfer` then recompute the distances of the chosen pairs from
differences, with gradients: the gradient of ``min`` over the full matrix (the assignment
is piecewise constant) without keeping the matrix for the backward pass.

Three summation orders of the expansion are kept, each where it defined existing bytes
(near-ties round differently, and the picked neighbour decides the recomputed value):

* :func:`squared_distances` sums the norms first (the box losses and matching costs);
* :func:`nearest_indices` adds ``|a|^2`` only for the search over ``a`` (the point-cloud
  losses), as it does not change the search over ``b``;
* :func:`block_minima` (the metrics' chamfer matrices) folds the norms into the product
  of 5-vectors ``[a, |a|^2, 1] . [-2b, 1, |b|^2]``, so a tile is one GEMM with no extra
  pass, reduced along both axes while it is in cache.
"""

from __future__ import annotations

import torch
from torch import Tensor

CHUNK_PAIRS = 16_000_000
"""Most point pairs a search holds at once (64 MB of float32 distances); the unit is one
(P, Q) matrix, so a single larger pair is searched whole."""

REDUCTIONS = ("sum", "mean")


def squared_norms(x: Tensor) -> Tensor:
    """(..., P, 3) -> (..., P) squared lengths."""
    return (x * x).sum(-1)


def _batch_shape(a: Tensor, b: Tensor) -> torch.Size:
    """The broadcast leading shape of (..., P, 3) and (..., Q, 3); ValueError naming the
    shapes when they are not point sets or do not broadcast."""
    if a.ndim < 2 or b.ndim < 2 or a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(
            f"point sets must be (..., P, 3) and (..., Q, 3), got {tuple(a.shape)} and"
            f" {tuple(b.shape)}"
        )
    try:
        return torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"batch sizes differ: {tuple(a.shape[:-2])} and {tuple(b.shape[:-2])}"
        ) from err


def _expand(x: Tensor, lead: torch.Size) -> Tensor:
    """(..., P, 3) -> (*lead, P, 3); ``x`` itself when it has that shape, so the autograd
    graph (and the order gradients accumulate in) is the same as without broadcasting."""
    return x if x.shape[:-2] == lead else x.expand(*lead, *x.shape[-2:])


def _flat(x: Tensor) -> Tensor:
    """(*lead, P, 3) -> (N, P, 3), for the searches (no gradients)."""
    return x.reshape(-1, *x.shape[-2:])


def _batch_chunks(n: int, p: int, q: int) -> list[slice]:
    """Slices of a batch of ``n`` (P, Q) searches holding at most CHUNK_PAIRS pairs each
    (at least one search); one empty slice for an empty batch, so results keep their
    shape."""
    step = max(1, CHUNK_PAIRS // max(1, p * q))
    return [slice(start, start + step) for start in range(0, max(n, 1), step)]


def squared_distances(a: Tensor, b: Tensor) -> Tensor:
    """(..., P, 3), (..., Q, 3) -> (..., P, Q) squared distances by the expansion (norms
    summed first), clamped at 0; no (..., P, Q, 3) intermediate. For searches and costs
    without gradients (module docstring)."""
    lead = _batch_shape(a, b)
    a3, b3 = _flat(_expand(a, lead)), _flat(_expand(b, lead))
    norms = squared_norms(a3)[:, :, None] + squared_norms(b3)[:, None, :]
    d = torch.baddbmm(norms, a3, b3.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)
    return d.reshape(*lead, a.shape[-2], b.shape[-2])


def exact_squared_distances(a: Tensor, b: Tensor) -> Tensor:
    """(..., P, 3), (..., Q, 3) -> (..., P, Q) squared distances from differences: exact
    to rounding, through a (..., P, Q, 3) tensor (references and small sets)."""
    diff = a[..., :, None, :] - b[..., None, :, :]
    return (diff * diff).sum(-1)


@torch.no_grad()
def nearest_indices(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """For each point of ``a`` the index of its nearest point in ``b``, and back, both from
    one product a batch chunk.

    a: (N, P, 3), b: (N, Q, 3) -> (N, P) int64 into Q, (N, Q) int64 into P.
    """
    a_to_b, b_to_a = [], []
    for chunk in _batch_chunks(a.shape[0], a.shape[1], b.shape[1]):
        x, y = a[chunk], b[chunk]
        d = torch.baddbmm(squared_norms(y).unsqueeze(1), x, y.transpose(1, 2), alpha=-2.0)
        # min(...).indices: faster than argmin on CPU (2-3x along a strided dimension).
        a_to_b.append(d.min(dim=2).indices)
        d.add_(squared_norms(x).unsqueeze(2))
        b_to_a.append(d.min(dim=1).indices)
    return torch.cat(a_to_b), torch.cat(b_to_a)


def _squared_to(a: Tensor, b: Tensor, index: Tensor) -> Tensor:
    """a (..., P, 3), b (..., Q, 3), index (..., P) into Q -> (..., P) squared distances of
    each a-point to its indexed b-point, from differences (differentiable in both)."""
    diff = a - torch.gather(b, -2, index.unsqueeze(-1).expand(*index.shape, 3))
    return (diff * diff).sum(-1)


def nearest(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """For each point of ``a`` (..., P, 3) its nearest point of ``b`` (..., Q, 3) -> the
    squared distance (..., P) and the index into Q (..., P) int64.

    The search runs without gradients on :func:`squared_distances`, in batch chunks of
    at most CHUNK_PAIRS pairs; the distance is then recomputed from the chosen pairs'
    differences, so its gradient is that of ``min`` over the full matrix.
    """
    lead = _batch_shape(a, b)
    a, b = _expand(a, lead), _expand(b, lead)
    with torch.no_grad():
        a3, b3 = _flat(a), _flat(b)
        chunks = _batch_chunks(a3.shape[0], a3.shape[1], b3.shape[1])
        index = torch.cat([squared_distances(a3[c], b3[c]).argmin(dim=-1) for c in chunks])
        index = index.reshape(*lead, a.shape[-2])
    return _squared_to(a, b, index), index


def reduce_chamfer(
    a_to_b: Tensor,
    b_to_a: Tensor,
    *,
    weights: tuple[Tensor, Tensor] | None = None,
    squared: bool = True,
    reduction: str = "sum",
) -> Tensor:
    """The chamfer distance from each point's squared distance to the other set,
    (..., P) and (..., Q) -> (...,); the arguments as in :func:`chamfer`."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"unknown chamfer reduction {reduction!r}; expected one of {REDUCTIONS}")
    if not squared:
        a_to_b, b_to_a = a_to_b.sqrt(), b_to_a.sqrt()
    if weights is None:
        total = a_to_b.mean(-1) + b_to_a.mean(-1)
    else:
        total = (a_to_b * weights[0]).sum(-1) + (b_to_a * weights[1]).sum(-1)
    return total if reduction == "sum" else total / 2.0


def chamfer(
    a: Tensor,
    b: Tensor,
    *,
    weights: tuple[Tensor, Tensor] | None = None,
    squared: bool = True,
    reduction: str = "sum",
) -> Tensor:
    """Chamfer distance of each pair of point sets: a (..., P, 3), b (..., Q, 3) -> (...,).

    Per point: the squared distance to the nearest point of the other set (``squared``,
    squared units) or that distance (units). Per direction: the mean over the points, or
    with ``weights`` = (wa (..., P), wb (..., Q)), each summing to 1 over its points
    (area-weighted box samples), the weighted sum. ``reduction``: ``sum`` adds the two
    directions (the squared chamfer of StructureNet and of the generation literature),
    ``mean`` averages them (the non-squared E_P of the metrics).

    Differentiable in both sets. Unweighted sets are searched by :func:`nearest_indices`;
    weighted ones by :func:`squared_distances`, whose minima are the values when no
    gradient is asked for (the bytes of the box losses and matching costs).
    """
    lead = _batch_shape(a, b)
    if a.shape[-2] == 0 or b.shape[-2] == 0:
        raise ValueError(f"empty point set: {tuple(a.shape)} and {tuple(b.shape)}")
    a, b = _expand(a, lead), _expand(b, lead)
    if weights is None:
        if a.numel() == 0:
            return a.new_zeros(lead)
        a_to_b, b_to_a = nearest_indices(_flat(a.detach()), _flat(b.detach()))
        forward = _squared_to(a, b, a_to_b.reshape(*lead, -1))
        backward = _squared_to(b, a, b_to_a.reshape(*lead, -1))
    elif a.requires_grad or b.requires_grad:
        forward, backward = nearest(a, b)[0], nearest(b, a)[0]
    else:
        d = squared_distances(a, b)
        forward, backward = d.min(dim=-1).values, d.min(dim=-2).values
    return reduce_chamfer(forward, backward, weights=weights, squared=squared, reduction=reduction)


def _row_tiles(clouds: int, points: int, rows: int) -> list[tuple[int, int, int, int]]:
    """Tiles of the rows of ``clouds`` clouds of ``points`` points, at most ``rows`` rows a
    tile, never straddling two clouds: (first cloud, clouds, first row, end row)."""
    if rows >= points:
        per = rows // points
        return [
            (i, min(per, clouds - i), i * points, min(i + per, clouds) * points)
            for i in range(0, clouds, per)
        ]
    return [
        (i, 1, i * points + s, i * points + min(s + rows, points))
        for i in range(clouds)
        for s in range(0, points, rows)
    ]


def block_minima(a: Tensor, b: Tensor, tile: int) -> tuple[Tensor, Tensor]:
    """Nearest-neighbour squared distances within every pair of clouds of a block.

    a (ca, P, 3), b (cb, Q, 3) -> (ca, cb, P) minima over each b-cloud's points and
    (ca, cb, Q) over each a-cloud's points, clamped at 0, no gradients. The distances are
    made ``(rows, cb Q)`` at a time, at most ``tile`` elements (choose it to fit a CPU
    core's cache; a GPU takes the whole block), by one GEMM of 5-vectors each.
    """
    ca, p, _ = a.shape
    cb, q, _ = b.shape
    with torch.no_grad():
        flat_a, flat_b = a.reshape(ca * p, 3), b.reshape(cb * q, 3)
        lhs = torch.cat([flat_a, squared_norms(flat_a)[:, None], flat_a.new_ones(ca * p, 1)], 1)
        rhs = torch.cat(
            [-2.0 * flat_b, flat_b.new_ones(cb * q, 1), squared_norms(flat_b)[:, None]], 1
        )
        rhs_t = rhs.T
        columns = cb * q
        a_to_b = a.new_empty(ca * p, cb)
        b_to_a = a.new_full((ca, columns), float("inf"))
        tiles = _row_tiles(ca, p, max(1, tile // columns))
        buffer = a.new_empty(max(hi - lo for _, _, lo, hi in tiles), columns)
        for first, count, lo, hi in tiles:
            d = torch.mm(lhs[lo:hi], rhs_t, out=buffer[: hi - lo])
            torch.amin(d.view(hi - lo, cb, q), 2, out=a_to_b[lo:hi])
            running = b_to_a[first : first + count]
            torch.minimum(running, d.view(count, -1, columns).amin(1), out=running)
        a_to_b = a_to_b.view(ca, p, cb).permute(0, 2, 1).clamp_min(0.0)
        return a_to_b, b_to_a.view(ca, cb, q).clamp_min_(0.0)
