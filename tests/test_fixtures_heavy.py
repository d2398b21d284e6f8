"""PartNet-like fixture presets: determinism, sizes, and the near / alike-not ground truth
re-measured from the files (an independent reading, not the generator's code)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixture_files import edge_matrix, node_mesh, nodes_of, tree_files

from cli.fixtures import make_fixtures_command
from partgraph.fixtures import FixtureError, build_preset_shape, generate, write_preset_shape
from partgraph.fixtures import primitives as P
from partgraph.fixtures.generate import _obj_text
from partgraph.fixtures.heavy import HEAVY, PARTNET_LIKE
from partgraph.fixtures.presets import fast_obj_text
from partgraph.geometry.distance import bounding_sphere, point_surface_distance, surface_distance
from partgraph.hierarchy import PartMesh
from partgraph.io import partnet
from partgraph.relations.evaluate import score_shape

LABELS = Path(__file__).resolve().parents[1] / "partgraph" / "data" / "after_merging_label_ids"


def nodes_by_id(folder: Path) -> dict[int, dict]:
    return {n["id"]: n for n in nodes_of(folder)}


def triangles(folder: Path) -> int:
    nodes = nodes_by_id(folder)
    return len(node_mesh(folder, nodes[0]).faces)


def dense_points(mesh: PartMesh) -> np.ndarray:
    tri = mesh.vertices[mesh.faces]
    mids = 0.5 * (tri + np.roll(tri, -1, axis=1))
    return np.concatenate([mesh.vertices, tri.mean(axis=1), mids.reshape(-1, 3)])


def hausdorff(a: PartMesh, b: PartMesh, m: np.ndarray) -> float:
    ab = point_surface_distance(P.apply(m, dense_points(a)), b).max()
    ba = point_surface_distance(P.apply(np.linalg.inv(m), dense_points(b)), a).max()
    return float(max(ab, ba))


def labels_known(folder: Path, category: str) -> bool:
    known = {line.split()[1] for line in (LABELS / f"{category}.txt").read_text().splitlines()}
    tree = json.loads((folder / "result_after_merging.json").read_text())[0]

    def paths(n: dict, prefix: str = "") -> list[str]:
        here = f"{prefix}/{n['name']}" if prefix else n["name"]
        return [here] + [p for c in n.get("children", []) for p in paths(c, here)]

    return set(paths(tree)) <= known


@pytest.fixture(scope="module")
def heavy_table(tmp_path_factory) -> Path:
    """A heavy plank table with a shorter leg: designed near and alike-not pairs."""
    return write_preset_shape(tmp_path_factory.mktemp("heavy"), "heavy", "Table", 2, 0)


def test_partnet_like_same_seed_same_bytes_and_sizes(tmp_path):
    # The CLI and a direct call write the same bytes; another seed, another shape.
    result = CliRunner().invoke(
        make_fixtures_command,
        ["--out", str(tmp_path / "a"), "--count", "1", "--preset", "partnet-like",
         "--categories", "storagefurniture"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    one = write_preset_shape(tmp_path / "b", "partnet-like", "StorageFurniture", 0, 0)
    assert one.name == "1120000"
    assert tree_files(one) == tree_files(tmp_path / "a" / "data_v0" / one.name)
    other = build_preset_shape("partnet-like", "StorageFurniture", 0, 7)[0].mesh().vertices
    assert not np.array_equal(
        other, build_preset_shape("partnet-like", "StorageFurniture", 0, 0)[0].mesh().vertices
    )
    for folder in (tmp_path / "a" / "data_v0").iterdir():
        gt = json.loads((folder / "ground_truth.json").read_text())
        lo, hi = PARTNET_LIKE.shape_tris
        assert lo <= triangles(folder) <= hi
        curved = gt["design"]["curved_part_triangles"]
        assert PARTNET_LIKE.part_tris[0] <= curved[0] <= curved[1] <= PARTNET_LIKE.part_tris[1]
        assert 5 <= max(len(p["children"]) for p in gt["parents"]) <= 40
        assert gt["schema"] == 2 and gt["preset"] == "partnet-like"
        assert labels_known(folder, "StorageFurniture")
        partnet.read_partnet_shape(folder)  # the project reader takes it


def test_heavy_sizes_and_labels(heavy_table):
    gt = json.loads((heavy_table / "ground_truth.json").read_text())
    assert HEAVY.shape_tris[0] <= triangles(heavy_table) <= HEAVY.shape_tris[1]
    curved = gt["design"]["curved_part_triangles"]
    assert HEAVY.part_tris[0] <= curved[0] <= curved[1] <= HEAVY.part_tris[1]
    assert labels_known(heavy_table, "Table")


def test_heavy_near_pairs_are_clear_yes_measured_from_the_files(heavy_table):
    gt = json.loads((heavy_table / "ground_truth.json").read_text())
    nodes = nodes_by_id(heavy_table)
    designed = [
        (p, r)
        for p in gt["parents"]
        for r in p["relations"]
        if r.get("near") and r["by_construction"]
    ]
    assert designed and all(r["type"] == "TRANS_SYM" for _, r in designed)
    checked = 0
    for _, rel in designed[:4]:
        a, b = (node_mesh(heavy_table, nodes[rel[k]]) for k in ("a", "b"))
        ra, rb = bounding_sphere(a.vertices)[1], bounding_sphere(b.vertices)[1]
        thr = 0.05 * (ra + rb) / 2
        assert rel["threshold"] == pytest.approx(thr, rel=1e-9)
        err = hausdorff(a, b, edge_matrix(rel))
        assert err == pytest.approx(rel["error"], abs=1e-5)
        assert 0 < err <= 0.7 * thr and rel["ratio"] <= 0.7
        # The real-data case: surface areas more than 20% apart, the rule accepts.
        assert rel["area_ratio"] < 0.8
        checked += 1
    assert checked >= 2


def test_heavy_alike_not_symmetric_pairs_are_clear_no(heavy_table):
    gt = json.loads((heavy_table / "ground_truth.json").read_text())
    nodes = nodes_by_id(heavy_table)
    alike = [(p, r) for p in gt["parents"] for r in p["alike_not_symmetric"]]
    assert len(alike) == 3  # the short leg against each of the other three
    for parent, rec in alike[:2]:
        a, b = (node_mesh(heavy_table, nodes[rec[k]]) for k in ("a", "b"))
        ra, rb = bounding_sphere(a.vertices)[1], bounding_sphere(b.vertices)[1]
        thr = 0.05 * (ra + rb) / 2
        # A rigid map changes the enclosing radius by at most its Hausdorff error.
        assert abs(ra - rb) >= 2 * thr and rec["radius_gap"] == pytest.approx(abs(ra - rb))
        assert rec["error"] >= 2 * thr and rec["ratio"] >= 2
        pair = {rec["a"], rec["b"]}
        listed = [r for r in parent["relations"] if r["type"] != "ADJ" and {r["a"], r["b"]} == pair]
        assert not listed
        # The best candidate (translation between the centroids) misfits densely too.
        delta = b.vertices.mean(axis=0) - a.vertices.mean(axis=0)
        assert hausdorff(a, b, P.translation(delta)) >= 2 * thr


def test_heavy_adjacency_exact_or_pruned_by_a_true_bound(heavy_table):
    gt = json.loads((heavy_table / "ground_truth.json").read_text())
    nodes = nodes_by_id(heavy_table)
    base = next(p for p in gt["parents"] if p["name"] == "regular_leg_base")
    adj = [r for r in base["relations"] if r["type"] == "ADJ"]
    assert {(r["a"], r["b"]) for r in adj} == set(itertools.combinations(base["children"], 2))
    pruned = [r for r in adj if not r["dist_exact"]]
    exact = [r for r in adj if r["dist_exact"]]
    assert pruned and exact
    for rel in pruned[:3] + exact[:3]:
        d = surface_distance(*(node_mesh(heavy_table, nodes[rel[k]]) for k in ("a", "b")))
        if rel["dist_exact"]:
            assert rel["dist"] == pytest.approx(d, abs=1e-9)
        else:
            assert rel["dist"] <= d + 1e-12 and rel["dist"] >= 1.5 * rel["threshold"]
        assert rel["adjacent"] == (d < rel["threshold"])


def test_evaluate_scores_a_heavy_shape(heavy_table):
    # The scorer reads schema 2 unchanged: every listed symmetry (exact or near) is
    # expected, so a detector that finds nothing misses exactly those.
    gt = json.loads((heavy_table / "ground_truth.json").read_text())
    shape = partnet.read_partnet_shape(heavy_table)
    counts = score_shape(shape, gt)
    expected = {
        (frozenset((r["a"], r["b"])), r["type"])
        for p in gt["parents"]
        for r in p["relations"]
        if r["type"] != "ADJ"
    }
    labels = {n["id"]: n["name"] for n in nodes_by_id(heavy_table).values()}
    same_label = {(pair, t) for pair, t in expected if len({labels[i] for i in pair}) == 1}
    assert sum(counts[t].fn for t in ("REF_SYM", "ROT_SYM", "TRANS_SYM")) == len(same_label)
    assert all(c.fp == 0 and c.tp == 0 for c in counts.values())


def test_heavy_designs_have_the_awkward_parts():
    # Design level only (no ground truth): fast; and deterministic.
    bed, record, _, _ = build_preset_shape("heavy", "Bed", 0, 0)
    again = build_preset_shape("heavy", "Bed", 0, 0)[0]
    assert all(
        np.array_equal(m.vertices, n.vertices)
        for m, n in zip(bed.subtree_meshes(), again.subtree_meshes(), strict=True)
    )
    slats = next(n for n in bed.preorder() if n.name == "bed_frame_horizontal_surface")
    assert 30 <= len(slats.children) <= 121 and record["slats"] == len(slats.children)
    blanket = next(n for n in bed.preorder() if n.name == "blanket").pieces[0].vertices
    assert np.ptp(blanket, axis=0).min() < 0.005  # a thin sliver
    chair = build_preset_shape("heavy", "Chair", 5, 0)[0]
    spindles = next(n for n in chair.preorder() if n.name == "back_surface")
    assert 30 <= len(spindles.children) <= 41
    rail = next(n for n in chair.preorder() if n.name == "back_frame_horizontal_bar").pieces[0]
    edges = np.sort(rail.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    assert np.unique(edges, axis=0, return_counts=True)[1].max() == 3  # a fin: non-manifold
    screw = next(n for n in chair.preorder() if n.name == "arm_connector").pieces[0].vertices
    assert np.ptp(screw, axis=0).max() < 2.0 / 500  # the shape spans about 2 (radius 1)


def test_fast_obj_text_is_the_standard_text():
    rng = np.random.default_rng(3)
    mesh = PartMesh(np.round(rng.normal(size=(40, 3)), 6), rng.integers(0, 40, size=(60, 3)))
    extra = np.round(rng.normal(size=(5, 3)), 6)
    for double, more in ((False, None), (True, extra)):
        assert fast_obj_text(mesh, double, more) == _obj_text(mesh, double, more)


def test_unknown_preset_and_category():
    with pytest.raises(FixtureError, match="unknown preset"):
        generate("/nonexistent", 1, preset="huge")
    with pytest.raises(FixtureError, match="unknown categories"):
        generate("/nonexistent", 1, preset="heavy", categories=["Sofa"])
    result = CliRunner().invoke(make_fixtures_command, ["--out", "x", "--preset", "huge"])
    assert result.exit_code != 0
