"""Symmetry between two parts: reflection, rotation or translation mapping part a onto b.

A transform is a pair (M (3, 3), t (3,)) acting as ``x -> M x + t`` on points (N, 3).
For a pair of parts (a, b) the relation holds when ``T(a) ~ b``; the params follow
StructureNet's layout and conventions (docs/format.md, section 2.4.1):

* ``TRANS_SYM``: translation (3): ``b = a + t``;
* ``REF_SYM``: a point on the mirror plane (the midpoint of the two centroids
  projected onto it) (3) and the unit plane normal (3), oriented from a to b;
* ``ROT_SYM``: pivot (3), unit axis (3), angle in radians in (0, pi]:
  ``b = Rot(axis, angle) (a - pivot) + pivot``; the pivot is the point of the axis
  closest to the midpoint of the two centroids.

How a transform is found (see :func:`fit_symmetry`): first the direct candidate of
an exact pair (the centroid translation, the reflection through the centroids'
bisector, the best half-turn about an axis through their midpoint, or a rotation
about an axis that other siblings turned about), accepted without a search when
its error is well below the threshold; otherwise
candidates from the two parts' centroids and frames (the fitted box and the exact
principal axes, every signed axis pairing whose extents agree), ranked by a cheap
sample-based score, the best few refined by a short point-to-plane ICP on both
parts' samples, projected after every step onto the symmetry type (a pure
translation, a reflection, or a rotation without screw motion).

Between copies of one part (``PartGeometry.copy``, found by
:func:`~partgraph.relations.features.prepare_siblings`) each error and score is
measured once on the reference part for the motion pulled back onto it, and reused.

The fitting error (:func:`fitting_error`) is measured against the surfaces, not
against a second sample: the larger over the two directions of the largest
(``quantile`` = 1; a lower quantile tolerates a fraction of misfit surface) exact
point-to-surface distance of the samples (samples of a mapped onto the surface
of b, samples of b mapped back onto the surface of a): a sampled two-sided
Hausdorff distance. True symmetries score ~0 whatever the sampling seed or
tessellation; a part that is longer or wider than its partner leaves a region
of points off the partner's surface, which the maximum sees and a mean over
all points dilutes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from partgraph.geometry import vec3
from partgraph.geometry.distance import point_surface_distance
from partgraph.geometry.mesh import unique_rows
from partgraph.geometry.rotation import (
    axis_angle_of,
    axis_angle_to_matrix,
    cross,
    matrix_to_axis_angle,
    rotation_vector_to_matrix,
    signed_permutations,
)
from partgraph.geometry.sampling import sample_surface
from partgraph.relations.features import (
    PartGeometry,
    RelativePosition,
    motion_key,
    relative_position,
)

SYMMETRY_TYPES: tuple[str, ...] = ("REF_SYM", "ROT_SYM", "TRANS_SYM")


_SIGNED_MATRICES, _SIGNED_PERMS = signed_permutations()


@dataclass(frozen=True)
class SymmetryFit:
    """A fitted symmetry: ``type``, transform ``matrix`` (3, 3) and ``translation``
    (3,) mapping part a onto part b, StructureNet ``params`` and the fitting
    ``error`` (shape units, see :func:`fitting_error`)."""

    type: str
    matrix: np.ndarray
    translation: np.ndarray
    params: tuple[float, ...]
    error: float


@dataclass(frozen=True)
class FitSettings:
    """Knobs of the transform search (defaults suit PartNet-scale parts).

    ``score_points`` samples of each part rank candidates, ``icp_points`` drive
    the refinement, ``error_points`` give the exact error; at most ``candidates``
    starting transforms are tried per type; rotations by less than
    ``min_rotation`` radians are left to translation.
    """

    score_points: int = 32
    icp_points: int = 64
    icp_iterations: int = 6
    error_points: int = 128
    quantile: float = 1.0
    candidates: int = 5
    extent_tolerance: float = 0.15
    min_rotation: float = np.radians(5.0)


# ---------------------------------------------------------------------------
# Transforms


def apply_transform(points: np.ndarray, matrix: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(N, 3) points mapped by ``x -> M x + t`` (the argument order of the torch
    :func:`partgraph_model.ops.boxes.apply_transform`)."""
    return points @ matrix.T + translation


