"""``build-dataset``: PartNet shape folders -> a StructureNet-format dataset.

Per shape (:mod:`partgraph.dataset.build`): read, box every node, sample every
node, detect sibling relations, write. Per run (:mod:`partgraph.dataset.runner`):
pick shapes by category, skip written ones, run on a process pool or Dask, then
(:mod:`partgraph.dataset.stats`, :mod:`partgraph.dataset.splits`) write split
lists, semantics, ``stats.json`` and ``report.jsonl`` from what is on disk.
"""

from typing import Any

from partgraph.dataset.config import BuildConfig, BuildConfigError, ShapeTask, parse_shard
from partgraph.dataset.records import STAGES
from partgraph.dataset.runner import (
    BuildSummary,
    DaskUnavailableError,
    build_dataset,
    merge_dataset,
)


def __getattr__(name: str) -> Any:
    # process_shape pulls in the whole pipeline (scipy, the geometry): imported on first
    # use, so the process that only runs a build's workers starts without it.
    if name == "process_shape":
        from partgraph.dataset.build import process_shape

        return process_shape
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "STAGES",
    "BuildConfig",
    "BuildConfigError",
    "BuildSummary",
    "DaskUnavailableError",
    "ShapeTask",
    "build_dataset",
    "merge_dataset",
    "parse_shard",
    "process_shape",
]
