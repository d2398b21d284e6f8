"""The dataset-wide outputs, computed from what is on disk: split lists, the semantics
file, ``stats.json`` and ``report.jsonl``.

:func:`finalize` reads every written hierarchy and every build record of the
selected shapes, so it gives the same result after one run, after a resumed run
or after merging shards, and is safe to repeat. Everything in ``stats.json``
except the ``timing`` section is a function of the files alone.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from partgraph import __version__
from partgraph.dataset.records import STAGES, read_record, shape_paths
from partgraph.dataset.scan import ShapeEntry
from partgraph.dataset.splits import write_splits
from partgraph.dataset.summary import ShapeSummary, read_summary
from partgraph.hierarchy import EDGE_TYPES
from partgraph.io.atomic import write_text_atomic
from partgraph.io.semantics import Semantics, semantics_for, write_semantics
from partgraph.io.structurenet import StructureNetFormatError, semantics_path

STATS_FILE = "stats.json"
REPORT_FILE = "report.jsonl"


def is_other_label(label: str) -> bool:
    """PartNet marks parts annotators could not name as ``other`` (``other_leaf`` ...)."""
    return label.lower().startswith("other")


def clean_reasons(shape: ShapeSummary, vocabulary: Semantics, max_children: int) -> list[str]:
    """Why a shape stays out of the ``_no_other_less_than_10_parts`` subset (empty: clean)."""
    reasons = []
    parts = zip(shape.labels, shape.full_labels, shape.children, strict=True)
    for index, (label, full_label, children) in enumerate(parts):
        where = f"part {index} ({full_label})"
        if children > max_children:
            reasons.append(f"{where} has {children} children, more than {max_children}")
        if is_other_label(label):
            reasons.append(f"{where} is unlabelled")
        elif full_label not in vocabulary:
            reasons.append(f"{where}: label not in the {vocabulary.category} vocabulary")
    return reasons


def _averages(shapes: list[ShapeSummary]) -> dict[str, Any]:
    count = len(shapes)

    def mean(values: list[int]) -> float:
        return round(sum(values) / count, 4) if count else 0.0

    return {
        "shapes": count,
        "avg_parts": mean([s.parts for s in shapes]),
        "avg_leaves": mean([s.leaves for s in shapes]),
        "avg_depth": mean([s.depth for s in shapes]),
        "avg_edges": mean([s.num_edges for s in shapes]),
        "edges_per_type": {t: sum(s.edges[t] for s in shapes) for t in EDGE_TYPES},
    }


def _report_line(entry: ShapeEntry, status: str, **fields: Any) -> dict[str, Any]:
    return {
        "anno_id": entry.anno_id,
        "category": entry.category or None,
        "status": status,
        **fields,
    }


def _failure_reason(error: dict[str, Any]) -> str:
    node = f" node {error['node']}:" if error.get("node") else ""
    return f"{error['stage']}: {error['type']}:{node} {error['reason']}"


@dataclass
class _OnDisk:
    """What the files say about one category's shapes."""

    shapes: dict[str, ShapeSummary] = field(default_factory=dict)
    failures: dict[str, dict[str, Any]] = field(default_factory=dict)  # anno_id -> report line
    failed_by_reason: Counter[str] = field(default_factory=Counter)
    notes: dict[str, list[str]] = field(default_factory=dict)
    records: list[dict[str, Any]] = field(default_factory=list)


def _read_written(
    out: Path, category: str, entry: ShapeEntry, record: dict[str, Any] | None, disk: _OnDisk
) -> None:
    json_path, npz_path = shape_paths(out, category, entry.anno_id)
    try:
        if not npz_path.is_file():
            raise StructureNetFormatError(f"{npz_path.name} is missing")
        disk.shapes[entry.anno_id] = read_summary(json_path, record, entry.anno_id, category)
    except StructureNetFormatError as exc:
        disk.failed_by_reason["unreadable output"] += 1
        disk.failures[entry.anno_id] = _report_line(
            entry, "failed", reasons=[f"output: {exc}"], notes=[]
        )


def _read_category(out: Path, category: str, entries: list[ShapeEntry]) -> _OnDisk:
    """Written shapes (their JSON exists), failures (their record says so) and notes."""
    disk = _OnDisk()
    for entry in entries:
        record = read_record(out, category, entry.anno_id)
        if record is not None:
            disk.records.append(record)
            disk.notes[entry.anno_id] = record.get("notes", [])
        if shape_paths(out, category, entry.anno_id)[0].is_file():
            _read_written(out, category, entry, record, disk)
        elif record is not None and record.get("status") == "failed":
            disk.failed_by_reason[record["error"]["type"]] += 1
            disk.failures[entry.anno_id] = _report_line(
                entry,
                "failed",
                reasons=[_failure_reason(record["error"])],
                notes=record.get("notes", []),
            )
    return disk


