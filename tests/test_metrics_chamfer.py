"""Chamfer matrices (both reductions, chunking, symmetric mode) and box surface sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from partgraph.hierarchy import Box, Part, Shape
from partgraph_model.metrics.chamfer import (
    block_shape,
    chamfer_matrices,
    chamfer_pair,
)
from partgraph_model.metrics.sampling import SamplingError, sample_box_surface, sample_boxes
from partgraph_model.ops.nearest import chamfer
from partgraph_model.runs.device import resolve_device


def test_hand_computed_values():
    a = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    b = np.array([[[0.0, 0.0, 0.0]], [[3.0, 4.0, 0.0]]])
    m = chamfer_matrices(a, b, dtype=torch.float64)
    # a -> b0 minima: 0, 1 (squared); b0 -> a: 0.
    assert m.squared[0, 0] == pytest.approx(0.5)
    assert m.euclidean[0, 0] == pytest.approx((0.5 + 0.0) / 2)
    # a -> b1: 25, 20 squared (5, sqrt 20); b1 -> a: 20.
    assert m.squared[0, 1] == pytest.approx(22.5 + 20.0)
    assert m.euclidean[0, 1] == pytest.approx(((5 + np.sqrt(20)) / 2 + np.sqrt(20)) / 2)


def test_matrix_matches_direct_pairs_in_any_chunking():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 50, 3)) * 0.5
    b = rng.normal(size=(5, 40, 3)) * 0.5
    reference_sq = np.array([[chamfer_pair(x, y)[0] for y in b] for x in a])
    reference_eu = np.array([[chamfer_pair(x, y)[1] for y in b] for x in a])
    for max_elements in (1, 50 * 40 * 3, 1 << 24):
        m = chamfer_matrices(a, b, max_elements=max_elements)
        np.testing.assert_allclose(m.squared, reference_sq, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(m.euclidean, reference_eu, rtol=1e-4, atol=1e-4)


def test_symmetric_mode_equals_full_matrix():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(9, 30, 3)).astype(np.float32)
    full = chamfer_matrices(a, a, dtype=torch.float64)
    done = []
    half = chamfer_matrices(a, None, dtype=torch.float64, max_elements=4 * 900,
                            progress=done.append)  # fmt: skip
    np.testing.assert_allclose(half.squared, full.squared, atol=1e-12)
    np.testing.assert_allclose(half.euclidean, full.euclidean, atol=1e-6)
    assert np.all(np.diag(half.squared) == 0)
    assert sum(done) == 9 * 10 // 2  # the pairs a progress bar expects


def test_identical_clouds_are_zero_and_distance_is_symmetric():
    rng = np.random.default_rng(5)
    a = rng.random((3, 64, 3))
    m = chamfer_matrices(a, a[::-1].copy(), dtype=torch.float64)
    assert m.squared[0, 2] == pytest.approx(0.0, abs=1e-12)
    assert m.euclidean[1, 1] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(m.squared[:, ::-1], m.squared[:, ::-1].T, atol=1e-12)


def test_gemm_tiles_within_a_pair_agree_with_kdtree():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(5, 70, 3)).astype(np.float32) * 0.5
    b = rng.normal(size=(4, 90, 3)).astype(np.float32) * 0.5
    for second in (b, None):
        # A small budget: blocks of one pair, tiles of 22 rows (not dividing 70).
        gemm = chamfer_matrices(a, second, backend="gemm", max_elements=2000)
        tree = chamfer_matrices(a, second, backend="kdtree", threads=1)
        np.testing.assert_allclose(gemm.squared, tree.squared, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(gemm.euclidean, tree.euclidean, rtol=1e-4, atol=1e-5)
    assert tree.squared.shape == (5, 5) and gemm.squared.shape == (5, 5)


def test_block_shape_respects_memory_budget():
    ca, cb = block_shape(2048, 2048, 1 << 25, 1000, 1000)
    assert ca * cb * 2048 * 2048 <= 1 << 25 and ca * cb >= 1
    assert block_shape(10, 10, 1, 5, 5) == (1, 1)


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match=r"\(N, P, 3\)"):
        chamfer_matrices(np.zeros((2, 5, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        chamfer_matrices(np.full((1, 4, 3), np.nan))


def test_device_auto_pick():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")


def test_weighted_euclidean_chamfer():
    pa = torch.tensor([[0.0, 0, 0], [2.0, 0, 0]])
    pb = torch.tensor([[0.0, 0, 0]])
    weights = (torch.tensor([0.25, 0.75]), torch.tensor([1.0]))
    value = chamfer(pa, pb, weights=weights, squared=False, reduction="mean")
    assert float(value) == pytest.approx((0.75 * 2.0 + 0.0) / 2)


# ---------------------------------------------------------------------------
# Sampling


def _box(center, size, angle=0.0):
    c, s = np.cos(angle), np.sin(angle)
    return Box(np.array(center, float), np.array(size, float),
               np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))  # fmt: skip


def _distance_to_box_surface(points, box):
    local = (points - box.center) @ box.rotation
    half = box.size / 2
    outside = np.linalg.norm(np.maximum(np.abs(local) - half, 0), axis=1)
    inside = np.min(half - np.abs(local), axis=1)
    return np.where(outside > 0, outside, np.abs(inside))


def test_samples_lie_on_box_surfaces_area_weighted():
    big, small = _box([0, 0, 0], [1.0, 1.0, 1.0], 0.3), _box([3, 0, 0], [0.5, 0.5, 0.5])
    pts = sample_boxes([big, small], 4000, seed=1)
    on_big = _distance_to_box_surface(pts, big) < 1e-9
    on_small = _distance_to_box_surface(pts, small) < 1e-9
    assert np.all(on_big | on_small)
    # Areas 6 and 1.5: a fifth of the points on the small box.
    assert on_small.mean() == pytest.approx(0.2, abs=0.03)
    # Uniform on the big box's faces: each face gets about a sixth.
    local = (pts[on_big] - big.center) @ big.rotation
    top = np.isclose(local[:, 2], 0.5)
    assert top.mean() == pytest.approx(1 / 6, abs=0.03)


def test_sampling_is_deterministic_and_needs_boxes():
    root = Part(
        "chair",
        children=[
            Part("chair_seat", box=_box([0, 0, 0], [1, 0.1, 1])),
            Part("chair_back", box=_box([0, 0.5, -0.5], [1, 1, 0.1])),
        ],
    )
    shape = Shape(root, anno_id="s1")
    a, b = sample_box_surface(shape, 256, seed=7), sample_box_surface(shape, 256, seed=7)
    assert a.shape == (256, 3) and a.tobytes() == b.tobytes()
    assert sample_box_surface(shape, 256, seed=8).tobytes() != a.tobytes()
    shape.root.children[1].box = None
    with pytest.raises(SamplingError, match=r"shape s1, part 2 \(chair/chair_back\): no box"):
        sample_box_surface(shape, 16)
    with pytest.raises(SamplingError, match="no surface area"):
        sample_boxes([_box([0, 0, 0], [0, 0, 1])], 8, name="flat")


def test_kdtree_and_gemm_backends_agree():
    rng = np.random.default_rng(6)
    a = rng.normal(size=(5, 80, 3)).astype(np.float32)
    b = rng.normal(size=(4, 60, 3)).astype(np.float32)
    for second in (b, None):
        tree = chamfer_matrices(a, second, backend="kdtree", threads=2)
        dense = chamfer_matrices(a, second, backend="gemm", dtype=torch.float64)
        np.testing.assert_allclose(tree.squared, dense.squared, atol=1e-9)
        np.testing.assert_allclose(tree.euclidean, dense.euclidean, atol=1e-6)
    with pytest.raises(ValueError, match="unknown chamfer backend"):
        chamfer_matrices(a, b, backend="faiss")


def test_degenerate_boxes_can_be_sampled_when_asked():
    segment = _box([0, 0, 0], [1.0, 0, 0])
    with pytest.raises(SamplingError, match="shape seg: the leaf boxes have no surface area"):
        sample_boxes([segment], 8, name="seg")
    pts = sample_boxes([segment], 64, name="seg", allow_degenerate=True)
    assert np.allclose(pts[:, 1:], 0) and np.all(np.abs(pts[:, 0]) <= 0.5 + 1e-12)
