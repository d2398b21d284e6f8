"""Headless greyscale renders of triangle meshes: a z-buffer rasteriser in numpy.

No display, OpenGL or compiled code: triangles are projected with a pinhole camera
(:class:`Camera`), every pixel whose centre lies inside a projected triangle (edges
included) is a candidate, and the nearest candidate wins (:func:`rasterize`; depth is
interpolated perspective-correctly, as 1/z; equal depths go to the lower face index,
so the result does not depend on the order of the work). A pixel is shaded flat by its
face's Lambert term under a light fixed to the camera, two-sided (PartNet's triangles
are not consistently wound): grey on a white background (:func:`shade`).

The camera protocol of StructureNet's image abstraction (section 6.4) is
:func:`random_cameras`: azimuths uniform around the up axis (+y, PartNet's), elevation
uniform in 25-30 degrees, distance uniform in 1.2-2.0 x the bounding-sphere radius,
looking at the sphere's centre; all drawn from ``numpy.random.default_rng(seed)``.

Conventions: world coordinates in shape units; images are square, ``size`` pixels a
side, row 0 at the top; pixel (row j, column i) samples the image point (i + 0.5,
j + 0.5). Camera space: x right, y up, z forward (depth along the viewing axis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from partgraph.errors import PartgraphError

NEAR = 1e-6
"""Triangles with a vertex nearer than this to the camera plane (shape units) are dropped
(no clipping: the protocol's cameras stay outside the bounding sphere)."""

CANDIDATES_AT_ONCE = 1 << 22
"""Candidate pixels tested at once (memory bound of :func:`rasterize`)."""

UP = (0.0, 1.0, 0.0)


class RenderError(PartgraphError, ValueError):
    """Nothing can be rendered (no triangles, a degenerate camera); the message says why."""


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at ``eye`` (3,) looking at ``target`` (3,), ``up`` (3,) roughly
    up in the image; ``fov``: the (square) field of view in degrees."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    fov: float
    up: tuple[float, float, float] = UP

    def frame(self) -> np.ndarray:
        """(3, 3) rows: the camera's right, up and forward unit axes in world coordinates."""
        forward = np.subtract(self.target, self.eye, dtype=np.float64)
        right = np.cross(forward, np.asarray(self.up, dtype=np.float64))
        if np.linalg.norm(forward) < 1e-12 or np.linalg.norm(right) < 1e-12:
            raise RenderError(f"degenerate camera: eye {self.eye}, target {self.target}")
        forward /= np.linalg.norm(forward)
        right /= np.linalg.norm(right)
        return np.stack([right, np.cross(right, forward), forward])

    def to_dict(self) -> dict:
        return {"eye": list(self.eye), "target": list(self.target), "fov": self.fov}


def project(points: np.ndarray, camera: Camera, size: int) -> np.ndarray:
    """Points (..., 3) in world coordinates -> (..., 3): pixel x (columns), pixel y (rows,
    down) and camera depth z (shape units)."""
    cam = (np.asarray(points, dtype=np.float64) - np.asarray(camera.eye)) @ camera.frame().T
    focal = 0.5 * size / math.tan(math.radians(camera.fov) / 2)
    z = cam[..., 2]
    safe = np.where(np.abs(z) > NEAR, z, NEAR)
    x = 0.5 * size + focal * cam[..., 0] / safe
    y = 0.5 * size - focal * cam[..., 1] / safe
    return np.stack([x, y, z], axis=-1)


def _edge(ax, ay, bx, by, px, py):
    """Twice the signed area of triangle (a, b, p): > 0 when p is left of a -> b."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _candidates(screen: np.ndarray, faces: np.ndarray, lo: np.ndarray, side: int):
    """Covered pixels of the triangles ``faces`` whose pixel bounding boxes start at
    ``lo`` (F, 2) and fit in ``side`` x ``side``: flat pixel (x, y) pairs, depths and
    face indices of every covered pixel centre."""
    grid = np.arange(side * side)
    px = lo[:, :1] + grid % side  # (F, side^2)
    py = lo[:, 1:] + grid // side
    tri = screen[faces]  # (F, 3, 3)
    x, y, z = (tri[:, :, k, None] for k in range(3))
    cx, cy = px + 0.5, py + 0.5
    area = _edge(x[:, 0], y[:, 0], x[:, 1], y[:, 1], x[:, 2], y[:, 2])
    b0 = _edge(x[:, 1], y[:, 1], x[:, 2], y[:, 2], cx, cy) / area
    b1 = _edge(x[:, 2], y[:, 2], x[:, 0], y[:, 0], cx, cy) / area
    b2 = _edge(x[:, 0], y[:, 0], x[:, 1], y[:, 1], cx, cy) / area
    inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
    depth = 1.0 / (b0 / z[:, 0] + b1 / z[:, 1] + b2 / z[:, 2])
    rows = np.broadcast_to(faces[:, None], px.shape)
    return px[inside], py[inside], depth[inside], rows[inside]


def rasterize(triangles: np.ndarray, camera: Camera, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Z-buffer of triangles (F, 3, 3) (world coordinates) seen by ``camera``: the depth
    (size, size) float64 of the nearest surface at each pixel centre (inf where none)
    and the index (size, size) int64 of its triangle (-1 where none)."""
    triangles = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    screen = project(triangles, camera, size)  # (F, 3, 3)
    x, y = screen[..., 0], screen[..., 1]
    area = _edge(x[:, 0], y[:, 0], x[:, 1], y[:, 1], x[:, 2], y[:, 2])
    lo = np.ceil(np.stack([x.min(1), y.min(1)], 1) - 0.5).clip(0, size)
    hi = np.floor(np.stack([x.max(1), y.max(1)], 1) - 0.5).clip(-1, size - 1)
    extent = (hi - lo + 1).max(axis=1)
    usable = (screen[..., 2] > NEAR).all(1) & (np.abs(area) > 1e-12) & (extent >= 1)
    usable &= np.isfinite(screen).all(axis=(1, 2))
    depth = np.full(size * size, np.inf)
    face = np.full(size * size, -1, dtype=np.int64)
    if not usable.any():
        return depth.reshape(size, size), face.reshape(size, size)
    sides = 2 ** np.ceil(np.log2(np.maximum(extent, 1))).astype(np.int64)
    lo = lo.astype(np.int64)
    for side in np.unique(sides[usable]):
        faces = np.flatnonzero(usable & (sides == side))
        step = max(1, CANDIDATES_AT_ONCE // int(side * side))
        for start in range(0, len(faces), step):
            chunk = faces[start : start + step]
            px, py, d, f = _candidates(screen, chunk, lo[chunk], int(side))
            keep = (px < size) & (py < size)
            pixel = (py * size + px)[keep]
            d, f = d[keep], f[keep]
            # Nearest candidate a pixel (ties: lowest face), then against the buffer.
            order = np.lexsort((f, d, pixel))
            pixel, d, f = pixel[order], d[order], f[order]
            first = np.ones(len(pixel), dtype=bool)
            first[1:] = pixel[1:] != pixel[:-1]
            pixel, d, f = pixel[first], d[first], f[first]
            wins = (d < depth[pixel]) | ((d == depth[pixel]) & (f < face[pixel]))
            depth[pixel[wins]], face[pixel[wins]] = d[wins], f[wins]
    return depth.reshape(size, size), face.reshape(size, size)


def face_normals(triangles: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) of triangles (F, 3, 3) by their winding; zeros for degenerate
    ones."""
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.where(length > 0, length, 1), 0.0)


def shade(
    triangles: np.ndarray,
    face: np.ndarray,
    camera: Camera,
    grey: float = 0.8,
    ambient: float = 0.3,
    light: tuple[float, float, float] = (-0.4, 0.6, -1.0),
) -> np.ndarray:
    """Intensities (size, size) float64 in [0, 1] of a rasterised ``face`` buffer: white
    (1) where no face, else ``grey * (ambient + (1 - ambient) |n . l|)`` with ``n`` the
    face's normal and ``l`` the unit direction towards the light, given in camera
    coordinates (default: from the upper left, behind the camera)."""
    towards = camera.frame().T @ (np.asarray(light) / np.linalg.norm(light))
    lambert = np.abs(face_normals(np.asarray(triangles, dtype=np.float64)) @ towards)
    intensity = grey * (ambient + (1 - ambient) * lambert)
    return np.where(face >= 0, intensity[np.maximum(face, 0)], 1.0)


def render(triangles: np.ndarray, camera: Camera, size: int) -> np.ndarray:
    """A greyscale image (size, size) uint8 of triangles (F, 3, 3) seen by ``camera``."""
    if len(triangles) == 0:
        raise RenderError("nothing to render: no triangles")
    _, face = rasterize(triangles, camera, size)
    return np.round(shade(triangles, face, camera) * 255).astype(np.uint8)


def protocol_fov(nearest: float) -> float:
    """The field of view (degrees) that just holds the bounding sphere at ``nearest`` x
    its radius from the centre: ``2 asin(1 / nearest)``."""
    return math.degrees(2 * math.asin(min(1.0, 1.0 / nearest)))


def random_cameras(
    centre: np.ndarray,
    radius: float,
    count: int = 24,
    seed: int = 0,
    elevation: tuple[float, float] = (25.0, 30.0),
    distance: tuple[float, float] = (1.2, 2.0),
    fov: float | None = None,
) -> list[Camera]:
    """``count`` cameras around the bounding sphere (``centre`` (3,), ``radius``):
    azimuth uniform in [0, 360) degrees about +y (0: on +z), elevation (degrees) and
    distance (x ``radius``) uniform in their ranges, all looking at ``centre``; ``fov``
    default :func:`protocol_fov` of the nearest distance. Drawn from ``seed``."""
    if not radius > 0 or not 0 < distance[0] <= distance[1]:
        raise RenderError(f"bad camera ranges: radius {radius}, distance {distance}")
    rng = np.random.default_rng(seed)
    azimuth = np.radians(rng.uniform(0.0, 360.0, count))
    lift = np.radians(rng.uniform(*elevation, count))
    far = rng.uniform(*distance, count) * radius
    fov = protocol_fov(distance[0]) if fov is None else fov
    offsets = np.stack(
        [np.cos(lift) * np.sin(azimuth), np.sin(lift), np.cos(lift) * np.cos(azimuth)], axis=1
    )
    target = tuple(float(v) for v in centre)
    return [
        Camera(tuple(float(v) for v in centre + d * o), target, float(fov))
        for d, o in zip(far, offsets, strict=True)
    ]
