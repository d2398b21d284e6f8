"""``partgraph abstract``: one point cloud, mesh or image in, a part hierarchy of boxes out.

The input is read (:func:`read_cloud`: .ply, .xyz/.txt/.pts, .npy, or a mesh sampled on
its surface), checked, and normalised as the dataset is (:func:`normalize_cloud`:
mean point to the origin, farthest point at radius 1; ``normalize=False`` skips it for
clouds already in the dataset frame). The trained point encoder maps a subset of
``config.points`` of its points to a code, the frozen VAE decodes it.

Each input point is then given a leaf: the decoded leaf whose box *surface* is nearest
(:func:`~partgraph_model.applications.abstraction_clouds.nearest_leaf`; inside a box the
distance to its nearest face counts, so a point on a small box lying inside a big one
goes to the small one). Written into the output folder (all atomically):

* ``<name>.json``: the decoded hierarchy in StructureNet format, ``<name>.obj`` its boxes;
* ``<name>_segmentation.ply``: the input points (input frame, input order) coloured by
  their leaf's label; ``<name>_labels.txt``: one line a point, the node id of its leaf in
  ``<name>.json``, then that leaf's label path;
* ``<name>_frame.json``: the normalisation, ``dataset = (input - centre) * scale``: the
  hierarchy is in the dataset frame;
* ``<name>.png``: the (normalised) input points coloured by leaf beside the boxes.

An image (.png/.jpg, for a run trained with ``--input image``) is read as the training
renders look (:func:`~partgraph_model.applications.abstraction_images.read_image`:
greyscale, padded square with white, resized to the run's image size), encoded and
decoded; written are ``<name>.json``, ``<name>.obj`` and ``<name>.png`` (the image as
the encoder saw it beside the boxes). An image has no points, so no segmentation.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from partgraph.errors import first_line
from partgraph.export import render_preview
from partgraph.geometry.sampling import ZeroAreaError, sample_surface
from partgraph.hierarchy import PartMesh, Shape
from partgraph.io.atomic import write_bytes_atomic, write_text_atomic
from partgraph.io.semantics import hashed_color, label_colors
from partgraph_model.applications.abstraction_clouds import (
    CloudError,
    nearest_leaf,
    normalize_cloud,
    subset_indices,
)
from partgraph_model.applications.abstraction_images import IMAGE_SUFFIXES, ImageError, read_image
from partgraph_model.applications.sample import write_shapes
from partgraph_model.parts.registry import geometry_of
from partgraph_model.runs.train_abstraction import AbstractionModel

MIN_POINTS = 16
"""Fewest input points accepted: below this no part structure can be told apart."""

MESH_INPUT_SUFFIXES = (".obj", ".off", ".stl", ".glb", ".gltf")
TEXT_SUFFIXES = (".xyz", ".txt", ".pts")
CLOUD_SUFFIXES = (".ply", ".npy", *TEXT_SUFFIXES)
MESH_SAMPLES = 10_000
"""Points sampled on a mesh input's surface."""


# ---------------------------------------------------------------------------
# Reading


