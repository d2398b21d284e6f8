"""Minimum-volume oriented boxes: optimality against brute force, degenerate input,
containment and the canonical frame."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pymeshlab
import pytest
import trimesh
from scipy.optimize import minimize
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from partgraph.geometry import obb
from partgraph.geometry.obb import (
    MIN_THICKNESS,
    MIN_THICKNESS_RATIO,
    box_contains,
    fit_obb,
    pca_obb,
)

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_MESHES = Path(pymeshlab.__file__).parent / "tests" / "sample_meshes"


def brute_force_volume(points: np.ndarray, samples: int = 20000, refine: int = 8) -> float:
    """Smallest box volume over a dense random set of rotations, each of the best
    ``refine`` polished by Nelder-Mead on the rotation vector (independent of the
    search in partgraph.geometry.obb)."""
    hull = points[ConvexHull(points).vertices]

    def volume(matrices: np.ndarray) -> np.ndarray:
        local = np.einsum("hi,bij->bhj", hull, matrices)
        return np.prod(local.max(axis=1) - local.min(axis=1), axis=1)

    rotations = Rotation.random(samples, random_state=0)
    vols = volume(rotations.as_matrix())
    best = float(vols.min())
    for i in np.argsort(vols)[:refine]:
        base = rotations[int(i)]

        def f(v, base=base):
            return float(volume((base * Rotation.from_rotvec(v)).as_matrix()[None])[0])

        res = minimize(
            f,
            np.zeros(3),
            method="Nelder-Mead",
            options={"xatol": 1e-9, "fatol": 1e-14, "maxiter": 4000},
        )
        best = min(best, float(res.fun))
    return best


def trimesh_volume(points: np.ndarray) -> float:
    return float(np.prod(trimesh.bounds.oriented_bounds(points)[1]))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()


def _check_frame(box) -> None:
    r = box.rotation
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)
    size = box.size
    assert size[0] >= size[1] * (1 - 1e-9) and size[1] >= size[2] * (1 - 1e-9) and size[2] > 0
    for k in range(2):  # sign rule: largest-magnitude component positive
        axis = r[:, k]
        assert axis[np.argmax(np.round(np.abs(axis), 12))] > 0
    assert np.all(np.isfinite(box.to_array12()))


# ---------------------------------------------------------------------------
# Optimality


def test_regular_tetrahedron_gets_its_cube():
    tet = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    rng = np.random.default_rng(0)
    for _ in range(3):
        pts = tet @ _random_rotation(rng).T + rng.normal(size=3)
        box = fit_obb(pts)
        assert box.volume / 8.0 == pytest.approx(1.0, abs=1e-6)  # circumscribing cube
        np.testing.assert_allclose(box.size, [2, 2, 2], atol=1e-5)
        assert trimesh_volume(pts) / 8.0 == pytest.approx(2.0, abs=1e-6)  # face-flush
        assert box_contains(box, pts)


def test_rotated_boxes_are_recovered_exactly():
    rng = np.random.default_rng(1)
    for _ in range(5):
        size = rng.uniform(0.1, 2.0, 3)
        rot = _random_rotation(rng)
        center = rng.normal(size=3)
        corners = (np.array(list(itertools.product([-0.5, 0.5], repeat=3))) * size) @ rot.T
        # Extra points inside must not change the box.
        inside = (rng.uniform(-0.5, 0.5, (50, 3)) * size) @ rot.T
        box = fit_obb(np.vstack([corners, inside]) + center)
        np.testing.assert_allclose(box.size, np.sort(size)[::-1], rtol=1e-9)
        np.testing.assert_allclose(box.center, center, atol=1e-9)
        _check_frame(box)


@pytest.mark.parametrize("sections", [6, 7, 16, 40])
def test_cylinders_match_brute_force(sections):
    rng = np.random.default_rng(sections)
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=sections)
    pts = cyl.vertices @ _random_rotation(rng).T
    got = fit_obb(pts).volume
    # Prism optimum: flush with the caps, minimum-area rectangle of the polygon
    # found by a fine angle sweep.
    angles = 2 * np.pi * np.arange(sections) / sections
    poly = 0.3 * np.stack([np.cos(angles), np.sin(angles)], 1)
    sweep = np.linspace(0, np.pi / 2, 20001)
    u = np.stack([np.cos(sweep), np.sin(sweep)], 1)
    v = np.stack([-np.sin(sweep), np.cos(sweep)], 1)
    area = np.ptp(u @ poly.T, axis=1) * np.ptp(v @ poly.T, axis=1)
    assert got <= area.min() * 1.0 * (1 + 1e-6)
    assert got <= brute_force_volume(pts) * (1 + 1e-3)
    assert got <= trimesh_volume(pts) * (1 + 1e-9)


def test_random_hulls_beat_trimesh_and_match_brute_force():
    rng = np.random.default_rng(2)
    for n in (8, 20, 60):
        pts = rng.normal(size=(n, 3)) * rng.uniform(0.3, 2, 3) @ _random_rotation(rng).T
        got = fit_obb(pts).volume
        assert got <= trimesh_volume(pts) * (1 + 1e-9)
        assert got <= brute_force_volume(pts) * (1 + 1e-3)
        assert got <= pca_obb(pts).volume * (1 + 1e-9)


def test_real_mesh_matches_brute_force():
    cow = trimesh.load(SAMPLE_MESHES / "cow.obj", force="mesh", process=False)
    pts = np.asarray(cow.vertices)
    box = fit_obb(pts)
    assert box_contains(box, pts)
    assert box.volume <= trimesh_volume(pts) * (1 + 1e-9)
    assert box.volume <= brute_force_volume(pts, samples=5000, refine=4) * (1 + 1e-3)
    assert box.volume < pca_obb(pts).volume


def test_large_hull_uses_reduction_and_still_contains_everything():
    sphere = trimesh.creation.icosphere(4)  # 2562 hull vertices
    pts = sphere.vertices * [1.0, 0.6, 0.3]
    box = fit_obb(pts)
    assert box_contains(box, pts, tol=1e-9)
    # Optimum of this ellipsoid is its axis-aligned box 2 x 1.2 x 0.6.
    assert box.volume <= 2 * 1.2 * 0.6 * (1 + 1e-3)


# ---------------------------------------------------------------------------
# Degenerate input


def test_flat_part_gets_a_small_finite_thickness():
    rng = np.random.default_rng(3)
    rot = _random_rotation(rng)
    square = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [1, 0.5, 0]], float)
    pts = square @ rot.T + [5, -1, 2]
    box = fit_obb(pts)
    np.testing.assert_allclose(box.size, [2, 1, 2 * MIN_THICKNESS_RATIO], rtol=1e-9)
    assert box_contains(box, pts)
    # The thin axis is the plane normal.
    assert abs(box.rotation[:, 2] @ rot[:, 2]) == pytest.approx(1.0, abs=1e-9)
    _check_frame(box)


def test_collinear_and_single_point_parts():
    line = np.outer(np.linspace(0, 3, 7), [1.0, 2.0, 2.0]) + [1, 1, 1]  # length 9
    box = fit_obb(line)
    np.testing.assert_allclose(box.size, [9, 9e-3, 9e-3], rtol=1e-9)
    assert box.rotation[:, 0] @ np.array([1, 2, 2]) / 3 == pytest.approx(1.0)
    assert box_contains(box, line)
    point = fit_obb(np.array([[0.5, -2.0, 3.0]] * 4))
    np.testing.assert_allclose(point.size, [MIN_THICKNESS] * 3)
    np.testing.assert_allclose(point.center, [0.5, -2.0, 3.0])
    for box in (fit_obb(line), point, fit_obb(line[:2]), fit_obb(line[:3])):
        _check_frame(box)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="at least one vertex"):
        fit_obb(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="NaN"):
        fit_obb(np.array([[0.0, 0, 0], [1, np.nan, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(ValueError, match="shape"):
        fit_obb(np.zeros((4, 2)))


# ---------------------------------------------------------------------------
# Canonical frame and determinism


def test_canonical_frame_is_deterministic():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(40, 3)) * [2, 1, 0.5]
    a, b = fit_obb(pts), fit_obb(pts.copy())
    assert a.to_array12().tobytes() == b.to_array12().tobytes()
    _check_frame(a)
    # Translation moves only the centre.
    moved = fit_obb(pts + [3, -2, 1])
    np.testing.assert_allclose(moved.center, a.center + [3, -2, 1], atol=1e-9)
    np.testing.assert_allclose(moved.size, a.size, rtol=1e-9)
    np.testing.assert_allclose(moved.rotation, a.rotation, atol=1e-7)
    # Point order does not change the box.
    shuffled = fit_obb(pts[rng.permutation(len(pts))])
    assert shuffled.allclose(a, atol=1e-7)


def test_cube_ties_are_ordered_by_world_axes():
    cube = np.array(list(itertools.product([0.0, 1.0], repeat=3)))
    box = fit_obb(cube)
    np.testing.assert_allclose(box.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(box.center, [0.5, 0.5, 0.5])
    pca = pca_obb(cube)
    assert pca.volume == pytest.approx(1.0)
    _check_frame(pca)


# ---------------------------------------------------------------------------
# Every fixture node


def test_every_fixture_node_is_contained_and_not_worse_than_pca():
    folders = sorted((ROOT / "fixtures" / "partnet" / "data_v0").glob("*"))
    if not folders:
        pytest.skip("no committed fixtures")
    from partgraph.io.partnet import read_partnet_shape

    checked = 0
    for folder in folders:
        shape = read_partnet_shape(folder)
        for part in shape.parts():
            vertices = part.subtree_mesh().vertices
            if len(vertices) == 0:
                continue
            box = fit_obb(vertices)
            where = f"shape {shape.name} part {part.id}"
            assert box_contains(box, vertices), where
            assert box.volume <= pca_obb(vertices).volume * (1 + 1e-9), where
            _check_frame(box)
            checked += 1
    assert checked > 100


def test_a_given_hull_gives_the_box_of_the_points_themselves():
    """The box stage hands fit_obb the hull it already has: same box, far from the origin
    too (the hull is of the points before centring)."""
    rng = np.random.default_rng(7)
    points = rng.normal(size=(400, 3)) * [0.4, 0.2, 0.05] @ _random_rotation(rng).T + [
        3.0,
        -2.0,
        5.0,
    ]
    given = fit_obb(points, ConvexHull(points))
    own = fit_obb(points)
    assert box_contains(given, points, tol=1e-9)
    assert np.prod(given.size) == pytest.approx(np.prod(own.size), rel=1e-6)


# ---------------------------------------------------------------------------
# Shortcuts of the search on large hulls give what the plain computation gives


def _ellipsoid_hull(subdivisions: int, seed: int) -> np.ndarray:
    """Centred vertices (h, 3) of a rotated ellipsoid, every one on its hull."""
    rng = np.random.default_rng(seed)
    pts = trimesh.creation.icosphere(subdivisions).vertices * [1.0, 0.6, 0.3]
    pts = pts @ _random_rotation(rng).T
    return pts - pts.mean(axis=0)


def test_pruned_pattern_search_equals_the_plain_one(monkeypatch):
    pts = _ellipsoid_hull(4, seed=5)  # 2562 vertices: pruned above obb._NEAR_HULL_SIZE
    start = _random_rotation(np.random.default_rng(6))
    for level in (3, 6):  # long walks re-choose the candidate vertices many times
        pruned = obb._pattern_search(pts, start, level)
        monkeypatch.setattr(obb, "_NEAR_HULL_SIZE", 10**9)
        plain = obb._pattern_search(pts, start, level)
        monkeypatch.undo()
        assert pruned[1] == pytest.approx(plain[1], rel=1e-12)
        np.testing.assert_allclose(pruned[0], plain[0], atol=1e-9)


def test_rim_and_shadow_bound_give_the_rectangles_of_the_whole_hull():
    pts = _ellipsoid_hull(4, seed=7)
    data = obb._HullData(pts, ConvexHull(pts))
    rng = np.random.default_rng(8)
    for axis in rng.normal(size=(6, 3)):
        axis /= np.linalg.norm(axis)
        rim = obb._rim(data, axis)
        assert rim.sum() < len(pts) / 4  # the outline's vertices only
        on_rim = obb._min_rectangle(data.points[rim], axis)
        whole = obb._min_rectangle(data.points, axis)
        assert on_rim[1] == pytest.approx(whole[1], rel=1e-12)
    small = _ellipsoid_hull(2, seed=9)  # 162 vertices, 320 face directions
    data = obb._HullData(small, ConvexHull(small))
    axes = data.normals[:64]
    rot_b, vol_b = obb._best_rectangles_bounded(data, axes)
    rot_a, vol_a = obb._best_rectangles(data, axes)
    assert np.isinf(vol_b).sum() > 0  # some axes were not solved
    least = obb._distinct_least(vol_a)
    assert obb._distinct_least(vol_b) == least
    np.testing.assert_allclose(vol_b[least], vol_a[least], rtol=1e-12)
