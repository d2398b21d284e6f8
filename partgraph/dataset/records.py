"""Where one shape's outputs and build record live, whether it is written, and its record.

The run's own process needs these (to skip written shapes, to record a worker that
timed out, to read records back for the dataset-wide files) but not the pipeline
behind them, so they sit apart from :mod:`partgraph.dataset.build` and the geometry
it imports: the parent of a build's workers starts without scipy or Open3D.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from partgraph.dataset.config import RECORDS_DIR, ShapeTask
from partgraph.io.atomic import write_text_atomic
from partgraph.io.structurenet import geo_dir, hier_dir

STAGES: tuple[str, ...] = ("read", "box", "sample", "relations", "write")
"""The per-shape stages (:mod:`partgraph.dataset.build`), in order: the keys of a
record's ``timing`` and ``cpu``."""


def record_path(out: str | Path, category: str, anno_id: str) -> Path:
    """``<out>/.partgraph-build/<category lower-cased>/<anno_id>.json``."""
    return Path(out) / RECORDS_DIR / category.lower() / f"{anno_id}.json"


def shape_paths(out: str | Path, category: str, anno_id: str) -> tuple[Path, Path]:
    """(hierarchy JSON, points npz) of one shape in the dataset."""
    return hier_dir(out, category) / f"{anno_id}.json", geo_dir(out, category) / f"{anno_id}.npz"


def is_written(out: str | Path, category: str, anno_id: str) -> bool:
    """A shape is written when its JSON exists (it is renamed into place last)."""
    return shape_paths(out, category, anno_id)[0].is_file()


def new_record(task: ShapeTask) -> dict[str, Any]:
    """The record of a shape about to be processed (status ``written`` until a stage
    fails; docs/format.md 3.1)."""
    return {
        "anno_id": task.anno_id,
        "category": task.category,
        "fingerprint": task.fingerprint,
        "status": "written",
        "notes": [],
        "error": None,
        "timing": {},
        "cpu": {},
        "peak_rss_mb": 0.0,
        "nodes": 0,
    }


def write_record(out: str | Path, record: dict[str, Any]) -> Path:
    path = record_path(out, record["category"], record["anno_id"])
    # Advisory (the files say whether a shape is written): no fsync to wait for.
    return write_text_atomic(path, json.dumps(record, sort_keys=True) + "\n", durable=False)


def read_record(out: str | Path, category: str, anno_id: str) -> dict[str, Any] | None:
    """The shape's build record, or None when absent or unreadable (a record is advisory:
    the files themselves say whether a shape is written)."""
    try:
        return json.loads(record_path(out, category, anno_id).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def remove_outputs(task: ShapeTask) -> None:
    """A shape that fails now must not keep files from an earlier successful run."""
    for path in shape_paths(task.out, task.category, task.anno_id):
        path.unlink(missing_ok=True)


def record_failure(task: ShapeTask, kind: str, reason: str) -> dict[str, Any]:
    """Record ``task`` as failed outside
    :func:`~partgraph.dataset.build.process_shape` (its worker timed out or died):
    remove its stale files, write and return the record."""
    record = new_record(task)
    record["status"] = "failed"
    record["error"] = {"stage": "worker", "type": kind, "node": None, "reason": reason}
    remove_outputs(task)
    write_record(task.out, record)
    return record
