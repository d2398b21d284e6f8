"""Generation metrics (quality, coverage, MMD-CD, COV, 1-NNA) on toy sets with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from partgraph_model.metrics.generation import (
    GenerationProtocol,
    cov,
    coverage_distance,
    generation_metrics,
    mmd,
    num_pairs,
    one_nna,
    quality,
)


def test_hand_matrix_values():
    # 3 generated (rows) x 2 reference (columns).
    d_gr = np.array([[1.0, 4.0], [2.0, 3.0], [5.0, 0.5]])
    assert quality(d_gr) == pytest.approx((1.0 + 2.0 + 0.5) / 3)
    assert coverage_distance(d_gr) == pytest.approx((1.0 + 0.5) / 2)
    assert mmd(d_gr) == coverage_distance(d_gr)
    assert cov(d_gr) == 1.0
    assert cov(np.array([[1.0, 4.0], [2.0, 3.0]])) == 0.5


def test_one_nna_hand_case():
    # g0, g1 close together; r0 close to g1 but closer still to r1.
    d_gg = np.array([[0.0, 1.0], [1.0, 0.0]])
    d_rr = np.array([[0.0, 0.5], [0.5, 0.0]])
    d_gr = np.array([[3.0, 3.0], [0.8, 3.0]])
    # NN: g0 -> g1 (right), g1 -> r0 (wrong), r0 -> r1 (right), r1 -> r0 (right).
    assert one_nna(d_gr, d_gg, d_rr) == pytest.approx(0.75)


def _clusters(centres, per, spread, rng, points=64):
    clouds = []
    for c in centres:
        for _ in range(per):
            clouds.append(np.asarray(c) + rng.normal(scale=0.05, size=(points, 3)) * spread)
    return np.stack(clouds).astype(np.float32)


def test_identical_sets():
    rng = np.random.default_rng(0)
    ref = _clusters([[0, 0, 0], [1, 0, 0], [0, 1, 0]], 3, 1.0, rng)
    m = generation_metrics(ref.copy(), ref)
    assert m["quality"] == pytest.approx(0.0, abs=1e-3)
    assert m["coverage"] == pytest.approx(0.0, abs=1e-3)
    assert m["mmd_cd"] == pytest.approx(0.0, abs=1e-5)
    assert m["cov_cd"] == 1.0
    # Every shape's nearest neighbour is its own copy in the other set.
    assert m["nna_cd"] == 0.0


def test_mode_collapse_and_disjoint_sets():
    rng = np.random.default_rng(1)
    ref = _clusters([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], 2, 1.0, rng)
    collapsed = _clusters([[0, 0, 0]], 6, 1.0, rng)
    m = generation_metrics(collapsed, ref)
    assert m["cov_cd"] <= 2 / 8  # only the two shapes of the first cluster can be hit
    assert m["mmd_cd"] > 2.0  # three of four clusters are 2 away: squared ~ 8 both ways
    far = collapsed + np.float32(10.0)
    m_far = generation_metrics(far, ref)
    assert m_far["nna_cd"] == 1.0
    assert m_far["quality"] > m["quality"]


def test_same_distribution_scores_near_half():
    rng = np.random.default_rng(2)
    centres = rng.random((20, 3)) * 4
    gen = _clusters(centres, 1, 1.0, rng)
    ref = _clusters(centres, 1, 1.0, rng)
    m = generation_metrics(gen, ref)
    # Each generated cloud is a fresh draw of a reference cloud: the classifier's nearest
    # neighbour is the twin from the other set.
    assert m["nna_cd"] < 0.2
    assert m["cov_cd"] > 0.9


def test_counts_and_errors():
    assert num_pairs(1000, 1000) == 1000 * 1000 + 2 * 500500
    p = GenerationProtocol(num_generated=10, num_reference=5)
    assert p.to_dict()["points_per_shape"] == 2048
    with pytest.raises(ValueError, match="0 generated"):
        generation_metrics(np.zeros((0, 4, 3)), np.zeros((2, 4, 3)))
