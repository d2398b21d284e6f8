"""The images of shape abstraction: renders of dataset shapes, their cache, and image
files given to ``partgraph abstract``.

* :func:`shape_triangles` is what a shape looks like: its PartNet mesh when a PartNet
  root holding the shape's folder is given (PartNet meshes are in the dataset frame),
  else its leaf boxes (12 triangles each).
* :func:`shape_renders` renders a shape from ``views`` cameras of the paper's protocol
  (:func:`partgraph.geometry.render.random_cameras` around the triangles' bounding
  sphere, seeded by the run's seed and the shape's name), greyscale (views, S, S) uint8.
* :class:`RenderCache` keeps them beside the run, one ``.npy`` a shape in a folder named
  after a digest of the render settings: other settings never reuse a render, the same
  settings (a resumed run, an evaluation) never render twice. Writes are atomic.
* :func:`read_image` loads a .png/.jpg the way renders look: greyscale, padded to a
  square with white, resized to S x S.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from partgraph.dataset.config import shape_seed
from partgraph.errors import PartgraphError, first_line
from partgraph.export import box_triangles
from partgraph.geometry.distance import bounding_sphere
from partgraph.geometry.render import random_cameras, render
from partgraph.hierarchy import Shape
from partgraph.io.atomic import write_bytes_atomic, write_text_atomic
from partgraph.io.partnet import HIERARCHY_FILE, read_partnet_shape

RENDER_FORMAT = 1
"""Version of the renderer's output; bump it when a change alters rendered pixels."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class ImageError(PartgraphError, ValueError):
    """An image cannot be abstracted or a shape rendered; the message names it and why."""


@dataclass(frozen=True)
class RenderSettings:
    """Everything a render depends on: image side ``size`` (pixels), ``views`` a shape,
    elevation range (degrees), distance range (x bounding-sphere radius), the seed, the
    PartNet root of the meshes ("" = leaf boxes) and the dataset whose boxes they are
    (shapes of two datasets may share a name)."""

    size: int = 128
    views: int = 24
    elevation: tuple[float, float] = (25.0, 30.0)
    distance: tuple[float, float] = (1.2, 2.0)
    seed: int = 0
    meshes: str = ""
    dataset: str = ""

    def digest(self) -> str:
        text = json.dumps({**asdict(self), "format": RENDER_FORMAT}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def partnet_folder(root: str | os.PathLike, name: str) -> Path | None:
    """The PartNet folder of shape ``name`` under ``root`` (``root/data_v0/name`` or
    ``root/name``), or None."""
    for folder in (Path(root) / "data_v0" / name, Path(root) / name):
        if (folder / HIERARCHY_FILE).is_file():
            return folder
    return None


def shape_triangles(shape: Shape, meshes: str | os.PathLike = "") -> tuple[np.ndarray, str]:
    """Triangles (F, 3, 3) of ``shape``'s surface and where they come from: its PartNet
    mesh (``"mesh"``) when ``meshes`` holds its folder, else its leaf boxes (``"boxes"``)."""
    folder = partnet_folder(meshes, shape.name) if meshes else None
    if folder is not None:
        mesh = read_partnet_shape(folder).root.subtree_mesh()
        if len(mesh.faces):
            return mesh.vertices[mesh.faces], "mesh"
    boxes = [leaf.box for leaf in shape.leaves() if leaf.box is not None]
    if not boxes:
        raise ImageError(f"shape {shape.name}: no mesh and no leaf box to render")
    return np.concatenate([box_triangles(b) for b in boxes]), "boxes"


def render_views(triangles: np.ndarray, settings: RenderSettings, name: str) -> np.ndarray:
    """Renders (views, size, size) uint8 of triangles (F, 3, 3) from the protocol's
    cameras, seeded by (settings.seed, name)."""
    centre, radius = bounding_sphere(triangles.reshape(-1, 3))
    cameras = random_cameras(
        centre, max(radius, 1e-9), settings.views, shape_seed(settings.seed, name),
        settings.elevation, settings.distance,
    )  # fmt: skip
    return np.stack([render(triangles, camera, settings.size) for camera in cameras])


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


@dataclass(frozen=True)
class RenderCache:
    """Renders under ``root/<settings digest>/<shape>.npy`` (``settings.json`` beside)."""

    root: Path
    settings: RenderSettings

    @property
    def folder(self) -> Path:
        return self.root / self.settings.digest()

    def renders(self, shape: Shape) -> tuple[np.ndarray, str]:
        """The renders (views, size, size) uint8 of ``shape`` and where they come from:
        ``"cache"``, or rendered now from ``"mesh"`` or ``"boxes"``."""
        path = self.folder / f"{shape.name}.npy"
        want = (self.settings.views, self.settings.size, self.settings.size)
        if path.is_file():
            try:
                cached = np.load(path, allow_pickle=False)
                if cached.shape == want and cached.dtype == np.uint8:
                    return cached, "cache"
            except (OSError, ValueError):
                pass  # unreadable: rendered again and replaced
        triangles, source = shape_triangles(shape, self.settings.meshes)
        images = render_views(triangles, self.settings, shape.name)
        if not (self.folder / "settings.json").is_file():
            text = json.dumps({**asdict(self.settings), "format": RENDER_FORMAT}, indent=2)
            write_text_atomic(self.folder / "settings.json", text + "\n")
        write_bytes_atomic(path, _npy_bytes(images))
        return images, source


def view_batch(renders: list[np.ndarray], views: list[int]) -> Tensor:
    """One chosen view of each shape: (B, S, S) uint8 from renders (V, S, S)."""
    return torch.from_numpy(np.stack([r[v] for r, v in zip(renders, views, strict=True)]))


def read_image(path: str | os.PathLike, size: int) -> np.ndarray:
    """A .png/.jpg as the encoder's input (size, size) uint8: greyscale, padded to a
    square with white (centred), resized (bilinear, antialiased). ImageError naming the
    file and the reason."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageError(f"{path}: no such file")
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise ImageError(
            f"{path}: unsupported image format {path.suffix!r}; use {', '.join(IMAGE_SUFFIXES)}"
        )
    try:
        with Image.open(path) as opened:
            rgba = opened.convert("RGBA")
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        reason = first_line(exc)
        raise ImageError(f"{path}: cannot read the image ({reason})") from None
    side = max(rgba.size)
    if min(rgba.size) < 1:
        raise ImageError(f"{path}: the image is empty ({rgba.size[0]}x{rgba.size[1]})")
    square = Image.new("RGBA", (side, side), (255, 255, 255, 255))
    square.alpha_composite(rgba, ((side - rgba.size[0]) // 2, (side - rgba.size[1]) // 2))
    grey = square.convert("L").resize((size, size), Image.Resampling.BILINEAR)
    return np.array(grey, dtype=np.uint8)  # a writable copy (torch.from_numpy wants one)
