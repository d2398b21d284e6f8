"""Box geometry in torch: quaternion boxes, the unit-cube surface sample set, box distances
and the symmetry transforms between two boxes.

A box is 10 numbers (the model's layout, docs/format.md section 2.12): center(3), size(3) (full edge
lengths), unit quaternion (w, x, y, z) of the rotation whose columns are the box axes.
All functions broadcast over leading dimensions ``...``; units are those of the shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from partgraph.hierarchy import EDGE_TYPES
from partgraph_model.ops.nearest import chamfer, exact_squared_distances
from partgraph_model.ops.rotation import proper_signed_permutations, quaternion_to_matrix

ADJ, ROT_SYM, TRANS_SYM, REF_SYM = (
    EDGE_TYPES.index(t) for t in ("ADJ", "ROT_SYM", "TRANS_SYM", "REF_SYM")
)


@dataclass(frozen=True)
class CubeSamples:
    """A fixed sample set on the surface of the unit cube [-0.5, 0.5]^3.

    ``points`` (S, 3): cell centres of a ``k x k`` grid on each of the 6 faces;
    ``axis`` (S,) long: the axis (0, 1, 2) normal to the face a point lies on.
    """

    points: Tensor
    axis: Tensor

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> CubeSamples:
        return CubeSamples(self.points.to(device=device, dtype=dtype), self.axis.to(device))

    def __len__(self) -> int:
        return int(self.points.shape[0])


def unit_cube_samples(per_side: int = 3) -> CubeSamples:
    """``6 * per_side**2`` points on the unit cube surface (a regular grid per face)."""
    if per_side < 1:
        raise ValueError(f"per_side must be >= 1, got {per_side}")
    ticks = (torch.arange(per_side, dtype=torch.float64) + 0.5) / per_side - 0.5
    u, v = torch.meshgrid(ticks, ticks, indexing="ij")
    u, v = u.reshape(-1), v.reshape(-1)
    points, axis = [], []
    for normal_axis in range(3):
        others = [a for a in range(3) if a != normal_axis]
        for sign in (-0.5, 0.5):
            face = torch.zeros(len(u), 3, dtype=torch.float64)
            face[:, normal_axis] = sign
            face[:, others[0]] = u
            face[:, others[1]] = v
            points.append(face)
            axis.append(torch.full((len(u),), normal_axis, dtype=torch.long))
    return CubeSamples(torch.cat(points).float(), torch.cat(axis))


def box_rotation(boxes: Tensor) -> Tensor:
    """(..., 10) boxes -> (..., 3, 3) rotation, columns = box axes."""
    return quaternion_to_matrix(boxes[..., 6:10])


def box_points(boxes: Tensor, cube: CubeSamples) -> Tensor:
    """(..., 10) boxes -> (..., S, 3) surface samples: center + R (size * p)."""
    rot = box_rotation(boxes)
    scaled = cube.points * boxes[..., None, 3:6]  # (..., S, 3)
    return scaled @ rot.transpose(-1, -2) + boxes[..., None, 0:3]


def box_point_weights(boxes: Tensor, cube: CubeSamples) -> Tensor:
    """(..., 10) boxes -> (..., S) weights summing to 1: each sample weighted by the area
    of the face it lies on (so samples stand for equal areas of the real box)."""
    size = boxes[..., 3:6].abs()
    face_area = torch.stack(
        [size[..., 1] * size[..., 2], size[..., 0] * size[..., 2], size[..., 0] * size[..., 1]],
        dim=-1,
    )  # (..., 3)
    w = face_area[..., cube.axis]  # (..., S)
    return w / w.sum(dim=-1, keepdim=True).clamp_min(1e-12)


def box_distance(a: Tensor, b: Tensor, cube: CubeSamples) -> Tensor:
    """Squared chamfer between the surface samples of boxes (..., 10) and (..., 10) -> (...,),
    each sample weighted by its face's area (StructureNet's box loss and matching cost)."""
    a, b = torch.broadcast_tensors(a, b)
    # Points before weights, a before b: the order autograd accumulates the gradients in.
    pa, wa = box_points(a, cube), box_point_weights(a, cube)
    pb, wb = box_points(b, cube), box_point_weights(b, cube)
    return chamfer(pa, pb, weights=(wa, wb))


def box_distance_matrix(a: Tensor, b: Tensor, cube: CubeSamples, chunk: int = 8192) -> Tensor:
    """(M, 10) boxes against (M, K, 10) boxes -> (M, K) box distances, without gradients
    (matching costs), evaluated in chunks of about ``chunk`` box pairs to bound memory."""
    k = b.shape[1]
    rows = max(1, chunk // max(1, k))
    out = []
    with torch.no_grad():
        for start in range(0, a.shape[0], rows):
            sl = slice(start, start + rows)
            out.append(box_distance(a[sl, None, :], b[sl], cube))
    return torch.cat(out) if out else a.new_zeros(0, k)


def orientation_loss(a: Tensor, b: Tensor) -> Tensor:
    """Box normals loss (..., 10), (..., 10) -> (...,): for each axis (face normal) of ``b``,
    1 - the squared cosine to the closest axis of ``a``, averaged over the 3 axes.

    Invariant to axis order and sign, as the box itself is.
    """
    cos = box_rotation(b).transpose(-1, -2) @ box_rotation(a)  # (..., 3, 3): b_i . a_j
    return (1.0 - (cos * cos).max(dim=-1).values).mean(-1)


# ---------------------------------------------------------------------------
# Symmetry transforms between two predicted boxes (structure consistency)


_BOX_SYMMETRIES = proper_signed_permutations()  # (24, 3, 3)


def sym_transform(a: Tensor, b: Tensor, types: Tensor) -> tuple[Tensor, Tensor]:
    """The transform mapping box ``a`` onto box ``b`` for each relation type.

    (E, 10), (E, 10), (E,) long (index into EDGE_TYPES) -> rotation (E, 3, 3) and
    translation (E, 3) with p' = R p + t:

    * TRANS_SYM: t = c_b - c_a, R = I;
    * REF_SYM: reflection through the plane bisecting the two centres (identity when the
      centres coincide);
    * ROT_SYM (and ADJ, unused): the rigid motion taking a's frame to the frame of b that
      matches a's axis sizes best (b's frame is defined only up to the 24 box symmetries),
      ties broken by the smallest rotation angle.

    Computed without gradients: the consistency loss treats the transform as fixed.
    """
    with torch.no_grad():
        ca, cb = a[:, 0:3], b[:, 0:3]
        eye = torch.eye(3, dtype=a.dtype, device=a.device).expand(a.shape[0], 3, 3)
        ra, rb = box_rotation(a), box_rotation(b)
        sym = _BOX_SYMMETRIES.to(device=a.device, dtype=a.dtype)  # (24, 3, 3)
        rb_var = rb[:, None] @ sym  # (E, 24, 3, 3)
        size_b = (b[:, None, None, 3:6] * sym.abs().transpose(-1, -2)).sum(-1)  # (E, 24, 3)
        size_err = ((size_b - a[:, None, 3:6]) ** 2).sum(-1)
        angle_err = 3.0 - (ra[:, None] * rb_var).sum((-1, -2))  # 3 - trace(ra^T rb')
        best = (size_err * 1e3 + angle_err).argmin(dim=1)
        rot = rb_var[torch.arange(a.shape[0], device=a.device), best] @ ra.transpose(-1, -2)
        rot_t = cb - (rot @ ca[..., None])[..., 0]

        delta = cb - ca
        norm = delta.norm(dim=-1, keepdim=True)
        n = delta / norm.clamp_min(1e-12)
        valid = (norm[:, 0] > 1e-9)[:, None, None]
        refl = torch.where(valid, eye - 2 * n[:, :, None] * n[:, None, :], eye)
        mid = (ca + cb) / 2
        refl_t = mid - (refl @ mid[..., None])[..., 0]

        types = types[:, None, None]
        rotation = torch.where(types == REF_SYM, refl, torch.where(types == TRANS_SYM, eye, rot))
        t = types[:, :, 0]
        translation = torch.where(t == REF_SYM, refl_t, torch.where(t == TRANS_SYM, delta, rot_t))
    return rotation, translation


def apply_transform(points: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """(E, P, 3) points, (E, 3, 3), (E, 3) -> (E, P, 3) transformed points."""
    return points @ rotation.transpose(-1, -2) + translation[:, None, :]


def relation_params(a: Tensor, b: Tensor, types: Tensor, cube: CubeSamples) -> list[tuple]:
    """StructureNet edge ``params`` and ``dist`` for relations a -> b between boxes
    (E, 10), (E, 10), (E,) types, from :func:`sym_transform` (docs/format.md 2.4.1 layout):

    ADJ: () and the smallest distance between the two boxes' samples; ROT_SYM: pivot(3),
    axis(3), angle; TRANS_SYM: translation(3); REF_SYM: midpoint(3), normal(3). For
    symmetries ``dist`` is the (non-squared) weighted chamfer of the mapped a onto b.
    Returns a list of (params tuple, dist float).
    """
    if a.shape[0] == 0:
        return []
    with torch.no_grad():
        a64, b64, types = a.detach().cpu().double(), b.detach().cpu().double(), types.cpu()
        cube64 = cube.to("cpu", torch.float64)
        rot, trans = sym_transform(a64, b64, types)
        pa, pb = box_points(a64, cube64), box_points(b64, cube64)
        mapped = apply_transform(pa, rot, trans)
        weights = (box_point_weights(a64, cube64), box_point_weights(b64, cube64))
        fit = chamfer(mapped, pb, weights=weights).sqrt()
        gap = exact_squared_distances(pa, pb).flatten(1).min(-1).values.sqrt()
        out = []
        for e in range(a.shape[0]):
            typ = int(types[e])
            if typ == ADJ:
                out.append(((), float(gap[e])))
                continue
            if typ == TRANS_SYM:
                params = trans[e].tolist()
            elif typ == REF_SYM:
                delta = b64[e, 0:3] - a64[e, 0:3]
                normal = delta / delta.norm().clamp_min(1e-12)
                params = ((a64[e, 0:3] + b64[e, 0:3]) / 2).tolist() + normal.tolist()
            else:
                r = rot[e]
                cos = ((torch.trace(r) - 1) / 2).clamp(-1.0, 1.0)
                angle = torch.arccos(cos)
                axis = torch.stack([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
                if axis.norm() < 1e-9:  # no rotation, or a half turn: take the main eigvector
                    vals, vecs = torch.linalg.eigh((r + r.T) / 2)
                    axis = vecs[:, -1]
                axis = axis / axis.norm().clamp_min(1e-12)
                # The pivot is the point on the axis nearest the origin: (I - R) p = t.
                eye = torch.eye(3, dtype=r.dtype, device=r.device)
                pivot = torch.linalg.lstsq(
                    torch.cat([eye - r, axis[None]]), torch.cat([trans[e], trans.new_zeros(1)])
                ).solution
                params = pivot.tolist() + axis.tolist() + [float(angle)]
            out.append((tuple(params), float(fit[e])))
    return out
