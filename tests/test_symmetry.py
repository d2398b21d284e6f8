"""Symmetry detection between sibling parts: reflections of off-centre geometry,
rotations by any angle, translations, near misses rejected, noisy copies accepted,
independence of vertex order, tessellation and sampling seed."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from partgraph.geometry.rotation import axis_angle_to_matrix as axis_angle_rotation
from partgraph.hierarchy import PartMesh
from partgraph.relations.detect import RelationConfig, detect_sibling_relations
from partgraph.relations.features import prepare_part
from partgraph.relations.symmetry import (
    fit_symmetry,
    reflection_transform,
    rotation_transform,
    transform_from_params,
)


def _mesh(m: trimesh.Trimesh) -> PartMesh:
    return PartMesh(np.asarray(m.vertices), np.asarray(m.faces))


def _box(size, centre) -> trimesh.Trimesh:
    box = trimesh.creation.box(size)
    box.apply_translation(centre)
    return box


def _bracket() -> PartMesh:
    """An asymmetric part (no symmetry of its own) whose bulk is far from its box
    centre: a bar, an upright at one end and a block sticking out at the other."""
    pieces = [
        _box([0.40, 0.08, 0.10], [0.0, 0.0, 0.0]),
        _box([0.08, 0.30, 0.10], [-0.16, 0.19, 0.0]),
        _box([0.10, 0.10, 0.22], [0.15, 0.0, 0.16]),
    ]
    return _mesh(trimesh.util.concatenate(pieces))


def _moved(mesh: PartMesh, matrix: np.ndarray, translation: np.ndarray) -> PartMesh:
    return PartMesh(mesh.vertices @ matrix.T + translation, mesh.faces)


def _maps_onto(edge_type, params, a: PartMesh, b: PartMesh, tol=1e-4) -> bool:
    """The edge's transform carries a's vertices onto b's vertex set."""
    matrix, translation = transform_from_params(edge_type, params)
    mapped = a.vertices @ matrix.T + translation
    return bool(cKDTree(b.vertices).query(mapped)[0].max() < tol)


def _types(edges) -> set[str]:
    return {e.type for e in edges}


def _edge(edges, kind):
    return next(e for e in edges if e.type == kind)


def test_reflection_of_off_centre_geometry_is_exact():
    a = _moved(_bracket(), np.eye(3), np.array([0.45, 0.1, 0.05]))
    normal = np.array([1.0, 0.25, -0.1]) / np.linalg.norm([1.0, 0.25, -0.1])
    matrix, translation = reflection_transform(np.array([0.02, 0.0, 0.0]), normal)
    b = _moved(a, matrix, translation)
    edges = detect_sibling_relations([a, b], ["arm", "arm"])
    assert "REF_SYM" in _types(edges)
    ref = _edge(edges, "REF_SYM")
    assert ref.dist < 1e-5
    assert abs(abs(np.dot(ref.params[3:6], normal)) - 1) < 1e-6
    # The reported point lies on the mirror plane.
    assert abs(np.dot(np.array(ref.params[:3]) - [0.02, 0, 0], normal)) < 1e-6
    assert _maps_onto("REF_SYM", ref.params, a, b)


@pytest.mark.parametrize("degrees", [72, 90, 180])
def test_rotation_by_any_angle(degrees):
    a = _moved(_bracket(), np.eye(3), np.array([0.5, 0.0, 0.1]))
    axis = np.array([0.0, 1.0, 0.0])
    pivot = np.array([0.05, 0.3, -0.02])
    matrix, translation = rotation_transform(pivot, axis, np.radians(degrees))
    b = _moved(a, matrix, translation)
    edges = detect_sibling_relations([a, b], ["leg", "leg"])
    assert "ROT_SYM" in _types(edges)
    rot = _edge(edges, "ROT_SYM")
    assert rot.dist < 1e-5
    got_axis = np.array(rot.params[3:6])
    assert abs(abs(np.dot(got_axis, axis)) - 1) < 1e-6
    # A rotation by -x about -axis is the same rotation; compare the signed angle.
    signed = rot.params[6] * np.sign(np.dot(got_axis, axis))
    assert np.isclose(np.degrees(signed) % 360, degrees % 360, atol=1e-3)
    # The pivot is on the true axis.
    off = np.array(rot.params[:3]) - pivot
    assert np.linalg.norm(off - np.dot(off, axis) * axis) < 1e-6
    assert _maps_onto("ROT_SYM", rot.params, a, b)
    # The asymmetric bracket has no mirror or translated copy here.
    assert "TRANS_SYM" not in _types(edges)


