"""Adjacency: exact surface distance against 0.05 x the mean bounding-sphere radius."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from partgraph.geometry.distance import bounding_sphere, faces_near_box
from partgraph.hierarchy import PartMesh
from partgraph.relations import adjacency
from partgraph.relations.adjacency import (
    adjacency_distance,
    distance_below,
    exact_distance,
    sphere_gap,
)
from partgraph.relations.detect import (
    RelationConfig,
    detect_from_geometry,
    detect_sibling_relations,
)
from partgraph.relations.features import pair_threshold, prepare_part, prepare_siblings


def _box(size, centre) -> PartMesh:
    box = trimesh.creation.box(size)
    box.apply_translation(centre)
    return PartMesh(np.asarray(box.vertices), np.asarray(box.faces))


SEAT = _box([0.6, 0.05, 0.6], [0.0, 0.0, 0.0])


def _threshold(a: PartMesh, b: PartMesh) -> float:
    """The rule written out from the geometry module's sphere, independently."""
    return 0.05 * (bounding_sphere(a.vertices)[1] + bounding_sphere(b.vertices)[1]) / 2


def _leg(gap: float) -> PartMesh:
    """A leg under the seat with its top ``gap`` below the seat's underside."""
    return _box([0.05, 0.4, 0.05], [0.2, -0.025 - gap - 0.2, 0.2])


def _adj(edges):
    return [e for e in edges if e.type == "ADJ"]


def test_touching_parts_are_adjacent_at_distance_zero():
    edges = detect_sibling_relations([SEAT, _leg(0.0)], ["seat", "leg"])
    (adj,) = _adj(edges)
    assert (adj.part_a, adj.part_b, adj.dist) == (0, 1, 0.0)


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_nearly_touching_parts_are_adjacent_with_the_exact_gap(fraction):
    threshold = _threshold(SEAT, _leg(0.01))  # radii do not depend on the gap
    leg = _leg(fraction * threshold)
    (adj,) = _adj(detect_sibling_relations([SEAT, leg], ["seat", "leg"]))
    assert adj.dist == pytest.approx(fraction * threshold, abs=1e-9)


@pytest.mark.parametrize("fraction", [1.1, 3.0, 40.0])
def test_separated_parts_are_not_adjacent(fraction):
    threshold = _threshold(SEAT, _leg(0.01))
    leg = _leg(fraction * threshold)
    assert _adj(detect_sibling_relations([SEAT, leg], ["seat", "leg"])) == []


def test_intersecting_parts_are_adjacent_at_distance_zero():
    leg = _box([0.05, 0.4, 0.05], [0.2, -0.1, 0.2])  # pierces the seat
    (adj,) = _adj(detect_sibling_relations([SEAT, leg], ["seat", "leg"]))
    assert adj.dist == 0.0


def test_crossing_thin_cylinders_touch():
    bar = trimesh.creation.cylinder(radius=0.01, height=1.0, sections=12)
    other = bar.copy()
    other.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    meshes = [PartMesh(m.vertices, m.faces) for m in (bar, other)]
    (adj,) = _adj(detect_sibling_relations(meshes, ["bar", "bar2"]))
    assert adj.dist == 0.0


def test_sphere_gap_is_a_lower_bound_and_far_pairs_skip_the_exact_query():
    a, b = prepare_part(SEAT), prepare_part(_leg(0.3))
    assert sphere_gap(a, b) <= exact_distance(a, b) + 1e-12
    far = prepare_part(_box([0.05, 0.4, 0.05], [5.0, 0.0, 0.0]))
    threshold = pair_threshold(a, far)
    assert sphere_gap(a, far) > threshold
    assert adjacency_distance(a, far, threshold) is None
    assert far._bvh is None  # decided without building the hierarchy


def test_adj_ratio_option_moves_the_threshold():
    threshold = _threshold(SEAT, _leg(0.01))
    leg = _leg(1.5 * threshold)
    meshes, labels = [SEAT, leg], ["seat", "leg"]
    assert _adj(detect_sibling_relations(meshes, labels)) == []
    loose = RelationConfig(adj_ratio=0.1)
    (adj,) = _adj(detect_sibling_relations(meshes, labels, loose))
    assert adj.dist == pytest.approx(1.5 * threshold, abs=1e-9)


def test_part_without_geometry_gets_no_edges():
    empty = PartMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    edges = detect_sibling_relations([SEAT, empty, _leg(0.0)], ["seat", "x", "leg"])
    assert {(e.part_a, e.part_b) for e in edges} == {(0, 2)}


