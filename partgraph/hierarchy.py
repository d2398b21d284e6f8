"""The data model every stage passes around: a shape is a tree of parts.

A :class:`Shape` owns a tree of :class:`Part` nodes. Each part has a local
semantic ``label`` (``chair_back``), a full label path from the root
(``chair/chair_back``), an optional oriented :class:`Box`, optional surface
``points`` (P, 3) and, for shapes read from raw meshes, an optional
:class:`PartMesh`. Relation edges between the children of a part are stored on
that parent (:class:`Edge`, indices into ``parent.children``).

Node ids are assigned by :class:`Shape` in preorder, 0..N-1, which is also the
row order of the StructureNet npz file.

Boxes have three interchangeable forms (see :class:`Box`):

* 12 floats: center(3), size(3) (full edge lengths), xdir(3), ydir(3);
  zdir = cross(xdir, ydir) (StructureNet's JSON layout);
* center (3,), size (3,), rotation (3, 3) whose columns are xdir, ydir, zdir;
* 10 floats: center(3), size(3), unit quaternion (w, x, y, z) of that rotation
  (the model's layout).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry.rotation import (
    matrix_to_quaternion,
    orthonormal_frame,
    quaternion_to_matrix,
    unit_vector,
)

EDGE_TYPES: tuple[str, ...] = ("ADJ", "ROT_SYM", "TRANS_SYM", "REF_SYM")
"""Relation types, in the order the model one-hot encodes them."""

EDGE_PARAM_COUNT: dict[str, int] = {"ADJ": 0, "ROT_SYM": 7, "TRANS_SYM": 3, "REF_SYM": 6}
"""Number of floats in ``Edge.params`` for each type (docs/format.md, section 2.4.1)."""

MAX_CHILDREN = 10
"""StructureNet's n_p: the most children a parent may have in the training subset."""


class HierarchyError(PartgraphError, ValueError):
    """A tree violates the data model; the message names the shape and the part."""


# ---------------------------------------------------------------------------
# Boxes


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box: ``center`` (3,), full edge lengths ``size`` (3,), ``rotation``
    (3, 3) with columns xdir, ydir, zdir (right-handed). Units: those of the shape."""

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        for name, shape in (("center", (3,)), ("size", (3,)), ("rotation", (3, 3))):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise ValueError(f"box {name} must be finite with shape {shape}, got {value!r}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_array12(cls, box: np.ndarray) -> Box:
        """From StructureNet's 12 floats: center, size, xdir, ydir."""
        b = np.asarray(box, dtype=np.float64).reshape(-1)
        if b.shape != (12,):
            raise ValueError(f"a box has 12 floats, got {b.shape[0]}")
        return cls(b[0:3], b[3:6], orthonormal_frame(b[6:9], b[9:12]))

    @classmethod
    def from_quat10(cls, box: np.ndarray) -> Box:
        """From the model's 10 floats: center, size, quaternion (w, x, y, z)."""
        b = np.asarray(box, dtype=np.float64).reshape(-1)
        if b.shape != (10,):
            raise ValueError(f"a quaternion box has 10 floats, got {b.shape[0]}")
        return cls(b[0:3], b[3:6], quaternion_to_matrix(unit_vector(b[6:10])))

    def to_array12(self) -> np.ndarray:
        """(12,) center, size, xdir, ydir."""
        return np.concatenate([self.center, self.size, self.rotation[:, 0], self.rotation[:, 1]])

    def to_quat10(self) -> np.ndarray:
        """(10,) center, size, quaternion (w, x, y, z) with w >= 0."""
        return np.concatenate([self.center, self.size, matrix_to_quaternion(self.rotation)])

    def corners(self) -> np.ndarray:
        """(8, 3) corner points; bit i of the corner index picks the sign along axis i."""
        signs = np.array([[(k >> i) & 1 for i in range(3)] for k in range(8)]) * 2.0 - 1.0
        return self.center + (signs * (self.size / 2)) @ self.rotation.T

    @property
    def volume(self) -> float:
        return float(np.prod(self.size))

    def allclose(self, other: Box, atol: float = 1e-6) -> bool:
        return bool(
            np.allclose(self.center, other.center, atol=atol)
            and np.allclose(self.size, other.size, atol=atol)
            and np.allclose(self.rotation, other.rotation, atol=atol)
        )


# ---------------------------------------------------------------------------
# Meshes and edges


