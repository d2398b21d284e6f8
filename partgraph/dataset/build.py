"""The per-shape work of ``build-dataset``: read -> box -> sample -> relations -> write.

:func:`process_shape` runs the five stages on one :class:`ShapeTask` and returns a
small record (status, reader notes, error, seconds per stage). It is the one
function the in-process loop, the process pool and Dask all run. A bad shape
never raises out of it: its error becomes a ``failed`` record.

Write order is points (npz), then the build record, then the hierarchy (JSON):
every file goes to a temporary name and is renamed, so the JSON on disk means the
shape is complete, and a run killed at any moment leaves no half-written file.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from partgraph.dataset.config import ShapeTask
from partgraph.dataset.records import (
    new_record,
    remove_outputs,
    shape_paths,
    write_record,
)
from partgraph.dataset.summary import file_digest, summarize
from partgraph.geometry.congruence import CopyIndex
from partgraph.geometry.hull import convex_hull, hull_points
from partgraph.geometry.mesh import clean_subtree_meshes
from partgraph.geometry.obb import box_in_frame, fit_obb
from partgraph.geometry.sampling import sample_shape
from partgraph.hierarchy import Part, PartMesh, Shape
from partgraph.io.atomic import write_bytes_atomic
from partgraph.io.partnet import PartNetError, read_partnet_shape
from partgraph.io.structurenet import shape_to_json, write_points_npz
from partgraph.relations.detect import RelationConfig, annotate_relations


class StageError(Exception):
    """A stage failed on a shape; ``stage``, ``node`` and ``reason`` are kept for the report."""

    def __init__(self, stage: str, node: str | None, reason: str, kind: str) -> None:
        self.stage, self.node, self.reason, self.kind = stage, node, reason, kind
        super().__init__(f"{stage}: {reason}")


# ---------------------------------------------------------------------------
# Stages: each takes the shape and fills one kind of field in every part.


def read_stage(task: ShapeTask) -> Shape:
    """The shape folder as a :class:`Shape` whose parts carry their meshes."""
    shape = read_partnet_shape(task.folder)
    shape.anno_id = task.anno_id
    shape.category = task.category
    return shape


def _node_name(part: Part) -> str:
    return f"{part.partnet_id} ({part.full_label})"


def box_stage(shape: Shape) -> dict[int, np.ndarray]:
    """Fit ``part.box``: the minimum-volume box of every vertex in the part's subtree.

    A box depends on the subtree's convex hull only, so a parent is fitted on the
    hull points of its own mesh and its children's hulls (children first), never
    on every vertex below it. A hull that is a moved copy of one already fitted
    (:mod:`partgraph.geometry.congruence`) takes that box's frame, moved. Returns
    the hulls, part id -> (H, 3) hull vertices, for the relation stage (a part's
    bounding sphere and hull measures)."""
    hulls: dict[int, np.ndarray] = {}
    fitted = CopyIndex()
    for part in reversed(shape.parts()):  # preorder reversed: children before parents
        own = [part.mesh.vertices] if part.mesh is not None else []
        pieces = own + [hulls[c.id] for c in part.children]
        if len(pieces) == 1 and not own:
            # A chain link (PartNet's chair_back/back_surface/back_single_surface):
            # its only child's hull and box, as they are.
            hulls[part.id] = pieces[0]
            part.box = part.children[0].box
            continue
        points = np.concatenate(pieces or [np.zeros((0, 3))])
        qhull = convex_hull(points)  # one qhull a node: for the hull points and the box
        hull = hull_points(points, qhull)
        hulls[part.id] = hull
        try:
            copy = fitted.find(hull)
            if copy is None:
                part.box = fit_obb(points, qhull)
                fitted.add(hull, part.box)
            else:
                matrix, _, box, _ = copy
                part.box = box_in_frame(hull, matrix @ box.rotation)
        except ValueError as exc:
            raise StageError("box", _node_name(part), str(exc), type(exc).__name__) from exc
    return hulls


def sample_stage(shape: Shape, count: int, seed: int) -> list[PartMesh]:
    """Set ``part.points`` (count, 3): area-uniform samples of each part's subtree
    surface. Returns the cleaned subtree meshes (by part id) for the relation stage."""
    meshes = clean_subtree_meshes(shape)
    points = np.asarray(sample_shape(shape, count, seed, meshes))
    for part in shape.parts():
        part.points = points[part.id]
    return meshes


def relations_stage(
    shape: Shape, task: ShapeTask, meshes: list[PartMesh], hulls: dict[int, np.ndarray]
) -> None:
    """Set ``part.edges`` on every parent: relations between its children, reusing the
    sample stage's cleaned meshes and the box stage's hulls."""
    config = RelationConfig(adj_ratio=task.adj_ratio, sym_ratio=task.sym_ratio)
    annotate_relations(shape, config, meshes, hulls)


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _mark(record: dict[str, Any], stage: str, since: tuple[float, float]) -> None:
    """Record a stage's wall and CPU seconds, and the process's peak memory so far."""
    wall, cpu = _clock()
    record["timing"][stage] = round(wall - since[0], 6)
    record["cpu"][stage] = round(cpu - since[1], 6)
    record["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def write_stage(shape: Shape, out: str | Path, record: dict[str, Any]) -> None:
    """Write the npz, then the build record (with the shape's summary for the
    dataset-wide files), then the JSON (see the module docstring)."""
    start = _clock()
    json_path, npz_path = shape_paths(out, shape.category, shape.anno_id)
    shape.validate(require_boxes=True)
    write_points_npz(npz_path, np.stack([p.points for p in shape.parts()]))
    data = shape_to_json(shape).encode("utf-8")
    summary = summarize(shape, file_digest(data)).to_record()
    # The record on disk precedes the JSON, so its write time leaves out the JSON itself.
    _mark(record, "write", start)
    # The summary goes to disk only: the records a run collects stay small.
    write_record(out, {**record, "summary": summary})
    write_bytes_atomic(json_path, data)


def _error_fields(stage: str, exc: Exception) -> dict[str, Any]:
    if isinstance(exc, StageError):
        return {"stage": exc.stage, "type": exc.kind, "node": exc.node, "reason": exc.reason}
    if isinstance(exc, PartNetError):
        return {"stage": stage, "type": type(exc).__name__, "node": exc.node, "reason": exc.reason}
    return {"stage": stage, "type": type(exc).__name__, "node": None, "reason": str(exc)}


def process_shape(task: ShapeTask) -> dict[str, Any]:
    """Run every stage on one shape and write it; return its build record.

    The record: ``anno_id``, ``category``, ``fingerprint`` (digest of the build
    settings), ``status`` (``written`` or ``failed``), ``notes`` (what the reader
    tolerated), ``error`` (stage, type, node, reason; None when written), ``timing``
    and ``cpu`` (wall and CPU seconds per stage), ``peak_rss_mb`` (the worker
    process's peak memory so far), ``nodes``. The record on disk of a written shape
    also holds its ``summary`` (:class:`~partgraph.dataset.summary.ShapeSummary`: what
    the dataset-wide files need of it, with the digest of its hierarchy file).
    """
    record = new_record(task)
    shape: Shape | None = None

    def run(stage: str, call: Callable[[], Any]) -> Any:
        start = _clock()
        try:
            return call()
        finally:
            _mark(record, stage, start)

    stage = "read"
    try:
        shape = run("read", lambda: read_stage(task))
        record["notes"] = list(shape.notes)
        record["nodes"] = len(shape.parts())
        stage = "box"
        hulls = run("box", lambda: box_stage(shape))
        stage = "sample"
        meshes = run("sample", lambda: sample_stage(shape, task.points, task.seed))
        stage = "relations"
        run("relations", lambda: relations_stage(shape, task, meshes, hulls))
        stage = "write"
        run("write", lambda: write_stage(shape, task.out, record))
    except ImportError:
        raise  # a broken installation, not a bad shape: stop the run
    except Exception as exc:  # a bad shape must never stop the run
        record["status"] = "failed"
        record["error"] = _error_fields(stage, exc)
        remove_outputs(task)
        write_record(task.out, record)
    return record
