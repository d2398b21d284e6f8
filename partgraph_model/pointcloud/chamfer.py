"""Batched squared chamfer distance between point clouds, in torch.

For clouds ``a`` (N, 3) and ``b`` (M, 3) the squared chamfer distance is

    mean_i min_j |a_i - b_j|^2  +  mean_j min_i |a_i - b_j|^2

(the form StructureNet trains and evaluates with). Units: squared units of the
points.

Nearest neighbours are found without autograd (a (B, N, M) distance table in
chunks of the batch, from the |a|^2 + |b|^2 - 2ab expansion so it is one batched
matrix product); the distances to the chosen neighbours are then recomputed
exactly from differences, with gradients. That is the chamfer gradient (the
nearest-neighbour assignment is piecewise constant) without keeping the table
for the backward pass, and without the expansion's cancellation in the values.
"""

from __future__ import annotations

import torch

CHUNK_PAIRS = 16_000_000
"""Most point pairs held in memory at once (64 MB of float32 distances)."""


@torch.no_grad()
def nearest_indices(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each point of ``a`` the index of its nearest point in ``b``, and back.

    a: (B, N, 3), b: (B, M, 3) -> (B, N) int64 into M, (B, M) int64 into N.
    """
    per_chunk = max(1, CHUNK_PAIRS // max(1, a.shape[1] * b.shape[1]))
    a_to_b, b_to_a = [], []
    for start in range(0, a.shape[0], per_chunk):
        x, y = a[start : start + per_chunk], b[start : start + per_chunk]
        # |x - y|^2 = |x|^2 + |y|^2 - 2xy; |x|^2 does not change the argmin over y, so it
        # is added (in place) only before the argmin over x.
        d = torch.baddbmm(y.square().sum(-1).unsqueeze(1), x, y.transpose(1, 2), alpha=-2.0)
        # min(...).indices: faster than argmin on CPU (2-3x along a strided dimension).
        a_to_b.append(d.min(dim=2).indices)
        d.add_(x.square().sum(-1).unsqueeze(2))
        b_to_a.append(d.min(dim=1).indices)
    return torch.cat(a_to_b), torch.cat(b_to_a)


def _gather(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """points (B, M, 3), index (B, N) -> (B, N, 3)."""
    return torch.gather(points, 1, index.unsqueeze(-1).expand(-1, -1, 3))


def squared_chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared chamfer distance of each pair of clouds.

    a: (B, N, 3), b: (B, M, 3) -> (B,). Differentiable in both arguments.
    """
    if a.ndim != 3 or b.ndim != 3 or a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(
            f"clouds must be (B, N, 3) and (B, M, 3), got {tuple(a.shape)} and {tuple(b.shape)}"
        )
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"batch sizes differ: {a.shape[0]} and {b.shape[0]}")
    if a.shape[0] == 0:
        return a.new_zeros(0)
    a_to_b, b_to_a = nearest_indices(a.detach(), b.detach())
    forward = (a - _gather(b, a_to_b)).square().sum(-1).mean(dim=1)
    backward = (b - _gather(a, b_to_a)).square().sum(-1).mean(dim=1)
    return forward + backward


def pairwise_squared_chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared chamfer between every cloud of ``a`` and every cloud of ``b``.

    a: (K, N, 3), b: (L, M, 3) -> (K, L); used for matching cost matrices.
    """
    k, n, l_, m = a.shape[0], a.shape[1], b.shape[0], b.shape[1]
    if k == 0 or l_ == 0:
        return a.new_zeros(k, l_)
    left = a.unsqueeze(1).expand(k, l_, n, 3).reshape(k * l_, n, 3)
    right = b.unsqueeze(0).expand(k, l_, m, 3).reshape(k * l_, m, 3)
    return squared_chamfer(left, right).reshape(k, l_)
