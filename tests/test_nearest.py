"""The nearest-neighbour / chamfer kernel against brute force: values, indices, gradients,
weights, reductions, chunk and tile boundaries, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from partgraph_model.ops import nearest as kernel
from partgraph_model.ops.nearest import (
    block_minima,
    chamfer,
    exact_squared_distances,
    nearest,
    nearest_indices,
    squared_distances,
)


def brute_squared(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., P, 3), (..., Q, 3) float64 -> (..., P, Q) by differences."""
    return ((a[..., :, None, :] - b[..., None, :, :]) ** 2).sum(-1)


def brute_chamfer(a, b, weights=None, squared=True, reduction="sum") -> np.ndarray:
    d = brute_squared(a, b)
    forward, backward = d.min(-1), d.min(-2)
    if not squared:
        forward, backward = np.sqrt(forward), np.sqrt(backward)
    if weights is None:
        total = forward.mean(-1) + backward.mean(-1)
    else:
        total = (forward * weights[0]).sum(-1) + (backward * weights[1]).sum(-1)
    return total if reduction == "sum" else total / 2


def clouds(*shapes, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=s) for s in shapes]


def simplex_weights(shape, seed):
    w = np.random.default_rng(seed).random(shape) + 0.1
    return w / w.sum(-1, keepdims=True)


def test_squared_distances_match_differences_and_broadcast():
    a, b = clouds((2, 1, 17, 3), (1, 3, 11, 3))
    got = squared_distances(torch.tensor(a), torch.tensor(b))
    assert got.shape == (2, 3, 17, 11)
    want = brute_squared(np.broadcast_to(a, (2, 3, 17, 3)), np.broadcast_to(b, (2, 3, 11, 3)))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-12)
    exact = exact_squared_distances(torch.tensor(a), torch.tensor(b))
    np.testing.assert_allclose(exact.numpy(), want, rtol=1e-15, atol=0)


def test_squared_distances_never_negative():
    # Equal points far from the origin: the expansion cancels |a|^2 ~ 3e4 against itself.
    a = torch.full((1, 5, 3), 100.0) + torch.rand(1, 5, 3)
    d = squared_distances(a, a)
    assert (d >= 0).all() and torch.diagonal(d, dim1=1, dim2=2).max() < 1e-2


def test_nearest_values_indices_and_gradient():
    a, b = clouds((4, 23, 3), (4, 31, 3), seed=1)
    ta, tb = torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True)
    value, index = nearest(ta, tb)
    d = brute_squared(a, b)
    np.testing.assert_array_equal(index.numpy(), d.argmin(-1))
    np.testing.assert_allclose(value.detach().numpy(), d.min(-1), rtol=1e-14)
    # The gradient is that of min over the full matrix.
    value.sum().backward()
    ra, rb = torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True)
    full = ((ra[:, :, None] - rb[:, None]) ** 2).sum(-1)
    full.min(-1).values.sum().backward()
    np.testing.assert_allclose(ta.grad.numpy(), ra.grad.numpy(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(tb.grad.numpy(), rb.grad.numpy(), rtol=1e-12, atol=1e-14)


def test_gradcheck_float64():
    a, b = clouds((2, 6, 3), (2, 5, 3), seed=2)
    ta, tb = torch.tensor(a, requires_grad=True), torch.tensor(b, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: nearest(x, y)[0], (ta, tb))
    wa, wb = torch.tensor(simplex_weights((2, 6), 3)), torch.tensor(simplex_weights((2, 5), 4))
    for weights in (None, (wa, wb)):
        for squared in (True, False):
            assert torch.autograd.gradcheck(
                lambda x, y, w=weights, s=squared: chamfer(x, y, weights=w, squared=s), (ta, tb)
            )


@pytest.mark.parametrize("weighted", [False, True])
@pytest.mark.parametrize("squared", [True, False])
@pytest.mark.parametrize("reduction", ["sum", "mean"])
@pytest.mark.parametrize("grad", [False, True])
def test_chamfer_every_variant_matches_brute_force(weighted, squared, reduction, grad):
    a, b = clouds((3, 40, 3), (3, 27, 3), seed=5)
    w = (simplex_weights((3, 40), 6), simplex_weights((3, 27), 7)) if weighted else None
    tw = None if w is None else tuple(torch.tensor(x) for x in w)
    ta = torch.tensor(a, requires_grad=grad)
    got = chamfer(ta, torch.tensor(b), weights=tw, squared=squared, reduction=reduction)
    want = brute_chamfer(a, b, w, squared, reduction)
    assert got.shape == (3,)
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-10)


def test_chamfer_of_every_pair_by_broadcasting():
    a, b = clouds((2, 30, 3), (4, 20, 3), seed=8)
    got = chamfer(torch.tensor(a)[:, None], torch.tensor(b)[None])
    want = [[brute_chamfer(x, y) for y in b] for x in a]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10)


