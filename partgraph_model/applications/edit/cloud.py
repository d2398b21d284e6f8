"""Structure-preserving editing of a point cloud (StructureNet, section 6.5).

The cloud is abstracted first (:func:`~partgraph_model.applications.abstract.abstract_cloud`:
its code z* = e_O(cloud), the decoded hierarchy of boxes, every point's nearest leaf);
the boxes are edited as a box shape is (:func:`~.optimise.edit_code`, z* being the
abstraction's code); then each moving segment's points are carried by the affine map
that takes its leaf box from before to after (centre, axes and sizes). The segments
that move are those of the edited parts' leaves and of their symmetric partners'
leaves (``move="edited"``, so the rest of the cloud keeps its exact points), or every
segment (``move="all"``). Points keep their order and count.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partgraph.hierarchy import Box
from partgraph.io.atomic import write_bytes_atomic
from partgraph_model.applications.abstract import Abstraction, abstract_cloud, point_colors
from partgraph_model.applications.edit.edits import EditError, PartEdit
from partgraph_model.applications.edit.optimise import EditResult, EditSettings, edit_code
from partgraph_model.applications.edit.report import (
    edit_report,
    edited_leaves,
    symmetric_partners,
    write_edit,
)
from partgraph_model.runs.train_abstraction import AbstractionModel

MOVES = ("edited", "all")


@dataclass
class CloudEdit:
    """An edited cloud: the box edit, the abstraction it started from, the edited points
    (N, 3) in the input's frame and order, and which points moved (N,) bool."""

    edit: EditResult
    abstraction: Abstraction
    points: np.ndarray
    moved: np.ndarray


def box_map(before: np.ndarray, after: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The affine map (A (3, 3), t (3,)), p' = A p + t, taking box ``before`` (10,)
    onto box ``after`` (10,): centre to centre, each axis to the same axis, sizes
    scaled."""
    b, a = Box.from_quat10(before), Box.from_quat10(after)
    ratio = a.size / np.maximum(b.size, 1e-9)
    linear = a.rotation @ np.diag(ratio) @ b.rotation.T
    return linear, a.center - linear @ b.center


def moving_leaves(result: EditResult, move: str) -> list[int]:
    """Leaf ids of the segments that move (module docstring)."""
    if move not in MOVES:
        raise EditError(f"move must be one of {MOVES}, got {move!r}")
    if move == "all":
        return [p.id for p in result.before.leaves()]
    nodes = [t.node for t in result.targets]
    nodes += [p for t in result.targets for p, _ in symmetric_partners(result.before, t.node)]
    return sorted(edited_leaves(result.before, nodes))


def move_points(abstraction: Abstraction, result: EditResult, leaves: list[int]) -> np.ndarray:
    """(N, 3) input-frame points with each listed leaf's segment mapped by its box's
    change; the other points, and those of unchanged boxes, are returned bit for bit."""
    points = abstraction.points.copy()
    for leaf in leaves:
        rows = abstraction.leaf == leaf
        if not rows.any() or np.array_equal(result.before_boxes[leaf], result.after_boxes[leaf]):
            continue  # an unchanged box keeps its points exactly
        linear, shift = box_map(result.before_boxes[leaf], result.after_boxes[leaf])
        moved = abstraction.normalized[rows].astype(np.float64) @ linear.T + shift
        points[rows] = moved / abstraction.scale + abstraction.centre
    return points


def edit_cloud(
    model: AbstractionModel,
    points: np.ndarray,
    edits: list[PartEdit],
    settings: EditSettings | None = None,
    name: str = "cloud",
    normalize: bool = True,
    move: str = "edited",
) -> CloudEdit:
    """Abstract the cloud (N, 3), edit its boxes and move its segments (module docstring);
    the abstraction's point subset is drawn with ``settings.seed``."""
    settings = settings or EditSettings()
    abstraction = abstract_cloud(model, points, name, normalize, settings.seed)
    result = edit_code(model.vae, abstraction.code, abstraction.shape, edits, settings, name)
    leaves = moving_leaves(result, move)
    moved = np.isin(abstraction.leaf, leaves)
    return CloudEdit(result, abstraction, move_points(abstraction, result, leaves), moved)


def write_cloud_edit(
    model: AbstractionModel,
    edited: CloudEdit,
    out: str | os.PathLike,
    mesh_format: str = "obj",
    report: dict | None = None,
) -> list[Path]:
    """The box edit's files (:func:`~.report.write_edit`) plus ``<name>_edited.ply``:
    the edited points in input order, coloured by their leaf's label. The report
    (``report``, else computed) gains the number of points moved."""
    import trimesh

    report = dict(edit_report(model.vae, edited.edit) if report is None else report)
    report["cloud"] = {
        "points": len(edited.points),
        "moved": int(edited.moved.sum()),
        "frame": "input (the boxes are in the dataset frame, see partgraph abstract)",
    }
    written = write_edit(model.vae, edited.edit, out, mesh_format, report)
    cloud = trimesh.PointCloud(edited.points, colors=point_colors(edited.abstraction))
    path = Path(out) / f"{edited.edit.name}_edited.ply"
    written.append(write_bytes_atomic(path, cloud.export(file_type="ply")))
    return written