def test_five_leg_star_base_rotations():
    arm = _box([0.30, 0.04, 0.06], [0.2, 0.0, 0.0])
    caster = _box([0.05, 0.08, 0.05], [0.33, -0.05, 0.0])
    leg = _mesh(trimesh.util.concatenate([arm, caster]))
    legs = []
    for k in range(5):
        matrix = axis_angle_rotation(np.array([0.0, 1.0, 0.0]), 2 * np.pi * k / 5)
        legs.append(_moved(leg, matrix, np.zeros(3)))
    edges = detect_sibling_relations(legs, ["leg"] * 5)
    rotations = {(e.part_a, e.part_b): e for e in edges if e.type == "ROT_SYM"}
    assert set(rotations) == {(i, j) for i in range(5) for j in range(i + 1, 5)}
    for (i, j), edge in rotations.items():
        assert _maps_onto("ROT_SYM", edge.params, legs[i], legs[j])


def test_a_ring_of_legs_is_searched_once_then_turns_about_the_axis_found(monkeypatch):
    """Five legs of a swivel base: the first pair's search finds the vertical axis, and
    the other nine pairs are rotations about it found without a search, each mapping
    its legs onto each other."""
    import partgraph.relations.symmetry as symmetry

    arm = _box([0.30, 0.04, 0.06], [0.2, 0.0, 0.0])
    caster = _box([0.05, 0.08, 0.05], [0.33, -0.05, 0.0])
    leg = _mesh(trimesh.util.concatenate([arm, caster]))
    up = np.array([0.0, 1.0, 0.0])
    legs = [_moved(leg, axis_angle_rotation(up, 2 * np.pi * k / 5), np.zeros(3)) for k in range(5)]
    searches = []
    search = symmetry._candidates_for
    monkeypatch.setattr(
        symmetry, "_candidates_for", lambda *args: searches.append(1) or search(*args)
    )
    edges = detect_sibling_relations(legs, ["leg"] * 5, RelationConfig(types=("ROT_SYM",)))
    assert len(searches) == 1
    assert len(edges) == 10
    for e in edges:
        assert abs(np.asarray(e.params[3:6]) @ up) == pytest.approx(1.0)
        assert min(abs(e.params[6] - np.radians(a)) for a in (72, 144)) < 1e-6
        assert _maps_onto("ROT_SYM", e.params, legs[e.part_a], legs[e.part_b])


def test_translated_slats():
    slat = _mesh(trimesh.creation.cylinder(radius=0.015, height=0.5, sections=24))
    slats = [_moved(slat, np.eye(3), np.array([0.12 * k, 0.3, -0.2])) for k in range(4)]
    edges = detect_sibling_relations(slats, ["back_slat"] * 4)
    trans = {(e.part_a, e.part_b): e for e in edges if e.type == "TRANS_SYM"}
    assert set(trans) == {(i, j) for i in range(4) for j in range(i + 1, 4)}
    for (i, j), edge in trans.items():
        assert np.allclose(edge.params, [0.12 * (j - i), 0.0, 0.0], atol=1e-6)
        assert edge.dist < 1e-5


def test_shorter_leg_is_not_a_copy():
    long_leg = _mesh(_box([0.05, 0.50, 0.05], [0.0, 0.0, 0.0]))
    short_leg = _mesh(_box([0.05, 0.40, 0.05], [0.4, 0.05, 0.0]))
    edges = detect_sibling_relations([long_leg, short_leg], ["leg", "leg"])
    assert not _types(edges) & {"REF_SYM", "ROT_SYM", "TRANS_SYM"}
    # The fitting error itself rejects it, not only the cheap pre-test.
    a, b = prepare_part(long_leg), prepare_part(short_leg)
    threshold = 0.05 * (a.radius + b.radius) / 2
    for kind in ("TRANS_SYM", "REF_SYM", "ROT_SYM"):
        fit = fit_symmetry(kind, a, b, threshold)
        assert fit is None or fit.error > 1.5 * threshold, kind


def test_noisy_copy_is_accepted():
    rng = np.random.default_rng(3)
    base = trimesh.creation.box([0.06, 0.5, 0.06]).subdivide().subdivide()
    a = _mesh(base)
    noisy = base.vertices + rng.normal(scale=1e-4, size=base.vertices.shape) + [0.45, 0, 0]
    b = PartMesh(noisy, base.faces)
    edges = detect_sibling_relations([a, b], ["leg", "leg"])
    assert {"TRANS_SYM", "REF_SYM", "ROT_SYM"} <= _types(edges)
    threshold = 0.05 * 0.25
    assert _edge(edges, "TRANS_SYM").dist < 0.1 * threshold
    assert np.allclose(_edge(edges, "TRANS_SYM").params, [0.45, 0, 0], atol=2e-4)


