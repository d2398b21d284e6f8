"""PartNet shape folders: the real sample, the data quirks, and every bad-input case."""

import json
from pathlib import Path

import numpy as np
import pytest

from partgraph.io import partnet
from partgraph.io.partnet import read_partnet_shape

SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "partnet" / "samples" / "3763"

CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
CUBE_F = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # fmt: skip


def obj_text(vertices, faces, double_sided=False, unreferenced=0) -> str:
    vertices = np.concatenate([vertices, np.full((unreferenced, 3), 7.0)])
    faces = list(faces) + ([f[::-1] for f in faces] if double_sided else [])
    return "".join(f"v {x} {y} {z}\n" for x, y, z in vertices) + "".join(
        f"f {a + 1}/{a + 1} {b + 1}//{b + 1} {c + 1}\n" for a, b, c in faces
    )


def write_folder(root: Path, tree: list, meshes: dict[str, str], meta=None) -> Path:
    (root / "objs").mkdir(parents=True)
    (root / "result_after_merging.json").write_text(json.dumps(tree))
    (root / "meta.json").write_text(
        json.dumps(meta or {"anno_id": root.name, "model_cat": "Chair"})
    )
    for name, text in meshes.items():
        (root / "objs" / f"{name}.obj").write_text(text)
    return root


def simple_tree(objs_a=("a",), objs_b=("b",), extra_root=()) -> list:
    return [
        {
            "id": 0,
            "name": "chair",
            "text": "Chair",
            "objs": [*objs_a, *objs_b, *extra_root],
            "children": [
                {"id": 1, "name": "chair_seat", "text": "Seat", "objs": list(objs_a)},
                {"id": 2, "name": "chair_back", "text": "Back", "objs": list(objs_b)},
            ],
        }
    ]


@pytest.fixture
def good(tmp_path):
    cube = obj_text(CUBE_V, CUBE_F)
    return write_folder(tmp_path / "100", simple_tree(), {"a": cube, "b": cube})


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="../shared sample not present")
def test_real_partnet_mobility_sample():
    shape = read_partnet_shape(SAMPLE)
    assert shape.anno_id == "3763" and shape.category == "Bottle"
    leaves = shape.leaves()
    assert [p.label for p in leaves] == ["body", "neck", "lid"]
    assert [p.full_label for p in leaves][0] == "bottle/normal_bottle/body"
    assert [p.partnet_id for p in shape.parts()] == [0, 1, 2, 3, 4]
    # textured_objs stores every triangle twice; clean-up keeps one of each
    assert [len(p.mesh.faces) for p in leaves] == [516, 332, 162]
    for part in leaves:
        assert part.mesh.faces.max() == len(part.mesh.vertices) - 1


def test_quirks_double_sided_unreferenced_multi_obj_and_uncovered(tmp_path):
    cube = obj_text(CUBE_V, CUBE_F, double_sided=True, unreferenced=50)
    shifted = obj_text(CUBE_V + 2, CUBE_F)
    tree = simple_tree(objs_a=("a1", "a2"), extra_root=("loose",))
    meta = {"anno_id": "7", "model_cat": "Table"}
    folder = write_folder(
        tmp_path / "7", tree, {"a1": cube, "a2": shifted, "b": cube, "loose": shifted}, meta
    )
    shape = read_partnet_shape(folder)
    seat, back = shape.root.children
    assert len(seat.mesh.faces) == 24 and len(seat.mesh.vertices) == 16  # two cubes, one side
    assert len(back.mesh.faces) == 12 and len(back.mesh.vertices) == 8
    assert shape.root.mesh is not None and len(shape.root.mesh.faces) == 12
    assert any("covered by no child" in n for n in shape.notes)
    assert any("model_cat 'Table' differs" in n for n in shape.notes)
    assert len(shape.root.subtree_mesh().faces) == 48


def test_textured_objs_used_when_objs_absent(good):
    (good / "objs").rename(good / "textured_objs")
    assert len(read_partnet_shape(good).leaves()) == 2


def _expect(error, folder, match):
    with pytest.raises(error, match=match) as info:
        read_partnet_shape(folder)
    assert isinstance(info.value, partnet.PartNetError) and info.value.shape


def test_missing_obj(good):
    (good / "objs" / "b.obj").unlink()
    _expect(partnet.MissingObjError, good, r"shape 100, node 2 \(chair_back\): obj file .*b.obj")


def test_unreadable_obj(good):
    (good / "objs" / "b.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    _expect(partnet.UnreadableObjError, good, r"node 2 \(chair_back\).*out of range")


def test_empty_mesh(good):
    (good / "objs" / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    _expect(partnet.EmptyMeshError, good, r"node 1 \(chair_seat\): leaf has no triangle")


def test_nan_coordinates(good):
    (good / "objs" / "a.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    _expect(partnet.NonFiniteGeometryError, good, r"node 1 \(chair_seat\).*NaN")


def test_malformed_json(good):
    (good / "result_after_merging.json").write_text('[{"id": 0, "name": ')
    _expect(partnet.MalformedHierarchyError, good, "shape 100: .*not valid JSON")
    (good / "result_after_merging.json").write_text('{"id": 0}')
    _expect(partnet.MalformedHierarchyError, good, "list of one root")


def test_duplicate_and_missing_ids(good):
    tree = simple_tree()
    tree[0]["children"][1]["id"] = 1
    (good / "result_after_merging.json").write_text(json.dumps(tree))
    _expect(partnet.NodeIdError, good, r"duplicate node ids \[1\]")
    tree[0]["children"][1]["id"] = 5
    (good / "result_after_merging.json").write_text(json.dumps(tree))
    _expect(partnet.NodeIdError, good, r"missing \[2\]")


@pytest.mark.parametrize("name", ["../../x", "/etc/passwd", "a/b", "..", "x\\y", ""])
def test_path_traversal_refused_before_opening(good, name, monkeypatch):
    tree = simple_tree(objs_b=(name,))
    (good / "result_after_merging.json").write_text(json.dumps(tree))
    opened = []
    monkeypatch.setattr(partnet, "read_obj", lambda path: opened.append(path))
    _expect(partnet.UnsafeObjNameError, good, "not a plain file name")
    assert opened == []


def test_find_shape_folders(tmp_path, good):
    root = tmp_path / "root" / "data_v0"
    for name in ("20", "3"):
        write_folder(root / name, simple_tree(), {})
    (root / "notashape").mkdir()
    assert [p.name for p in partnet.find_shape_folders(tmp_path / "root")] == ["20", "3"]
    assert partnet.find_shape_folders(good) == [good]
