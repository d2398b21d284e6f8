"""Exact part distances and the minimal enclosing sphere, against brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from partgraph.geometry.distance import (
    DegenerateMeshError,
    bounding_sphere,
    closest_points,
    faces_near_box,
    pairwise_surface_distances,
    point_surface_distance,
    point_triangle_distance,
    surface_distance,
)
from partgraph.geometry.rotation import quaternion_to_matrix
from partgraph.hierarchy import Box, PartMesh

# ---------------------------------------------------------------------------
# Brute-force references (independent of the code under test)


def _segment_segment(p1, q1, p2, q2):
    """(n,) distance between segments p1q1 and p2q2 (n, 3), clamped parameters
    solved by checking the interior critical point and all boundary cases."""
    best = np.full(len(p1), np.inf)
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d1, r)
    f = np.einsum("ij,ij->i", d2, r)
    denom = a * e - b * b
    ok = denom > 1e-14 * a * e
    s = np.where(ok, (b * f - c * e) / np.where(ok, denom, 1), -1.0)
    t = np.where(ok, (a * f - b * c) / np.where(ok, denom, 1), -1.0)
    inside = ok & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    dist = np.linalg.norm(p1 + s[:, None] * d1 - p2 - t[:, None] * d2, axis=1)
    best = np.where(inside, dist, best)
    # Boundary: an endpoint of one segment against the other segment.
    for point, u, v in ((p1, p2, q2), (q1, p2, q2), (p2, p1, q1), (q2, p1, q1)):
        best = np.minimum(best, _point_segment(point, u, v))
    return best


def _point_segment(p, u, v):
    d = v - u
    t = np.clip(np.einsum("ij,ij->i", p - u, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    return np.linalg.norm(p - u - t[:, None] * d, axis=1)


def _segment_crosses_triangle(p, q, tri):
    """(n,) whether segment pq meets triangle tri (n, 3, 3) (Moller-Trumbore)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    d = q - p
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-15
    inv = 1.0 / np.where(ok, det, 1.0)
    s = p - a
    u = inv * np.einsum("ij,ij->i", s, h)
    qv = np.cross(s, e1)
    v = inv * np.einsum("ij,ij->i", d, qv)
    t = inv * np.einsum("ij,ij->i", e2, qv)
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def _point_triangle_reference(p, tri):
    """(n,) point-triangle distance by projection + edges, written independently."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=1)[:, None]
    h = np.einsum("ij,ij->i", p - a, n)
    proj = p - h[:, None] * n
    # Barycentric coordinates of the projection.
    v0, v1, v2 = b - a, c - a, proj - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    beta = (d11 * d20 - d01 * d21) / den
    gamma = (d00 * d21 - d01 * d20) / den
    inside = (beta >= 0) & (gamma >= 0) & (beta + gamma <= 1)
    edges = np.minimum.reduce(
        [_point_segment(p, a, b), _point_segment(p, b, c), _point_segment(p, c, a)]
    )
    return np.where(inside, np.abs(h), edges)


def brute_force_distance(mesh_a: PartMesh, mesh_b: PartMesh) -> float:
    """Exact triangle-triangle distance over all pairs: 0 if any edge of one crosses
    the other triangle, else the least of 6 vertex-triangle and 9 edge-edge ones."""
    ta = mesh_a.vertices[mesh_a.faces]
    tb = mesh_b.vertices[mesh_b.faces]
    i, j = np.meshgrid(np.arange(len(ta)), np.arange(len(tb)), indexing="ij")
    A, B = ta[i.ravel()], tb[j.ravel()]
    best = np.full(len(A), np.inf)
    for k, m in itertools.combinations(range(3), 2):
        if _segment_crosses_triangle(A[:, k], A[:, m], B).any():
            return 0.0
        if _segment_crosses_triangle(B[:, k], B[:, m], A).any():
            return 0.0
    for k in range(3):
        best = np.minimum(best, _point_triangle_reference(A[:, k], B))
        best = np.minimum(best, _point_triangle_reference(B[:, k], A))
    for (k, m), (r, s) in itertools.product(itertools.combinations(range(3), 2), repeat=2):
        best = np.minimum(best, _segment_segment(A[:, k], A[:, m], B[:, r], B[:, s]))
    return float(best.min())


def brute_force_sphere(points: np.ndarray) -> float:
    """Radius of the smallest sphere through a 1-4 point subset containing all."""
    best = np.inf
    for k in range(1, 5):
        for subset in itertools.combinations(range(len(points)), k):
            p = points[list(subset)]
            a = p[1:] - p[0]
            if k == 1:
                center = p[0]
            else:
                gram = a @ a.T
                if abs(np.linalg.det(gram)) < 1e-12:
                    continue
                center = p[0] + np.linalg.solve(gram, 0.5 * np.einsum("ij,ij->i", a, a)) @ a
            r = np.linalg.norm(p - center, axis=1).max()
            if np.linalg.norm(points - center, axis=1).max() <= r * (1 + 1e-9) + 1e-12:
                best = min(best, r)
    return best


# ---------------------------------------------------------------------------
# Helpers


def _mesh(tm: trimesh.Trimesh) -> PartMesh:
    return PartMesh(tm.vertices, tm.faces)


def _moved(tm: trimesh.Trimesh, translation=(0, 0, 0), rotation=None) -> trimesh.Trimesh:
    out = tm.copy()
    if rotation is not None:
        out.apply_transform(rotation)
    out.apply_translation(translation)
    return out


def _rot(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)


# ---------------------------------------------------------------------------
# Surface distances


def test_separated_meshes_match_brute_force():
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(1, radius=0.3)
    box = trimesh.creation.box((0.4, 0.2, 0.3))
    for _ in range(6):
        rot = trimesh.transformations.random_rotation_matrix(rng.random(3))
        b = _moved(box, rng.uniform(-1, 1, 3) + [0.8, 0, 0], rot)
        ref = brute_force_distance(_mesh(sphere), _mesh(b))
        got = surface_distance(_mesh(sphere), _mesh(b))
        assert got == pytest.approx(ref, abs=1e-10)


def test_crossing_thin_cylinders():
    rod = trimesh.creation.cylinder(radius=0.01, height=2.0, sections=12)
    across = _moved(rod, rotation=_rot([1, 0, 0], np.pi / 2))  # along y, through the origin
    assert surface_distance(_mesh(rod), _mesh(across)) == 0.0
    assert brute_force_distance(_mesh(rod), _mesh(across)) == 0.0
    # Lift the crossing rod clear: the gap is 0.05 between the two polygonal rods.
    for gap in (0.05, 1e-4):
        lifted = _moved(across, (0.02 + gap, 0, 0))
        ref = brute_force_distance(_mesh(rod), _mesh(lifted))
        assert ref == pytest.approx(gap, abs=1e-12)  # 12-gon vertices sit at +-x
        assert surface_distance(_mesh(rod), _mesh(lifted)) == pytest.approx(ref, abs=1e-10)


def test_intersecting_touching_and_nested_parts():
    box = trimesh.creation.box((1, 1, 1))
    overlapping = _moved(box, (0.5, 0.3, 0.1))
    assert surface_distance(_mesh(box), _mesh(overlapping)) == 0.0
    touching = _moved(box, (1.0, 0.2, 0.0))  # shares the plane x = 0.5
    assert surface_distance(_mesh(box), _mesh(touching)) == pytest.approx(0.0, abs=1e-12)
    # A part strictly inside another: surfaces are apart, the distance is positive.
    inner = trimesh.creation.box((0.2, 0.2, 0.2))
    d = surface_distance(_mesh(box), _mesh(inner))
    assert d == pytest.approx(0.4, abs=1e-12)
    assert d == pytest.approx(brute_force_distance(_mesh(box), _mesh(inner)), abs=1e-12)


def test_closest_points_lie_at_the_distance():
    a = trimesh.creation.icosphere(1, radius=0.5)
    b = _moved(trimesh.creation.box((0.3, 0.3, 0.3)), (1.2, 0.1, -0.2))
    d, pa, pb = closest_points(_mesh(a), _mesh(b))
    assert np.linalg.norm(pa - pb) == pytest.approx(d, abs=1e-9)
    assert point_surface_distance(pa[None], _mesh(a))[0] == pytest.approx(0, abs=1e-7)
    assert point_surface_distance(pb[None], _mesh(b))[0] == pytest.approx(0, abs=1e-7)


def test_pairwise_matrix_is_symmetric_and_matches_pairs():
    rng = np.random.default_rng(1)
    base = trimesh.creation.box((0.3, 0.2, 0.1))
    meshes = [_mesh(_moved(base, rng.uniform(-0.6, 0.6, 3))) for _ in range(4)]
    matrix = pairwise_surface_distances(meshes)
    assert matrix.shape == (4, 4)
    assert np.array_equal(matrix, matrix.T)
    assert np.all(np.diag(matrix) == 0)
    for i, j in itertools.combinations(range(4), 2):
        assert matrix[i, j] == pytest.approx(surface_distance(meshes[i], meshes[j]), abs=1e-12)


def test_double_sided_meshes_give_the_same_distance():
    box = trimesh.creation.box((0.5, 0.5, 0.5))
    doubled = PartMesh(
        np.vstack([box.vertices, box.vertices]),
        np.vstack([box.faces, box.faces[:, ::-1] + len(box.vertices)]),
    )
    other = _mesh(_moved(box, (0.9, 0.3, 0)))
    assert surface_distance(doubled, other) == pytest.approx(0.4, abs=1e-12)


def test_empty_meshes_raise_clear_errors():
    box = _mesh(trimesh.creation.box())
    empty = PartMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    degenerate = PartMesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(DegenerateMeshError, match="mesh_b"):
        surface_distance(box, empty)
    with pytest.raises(ValueError, match="mesh_a"):
        surface_distance(degenerate, box)
    with pytest.raises(DegenerateMeshError, match="mesh 1"):
        pairwise_surface_distances([box, empty])


# ---------------------------------------------------------------------------
# Point to surface


def test_point_surface_distance_matches_brute_force():
    rng = np.random.default_rng(2)
    mesh = trimesh.creation.icosphere(1, radius=0.5)
    mesh.apply_translation([10.0, -5.0, 3.0])  # far from the origin: float32 inside
    points = mesh.vertices.mean(axis=0) + rng.normal(size=(200, 3))
    tris = mesh.vertices[mesh.faces]
    ref = np.array(
        [_point_triangle_reference(np.repeat(p[None], len(tris), 0), tris).min() for p in points]
    )
    got = point_surface_distance(points, _mesh(mesh))
    assert got.shape == (200,)
    np.testing.assert_allclose(got, ref, atol=1e-6)
    on_surface = point_surface_distance(mesh.vertices, _mesh(mesh))
    assert np.abs(on_surface).max() < 1e-9


# ---------------------------------------------------------------------------
# Bounding sphere


def test_bounding_sphere_matches_brute_force_on_small_sets():
    rng = np.random.default_rng(3)
    for n in (2, 3, 5, 7):
        for _ in range(8):
            pts = rng.normal(size=(n, 3)) * rng.uniform(0.1, 2, 3)
            center, radius = bounding_sphere(pts)
            assert radius == pytest.approx(brute_force_sphere(pts), rel=1e-9)
            assert np.linalg.norm(pts - center, axis=1).max() <= radius + 1e-12


def test_small_sets_get_the_numpy_path_sphere_to_the_last_bit(monkeypatch):
    """Sets of up to SMALL_SPHERE_POINTS points are searched in plain floats: the same
    sphere, bit for bit, as the numpy search, so a part's radius (every threshold's
    scale) does not depend on which path its vertex count takes."""
    import partgraph.geometry.distance as distance

    rng = np.random.default_rng(8)
    sets = [rng.normal(size=(n, 3)) * 10 ** rng.uniform(-2, 1) for n in range(1, 33)]
    sets += [np.repeat(rng.normal(size=(1, 3)), 5, axis=0)]  # coincident points
    sets += [np.outer(np.linspace(0.0, 1.0, 9), [1.0, 2.0, -0.5])]  # collinear
    sets += [np.array(list(itertools.product([0.0, 0.3], [0.0, 0.7], [0.0, 0.2])))]  # a box
    small = [bounding_sphere(pts, hull_first) for pts in sets for hull_first in (False, True)]
    monkeypatch.setattr(distance, "SMALL_SPHERE_POINTS", 0)
    for (center, radius), (pts, hull_first) in zip(
        small, [(pts, hull_first) for pts in sets for hull_first in (False, True)], strict=True
    ):
        numpy_center, numpy_radius = bounding_sphere(pts, hull_first)
        assert radius == numpy_radius and center.tobytes() == numpy_center.tobytes()


def test_bounding_sphere_known_shapes_and_degenerate_input():
    c, r = bounding_sphere(np.array([[1.0, 2.0, 3.0]]))
    assert r == 0.0 and np.allclose(c, [1, 2, 3])
    c, r = bounding_sphere(np.array([[0.0, 0, 0], [1, 0, 0], [4, 0, 0], [2, 0, 0]]))
    assert r == pytest.approx(2.0) and np.allclose(c, [2, 0, 0])
    tet = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    assert bounding_sphere(tet)[1] == pytest.approx(np.sqrt(3))
    cube = np.array(list(itertools.product([0.0, 2.0], repeat=3)))
    c, r = bounding_sphere(cube)
    assert r == pytest.approx(np.sqrt(3)) and np.allclose(c, [1, 1, 1])
    # Many points: hull vertices only matter; exact sphere of a sampled unit sphere.
    rng = np.random.default_rng(4)
    dirs = rng.normal(size=(5000, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    pts = np.vstack([dirs, 0.5 * dirs])
    c, r = bounding_sphere(pts)
    assert r <= 1.0 + 1e-12 and np.linalg.norm(pts - c, axis=1).max() <= r + 1e-12
    assert bounding_sphere(pts[::-1])[1] == pytest.approx(r, rel=1e-12)
    with pytest.raises(ValueError, match="empty"):
        bounding_sphere(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        bounding_sphere(np.array([[0.0, np.nan, 0.0]]))


@pytest.mark.parametrize("seed", range(10))
def test_box_gap_is_a_lower_bound_and_exact_for_face_separated_boxes(seed):
    from scipy.spatial.distance import cdist

    from partgraph.geometry.distance import box_gap
    from partgraph.hierarchy import Box

    rng = np.random.default_rng(seed)
    boxes, clouds = [], []
    for _ in range(2):
        rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rotation[:, 2] = np.cross(rotation[:, 0], rotation[:, 1])
        size = rng.uniform(0.1, 1.0, size=3)
        center = rng.normal(size=3)
        boxes.append(Box(center, size, rotation))
        local = rng.uniform(-0.5, 0.5, size=(3000, 3)) * size
        clouds.append(local @ rotation.T + center)
    assert box_gap(*boxes) <= cdist(*clouds).min() + 1e-12
    axis_box = Box(np.zeros(3), np.ones(3), np.eye(3))
    moved = Box(np.array([3.0, 0.2, 0.0]), np.ones(3), np.eye(3))
    assert box_gap(axis_box, moved) == pytest.approx(2.0)
    assert box_gap(axis_box, axis_box) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_faces_near_box_keeps_every_triangle_within_the_margin(seed):
    """Soundness against brute force: a triangle that comes within the margin of any
    point of the solid box (dense samples of the box, corners included) is kept."""
    rng = np.random.default_rng(seed)
    quat = rng.normal(size=4)
    rotation = quaternion_to_matrix(quat / np.linalg.norm(quat))
    box = Box(
        center=rng.normal(size=3) * 0.1, size=rng.uniform(0.1, 0.5, size=3), rotation=rotation
    )
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    # The sphere's surface passes near the box, so some triangles are near it and most not.
    direction = rng.normal(size=3)
    mesh.apply_translation(box.center + direction / np.linalg.norm(direction) * 0.6)
    part = PartMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    margin = 0.05
    kept = faces_near_box(part, box, margin)
    grid = np.stack(np.meshgrid(*[np.linspace(-0.5, 0.5, 9)] * 3), -1).reshape(-1, 3)
    inside = box.center + (grid * box.size) @ rotation.T
    triangles = part.vertices[part.faces]
    dropped = np.flatnonzero(~kept)
    # The dropped triangles nearest the box are the ones a wrong test would drop.
    nearest = dropped[np.argsort(np.linalg.norm(triangles[dropped].mean(1) - box.center, axis=1))]
    for index in nearest[:150]:
        tri = np.repeat(triangles[index][None], len(inside), axis=0)
        assert point_triangle_distance(inside, tri).min() > margin
    assert 0 < kept.sum() < len(kept)


def test_segment_triangle_crossing_is_proved_only_for_true_crossings():
    """A True proves the segment passes through the triangle's interior; ends on the
    plane, edges hit, misses and segments on one side are never claimed."""
    from partgraph.geometry.distance import segments_cross_triangles

    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    cases = [  # (start, end, crosses)
        ([0.2, 0.2, -1.0], [0.2, 0.2, 1.0], True),
        ([0.2, 0.2, 1.0], [0.3, 0.1, -1.0], True),
        ([0.2, 0.2, 0.0], [0.2, 0.2, 1.0], False),  # ends on the triangle: touching
        ([0.8, 0.8, -1.0], [0.8, 0.8, 1.0], False),  # passes the plane outside
        ([0.5, 0.0, -1.0], [0.5, 0.0, 1.0], False),  # through an edge
        ([0.2, 0.2, 0.5], [0.2, 0.2, 1.0], False),  # one side only
        ([-1.0, 0.2, 0.0], [2.0, 0.2, 0.0], False),  # in the plane
    ]
    starts, ends = (np.array([c[i] for c in cases]) for i in (0, 1))
    got = segments_cross_triangles(starts, ends, np.repeat(tri[None], len(cases), axis=0))
    assert got.tolist() == [c[2] for c in cases]
    # Random cases: every claim has its crossing point strictly inside the triangle.
    rng = np.random.default_rng(3)
    p, q, tris = (
        rng.normal(size=(4000, 3)),
        rng.normal(size=(4000, 3)),
        rng.normal(size=(4000, 3, 3)),
    )
    claimed = segments_cross_triangles(p, q, tris)
    assert 100 < claimed.sum() < 4000
    for k in np.flatnonzero(claimed):
        a, b, c = tris[k]
        # p + s (q - p) = a + u (b - a) + v (c - a)
        s, u, v = np.linalg.solve(np.stack([p[k] - q[k], b - a, c - a], axis=1), p[k] - a)
        assert 0 < s < 1 and u > 0 and v > 0 and u + v < 1
