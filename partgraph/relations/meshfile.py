"""A single mesh file as a flat shape: a root whose children are the file's parts.

Parts are the file's objects or groups (OBJ ``o`` / ``g``, the geometry nodes of
a glTF/GLB, PLY or other scene, each with its scene transform applied), or, with
``split="components"``, the connected components of all its triangles (faces
sharing a vertex position belong to one component).

Labels: a part's name with a trailing copy number removed (``leg_2``, ``leg.001``,
``leg 3`` -> ``leg``), so numbered copies share a label and are tested for
symmetry under the same-label rule; components are all labelled ``component``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from partgraph.errors import PartgraphError
from partgraph.geometry.mesh import merge_duplicate_vertices, remove_unreferenced_vertices
from partgraph.hierarchy import Part, PartMesh, Shape
from partgraph.io.obj import ObjParseError, parse_obj

SPLIT_MODES: tuple[str, ...] = ("objects", "components")

_COPY_SUFFIX = re.compile(r"[\s._\-]*\d+$")


class MeshFileError(PartgraphError, ValueError):
    """A mesh file could not be read as parts; the message names the file and reason."""


def part_label(name: str) -> str:
    """Label of a named part: the name without a trailing copy number ('' -> 'part')."""
    stripped = _COPY_SUFFIX.sub("", name.strip())
    return stripped or name.strip() or "part"


def _load_scene(path: Path):
    import trimesh

    try:
        return trimesh.load(str(path), process=False, force="scene")
    except Exception as exc:  # trimesh raises many types for broken files
        raise MeshFileError(f"{path}: cannot read mesh file: {exc}") from exc


def _obj_groups(path: Path) -> list[tuple[str, PartMesh]]:
    """(name, mesh) of each ``o`` / ``g`` group of an OBJ file, in file order (faces
    before any directive form a group named after the file)."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise MeshFileError(f"{path}: cannot read mesh file: {exc}") from exc
    owner = []  # group index of each face line, -1 for other lines
    names: list[str] = []
    current = -1
    for line in lines:
        if line.startswith(("o ", "g ")) or line.strip() in ("o", "g"):
            name = line[1:].strip() or path.stem
            if name not in names:
                names.append(name)
            current = names.index(name)
            owner.append(-1)
        elif line.startswith("f "):
            if current < 0:
                names.append(path.stem)
                current = len(names) - 1
            owner.append(current)
        else:
            owner.append(-1)
    out = []
    for index, name in enumerate(names):
        # Keep every non-face line so vertex numbering (also relative) is unchanged.
        text = "\n".join(line for line, o in zip(lines, owner, strict=True) if o in (-1, index))
        try:
            mesh = parse_obj(text, str(path))
        except ObjParseError as exc:
            raise MeshFileError(str(exc)) from exc
        if len(mesh.faces):
            out.append((name, remove_unreferenced_vertices(mesh)))
    return out


def _named_meshes(path: Path) -> list[tuple[str, PartMesh]]:
    """(node name, mesh in world coordinates) of every triangle geometry node."""
    import trimesh

    if path.suffix.lower() == ".obj":
        return _obj_groups(path)

    scene = _load_scene(path)
    # File order of the geometries, then node name: deterministic and, for OBJ,
    # the order of the objects in the file.
    rank = {name: i for i, name in enumerate(scene.geometry)}
    nodes = sorted(
        scene.graph.nodes_geometry, key=lambda n: (rank.get(scene.graph[n][1], -1), str(n))
    )
    out = []
    for node in nodes:
        matrix, geometry_name = scene.graph[node]
        geometry = scene.geometry.get(geometry_name)
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        vertices = np.asarray(geometry.vertices, dtype=np.float64)
        vertices = vertices @ np.asarray(matrix)[:3, :3].T + np.asarray(matrix)[:3, 3]
        out.append((str(node), PartMesh(vertices, np.asarray(geometry.faces))))
    return out


def split_components(mesh: PartMesh) -> list[PartMesh]:
    """Connected components of a mesh (triangles sharing a vertex position), in the
    order of their first triangle."""
    welded = merge_duplicate_vertices(mesh)
    faces = welded.faces
    if len(faces) == 0:
        return []
    n = len(welded.vertices)
    # Each triangle links its three vertices; components of the vertex graph.
    rows = np.repeat(faces[:, 0], 2)
    cols = faces[:, 1:].reshape(-1)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, vertex_label = connected_components(graph, directed=False)
    face_label = vertex_label[faces[:, 0]]
    _, first = np.unique(face_label, return_index=True)
    parts = []
    for label in face_label[np.sort(first)]:
        part = PartMesh(welded.vertices, faces[face_label == label])
        parts.append(remove_unreferenced_vertices(part))
    return parts


def read_mesh_parts(path: str | os.PathLike, split: str = "objects") -> Shape:
    """A flat :class:`Shape` from one mesh file (see the module docstring).

    Raises :class:`MeshFileError` when the file is missing or unreadable, the split
    mode is unknown, or the file holds no triangles.
    """
    path = Path(path)
    if split not in SPLIT_MODES:
        raise MeshFileError(f"{path}: unknown split {split!r}; expected one of {SPLIT_MODES}")
    if not path.is_file():
        raise MeshFileError(f"{path}: no such file")
    named = _named_meshes(path)
    if not named:
        raise MeshFileError(f"{path}: the file holds no triangles")
    if split == "components":
        whole = PartMesh.concatenate([m for _, m in named])
        children = [Part("component", mesh=m) for m in split_components(whole)]
    else:
        children = [Part(part_label(name), mesh=m) for name, m in named]
    return Shape(Part(part_label(path.stem) or "shape", children=children), anno_id=path.stem)
