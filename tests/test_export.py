"""partgraph export: box meshes coloured by label, point clouds, PNG previews."""

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from cli.main import cli
from partgraph.export import box_triangles, export_shape, render_preview, shape_box_mesh
from partgraph.hierarchy import Box, Part, Shape
from partgraph.io.semantics import label_colors
from partgraph.io.structurenet import write_shape


def chair(with_points: bool = False) -> Shape:
    def box(x, y, sx, sy, sz):
        return Box.from_array12([x, y, 0, sx, sy, sz, 1, 0, 0, 0, 1, 0])

    legs = [
        Part("leg", box=box(-0.4, -0.5, 0.1, 0.6, 0.1)),
        Part("leg", box=box(0.4, -0.5, 0.1, 0.6, 0.1)),
    ]
    base = Part("regular_leg_base", children=legs, box=box(0, -0.5, 0.9, 0.6, 0.1))
    root = Part(
        "chair",
        children=[base, Part("chair_seat", box=box(0, 0, 1, 0.1, 1))],
        box=box(0, 0, 1, 1, 1),
    )
    shape = Shape(root, anno_id="42", category="Chair")
    if with_points:
        rng = np.random.default_rng(0)
        for part in shape.parts():
            part.points = part.box.center + rng.uniform(-0.05, 0.05, size=(100, 3))
    return shape


def test_box_triangles_face_outward():
    box = Box.from_array12([1, 2, 3, 1, 2, 3, 0, 1, 0, -1, 0, 0])
    tri = box_triangles(box)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", normals, tri.mean(axis=1) - box.center) > 0)


def test_box_mesh_is_one_closed_box_per_leaf_coloured_by_label():
    mesh = shape_box_mesh(chair())
    assert len(mesh.faces) == 3 * 12
    assert mesh.volume == pytest.approx(2 * 0.1 * 0.6 * 0.1 + 1 * 0.1 * 1)
    seat_rgb = label_colors("Chair")["chair/chair_seat"]
    assert tuple(mesh.visual.face_colors[-1][:3]) == seat_rgb


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_export_formats_load_back(tmp_path, suffix):
    written = export_shape(chair(with_points=True), tmp_path / f"s{suffix}")
    assert [p.name for p in written] == [f"s{suffix}", "s_points.ply"]
    loaded = trimesh.load(written[0], force="mesh")
    assert len(loaded.faces) == 36
    assert len(trimesh.load(written[1]).vertices) == 300  # leaf points only
    again = export_shape(chair(with_points=True), tmp_path / f"t{suffix}")
    assert again[0].read_bytes() == written[0].read_bytes()


def test_export_refuses_unknown_format_and_empty_shapes(tmp_path):
    with pytest.raises(ValueError, match="unsupported mesh format"):
        export_shape(chair(), tmp_path / "s.stl")
    with pytest.raises(ValueError, match="shape 1: no leaf has a box"):
        export_shape(Shape(Part("chair"), anno_id="1"), tmp_path / "s.obj")


def test_preview_png_is_deterministic(tmp_path):
    first = render_preview([chair()], tmp_path / "a.png").read_bytes()
    assert first[:8] == b"\x89PNG\r\n\x1a\n"
    assert render_preview([chair()], tmp_path / "b.png").read_bytes() == first
    grid = render_preview([chair(), chair(True)], tmp_path / "grid.png", titles=["x", "y"])
    assert grid.stat().st_size > 1000


def test_cli_export_finds_points_beside_a_dataset_file(tmp_path):
    write_shape(tmp_path / "ds", "Chair", chair(with_points=True))
    result = CliRunner().invoke(
        cli, ["export", str(tmp_path / "ds/chair_hier/42.json"), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [
        "42.glb",
        "42.png",
        "42_points.ply",
    ]
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    result = CliRunner().invoke(cli, ["export", str(bad)])
    assert result.exit_code != 0 and "malformed JSON" in result.output