def test_independent_of_vertex_order_tessellation_and_seed():
    a = _moved(_bracket(), np.eye(3), np.array([0.4, 0.0, 0.0]))
    matrix, translation = rotation_transform(np.zeros(3), np.array([0, 1.0, 0]), np.radians(90))
    b = _moved(a, matrix, translation)
    # b again, re-tessellated (each triangle split in four) and in shuffled order.
    fine = trimesh.Trimesh(b.vertices, b.faces, process=False).subdivide()
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(fine.vertices))
    inverse = np.argsort(perm)
    faces = inverse[np.asarray(fine.faces)][rng.permutation(len(fine.faces))]
    b2 = PartMesh(np.asarray(fine.vertices)[perm], faces)
    results = []
    for mesh_b in (b, b2):
        for seed in (0, 7):
            edges = detect_sibling_relations([a, mesh_b], ["x", "x"], RelationConfig(seed=seed))
            results.append(edges)
    for edges in results:
        assert _types(edges) == _types(results[0]) == {"ROT_SYM"}
        rot = _edge(edges, "ROT_SYM")
        assert np.allclose(rot.params, _edge(results[0], "ROT_SYM").params, atol=1e-5)


def test_same_label_rule_and_all_pairs():
    a = _mesh(_box([0.05, 0.5, 0.05], [0, 0, 0]))
    b = _mesh(_box([0.05, 0.5, 0.05], [0.5, 0, 0]))
    assert detect_sibling_relations([a, b], ["leg", "arm"]) == []
    edges = detect_sibling_relations([a, b], ["leg", "arm"], RelationConfig(same_label_only=False))
    assert "TRANS_SYM" in _types(edges)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="adj_ratio"):
        RelationConfig(adj_ratio=0)
    with pytest.raises(ValueError, match="types"):
        RelationConfig(types=("ADJ", "MIRROR"))
    with pytest.raises(ValueError, match="labels"):
        detect_sibling_relations([_bracket()], ["a", "b"])


@pytest.mark.parametrize("kind", ["ROT_SYM", "REF_SYM", "TRANS_SYM"])
def test_refinement_recovers_from_a_rough_start(kind):
    from partgraph.relations.symmetry import FitSettings, fitting_error, refine

    a_mesh = _moved(_bracket(), np.eye(3), np.array([0.4, 0.05, 0.0]))
    if kind == "ROT_SYM":
        truth = rotation_transform(np.array([0.0, 0, 0.1]), np.array([0, 1.0, 0]), np.radians(72))
    elif kind == "REF_SYM":
        truth = reflection_transform(np.zeros(3), np.array([1.0, 0, 0]))
    else:
        truth = (np.eye(3), np.array([0.3, 0.0, 0.2]))
    a, b = prepare_part(a_mesh), prepare_part(_moved(a_mesh, *truth))
    threshold = 0.05 * a.radius
    # Start 3 degrees and 7% of the radius off the true transform.
    tilt = axis_angle_rotation(np.array([0.6, 0.0, 0.8]), np.radians(3))
    start_m = (tilt if kind != "TRANS_SYM" else np.eye(3)) @ truth[0]
    start_t = truth[1] + 0.05 * a.radius * np.array([1.0, -1.0, 0.5])
    assert fitting_error(a, b, start_m, start_t) > threshold
    matrix, translation = refine(kind, a, b, start_m, start_t, FitSettings(icp_iterations=20))
    assert fitting_error(a, b, matrix, translation) < 0.1 * threshold
    assert np.allclose(matrix, truth[0], atol=1e-3)


def test_copies_side_by_side_take_the_half_turn_without_a_search(monkeypatch):
    """Two-fold symmetric copies (legs, slats) are related by a half-turn about an
    axis through their midpoint: found directly, and it maps one onto the other."""
    import partgraph.relations.symmetry as symmetry

    leg = _mesh(_box([0.05, 0.4, 0.08], [0.0, 0.0, 0.0]))
    other = _moved(leg, np.eye(3), np.array([0.6, 0.0, 0.3]))
    a, b = prepare_part(leg), prepare_part(other)

    def no_search(*args, **kwargs):
        raise AssertionError("the frame search ran")

    monkeypatch.setattr(symmetry, "_candidates_for", no_search)
    fit = fit_symmetry("ROT_SYM", a, b, threshold=0.01)
    assert fit is not None and fit.error < 1e-6
    assert fit.params[6] == pytest.approx(np.pi)
    assert _maps_onto("ROT_SYM", fit.params, leg, other)


