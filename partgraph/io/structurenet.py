"""The StructureNet dataset format (docs/format.md section 2), read and written exactly.

Layout for category ``Chair`` under a dataset root::

    chair_hier/<anno_id>.json     one hierarchy per shape (root node at top level)
    chair_hier/{train,val,test}.txt and *_no_other_less_than_10_parts.txt
    chair_geo/<anno_id>.npz       key ``parts``: (num_nodes, P, 3) float32, row = node id

Output is byte-stable: fixed key order, floats written with ``repr`` (shortest
string that round-trips a float64), a zip container with fixed timestamps.
Every file is written atomically.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import EDGE_PARAM_COUNT, Box, Edge, HierarchyError, Part, Shape
from partgraph.io.atomic import write_bytes_atomic, write_text_atomic

PARTNET_ID_KEY = "partnet_id"
"""Extra node field (ignored by other StructureNet readers): the node's id in the
PartNet ``result_after_merging.json`` it came from."""

CLEAN_SUBSET_SUFFIX = "_no_other_less_than_10_parts"
SPLITS = ("train", "val", "test")


class StructureNetFormatError(PartgraphError, ValueError):
    """A StructureNet file is malformed; the message names the file, node and reason."""


def hier_dir(root: str | os.PathLike, category: str) -> Path:
    """``<root>/<category lower-cased>_hier``."""
    return Path(root) / f"{category.lower()}_hier"


def geo_dir(root: str | os.PathLike, category: str) -> Path:
    """``<root>/<category lower-cased>_geo``."""
    return Path(root) / f"{category.lower()}_geo"


SEMANTICS_FILE = "semantics.txt"


def semantics_path(root: str | os.PathLike, category: str) -> Path:
    """``<root>/<cat>_hier/semantics.txt``: the category's label vocabulary, which
    build-dataset writes and training reads."""
    return hier_dir(root, category) / SEMANTICS_FILE


# ---------------------------------------------------------------------------
# JSON hierarchy


def _finite_floats(values: Any, what: str) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise HierarchyError(f"{what}: non-finite value in {out}")
    return out


def _edge_to_json(edge: Edge) -> dict[str, Any]:
    return {
        "part_a": edge.part_a,
        "part_b": edge.part_b,
        "type": edge.type,
        "params": list(edge.params),
        "dist": edge.dist,
    }


def _part_to_json(part: Part, shape_name: str) -> dict[str, Any]:
    node: dict[str, Any] = {"id": part.id, "label": part.label}
    if part.box is not None:
        node["box"] = _finite_floats(part.box.to_array12(), f"shape {shape_name}, part {part.id}")
    if part.partnet_id is not None:
        node[PARTNET_ID_KEY] = part.partnet_id
    if part.children:
        node["children"] = [_part_to_json(c, shape_name) for c in part.children]
        node["edges"] = [_edge_to_json(e) for e in part.edges]
    return node


def shape_to_json(shape: Shape) -> str:
    """The hierarchy file's text. Ids must be the preorder index (call ``shape.validate``)."""
    shape.validate()
    return json.dumps(_part_to_json(shape.root, shape.name), allow_nan=False) + "\n"


