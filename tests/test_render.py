"""The headless rasteriser and the camera protocol of image abstraction
(partgraph.geometry.render), against a brute-force ray-casting reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from partgraph.export import box_triangles
from partgraph.geometry.render import (
    Camera,
    RenderError,
    project,
    protocol_fov,
    random_cameras,
    rasterize,
    render,
)
from partgraph.hierarchy import Box


def reference_zbuffer(triangles: np.ndarray, camera: Camera, size: int):
    """Per pixel, per triangle: the ray from the eye through the pixel centre is
    intersected with the triangle (Moller-Trumbore, edges included); the nearest hit by
    camera depth wins, ties to the lower index."""
    frame = camera.frame()
    half = math.tan(math.radians(camera.fov) / 2)
    eye = np.asarray(camera.eye, dtype=np.float64)
    depth = np.full((size, size), np.inf)
    face = np.full((size, size), -1)
    for row in range(size):
        for col in range(size):
            u = ((col + 0.5) / size * 2 - 1) * half
            v = (1 - (row + 0.5) / size * 2) * half
            ray = frame.T @ np.array([u, v, 1.0])  # camera depth 1 per unit of t
            for k, (a, b, c) in enumerate(triangles):
                e1, e2 = b - a, c - a
                p = np.cross(ray, e2)
                det = e1 @ p
                if abs(det) < 1e-15:
                    continue
                s = eye - a
                beta = (s @ p) / det
                q = np.cross(s, e1)
                gamma = (ray @ q) / det
                t = (e2 @ q) / det
                if beta >= 0 and gamma >= 0 and beta + gamma <= 1 and t > 0 and t < depth[row, col]:
                    depth[row, col], face[row, col] = t, k
    return depth, face


def test_rasterizer_matches_brute_force_ray_casting():
    rng = np.random.default_rng(3)
    triangles = rng.uniform(-0.8, 0.8, size=(7, 3, 3))
    camera = Camera(eye=(0.3, 0.9, 2.5), target=(0.0, 0.0, 0.0), fov=50.0)
    depth, face = rasterize(triangles, camera, 20)
    want_depth, want_face = reference_zbuffer(triangles, camera, 20)
    assert np.array_equal(face, want_face)
    hit = face >= 0
    assert hit.sum() > 40 and np.allclose(depth[hit], want_depth[hit], rtol=1e-9)
    assert np.isinf(depth[~hit]).all()


def test_depth_test_keeps_the_nearer_triangle_in_any_order():
    camera = Camera(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), fov=40.0)
    near = np.array([[-1.0, -1.0, 0.5], [1.0, -1.0, 0.5], [0.0, 1.0, 0.5]])
    far = near * [2.0, 2.0, 0.0] + [0.0, 0.0, -0.5]  # larger, behind
    for order in ([near, far], [far, near]):
        depth, face = rasterize(np.stack(order), camera, 16)
        near_index = 0 if order[0] is near else 1
        centre = face[8, 8]
        assert centre == near_index and depth[8, 8] == pytest.approx(2.5)
        assert (face == 1 - near_index).any()  # the far one shows around the near one


def test_a_triangle_covers_the_pixel_centres_inside_it():
    size = 8
    camera = Camera(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0), fov=90.0)
    focal = 0.5 * size / math.tan(math.radians(45.0))
    # pixel coordinates (0.1, 0.1), (7.6, 0.1), (0.1, 7.6): the hypotenuse x + y = 7.7
    pixels = np.array([[0.1, 0.1], [7.6, 0.1], [0.1, 7.6]])
    # looking along +z with +y up, the image's right is world -x
    world = np.column_stack(
        [(size / 2 - pixels[:, 0]) / focal, (size / 2 - pixels[:, 1]) / focal, np.ones(3)]
    )
    assert np.allclose(project(world, camera, size)[:, :2], pixels)
    _, face = rasterize(world[None], camera, size)
    rows, cols = np.indices((size, size))
    assert np.array_equal(face == 0, rows + cols <= 6)  # centres (c + .5) + (r + .5) <= 7.7


def test_render_is_grey_on_white_and_deterministic():
    box = Box(np.zeros(3), np.array([1.0, 0.6, 0.4]), np.eye(3))
    camera = random_cameras(np.zeros(3), 0.6, count=1, seed=5)[0]
    image = render(box_triangles(box), camera, 48)
    assert image.shape == (48, 48) and image.dtype == np.uint8
    assert image[0, 0] == 255 and (image < 255).sum() > 100  # background white, box grey
    assert image.min() >= round(0.8 * 0.3 * 255) and image.max() == 255
    assert np.array_equal(image, render(box_triangles(box), camera, 48))
    with pytest.raises(RenderError, match="no triangles"):
        render(np.zeros((0, 3, 3)), camera, 8)


def test_random_cameras_follow_the_protocol():
    centre, radius = np.array([0.2, -0.1, 0.3]), 0.7
    cameras = random_cameras(centre, radius, count=24, seed=11)
    assert len(cameras) == 24
    offsets = np.array([c.eye for c in cameras]) - centre
    distance = np.linalg.norm(offsets, axis=1)
    elevation = np.degrees(np.arcsin(offsets[:, 1] / distance))
    azimuth = np.degrees(np.arctan2(offsets[:, 0], offsets[:, 2])) % 360
    assert ((distance >= 1.2 * radius) & (distance <= 2.0 * radius)).all()
    assert ((elevation >= 25 - 1e-9) & (elevation <= 30 + 1e-9)).all()
    assert len(np.unique(np.round(azimuth, 6))) == 24 and np.ptp(azimuth) > 180
    assert all(np.allclose(c.target, centre) for c in cameras)
    assert cameras == random_cameras(centre, radius, count=24, seed=11)
    assert cameras != random_cameras(centre, radius, count=24, seed=12)
    # the field of view holds the whole bounding sphere even from the nearest distance
    nearest = cameras[int(distance.argmin())]
    assert nearest.fov == pytest.approx(protocol_fov(1.2))
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(2000, 3))
    sphere = centre + radius * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    pixels = project(sphere, nearest, 64)[:, :2]
    assert ((pixels >= 0) & (pixels <= 64)).all()