def _sphere(radius: float, centre, subdivisions: int = 3) -> PartMesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(centre)
    return PartMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))


@pytest.mark.parametrize("seed", range(6))
def test_cropped_exact_query_gives_the_full_query_distance_below_the_threshold(seed):
    """The exact query runs only on triangles near the other part's box; whenever the
    full distance is below the threshold it must be the very same number, and above
    it the pair must be rejected (spheres and boxes, touching, near, crossing, far)."""
    rng = np.random.default_rng(seed)
    big = _sphere(0.5, [0.0, 0.0, 0.0])
    for _ in range(8):
        radius = rng.uniform(0.05, 0.3)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        gap = rng.choice([-0.6, -0.05, 0.0, 0.3, 0.9, 2.0]) * 0.05 * (0.5 + radius) / 2
        small = _sphere(radius, direction * (0.5 + radius + gap), subdivisions=2)
        a, b = prepare_part(big), prepare_part(small)
        threshold = pair_threshold(a, b)
        full = exact_distance(a, b)
        below = distance_below(a, b, threshold)
        if full < threshold:
            assert below == full
        else:
            assert below is None


def test_cropped_query_builds_a_small_hierarchy_for_a_small_contact():
    """A leg touching a finely tessellated seat: only the seat triangles near the
    leg's box enter the exact query (the seat's whole hierarchy is never built)."""
    seat = prepare_part(_sphere(0.5, [0.0, 0.0, 0.0], subdivisions=5))
    leg = prepare_part(_box([0.02, 0.4, 0.02], [0.0, -0.7, 0.0]))
    near = faces_near_box(seat.mesh, leg.box, pair_threshold(seat, leg))
    assert 0 < near.sum() < len(seat.mesh.faces) / 50
    assert distance_below(seat, leg, pair_threshold(seat, leg)) == pytest.approx(0.0, abs=1e-9)
    assert seat._bvh is None


def test_crossing_parts_are_settled_without_any_hierarchy():
    """Two finely tessellated parts that cross: an edge provably passes through the
    other surface, so the distance is 0 with no FCL hierarchy built at all, and the
    ray casts only see the other part's triangles near the edges' box (a crop scene,
    not the whole part's)."""
    a = prepare_part(_sphere(0.5, [0.0, 0.0, 0.0], subdivisions=4))
    b = prepare_part(_sphere(0.3, [0.6, 0.0, 0.0], subdivisions=4))
    assert distance_below(a, b, pair_threshold(a, b)) == 0.0
    assert exact_distance(prepare_part(a.mesh), prepare_part(b.mesh)) == 0.0
    assert a._bvh is None and b._bvh is None
    assert a._cropped_faces == 0 and b._cropped_faces == 0
    assert a._scene is None and b._scene is None
    assert 0 < a._cropped_scene_faces + b._cropped_scene_faces  # one proof, on a crop
    assert a._cropped_scene_faces < len(a.mesh.faces) / 2
    assert b._cropped_scene_faces < len(b.mesh.faces) / 2


def test_nested_parts_are_not_taken_for_crossing():
    """A sphere just inside another never crosses it: the crossing test proves nothing
    and the exact query gives the positive gap between the two surfaces."""
    outer = prepare_part(_sphere(0.5, [0.0, 0.0, 0.0], subdivisions=4))
    inner = prepare_part(_sphere(0.49, [0.0, 0.0, 0.0], subdivisions=4))
    distance = distance_below(outer, inner, pair_threshold(outer, inner))
    assert distance == exact_distance(outer, inner)
    assert 0.005 < distance < 0.011


def test_a_part_near_many_siblings_builds_its_hierarchy_once():
    """Crops are for a small contact; once a part's crops would add up to its own size
    (many siblings around it) its whole hierarchy is built, once, and reused, and
    every distance is the full query's."""
    hub = prepare_part(_sphere(0.5, [0.0, 0.0, 0.0], subdivisions=3))
    whole = prepare_part(hub.mesh)
    directions = np.array([d for d in np.ndindex(3, 3, 3) if d != (1, 1, 1)], float) - 1.0
    for direction in directions / np.linalg.norm(directions, axis=1)[:, None]:
        spoke = prepare_part(_sphere(0.3, direction * 0.81, subdivisions=1))
        threshold = pair_threshold(hub, spoke)
        full = exact_distance(whole, spoke)
        assert distance_below(hub, spoke, threshold) == (full if full < threshold else None)
    assert hub._bvh is not None
    assert hub._cropped_faces <= len(hub.mesh.faces)