@dataclass(frozen=True, eq=False)
class PartMesh:
    """A triangle mesh: ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64.
    ``clean``: made by :func:`partgraph.geometry.mesh.clean_mesh`, so cleaning it
    again changes nothing (and is skipped)."""

    vertices: np.ndarray
    faces: np.ndarray
    clean: bool = False

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        f = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas in squared shape units, computed once a mesh (sampling,
        moments and clean-up checks all ask for them)."""
        from partgraph.geometry.mesh import triangle_areas  # geometry imports this module

        areas = triangle_areas(self.vertices, self.faces)
        areas.setflags(write=False)
        return areas

    @staticmethod
    def concatenate(meshes: list[PartMesh]) -> PartMesh:
        """One mesh holding all triangles of ``meshes`` (vertex arrays stacked)."""
        if not meshes:
            return PartMesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
        if len(meshes) == 1:
            return meshes[0]  # immutable: sharing it is safe, and it stays clean
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return PartMesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
        )

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0


@dataclass(frozen=True)
class Edge:
    """A relation between children ``part_a`` and ``part_b`` of one parent.

    ``type`` is one of :data:`EDGE_TYPES`; ``params`` follows docs/format.md 2.4.1 (ADJ: none,
    ROT_SYM: pivot(3) axis(3) angle, TRANS_SYM: translation(3), REF_SYM: point(3)
    normal(3)); ``dist`` is the smallest surface distance (ADJ) or the fitting error
    of the transform mapping a onto b, the larger of the two directions (symmetries).
    """

    part_a: int
    part_b: int
    type: str
    params: tuple[float, ...] = ()
    dist: float = 0.0

    def __post_init__(self) -> None:
        if self.type not in EDGE_TYPES:
            raise ValueError(f"unknown edge type {self.type!r}; expected one of {EDGE_TYPES}")
        object.__setattr__(self, "params", tuple(map(float, self.params)))
        object.__setattr__(self, "dist", float(self.dist))


# ---------------------------------------------------------------------------
# Parts and shapes


@dataclass(eq=False)
class Part:
    """One node of a shape's part tree.

    ``id`` and ``full_label`` are assigned by the owning :class:`Shape` (preorder
    index and ``/``-joined label path); do not set them by hand. ``partnet_id``
    keeps the id the node had in the source file so users can map back.
    ``mesh`` is the geometry this node holds itself: a leaf's mesh, or for an
    internal node the geometry that none of its children covers (PartNet quirk).
    """

    label: str
    children: list[Part] = field(default_factory=list)
    edges: list[Edge] = field(default_factory=list)
    box: Box | None = None
    points: np.ndarray | None = None
    mesh: PartMesh | None = None
    partnet_id: int | None = None
    id: int = -1
    full_label: str = ""

    @property
    def is_leaf(self) -> bool:
        return not self.children

    def preorder(self) -> Iterator[Part]:
        """This part, then its subtrees left to right."""
        stack = [self]
        while stack:
            part = stack.pop()
            yield part
            stack.extend(reversed(part.children))

    def leaves(self) -> list[Part]:
        return [p for p in self.preorder() if p.is_leaf]

    def depth(self) -> int:
        """Number of levels of the subtree (a leaf has depth 1)."""
        return 1 + max((c.depth() for c in self.children), default=0)

    def subtree_mesh(self) -> PartMesh:
        """The union of this node's own mesh and all meshes below it."""
        return PartMesh.concatenate([p.mesh for p in self.preorder() if p.mesh is not None])


@dataclass(eq=False)
class Shape:
    """A part tree plus where it came from. Construction assigns ids and full labels."""

    root: Part
    anno_id: str = ""
    category: str = ""
    notes: list[str] = field(default_factory=list)
    """What a reader noticed but tolerated (e.g. geometry no child covers)."""

    def __post_init__(self) -> None:
        self.reindex()

    def reindex(self) -> None:
        """Assign preorder ids 0..N-1 and full label paths; call after editing the tree."""
        self.root.full_label = self.root.label
        for index, part in enumerate(self.root.preorder()):
            part.id = index
            for child in part.children:
                child.full_label = f"{part.full_label}/{child.label}"

    @property
    def name(self) -> str:
        return self.anno_id or "<unnamed>"

    def parts(self) -> list[Part]:
        """All parts in preorder (index = id)."""
        return list(self.root.preorder())

    def leaves(self) -> list[Part]:
        return self.root.leaves()

    def depth(self) -> int:
        return self.root.depth()

    def num_edges(self) -> int:
        return sum(len(p.edges) for p in self.root.preorder())

    def max_children(self) -> int:
        return max(len(p.children) for p in self.root.preorder())

    def validate(self, max_children: int | None = None, require_boxes: bool = False) -> None:
        """Raise :class:`HierarchyError` naming the shape and part on the first violation:
        ids not 0..N-1 in preorder, edge index out of range or a self-loop, wrong param
        count, too many children, non-finite points, or a missing box."""
        for index, part in enumerate(self.root.preorder()):
            where = f"shape {self.name}, part {part.id} ({part.full_label or part.label})"
            if part.id != index:
                raise HierarchyError(f"{where}: id {part.id} is not the preorder index {index}")
            if not part.label:
                raise HierarchyError(f"{where}: empty label")
            if max_children is not None and len(part.children) > max_children:
                raise HierarchyError(
                    f"{where}: {len(part.children)} children, more than {max_children}"
                )
            if require_boxes and part.box is None:
                raise HierarchyError(f"{where}: no box")
            if part.points is not None:
                pts = np.asarray(part.points)
                if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
                    raise HierarchyError(f"{where}: points must be finite (P, 3)")
            n = len(part.children)
            for edge in part.edges:
                if not (0 <= edge.part_a < n and 0 <= edge.part_b < n):
                    raise HierarchyError(
                        f"{where}: edge ({edge.part_a}, {edge.part_b}) out of range for"
                        f" {n} children"
                    )
                if edge.part_a == edge.part_b:
                    raise HierarchyError(f"{where}: edge {edge.part_a} -> itself")
                if len(edge.params) != EDGE_PARAM_COUNT[edge.type]:
                    raise HierarchyError(
                        f"{where}: {edge.type} edge has {len(edge.params)} params,"
                        f" expected {EDGE_PARAM_COUNT[edge.type]}"
                    )