def test_copies_share_one_reference_and_each_motion_is_measured_once(monkeypatch):
    """A row of five translated copies: every pair is a translation, and its error is
    measured on the reference part, once for all ten pairs."""
    import partgraph.relations.symmetry as symmetry
    from partgraph.relations.features import prepare_siblings

    bracket = _bracket()
    row = [_moved(bracket, np.eye(3), np.array([0.0, 0.0, 0.5 * k])) for k in range(5)]
    parts = prepare_siblings(row, ["slat"] * 5)
    assert all(p.copy[0] is parts[0] for p in parts)
    # A copy's measures are its reference's, moved.
    np.testing.assert_allclose(parts[3].centroid, parts[0].centroid + [0.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(parts[3].samples, parts[0].samples + [0.0, 0.0, 1.5], atol=1e-12)
    assert parts[3].radius == parts[0].radius
    calls = []
    measured = symmetry._measured_error
    monkeypatch.setattr(
        symmetry,
        "_measured_error",
        lambda a, b, *rest: calls.append((a, b)) or measured(a, b, *rest),
    )
    edges = detect_sibling_relations(row, ["slat"] * 5, RelationConfig(types=("TRANS_SYM",)))
    assert {(e.part_a, e.part_b) for e in edges} == {
        (i, j) for i in range(5) for j in range(i + 1, 5)
    }
    assert all(e.dist < 1e-6 for e in edges)
    assert all(a is b for a, b in calls)  # measured on the reference only
    assert len(calls) == 1  # every pair's translation pulls back to the identity


def test_a_near_copy_is_measured_on_its_own():
    from partgraph.relations.features import prepare_siblings

    bracket = _bracket()
    nudged = PartMesh(
        bracket.vertices + np.where(np.arange(len(bracket.vertices)) == 3, 1e-3, 0.0)[:, None],
        bracket.faces,
    )
    moved = _moved(nudged, np.eye(3), np.array([1.0, 0, 0]))
    parts = prepare_siblings([bracket, moved], ["leg", "leg"])
    assert parts[1].copy[0] is parts[1]
    # Same surface, other label: not linked either (symmetry is tested within a label).
    copy = _moved(bracket, np.eye(3), np.array([1.0, 0, 0]))
    assert prepare_siblings([bracket, copy], ["leg", "arm"])[1].copy[0] is not None
    assert not prepare_siblings([bracket, copy], ["leg", "arm"])[1].is_copy


def test_copies_joined_through_a_fitted_turn_keep_exact_copy_motions():
    """Two classes of copies (a bracket and its translated copy; the bracket turned by
    72 degrees and its translated copy) are joined once a fit finds the turn: every
    part's copy motion then carries the reference onto it, members of the joined
    class included, and all pairs still get their rotation."""
    from partgraph.relations.detect import detect_from_geometry
    from partgraph.relations.features import prepare_siblings

    bracket = _bracket()
    turn = axis_angle_rotation(np.array([0.0, 1.0, 0.0]), np.radians(72.0))
    meshes = [
        bracket,
        _moved(bracket, np.eye(3), np.array([0.0, 0.0, 1.0])),
        _moved(bracket, turn, np.array([2.0, 0.0, 0.0])),
        _moved(bracket, turn, np.array([2.0, 0.0, 1.0])),
    ]
    parts = prepare_siblings(meshes, ["arm"] * 4)
    assert parts[3].copy[0] is parts[2]  # a signed permutation cannot relate 0 and 2
    edges = detect_from_geometry(parts, ["arm"] * 4, RelationConfig(types=("ROT_SYM",)))
    assert all(p.copy[0] is parts[0] for p in parts)
    for part in parts:
        reference, matrix, offset = part.copy
        moved = reference.mesh.vertices @ matrix.T + offset
        assert cKDTree(part.mesh.vertices).query(moved)[0].max() < 1e-9
    rotated = {(e.part_a, e.part_b) for e in edges}
    assert {(0, 2), (0, 3), (1, 2), (1, 3)} <= rotated


def test_pairs_of_copies_in_the_same_relative_position_share_one_fit(monkeypatch):
    """Five evenly spaced copies: ten pairs but four spacings, so four searches; every
    pair still gets its own translation."""
    import partgraph.relations.symmetry as symmetry

    bracket = _bracket()
    row = [_moved(bracket, np.eye(3), np.array([0.0, 0.0, 0.5 * k])) for k in range(5)]
    calls = []
    search = symmetry.fit_symmetry
    monkeypatch.setattr(
        symmetry, "fit_symmetry", lambda *args, **kw: calls.append(1) or search(*args, **kw)
    )
    edges = detect_sibling_relations(row, ["slat"] * 5, RelationConfig(types=("TRANS_SYM",)))
    assert len(calls) == 4
    assert len(edges) == 10
    for e in edges:
        np.testing.assert_allclose(e.params, [0.0, 0.0, 0.5 * (e.part_b - e.part_a)], atol=1e-9)


def test_pairs_between_two_classes_of_copies_share_fits_by_relative_position(monkeypatch):
    """Alternating slats of two kinds (a bracket and a 3%-wider bracket), evenly spaced
    to OBJ rounding (6 decimals): 28 pairs, but each pair of kinds and spacing is
    fitted once (13 searches), and every pair gets what fitting it alone gives."""
    import partgraph.relations.symmetry as symmetry

    bracket = _bracket()
    wider = PartMesh(bracket.vertices * np.array([1.03, 1.0, 1.0]), bracket.faces)
    row = [
        PartMesh(np.round(m.vertices + [0.0, 0.0, 0.37 * k], 6), m.faces)
        for k, m in enumerate([bracket, wider] * 4)
    ]
    config = RelationConfig(types=("TRANS_SYM",))
    calls = []
    search = symmetry.fit_symmetry
    monkeypatch.setattr(
        symmetry, "fit_symmetry", lambda *args, **kw: calls.append(1) or search(*args, **kw)
    )
    edges = detect_sibling_relations(row, ["slat"] * 8, config)
    assert len(calls) == 13
    assert len(edges) == 28  # the wider bracket is within the threshold of a translation
    for e in edges:
        (alone,) = detect_sibling_relations([row[e.part_a], row[e.part_b]], ["slat"] * 2, config)
        np.testing.assert_allclose(e.params, alone.params, atol=1e-5)
        assert e.dist == pytest.approx(alone.dist, abs=1e-5)


def test_a_motion_that_undoes_itself_is_measured_one_way(monkeypatch):
    """A mirror or a half-turn of a part onto itself maps the samples back where it maps
    them forward, so its two-way error and score are measured one way (one closest-point
    query, one nearest-sample pass) and equal the two-way values; a quarter turn, which
    is no inverse of itself, is measured both ways."""
    from partgraph.relations.features import PartGeometry
    from partgraph.relations.symmetry import _sample_scores, fitting_error

    part = prepare_part(_bracket())  # no symmetry of its own: every error below is large
    centre = part.centroid
    up = np.array([0.0, 0.0, 1.0])
    motions = {
        "mirror": (reflection_transform(centre, np.array([1.0, 0.0, 0.0])), 1),
        "half-turn": (rotation_transform(centre, up, np.pi), 1),
        "quarter turn": (rotation_transform(centre, up, np.pi / 2), 2),
    }
    calls = []
    for method in ("surface_distance_to", "nearest_samples"):
        original = getattr(PartGeometry, method)
        monkeypatch.setattr(
            PartGeometry,
            method,
            lambda self, pts, _m=method, _o=original: calls.append(_m) or _o(self, pts),
        )
    spacing = np.sqrt(part.area / len(part.samples))
    for name, ((matrix, translation), queries) in motions.items():
        calls.clear()
        error = fitting_error(part, part, matrix, translation, points=128, reuse=False)
        score = _sample_scores(part, part, [(matrix, translation)], 32, two_sided=True)[0]
        assert calls.count("surface_distance_to") == queries, name
        assert calls.count("nearest_samples") == queries, name
        # Both ways, in full (equal to the closest points' float32 rounding).
        inverse = (matrix.T, -matrix.T @ translation)
        moved = [part.samples[:128] @ m.T + t for m, t in ((matrix, translation), inverse)]
        both = max(part.surface_distance_to(points).max() for points in moved)
        both_score = max(part.nearest_samples(points[:32])[0].mean() for points in moved)
        assert error > 0.01 and error == pytest.approx(both, abs=1e-6), name
        assert score == pytest.approx(both_score - spacing, abs=1e-6), name
