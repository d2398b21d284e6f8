"""Copies among point sets and the box stage's use of them: a moved copy (translated,
mirrored, turned about a world axis) is recognised whatever its vertex order, a
near-copy is not, and the box stage fits each distinct hull once, giving copies the
original's box moved."""

from __future__ import annotations

import numpy as np
import pytest

import partgraph.dataset.build as build_module
import partgraph.geometry.congruence as congruence
from partgraph.dataset.build import box_stage
from partgraph.geometry.congruence import CopyIndex, copy_transform
from partgraph.geometry.obb import box_contains, fit_obb
from partgraph.hierarchy import Part, PartMesh, Shape

MIRROR_X = np.diag([-1.0, 1.0, 1.0])
QUARTER_Y = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _irregular(seed: int = 0, count: int = 60) -> np.ndarray:
    """Points (count, 3) with no symmetry of their own."""
    return np.random.default_rng(seed).normal(size=(count, 3)) * [0.3, 0.1, 0.05]


def _moved(points: np.ndarray, matrix: np.ndarray, offset, seed: int = 1) -> np.ndarray:
    moved = points @ matrix.T + np.asarray(offset)
    return moved[np.random.default_rng(seed).permutation(len(moved))]


@pytest.mark.parametrize("matrix", [np.eye(3), MIRROR_X, QUARTER_Y])
def test_a_moved_copy_is_found_in_any_vertex_order(matrix):
    source = _irregular()
    found = copy_transform(source, _moved(source, matrix, [2.0, -1.0, 0.5]))
    assert found is not None
    np.testing.assert_array_equal(found, matrix)


def test_a_near_copy_or_another_set_is_not_a_copy():
    source = _irregular()
    nudged = source.copy()
    nudged[7] += 1e-3  # 100 times the relative tolerance
    assert copy_transform(source, nudged + 1.0) is None
    assert copy_transform(source, _irregular(seed=3)) is None
    assert copy_transform(source, source[:-1]) is None
    # Turned by an angle no signed permutation makes, and also nudged: not a copy.
    assert copy_transform(source, _moved(nudged, _turn(0.3, [0.2, 0.5, 1.0]), [1.0, 0, 0])) is None


def _turn(angle: float, axis) -> np.ndarray:
    from partgraph.geometry.rotation import axis_angle_to_matrix

    axis = np.asarray(axis, dtype=float)
    return axis_angle_to_matrix(axis / np.linalg.norm(axis), angle)


@pytest.mark.parametrize("mirror", [False, True])
def test_a_copy_turned_by_any_angle_is_found_through_its_principal_axes(mirror):
    """A leg of a swivel base and the next one, 72 degrees on, written with 6 decimals
    (or mirrored too): found, with the exact motion to the rounding."""
    source = np.round(_irregular(), 6)
    motion = _turn(2 * np.pi / 5, [0.0, 1.0, 0.0]) @ (MIRROR_X if mirror else np.eye(3))
    found = copy_transform(source, np.round(_moved(source, motion, [0.3, 0.0, -0.2]), 6))
    assert found is not None
    np.testing.assert_allclose(found, motion, atol=1e-5)


def test_a_screw_written_with_6_decimals_is_a_copy_however_small():
    """A part 1.5 mm long (a screw) and its copy 4 cm away, both rounded to 6 decimals:
    the rounding is a third of a percent of its size, far above the relative tolerance,
    and within the absolute floor; a screw 10% longer is still no copy."""
    screw = _irregular() * (1.5e-3 / np.ptp(_irregular(), axis=0).max())
    written = np.round(screw, 6)
    moved = np.round(_moved(screw, _turn(0.9, [0.0, 0.0, 1.0]), [0.04, 0.0, 0.0]), 6)
    assert copy_transform(written, moved) is not None
    assert copy_transform(written, np.round(moved * 1.1, 6)) is None


