"""The part clouds of a StructureNet-format dataset, as the point-cloud model reads and
writes them.

A shape's clouds are ``<root>/<cat>_geo/<id>.npz`` (key ``parts``, (N, P, 3) float32, row
= node id) beside its hierarchy file ``<root>/<cat>_hier/<id>.json``.
:func:`read_part_clouds` is the one reader (every check the model and the part
pre-training rely on); :func:`attach_part_clouds` gives shapes their clouds
(``Part.points``) for encoding, and :func:`write_cloud_shape_json` writes a decoded shape
with each node's cloud as ``geo``, as StructureNet's point-cloud outputs store it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import Shape
from partgraph.io.atomic import write_text_atomic
from partgraph.io.structurenet import (
    StructureNetFormatError,
    read_points_npz,
    shape_to_json,
)


class PointCloudDataError(PartgraphError, ValueError):
    """A dataset's part clouds cannot be used; names the shape, the part and the reason."""


def cloud_file(json_path: str | os.PathLike) -> Path:
    """The npz of a dataset hierarchy file: ``<cat>_hier/<id>.json`` ->
    ``<cat>_geo/<id>.npz``. PointCloudDataError when the file is not in a ``_hier``
    folder."""
    json_path = Path(json_path)
    folder = json_path.parent
    if not folder.name.endswith("_hier"):
        raise PointCloudDataError(
            f"shape {json_path.stem}: a point-cloud model needs the part clouds, which lie"
            f" beside a dataset's <cat>_hier folder; {json_path} is not in one"
        )
    return folder.parent / f"{folder.name.removesuffix('_hier')}_geo" / f"{json_path.stem}.npz"


def read_part_clouds(
    npz_path: str | os.PathLike, shape: Shape, num_points: int | None = None
) -> np.ndarray:
    """(N, P, 3) float32 clouds of ``shape``'s N nodes (row = node id) from its npz.

    PointCloudDataError naming the shape (and the part) when the file is missing or
    unreadable, its rows do not match the hierarchy, the clouds do not have
    ``num_points`` points (when given), or a cloud has non-finite points.
    """
    npz_path = Path(npz_path)
    if not npz_path.is_file():
        raise PointCloudDataError(
            f"shape {shape.name}: a point-cloud model needs the part clouds; no {npz_path}"
        )
    try:
        points = read_points_npz(npz_path)
    except StructureNetFormatError as exc:
        raise PointCloudDataError(str(exc)) from None
    nodes = shape.parts()
    if points.ndim != 3 or points.shape[2] != 3:
        raise PointCloudDataError(
            f"shape {shape.name}: npz parts must be (N, P, 3), got {points.shape}"
        )
    if len(points) != len(nodes):
        raise PointCloudDataError(
            f"shape {shape.name}: npz has {len(points)} rows for {len(nodes)} nodes"
        )
    if num_points is not None and points.shape[1] != num_points:
        raise PointCloudDataError(
            f"shape {shape.name}: clouds have {points.shape[1]} points, expected {num_points}"
            " (the part autoencoder's)"
        )
    bad = np.flatnonzero(~np.isfinite(points).all(axis=(1, 2)))
    if len(bad):
        node = nodes[int(bad[0])]
        raise PointCloudDataError(
            f"shape {shape.name}, part {node.id} ({node.full_label}): non-finite points"
        )
    return np.ascontiguousarray(points, dtype=np.float32)


def attach_part_clouds(
    shapes: Sequence[Shape], json_paths: Sequence[str | os.PathLike], num_points: int
) -> list[Shape]:
    """``shapes`` (read from ``json_paths``, dataset hierarchy files) with every node's
    cloud set as ``Part.points`` (P, 3) float32, in place; returned as a list."""
    for shape, json_path in zip(shapes, json_paths, strict=True):
        clouds = read_part_clouds(cloud_file(json_path), shape, num_points)
        for part in shape.parts():
            part.points = clouds[part.id]
    return list(shapes)


def cloud_shape_json(shape: Shape) -> str:
    """StructureNet JSON of a decoded shape with each node's cloud as ``geo`` (P x [x, y,
    z], 6 decimals); keys otherwise as the dataset's."""
    tree = json.loads(shape_to_json(shape))
    parts = shape.parts()

    def add(node: dict) -> None:
        pts = parts[node["id"]].points
        if pts is not None:
            node["geo"] = np.asarray(pts, dtype=np.float64).round(6).tolist()
        for child in node.get("children", []):
            add(child)

    add(tree)
    return json.dumps(tree, allow_nan=False) + "\n"


def write_cloud_shape_json(path: str | os.PathLike, shape: Shape) -> Path:
    """Write :func:`cloud_shape_json` of ``shape`` at ``path`` (atomically)."""
    return write_text_atomic(path, cloud_shape_json(shape))