def check_cloud(points: np.ndarray, source: str) -> np.ndarray:
    """``points`` as (N, 3) float64, or CloudError naming ``source`` and the reason (wrong
    shape, non-finite values, fewer than :data:`MIN_POINTS` points)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudError(f"{source}: expected an (N, 3) array of points, got shape {points.shape}")
    if not np.issubdtype(points.dtype, np.number):
        raise CloudError(f"{source}: points must be numbers, got dtype {points.dtype}")
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1))
    if len(bad):
        raise CloudError(f"{source}: {len(bad)} points are NaN or infinite (first: row {bad[0]})")
    if len(points) < MIN_POINTS:
        raise CloudError(f"{source}: {len(points)} points, at least {MIN_POINTS} are needed")
    return points.astype(np.float64)


def _read_text(path: Path) -> np.ndarray:
    """Whitespace- or comma-separated rows, the first three columns x y z (more columns,
    e.g. normals, are ignored); a first line holding only a point count is skipped."""
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        if number == 1 and len(fields) == 1 and fields[0].isdigit():
            continue
        if len(fields) < 3:
            raise CloudError(f"{path}: line {number} has {len(fields)} values, expected x y z")
        try:
            rows.append([float(v) for v in fields[:3]])
        except ValueError:
            raise CloudError(
                f"{path}: line {number} is not numbers: {line.strip()[:60]!r}"
            ) from None
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def _read_trimesh(path: Path, samples: int, seed: int) -> np.ndarray:
    import trimesh

    loaded = trimesh.load(str(path), process=False)
    if isinstance(loaded, trimesh.Scene):
        loaded = (
            loaded.to_geometry()
            if hasattr(loaded, "to_geometry")
            else loaded.dump(concatenate=True)
        )
    if isinstance(loaded, trimesh.Trimesh) and len(loaded.faces):
        # The sampler the dataset's part clouds come from.
        mesh = PartMesh(np.asarray(loaded.vertices), np.asarray(loaded.faces))
        try:
            return sample_surface(mesh, samples, seed)
        except ZeroAreaError:
            raise CloudError(f"{path}: the mesh has no surface area to sample") from None
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise CloudError(f"{path}: holds no points or mesh ({type(loaded).__name__})")
    return np.asarray(vertices)


def read_cloud(
    path: str | os.PathLike, mesh_samples: int = MESH_SAMPLES, seed: int = 0
) -> np.ndarray:
    """The points (N, 3) float64 of a cloud file, or ``mesh_samples`` points on a mesh
    file's surface (drawn with ``seed``). CloudError naming the file and the reason."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise CloudError(f"{path}: no such file")
    if suffix not in CLOUD_SUFFIXES + MESH_INPUT_SUFFIXES:
        raise CloudError(
            f"{path}: unknown input format {suffix!r}; use a cloud ({', '.join(CLOUD_SUFFIXES)})"
            f" or a mesh ({', '.join(MESH_INPUT_SUFFIXES)})"
        )
    try:
        if suffix == ".npy":
            points = np.load(path, allow_pickle=False)
        elif suffix in TEXT_SUFFIXES:
            points = _read_text(path)
        else:
            points = _read_trimesh(path, mesh_samples, seed)
    except CloudError:
        raise
    except Exception as exc:  # numpy and trimesh raise many types for unreadable files
        reason = first_line(exc)
        raise CloudError(f"{path}: cannot read the file ({reason})") from None
    return check_cloud(points, str(path))


# ---------------------------------------------------------------------------
# Abstracting


@dataclass
class Abstraction:
    """A decoded hierarchy (dataset frame) and the input's segmentation by its leaves.

    ``points`` (N, 3) the input as given; ``normalized`` (N, 3) in the dataset frame
    (``(points - centre) * scale``); ``leaf`` (N,) node id of each point's leaf;
    ``code`` (Z,) the latent code the hierarchy was decoded from."""

    shape: Shape
    points: np.ndarray
    normalized: np.ndarray
    leaf: np.ndarray
    centre: np.ndarray
    scale: float
    code: torch.Tensor | None = None


def abstract_cloud(
    model: AbstractionModel,
    points: np.ndarray,
    name: str = "abstraction",
    normalize: bool = True,
    seed: int = 0,
) -> Abstraction:
    """Abstract one cloud (N, 3): normalise (unless ``normalize`` is False), encode
    ``model.config.points`` of its points (a subset drawn with ``seed``, with replacement
    when N is smaller), decode, and segment every input point by nearest leaf box."""
    points = check_cloud(points, name)
    if normalize:
        normalized, centre, scale = normalize_cloud(points)
    else:
        normalized, centre, scale = points.astype(np.float32), np.zeros(3), 1.0
    cloud = torch.from_numpy(np.ascontiguousarray(normalized, dtype=np.float32))
    subset = subset_indices(len(cloud), model.config.points, torch.Generator().manual_seed(seed))
    code = model.encode(cloud[subset][None])
    shape = model.vae.decode(code, [name])[0]
    leaf = nearest_leaf(cloud, shape)
    return Abstraction(shape, points, normalized, leaf, centre, scale, code[0].cpu())


def segmented_input(result: Abstraction) -> Shape:
    """The decoded hierarchy without boxes, each leaf carrying the normalised input
    points assigned to it (for drawing the segmentation)."""
    shape = copy.deepcopy(result.shape)
    for part in shape.parts():
        part.box = None
        if part.is_leaf:
            mine = result.normalized[result.leaf == part.id]
            part.points = mine if len(mine) else None
    return shape


