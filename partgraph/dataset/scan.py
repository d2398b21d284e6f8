"""Finding the shapes of a build: folders under PARTNET_ROOT grouped by category.

A shape's category is ``meta.json``'s ``model_cat`` matched case-insensitively
(``chair`` and ``Chair`` are one category, spelled as the bundled semantics spell
it). When ``meta.json`` is absent the root node's name stands in; when neither
can be read the folder is kept as an entry with an ``error`` so it is reported,
never silently dropped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from partgraph.dataset.config import ALL_CATEGORIES, shard_of
from partgraph.io.partnet import HIERARCHY_FILE, PartNetError, find_shape_folders, read_meta
from partgraph.io.semantics import canonical_category


@dataclass(frozen=True)
class ShapeEntry:
    """One shape folder found under the root. ``category`` is canonical ('' if unknown)."""

    folder: Path
    anno_id: str
    category: str
    error: str | None = None


def anno_sort_key(anno_id: str) -> tuple[int, int, str]:
    """Numeric ids in numeric order, then the others by text (PartNet ids are numbers)."""
    return (0, int(anno_id), "") if anno_id.isdigit() else (1, 0, anno_id)


def _root_label(folder: Path) -> str:
    raw = json.loads((folder / HIERARCHY_FILE).read_text(encoding="utf-8"))
    return str(raw[0]["name"])


def _entry(folder: Path) -> ShapeEntry:
    try:
        meta = read_meta(folder)
    except PartNetError as exc:
        meta, meta_error = {}, exc.reason
    else:
        meta_error = None
    anno_id = meta.get("anno_id") or folder.name
    category = meta.get("model_cat", "")
    if not category:
        try:
            category = _root_label(folder)
        except (OSError, ValueError, LookupError, TypeError) as exc:
            why = meta_error or "meta.json has no model_cat"
            return ShapeEntry(folder, anno_id, "", f"category unknown: {why}; root label: {exc}")
    return ShapeEntry(folder, anno_id, canonical_category(category.strip()))


def scan_shapes(root: str | Path) -> list[ShapeEntry]:
    """Every shape folder under ``root`` (see :func:`find_shape_folders`), sorted by
    (category, anno_id)."""
    entries = [_entry(folder) for folder in find_shape_folders(root)]
    # Categories without bundled semantics keep their meta.json spelling; 'bottle' and
    # 'Bottle' must still be one category (one bottle_hier folder): use one spelling.
    spelling: dict[str, str] = {}
    for entry in entries:
        key = entry.category.lower()
        spelling[key] = min(spelling.get(key, entry.category), entry.category)
    entries = [replace(e, category=spelling[e.category.lower()]) for e in entries]
    return sorted(entries, key=lambda e: (e.category, anno_sort_key(e.anno_id)))


def select(entries: list[ShapeEntry], category: str) -> list[ShapeEntry]:
    """Entries of ``category`` (case-insensitive) or of every category for ``"all"``.
    Entries of unknown category are kept for ``"all"`` only."""
    if category.lower() == ALL_CATEGORIES:
        return list(entries)
    return [e for e in entries if e.category.lower() == category.lower()]


def in_shard(entries: list[ShapeEntry], shard: tuple[int, int] | None) -> list[ShapeEntry]:
    """The entries shard ``(K, N)`` owns (all of them when ``shard`` is None)."""
    if shard is None:
        return list(entries)
    k, n = shard
    return [e for e in entries if shard_of(e.anno_id, n) == k]