def _flag(
    disk: _OnDisk, entries: list[ShapeEntry], vocabulary: Semantics, max_children: int
) -> tuple[set[str], list[dict[str, Any]], Counter[str]]:
    """(clean anno_ids, report lines in entry order, shapes flagged per kind)."""
    clean: set[str] = set()
    report: list[dict[str, Any]] = []
    kinds: Counter[str] = Counter()
    for entry in entries:
        if entry.anno_id in disk.failures:
            report.append(disk.failures[entry.anno_id])
        if entry.anno_id not in disk.shapes:
            continue
        reasons = clean_reasons(disk.shapes[entry.anno_id], vocabulary, max_children)
        notes = disk.notes.get(entry.anno_id, [])
        kinds.update({_flag_kind(reason) for reason in reasons})
        if not reasons:
            clean.add(entry.anno_id)
        if reasons or notes:
            status = "flagged" if reasons else "noted"
            report.append(_report_line(entry, status, reasons=reasons, notes=notes))
    return clean, report, kinds


def _finalize_category(
    out: Path, category: str, entries: list[ShapeEntry], splits: str | None, max_children: int
) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    """(category stats, report lines, build records) of one category; writes its split
    lists and semantics file."""
    disk = _read_category(out, category, entries)
    paths = (path for shape in disk.shapes.values() for path in shape.labelled_paths())
    vocabulary = semantics_for(category, paths)
    write_semantics(semantics_path(out, category), vocabulary)
    clean, report, kinds = _flag(disk, entries, vocabulary, max_children)
    written = list(disk.shapes)
    failed = sum(disk.failed_by_reason.values())
    labels = Counter(label for s in disk.shapes.values() for label in s.full_labels)
    stats = {
        "found": len(entries),
        "written": len(written),
        "clean": len(clean),
        "flagged": len(written) - len(clean),
        "failed": failed,
        "pending": len(entries) - len(written) - failed,
        "failed_by_reason": dict(sorted(disk.failed_by_reason.items())),
        "flagged_by_kind": dict(sorted(kinds.items())),
        "all": _averages(list(disk.shapes.values())),
        "clean_subset": _averages([disk.shapes[a] for a in written if a in clean]),
        "label_histogram": dict(sorted(labels.items())),
        "vocabulary_size": len(vocabulary),
        "splits": write_splits(out, category, written, clean, splits),
    }
    return stats, report, disk.records


def _flag_kind(reason: str) -> str:
    if "children, more than" in reason:
        return "too_many_children"
    if reason.endswith("is unlabelled"):
        return "unlabelled_part"
    return "label_not_in_vocabulary"


def _timing(records: list[dict[str, Any]], wall_s: float | None) -> dict[str, Any]:
    totals = {stage: 0.0 for stage in STAGES}
    for record in records:
        for stage, seconds in record.get("timing", {}).items():
            totals[stage] = totals.get(stage, 0.0) + float(seconds)
    shapes = len(records)
    busy = sum(totals.values())
    return {
        "note": "timing varies between runs; every other field depends on the files only",
        "wall_s_last_run": None if wall_s is None else round(wall_s, 3),
        "shapes_timed": shapes,
        "stage_s_total": {k: round(v, 3) for k, v in totals.items()},
        "stage_s_per_shape": {
            k: round(v / shapes, 5) if shapes else 0.0 for k, v in totals.items()
        },
        "stage_share": {k: round(v / busy, 4) if busy else 0.0 for k, v in totals.items()},
    }


def _sum_counts(per_category: dict[str, dict[str, Any]]) -> dict[str, int]:
    keys = ("found", "written", "clean", "flagged", "failed", "pending")
    return {k: sum(c[k] for c in per_category.values()) for k in keys}


def finalize(
    out: str | Path,
    entries: list[ShapeEntry],
    splits: str | None,
    max_children: int,
    config: dict[str, Any],
    wall_s: float | None = None,
) -> dict[str, Any]:
    """Write split lists, semantics, ``stats.json`` and ``report.jsonl`` for ``entries``
    (every selected shape, whatever shard processed it); return the stats."""
    out = Path(out)
    by_category: dict[str, list[ShapeEntry]] = {}
    report: list[dict[str, Any]] = []
    for entry in entries:
        if entry.error is not None:
            report.append(_report_line(entry, "failed", reasons=[f"scan: {entry.error}"], notes=[]))
        else:
            by_category.setdefault(entry.category, []).append(entry)
    categories: dict[str, dict[str, Any]] = {}
    records: list[dict[str, Any]] = []
    for category, members in sorted(by_category.items()):
        stats, lines, cat_records = _finalize_category(out, category, members, splits, max_children)
        categories[category] = stats
        report.extend(lines)
        records.extend(cat_records)
    total = _sum_counts(categories)
    total["unknown_category"] = sum(1 for e in entries if e.error is not None)
    stats = {
        "partgraph_version": __version__,
        "config": config,
        "total": total,
        "categories": categories,
        "timing": _timing(records, wall_s),
    }
    write_text_atomic(out / STATS_FILE, json.dumps(stats, indent=2) + "\n")
    write_text_atomic(out / REPORT_FILE, "".join(json.dumps(line) + "\n" for line in report))
    return stats