def point_colors(result: Abstraction) -> np.ndarray:
    """RGBA (N, 4) uint8 of each input point: its leaf's label colour."""
    colors = label_colors(result.shape.category)
    parts = result.shape.parts()
    table = {p.id: (*(colors.get(p.full_label) or hashed_color(p.full_label)), 255) for p in parts}
    return np.array([table[int(i)] for i in result.leaf], dtype=np.uint8).reshape(-1, 4)


def write_abstraction(
    model: AbstractionModel, result: Abstraction, out: str | os.PathLike
) -> list[Path]:
    """Write the files of the module docstring into ``out``; returns their paths."""
    import trimesh

    out = Path(out)
    name = result.shape.name
    written = write_shapes(geometry_of(model.vae), [result.shape], out, preview=False)
    cloud = trimesh.PointCloud(result.points, colors=point_colors(result))
    written.append(
        write_bytes_atomic(out / f"{name}_segmentation.ply", cloud.export(file_type="ply"))
    )
    parts = result.shape.parts()
    lines = [f"{int(i)} {parts[int(i)].full_label}" for i in result.leaf]
    written.append(write_text_atomic(out / f"{name}_labels.txt", "\n".join(lines) + "\n"))
    frame = {
        "centre": [float(v) for v in result.centre],
        "scale": float(result.scale),
        "normalised": "dataset = (input - centre) * scale",
        "points": len(result.points),
        "segmentation": "each point's leaf: the decoded leaf box whose surface is nearest",
    }
    text = json.dumps(frame, indent=2, sort_keys=True) + "\n"
    written.append(write_text_atomic(out / f"{name}_frame.json", text))
    written.append(
        render_preview(
            [segmented_input(result), result.shape],
            out / f"{name}.png",
            titles=["input points (by leaf)", "abstraction"],
            views=("iso",),
            columns=2,
        )
    )
    return written


@dataclass
class ImageAbstraction:
    """A decoded hierarchy (dataset frame) and the image (S, S) uint8 it was decoded from,
    as the encoder saw it."""

    shape: Shape
    image: np.ndarray


def abstract_image(model: AbstractionModel, image: np.ndarray, name: str) -> ImageAbstraction:
    """Abstract one greyscale image (S, S) uint8 of the run's image size."""
    size = model.config.image_size
    if image.shape != (size, size) or image.dtype != np.uint8:
        raise ImageError(f"{name}: expected a ({size}, {size}) uint8 image, got {image.shape}")
    shape = model.abstract(torch.from_numpy(np.ascontiguousarray(image))[None], [name])[0]
    return ImageAbstraction(shape, image)


def write_image_abstraction(
    model: AbstractionModel, result: ImageAbstraction, out: str | os.PathLike
) -> list[Path]:
    """Write the hierarchy JSON, its boxes and the PNG (input beside boxes) into ``out``."""
    out = Path(out)
    name = result.shape.name
    written = write_shapes(geometry_of(model.vae), [result.shape], out, preview=False)
    png = render_preview(
        [result.shape], out / f"{name}.png", titles=["abstraction"], views=("iso",),
        columns=2, images=[("input image (as encoded)", result.image)],
    )  # fmt: skip
    return [*written, png]


def check_input_kind(model: AbstractionModel, path: Path) -> None:
    """The run must read what the file holds (images, or clouds and meshes)."""
    is_image = path.suffix.lower() in IMAGE_SUFFIXES
    if model.config.input == "image" and not is_image:
        raise ImageError(
            f"{path}: this abstraction run reads images ({', '.join(IMAGE_SUFFIXES)}),"
            f" not {path.suffix or 'suffix-less'} files"
        )
    if model.config.input != "image" and is_image:
        raise CloudError(
            f"{path}: this abstraction run reads point clouds; abstract images with a run"
            " trained with --input image"
        )


def abstract_file(
    model: AbstractionModel,
    path: str | os.PathLike,
    out: str | os.PathLike,
    normalize: bool = True,
    seed: int = 0,
) -> tuple[Abstraction | ImageAbstraction, list[Path]]:
    """Read, abstract and write one input file (named after the file's stem): a cloud or
    mesh for a point run, an image for an image run."""
    path = Path(path)
    check_input_kind(model, path)
    if model.config.input == "image":
        image = read_image(path, model.config.image_size)
        result = abstract_image(model, image, path.stem)
        return result, write_image_abstraction(model, result, out)
    points = read_cloud(path, seed=seed)
    result = abstract_cloud(model, points, path.stem, normalize, seed)
    return result, write_abstraction(model, result, out)
