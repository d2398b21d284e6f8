"""Reader for a raw PartNet shape folder (docs/format.md section 1).

``read_partnet_shape(folder)`` returns a :class:`partgraph.hierarchy.Shape` whose
parts carry their meshes: a leaf holds the union of its obj files, cleaned
(double-sided triangles de-duplicated, unreferenced vertices dropped); an
internal node holds the geometry listed in its ``objs`` that no descendant
covers (noted in ``shape.notes``). Meshes come from ``objs/`` or, when that
folder is absent, ``textured_objs/`` (PartNet-Mobility layout).

Every failure raises a :class:`PartNetError` subclass naming the shape, the node
and the reason. Obj names are checked to be plain file names before any file is
opened.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry.mesh import clean_mesh
from partgraph.hierarchy import Part, PartMesh, Shape
from partgraph.io.obj import ObjParseError, read_obj

HIERARCHY_FILE = "result_after_merging.json"
META_FILE = "meta.json"
MESH_FOLDERS = ("objs", "textured_objs")

_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


class PartNetError(PartgraphError, ValueError):
    """A PartNet shape folder cannot be read. ``shape``, ``node`` and ``reason`` are kept."""

    def __init__(self, shape: str, node: str | None, reason: str) -> None:
        self.shape, self.node, self.reason = shape, node, reason
        where = f"shape {shape}" + (f", node {node}" if node else "")
        super().__init__(f"{where}: {reason}")


class MalformedHierarchyError(PartNetError):
    """The JSON is not valid, or not a list holding one root node of the expected form."""


class NodeIdError(PartNetError):
    """Node ids are duplicated or do not run 0..N-1."""


class UnsafeObjNameError(PartNetError):
    """An obj name is not a plain file name (path traversal, separators, ...)."""


class MissingObjError(PartNetError):
    """An obj file referenced by a node does not exist."""


class UnreadableObjError(PartNetError):
    """An obj file exists but cannot be read or parsed."""


class EmptyMeshError(PartNetError):
    """A leaf has no triangle of non-zero area after clean-up."""


class NonFiniteGeometryError(PartNetError):
    """A mesh has NaN or infinite coordinates."""


def _load_json(path: Path, shape: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MalformedHierarchyError(shape, None, f"{path.name} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedHierarchyError(
            shape, None, f"{path.name} is not valid JSON: {exc}"
        ) from None


def read_meta(folder: str | os.PathLike) -> dict[str, str]:
    """``meta.json`` as a dict of strings (empty when the file is absent)."""
    folder = Path(folder)
    path = folder / META_FILE
    if not path.exists():
        return {}
    meta = _load_json(path, folder.name)
    if not isinstance(meta, dict):
        raise MalformedHierarchyError(folder.name, None, f"{META_FILE} is not a JSON object")
    return {str(k): str(v) for k, v in meta.items()}


def mesh_folder(folder: str | os.PathLike) -> Path:
    """``objs/`` when present, else ``textured_objs/``."""
    folder = Path(folder)
    for name in MESH_FOLDERS:
        if (folder / name).is_dir():
            return folder / name
    return folder / MESH_FOLDERS[0]


def _check_node(raw: Any, shape: str, where: str) -> None:
    if not isinstance(raw, dict):
        raise MalformedHierarchyError(shape, where, "a node must be a JSON object")
    for key, kind in (("id", int), ("name", str)):
        if not isinstance(raw.get(key), kind) or isinstance(raw.get(key), bool):
            raise MalformedHierarchyError(shape, where, f"'{key}' must be a {kind.__name__}")
    objs = raw.get("objs", [])
    if not isinstance(objs, list) or not all(isinstance(o, str) for o in objs):
        raise MalformedHierarchyError(shape, where, "'objs' must be a list of strings")
    for name in objs:
        if not _PLAIN_NAME.match(name) or name in (".", ".."):
            raise UnsafeObjNameError(shape, where, f"obj name {name!r} is not a plain file name")
    children = raw.get("children", [])
    if not isinstance(children, list):
        raise MalformedHierarchyError(shape, where, "'children' must be a list")


def _validate_tree(raw_root: Any, shape: str) -> None:
    """Check every node (types, obj names) and the ids, before any mesh is opened."""
    ids: list[int] = []
    stack = [(raw_root, "root")]
    while stack:
        raw, where = stack.pop()
        _check_node(raw, shape, where)
        where = f"{raw['id']} ({raw['name']})"
        ids.append(raw["id"])
        stack.extend((c, f"child of {where}") for c in raw.get("children", []))
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise NodeIdError(shape, str(duplicates[0]), f"duplicate node ids {duplicates}")
    if sorted(ids) != list(range(len(ids))):
        missing = sorted(set(range(len(ids))) - set(ids))
        raise NodeIdError(shape, None, f"node ids are not 0..{len(ids) - 1}; missing {missing}")


class _MeshCache:
    """Reads each obj once per shape (a leaf split over files, parents listing them)."""

    def __init__(self, folder: Path, shape: str) -> None:
        self.folder, self.shape, self.meshes = folder, shape, {}

    def get(self, name: str, node: str) -> PartMesh:
        if name not in self.meshes:
            path = self.folder / f"{name}.obj"
            if not path.is_file():
                raise MissingObjError(self.shape, node, f"obj file {path} is missing")
            try:
                mesh = read_obj(path)
            except (OSError, ObjParseError) as exc:
                raise UnreadableObjError(self.shape, node, f"cannot read {path}: {exc}") from None
            if not np.all(np.isfinite(mesh.vertices)):
                raise NonFiniteGeometryError(self.shape, node, f"{path.name} has NaN/inf vertices")
            self.meshes[name] = mesh
        return self.meshes[name]


def _subtree_objs(raw: dict) -> set[str]:
    names = set(raw.get("objs", []))
    for child in raw.get("children", []):
        names |= _subtree_objs(child)
    return names


def _build_part(raw: dict, cache: _MeshCache, notes: list[str]) -> Part:
    node = f"{raw['id']} ({raw['name']})"
    children = [_build_part(c, cache, notes) for c in raw.get("children", [])]
    covered: set[str] = set()
    for child in raw.get("children", []):
        covered |= _subtree_objs(child)
    own = sorted(set(raw.get("objs", [])) - covered) if children else list(raw.get("objs", []))
    mesh = None
    if own:
        mesh = clean_mesh(PartMesh.concatenate([cache.get(name, node) for name in own]))
        if children and not mesh.is_empty:
            notes.append(f"node {node}: objs {own} are covered by no child; kept on the parent")
    if not children and (mesh is None or mesh.is_empty):
        raise EmptyMeshError(cache.shape, node, "leaf has no triangle of non-zero area")
    if mesh is not None and mesh.is_empty:
        mesh = None
    return Part(label=raw["name"], children=children, mesh=mesh, partnet_id=raw["id"])


def read_partnet_shape(folder: str | os.PathLike) -> Shape:
    """Read one PartNet shape folder into a :class:`Shape` with meshes on its parts.

    ``shape.anno_id`` is ``meta.json``'s ``anno_id`` (else the folder name),
    ``shape.category`` its ``model_cat``; a category that disagrees with the root
    label is noted, not an error (a PartNet quirk).
    """
    folder = Path(folder)
    name = folder.name
    meta = read_meta(folder)
    name = meta.get("anno_id", name)
    raw = _load_json(folder / HIERARCHY_FILE, name)
    if not (isinstance(raw, list) and len(raw) == 1):
        raise MalformedHierarchyError(name, None, f"{HIERARCHY_FILE} must be a list of one root")
    _validate_tree(raw[0], name)
    notes: list[str] = []
    cache = _MeshCache(mesh_folder(folder), name)
    root = _build_part(raw[0], cache, notes)
    category = meta.get("model_cat", "")
    if category and category.lower() != root.label.lower():
        notes.append(f"model_cat {category!r} differs from root label {root.label!r}")
    return Shape(root, anno_id=name, category=category, notes=notes)


def find_shape_folders(root: str | os.PathLike) -> list[Path]:
    """Shape folders under ``root`` (``root/data_v0/*``, ``root/*`` or ``root`` itself):
    those holding a ``result_after_merging.json``, sorted by name."""
    root = Path(root)
    if (root / HIERARCHY_FILE).is_file():
        return [root]
    base = root / "data_v0" if (root / "data_v0").is_dir() else root
    return sorted(
        (p for p in base.iterdir() if (p / HIERARCHY_FILE).is_file()), key=lambda p: p.name
    )
