"""Latent interpolation: endpoints reproduce the reconstructions, partial interpolation
keeps the rest of A, files are written (a tiny model trained a few steps in the test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from metrics_toy_shapes import random_chairs, toy_chair

from partgraph.io.semantics import bundled_semantics
from partgraph.io.structurenet import shape_to_json
from partgraph_model.applications.interpolate import (
    InterpolationError,
    encode_with_feature,
    find_part,
    interpolate,
    interpolate_codes,
)
from partgraph_model.applications.sample import reconstruct_shapes
from partgraph_model.data import ShapeDataset
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.model import ModelConfig, StructureNetVAE


@pytest.fixture(scope="module")
def model() -> StructureNetVAE:
    torch.manual_seed(0)
    semantics = bundled_semantics("Chair")
    config = ModelConfig.from_semantics(semantics, feature=16, hidden=16, latent=16, max_depth=4)
    net = StructureNetVAE(config)
    data = ShapeDataset(random_chairs(3, seed=0), semantics)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(2):
        loss = LossWeights().total(net.losses(data.batch(range(3))))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return net.eval()


def _pair():
    a = toy_chair("A", seat=0.9, back=1.0, leg=0.5, legs=4)
    b = toy_chair("B", seat=1.1, back=0.5, leg=0.8, legs=2)
    return a, b


def _same_tree(x, y) -> None:
    """Same labels, structure and edges; boxes equal to float tolerance."""
    jx, jy = json.loads(shape_to_json(x)), json.loads(shape_to_json(y))

    def walk(p, q):
        assert p["label"] == q["label"]
        np.testing.assert_allclose(p["box"], q["box"], atol=1e-5)
        assert [e["type"] for e in p.get("edges", [])] == [e["type"] for e in q.get("edges", [])]
        assert len(p.get("children", [])) == len(q.get("children", []))
        for c, d in zip(p.get("children", []), q.get("children", []), strict=True):
            walk(c, d)

    walk(jx, jy)


def test_adapter_without_replacement_matches_the_model_encoder(model):
    a, b = _pair()
    mu, logvar = model.encode([a, b])
    for k, shape in enumerate((a, b)):
        mu_k, logvar_k, feat = encode_with_feature(model, shape)
        torch.testing.assert_close(mu_k, mu[k].detach(), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(logvar_k, logvar[k].detach(), atol=1e-5, rtol=1e-5)
        assert feat is None
    # Replacing a feature by the one it had changes nothing.
    node = find_part(a, "chair_back").id
    _, _, feat = encode_with_feature(model, a, node)
    again, _, _ = encode_with_feature(model, a, node, feat)
    torch.testing.assert_close(again, mu[0].detach(), atol=1e-5, rtol=1e-5)


def test_endpoints_reproduce_the_reconstructions(model, tmp_path):
    a, b = _pair()
    result = interpolate(model, a, b, tmp_path, steps=4)
    rec_a, rec_b = reconstruct_shapes(model, [a])[0], reconstruct_shapes(model, [b])[0]
    assert len(result.shapes) == 4
    _same_tree(result.shapes[0], rec_a)
    _same_tree(result.shapes[-1], rec_b)
    assert shape_to_json(result.shapes[0]) != shape_to_json(result.shapes[-1])
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "interpolation.png" in names
    for k in range(4):
        assert f"step_{k:02d}.json" in names and f"step_{k:02d}.obj" in names
    assert (tmp_path / "interpolation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_codes_are_linear_between_the_means(model):
    a, b = _pair()
    codes = interpolate_codes(model, a, b, steps=5)
    mu, _ = model.encode([a, b])
    torch.testing.assert_close(codes[2], (mu[0] + mu[1]).detach() / 2, atol=1e-6, rtol=1e-6)


def test_partial_interpolation_starts_at_a_and_moves(model):
    a, b = _pair()
    codes = interpolate_codes(model, a, b, steps=3, part="chair/chair_base")
    mu_a, _, _ = encode_with_feature(model, a)
    torch.testing.assert_close(codes[0], mu_a, atol=1e-6, rtol=1e-6)
    assert not torch.allclose(codes[0], codes[-1])
    # Only the base moves: the last code is A re-encoded around B's base feature.
    node_b = find_part(b, "chair_base").id
    _, _, feat_b = encode_with_feature(model, b, node_b)
    expected, _, _ = encode_with_feature(model, a, find_part(a, "chair_base").id, feat_b)
    torch.testing.assert_close(codes[-1], expected, atol=1e-6, rtol=1e-6)


def test_bad_requests_fail_clearly(model, tmp_path):
    a, b = _pair()
    with pytest.raises(InterpolationError, match=r"shape A: no part labelled 'chair_arm'"):
        interpolate_codes(model, a, b, part="chair_arm")
    with pytest.raises(InterpolationError, match="at least 2 steps"):
        interpolate(model, a, b, tmp_path, steps=1)