def _edge_from_json(raw: Any, where: str, num_children: int) -> Edge:
    try:
        edge = Edge(
            part_a=int(raw["part_a"]),
            part_b=int(raw["part_b"]),
            type=str(raw["type"]),
            params=tuple(raw.get("params", [])),
            dist=float(raw.get("dist", 0.0)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise StructureNetFormatError(f"{where}: bad edge {raw!r}: {exc}") from None
    if not (0 <= edge.part_a < num_children and 0 <= edge.part_b < num_children):
        raise StructureNetFormatError(
            f"{where}: edge ({edge.part_a}, {edge.part_b}) out of range for {num_children} children"
        )
    # StructureNet's own files write params of ADJ edges inconsistently; keep what is there
    # but refuse a wrong count on symmetry edges, whose params tools rely on.
    if edge.type != "ADJ" and len(edge.params) not in (0, EDGE_PARAM_COUNT[edge.type]):
        raise StructureNetFormatError(f"{where}: {edge.type} edge with {len(edge.params)} params")
    return edge


def _part_from_json(raw: Any, where: str) -> Part:
    if not isinstance(raw, dict) or "label" not in raw:
        raise StructureNetFormatError(f"{where}: a node must be an object with a 'label'")
    where = f"{where}/{raw['label']}(id {raw.get('id', '?')})"
    box = None
    if "box" in raw:
        try:
            box = Box.from_array12(raw["box"])
        except (TypeError, ValueError) as exc:
            raise StructureNetFormatError(f"{where}: bad box: {exc}") from None
    children = [_part_from_json(c, where) for c in raw.get("children", [])]
    edges = [_edge_from_json(e, where, len(children)) for e in raw.get("edges", [])]
    partnet_id = raw.get(PARTNET_ID_KEY)
    part = Part(
        label=str(raw["label"]),
        children=children,
        edges=edges,
        box=box,
        partnet_id=None if partnet_id is None else int(partnet_id),
    )
    part.id = int(raw.get("id", -1))
    return part


def shape_from_json(text: str, anno_id: str = "", category: str = "") -> Shape:
    """Parse a hierarchy file's text. Node ids in the file must be preorder 0..N-1."""
    name = anno_id or "<json>"
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise StructureNetFormatError(f"shape {name}: malformed JSON: {exc}") from None
    root = _part_from_json(raw, f"shape {name}: ")
    file_ids = [p.id for p in root.preorder()]
    shape = Shape(root, anno_id=anno_id, category=category)
    expected = list(range(len(file_ids)))
    if file_ids != expected and any(i != -1 for i in file_ids):
        raise StructureNetFormatError(
            f"shape {name}: node ids {file_ids[:12]}... are not the preorder 0..N-1"
        )
    return shape


def write_shape_json(path: str | os.PathLike, shape: Shape) -> Path:
    return write_text_atomic(path, shape_to_json(shape))


def read_shape_json(path: str | os.PathLike, category: str = "") -> Shape:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise StructureNetFormatError(f"shape {path.stem}: cannot read {path}: {exc}") from None
    return shape_from_json(text, anno_id=path.stem, category=category)


# ---------------------------------------------------------------------------
# npz point clouds

_FIXED_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def points_to_npz_bytes(points: np.ndarray) -> bytes:
    """An ``.npz`` with key ``parts`` holding ``points`` (N, P, 3) as float32.

    Written by hand rather than ``np.savez`` because that stamps the current time
    into the zip, so the same data would give different bytes.
    """
    array = np.ascontiguousarray(points, dtype=np.float32)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"parts must be (num_nodes, P, 3), got {array.shape}")
    payload = io.BytesIO()
    np.lib.format.write_array(payload, array, allow_pickle=False)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        info = zipfile.ZipInfo("parts.npy", date_time=_FIXED_ZIP_TIME)
        info.external_attr = 0o644 << 16
        archive.writestr(info, payload.getvalue())
    return buffer.getvalue()


def write_points_npz(path: str | os.PathLike, points: np.ndarray) -> Path:
    return write_bytes_atomic(path, points_to_npz_bytes(points))


def read_points_npz(path: str | os.PathLike) -> np.ndarray:
    """(N, P, 3) float32 from an npz with key ``parts`` (no pickles are loaded)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if "parts" not in data:
                raise StructureNetFormatError(f"shape {path.stem}: {path} has no 'parts' array")
            return np.asarray(data["parts"])
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise StructureNetFormatError(f"shape {path.stem}: cannot read {path}: {exc}") from None


def attach_points(shape: Shape, points: np.ndarray) -> None:
    """Set ``part.points`` from the npz rows (row = node id)."""
    parts = shape.parts()
    if len(points) != len(parts):
        raise StructureNetFormatError(
            f"shape {shape.name}: npz has {len(points)} rows for {len(parts)} nodes"
        )
    for part in parts:
        part.points = points[part.id]


def shape_points(shape: Shape) -> np.ndarray:
    """(N, P, 3) stacked ``part.points`` in id order; every part must have points."""
    parts = shape.parts()
    missing = [p.id for p in parts if p.points is None]
    if missing:
        raise HierarchyError(f"shape {shape.name}: parts {missing} have no points")
    return np.stack([p.points for p in parts])


def write_shape(root: str | os.PathLike, category: str, shape: Shape) -> tuple[Path, Path | None]:
    """Write `<cat>_hier/<anno_id>.json` and, when parts carry points, `<cat>_geo/<anno_id>.npz`.

    The npz is written first so a hierarchy file on disk implies its point file is complete.
    """
    npz = None
    if shape.root.points is not None:
        npz = write_points_npz(
            geo_dir(root, category) / f"{shape.anno_id}.npz", shape_points(shape)
        )
    json_path = write_shape_json(hier_dir(root, category) / f"{shape.anno_id}.json", shape)
    return json_path, npz


def read_shape(
    root: str | os.PathLike, category: str, anno_id: str, with_points: bool = False
) -> Shape:
    """Read one shape of a dataset; with ``with_points`` also attach its npz rows."""
    shape = read_shape_json(hier_dir(root, category) / f"{anno_id}.json", category=category)
    if with_points:
        attach_points(shape, read_points_npz(geo_dir(root, category) / f"{anno_id}.npz"))
    return shape


# ---------------------------------------------------------------------------
# Split lists


def split_list_path(root: str | os.PathLike, category: str, split: str, clean: bool) -> Path:
    """``<cat>_hier/<split>.txt`` or ``<cat>_hier/<split>_no_other_less_than_10_parts.txt``."""
    suffix = CLEAN_SUBSET_SUFFIX if clean else ""
    return hier_dir(root, category) / f"{split}{suffix}.txt"


def write_split_list(path: str | os.PathLike, anno_ids: list[str]) -> Path:
    """One anno_id a line, in the given order, newline-terminated."""
    return write_text_atomic(path, "".join(f"{a}\n" for a in anno_ids))


def read_split_list(path: str | os.PathLike) -> list[str]:
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise StructureNetFormatError(f"cannot read split list {path}: {exc}") from None
    return [line.strip() for line in lines if line.strip()]
