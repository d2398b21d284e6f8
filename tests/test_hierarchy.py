"""The data model: ids, traversal, validation, box conversions."""

import numpy as np
import pytest

from partgraph.geometry.rotation import matrix_to_quaternion as rotation_to_quaternion
from partgraph.geometry.rotation import quaternion_to_matrix as quaternion_to_rotation
from partgraph.hierarchy import Box, Edge, HierarchyError, Part, PartMesh, Shape


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 2] *= -1
    return q


def small_shape() -> Shape:
    legs = [Part("leg"), Part("leg"), Part("leg")]
    base = Part("regular_leg_base", children=legs, edges=[Edge(0, 1, "TRANS_SYM", (1, 0, 0))])
    return Shape(Part("chair", children=[Part("chair_back"), base]), anno_id="s1")


def test_preorder_ids_and_full_labels():
    shape = small_shape()
    parts = shape.parts()
    assert [p.id for p in parts] == list(range(6))
    assert [p.full_label for p in parts] == [
        "chair",
        "chair/chair_back",
        "chair/regular_leg_base",
        "chair/regular_leg_base/leg",
        "chair/regular_leg_base/leg",
        "chair/regular_leg_base/leg",
    ]
    assert [p.id for p in shape.leaves()] == [1, 3, 4, 5]
    assert shape.depth() == 3 and shape.max_children() == 3 and shape.num_edges() == 1


def test_validate_rejects_bad_edges_and_too_many_children():
    shape = small_shape()
    shape.validate(max_children=3)
    with pytest.raises(HierarchyError, match="shape s1, part 2 .*4 children|3 children, more"):
        shape.validate(max_children=2)
    base = shape.root.children[1]
    base.edges.append(Edge(0, 7, "ADJ"))
    with pytest.raises(
        HierarchyError, match=r"shape s1, part 2 \(chair/regular_leg_base\).*out of range"
    ):
        shape.validate()
    base.edges[-1] = Edge(0, 1, "REF_SYM", (1, 2))
    with pytest.raises(HierarchyError, match="REF_SYM edge has 2 params, expected 6"):
        shape.validate()


def test_edge_type_checked():
    with pytest.raises(ValueError, match="unknown edge type"):
        Edge(0, 1, "SYM")


@pytest.mark.parametrize("seed", range(20))
def test_box_round_trips_between_all_three_forms(seed):
    rng = np.random.default_rng(seed)
    rotation = random_rotation(rng)
    box = Box(rng.normal(size=3), rng.uniform(0.01, 2, size=3), rotation)
    assert np.allclose(np.linalg.det(box.rotation), 1.0)
    again = Box.from_array12(box.to_array12())
    assert again.allclose(box, atol=1e-12)
    quat = box.to_quat10()
    assert quat[6] >= 0 and np.isclose(np.linalg.norm(quat[6:]), 1.0)
    assert Box.from_quat10(quat).allclose(box, atol=1e-10)
    assert np.allclose(quaternion_to_rotation(rotation_to_quaternion(rotation)), rotation)


def test_box_corners_span_the_size():
    box = Box.from_array12([1, 2, 3, 2, 4, 6, 0, 1, 0, -1, 0, 0])
    corners = box.corners()
    local = (corners - box.center) @ box.rotation
    assert np.allclose(np.abs(local), [1, 2, 3])
    assert box.volume == pytest.approx(48)


def test_box_rejects_non_finite():
    with pytest.raises(ValueError, match="finite"):
        Box.from_array12([np.nan] + [0] * 5 + [1, 0, 0, 0, 1, 0])


def test_subtree_mesh_joins_meshes():
    tri = PartMesh(np.eye(3), [[0, 1, 2]])
    shape = Shape(Part("root", children=[Part("a", mesh=tri), Part("b", mesh=tri)], mesh=tri))
    mesh = shape.root.subtree_mesh()
    assert mesh.vertices.shape == (9, 3) and mesh.faces.tolist() == [
        [0, 1, 2],
        [3, 4, 5],
        [6, 7, 8],
    ]
