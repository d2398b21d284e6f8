"""Surface samples: exact count, area-uniform density on the de-duplicated surface,
reproducibility and per-node seeding of whole shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from partgraph.geometry.distance import point_surface_distance
from partgraph.geometry.sampling import ZeroAreaError, sample_shape, sample_surface
from partgraph.hierarchy import Part, PartMesh, Shape


def _two_triangles(scale_b: float = np.sqrt(3.0)) -> PartMesh:
    """Triangle A (area 0.5) in z = 0 and triangle B (area 0.5 * scale_b**2) in z = 5."""
    a = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    b = np.array([[0, 0, 5], [1, 0, 5], [0, 1, 5]], float) * [scale_b, scale_b, 1]
    return PartMesh(np.vstack([a, b]), [[0, 1, 2], [3, 4, 5]])


def _double_sided(mesh: PartMesh) -> PartMesh:
    """Each triangle stored twice, opposite winding, separate vertex copies (PartNet)."""
    n = len(mesh.vertices)
    return PartMesh(
        np.vstack([mesh.vertices, mesh.vertices]),
        np.vstack([mesh.faces, mesh.faces[:, ::-1] + n]),
    )


def test_exact_count_and_reproducible_bytes():
    mesh = PartMesh(trimesh.creation.icosphere(2).vertices, trimesh.creation.icosphere(2).faces)
    for count in (0, 1, 999, 1000):
        pts = sample_surface(mesh, count, seed=7)
        assert pts.shape == (count, 3) and pts.dtype == np.float64
    a, b = sample_surface(mesh, 1000, seed=7), sample_surface(mesh, 1000, seed=7)
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(a, sample_surface(mesh, 1000, seed=8))
    # A Generator is accepted and advanced.
    rng = np.random.default_rng(7)
    first, second = sample_surface(mesh, 10, rng), sample_surface(mesh, 10, rng)
    assert np.array_equal(first, sample_surface(mesh, 10, seed=7))
    assert not np.array_equal(first, second)
    # Points lie on the surface.
    assert point_surface_distance(a, mesh).max() < 1e-9


def test_density_follows_area_shares():
    mesh = _two_triangles()  # areas 0.5 and 1.5: shares 1/4 and 3/4
    n = 40000
    pts = sample_surface(mesh, n, seed=0)
    share_b = np.mean(pts[:, 2] > 2.5)
    sigma = np.sqrt(0.75 * 0.25 / n)
    assert abs(share_b - 0.75) < 4 * sigma
    # Uniform inside a triangle: the mean is the centroid, and points stay inside.
    on_a = pts[pts[:, 2] < 2.5]
    assert np.all(on_a[:, 0] >= 0) and np.all(on_a[:, 1] >= 0)
    assert np.all(on_a[:, 0] + on_a[:, 1] <= 1 + 1e-12)
    np.testing.assert_allclose(on_a[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)
    # Uniform along the triangle's height too (not clustered at a vertex).
    hist, _ = np.histogram(on_a[:, 0] + on_a[:, 1], bins=4, range=(0, 1))
    np.testing.assert_allclose(hist / len(on_a), [1 / 16, 3 / 16, 5 / 16, 7 / 16], atol=0.02)


def test_double_sided_triangles_do_not_double_density():
    mesh = _two_triangles(scale_b=1.0)  # equal areas
    # Triangle A double-sided, B single: still half the samples each.
    a_twice = PartMesh(
        np.vstack([mesh.vertices, mesh.vertices[:3]]),
        np.vstack([mesh.faces, [[8, 7, 6]]]),
    )
    pts = sample_surface(a_twice, 20000, seed=1)
    assert abs(np.mean(pts[:, 2] < 2.5) - 0.5) < 4 * np.sqrt(0.25 / 20000)
    # A fully double-sided mesh gives exactly the samples of its single-sided self.
    box = trimesh.creation.box((1, 2, 3))
    single = PartMesh(box.vertices, box.faces)
    assert np.array_equal(
        sample_surface(_double_sided(single), 500, seed=3), sample_surface(single, 500, seed=3)
    )


def test_normals_are_unit_and_perpendicular():
    mesh = _two_triangles()
    pts, normals = sample_surface(mesh, 200, seed=2, with_normals=True)
    assert pts.shape == normals.shape == (200, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0)  # both triangles lie in z planes
    assert np.array_equal(pts, sample_surface(mesh, 200, seed=2))  # same points either way


def test_zero_area_and_bad_count_raise():
    flat = PartMesh(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float), [[0, 1, 2]])
    empty = PartMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    for mesh in (flat, empty):
        with pytest.raises(ZeroAreaError, match="zero area"):
            sample_surface(mesh)
    with pytest.raises(ValueError, match="count"):
        sample_surface(_two_triangles(), -1)


def _shape() -> Shape:
    box = trimesh.creation.box((1, 1, 1))
    leaf_a = Part("a", mesh=PartMesh(box.vertices, box.faces))
    leaf_b = Part("b", mesh=PartMesh(box.vertices + [3, 0, 0], box.faces))
    extra = PartMesh(box.vertices * 0.5 + [0, 4, 0], box.faces)  # geometry no child covers
    middle = Part("mid", children=[leaf_a, leaf_b], mesh=extra)
    leaf_c = Part("c", mesh=_two_triangles())
    return Shape(Part("root", children=[middle, leaf_c]), anno_id="s1")


def test_sample_shape_order_union_and_per_node_seeds():
    shape = _shape()
    pts = sample_shape(shape, count=300, seed=5)
    parts = shape.parts()
    assert pts.shape == (len(parts), 300, 3)
    assert pts.tobytes() == sample_shape(shape, count=300, seed=5).tobytes()
    for part in parts:
        # Each node: drawn from its own subtree's union, with the (seed, id) stream.
        mesh = part.subtree_mesh()
        assert point_surface_distance(pts[part.id], mesh).max() < 1e-9
        expected = sample_surface(mesh, 300, np.random.default_rng([5, part.id]))
        assert np.array_equal(pts[part.id], expected)
    # The internal node covers all of its subtree: both leaves and its own geometry.
    mid = pts[1]
    assert np.any(mid[:, 0] > 2) and np.any(mid[:, 1] > 3) and np.any(np.abs(mid[:, 0]) < 0.6)
    # Changing one leaf leaves the samples of unrelated nodes unchanged.
    shape.parts()[4].mesh = _two_triangles(scale_b=2.0)
    again = sample_shape(shape, count=300, seed=5)
    for i in (1, 2, 3):
        assert np.array_equal(again[i], pts[i])
    assert not np.array_equal(again[4], pts[4])


def test_sample_shape_names_the_part_without_surface():
    shape = _shape()
    shape.parts()[4].mesh = PartMesh(np.zeros((3, 3)), [[0, 1, 2]])
    with pytest.raises(ZeroAreaError, match=r"shape s1, part 4 \(root/c\)"):
        sample_shape(shape)


def test_clean_union_of_cleaned_meshes_equals_cleaning_their_raw_union():
    """The build cleans a parent's subtree mesh from its children's cleaned meshes: the
    same vertices and triangles, in the same order, as cleaning everything at once
    (shared vertices welded, a triangle two children both hold kept once)."""
    from partgraph.geometry.mesh import clean_mesh, clean_union
    from partgraph.hierarchy import PartMesh

    rng = np.random.default_rng(3)
    grid = np.round(rng.random((30, 3)) * 4) / 4  # coarse values: many shared vertices
    raw = []
    for _ in range(4):
        faces = rng.integers(0, 30, size=(25, 3))
        raw.append(PartMesh(grid, np.vstack([faces, faces[:3, ::-1]])))  # doubled sides
    raw.append(PartMesh(grid, raw[0].faces[:5, [1, 2, 0]]))  # triangles another child holds
    union = clean_union([clean_mesh(m) for m in raw])
    whole = clean_mesh(PartMesh.concatenate(raw))
    np.testing.assert_array_equal(union.vertices, whole.vertices)
    np.testing.assert_array_equal(union.faces, whole.faces)
