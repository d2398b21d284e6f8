"""annotate_relations on the procedural fixtures (scored against their ground truth)
and the ``partgraph detect-relations`` command on PartNet folders and mesh files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from cli.main import cli
from partgraph.geometry.mesh import clean_subtree_meshes
from partgraph.hierarchy import PartMesh
from partgraph.io.partnet import read_partnet_shape
from partgraph.relations.detect import RelationConfig, annotate_relations
from partgraph.relations.evaluate import empty_counts, score_shape
from partgraph.relations.meshfile import read_mesh_parts, split_components

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "partnet" / "data_v0"
SHAPES = sorted(p for p in FIXTURES.glob("*") if (p / "ground_truth.json").is_file())
READABLE_EDGE_KEYS = {"id_a", "id_b", "label_a", "label_b", "measure", "threshold", "ratio"}


@pytest.fixture(scope="module")
def scored():
    """Every fixture annotated with all-pairs symmetry, scored on all pairs."""
    assert SHAPES, f"no fixtures under {FIXTURES}"
    totals = empty_counts()
    config = RelationConfig(same_label_only=False)
    for folder in SHAPES:
        shape = read_partnet_shape(folder)
        annotate_relations(shape, config)
        truth = json.loads((folder / "ground_truth.json").read_text())
        for kind, counts in score_shape(shape, truth, same_label_only=False).items():
            totals[kind].add(counts)
    return totals


@pytest.mark.parametrize("kind", ["ADJ", "REF_SYM", "ROT_SYM", "TRANS_SYM"])
def test_fixture_accuracy(scored, kind):
    counts = scored[kind]
    assert counts.tp > 0, f"{kind}: nothing to score"
    assert counts.recall >= 0.98, f"{kind}: {counts}"
    assert counts.precision >= 0.98, f"{kind}: {counts}"


def test_annotate_gives_the_build_pipelines_edges():
    """detect-relations cleans each child's subtree itself; the build passes the
    cleaned subtree meshes it shares between stages. The edges must be the same."""
    folder = max(SHAPES, key=lambda f: len(read_partnet_shape(f).parts()))
    alone, piped = read_partnet_shape(folder), read_partnet_shape(folder)
    annotate_relations(alone)
    annotate_relations(piped, meshes=clean_subtree_meshes(piped))
    assert [p.edges for p in alone.parts()] == [p.edges for p in piped.parts()]
    assert any(len(p.children) > 1 and p.edges for p in alone.parts() if p is not alone.root)


def test_annotate_is_deterministic_and_valid():
    folder = SHAPES[0]
    runs = []
    for _ in range(2):
        shape = read_partnet_shape(folder)
        annotate_relations(shape)
        shape.validate()
        runs.append([(p.id, p.edges) for p in shape.parts()])
    assert runs[0] == runs[1]
    assert sum(len(edges) for _, edges in runs[0]) > 0


# ---------------------------------------------------------------------------
# Mesh files


def _leg(x: float, z: float) -> trimesh.Trimesh:
    leg = trimesh.creation.box([0.05, 0.5, 0.05])
    leg.apply_translation([x, -0.275, z])
    return leg


def _seat() -> trimesh.Trimesh:
    return trimesh.creation.box([0.6, 0.05, 0.6])


def _write_obj(path: Path, named: list[tuple[str, trimesh.Trimesh]], directive="o") -> Path:
    lines, offset = [], 0
    for name, mesh in named:
        lines.append(f"{directive} {name}")
        lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
        lines += [f"f {a + 1 + offset} {b + 1 + offset} {c + 1 + offset}" for a, b, c in mesh.faces]
        offset += len(mesh.vertices)
    path.write_text("\n".join(lines) + "\n")
    return path


def _table(tmp_path: Path, directive="o") -> Path:
    named = [("seat", _seat())]
    named += [
        (f"leg_{k}", _leg(sx * 0.25, sz * 0.25))
        for k, (sx, sz) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)], 1)
    ]
    return _write_obj(tmp_path / "table.obj", named, directive)


def test_obj_objects_and_groups_become_parts(tmp_path):
    for directive in ("o", "g"):
        shape = read_mesh_parts(_table(tmp_path, directive))
        assert [c.label for c in shape.root.children] == ["seat"] + ["leg"] * 4
        assert all(len(c.mesh.faces) == 12 for c in shape.root.children)


def test_components_split_a_single_mesh(tmp_path):
    whole = trimesh.util.concatenate([_seat()] + [_leg(x, 0.25) for x in (-0.25, 0.25)])
    mesh = PartMesh(whole.vertices, whole.faces)
    parts = split_components(mesh)
    assert [len(p.faces) for p in parts] == [12, 12, 12]
    assert np.allclose(sorted(p.vertices[:, 0].mean() for p in parts), [-0.25, 0, 0.25])


def test_cli_multi_object_obj(tmp_path):
    out = tmp_path / "edges.json"
    result = CliRunner().invoke(
        cli, ["detect-relations", str(_table(tmp_path)), "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "TRANS_SYM" in result.output and "ADJ" in result.output
    data = json.loads(out.read_text())
    edges = data["parents"]["0"]["edges"]
    # Each leg touches the seat; the four legs are translated copies of each other.
    adj = {(e["part_a"], e["part_b"]) for e in edges if e["type"] == "ADJ"}
    assert {(0, k) for k in range(1, 5)} <= adj
    trans = {(e["part_a"], e["part_b"]) for e in edges if e["type"] == "TRANS_SYM"}
    assert trans == {(i, j) for i in range(1, 5) for j in range(i + 1, 5)}
    for e in edges:
        # The keys of StructureNet's layout stay; the readable ones sit beside them.
        assert {"part_a", "part_b", "type", "params", "dist"} <= set(e)
        assert set(e) == {"part_a", "part_b", "type", "params", "dist"} | READABLE_EDGE_KEYS


def test_cli_glb_scene_nodes(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(_seat(), node_name="seat", geom_name="seat")
    leg = trimesh.creation.box([0.05, 0.5, 0.05])
    for k, (x, z) in enumerate([(-0.25, -0.25), (0.25, -0.25)], 1):
        transform = trimesh.transformations.translation_matrix([x, -0.275, z])
        scene.add_geometry(leg, node_name=f"leg.{k:03d}", geom_name="leg", transform=transform)
    path = tmp_path / "scene.glb"
    scene.export(path)
    result = CliRunner().invoke(cli, ["detect-relations", str(path)])
    assert result.exit_code == 0, result.output
    assert "TRANS_SYM" in result.output and "REF_SYM" in result.output


def test_cli_components_and_all_pairs(tmp_path):
    whole = trimesh.util.concatenate([_leg(-0.25, 0.0), _leg(0.25, 0.0)])
    path = tmp_path / "legs.stl"
    whole.export(path)
    objects = CliRunner().invoke(cli, ["detect-relations", str(path)])
    assert objects.exit_code != 0 and "--split components" in objects.output
    result = CliRunner().invoke(cli, ["detect-relations", str(path), "--split", "components"])
    assert result.exit_code == 0, result.output
    assert "TRANS_SYM" in result.output


def test_cli_partnet_folder(tmp_path):
    out = tmp_path / "edges.json"
    result = CliRunner().invoke(cli, ["detect-relations", str(SHAPES[0]), "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("parent 0 ")
    data = json.loads(out.read_text())
    shape = read_partnet_shape(SHAPES[0])
    parents = {str(p.id) for p in shape.parts() if p.children}
    assert set(data["parents"]) == parents


@pytest.mark.parametrize(
    "content, message",
    [("v 0 0 0\nf 1 2 3\n", "out of range"), ("this is not a mesh", "no triangles")],
)
def test_cli_unreadable_file(tmp_path, content, message):
    path = tmp_path / "broken.obj"
    path.write_text(content)
    result = CliRunner().invoke(cli, ["detect-relations", str(path)])
    assert result.exit_code != 0
    assert message in result.output and "Traceback" not in result.output
    assert isinstance(result.exception, SystemExit)  # a clean exit, not a crash


def test_cli_single_part_and_bad_ratio(tmp_path):
    path = _write_obj(tmp_path / "one.obj", [("seat", _seat())])
    result = CliRunner().invoke(cli, ["detect-relations", str(path)])
    assert result.exit_code != 0 and "at least two" in result.output
    args = ["detect-relations", str(_table(tmp_path)), "--adj-ratio", "-1"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code != 0 and "adj_ratio" in result.output


def test_cli_broken_partnet_folder(tmp_path):
    result = CliRunner().invoke(cli, ["detect-relations", str(tmp_path)])
    assert result.exit_code != 0
    assert "result_after_merging.json" in result.output and "Traceback" not in result.output


# ---------------------------------------------------------------------------
# Readable output: node ids, measures, thresholds, ratios


@pytest.fixture(scope="module")
def chair_run(tmp_path_factory):
    """detect-relations on the fixture chair 910000: (table text, JSON document)."""
    out = tmp_path_factory.mktemp("chair") / "edges.json"
    folder = FIXTURES / "910000"
    result = CliRunner().invoke(cli, ["detect-relations", str(folder), "--json", str(out)])
    assert result.exit_code == 0, result.output
    return result.output, json.loads(out.read_text())


def test_json_adds_ids_labels_thresholds(chair_run):
    _, data = chair_run
    assert data["schema"] == 1 and data["shape"] == "910000"
    assert data["thresholds"] == {"adj_ratio": 0.05, "sym_ratio": 0.05, "same_label_only": True}
    assert "part_a" in data["index_note"] and "children" in data["index_note"]
    shape = read_partnet_shape(FIXTURES / "910000")
    parts = shape.parts()
    for key, parent in data["parents"].items():
        assert parent["children"] == [c.id for c in parts[int(key)].children]
        assert parent["child_labels"] == [parts[i].label for i in parent["children"]]
        for e in parent["edges"]:
            assert e["id_a"] == parent["children"][e["part_a"]]
            assert e["id_b"] == parent["children"][e["part_b"]]
            assert (e["label_a"], e["label_b"]) == (parts[e["id_a"]].label, parts[e["id_b"]].label)
            assert e["measure"] == ("distance" if e["type"] == "ADJ" else "fit_error")
            assert e["threshold"] > 0 and 0 <= e["ratio"] < 1
            assert e["ratio"] == pytest.approx(e["dist"] / e["threshold"], rel=1e-12)


def test_thresholds_match_the_detector(chair_run):
    """The shown threshold is the one detection used: ratio x the mean radius of the
    two prepared parts (prepare_part's clean-up and bounding sphere)."""
    from partgraph.relations.features import prepare_part

    _, data = chair_run
    parts = read_partnet_shape(FIXTURES / "910000").parts()
    for parent in data["parents"].values():
        for e in parent["edges"]:
            ra, rb = (prepare_part(parts[i].subtree_mesh()).radius for i in (e["id_a"], e["id_b"]))
            assert e["threshold"] == pytest.approx(0.05 * (ra + rb) / 2, rel=1e-12)


def test_table_names_parts_by_node_id(chair_run):
    output, data = chair_run
    assert output.startswith("parent 0 chair (5 children, 8 edges)\n")
    assert "  #13 leg            #14 leg            ROT_SYM    fit error" in output
    assert "  #1 chair_back   #8 chair_seat   ADJ        distance" in output
    header = "type       measure       value  threshold  ratio  params"
    assert output.count(header) == sum(1 for p in data["parents"].values() if p["edges"])
    assert output.count("ids: 'parent N' and '#N' are node ids") == 1
    assert "parent 1 chair/chair_back (2 children, 1 edge)\n" in output
    assert "1 edges" not in output and "wrote 52 edges to" in output


def test_table_ratio_column(chair_run):
    """A near-threshold edge shows its ratio (0.60 here), not only a small distance."""
    output, _ = chair_run
    row = next(line for line in output.splitlines() if line.startswith("  #11 chair_base  #21"))
    assert row.split()[-3:] == ["1.49e-02", "2.48e-02", "0.60"]


def test_single_child_parents_get_a_line(chair_run):
    output, data = chair_run
    single = [k for k, p in data["parents"].items() if len(p["children"]) == 1]
    assert single
    for key in single:
        label = data["parents"][key]["label"]
        assert f"parent {key} {label} (1 child: no sibling relations)" in output


def test_one_edge_is_singular(tmp_path):
    path = _write_obj(tmp_path / "two.obj", [("seat", _seat()), ("leg", _leg(0.25, 0.25))])
    result = CliRunner().invoke(cli, ["detect-relations", str(path), "--json", str(tmp_path / "e")])
    assert result.exit_code == 0, result.output
    assert "(2 children, 1 edge)" in result.output and "wrote 1 edge to" in result.output


def test_dataset_root_gets_a_hint():
    root = FIXTURES.parent
    result = CliRunner().invoke(cli, ["detect-relations", str(root)])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "result_after_merging.json" in result.output
    assert f"holds {len(SHAPES)} PartNet shape folders" in result.output
    assert f"partgraph detect-relations {FIXTURES / '910000'}" in result.output


def test_built_dataset_gets_a_hint(tmp_path):
    (tmp_path / "chair_hier").mkdir()
    result = CliRunner().invoke(cli, ["detect-relations", str(tmp_path)])
    assert result.exit_code != 0
    assert "built dataset (chair_hier/)" in result.output
    assert "one raw PartNet shape folder" in result.output


def test_sym_ratio_help_says_what_the_error_is():
    result = CliRunner().invoke(cli, ["detect-relations", "--help"])
    assert result.exit_code == 0
    text = " ".join(result.output.split())
    assert "fit error: the largest distance from one part, mapped by the symmetry" in text
