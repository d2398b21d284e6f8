"""StructureNet format: exact layout, byte-stable output, lossless round trips."""

import json

import numpy as np
import pytest

from partgraph.hierarchy import Box, Edge, Part, Shape
from partgraph.io.semantics import (
    bundled_categories,
    bundled_semantics,
    derive_semantics,
    label_colors,
    parse_semantics,
    read_semantics,
    write_semantics,
)
from partgraph.io.structurenet import (
    StructureNetFormatError,
    read_points_npz,
    read_shape,
    read_split_list,
    shape_from_json,
    shape_to_json,
    split_list_path,
    write_shape,
    write_split_list,
)


def box(x: float, theta: float = 0.3) -> Box:
    c, s = np.cos(theta), np.sin(theta)
    return Box.from_array12([x, 0.1, -0.2, 0.1, 0.5, 0.1 / 3, c, s, 0, -s, c, 0])


def chair(anno_id: str = "173") -> Shape:
    legs = [Part("leg", box=box(-0.4), partnet_id=7), Part("leg", box=box(0.4), partnet_id=8)]
    edges = [
        Edge(0, 1, "REF_SYM", (0, 0.1, -0.2, 1, 0, 0), 1e-7),
        Edge(0, 1, "ADJ", (), 0.0),
        Edge(1, 0, "ROT_SYM", (0, 0, 0, 0, 1, 0, np.pi), 2e-5),
    ]
    base = Part("regular_leg_base", children=legs, edges=edges, box=box(0.0, 0.1), partnet_id=3)
    root = Part("chair", children=[base, Part("chair_seat", box=box(0, 0))], box=box(0, 0))
    shape = Shape(root, anno_id=anno_id, category="Chair")
    rng = np.random.default_rng(0)
    for part in shape.parts():
        part.points = rng.normal(size=(1000, 3)).astype(np.float32)
    return shape


def test_json_layout_follows_formats_md():
    node = json.loads(shape_to_json(chair()))
    assert list(node) == ["id", "label", "box", "children", "edges"]
    assert node["id"] == 0 and node["label"] == "chair" and len(node["box"]) == 12
    base = node["children"][0]
    assert base["partnet_id"] == 3 and [c["id"] for c in base["children"]] == [2, 3]
    leaf = base["children"][0]
    assert "children" not in leaf and "edges" not in leaf
    assert base["edges"][0] == {
        "part_a": 0,
        "part_b": 1,
        "type": "REF_SYM",
        "params": [0.0, 0.1, -0.2, 1.0, 0.0, 0.0],
        "dist": 1e-7,
    }
    assert base["edges"][1]["params"] == []


def test_round_trip_is_lossless_and_byte_stable(tmp_path):
    shape = chair()
    json_path, npz_path = write_shape(tmp_path, "Chair", shape)
    assert json_path == tmp_path / "chair_hier" / "173.json"
    assert npz_path == tmp_path / "chair_geo" / "173.npz"
    back = read_shape(tmp_path, "Chair", "173", with_points=True)
    assert shape_to_json(back) == shape_to_json(shape)
    for a, b in zip(shape.parts(), back.parts(), strict=True):
        assert a.full_label == b.full_label and a.partnet_id == b.partnet_id
        assert a.box.allclose(b.box, atol=0) and np.array_equal(a.points, b.points)
    first = (json_path.read_bytes(), npz_path.read_bytes())
    write_shape(tmp_path, "Chair", back)
    assert (json_path.read_bytes(), npz_path.read_bytes()) == first
    parts = read_points_npz(npz_path)
    assert parts.shape == (5, 1000, 3) and parts.dtype == np.float32
    with np.load(npz_path) as data:  # readable by plain numpy, as other tools do
        assert list(data.keys()) == ["parts"]
    assert not list(tmp_path.rglob(".tmp-*"))


def test_floats_round_trip_exactly():
    shape = chair()
    shape.root.box = Box(np.array([0.1 + 0.2, 1 / 3, -2e-17]), np.array([1e-9, 2, 3]), np.eye(3))
    back = shape_from_json(shape_to_json(shape))
    assert np.array_equal(back.root.box.center, shape.root.box.center)


def test_reader_names_the_shape_and_node():
    text = shape_to_json(chair()).replace(
        '"part_b": 1, "type": "ADJ"', '"part_b": 5, "type": "ADJ"'
    )
    with pytest.raises(
        StructureNetFormatError, match=r"shape 9: .*regular_leg_base\(id 1\).*range"
    ):
        shape_from_json(text, anno_id="9")
    with pytest.raises(StructureNetFormatError, match="shape 9: malformed JSON"):
        shape_from_json("{", anno_id="9")
    bad_ids = shape_to_json(chair()).replace('"id": 4', '"id": 9')
    with pytest.raises(StructureNetFormatError, match="preorder"):
        shape_from_json(bad_ids, anno_id="9")


def test_split_lists(tmp_path):
    path = split_list_path(tmp_path, "StorageFurniture", "train", clean=True)
    assert path.relative_to(tmp_path).as_posix() == (
        "storagefurniture_hier/train_no_other_less_than_10_parts.txt"
    )
    write_split_list(path, ["3", "12", "1"])
    assert path.read_text() == "3\n12\n1\n"
    assert read_split_list(path) == ["3", "12", "1"]


def test_bundled_semantics_match_partnet_release():
    assert {"Chair", "Table", "StorageFurniture", "Bed", "TrashCan", "Vase"} <= set(
        bundled_categories()
    )
    chair_sem = bundled_semantics("chair")
    assert len(chair_sem) == 57 and chair_sem.paths[0] == "chair"
    assert "chair/chair_base/regular_leg_base/leg" in chair_sem.children_of(
        "chair/chair_base/regular_leg_base"
    )
    assert label_colors("Chair")["chair"] == (73, 0, 0)
    assert bundled_semantics("Knife") is None


def test_semantics_file_round_trip_and_derivation(tmp_path):
    paths = [(p.full_label, bool(p.children)) for p in chair().parts()]
    sem = derive_semantics("Thing", paths)
    assert sem.paths == (
        "chair",
        "chair/chair_seat",
        "chair/regular_leg_base",
        "chair/regular_leg_base/leg",
    )
    assert sem.types == ("subcomponents", "leaf", "subcomponents", "leaf")
    write_semantics(tmp_path / "s.txt", sem)
    assert read_semantics(tmp_path / "s.txt", "Thing") == sem
    with pytest.raises(ValueError, match="expected '<idx> <path> <type>'"):
        parse_semantics("1 chair\n", "Chair")
