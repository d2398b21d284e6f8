"""PointNet++ pieces against brute-force numpy references, and shapes through the layers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from partgraph_model.network.pointnet2 import (
    GlobalSetAbstraction,
    PointNet2Config,
    PointNet2Encoder,
    SetAbstraction,
    ball_query,
    farthest_point_sample,
    group_points,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fps_reference(points: np.ndarray, count: int, first: int = 0) -> list[int]:
    chosen = [first]
    while len(chosen) < count:
        d = np.array([min(np.linalg.norm(p - points[c]) for c in chosen) for p in points])
        chosen.append(int(np.argmax(d)))
    return chosen


def ball_reference(points: np.ndarray, centre: np.ndarray, radius: float, k: int) -> list[int]:
    d = np.linalg.norm(points - centre, axis=1)
    inside = [i for i in range(len(points)) if d[i] ** 2 <= radius**2]
    if not inside:
        return [int(np.argmin(d))] * k
    inside = inside[:k]
    return inside + [inside[0]] * (k - len(inside))


def test_farthest_point_sample_matches_brute_force():
    rng = np.random.default_rng(0)
    clouds = rng.normal(size=(3, 40, 3))
    got = farthest_point_sample(torch.as_tensor(clouds), 12)
    assert got.shape == (3, 12)
    for b in range(3):
        assert got[b].tolist() == fps_reference(clouds[b], 12)


def test_farthest_point_sample_with_generator_is_repeatable_and_distinct():
    clouds = torch.randn(2, 30, 3, generator=torch.Generator().manual_seed(1))
    a = farthest_point_sample(clouds, 30, torch.Generator().manual_seed(5))
    b = farthest_point_sample(clouds, 30, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    assert all(len(set(row.tolist())) == 30 for row in a)  # every point once
    for row in range(2):
        assert a[row].tolist() == fps_reference(clouds[row].numpy(), 30, int(a[row, 0]))


def test_farthest_point_sample_rejects_too_many():
    with pytest.raises(ValueError):
        farthest_point_sample(torch.zeros(1, 4, 3), 5)


@pytest.mark.parametrize("radius,k", [(0.5, 4), (1.0, 8), (0.05, 3)])
def test_ball_query_matches_brute_force(radius, k):
    rng = np.random.default_rng(2)
    clouds = rng.normal(size=(2, 50, 3)) * 0.7
    centres = rng.normal(size=(2, 7, 3)) * 0.7
    got = ball_query(torch.as_tensor(clouds), torch.as_tensor(centres), radius, k)
    assert got.shape == (2, 7, k)
    for b in range(2):
        for s in range(7):
            assert got[b, s].tolist() == ball_reference(clouds[b], centres[b, s], radius, k)


def test_ball_query_chunked_equals_whole(monkeypatch):
    import partgraph_model.network.pointnet2 as pn2

    clouds, centres = torch.randn(5, 60, 3), torch.randn(5, 9, 3)
    whole = ball_query(clouds, centres, 0.8, 6)
    monkeypatch.setattr(pn2, "BALL_QUERY_MAX_ELEMENTS", 60 * 9)  # one shape a chunk
    assert torch.equal(whole, ball_query(clouds, centres, 0.8, 6))


def test_group_points_is_relative_coordinates_then_features():
    xyz = torch.randn(2, 10, 3)
    feats = torch.randn(2, 10, 4)
    centres = xyz[:, :3]
    index = torch.randint(10, (2, 3, 5))
    grouped = group_points(xyz, feats, centres, index)
    assert grouped.shape == (2, 3, 5, 7)
    b, s, j = 1, 2, 4
    i = int(index[b, s, j])
    assert torch.allclose(grouped[b, s, j, :3], xyz[b, i] - centres[b, s])
    assert torch.allclose(grouped[b, s, j, 3:], feats[b, i])


def test_shapes_through_the_layers_and_batch_independence():
    torch.manual_seed(0)
    xyz = torch.rand(3, 200, 3) * 2 - 1
    sa = SetAbstraction(32, 0.4, 8, 0, [16, 24])
    centres, feats = sa(xyz, None)
    assert centres.shape == (3, 32, 3) and feats.shape == (3, 32, 24)
    sa2 = SetAbstraction(8, 0.8, 8, 24, [32])
    c2, f2 = sa2(centres, feats)
    assert c2.shape == (3, 8, 3) and f2.shape == (3, 8, 32)
    assert GlobalSetAbstraction(32, [40])(c2, f2).shape == (3, 40)
    config = PointNet2Config(
        out=12,
        layers=[{"centres": 32, "radius": 0.4, "neighbours": 8, "widths": [16]}],
        global_widths=[32],
        head_hidden=16,
    )
    encoder = PointNet2Encoder(config)
    codes = encoder(xyz)
    assert codes.shape == (3, 12)
    assert torch.allclose(encoder(xyz[1:2]), codes[1:2], atol=1e-6)  # no batch coupling
    assert PointNet2Config.from_dict(config.to_dict()) == config
