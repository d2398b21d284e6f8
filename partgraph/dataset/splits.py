"""Train / val / test split lists of a built category.

With official split files (PartNet's ``<Cat>.{train,val,test}.json``, lists of
``{"model_id", "anno_id"}``) a shape goes where PartNet put it. Shapes the
official files do not list (new annotations, procedural fixtures) and every shape
when no official files are given get a deterministic 7:1:2 split from a hash of
their ``anno_id``; the number of such shapes is reported in ``stats.json``.
Lists hold written shapes only, in anno_id order; the ``_no_other_less_than_10_parts``
lists hold the clean ones among them.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

from partgraph.dataset.config import BUNDLED_SPLITS
from partgraph.dataset.scan import anno_sort_key
from partgraph.errors import PartgraphError
from partgraph.io.structurenet import SPLITS, split_list_path, write_split_list

SPLIT_WEIGHTS: tuple[int, ...] = (7, 1, 2)
"""Hashed split: of every 10 hash buckets, 7 train, 1 val, 2 test."""


class SplitFileError(PartgraphError, ValueError):
    """An official split file is malformed; the message names the file."""


def hashed_split(anno_id: str) -> str:
    """``train``, ``val`` or ``test`` from SHA-256 of the anno_id (7:1:2)."""
    bucket = int.from_bytes(hashlib.sha256(anno_id.encode("utf-8")).digest()[:8], "little")
    bucket %= sum(SPLIT_WEIGHTS)
    for split, weight in zip(SPLITS, SPLIT_WEIGHTS, strict=True):
        if bucket < weight:
            return split
        bucket -= weight
    raise AssertionError("unreachable: bucket below the sum of the weights")


def _split_files(source: str, category: str) -> dict[str, Any]:
    """split -> readable file (a Path or a package resource) for ``category``, matched
    case-insensitively; empty when the source has none for it."""
    folder = (
        resources.files("partgraph") / "data" / "train_val_test_split"
        if source == BUNDLED_SPLITS
        else Path(source)
    )
    by_name = {entry.name.lower(): entry for entry in folder.iterdir()}
    found = {}
    for split in SPLITS:
        entry = by_name.get(f"{category.lower()}.{split}.json")
        if entry is not None:
            found[split] = entry
    return found


def load_official_splits(source: str | None, category: str) -> dict[str, str] | None:
    """anno_id -> split from the official files, or None when ``source`` is None or has
    no file for ``category``. An id listed twice keeps its first split (train, val, test)."""
    if source is None:
        return None
    files = _split_files(source, category)
    if not files:
        return None
    assignment: dict[str, str] = {}
    for split in SPLITS:
        if split not in files:
            continue
        try:
            rows = json.loads(files[split].read_text(encoding="utf-8"))
            ids = [str(row["anno_id"]) for row in rows]
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise SplitFileError(f"split file {files[split]}: {exc}") from None
        for anno_id in ids:
            assignment.setdefault(anno_id, split)
    return assignment


def assign_splits(
    anno_ids: list[str], official: dict[str, str] | None
) -> tuple[dict[str, list[str]], int]:
    """split -> sorted anno_ids, and how many ids fell back to the hashed split."""
    lists: dict[str, list[str]] = {split: [] for split in SPLITS}
    unlisted = 0
    for anno_id in sorted(anno_ids, key=anno_sort_key):
        split = official.get(anno_id) if official is not None else None
        if split is None:
            split = hashed_split(anno_id)
            unlisted += official is not None
        lists[split].append(anno_id)
    return lists, unlisted


def write_splits(
    out: str | Path,
    category: str,
    written: list[str],
    clean: set[str],
    source: str | None,
) -> dict[str, Any]:
    """Write the six split lists of ``category``; return their sizes and the source used."""
    official = load_official_splits(source, category)
    lists, unlisted = assign_splits(written, official)
    summary: dict[str, Any] = {
        "source": "hashed 7:1:2" if official is None else f"official ({source})",
        "not_in_official_split": unlisted,
    }
    for split, ids in lists.items():
        subset = [a for a in ids if a in clean]
        write_split_list(split_list_path(out, category, split, clean=False), ids)
        write_split_list(split_list_path(out, category, split, clean=True), subset)
        summary[split] = len(ids)
        summary[f"{split}_clean"] = len(subset)
    return summary
