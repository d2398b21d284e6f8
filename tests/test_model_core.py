"""partgraph_model: box geometry, matching, tensor shapes and batched == per-shape losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from partgraph.hierarchy import EDGE_TYPES, MAX_CHILDREN, Box
from partgraph.io.semantics import bundled_semantics
from partgraph_model.data import ShapeDataset
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.matching import assign_rows, match_children
from partgraph_model.network.model import LOSS_NAMES, ModelConfig, StructureNetVAE
from partgraph_model.ops.boxes import (
    box_distance,
    box_point_weights,
    box_points,
    orientation_loss,
    relation_params,
    sym_transform,
    unit_cube_samples,
)
from partgraph_model.testing.reference import reference_losses
from partgraph_model.testing.synthetic import random_shape

SEM = bundled_semantics("Chair")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_model(seed: int = 0, **kwargs) -> StructureNetVAE:
    torch.manual_seed(seed)
    config = ModelConfig.from_semantics(SEM, feature=32, hidden=32, latent=16, **kwargs)
    return StructureNetVAE(config)


def quat_box(center, size, axis_angle=(0.0, 1.0, 0.0, 0.0)) -> torch.Tensor:
    axis = np.asarray(axis_angle[:3], float)
    half = axis_angle[3] / 2
    q = [np.cos(half), *(np.sin(half) * axis / np.linalg.norm(axis))]
    return torch.tensor([*center, *size, *q], dtype=torch.float64)


# -- boxes -------------------------------------------------------------------


def test_unit_cube_samples_lie_on_the_surface_and_weights_follow_face_area():
    cube = unit_cube_samples(3)
    assert cube.points.shape == (54, 3)
    assert torch.allclose(cube.points.abs().max(dim=1).values, torch.full((54,), 0.5))
    box = quat_box((0, 0, 0), (2.0, 1.0, 0.5))
    w = box_point_weights(box, cube.to("cpu", torch.float64))
    assert w.sum().item() == pytest.approx(1.0)
    # Faces normal to x have area 1 * 0.5, normal to z have area 2 * 1: weights 1 : 4.
    assert w[cube.axis == 0][0] / w[cube.axis == 2][0] == pytest.approx(0.25)


def test_box_distance_zero_for_equal_boxes_and_their_reparametrisations():
    cube = unit_cube_samples(3).to("cpu", torch.float64)
    a = quat_box((0.1, 0.2, 0.3), (0.4, 0.2, 0.1), (0, 1, 0, 0.3))
    # The same box with axes x and z swapped (a quarter turn about y, sizes permuted).
    b = quat_box((0.1, 0.2, 0.3), (0.1, 0.2, 0.4), (0, 1, 0, 0.3 + np.pi / 2))
    assert box_distance(a, a, cube).item() == pytest.approx(0.0, abs=1e-12)
    assert box_distance(a, b, cube).item() == pytest.approx(0.0, abs=1e-12)
    assert orientation_loss(a, b).item() == pytest.approx(0.0, abs=1e-12)
    shifted = a.clone()
    shifted[0] += 0.5
    # Every sample moves by 0.5: the squared chamfer is at most 2 * 0.25, and above 0.
    d = box_distance(a, shifted, cube).item()
    assert 0.0 < d <= 0.5 + 1e-9
    tilted = quat_box((0.1, 0.2, 0.3), (0.4, 0.2, 0.1), (1, 0, 0, 0.6))
    assert orientation_loss(a, tilted).item() > 0.05


def test_box_points_match_partgraph_box_corners_convention():
    box = Box.from_quat10(quat_box((0.3, -0.2, 0.1), (0.5, 0.3, 0.2), (1, 1, 0, 0.7)).numpy())
    q = torch.tensor(box.to_quat10())
    cube = unit_cube_samples(1).to("cpu", torch.float64)
    pts = box_points(q, cube).numpy()  # face centres
    local = (pts - box.center) @ box.rotation
    assert np.allclose(np.abs(local).max(axis=1), np.repeat(box.size / 2, 2)[[0, 1, 2, 3, 4, 5]])


def test_sym_transforms_map_a_box_onto_its_copy():
    cube = unit_cube_samples(3).to("cpu", torch.float64)
    a = quat_box((0.3, 0.1, 0.0), (0.1, 0.5, 0.2), (0, 1, 0, 0.4))
    mirrored = quat_box((-0.3, 0.1, 0.0), (0.1, 0.5, 0.2), (0, 1, 0, -0.4))
    moved = quat_box((0.3, 0.1, 0.7), (0.1, 0.5, 0.2), (0, 1, 0, 0.4))
    turned = quat_box((0.0, 0.1, 0.3), (0.1, 0.5, 0.2), (0, 1, 0, 0.4 - np.pi / 2))
    pairs = [(mirrored, "REF_SYM"), (moved, "TRANS_SYM"), (turned, "ROT_SYM")]
    for b, kind in pairs:
        types = torch.tensor([EDGE_TYPES.index(kind)])
        rot, trans = sym_transform(a[None], b[None], types)
        mapped = box_points(a, cube) @ rot[0].T + trans[0]
        target = box_points(b, cube)
        d = torch.cdist(mapped, target).min(dim=1).values.max().item()
        assert d < 1e-6, kind
        ((params, dist),) = relation_params(a[None].float(), b[None].float(), types, cube)
        assert len(params) == {"REF_SYM": 6, "TRANS_SYM": 3, "ROT_SYM": 7}[kind]
        assert dist < 1e-3
    ((params, _),) = relation_params(a[None].float(), turned[None].float(), torch.tensor([1]), cube)
    assert abs(abs(params[4]) - 1.0) < 1e-5  # the axis is y
    assert params[6] == pytest.approx(np.pi / 2, abs=1e-4)


# -- matching -------------------------------------------------------------------


def test_hungarian_assignment_per_graph_rows():
    cost = torch.tensor(
        [[5.0, 1.0, 9.0], [1.0, 2.0, 9.0], [0.0, 9.0, 9.0], [9.0, 9.0, 1.0], [9.0, 0.5, 0.2]]
    )
    graph = torch.tensor([0, 0, 1, 1, 1])
    assert assign_rows(cost, graph).tolist() == [1, 0, 0, 2, 1]


def test_matching_recovers_a_permutation_of_the_children():
    cube = unit_cube_samples(3)
    rng = np.random.default_rng(0)
    gt = torch.tensor(
        np.concatenate([rng.uniform(-1, 1, (4, 3)), rng.uniform(0.1, 0.5, (4, 3)),
                        np.tile([1.0, 0, 0, 0], (4, 1))], axis=1),
        dtype=torch.float32,
    )  # fmt: skip
    perm = [3, 7, 0, 5]
    pred = torch.zeros(1, MAX_CHILDREN, 10)
    pred[..., 3:6] = 0.01
    pred[..., 6] = 1.0
    pred[0, perm] = gt
    slot, cost = match_children(gt, pred, torch.zeros(4, dtype=torch.long), cube)
    assert slot.tolist() == perm
    assert cost.shape == (4, MAX_CHILDREN)


# -- model -------------------------------------------------------------------


def test_tensor_shapes_of_every_stage():
    model = small_model()
    shapes = [random_shape(i) for i in range(3)]
    batch = ShapeDataset(shapes, SEM).batch([0, 1, 2])
    n_labels = len(SEM)
    assert batch.geometry.shape == (sum(len(s.parts()) for s in shapes), 10)
    assert len(batch.levels) == max(s.depth() for s in shapes) - 1
    for lv in batch.levels:
        m, g = lv.child_node.shape[0], lv.num_graphs
        assert lv.child_geometry.shape == (m, 10) and lv.child_graph.shape == (m,)
        assert int(lv.child_graph.max()) == g - 1 and lv.parent_pos.shape == (g,)
        assert lv.edge_a.shape == lv.edge_b.shape == lv.edge_type.shape
    mu, logvar = model.encode_batch(batch)
    assert mu.shape == logvar.shape == (3, 16)
    feats = model.latent_decoder(mu)
    assert feats.shape == (3, 32)
    graphs = model.child_decoder(feats)
    assert graphs.feats.shape == (3, MAX_CHILDREN, 32)
    assert graphs.label_logits.shape == (3, MAX_CHILDREN, n_labels)
    assert graphs.exists_logits.shape == (3, MAX_CHILDREN)
    assert graphs.edge_logits.shape == (3, MAX_CHILDREN, MAX_CHILDREN, len(EDGE_TYPES))
    boxes = model.geometry_decoder(graphs.feats)
    assert boxes.shape == (3, MAX_CHILDREN, 10)
    assert torch.allclose(boxes[..., 6:].norm(dim=-1), torch.ones(3, MAX_CHILDREN))
    assert (boxes[..., 3:6] > 0).all()
    assert model.leaf_classifier(graphs.feats).shape == (3, MAX_CHILDREN)
    losses = model.losses(batch)
    assert set(losses) == set(LOSS_NAMES)
    assert all(v.shape == (3,) and torch.isfinite(v).all() for v in losses.values())


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-4)])
def test_batched_losses_and_gradients_equal_the_per_shape_reference(dtype, tol):
    model = small_model(1).to(dtype)
    shapes = [random_shape(100 + i) for i in range(5)]
    batch = ShapeDataset(shapes, SEM).batch(range(5)).to("cpu", dtype)
    eps = torch.randn(5, 16, dtype=dtype)
    weights = LossWeights()
    params = list(model.parameters())
    batched = model.losses(batch, eps)
    g_batched = torch.autograd.grad(weights.total(batched), params)
    ref = reference_losses(model, shapes, eps)
    g_ref = torch.autograd.grad(weights.total(ref), params)
    for name in LOSS_NAMES:
        assert torch.allclose(batched[name], ref[name], rtol=tol, atol=tol), name
    assert batched["sym"].abs().sum() > 0 and batched["adj"].abs().sum() > 0
    for (name, _), a, b in zip(model.named_parameters(), g_batched, g_ref, strict=True):
        scale = max(1.0, b.abs().max().item())
        assert (a - b).abs().max().item() <= tol * scale * 10, name


def test_label_prediction_is_restricted_to_children_of_the_parent_label():
    model = small_model(2)
    valid = model.valid_child
    chair = SEM.index("chair")
    back = SEM.index("chair/chair_back")
    assert valid[chair, back] and not valid[chair, SEM.index("chair/chair_back/back_support")]
    shapes = model.decode(torch.randn(8, 16) * 2)
    for shape in shapes:
        for part in shape.root.preorder():
            assert part.full_label in SEM