def test_a_round_part_turned_about_a_slanted_axis_is_left_to_the_symmetry_search():
    """Two equal variances leave the principal axes undefined: no copy is claimed."""
    angles = np.linspace(0.0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    rod = np.concatenate([ring * 0.05, ring * 0.05 + [0.0, 0.0, 0.6]])
    rod[0] += [0.01, 0.0, 0.0]  # no longer round, but its variances barely change
    assert copy_transform(rod, rod @ _turn(0.7, [1.0, 1.0, 0.0]).T) is None


def test_a_mirrored_box_is_a_copy_through_the_motion_that_carries_its_triangles():
    """A box and its mirror image (mirrored vertices, triangles wound back): its corners
    also match under a translation, whose triangles do not correspond (the diagonals of
    four faces run the other way); the index tries the next motions."""
    corners = np.array([[x, y, z] for x in (0, 0.3) for y in (0, 0.1) for z in (0, 0.5)])
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    mirrored = corners @ MIRROR_X.T + [1.0, 0.0, 0.0]
    index = CopyIndex()
    index.add(corners, "box", faces)
    assert CopyIndex().find(corners, faces) is None  # empty index
    found = index.find(mirrored, faces[:, ::-1])
    assert found is not None
    matrix, offset, value, mismatch = found
    assert value == "box" and mismatch == pytest.approx(0.0, abs=1e-12)
    moved = corners @ matrix.T + offset
    np.testing.assert_allclose(moved[np.lexsort(moved.T)], mirrored[np.lexsort(mirrored.T)])
    assert not np.array_equal(matrix, np.eye(3))  # not the translation
    # A translated copy with the same triangles is found through the translation.
    matrix, offset, _, _ = index.find(corners + [0.7, 0.0, 0.0], faces)
    np.testing.assert_array_equal(matrix, np.eye(3))


def test_copy_index_returns_the_first_registered_match():
    index = CopyIndex()
    source = _irregular()
    index.add(_irregular(seed=5), "other")
    index.add(source, "original")
    matrix, offset, value, mismatch = index.find(_moved(source, MIRROR_X, [1.0, 0.0, 0.0]))
    assert value == "original"
    np.testing.assert_array_equal(matrix, MIRROR_X)
    np.testing.assert_allclose(offset, [1.0, 0.0, 0.0], atol=1e-12)
    assert mismatch < 1e-12
    assert index.find(_irregular(seed=9)) is None


def _convex_part(points: np.ndarray, label: str) -> Part:
    # A mesh's faces do not enter the box stage; one triangle keeps the mesh valid.
    return Part(label, mesh=PartMesh(points, np.array([[0, 1, 2]])))


def _box_fits(monkeypatch, root: Part) -> int:
    """Run the box stage on a shape with this root; the number of box searches."""
    shape = Shape(root, anno_id="s", category="Chair")
    for k, part in enumerate(shape.parts()):
        part.id = k
    calls = []
    monkeypatch.setattr(
        build_module, "fit_obb", lambda v, hull=None: calls.append(len(v)) or fit_obb(v, hull)
    )
    box_stage(shape)
    return len(calls)


def test_box_stage_fits_each_distinct_hull_once_and_moves_it_onto_copies(monkeypatch):
    arm = _irregular(count=80)
    left = _convex_part(arm + [-0.5, 0.0, 0.0], "arm")
    right = _convex_part(arm @ MIRROR_X.T + [0.5, 0.0, 0.0], "arm")
    seat = _convex_part(_irregular(seed=4, count=80), "seat")
    fits = _box_fits(monkeypatch, Part("chair", children=[left, right, seat]))
    assert fits == 3  # left arm, seat, chair; the right arm is the left one mirrored
    np.testing.assert_allclose(right.box.size, left.box.size, rtol=1e-12)
    mirrored = np.abs(MIRROR_X @ left.box.rotation)
    np.testing.assert_allclose(np.abs(right.box.rotation), mirrored, atol=1e-12)
    np.testing.assert_allclose(right.box.center, MIRROR_X @ left.box.center, atol=1e-12)
    for part in (left, right, seat):
        assert box_contains(part.box, part.mesh.vertices, tol=1e-9)


def test_box_stage_fits_a_ring_of_turned_legs_once(monkeypatch):
    leg = _irregular(count=80) + [0.4, 0.0, 0.0]
    up = [0.0, 1.0, 0.0]
    legs = [_convex_part(leg @ _turn(2 * np.pi * k / 5, up).T, "leg") for k in range(5)]
    assert _box_fits(monkeypatch, Part("base", children=legs)) == 2  # the first leg, the base
    for k, part in enumerate(legs):
        turn = _turn(2 * np.pi * k / 5, up)
        np.testing.assert_allclose(part.box.size, legs[0].box.size, rtol=1e-9)
        np.testing.assert_allclose(part.box.center, turn @ legs[0].box.center, atol=1e-9)
        assert box_contains(part.box, part.mesh.vertices, tol=1e-9)


def test_copies_written_with_six_decimals_are_still_copies():
    """OBJ files hold about 6 decimals: a mirrored copy written so is found, and the
    mismatch it reports is that rounding."""
    source = np.round(_irregular() + [0.3, 0.2, 0.1], 6)
    copy = np.round(_moved(source, MIRROR_X, [0.1234567, 0.0, 0.0]), 6)
    index = CopyIndex()
    index.add(source, "left")
    matrix, _, value, mismatch = index.find(copy)
    np.testing.assert_array_equal(matrix, MIRROR_X)
    assert value == "left" and 0.0 < mismatch < 2e-6


def _grid_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A 12 x 12 grid of vertices (rows tying in x and y by the dozen) with two
    triangles a cell, and two more vertices that tie along the congruence sweep to
    1e-9 while lying 0.05 apart, each in a triangle of its own."""
    u, v = np.meshgrid(np.linspace(0.0, 0.4, 12), np.linspace(0.0, 0.3, 12), indexing="ij")
    grid = np.column_stack([u.ravel(), v.ravel(), 0.02 * np.sin(7.0 * u.ravel())])
    sweep = np.array(congruence._SWEEP) / np.linalg.norm(congruence._SWEEP)
    across = np.cross(sweep, [0.0, 0.0, 1.0])
    tie = np.array([0.2, 0.15, 0.1])
    points = np.vstack([grid, tie, tie + 0.05 * across / np.linalg.norm(across) + 1e-9 * sweep])
    corners = [(i * 12 + j, (i + 1) * 12 + j) for i in range(11) for j in range(11)]
    cells = [(a, b, a + 1) for a, b in corners] + [(b, b + 1, a + 1) for a, b in corners]
    cells += [(144, 0, 1), (145, 2, 3)]
    return points, np.array(cells)


def test_a_copy_out_of_lexicographic_order_is_matched_along_the_sweep(monkeypatch):
    """Rounding noise reorders a grid's tied rows lexicographically and swaps the two
    near-tied vertices along the sweep: the moved copy is still found, triangle for
    triangle (so its vertices were paired right), without a nearest-neighbour search."""
    points, faces = _grid_mesh()
    rng = np.random.default_rng(4)
    sweep = np.array(congruence._SWEEP) / np.linalg.norm(congruence._SWEEP)
    noisy = points + rng.uniform(-2e-7, 2e-7, size=points.shape)
    noisy[144] = points[144] + 3e-7 * sweep  # the near-tied pair swaps places along it
    noisy[145] = points[145] - 3e-7 * sweep
    shuffle = rng.permutation(len(points))
    copy = (noisy + [1.0, 0.0, 0.0])[shuffle]
    copy_faces = np.argsort(shuffle)[faces]
    index = CopyIndex()
    index.add(points, "grid", faces)

    def no_search(*args, **kwargs):
        raise AssertionError("the nearest-neighbour search ran")

    monkeypatch.setattr(congruence, "cKDTree", no_search)
    matrix, _, value, mismatch = index.find(copy, copy_faces)
    np.testing.assert_array_equal(matrix, np.eye(3))
    assert value == "grid" and 3e-7 < mismatch < 1e-6
    # A vertex moved within the tolerance along each axis but farther than it (and
    # across its radius, which stays, so only the pairing can tell): no copy.
    limit = congruence.COPY_TOLERANCE * 0.4
    centred = copy[0] - copy.mean(axis=0)
    k, i, j = np.argsort(-np.abs(centred))  # the largest component balances the others
    step = np.zeros(3)
    step[i], step[j] = np.sign(centred[i]), -np.sign(centred[j])
    step[k] = -(centred[i] * step[i] + centred[j] * step[j]) / centred[k]
    step *= 0.9 * limit
    assert np.abs(step).max() <= 0.9 * limit < limit < np.linalg.norm(step)
    copy[0] += step
    monkeypatch.undo()
    assert index.find(copy, copy_faces) is None
    assert copy_transform(points, copy) is None  # nor by its vertices alone