def invert_transform(matrix: np.ndarray, translation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of an orthogonal transform (M, t)."""
    return matrix.T, -matrix.T @ translation


def reflection_transform(point: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, t) of the mirror through the plane with ``point`` and unit ``normal``."""
    n = np.asarray(normal, dtype=np.float64)
    matrix = np.eye(3) - 2.0 * np.outer(n, n)
    return matrix, 2.0 * np.dot(n, point) * n


def rotation_transform(
    pivot: np.ndarray, axis: np.ndarray, angle: float
) -> tuple[np.ndarray, np.ndarray]:
    """(M, t) of the rotation by ``angle`` about the line through ``pivot`` along the
    unit ``axis``."""
    matrix = axis_angle_to_matrix(axis, angle)
    return matrix, pivot - matrix @ pivot


def _mirror_normal(matrix: np.ndarray) -> np.ndarray:
    """Unit normal (3,) of the mirror nearest an improper orthogonal matrix."""
    return np.array(_mirror_normal_of(matrix.tolist()))


def _mirror_normal_of(m: vec3.Mat) -> vec3.Vec:
    """:func:`_mirror_normal` in plain floats: for a reflection ``I - M = 2 n n^T``, so
    n is its longest column (the first on a tie), normalised."""
    columns = [
        (1.0 - m[0][0], 0.0 - m[1][0], 0.0 - m[2][0]),
        (0.0 - m[0][1], 1.0 - m[1][1], 0.0 - m[2][1]),
        (0.0 - m[0][2], 0.0 - m[1][2], 1.0 - m[2][2]),
    ]
    return vec3.unit(max(columns, key=lambda c: c[0] * c[0] + c[1] * c[1] + c[2] * c[2]))


def _project(kind: str, matrix: np.ndarray, translation: np.ndarray):
    """Nearest transform of the given symmetry type to an orthogonal (M, t)."""
    if kind == "TRANS_SYM":
        return np.eye(3), translation
    if kind == "REF_SYM":
        n = _mirror_normal(matrix)
        return np.eye(3) - 2.0 * np.outer(n, n), np.dot(translation, n) * n
    axis, _ = matrix_to_axis_angle(matrix)
    # A rotation moves nothing along its axis; drop the screw component.
    return matrix, translation - np.dot(translation, axis) * axis


def _project_many(
    kind: str, matrices: np.ndarray, translations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_project` of a batch: matrices (C, 3, 3), translations (C, 3)."""
    if kind == "TRANS_SYM":
        return np.broadcast_to(np.eye(3), matrices.shape).copy(), translations
    if kind == "REF_SYM":
        diff = np.eye(3) - matrices
        best = np.argmax(np.einsum("cij,cij->cj", diff, diff), axis=1)
        n = diff[np.arange(len(diff)), :, best]
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        mats = np.eye(3) - 2.0 * np.einsum("ci,cj->cij", n, n)
        return mats, np.einsum("ci,ci->c", translations, n)[:, None] * n
    w = np.stack(
        [
            matrices[:, 2, 1] - matrices[:, 1, 2],
            matrices[:, 0, 2] - matrices[:, 2, 0],
            matrices[:, 1, 0] - matrices[:, 0, 1],
        ],
        axis=1,
    )
    norm = np.linalg.norm(w, axis=1, keepdims=True)
    # Near a half-turn the skew part vanishes; R + I = 2 u u^T gives the axis.
    plus = matrices + np.eye(3)
    best = np.argmax(np.einsum("cij,cij->cj", plus, plus), axis=1)
    half = plus[np.arange(len(plus)), :, best]
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-12)
    axis = np.where(norm > 2e-6, w / np.maximum(norm, 1e-300), half)
    along = np.einsum("ci,ci->c", translations, axis)[:, None] * axis
    return matrices, translations - along


def symmetry_params(
    kind: str, matrix: np.ndarray, translation: np.ndarray, a: PartGeometry, b: PartGeometry
) -> tuple[float, ...]:
    """StructureNet params (module docstring) of a transform already of type ``kind``."""
    return params_of_motion(
        kind,
        matrix.tolist(),
        tuple(translation.tolist()),
        tuple(a.centroid.tolist()),
        tuple(b.centroid.tolist()),
    )


def params_of_motion(
    kind: str, matrix: vec3.Mat, t: vec3.Vec, ca: vec3.Vec, cb: vec3.Vec
) -> tuple[float, ...]:
    """:func:`symmetry_params` of a matrix (rows) and translation between parts with
    centroids ``ca`` and ``cb``, in plain floats (it runs for every symmetric pair;
    :mod:`partgraph.relations.shared_params` computes the same floats for many)."""
    if kind == "TRANS_SYM":
        return _no_negative_zero(t)
    mid = vec3.scale(vec3.add(ca, cb), 0.5)
    if kind == "REF_SYM":
        n = _mirror_normal_of(matrix)
        # Oriented from a to b; between coincident centroids (np.allclose's rule,
        # written out: it runs for every reflection found), by its largest component.
        if vec3.dot(n, vec3.sub(cb, ca)) < 0 or (
            n[vec3.largest_component(n)] < 0
            and all(abs(x - y) <= 1e-8 + 1e-5 * abs(y) for x, y in zip(ca, cb, strict=True))
        ):
            n = vec3.scale(n, -1.0)
        offset = vec3.dot(t, n) / 2.0  # the plane is n . x = offset
        point = vec3.sub(mid, vec3.scale(n, vec3.dot(n, mid) - offset))
        return _no_negative_zero(point + n)
    axis, angle = axis_angle_of(matrix)
    # Pivot: the solution of (I - R) p = t perpendicular to the axis,
    # p = (t + cot(angle / 2) axis x t) / 2 (t without its component along the axis),
    # moved along the axis to the point nearest the centroids' midpoint.
    across = vec3.sub(t, vec3.scale(axis, vec3.dot(t, axis)))
    cot = 1.0 / math.tan(angle / 2.0) if angle > 1e-9 else 0.0  # no turn: no pivot to find
    pivot = vec3.scale(vec3.add(across, vec3.scale(vec3.cross(axis, across), cot)), 0.5)
    pivot = vec3.add(pivot, vec3.scale(axis, vec3.dot(vec3.sub(mid, pivot), axis)))
    return _no_negative_zero(pivot + axis + (angle,))


def _no_negative_zero(values: tuple[float, ...]) -> tuple[float, ...]:
    """The values with -0.0 written as 0.0 (a sign that only rounding chose)."""
    return tuple([v + 0.0 for v in values])


def transform_from_params(kind: str, params: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(M, t) of StructureNet params of type ``kind`` (inverse of :func:`symmetry_params`)."""
    p = np.asarray(params, dtype=np.float64)
    if kind == "TRANS_SYM":
        return np.eye(3), p[:3]
    if kind == "REF_SYM":
        return reflection_transform(p[:3], p[3:6] / np.linalg.norm(p[3:6]))
    if kind == "ROT_SYM":
        return rotation_transform(p[:3], p[3:6] / np.linalg.norm(p[3:6]), float(p[6]))
    raise ValueError(f"{kind!r} is not a symmetry type; expected one of {SYMMETRY_TYPES}")


# ---------------------------------------------------------------------------
# Errors


def fitting_error(
    a: PartGeometry,
    b: PartGeometry,
    matrix: np.ndarray,
    translation: np.ndarray,
    points: int = 192,
    quantile: float = 1.0,
    stop_above: float = np.inf,
    dense: bool = False,
    reuse: bool = True,
    probe: bool = False,
) -> float:
    """Fitting error (shape units) of ``x -> M x + t`` mapping part a onto part b.

    The larger of: the ``quantile`` of exact distances from a's samples, mapped, to
    b's surface; and the same from b's samples, mapped back, to a's surface. When
    the first direction already exceeds ``stop_above`` it is returned alone.
    ``dense`` uses each part's dense samples (all of them) instead. ``probe``: for a
    caller that only asks whether the error is at most ``stop_above``, the first
    :data:`PROBE_POINTS` samples are measured first, and their largest distance is
    returned alone when it already exceeds the stop (a lower bound of the error,
    quantile 1 only).

    Between two copies of one reference part (``PartGeometry.copy``) the motion is
    pulled back onto the reference, ``G = C_b^-1 (M, t) C_a``, and the error of G
    from the reference onto itself is measured once and reused: the two surfaces
    are the reference's moved, so the two errors differ by at most twice the copies'
    mismatch (``PartGeometry.copy_mismatch``). ``reuse=False`` measures on a and b.
    A motion of a part onto itself that undoes itself (a mirror, a half-turn:
    :func:`_undoes_itself`) is measured one way, both directions being one.
    """
    probe = probe and quantile >= 1.0 and not dense
    pulled = _pulled_back(a, b, matrix, translation) if reuse else None
    if pulled is None:
        return _measured_error(
            a, b, matrix, translation, points, quantile, stop_above, dense, probe
        )
    reference, g_matrix, g_translation = pulled
    key = ("error", motion_key(reference, g_matrix, g_translation), points, quantile, dense)
    known = reference.motion_memo.get(key)
    # A stored error is the full two-way value, or a one-way value above its stop.
    if known is not None and (known[1] or known[0] > stop_above):
        return known[0]
    error = _measured_error(
        reference, reference, g_matrix, g_translation, points, quantile, stop_above, dense, probe
    )
    # A probing caller's one-way value (under its own stop) is not kept: later callers
    # read one-way values measured as without probing.
    if not probe or error <= stop_above:
        reference.motion_memo[key] = (error, error <= stop_above)
    return error


def _pulled_back(
    a: PartGeometry, b: PartGeometry, matrix: np.ndarray, translation: np.ndarray
) -> tuple[PartGeometry, np.ndarray, np.ndarray] | None:
    """(reference, G matrix, G translation) when a and b are copies of one reference."""
    if a.copy[0] is not b.copy[0]:
        return None
    reference, p_a, t_a = a.copy
    _, p_b, t_b = b.copy
    # x -> P_b^T (M (P_a x + t_a) + t - t_b)
    return reference, p_b.T @ matrix @ p_a, p_b.T @ (matrix @ t_a + translation - t_b)


def _measured_error(
    a: PartGeometry,
    b: PartGeometry,
    matrix: np.ndarray,
    translation: np.ndarray,
    points: int,
    quantile: float,
    stop_above: float,
    dense: bool,
    probe: bool = False,
) -> float:
    """:func:`fitting_error` measured on the two parts' own samples and surfaces."""
    pts_a = a.dense_samples if dense else a.samples[:points]
    pts_b = b.dense_samples if dense else b.samples[:points]
    mapped = apply_transform(pts_a, matrix, translation)
    # A probe's few first (or a past probe's, remembered) and then the rest: each
    # point's distance is its own, so the two make the same array as one query.
    first = None
    if not dense and len(mapped) > PROBE_POINTS:
        head = mapped[:PROBE_POINTS]
        first = b.surface_distance_to(head) if probe else b.remembered_distances(head)
    if first is None:
        forward = b.surface_distance_to(mapped)
    elif probe and first.max() > stop_above:
        return float(first.max())
    else:
        forward = np.concatenate([first, b.surface_distance_to(mapped[PROBE_POINTS:])])
    error = _upper(forward, quantile)
    if error > stop_above or (a is b and _undoes_itself(a, matrix, translation)):
        return error
    inv_m, inv_t = invert_transform(matrix, translation)
    backward = a.surface_distance_to(apply_transform(pts_b, inv_m, inv_t))
    return max(error, _upper(backward, quantile))


PROBE_POINTS = 32
"""Samples a probing :func:`fitting_error` measures before the rest (see there): a
candidate worse than the best so far is usually off by that much on the first few."""


def _upper(values: np.ndarray, quantile: float) -> float:
    """The ``quantile`` of ``values``; the plain maximum (much cheaper) at 1."""
    return float(values.max() if quantile >= 1.0 else np.quantile(values, quantile))


def quick_scores(
    a: PartGeometry,
    b: PartGeometry,
    transforms: list[tuple[np.ndarray, np.ndarray]],
    count: int,
    two_sided: bool = True,
) -> np.ndarray:
    """(C,) cheap scores of candidate transforms, on the KD-trees of the samples: the
    mean distance to the nearest sample less the sample spacing, the larger of the
    two directions (a true symmetry scores <= ~0, a far-off candidate about its
    misfit); ``two_sided=False`` scores a -> b only. All candidates go through the
    trees in one batched query."""
    if not transforms:
        return np.zeros(0)
    if a.copy[0] is not b.copy[0]:
        return _sample_scores(a, b, transforms, count, two_sided)
    # Copies: each motion pulled back onto the reference, scored once (as for errors).
    reference = a.copy[0]
    pulled = [_pulled_back(a, b, m, t)[1:] for m, t in transforms]
    keys = [("score", motion_key(reference, *g), count, two_sided) for g in pulled]
    memo = reference.motion_memo
    missing = [i for i, key in enumerate(keys) if key not in memo]
    if missing:
        scores = _sample_scores(
            reference, reference, [pulled[i] for i in missing], count, two_sided
        )
        for i, score in zip(missing, scores, strict=True):
            memo[keys[i]] = float(score)
    return np.array([memo[key] for key in keys])


def _sample_scores(
    a: PartGeometry,
    b: PartGeometry,
    transforms: list[tuple[np.ndarray, np.ndarray]],
    count: int,
    two_sided: bool,
) -> np.ndarray:
    """:func:`quick_scores` on the two parts' own samples and trees."""
    mats = np.stack([m for m, _ in transforms])
    trans = np.stack([t for _, t in transforms])
    n = len(transforms)
    fwd_pts = np.einsum("cij,kj->cki", mats, a.samples[:count]) + trans[:, None]
    score = b.nearest_samples(fwd_pts.reshape(-1, 3))[0].reshape(n, -1).mean(axis=1)
    if two_sided:
        # A motion of a part onto itself that undoes itself scores the same both ways.
        back = [
            k for k, (m, t) in enumerate(transforms) if a is not b or not _undoes_itself(a, m, t)
        ]
        if back:
            inv_mats = np.transpose(mats[back], (0, 2, 1))
            inv_trans = -np.einsum("cij,cj->ci", inv_mats, trans[back])
            bwd_pts = np.einsum("cij,kj->cki", inv_mats, b.samples[:count]) + inv_trans[:, None]
            bwd = a.nearest_samples(bwd_pts.reshape(-1, 3))[0].reshape(len(back), -1).mean(axis=1)
            score[back] = np.maximum(score[back], bwd)
    return score - np.sqrt(max(a.area, b.area) / len(a.samples))


SELF_INVERSE_TOLERANCE = 1e-9
"""How far (relative to the part's radius) a motion of a part onto itself may move the
part's points when done twice and still count as its own inverse (:func:`_undoes_itself`):
far below the float32 rounding of the exact closest points (~1e-7)."""


def _undoes_itself(part: PartGeometry, matrix: np.ndarray, translation: np.ndarray) -> bool:
    """Whether the motion ``x -> M x + t`` of ``part`` onto itself is its own inverse on
    the part (a mirror, a half-turn, the identity) to :data:`SELF_INVERSE_TOLERANCE`.
    Then for every point x of the part ``|G^-1 x - G x| = |x - G^2 x| <= |M^2 - I| |x|
    + |M t + t|`` is that small, so the samples mapped back land where the samples
    mapped forward do: a two-way error or score of the part onto itself is its
    one-way value (half the work). (Plain floats: it runs for every such error.)"""
    m, t = matrix.tolist(), tuple(translation.tolist())
    off = [
        x - (1.0 if r == c else 0.0)
        for r, row in enumerate(vec3.matmul(m, m))
        for c, x in enumerate(row)
    ]
    turn = math.sqrt(sum(x * x for x in off))  # |M^2 - I|, Frobenius >= spectral norm
    shift = vec3.add(vec3.apply(m, t), t)
    return turn * part.reach + vec3.norm(shift) <= SELF_INVERSE_TOLERANCE * part.radius


# ---------------------------------------------------------------------------
# Candidates and refinement


def frame_candidates(
    a: PartGeometry, b: PartGeometry, tolerance: float = 0.15
) -> tuple[np.ndarray, np.ndarray]:
    """Orthogonal transforms taking a's frames onto b's: matrices (C, 3, 3) and
    translations (C, 3).

    For each frame kind (principal axes, fitted box) and each signed pairing of
    axes whose vertex extents agree within ``tolerance`` of the larger extent:
    ``M = F_b D F_a^T`` and ``t`` maps a's centroid onto b's. Proper and improper
    (mirror) transforms are both returned.
    """
    mats = []
    for (frame_a, ext_a), (frame_b, ext_b) in zip(a.frames, b.frames, strict=True):
        scale = max(float(ext_a.max()), float(ext_b.max()), 1e-12)
        mismatch = np.abs(ext_a[None, :] - ext_b[_SIGNED_PERMS]).max(axis=1)
        chosen = _SIGNED_MATRICES[mismatch <= tolerance * scale]
        mats.append(np.einsum("ij,cjk,lk->cil", frame_b, chosen, frame_a))
    matrices = np.concatenate(mats)
    return matrices, b.centroid - np.einsum("cij,j->ci", matrices, a.centroid)


def _icp_rows(
    points: np.ndarray, targets: np.ndarray, normals: np.ndarray, centre: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linearised point-to-plane rows (K, 6) and residuals (K,) for a small motion
    ``x -> R (x - centre) + centre + delta`` (rotation vector, then delta)."""
    residual = np.einsum("ij,ij->i", points - targets, normals)
    rows = np.hstack([cross(points - centre, normals), normals])
    return rows, residual


def refine(
    kind: str,
    a: PartGeometry,
    b: PartGeometry,
    matrix: np.ndarray,
    translation: np.ndarray,
    settings: FitSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """Short symmetric point-to-plane ICP from (M, t), constrained to ``kind``.

    Both directions enter the least squares (a's samples against b's sample
    planes, and b's samples against a's planes carried forward), so a part
    cannot slide into a larger partner; the worst 20% of pairs are ignored each
    step. After each step the transform is projected back onto the type.
    """
    count = settings.icp_points
    src_a, src_b = a.samples[:count], b.samples[:count]
    centre = b.centroid
    matrix, translation = _project(kind, matrix, translation)
    for _ in range(settings.icp_iterations):
        x = apply_transform(src_a, matrix, translation)
        _, ia = b.nearest_samples(x)
        rows_f, res_f = _icp_rows(x, b.samples[ia], b.normals[ia], centre)
        inv_m, inv_t = invert_transform(matrix, translation)
        _, ib = a.nearest_samples(apply_transform(src_b, inv_m, inv_t))
        # a's nearest planes, carried into b's space, against b's fixed samples.
        moved = apply_transform(a.samples[ib], matrix, translation)
        rows_b, res_b = _icp_rows(src_b, moved, a.normals[ib] @ matrix.T, centre)
        res_b = -res_b  # residual is (moving plane point - fixed point) . n
        rows = np.vstack([rows_f, rows_b])
        res = np.concatenate([res_f, res_b])
        magnitude = np.abs(res)
        cut = np.partition(magnitude, int(0.8 * (len(res) - 1)))[int(0.8 * (len(res) - 1))]
        keep = magnitude <= cut
        rows, res = rows[keep], res[keep]
        if kind == "TRANS_SYM":
            step = np.zeros(6)
            step[3:] = np.linalg.lstsq(rows[:, 3:], -res, rcond=None)[0]
        else:
            step = np.linalg.lstsq(rows, -res, rcond=None)[0]
        rot = rotation_vector_to_matrix(step[:3])
        matrix = rot @ matrix
        translation = rot @ (translation - centre) + centre + step[3:]
        matrix, translation = _project(kind, matrix, translation)
        # Converged once a step moves the part by less than 1e-5 of its radius.
        if np.linalg.norm(step[:3]) + np.linalg.norm(step[3:]) / a.radius < 1e-5:
            break
    return matrix, translation


def _distinct(
    pool: list[tuple[np.ndarray, np.ndarray]], scale: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The transforms of ``pool`` without near-duplicates (both frame kinds often
    give the same candidate), first occurrence kept."""
    if len(pool) < 2:
        return pool
    keys = np.array([np.concatenate([m.ravel(), t / scale]) for m, t in pool])
    _, first, _ = unique_rows(np.round(keys, 5))
    return [pool[i] for i in np.sort(first)]


def direct_candidate(
    kind: str, a: PartGeometry, b: PartGeometry
) -> tuple[np.ndarray, np.ndarray] | None:
    """The transform of an exact pair, when the type has one: the centroid
    translation, or the reflection through the centroids' bisector."""
    offset = b.centroid - a.centroid
    if kind == "TRANS_SYM":
        return np.eye(3), offset
    if kind == "REF_SYM" and np.linalg.norm(offset) > 1e-9 * max(a.radius, b.radius):
        return reflection_transform((a.centroid + b.centroid) / 2, offset / np.linalg.norm(offset))
    return None


def _candidates_for(
    kind: str, a: PartGeometry, b: PartGeometry, settings: FitSettings
) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
    """Starting transforms of one type with their quick scores, most promising
    first (at most ``settings.candidates`` from the frames). Lazy: a caller that
    stops at the first good fit never pays for the frame candidates."""
    direct = direct_candidate(kind, a, b)
    if direct is not None:
        yield (*direct, float(quick_scores(a, b, [direct], settings.score_points)[0]))
    if kind == "TRANS_SYM":
        return
    matrices, translations = frame_candidates(a, b, settings.extent_tolerance)
    det = np.linalg.det(matrices)
    if kind == "REF_SYM":
        keep = det < 0
    else:
        cos = (np.trace(matrices, axis1=1, axis2=2) - 1.0) / 2.0
        keep = (det > 0) & (cos <= np.cos(settings.min_rotation))
    # Frame-to-frame candidates can be screw motions or glide reflections; only
    # their nearest transform of the requested type is a candidate.
    matrices, translations = _project_many(kind, matrices[keep], translations[keep])
    pool = _distinct(list(zip(matrices, translations, strict=True)), max(a.radius, b.radius))
    count = settings.candidates
    if len(pool) > 2 * count:
        # Coarse pass on a few points, then the full score on the best.
        coarse = quick_scores(a, b, pool, max(settings.score_points // 4, 4))
        best = sorted(range(len(pool)), key=lambda i: (coarse[i], i))[: 2 * count]
        pool = [pool[i] for i in sorted(best)]
    scores = quick_scores(a, b, pool, settings.score_points)
    for i in sorted(range(len(pool)), key=lambda i: (scores[i], i))[:count]:
        yield pool[i][0], pool[i][1], float(scores[i])


def fit_copies(
    kind: str,
    a: PartGeometry,
    b: PartGeometry,
    threshold: float,
    settings: FitSettings | None = None,
    position: RelativePosition | None = None,
    axes: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    defer: bool = False,
) -> SymmetryFit | SharedFit | None:
    """:func:`fit_symmetry`, shared between pairs in the same relative position: with
    a = C_a(r_a) and b = C_b(r_b), pairs with the same references and equal
    ``C_a^-1 C_b`` differ by one motion D (a' = D a, b' = D b), so ``D S D^-1`` fits
    a' onto b' as S fits a onto b, of the same type and with the same error up to
    the copies' mismatch and the difference of the positions. Rows of slats,
    alternating slats of two widths or a grid of legs then fit each spacing once,
    not each pair. ``position``: the pair's :func:`relative_position` when the
    caller has it (one per pair, for every type); ``axes``: as for :func:`fit_symmetry`.

    A shared error holds for a pair to twice those differences
    (:func:`_decided_on_the_pair`); closer than that to the threshold, the pair's
    own dense error decides. ``defer``: a shared fit that holds comes back as a
    :class:`SharedFit`, its params left for the caller to compute with other pairs'."""
    settings = settings or FitSettings()
    position = position if position is not None else relative_position(a, b)
    reference = a.copy[0]
    key = ("fit", kind, *position.key, round(threshold / reference.radius, 9))
    memo = reference.motion_memo
    shared_fit = memo.get(key, _UNSEEN)
    if shared_fit is _UNSEEN:
        fit = fit_symmetry(kind, a, b, threshold, settings, axes)
        # Between copies of one reference the error was measured on it; else on a and b.
        measured = 0.0 if b.copy[0] is reference else a.copy_mismatch + b.copy_mismatch
        memo[key] = None if fit is None else (_in_reference_frame(a, fit), measured, position)
        if fit is None:
            return None
        return _decided_on_the_pair(a, b, fit, threshold, settings, measured)
    if shared_fit is None:
        return None
    (g_arrays, g_floats, error), measured, shared = shared_fit
    off = measured + position.distance_to(shared)
    _, p_a, t_a = a.copy
    if defer and not _near_threshold(a, b, error, threshold, off):
        pending = PendingParams(kind, *g_arrays, p_a, t_a, a.centroid, b.centroid)
        return SharedFit(kind, pending, error)
    matrix, translation = motion_of_pair(a.copy_floats, g_floats)
    ca, cb = tuple(a.centroid.tolist()), tuple(b.centroid.tolist())
    params = params_of_motion(kind, matrix, translation, ca, cb)
    fit = SymmetryFit(kind, np.array(matrix), np.array(translation), params, error)
    return _decided_on_the_pair(a, b, fit, threshold, settings, off)


_UNSEEN = object()  # a memo key not looked up before (None: no fit was found)


class PendingParams(NamedTuple):
    """What the params of a fit shared from an earlier pair are computed from
    (:func:`motion_of_pair`, then :func:`params_of_motion`): its ``kind``, its motion
    G in the frame of a's reference (``g_matrix`` (3, 3), ``g_translation`` (3,)),
    a's copy motion C_a (``p_a`` (3, 3), ``t_a`` (3,)) when the pair was visited, and
    the two centroids (3,)."""

    kind: str
    g_matrix: np.ndarray
    g_translation: np.ndarray
    p_a: np.ndarray
    t_a: np.ndarray
    centroid_a: np.ndarray
    centroid_b: np.ndarray


class SharedFit(NamedTuple):
    """:func:`fit_copies`' answer with ``defer``: a fit shared from an earlier pair whose
    ``error`` (shape units) holds for this pair, its ``params`` still to compute
    (:func:`partgraph.relations.shared_params.shared_params`, many pairs at once)."""

    type: str
    params: PendingParams
    error: float


def motion_of_pair(
    copy_a: tuple[vec3.Mat, vec3.Vec], g: tuple[vec3.Mat, vec3.Vec]
) -> tuple[vec3.Mat, vec3.Vec]:
    """``S = C_a G C_a^-1`` of a's copy motion C_a (P rows, t) and a motion G of its
    reference (matrix rows, translation), in plain floats: (S matrix rows, S translation)."""
    (p_a, t_a), (g_matrix, g_translation) = copy_a, g
    matrix = vec3.matmul(vec3.matmul(p_a, g_matrix), vec3.transpose(p_a))
    translation = vec3.sub(vec3.add(vec3.apply(p_a, g_translation), t_a), vec3.apply(matrix, t_a))
    return matrix, translation


def _in_reference_frame(
    a: PartGeometry, fit: SymmetryFit
) -> tuple[tuple[np.ndarray, np.ndarray], tuple[vec3.Mat, vec3.Vec], float]:
    """(G as arrays, G in plain floats, error) of a fit of a onto a partner, moved into
    the frame of a's reference: ``G = C_a^-1 S C_a`` (matrix, translation)."""
    _, p_a, t_a = a.copy
    matrix = p_a.T @ fit.matrix @ p_a
    translation = p_a.T @ (fit.matrix @ t_a + fit.translation - t_a)
    floats = (tuple(map(tuple, matrix.tolist())), tuple(translation.tolist()))
    return (matrix, translation), floats, fit.error


def _near_threshold(
    a: PartGeometry, b: PartGeometry, error: float, threshold: float, off: float
) -> bool:
    """Whether an error measured on surfaces ``off`` (shape units) from a's and b's may
    lie across the threshold from the pair's own (:func:`_decided_on_the_pair`)."""
    return abs(error - threshold) <= 2.0 * (a.copy_mismatch + b.copy_mismatch + off)


def _decided_on_the_pair(
    a: PartGeometry,
    b: PartGeometry,
    fit: SymmetryFit,
    threshold: float,
    settings: FitSettings,
    off: float,
) -> SymmetryFit:
    """A fit whose error was measured on surfaces ``off`` (shape units) from a's and b's
    references in their places (0: on a copy class's reference itself) holds for a
    and b to twice that plus their own mismatch; closer than that to the threshold,
    the pair's own dense error decides."""
    if not _near_threshold(a, b, fit.error, threshold, off):
        return fit
    error = fitting_error(
        a, b, fit.matrix, fit.translation, quantile=settings.quantile, dense=True, reuse=False
    )
    return SymmetryFit(fit.type, fit.matrix, fit.translation, fit.params, error)


SETTLED = 0.5
"""Once a pair's best fit of one type has an error below this fraction of the
threshold, the search skips candidates that would need ICP: the pair is decided
(any fit below the threshold decides it alike), and refining more candidates could
only lower an approximate error. Candidates that already lie on the partner are
still measured, so an exact fit is reported over an approximate one."""


def fit_symmetry(
    kind: str,
    a: PartGeometry,
    b: PartGeometry,
    threshold: float,
    settings: FitSettings | None = None,
    axes: Sequence[tuple[np.ndarray, np.ndarray]] = (),
) -> SymmetryFit | None:
    """Best transform of type ``kind`` mapping part a onto part b, or None when no
    candidate exists (e.g. no axis pairing fits). ``threshold`` (shape units) steers
    effort: refinement stops at the first fit well below it, candidates whose cheap
    score is far above it skip the exact error, and a best error between half the
    threshold and the threshold is re-measured on the dense samples. ``axes``:
    rotation axes (pivot (3,), unit direction (3,)) found between other siblings,
    tried before any search of a rotation (:func:`turns_about`)."""
    if kind not in SYMMETRY_TYPES:
        raise ValueError(f"{kind!r} is not a symmetry type; expected one of {SYMMETRY_TYPES}")
    settings = settings or FitSettings()
    best = _direct_fit(kind, a, b, threshold, settings, axes)
    if best is not None:
        return best
    for matrix, translation, score in _candidates_for(kind, a, b, settings):
        # A candidate that already lies on the partner (exact copies) needs no ICP;
        # one far off is not worth it (box candidates of a true pair land close).
        if score > 4.0 * threshold:
            continue
        if score > 0.05 * threshold:
            if best is not None and best.error < SETTLED * threshold:
                continue
            matrix, translation = refine(kind, a, b, matrix, translation, settings)
            if kind == "ROT_SYM" and matrix_to_axis_angle(matrix)[1] < settings.min_rotation:
                continue  # refined into a translation
            score = quick_scores(a, b, [(matrix, translation)], settings.icp_points)[0]
            if score > 3.0 * threshold:
                continue
        # Once a fit holds, only a better candidate matters: a worse one is measured
        # no further than it takes to see so.
        beating = best is not None and best.error < threshold
        beat = best.error if beating else threshold
        points, quantile = settings.error_points, settings.quantile
        error = fitting_error(a, b, matrix, translation, points, quantile, beat, probe=beating)
        if best is None or error < best.error:
            params = symmetry_params(kind, matrix, translation, a, b)
            best = SymmetryFit(kind, matrix, translation, params, error)
        if error < 0.25 * threshold:
            break
    if best is not None and 0.5 * threshold <= best.error < threshold:
        # Near the threshold a sampled maximum is seed-dependent; decide on 4x more
        # points (a larger sample can only raise the maximum).
        error = fitting_error(
            a, b, best.matrix, best.translation, quantile=settings.quantile, dense=True
        )
        best = SymmetryFit(kind, best.matrix, best.translation, best.params, max(error, best.error))
    return best


def half_turn_candidates(a: PartGeometry, b: PartGeometry) -> list[tuple[np.ndarray, np.ndarray]]:
    """Half-turns taking a's centroid onto b's: about axes through the centroids'
    midpoint, perpendicular to their offset, along a's frame axes (made
    perpendicular to the offset). Two copies side by side (legs, slats) are
    related by one of these whenever the part has a two-fold symmetry itself.
    (Plain floats: at most six axes, for every same-label pair.)"""
    ca, cb = tuple(a.centroid.tolist()), tuple(b.centroid.tolist())
    offset = vec3.sub(cb, ca)
    length = vec3.norm(offset)
    if length <= 1e-9 * max(a.radius, b.radius):
        return []
    along = tuple(x / length for x in offset)
    mid = tuple((x + y) / 2.0 for x, y in zip(ca, cb, strict=True))
    seen: set[tuple[float, ...]] = set()
    out = []
    for frame, _ in a.frames:
        for column in frame.T.tolist():
            u = vec3.sub(column, vec3.scale(along, vec3.dot(column, along)))
            norm = vec3.norm(u)
            if norm <= 0.1:
                continue
            # u and -u give the same half-turn, and both frames often share axes: one each.
            u = tuple(x / norm for x in u)
            if u[vec3.largest_component(u)] < 0:
                u = vec3.scale(u, -1.0)
            key = tuple(round(x, 6) for x in u)
            if key in seen:
                continue
            seen.add(key)
            matrix = [
                [2.0 * (u[i] * u[j]) - (1.0 if i == j else 0.0) for j in range(3)] for i in range(3)
            ]
            shift = vec3.sub(mid, tuple(vec3.dot(row, mid) for row in matrix))
            out.append((np.array(matrix), np.array(shift)))
    return out


def turns_about(
    axes: Sequence[tuple[np.ndarray, np.ndarray]],
    a: PartGeometry,
    b: PartGeometry,
    min_rotation: float,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rotations about known axes (pivot (3,), unit direction (3,)) taking a's centroid
    towards b's: by the angle between the centroids' offsets from the axis, for an
    axis the two centroids sit at the same height along and distance from (to 1e-3
    of the radius). Siblings in a ring (the legs of a swivel base) turn about one
    axis; the first pair's search finds it, the others take it from here."""
    scale = 1e-3 * max(a.radius, b.radius)
    out = []
    for pivot, axis in axes:
        ra, rb = a.centroid - pivot, b.centroid - pivot
        ha, hb = float(ra @ axis), float(rb @ axis)
        qa, qb = ra - ha * axis, rb - hb * axis
        na, nb = float(np.linalg.norm(qa)), float(np.linalg.norm(qb))
        if abs(ha - hb) > scale or abs(na - nb) > scale or min(na, nb) <= scale:
            continue
        angle = math.atan2(float(axis @ cross(qa, qb)), float(qa @ qb))
        if abs(angle) < min_rotation:
            continue
        out.append(rotation_transform(pivot, axis, angle))
    return out


def _direct_fit(
    kind: str,
    a: PartGeometry,
    b: PartGeometry,
    threshold: float,
    settings: FitSettings,
    axes: Sequence[tuple[np.ndarray, np.ndarray]] = (),
) -> SymmetryFit | None:
    """The fit of an exact pair without any search (most same-label siblings are
    exact copies): the direct candidate (for rotations, the best-scoring half-turn
    of :func:`half_turn_candidates`, then of the :func:`turns_about` known ``axes``)
    when its error is well below the threshold (as the search would stop at it),
    else None."""
    if kind != "ROT_SYM":
        direct = direct_candidate(kind, a, b)
        return None if direct is None else _exact_or_none(kind, a, b, *direct, threshold, settings)
    # Lazily: the known axes are tried only when no half-turn fits.
    groups = (half_turn_candidates, lambda a, b: turns_about(axes, a, b, settings.min_rotation))
    for candidates in groups:
        turns = candidates(a, b)
        if not turns:
            continue
        scores = quick_scores(a, b, turns, settings.score_points)
        best = int(np.argmin(scores))  # first on a tie
        if scores[best] > 0.05 * threshold:
            continue
        fit = _exact_or_none(kind, a, b, *turns[best], threshold, settings)
        if fit is not None:
            return fit
    return None


def _exact_or_none(
    kind: str,
    a: PartGeometry,
    b: PartGeometry,
    matrix: np.ndarray,
    translation: np.ndarray,
    threshold: float,
    settings: FitSettings,
) -> SymmetryFit | None:
    """The fit of this transform when its error is below a quarter of the threshold."""
    limit = 0.25 * threshold
    # A probe pays off where the candidate is likely to fail: between other parts than
    # copies of one reference (whose direct candidates mostly hold).
    probe = a.copy[0] is not b.copy[0]
    error = fitting_error(
        a, b, matrix, translation, settings.error_points, settings.quantile, limit, probe=probe
    )
    if error >= limit:
        return None
    params = symmetry_params(kind, matrix, translation, a, b)
    return SymmetryFit(kind, matrix, translation, params, error)


def symmetry_holds(
    kind: str,
    params: tuple[float, ...],
    mesh_a,
    mesh_b,
    tolerance: float,
    samples: int = 1000,
    seed: int = 12345,
) -> bool:
    """Independent check that the StructureNet params of a symmetry map mesh a onto
    mesh b everywhere: fresh samples of each surface (``seed``), mapped, are all
    within ``tolerance`` (shape units) of the other surface (exact distances).
    Used to score detections that a ground truth does not list."""
    matrix, translation = transform_from_params(kind, params)
    pts_a = np.asarray(sample_surface(mesh_a, count=samples, seed=seed))
    pts_b = np.asarray(sample_surface(mesh_b, count=samples, seed=seed + 1))
    forward = point_surface_distance(apply_transform(pts_a, matrix, translation), mesh_b)
    inv_m, inv_t = invert_transform(matrix, translation)
    backward = point_surface_distance(apply_transform(pts_b, inv_m, inv_t), mesh_a)
    return bool(max(forward.max(), backward.max()) <= tolerance)
