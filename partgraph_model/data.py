"""Dataset loading and batching of part trees for the hierarchical VAE.

A dataset is the StructureNet layout (FORMATS.md section 2): ``<root>/<cat>_hier/*.json``
plus split lists; the label vocabulary is ``<root>/<cat>_hier/semantics.txt`` when present,
else the category's bundled semantics.

A batch (:class:`TreeBatch`) flattens the trees of several shapes into one node list
(shape after shape, each in preorder) and groups the child graphs by depth: level ``d``
holds every internal node at depth ``d`` of every shape, with its children packed
graph after graph. The model runs each level's graphs through its layers together.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from partgraph.hierarchy import EDGE_TYPES, MAX_CHILDREN, HierarchyError, Shape
from partgraph.io.semantics import Semantics, SemanticsError, bundled_semantics, read_semantics
from partgraph.io.structurenet import (
    StructureNetFormatError,
    hier_dir,
    read_shape_json,
    read_split_list,
    split_list_path,
)

SEMANTICS_FILE = "semantics.txt"
"""Name of the category semantics file build-dataset writes into ``<cat>_hier``."""


class DatasetError(ValueError):
    """A dataset cannot be trained on; the message names the shape, the part and the reason."""


# ---------------------------------------------------------------------------
# Loading and checking


def find_semantics(root: str | os.PathLike, category: str) -> Semantics:
    """``<root>/<cat>_hier/semantics.txt``, else the bundled vocabulary, else DatasetError."""
    path = hier_dir(root, category) / SEMANTICS_FILE
    if path.is_file():
        try:
            return read_semantics(path, category)
        except SemanticsError as exc:
            raise DatasetError(f"bad semantics file {path}: {exc}") from None
    bundled = bundled_semantics(category)
    if bundled is None:
        raise DatasetError(
            f"no semantics for category {category!r}: {path} does not exist and the category"
            " has no bundled semantics"
        )
    return bundled


def check_shape(shape: Shape, semantics: Semantics, max_children: int = MAX_CHILDREN) -> None:
    """Raise DatasetError on the first part the model cannot learn from: a full label not in
    the vocabulary, more than ``max_children`` children, a missing box, a bad edge."""
    try:
        shape.validate(max_children=max_children, require_boxes=True)
    except HierarchyError as exc:
        raise DatasetError(str(exc)) from None
    for part in shape.root.preorder():
        if part.full_label not in semantics:
            raise DatasetError(
                f"shape {shape.name}, part {part.id} ({part.full_label}): label not in the"
                f" {semantics.category} vocabulary ({len(semantics)} labels)"
            )


def load_shapes(
    root: str | os.PathLike,
    category: str,
    split: str,
    semantics: Semantics,
    clean: bool = True,
    max_children: int = MAX_CHILDREN,
) -> list[Shape]:
    """Read and check every shape of one split list (in list order)."""
    path = split_list_path(root, category, split, clean)
    if not path.is_file():
        raise DatasetError(f"split list {path} does not exist")
    names = read_split_list(path)
    if not names:
        raise DatasetError(f"split {split!r} of {category} is empty ({path})")
    shapes = []
    for name in names:
        json_path = hier_dir(root, category) / f"{name}.json"
        try:
            shape = read_shape_json(json_path, category=category)
        except (StructureNetFormatError, HierarchyError) as exc:
            raise DatasetError(f"shape {name} ({json_path}): {exc}") from None
        check_shape(shape, semantics, max_children)
        shapes.append(shape)
    return shapes


# ---------------------------------------------------------------------------
# Per-shape arrays


@dataclass(frozen=True)
class ShapeArrays:
    """One tree as arrays over its N nodes in preorder.

    ``boxes`` (N, 10) float32 quaternion boxes; ``labels`` (N,) vocabulary indices;
    ``parent`` (N,) (-1 at the root); ``slot`` (N,) index among the parent's children;
    ``size`` (N,) subtree node count (a subtree is the id range [i, i + size)); ``depth``
    (N,); ``leaf`` (N,) bool; ``edges`` (E, 4): parent id, child a, child b, type index.
    """

    name: str
    boxes: np.ndarray
    labels: np.ndarray
    parent: np.ndarray
    slot: np.ndarray
    size: np.ndarray
    depth: np.ndarray
    leaf: np.ndarray
    edges: np.ndarray


def shape_arrays(shape: Shape, semantics: Semantics) -> ShapeArrays:
    parts = shape.parts()
    n = len(parts)
    parent = np.full(n, -1, dtype=np.int64)
    slot = np.zeros(n, dtype=np.int64)
    depth = np.zeros(n, dtype=np.int64)
    edges = []
    for part in parts:
        for k, child in enumerate(part.children):
            parent[child.id], slot[child.id] = part.id, k
            depth[child.id] = depth[part.id] + 1
        for e in part.edges:
            edges.append((part.id, e.part_a, e.part_b, EDGE_TYPES.index(e.type)))
    size = np.ones(n, dtype=np.int64)
    for i in range(n - 1, 0, -1):
        size[parent[i]] += size[i]
    return ShapeArrays(
        name=shape.name,
        boxes=np.stack([p.box.to_quat10() for p in parts]).astype(np.float32),
        labels=np.array([semantics.index(p.full_label) for p in parts], dtype=np.int64),
        parent=parent,
        slot=slot,
        size=size,
        depth=depth,
        leaf=np.array([p.is_leaf for p in parts]),
        edges=np.array(edges, dtype=np.int64).reshape(-1, 4),
    )


# ---------------------------------------------------------------------------
# Batches


def _move(value, device, dtype):
    if not isinstance(value, Tensor):
        return value
    if dtype is not None and value.is_floating_point():
        return value.to(device=device, dtype=dtype)
    return value.to(device)


class _Tensors:
    def to(self, device: torch.device | str, dtype: torch.dtype | None = None):
        """A copy on ``device``; floating tensors cast to ``dtype`` when given."""
        values = {
            f.name: _move(getattr(self, f.name), device, dtype) for f in dataclasses.fields(self)
        }
        return type(self)(**values)


@dataclass
class Level(_Tensors):
    """The child graphs of all internal nodes at one depth of a batch (G graphs, M children
    packed graph after graph, E relation edges stored once each)."""

    parent_node: Tensor  # (G,) batch node index of each parent
    parent_shape: Tensor  # (G,) shape index
    parent_label: Tensor  # (G,) label index
    parent_pos: Tensor  # (G,) position of the parent in the previous level's children (-1 at 0)
    child_node: Tensor  # (M,) batch node index
    child_graph: Tensor  # (M,) graph index within the level
    child_slot: Tensor  # (M,) index among the parent's children
    child_label: Tensor  # (M,)
    child_box: Tensor  # (M, 10)
    child_leaf: Tensor  # (M,) bool
    edge_graph: Tensor  # (E,)
    edge_a: Tensor  # (E,) position of child a in this level's child list
    edge_b: Tensor  # (E,)
    edge_type: Tensor  # (E,)

    @property
    def num_graphs(self) -> int:
        return int(self.parent_node.shape[0])


@dataclass
class Relations(_Tensors):
    """Relation edges with the node pairs of their two subtrees, for structure consistency.

    ``edge_shape`` (R,), ``edge_type`` (R,), ``edge_from`` / ``edge_to`` (R,) batch node
    indices of the related children; ``pairs`` (P, 3): relation, node in the from-subtree,
    node in the to-subtree (all subtree nodes for symmetries, only leaves for adjacency).
    """

    edge_shape: Tensor
    edge_type: Tensor
    edge_from: Tensor
    edge_to: Tensor
    pairs: Tensor


@dataclass
class TreeBatch(_Tensors):
    """B trees flattened into N nodes (shape after shape, preorder), grouped by depth."""

    names: list[str]
    node_shape: Tensor  # (N,)
    boxes: Tensor  # (N, 10)
    labels: Tensor  # (N,)
    leaf: Tensor  # (N,) bool
    root_node: Tensor  # (B,)
    levels: list[Level]
    sym: Relations
    adj: Relations

    @property
    def num_shapes(self) -> int:
        return len(self.names)

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> TreeBatch:
        moved = super().to(device, dtype)
        moved.levels = [level.to(device, dtype) for level in self.levels]
        moved.sym, moved.adj = self.sym.to(device, dtype), self.adj.to(device, dtype)
        return moved


def _long(values) -> Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.int64).reshape(-1))


def _relations(items: list[tuple[int, int, int, int, np.ndarray, np.ndarray]]) -> Relations:
    pairs = []
    for r, (_, _, _, _, a_nodes, b_nodes) in enumerate(items):
        ai, bi = np.meshgrid(a_nodes, b_nodes, indexing="ij")
        pairs.append(np.stack([np.full(ai.size, r), ai.ravel(), bi.ravel()], axis=1))
    return Relations(
        edge_shape=_long([it[0] for it in items]),
        edge_type=_long([it[1] for it in items]),
        edge_from=_long([it[2] for it in items]),
        edge_to=_long([it[3] for it in items]),
        pairs=torch.as_tensor(
            np.concatenate(pairs).astype(np.int64) if pairs else np.zeros((0, 3), np.int64)
        ),
    )


def collate(trees: Sequence[ShapeArrays]) -> TreeBatch:
    """Flatten per-shape arrays into one :class:`TreeBatch` (pure bookkeeping, numpy)."""
    offsets = np.cumsum([0] + [len(t.labels) for t in trees])
    boxes = np.concatenate([t.boxes for t in trees])
    labels = np.concatenate([t.labels for t in trees])
    leaf = np.concatenate([t.leaf for t in trees])
    node_shape = np.concatenate([np.full(len(t.labels), s) for s, t in enumerate(trees)])
    depth = np.concatenate([t.depth for t in trees])
    parent = np.concatenate(
        [np.where(t.parent >= 0, t.parent + o, -1) for t, o in zip(trees, offsets, strict=False)]
    )
    slot = np.concatenate([t.slot for t in trees])

    levels: list[Level] = []
    prev_pos: dict[int, int] = {}
    max_depth = int(depth.max()) if len(depth) else 0
    for d in range(max_depth):
        parents = np.nonzero((depth == d) & ~leaf)[0]
        graph_of = {int(p): g for g, p in enumerate(parents)}
        children = np.nonzero(depth == d + 1)[0]
        # Graph-major order: sort children by (graph, slot); preorder alone interleaves.
        child_graph = np.array([graph_of[int(parent[c])] for c in children], dtype=np.int64)
        order = np.lexsort((slot[children], child_graph))
        children, child_graph = children[order], child_graph[order]
        pos = {int(c): i for i, c in enumerate(children)}
        e_graph, e_a, e_b, e_type = [], [], [], []
        for s, t in enumerate(trees):
            for p, a, b, typ in t.edges:
                node = int(p + offsets[s])
                if node in graph_of:
                    kids = np.nonzero(parent[children] == node)[0]
                    e_graph.append(graph_of[node])
                    e_a.append(kids[a])
                    e_b.append(kids[b])
                    e_type.append(typ)
        levels.append(
            Level(
                parent_node=_long(parents),
                parent_shape=_long(node_shape[parents]),
                parent_label=_long(labels[parents]),
                parent_pos=_long([prev_pos[int(p)] if d else -1 for p in parents]),
                child_node=_long(children),
                child_graph=_long(child_graph),
                child_slot=_long(slot[children]),
                child_label=_long(labels[children]),
                child_box=torch.as_tensor(boxes[children]),
                child_leaf=torch.as_tensor(leaf[children]),
                edge_graph=_long(e_graph),
                edge_a=_long(e_a),
                edge_b=_long(e_b),
                edge_type=_long(e_type),
            )
        )
        prev_pos = pos

    sym, adj = [], []
    for s, t in enumerate(trees):
        o = offsets[s]
        for p, a, b, typ in t.edges:
            kids = np.nonzero(t.parent == p)[0]  # preorder = slot order
            na, nb = int(kids[a]), int(kids[b])
            a_nodes = np.arange(na, na + t.size[na])
            b_nodes = np.arange(nb, nb + t.size[nb])
            if EDGE_TYPES[typ] == "ADJ":
                a_nodes, b_nodes = a_nodes[t.leaf[a_nodes]], b_nodes[t.leaf[b_nodes]]
                adj.append((s, typ, na + o, nb + o, a_nodes + o, b_nodes + o))
            else:
                sym.append((s, typ, na + o, nb + o, a_nodes + o, b_nodes + o))

    return TreeBatch(
        names=[t.name for t in trees],
        node_shape=_long(node_shape),
        boxes=torch.as_tensor(boxes),
        labels=_long(labels),
        leaf=torch.as_tensor(leaf),
        root_node=_long(offsets[:-1]),
        levels=levels,
        sym=_relations(sym),
        adj=_relations(adj),
    )


class ShapeDataset:
    """Shapes of one split with their arrays, batched on demand."""

    def __init__(self, shapes: Sequence[Shape], semantics: Semantics) -> None:
        self.shapes = list(shapes)
        self.semantics = semantics
        self.arrays = [shape_arrays(s, semantics) for s in self.shapes]

    def __len__(self) -> int:
        return len(self.shapes)

    def batch(self, indices: Sequence[int]) -> TreeBatch:
        return collate([self.arrays[i] for i in indices])

    @classmethod
    def from_split(
        cls,
        root: str | os.PathLike,
        category: str,
        split: str,
        semantics: Semantics,
        clean: bool = True,
    ) -> ShapeDataset:
        return cls(load_shapes(Path(root), category, split, semantics, clean), semantics)
