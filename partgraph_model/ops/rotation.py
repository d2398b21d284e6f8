"""Rotations in torch: the counterparts of :mod:`partgraph.geometry.rotation` the model uses.

Same conventions: a rotation matrix (..., 3, 3) acts on column vectors and its columns
are the rotated axes (a box's axes); quaternions are (w, x, y, z), scalar first, and
conversions to a quaternion return w >= 0. Every function broadcasts over leading
dimensions ``...`` and keeps the autograd graph unless it says otherwise.
"""

from __future__ import annotations

import torch
from torch import Tensor

from partgraph.geometry import rotation as np_rotation


def quaternion_to_matrix(quat: Tensor) -> Tensor:
    """Rotations (..., 3, 3) of quaternions (..., 4) (w, x, y, z), normalised first (a
    decoder's raw 4-vectors; lengths below 1e-12 count as 1e-12)."""
    q = quat / quat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*quat.shape[:-1], 3, 3)


def matrix_to_quaternion(rot: Tensor) -> Tensor:
    """Unit quaternions (..., 4) (w, x, y, z), w >= 0, of proper rotations (..., 3, 3).

    Shepperd's method, batched: each of the four candidate formulas is evaluated and the
    one with the largest pivot kept (numerically stable for every rotation).
    """
    m = rot
    t = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    pivots = torch.stack(
        [1 + t, 1 + 2 * m[..., 0, 0] - t, 1 + 2 * m[..., 1, 1] - t, 1 + 2 * m[..., 2, 2] - t],
        dim=-1,
    )
    best = pivots.argmax(dim=-1, keepdim=True)
    s = pivots.clamp_min(1e-12).sqrt() * 2  # 4w, 4x, 4y, 4z for the respective branch
    s0, s1, s2, s3 = s.unbind(-1)
    q0 = torch.stack(
        [
            s0 / 4,
            (m[..., 2, 1] - m[..., 1, 2]) / s0,
            (m[..., 0, 2] - m[..., 2, 0]) / s0,
            (m[..., 1, 0] - m[..., 0, 1]) / s0,
        ],
        -1,
    )
    q1 = torch.stack(
        [
            (m[..., 2, 1] - m[..., 1, 2]) / s1,
            s1 / 4,
            (m[..., 0, 1] + m[..., 1, 0]) / s1,
            (m[..., 0, 2] + m[..., 2, 0]) / s1,
        ],
        -1,
    )
    q2 = torch.stack(
        [
            (m[..., 0, 2] - m[..., 2, 0]) / s2,
            (m[..., 0, 1] + m[..., 1, 0]) / s2,
            s2 / 4,
            (m[..., 1, 2] + m[..., 2, 1]) / s2,
        ],
        -1,
    )
    q3 = torch.stack(
        [
            (m[..., 1, 0] - m[..., 0, 1]) / s3,
            (m[..., 0, 2] + m[..., 2, 0]) / s3,
            (m[..., 1, 2] + m[..., 2, 1]) / s3,
            s3 / 4,
        ],
        -1,
    )
    cands = torch.stack([q0, q1, q2, q3], dim=-2)  # (..., 4, 4)
    q = torch.gather(cands, -2, best[..., None].expand(*best.shape, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def proper_signed_permutations(
    dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> Tensor:
    """The 24 rotations (24, 3, 3) that map a box onto itself, entries exactly 0 and
    +-1, in the order of :func:`partgraph.geometry.rotation.signed_permutations`."""
    return torch.as_tensor(np_rotation.proper_signed_permutations(), dtype=dtype, device=device)