def test_a_near_pair_crops_to_the_nearest_vertices_distance():
    """Two finely tessellated ellipsoids whose nearest vertices face each other 0.3 of
    the threshold apart: hundreds of triangles lie within the threshold of the other's
    box, but only the few within the nearest vertex pair's distance enter the
    hierarchies, and the distance is the full query's."""

    def ellipsoid(centre) -> PartMesh:
        mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
        mesh.apply_scale([1.0, 0.8, 0.6])
        mesh.apply_translation(centre)
        return PartMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))

    a = prepare_part(ellipsoid([0.0, 0.0, 0.0]))
    threshold = pair_threshold(a, a)
    b = prepare_part(ellipsoid([0.0, 0.0, 0.6 + 0.3 * threshold]))
    near = faces_near_box(a.mesh, b.box, threshold).sum()
    assert near > 500
    full = exact_distance(prepare_part(a.mesh), prepare_part(b.mesh))
    assert distance_below(a, b, threshold) == full == pytest.approx(0.3 * threshold)
    assert 0 < a._cropped_faces < near / 10


def test_a_small_part_enters_every_exact_query_whole():
    """A part of a few triangles (a box leg) takes its whole hierarchy, built once and
    shared by all its pairs, not a crop for each; the distances are the full query's
    (touching, near and beyond the threshold, next to small and large siblings)."""
    leg = prepare_part(_leg(0.0))
    assert len(leg.mesh.faces) <= adjacency.SMALL_PART_FACES
    siblings = [SEAT, _box([0.05, 0.4, 0.05], [0.27, -0.225, 0.2]), _sphere(0.1, [0.2, -0.2, 0.33])]
    siblings += [_box([0.05, 0.05, 0.05], [0.2, -0.5, 0.2 + k * 0.01]) for k in range(4)]
    for mesh in siblings:
        other = prepare_part(mesh)
        threshold = pair_threshold(leg, other)
        full = exact_distance(prepare_part(leg.mesh), prepare_part(other.mesh))
        assert distance_below(leg, other, threshold) == (full if full < threshold else None)
    assert leg._bvh is not None and leg._cropped_faces == 0


def _slat_row(count: int, gap_fraction: float) -> list[PartMesh]:
    """``count`` copies of a slat in a row, each about ``gap_fraction`` x the pair
    threshold from the next (a spacing and coordinates of 6 decimals, as in OBJ files)."""
    slat = _box([0.05, 0.4, 0.05], [0.0, 0.0, 0.0])
    radius = bounding_sphere(slat.vertices)[1]
    step = round(0.05 + gap_fraction * 0.05 * radius, 6)
    return [
        PartMesh(np.round(slat.vertices + [k * step, 0.0, 0.0], 6), slat.faces)
        for k in range(count)
    ]


def _counted_queries(monkeypatch) -> list[int]:
    """A list that gets an entry for every exact query (:func:`distance_below` call)."""
    calls: list[int] = []
    measure = adjacency.distance_below
    monkeypatch.setattr(
        adjacency, "distance_below", lambda *args: calls.append(1) or measure(*args)
    )
    return calls


def test_pairs_in_the_same_relative_position_share_one_distance(monkeypatch):
    """Six evenly spaced copies: five neighbour pairs in one relative position, so one
    exact query; every neighbour pair is adjacent at the spacing's gap (to the 1e-6
    rounding of the copies), and the decisions are those of each pair alone."""
    row = _slat_row(6, 0.5)
    calls = _counted_queries(monkeypatch)
    config = RelationConfig(types=("ADJ",))
    edges = detect_sibling_relations(row, ["slat"] * 6, config)
    assert len(calls) == 1
    assert [(e.part_a, e.part_b) for e in edges] == [(k, k + 1) for k in range(5)]
    (alone,) = detect_sibling_relations(row[:2], ["slat"] * 2, config)
    for e in edges:
        assert e.dist == pytest.approx(alone.dist, abs=2e-6)


