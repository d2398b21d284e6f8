"""A small Wavefront OBJ reader for part meshes: positions and faces only.

PartNet's part files are plain OBJ (``v`` / ``f`` lines, optional ``vt``/``vn``
indices, ``o``/``g``/``usemtl`` lines that carry no geometry). Reading them
directly is faster than a general scene loader and lets every failure name the
file and line. Polygons are fan-triangulated; negative (relative) indices are
resolved.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import PartMesh


class ObjParseError(PartgraphError, ValueError):
    """An OBJ file could not be parsed; the message names the file and line."""


def _face_indices(fields: list[str], vertex_count: int, where: str) -> list[int]:
    indices = []
    for token in fields:
        head = token.split("/", 1)[0]
        try:
            index = int(head)
        except ValueError:
            raise ObjParseError(f"{where}: bad face index {token!r}") from None
        index = index - 1 if index > 0 else vertex_count + index
        if not 0 <= index < vertex_count:
            raise ObjParseError(f"{where}: face index {token!r} out of range")
        indices.append(index)
    return indices


_VERTEX_LINE = re.compile(r"^v (.*)$", re.MULTILINE)
_FACE_LINE = re.compile(r"^f (.*)$", re.MULTILINE)


def _fast_parse(text: str) -> PartMesh | None:
    """The common case in bulk (every ``v`` line three coordinates, every ``f`` line a
    triangle of positive indices in range, all vertices before the faces), or None
    for anything else, which :func:`_parse_lines` then reads line by line (with
    its exact error messages)."""
    vertex_lines = _VERTEX_LINE.findall(text)
    face_lines = _FACE_LINE.findall(text)
    if face_lines and text.rfind("\nv ") > text.find("\nf "):
        return None  # faces between vertices: each may only use those above it
    face_text = " ".join(face_lines)
    if "/" in face_text:
        face_text = " ".join(token.split("/", 1)[0] for token in face_text.split())
    with warnings.catch_warnings():
        # Text that is not all numbers stops the parse early (a warning, or an error
        # in newer numpy): the line-by-line reader then takes over.
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            coords = np.fromstring(" ".join(vertex_lines), dtype=np.float64, sep=" ")
            indices = np.fromstring(face_text, dtype=np.int64, sep=" ")
        except ValueError:
            return None
    if len(coords) != 3 * len(vertex_lines) or len(indices) != 3 * len(face_lines):
        return None
    if len(indices) and not (indices.min() >= 1 and indices.max() <= len(vertex_lines)):
        return None
    return PartMesh(coords.reshape(-1, 3), (indices - 1).reshape(-1, 3))


def _block_parse(text: str) -> PartMesh | None:
    """The commonest file of all, cheapest: comment lines, then only ``v x y z`` lines,
    then only ``f a b c`` lines of positive indices in range (counted by their
    letters, so each block is one :func:`numpy.fromstring` with no line split), or
    None for anything else."""
    first_face = text.find("\nf ")
    first_vertex = 0 if text.startswith("v ") else text.find("\nv ") + 1
    if first_face < 0 or (first_vertex == 0 and not text.startswith("v ")):
        return None
    header, vertices, faces = (
        text[:first_vertex],
        text[first_vertex : first_face + 1],
        text[first_face + 1 :],
    )
    if any(line and not line.startswith("#") for line in header.split("\n")):
        return None
    rows = vertices.count("\n")
    face_rows = faces.count("\n") + (not faces.endswith("\n"))
    # One letter a line: every line of the block starts with it and no number holds one.
    if vertices.count("v") != rows or vertices.count("\nv ") != rows - 1:
        return None
    if faces.count("f") != face_rows or faces.count("\nf ") != face_rows - 1 or "/" in faces:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        try:
            coords = np.fromstring(vertices.replace("v", " "), dtype=np.float64, sep=" ")
            indices = np.fromstring(faces.replace("f", " "), dtype=np.int64, sep=" ")
        except ValueError:
            return None
    if len(coords) != 3 * rows or len(indices) != 3 * face_rows:
        return None
    if not (indices.min() >= 1 and indices.max() <= rows):
        return None
    return PartMesh(coords.reshape(-1, 3), (indices - 1).reshape(-1, 3))


def parse_obj(text: str, source: str = "<obj>") -> PartMesh:
    """Mesh from OBJ text: vertices (V, 3) float64, faces (F, 3) int64 (fan-triangulated)."""
    return _block_parse(text) or _fast_parse(text) or _parse_lines(text.splitlines(), source)


def _parse_lines(lines: list[str], source: str) -> PartMesh:
    vertices: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    for lineno, line in enumerate(lines, 1):
        if line.startswith("v "):
            fields = line.split()
            try:
                vertices.append([float(fields[1]), float(fields[2]), float(fields[3])])
            except (IndexError, ValueError):
                raise ObjParseError(f"{source}:{lineno}: bad vertex line {line!r}") from None
        elif line.startswith("f "):
            idx = _face_indices(line.split()[1:], len(vertices), f"{source}:{lineno}")
            if len(idx) < 3:
                raise ObjParseError(f"{source}:{lineno}: a face needs 3 vertices")
            faces.extend((idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1))
    return PartMesh(
        np.array(vertices, dtype=np.float64).reshape(-1, 3),
        np.array(faces, dtype=np.int64).reshape(-1, 3),
    )


def read_obj(path: str | os.PathLike) -> PartMesh:
    """Read an OBJ file (UTF-8, undecodable bytes replaced)."""
    path = Path(path)
    with open(path, encoding="utf-8", errors="replace") as f:
        return parse_obj(f.read(), str(path))


def write_obj_text(mesh: PartMesh) -> str:
    """OBJ text of a mesh, coordinates with ``repr`` so they round-trip exactly."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces.tolist()]
    return "\n".join(lines) + "\n"