def test_chamfer_of_a_set_with_itself_is_zero_and_2d_sets_work():
    (a,) = clouds((12, 3), seed=9)
    ta = torch.tensor(a)
    assert float(chamfer(ta, ta)) == 0.0
    weights = (torch.full((12,), 1 / 12, dtype=torch.float64),) * 2
    assert float(chamfer(ta, ta, weights=weights)) == pytest.approx(0.0, abs=1e-12)


def test_hand_computed_weighted_and_mean_reduction():
    a = torch.tensor([[0.0, 0, 0], [2.0, 0, 0]])
    b = torch.tensor([[0.0, 0, 0]])
    weights = (torch.tensor([0.25, 0.75]), torch.tensor([1.0]))
    assert float(chamfer(a, b, weights=weights)) == pytest.approx(0.75 * 4.0)
    assert float(chamfer(a, b, squared=False, reduction="mean")) == pytest.approx(1.0 / 2)


@pytest.mark.parametrize("batch", [1, 5, 7])
def test_chunk_boundaries_do_not_change_results(monkeypatch, batch):
    a, b = clouds((batch, 9, 3), (batch, 13, 3), seed=10)
    ta, tb = torch.tensor(a), torch.tensor(b)
    whole = nearest(ta, tb), nearest_indices(ta, tb), chamfer(ta, tb)
    monkeypatch.setattr(kernel, "CHUNK_PAIRS", 2 * 9 * 13)  # chunks of 2 searches
    chunked = nearest(ta, tb), nearest_indices(ta, tb), chamfer(ta, tb)
    for x, y in zip(whole[:2], chunked[:2], strict=True):
        assert all(torch.equal(u, v) for u, v in zip(x, y, strict=True))
    assert torch.equal(whole[2], chunked[2])
    np.testing.assert_array_equal(chunked[1][0].numpy(), brute_squared(a, b).argmin(-1))
    np.testing.assert_array_equal(chunked[1][1].numpy(), brute_squared(a, b).argmin(-2))


@pytest.mark.parametrize("tile", [1, 7, 24, 25, 26, 3 * 25 * 4 - 1, 10_000])
def test_block_minima_in_any_tiling(tile):
    a, b = clouds((3, 25, 3), (4, 19, 3), seed=11)
    a_to_b, b_to_a = block_minima(torch.tensor(a), torch.tensor(b), tile)
    d = brute_squared(a[:, None], b[None])  # (3, 4, 25, 19)
    np.testing.assert_allclose(a_to_b.numpy(), d.min(-1), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(b_to_a.numpy(), d.min(-2), rtol=1e-9, atol=1e-12)


def test_empty_batch_and_bad_input():
    assert chamfer(torch.zeros(0, 5, 3), torch.zeros(0, 4, 3)).shape == (0,)
    with pytest.raises(ValueError, match="batch sizes differ"):
        chamfer(torch.zeros(2, 5, 3), torch.zeros(3, 5, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., P, 3\)"):
        nearest(torch.zeros(2, 5, 2), torch.zeros(2, 5, 2))
    with pytest.raises(ValueError, match="empty point set"):
        chamfer(torch.zeros(2, 0, 3), torch.zeros(2, 5, 3))
    with pytest.raises(ValueError, match="unknown chamfer reduction"):
        chamfer(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), reduction="max")
