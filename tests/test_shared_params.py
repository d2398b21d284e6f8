"""Params of shared symmetry fits computed many at once: the same floats as one at a time."""

from __future__ import annotations

import numpy as np
import pytest

from partgraph.geometry.rotation import axis_angle_to_matrix, signed_permutations
from partgraph.hierarchy import PartMesh
from partgraph.relations import shared_params as sp
from partgraph.relations.detect import RelationConfig, detect_sibling_relations
from partgraph.relations.symmetry import PendingParams


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _motion(kind: str, rng: np.random.Generator, k: int) -> tuple[np.ndarray, np.ndarray]:
    """A motion G of the given type (half-turns and tiny turns included)."""
    if kind == "TRANS_SYM":
        return np.eye(3), rng.normal(size=3)
    if kind == "REF_SYM":
        n = _unit(rng) if k % 3 else np.eye(3)[k % 2]  # axis-aligned planes too
        return np.eye(3) - 2.0 * np.outer(n, n), 2.0 * rng.normal() * n
    axis = _unit(rng) if k % 4 else np.eye(3)[k % 3]
    angle = (np.pi, 1e-7, 0.5 * np.pi, rng.uniform(0.1, 3.0))[k % 4]
    matrix = axis_angle_to_matrix(axis, angle)
    offset = rng.normal(size=3)
    return matrix, offset - axis * (offset @ axis)


def _pending(kind: str, count: int, seed: int) -> list[PendingParams]:
    rng = np.random.default_rng(seed)
    signed, _ = signed_permutations()
    out = []
    for k in range(count):
        g_matrix, g_translation = _motion(kind, rng, k)
        # Copy motions: signed permutations (mirrors too) and general turns.
        p_a = (
            signed[k % len(signed)]
            if k % 2
            else axis_angle_to_matrix(_unit(rng), rng.uniform(0, 3))
        )
        ca = rng.normal(size=3)
        cb = ca.copy() if k % 5 == 0 else rng.normal(size=3)  # coincident centroids too
        out.append(PendingParams(kind, g_matrix, g_translation, p_a, rng.normal(size=3), ca, cb))
    return out


@pytest.mark.parametrize("kind", ["TRANS_SYM", "REF_SYM", "ROT_SYM"])
def test_many_at_once_gives_the_floats_of_one_at_a_time(kind: str) -> None:
    pending = _pending(kind, 200, seed=len(kind))
    one = [sp._one(p) for p in pending]
    many = sp.shared_params(pending)
    assert len(many) == len(one)
    for a, b in zip(many, one, strict=True):
        assert [float.hex(x) for x in a] == [float.hex(x) for x in b]


def test_mixed_kinds_come_back_in_order() -> None:
    pending = [
        p for k in range(40) for p in (_pending(("TRANS_SYM", "REF_SYM", "ROT_SYM")[k % 3], 1, k))
    ]
    params = sp.shared_params(pending)
    assert [len(p) for p in params] == [
        {"TRANS_SYM": 3, "REF_SYM": 6, "ROT_SYM": 7}[p.kind] for p in pending
    ]
    assert params == [sp._one(p) for p in pending]


def _slat(x: float) -> PartMesh:
    """A box slat 0.05 x 0.6 x 0.02 at x."""
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=float)
    vertices = corners * [0.05, 0.6, 0.02] + [x, 0.0, 0.0]
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]
    )  # fmt: skip
    return PartMesh(vertices, faces)


def test_a_row_of_copies_gets_the_same_edges_batched_or_not(monkeypatch) -> None:
    """Forty evenly spaced slats: 780 pairs, all symmetric, most sharing an earlier
    pair's fit, so their params are computed in batches; forcing every batch down
    the one-at-a-time path must give the very same edges."""
    meshes = [_slat(0.1 * k) for k in range(40)]
    labels = ["slat"] * len(meshes)
    batched = detect_sibling_relations(meshes, labels, RelationConfig())
    monkeypatch.setattr(sp, "SMALL_BATCH", 10**9)
    single = detect_sibling_relations(meshes, labels, RelationConfig())
    assert batched == single
    kinds = {e.type for e in batched}
    assert {"TRANS_SYM", "REF_SYM", "ROT_SYM"} <= kinds
    trans = [e for e in batched if e.type == "TRANS_SYM"]
    assert len(trans) == 780
    for e in trans:  # b = a + t: the spacing times the index difference
        assert e.params == pytest.approx((0.1 * (e.part_b - e.part_a), 0.0, 0.0), abs=1e-9)