def test_a_shared_distance_that_its_margin_could_carry_across_the_threshold_is_measured(
    monkeypatch,
):
    """When the copies' mismatch could move a shared distance across the threshold, each
    pair is measured on itself, and gets its own exact distance."""
    row = _slat_row(4, 0.5)
    parts = prepare_siblings(row, ["slat"] * 4)
    for part in parts[1:]:
        part.copy_mismatch = 0.6 * pair_threshold(parts[0], part)  # margin > |0.5 t - t|
    calls = _counted_queries(monkeypatch)
    edges = detect_from_geometry(parts, ["slat"] * 4, RelationConfig(types=("ADJ",)))
    assert len(calls) == 3
    assert [(e.part_a, e.part_b) for e in edges] == [(0, 1), (1, 2), (2, 3)]
    for e in edges:
        own = exact_distance(prepare_part(row[e.part_a]), prepare_part(row[e.part_b]))
        assert e.dist == own


@pytest.mark.parametrize("fraction", [0.98, 0.9999, 1.0001, 1.0005, 1.02])
def test_shared_adjacency_decides_as_each_pair_alone_near_the_threshold(fraction):
    """Rows of turned, finely tessellated copies whose neighbours are ``fraction`` x the
    threshold apart (within the copies' rounding for the middle three), coordinates
    rounded to 6 decimals: sharing never changes which pairs are adjacent, and a shared
    distance is the pair's own to the rounding."""
    rng = np.random.default_rng(int(fraction * 1e4))
    ball = _sphere(0.1, [0.0, 0.0, 0.0], subdivisions=2)
    turn = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    part = PartMesh(ball.vertices @ turn.T * [1.0, 0.7, 0.5], ball.faces)
    first = prepare_part(part)
    step = float(np.ptp(part.vertices[:, 0]))
    for _ in range(3):  # the spacing that puts the neighbours `fraction` x the threshold apart
        moved = prepare_part(PartMesh(part.vertices + [step, 0.0, 0.0], part.faces))
        step += fraction * pair_threshold(first, moved) - exact_distance(first, moved)
    row = [PartMesh(np.round(part.vertices + [k * step, 0, 0], 6), part.faces) for k in range(5)]
    config = RelationConfig(types=("ADJ",))
    edges = detect_sibling_relations(row, ["ball"] * 5, config)
    shared = {(e.part_a, e.part_b): e.dist for e in edges}
    for i in range(5):
        for j in range(i + 1, 5):
            alone = detect_sibling_relations([row[i], row[j]], ["ball"] * 2, config)
            assert ((i, j) in shared) == bool(alone)
            if alone:
                assert shared[(i, j)] == pytest.approx(alone[0].dist, abs=2e-6)


def _grid_plate(cells: int = 96) -> PartMesh:
    """A finely tessellated unit square in the plane y = 0 (one side), 2 x cells^2
    triangles; with cells even, z = 0 is a grid line."""
    u = np.linspace(-0.5, 0.5, cells + 1)
    x, z = np.meshgrid(u, u, indexing="ij")
    vertices = np.column_stack([x.ravel(), np.zeros(x.size), z.ravel()])
    k = (np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None, :]).ravel()
    quads = np.column_stack([k, k + cells + 1, k + cells + 2, k + 1])
    return PartMesh(vertices, np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]))


def test_parts_that_only_touch_are_settled_by_a_shared_vertex(monkeypatch):
    """A plate standing on another along one of its grid lines (a T-joint) crosses it
    nowhere: neither crossing proof can hold, and the shared vertices put the two at 0
    with no nearest-vertex search and no exact query."""
    floor = _grid_plate()
    wall = PartMesh(floor.vertices[:, [0, 2, 1]] + [0.0, 0.5, 0.0], floor.faces)  # on z = 0
    a, b = prepare_part(floor), prepare_part(wall)
    threshold = pair_threshold(a, b)
    every = np.ones(len(floor.faces), dtype=bool)
    corners = adjacency._corners_of(a, every), adjacency._corners_of(b, every)
    assert adjacency._share_a_vertex(*corners)
    monkeypatch.setattr(adjacency, "_vertex_gap", lambda *args: pytest.fail("searched vertices"))
    monkeypatch.setattr(adjacency, "bvh_distance", lambda *args: pytest.fail("exact query"))
    assert distance_below(a, b, threshold) == 0.0
    # Lifted off by a hair, the same plates share no vertex.
    lifted = prepare_part(PartMesh(wall.vertices + [0.0, 1e-9, 0.0], wall.faces))
    lifted_corners = adjacency._corners_of(lifted, every)
    assert not adjacency._share_a_vertex(corners[0], lifted_corners)
