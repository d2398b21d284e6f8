"""Mesh clean-up shared by every stage: PartNet's meshes need it before area,
sampling, boxes or distances mean anything.

All functions take and return :class:`partgraph.hierarchy.PartMesh`
(vertices (V, 3) float64, faces (F, 3) int64).
"""

from __future__ import annotations

import numpy as np

from partgraph.hierarchy import PartMesh, Shape


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) area of each triangle, in squared shape units."""
    # `take` gathers rows far faster than fancy indexing on large meshes (same values).
    v0, v1, v2 = (vertices.take(faces[:, k], axis=0) for k in range(3))
    a, b = v1 - v0, v2 - v0
    # The cross product by components: np.cross costs ~30 us a call on small arrays.
    x = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    y = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    z = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return 0.5 * np.sqrt(x * x + y * y + z * z)


def lexicographic_order(rows: np.ndarray) -> np.ndarray:
    """``np.lexsort(rows.T[::-1])`` of rows (N, K): the stable order by the first column,
    then the second... For finite float64 rows, one stable sort of byte strings that
    order as the rows do (each float's bits made to sort as unsigned big-endian
    integers, -0.0 as 0.0): about 2x faster (a 31k-vertex union of clean meshes: 2.3 ms
    against 4.2), as a mesh's vertices come in sorted runs, which a merging sort
    exploits and a lexsort, one column at a time, cannot."""
    if rows.dtype != np.float64 or len(rows) < 2 or not np.isfinite(rows).all():
        return np.lexsort(rows.T[::-1])
    bits = np.add(rows, 0.0, order="C").view(np.int64)  # -0.0 + 0.0 is 0.0: they tie
    # Negative floats order by their bits reversed, the others above them.
    flip = bits >> 63
    flip |= np.int64(-(2**63))
    bits ^= flip
    keys = bits.astype(">u8").view(f"S{8 * rows.shape[1]}").ravel()  # memcmp: big-endian
    return np.argsort(keys, kind="stable")


def unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``np.unique(rows, axis=0, return_index=True, return_inverse=True)`` for a
    non-empty (N, K) array, 4x faster (one :func:`lexicographic_order`, not a structured
    sort):
    (unique rows (U, K) in lexicographic order, index (U,) of each one's first
    occurrence, inverse (N,) with ``unique[inverse] == rows``)."""
    order = lexicographic_order(rows)  # stable: equal rows keep their input order
    ordered = rows.take(order, axis=0)
    new = np.empty(len(rows), dtype=bool)
    new[0] = True
    # Column by column: a reduction over rows of a few entries is slow in numpy.
    np.not_equal(ordered[1:, 0], ordered[:-1, 0], out=new[1:])
    for k in range(1, rows.shape[1]):
        new[1:] |= ordered[1:, k] != ordered[:-1, k]
    inverse = np.empty(len(rows), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    return ordered[new], order[new], inverse


def merge_duplicate_vertices(mesh: PartMesh) -> PartMesh:
    """Weld vertices with bit-identical coordinates (PartNet stores each triangle's
    two sides with separate copies of the same vertices)."""
    if len(mesh.vertices) == 0:
        return mesh
    unique, _, inverse = unique_rows(mesh.vertices)
    return PartMesh(unique, inverse.take(mesh.faces))


def remove_duplicate_faces(mesh: PartMesh) -> PartMesh:
    """Drop repeated triangles, whatever their winding: a double-sided triangle stored
    twice with opposite orientation becomes one. The first occurrence is kept."""
    if len(mesh.faces) == 0:
        return mesh
    return PartMesh(mesh.vertices, mesh.faces.take(_first_of_each_face(mesh), axis=0))


def sorted_corners(faces: np.ndarray) -> np.ndarray:
    """``np.sort(faces, axis=1)`` of triangles (F, 3) of vertex indices: each row's
    smallest, middle and largest index, from minima and maxima (integers, so exact),
    4x faster than a sort along rows of three."""
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    low = np.minimum(np.minimum(a, b), c)
    high = np.maximum(np.maximum(a, b), c)
    return np.stack([low, a + b + c - low - high, high], axis=1)


def _first_of_each_face(mesh: PartMesh) -> np.ndarray:
    """Sorted indices (K,) of the first occurrence of each distinct triangle (as a
    set of vertex indices)."""
    corners = sorted_corners(mesh.faces)
    n = len(mesh.vertices)
    if n < 2**21:  # three indices fit one int64 key: a 1-D stable sort, not a lexsort
        key = (corners[:, 0] * n + corners[:, 1]) * n + corners[:, 2]
        first = np.unique(key, return_index=True)[1]
    else:
        first = unique_rows(corners)[1]
    return np.sort(first)


def remove_degenerate_faces(mesh: PartMesh, area_eps: float = 0.0) -> PartMesh:
    """Drop triangles with a repeated vertex index or an area <= ``area_eps``."""
    f = mesh.faces
    if len(f) == 0:
        return mesh
    distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    keep = distinct & (mesh.face_areas > area_eps)
    return _with_areas(PartMesh(mesh.vertices, f[keep]), mesh.face_areas[keep])


def _with_areas(mesh: PartMesh, areas: np.ndarray) -> PartMesh:
    """``mesh`` with its ``face_areas`` set to ``areas`` (F,), known from the mesh it was
    made from (welding and dropping triangles move no corner, so the areas are the
    same floats): the cleaning steps then compute areas once, not once a step."""
    areas.setflags(write=False)
    mesh.__dict__["face_areas"] = areas  # what the cached_property would store
    return mesh


def remove_unreferenced_vertices(mesh: PartMesh) -> PartMesh:
    """Drop vertices no face uses (PartNet's ``new-*.obj`` carry the whole remeshed
    vertex array), keeping the order of those that remain."""
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[mesh.faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return PartMesh(mesh.vertices[used], remap.take(mesh.faces))


def clean_mesh(mesh: PartMesh) -> PartMesh:
    """Weld identical vertices, drop degenerate and duplicate (double-sided) triangles
    and unreferenced vertices. Deterministic: the result depends only on the input.
    A mesh this function made is returned as it is (cleaning is idempotent)."""
    if mesh.clean:
        return mesh
    mesh = merge_duplicate_vertices(mesh)
    mesh = remove_degenerate_faces(mesh)
    return _without_duplicates(mesh)


def _without_duplicates(mesh: PartMesh) -> PartMesh:
    """The clean mesh of one whose triangles all have distinct vertices and area:
    duplicate triangles and unreferenced vertices dropped. Its triangle areas are
    the input's, kept (the same corners in the same order give the same floats)."""
    if len(mesh.faces):
        keep = _first_of_each_face(mesh)
        areas = mesh.face_areas.take(keep)
        mesh = remove_unreferenced_vertices(PartMesh(mesh.vertices, mesh.faces.take(keep, axis=0)))
    else:
        areas = np.zeros(0)
        mesh = remove_unreferenced_vertices(mesh)
    return _with_areas(PartMesh(mesh.vertices, mesh.faces, clean=True), areas)


def surface_area(mesh: PartMesh) -> float:
    """Total triangle area of ``mesh``."""
    return float(mesh.face_areas.sum()) if len(mesh.faces) else 0.0


def clean_union(meshes: list[PartMesh]) -> PartMesh:
    """:func:`clean_mesh` of the concatenation of already cleaned meshes, cheaper: only
    welding across them and dropping triangles they repeat are left to do (a
    cleaned mesh's triangles have distinct vertices with area, and welding by
    identical coordinates keeps them so). The same vertices and triangles, in the
    same order, as cleaning the raw concatenation."""
    if len(meshes) == 1 and meshes[0].clean:
        return meshes[0]
    joined = PartMesh.concatenate(meshes)
    if not all(m.clean for m in meshes) or joined.is_empty:
        return clean_mesh(joined)
    vertices, _, inverse = unique_rows(joined.vertices)
    faces = inverse.take(joined.faces)
    areas = np.concatenate([m.face_areas for m in meshes])
    # Only triangles whose three corners were welded (vertices of several meshes) can
    # repeat one of another mesh, and none repeats within one: test those alone.
    welded = np.bincount(inverse, minlength=len(vertices)) > 1
    maybe = np.flatnonzero(welded[faces[:, 0]] & welded[faces[:, 1]] & welded[faces[:, 2]])
    first = _first_of_each_face(PartMesh(vertices, faces[maybe])) if len(maybe) else maybe
    if len(first) == len(maybe):  # no repeats: every vertex is still used
        return _with_areas(PartMesh(vertices, faces, clean=True), areas)
    keep = np.delete(np.arange(len(faces)), np.delete(maybe, first))
    mesh = remove_unreferenced_vertices(PartMesh(vertices, faces.take(keep, axis=0)))
    return _with_areas(PartMesh(mesh.vertices, mesh.faces, clean=True), areas.take(keep))


def clean_subtree_meshes(shape: Shape) -> list[PartMesh]:
    """The cleaned subtree mesh (:func:`clean_mesh` of ``part.subtree_mesh()``) of every
    node, indexed by part id: made once a shape and shared by the sampling and
    relation stages, which would otherwise each clean every subtree again. Built
    children first, each parent's as the :func:`clean_union` of its own mesh and
    its children's."""
    parts = shape.parts()
    out: list[PartMesh | None] = [None] * len(parts)
    for part in reversed(parts):  # preorder reversed: children before parents
        own = [clean_mesh(part.mesh)] if part.mesh is not None else []
        pieces = own + [out[c.id] for c in part.children]
        out[part.id] = clean_union(pieces) if pieces else clean_mesh(part.subtree_mesh())
    return out
