"""Procedural fixtures: determinism, PartNet format, ground truth, bad inputs, variety."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixture_files import edge_matrix, node_mesh, nodes_of, read_obj, tree_files

from cli.fixtures import make_fixtures_command
from partgraph.fixtures import (
    BAD_KINDS,
    FixtureError,
    build_shape,
    generate,
    split_count,
    write_bad_shape,
    write_shape,
)
from partgraph.fixtures import primitives as P
from partgraph.geometry.distance import bounding_sphere, point_surface_distance, surface_distance
from partgraph.geometry.mesh import clean_mesh
from partgraph.io import partnet

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "fixtures" / "partnet" / "data_v0"
LABELS = ROOT / "partgraph" / "data" / "after_merging_label_ids"
SHAPES = sorted(COMMITTED.iterdir())


# ---------------------------------------------------------------------------
# helpers: an independent reading of the files (not the generator's own code)


def full_labels(node: dict, prefix: str = "") -> list[str]:
    path = f"{prefix}/{node['name']}" if prefix else node["name"]
    out = [path]
    for c in node.get("children", []):
        out += full_labels(c, path)
    return out


# ---------------------------------------------------------------------------
# determinism


def test_committed_set_is_what_the_generator_writes(tmp_path):
    assert [p.name for p in SHAPES] == (
        [str(910000 + i) for i in range(12)]
        + [str(920000 + i) for i in range(10)]
        + [str(930000 + i) for i in range(8)]
    )
    generate(tmp_path, 30, seed=0)
    written, committed = tree_files(tmp_path / "data_v0"), tree_files(COMMITTED)
    assert written.keys() == committed.keys()
    for name, data in committed.items():
        if name.endswith("ground_truth.json"):
            # Its params and radii come out of linear algebra whose last bits depend on
            # the CPU's SIMD kernels (an AVX2 machine differs from an AVX-512 one in a
            # few), unlike the shape files, which are the same bytes everywhere.
            assert_close_json(json.loads(written[name]), json.loads(data), name)
        else:
            assert written[name] == data, name


def assert_close_json(got, want, where: str, tol: float = 1e-12) -> None:
    """The same JSON tree, floats within ``tol`` (absolute, the fixtures' unit scale)."""
    assert type(got) is type(want), where
    if isinstance(want, dict):
        assert got.keys() == want.keys(), where
        for key in want:
            assert_close_json(got[key], want[key], f"{where}/{key}", tol)
    elif isinstance(want, list):
        assert len(got) == len(want), where
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_close_json(g, w, f"{where}[{k}]", tol)
    elif isinstance(want, float):
        assert abs(got - want) <= tol, f"{where}: {got} != {want}"
    else:
        assert got == want, where


def test_same_seed_same_bytes_other_seed_other_shapes(tmp_path):
    a, b, c = (
        write_shape(tmp_path / k, "Chair", 4, seed=s) for k, s in (("a", 5), ("b", 5), ("c", 6))
    )
    assert tree_files(a) == tree_files(b)
    assert tree_files(c) != tree_files(a)
    # Shape i does not depend on how many shapes are generated with it.
    generate(tmp_path / "set", 2, seed=5, categories=["Table"])
    write_shape(tmp_path / "one", "Table", 1, seed=5)
    assert tree_files(tmp_path / "one" / "data_v0" / "920001") == tree_files(
        tmp_path / "set" / "data_v0" / "920001"
    )


def test_regenerating_replaces_a_folder_whole(tmp_path):
    folder = write_shape(tmp_path, "Chair", 1, seed=0)
    (folder / "objs" / "stale.obj").write_text("v 0 0 0\n")
    assert write_shape(tmp_path, "Chair", 1, seed=0) == folder
    assert not (folder / "objs" / "stale.obj").exists()
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------------------
# format


@pytest.mark.parametrize("folder", SHAPES, ids=lambda p: p.name)
def test_partnet_format(folder):
    tree = json.loads((folder / "result_after_merging.json").read_text())
    assert isinstance(tree, list) and len(tree) == 1
    nodes = nodes_of(folder)
    assert [n["id"] for n in nodes] == list(range(len(nodes)))  # preorder from 0
    assert len({n["ori_id"] for n in nodes}) == len(nodes)
    used: set[str] = set()
    for n in nodes:
        assert set(n) <= {"id", "ori_id", "name", "text", "objs", "children"}
        assert isinstance(n["text"], str) and n["objs"]
        assert len(set(n["objs"])) == len(n["objs"])
        if "children" in n:
            assert n["children"], "children is absent on leaves, never empty"
            below = set().union(*(set(c["objs"]) for c in n["children"]))
            assert below <= set(n["objs"])
        used |= set(n["objs"])
    assert set(nodes[0]["objs"]) == used
    on_disk = {p.stem for p in (folder / "objs").glob("*.obj")}
    assert on_disk == used
    assert all(o.split("-")[0] in ("original", "new") for o in used)

    meta = json.loads((folder / "meta.json").read_text())
    assert all(isinstance(v, str) for v in meta.values())
    assert meta["anno_id"] == folder.name and len(meta["model_id"]) == 32
    cat = meta["model_cat"]
    known = {line.split()[1] for line in (LABELS / f"{cat}.txt").read_text().splitlines()}
    assert set(full_labels(tree[0])) <= known
    assert cat != tree[0]["name"] and cat.lower().replace("_", "") == tree[0]["name"].replace(
        "_", ""
    )


@pytest.mark.parametrize("folder", SHAPES[::3], ids=lambda p: p.name)
def test_meshes_are_closed_or_flat_and_normalised(folder):
    verts = []
    for obj in (folder / "objs").glob("*.obj"):
        mesh = clean_mesh(read_obj(obj))
        assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()
        verts.append(mesh.vertices)
        edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        if not (counts == 2).all():
            # Open meshes are flat panels or the halves of a split leaf.
            flat = np.ptp(mesh.vertices, axis=0).min() < 1e-9
            split = any(
                obj.stem in n["objs"] and len(n["objs"]) > 1
                for n in nodes_of(folder)
                if "children" not in n
            )
            assert flat or split, obj.name
    r = np.linalg.norm(np.concatenate(verts), axis=1).max()
    assert abs(r - 1.0) < 1e-5


def test_every_quirk_appears_in_the_committed_set():
    seen: set[str] = set()
    for folder in SHAPES:
        nodes = nodes_of(folder)
        for obj in (folder / "objs").glob("*.obj"):
            raw = read_obj(obj)
            if len(clean_mesh(raw).faces) * 2 == len(raw.faces):
                seen.add("double_sided")
            used = np.unique(raw.faces)
            if len(used) < len(raw.vertices):
                assert obj.stem.startswith("new-")
                seen.add("unreferenced")
            if np.ptp(raw.vertices, axis=0).min() < 1e-9:
                seen.add("flat_panel")
        for n in nodes:
            if "children" not in n and len(n["objs"]) > 1:
                seen.add("split_leaf")
            if "children" in n:
                below = set().union(*(set(c["objs"]) for c in n["children"]))
                if below < set(n["objs"]):
                    seen.add("uncovered")
    assert seen == {"double_sided", "unreferenced", "flat_panel", "split_leaf", "uncovered"}


def test_project_reader_reads_every_committed_shape():
    for folder in SHAPES:
        shape = partnet.read_partnet_shape(folder)
        assert len(shape.parts()) == len(nodes_of(folder))


# ---------------------------------------------------------------------------
# ground truth against the meshes


@pytest.mark.parametrize("folder", SHAPES, ids=lambda p: p.name)
def test_ground_truth_matches_meshes(folder):
    gt = json.loads((folder / "ground_truth.json").read_text())
    nodes = {n["id"]: n for n in nodes_of(folder)}
    parents = {p["id"]: p for p in gt["parents"]}
    assert set(parents) == {i for i, n in nodes.items() if "children" in n}
    meshes = {i: node_mesh(folder, n) for i, n in nodes.items()}
    radii: dict[int, float] = {}

    def radius(i: int) -> float:
        if i not in radii:
            radii[i] = bounding_sphere(meshes[i].vertices)[1]
        return radii[i]

    for pid, parent in parents.items():
        kids = [c["id"] for c in nodes[pid]["children"]]
        assert parent["children"] == kids
        adj = {(r["a"], r["b"]): r for r in parent["relations"] if r["type"] == "ADJ"}
        assert set(adj) == set(itertools.combinations(kids, 2))  # every sibling pair
        for (a, b), rel in adj.items():
            d = surface_distance(meshes[a], meshes[b])
            ra, rb = radius(a), radius(b)
            assert rel["dist"] == pytest.approx(d, abs=1e-9)
            assert rel["threshold"] == pytest.approx(0.05 * (ra + rb) / 2, rel=1e-9)
            assert rel["adjacent"] == (d < rel["threshold"])
        # Each symmetry maps a's vertices onto b's surface and b's (mapped back)
        # onto a's; points are pooled per target mesh to query each surface once.
        queries: dict[int, list[np.ndarray]] = {}
        for rel in parent["relations"]:
            if rel["type"] == "ADJ":
                continue
            assert rel["by_construction"] is True and rel["a"] < rel["b"]
            m = edge_matrix(rel)
            queries.setdefault(rel["b"], []).append(P.apply(m, meshes[rel["a"]].vertices))
            inverse = np.linalg.inv(m)
            queries.setdefault(rel["a"], []).append(P.apply(inverse, meshes[rel["b"]].vertices))
            if rel["type"] == "REF_SYM":
                assert np.linalg.norm(rel["params"][3:6]) == pytest.approx(1.0)
            if rel["type"] == "ROT_SYM":
                assert 0 < rel["params"][6] <= np.pi + 1e-12
        for target, points in queries.items():
            assert point_surface_distance(np.concatenate(points), meshes[target]).max() < 1e-5


def _relations(folder: Path, parent_name: str) -> list[list[dict]]:
    gt = json.loads((folder / "ground_truth.json").read_text())
    return [p["relations"] for p in gt["parents"] if p["name"] == parent_name]


def test_designed_symmetries_are_listed():
    by_design = {f: json.loads((f / "ground_truth.json").read_text())["design"] for f in SHAPES}
    star = next(f for f, d in by_design.items() if d.get("star_legs") == 5)
    (rels,) = _relations(star, "star_leg_set")
    rots = [r for r in rels if r["type"] == "ROT_SYM"]
    legs = [n["id"] for n in nodes_of(star) if n["name"] == "leg"]
    for a, b in itertools.combinations(legs, 2):
        angles = [r["params"][6] for r in rots if (r["a"], r["b"]) == (a, b)]
        assert angles, (a, b)
        k = angles[0] / (2 * np.pi / 5)
        assert abs(k - round(k)) < 1e-9 and round(k) != 0
    arms = next(f for f, d in by_design.items() if d.get("arms"))
    root_rels = _relations(arms, "chair")[0]
    arm_ids = [n["id"] for n in nodes_of(arms) if n["name"] == "chair_arm"]
    ref = [r for r in root_rels if r["type"] == "REF_SYM" and [r["a"], r["b"]] == arm_ids]
    assert ref and abs(abs(ref[0]["params"][3]) - 1.0) < 1e-9  # mirror plane normal +-x
    slats = next(
        f for f, d in by_design.items() if d.get("slats", 0) >= 4 and d.get("slat_kind") == "box"
    )
    (rels,) = _relations(slats, "back_surface")
    ids = [n["id"] for n in nodes_of(slats) if n["name"] == "back_surface_vertical_bar"]
    trans = {(r["a"], r["b"]) for r in rels if r["type"] == "TRANS_SYM"}
    assert set(itertools.combinations(ids, 2)) <= trans


def test_adjacency_mixes_contacts_near_misses_and_separations():
    dists = []
    for folder in SHAPES:
        gt = json.loads((folder / "ground_truth.json").read_text())
        dists += [
            (r["dist"], r["threshold"])
            for p in gt["parents"]
            for r in p["relations"]
            if r["type"] == "ADJ"
        ]
    d = np.array(dists)
    touching = (d[:, 0] == 0).sum()
    near = ((d[:, 0] > 0) & (d[:, 0] < d[:, 1])).sum()
    gap_near = ((d[:, 0] >= d[:, 1]) & (d[:, 0] < 3 * d[:, 1])).sum()
    apart = (d[:, 0] >= 3 * d[:, 1]).sum()
    assert touching > 2 * near and near >= 10 and gap_near >= 5 and apart >= 50
    assert touching > 0.5 * (d[:, 0] < d[:, 1]).sum()


# ---------------------------------------------------------------------------
# bad inputs


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_shape_is_broken_as_claimed(tmp_path, kind):
    folder = write_bad_shape(tmp_path, kind)
    record = json.loads((folder / "bad_input.json").read_text())
    assert record["kind"] == kind and folder.name == record["anno_id"]
    tree_text = (folder / "result_after_merging.json").read_text()
    obj = folder / "objs" / f"{record['obj']}.obj"
    if kind == "malformed_json":
        with pytest.raises(json.JSONDecodeError):
            json.loads(tree_text)
    else:
        nodes = nodes_of(folder)
        ids = [n.get("id") for n in nodes]
        if kind == "missing_obj":
            assert not obj.exists() and any(record["obj"] in n["objs"] for n in nodes)
        elif kind == "empty_mesh":
            assert len(read_obj(obj).faces) == 0
        elif kind == "nan_coords":
            assert not np.isfinite(read_obj(obj).vertices).all()
        elif kind == "duplicate_ids":
            assert len(set(ids)) < len(ids) and ids.count(record["node_id"]) == 2
        elif kind == "missing_ids":
            assert None in ids
        elif kind == "path_traversal":
            assert all("../../x" in n["objs"] for n in nodes if record["obj"] in n["objs"])
            assert any("../../x" in n["objs"] for n in nodes)
        elif kind == "unreadable_obj":
            with pytest.raises(UnicodeDecodeError):
                obj.read_text(encoding="utf-8")
    # Everything else in the folder is intact: only the claimed breakage fails.
    with pytest.raises(partnet.PartNetError):
        partnet.read_partnet_shape(folder)


def test_bad_shapes_leave_clean_shapes_alone(tmp_path):
    clean = write_shape(tmp_path, "Table", 5, seed=0)
    before = tree_files(clean)
    write_bad_shape(tmp_path, "missing_obj")
    assert tree_files(clean) == before
    with pytest.raises(ValueError, match="unknown bad-shape kind"):
        write_bad_shape(tmp_path, "nope")


# ---------------------------------------------------------------------------
# variety, primitives, command line


def test_variety_across_a_generated_set():
    chairs = [build_shape("Chair", i, seed=11)[1] for i in range(21)]
    assert {d["base"] for d in chairs} == {"four_leg", "star", "pedestal"}
    assert {d["slats"] for d in chairs if d["back"] == "slats"} == {2, 3, 4, 5, 6, 7}
    assert any(d["back"] == "single" for d in chairs)
    assert {d["arms"] for d in chairs} == {True, False}
    assert len({d["leg_style"] for d in chairs if "leg_style" in d}) >= 3
    tables = [build_shape("Table", i, seed=11)[1] for i in range(9)]
    assert {d["base"] for d in tables} == {"four_leg", "star", "pedestal"}
    storage = [build_shape("StorageFurniture", i, seed=11)[1] for i in range(9)]
    assert {d["layout"] for d in storage} == {"drawers", "doors", "mixed"}
    assert any(d["drawers"] >= 2 for d in storage) and any(d["doors"] == 2 for d in storage)


def test_primitives_are_closed_outward_and_small():
    meshes = [
        P.box((1, 2, 3)),
        P.cylinder(0.5, 2),
        P.cylinder(0.5, 2, radius_top=0.2),
        P.tapered_prism((1, 1), (0.5, 0.4), 2),
        P.ellipsoid((1, 2, 3)),
        P.capsule(0.3, 1),
        P.swept_prism(np.array([[0, 1, 0], [0, 0.5, 0], [0.3, 0, 0]]), 0.1, 0.1),
    ]
    for m in meshes:
        edges = np.sort(m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(edges, axis=0, return_counts=True)
        assert (counts == 2).all() and P.signed_volume(m) > 0 and len(m.vertices) < 200
    assert P.signed_volume(P.box((1, 2, 3))) == pytest.approx(6.0)
    assert P.signed_volume(P.cylinder(1, 1, 64)) == pytest.approx(np.pi, rel=2e-3)
    mirrored = P.transform(P.box((1, 2, 3)), P.reflection((1, 0, 0)))
    assert P.signed_volume(mirrored) == pytest.approx(6.0)  # winding flipped back outwards


def test_counts_and_cli(tmp_path):
    assert split_count(30, ["Chair", "Table", "StorageFurniture"]) == {
        "Chair": 12,
        "Table": 10,
        "StorageFurniture": 8,
    }
    assert sum(split_count(7, ["Chair", "Table", "StorageFurniture"]).values()) == 7
    with pytest.raises(FixtureError, match="unknown categories"):
        split_count(3, ["Sofa"])
    # Category names are matched in any case; repeats count once.
    (one,) = generate(tmp_path / "case", 1, categories=["storagefurniture", "StorageFurniture"])
    assert one.name == "930000"
    result = CliRunner().invoke(
        make_fixtures_command, ["--out", str(tmp_path), "--count", "2", "--categories", "Table"]
    )
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "data_v0").iterdir()) == ["920000", "920001"]
    bad = CliRunner().invoke(
        make_fixtures_command, ["--out", str(tmp_path), "--categories", "Sofa"]
    )
    assert bad.exit_code != 0 and "unknown categories" in bad.output
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "partgraph.fixtures",
            "--out",
            str(tmp_path / "m"),
            "--count",
            "1",
            "--categories",
            "StorageFurniture",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "m" / "data_v0" / "930000" / "ground_truth.json").is_file()
