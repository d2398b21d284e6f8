"""Running a build: pick the shapes, skip those already written, run
:func:`~partgraph.dataset.build.process_shape` on the rest (in-process, on a process
pool or on a Dask cluster), then write the dataset-wide files from what is on disk.

Output is byte-identical whatever the worker count, order or sharding: every
per-shape file depends on that shape and the options only, and the dataset-wide
files are computed from the files (timing in ``stats.json`` aside).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from partgraph.dataset.config import (
    RECORDS_DIR,
    BuildConfig,
    BuildConfigError,
    ShapeTask,
    shape_seed,
)
from partgraph.dataset.fingerprint import (
    BuildRefusedError,
    build_settings,
    check_merge,
    check_settings,
    record_settings,
    settings_changed,
    settings_digest,
)
from partgraph.dataset.lock import BuildLock
from partgraph.dataset.pool import ShapePool, available_cores, largest_first, start_server
from partgraph.dataset.progress import Progress
from partgraph.dataset.records import is_written, read_record
from partgraph.dataset.scan import ShapeEntry, in_shard, scan_shapes, select
from partgraph.dataset.stats import finalize
from partgraph.errors import PartgraphError
from partgraph.io.atomic import TEMP_PREFIX
from partgraph.io.structurenet import geo_dir, hier_dir


class DaskUnavailableError(PartgraphError, RuntimeError):
    """``--dask-scheduler`` was given but dask.distributed is not installed."""


@dataclass
class BuildSummary:
    """What one run did. ``stats`` is None when the run wrote no dataset-wide files
    (interrupted, or a shard: run ``--merge`` after the last shard)."""

    selected: int
    to_process: int
    skipped: int
    written: int = 0
    failed: int = 0
    interrupted: bool = False
    wall_s: float = 0.0
    stats: dict[str, Any] | None = None
    records: list[dict[str, Any]] = field(default_factory=list, repr=False)


def _select(config: BuildConfig) -> tuple[list[ShapeEntry], list[ShapeEntry]]:
    """(shapes to build, shapes the dataset-wide files cover). The second adds the
    categories an earlier run already wrote into ``out``, so building Chair then Table
    into one folder leaves a ``stats.json`` that covers both."""
    found = scan_shapes(config.partnet_root)
    entries = select(found, config.category)
    if not entries:
        raise BuildConfigError(
            f"no shape of category {config.category!r} under {config.partnet_root}"
        )
    covered = {e.category for e in entries if e.category}
    covered |= {
        c for c in {e.category for e in found if e.category} if hier_dir(config.out, c).is_dir()
    }
    chosen = set(entries)
    return entries, [e for e in found if e.category in covered or e in chosen]


def _tasks(
    config: BuildConfig, entries: list[ShapeEntry], digest: str
) -> tuple[list[ShapeTask], int]:
    tasks, skipped = [], 0
    for entry in in_shard(entries, config.shard):
        if entry.error is not None:
            continue  # no category, so nothing to build; finalize reports it
        if not config.overwrite and is_written(config.out, entry.category, entry.anno_id):
            skipped += 1
            continue
        tasks.append(
            ShapeTask(
                folder=str(entry.folder),
                anno_id=entry.anno_id,
                category=entry.category,
                out=str(config.out),
                points=config.points,
                seed=shape_seed(config.seed, entry.anno_id),
                adj_ratio=config.adj_ratio,
                sym_ratio=config.sym_ratio,
                fingerprint=digest,
            )
        )
    return tasks, skipped


def remove_temp_files(out: Path, categories: set[str]) -> int:
    """Delete temporary files a killed run left behind; return how many. Only safe when
    no other process writes into ``out`` (not while shards run)."""
    folders = [out]
    for category in categories:
        folders += [
            hier_dir(out, category),
            geo_dir(out, category),
            out / RECORDS_DIR / category.lower(),
        ]
    removed = 0
    for folder in folders:
        if folder.is_dir():
            for path in folder.glob(f"{TEMP_PREFIX}*"):
                path.unlink(missing_ok=True)
                removed += 1
    return removed


# ---------------------------------------------------------------------------
# Executors: each yields build records as shapes finish, in any order.


def _in_process(tasks: list[ShapeTask]) -> Iterator[dict[str, Any]]:
    from partgraph.dataset.build import process_shape  # the pipeline, only where it runs

    for task in tasks:
        yield process_shape(task)


def _dask(tasks: list[ShapeTask], address: str) -> Iterator[dict[str, Any]]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise DaskUnavailableError(
            "--dask-scheduler needs dask.distributed, which is not installed:"
            " pip install 'dask[distributed]' (or partgraph[dask])"
        ) from None
    client = Client(address)
    futures = []
    try:
        # pure=False: every task runs even if an identical one ran before.
        from partgraph.dataset.build import process_shape

        futures = client.map(process_shape, tasks, pure=False)
        for future in as_completed(futures):
            yield future.result()
    finally:
        client.cancel(futures)
        client.close()


def _uses_pool(config: BuildConfig, tasks: int | None = None) -> bool:
    """Whether a run with ``config`` (and ``tasks`` shapes to build, when known) runs them on
    worker processes: more than one worker, or a time limit to enforce."""
    if config.dask_scheduler:
        return False
    workers = config.workers or available_cores()
    if tasks is not None:
        workers = min(workers, tasks)
    return workers > 1 or config.shape_timeout is not None


def run_tasks(tasks: list[ShapeTask], config: BuildConfig) -> Iterator[dict[str, Any]]:
    """Build records of ``tasks`` as they finish, on the executor the options choose."""
    if not tasks:
        return iter(())
    if config.dask_scheduler:
        return _dask(tasks, config.dask_scheduler)
    if not _uses_pool(config, len(tasks)):
        return _in_process(tasks)  # one worker, nothing to time out: no process needed
    workers = min(config.workers or available_cores(), len(tasks))
    return ShapePool(workers, config.shape_timeout).run(largest_first(tasks))


# ---------------------------------------------------------------------------
# Entry points


def _stats_config(config: BuildConfig) -> dict[str, Any]:
    return {
        "max_children": config.max_children,
        "points": config.points,
        "seed": config.seed,
        "adj_ratio": config.adj_ratio,
        "sym_ratio": config.sym_ratio,
        "splits": config.splits,
    }


def build_dataset(config: BuildConfig) -> BuildSummary:
    """Build (or resume building) the dataset ``config`` describes.

    A run without ``shard`` ends by writing the split lists, semantics, ``stats.json``
    and ``report.jsonl``; a shard run leaves that to :func:`merge_dataset`. Ctrl-C stops
    the workers at once and returns a summary with ``interrupted`` set; nothing
    half-written is left under a final name, and the same call resumes the job.
    """
    start = time.monotonic()
    if _uses_pool(config):
        start_server()  # its imports run while the shapes are scanned
    entries, covered = _select(config)
    with BuildLock(config.out, config.shard):
        settings = build_settings(config)
        check_settings(config, settings)
        _check_overwrite_covers(config, settings, entries, covered)
        record_settings(config, settings)
        return _build_locked(config, entries, covered, settings_digest(settings), start)


def _check_overwrite_covers(
    config: BuildConfig,
    settings: dict[str, Any],
    entries: list[ShapeEntry],
    covered: list[ShapeEntry],
) -> None:
    """``--overwrite`` with new settings must rebuild every category in the folder, or
    the ones it leaves would keep the old settings under the new fingerprint."""
    if not config.overwrite or not settings_changed(config.out, settings):
        return
    left = sorted({e.category for e in covered} - {e.category for e in entries})
    if left:
        raise BuildRefusedError(
            f"--overwrite with new settings would leave {', '.join(left)} in --out"
            f" {config.out} built with the old ones: add --category all, or choose a new --out"
        )


def _build_locked(
    config: BuildConfig,
    entries: list[ShapeEntry],
    covered: list[ShapeEntry],
    digest: str,
    start: float,
) -> BuildSummary:
    tasks, skipped = _tasks(config, entries, digest)
    summary = BuildSummary(selected=len(entries), to_process=len(tasks), skipped=skipped)
    if config.shard is None:
        remove_temp_files(config.out, {e.category for e in entries if e.category})
    progress = Progress(len(tasks), quiet=config.quiet)
    try:
        for record in run_tasks(tasks, config):
            summary.records.append(record)
            summary.written += record["status"] == "written"
            summary.failed += record["status"] == "failed"
            progress.update(record)
    except KeyboardInterrupt:
        summary.interrupted = True
    finally:
        progress.close()
    summary.wall_s = time.monotonic() - start
    if not summary.interrupted and config.shard is None:
        summary.stats = finalize(
            config.out,
            covered,
            config.splits,
            config.max_children,
            _stats_config(config),
            wall_s=summary.wall_s,
        )
    return summary


def merge_dataset(config: BuildConfig) -> dict[str, Any]:
    """Write the dataset-wide files from what every shard left on disk (no shape is
    built). Use the options the shards used; safe to repeat."""
    entries, covered = _select(config)
    with BuildLock(config.out):
        records = (read_record(config.out, e.category, e.anno_id) for e in covered if e.category)
        check_merge(config.out, build_settings(config), (r for r in records if r))
        remove_temp_files(config.out, {e.category for e in covered if e.category})
        return finalize(
            config.out, covered, config.splits, config.max_children, _stats_config(config)
        )
