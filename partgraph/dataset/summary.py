"""What the dataset-wide files need of one written shape, kept in its build record.

The split lists, the semantics file and ``stats.json`` need each shape's part labels,
child counts, depth and edge counts, not its boxes and params. Parsing a hierarchy
file for them costs tens of milliseconds on shapes with thousands of edges (a row of
112 slats has 19,000), so a PartNet-scale build would spend minutes re-reading its
own output at the end of every run. The worker that writes a shape computes its
:class:`ShapeSummary` instead and stores it in the build record, with a digest of the
hierarchy file's bytes; :func:`read_summary` takes it from there when the file on
disk still has that digest, and parses the file otherwise (a record that is missing,
older or from other bytes), so the dataset-wide files remain a function of the
hierarchy files alone.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from partgraph.hierarchy import EDGE_TYPES, Shape
from partgraph.io.structurenet import StructureNetFormatError, shape_from_json


@dataclass(frozen=True)
class ShapeSummary:
    """One shape as the dataset-wide files see it: for each part in preorder (index =
    id), its ``labels``, ``full_labels`` path and number of ``children``; the tree's ``depth``;
    the number of ``edges`` of each type; and the ``digest`` of the hierarchy file it
    was taken from."""

    labels: tuple[str, ...]
    full_labels: tuple[str, ...]
    children: tuple[int, ...]
    depth: int
    edges: dict[str, int]
    digest: str

    @property
    def parts(self) -> int:
        return len(self.full_labels)

    @property
    def leaves(self) -> int:
        return sum(1 for count in self.children if count == 0)

    @property
    def num_edges(self) -> int:
        return sum(self.edges.values())

    def labelled_paths(self) -> list[tuple[str, bool]]:
        """(full label, whether that part has children) of every part, in preorder."""
        pairs = zip(self.full_labels, self.children, strict=True)
        return [(label, count > 0) for label, count in pairs]

    def to_record(self) -> dict[str, Any]:
        return {
            "digest": self.digest,
            "labels": list(self.labels),
            "full_labels": list(self.full_labels),
            "children": list(self.children),
            "depth": self.depth,
            "edges": self.edges,
        }


def file_digest(data: bytes) -> str:
    """Digest of a hierarchy file's bytes (BLAKE2b, 128 bits, hex)."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def summarize(shape: Shape, digest: str) -> ShapeSummary:
    """The :class:`ShapeSummary` of ``shape``, whose hierarchy file has ``digest``."""
    parts = shape.parts()
    counts = dict.fromkeys(EDGE_TYPES, 0)
    for part in parts:
        for edge in part.edges:
            counts[edge.type] += 1
    return ShapeSummary(
        labels=tuple(p.label for p in parts),
        full_labels=tuple(p.full_label for p in parts),
        children=tuple(len(p.children) for p in parts),
        depth=shape.depth(),
        edges=counts,
        digest=digest,
    )


def _from_record(raw: Any, digest: str) -> ShapeSummary | None:
    """The summary a build record holds, when it was taken from a file with ``digest``."""
    if not isinstance(raw, dict) or raw.get("digest") != digest:
        return None
    try:
        summary = ShapeSummary(
            labels=tuple(str(label) for label in raw["labels"]),
            full_labels=tuple(str(label) for label in raw["full_labels"]),
            children=tuple(int(count) for count in raw["children"]),
            depth=int(raw["depth"]),
            edges={t: int(raw["edges"].get(t, 0)) for t in EDGE_TYPES},
            digest=digest,
        )
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    sizes = {len(summary.labels), len(summary.full_labels), len(summary.children)}
    return summary if len(sizes) == 1 else None


def read_summary(
    json_path: Path, record: dict[str, Any] | None, anno_id: str, category: str
) -> ShapeSummary:
    """The summary of the hierarchy file ``json_path``: the build ``record``'s when it
    matches the file's bytes, else from the parsed file. Raises
    :class:`~partgraph.io.structurenet.StructureNetFormatError` (naming the shape)
    when the file cannot be read or parsed."""
    try:
        data = json_path.read_bytes()
    except OSError as exc:
        raise StructureNetFormatError(f"shape {anno_id}: cannot read {json_path}: {exc}") from None
    digest = file_digest(data)
    known = _from_record(record.get("summary") if record else None, digest)
    if known is not None:
        return known
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise StructureNetFormatError(f"shape {anno_id}: {json_path} is not UTF-8: {exc}") from None
    return summarize(shape_from_json(text, anno_id=anno_id, category=category), digest)
