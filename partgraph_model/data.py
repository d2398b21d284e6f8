"""Dataset loading and batching of part trees for the hierarchical VAE.

A dataset is the StructureNet layout (docs/format.md section 2): ``<root>/<cat>_hier/*.json``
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

from partgraph.errors import PartgraphError
from partgraph.hierarchy import EDGE_TYPES, MAX_CHILDREN, HierarchyError, Shape
from partgraph.io.semantics import Semantics, SemanticsError, bundled_semantics, read_semantics
from partgraph.io.structurenet import (
    StructureNetFormatError,
    hier_dir,
    read_shape_json,
    read_split_list,
    semantics_path,
    split_list_path,
)


class DatasetError(PartgraphError, ValueError):
    """A dataset cannot be trained on; the message names the shape, the part and the reason."""


# ---------------------------------------------------------------------------
# Loading and checking


def find_semantics(root: str | os.PathLike, category: str) -> Semantics:
    """``<root>/<cat>_hier/semantics.txt``, else the bundled vocabulary, else DatasetError."""
    path = semantics_path(root, category)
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

    ``geometry`` (N, D) float32 part geometry rows: quaternion boxes (D = 10) as read,
    point clouds (D = 3P, or 3P + F with cached features) for a point-cloud model;
    ``labels`` (N,) vocabulary indices;
    ``parent`` (N,) (-1 at the root); ``slot`` (N,) index among the parent's children;
    ``size`` (N,) subtree node count (a subtree is the id range [i, i + size)); ``depth``
    (N,); ``leaf`` (N,) bool; ``edges`` (E, 4): parent id, child a, child b, type index;
    ``edge_nodes`` (E, 2): node ids of children a and b; ``edge_pairs`` (P, 3): edge index,
    node of a's subtree, node of b's subtree (every subtree node for symmetries, leaves
    only for adjacency: the node pairs of the structure-consistency terms).
    """

    name: str
    geometry: np.ndarray
    labels: np.ndarray
    parent: np.ndarray
    slot: np.ndarray
    size: np.ndarray
    depth: np.ndarray
    leaf: np.ndarray
    edges: np.ndarray
    edge_nodes: np.ndarray
    edge_pairs: np.ndarray


def _edge_pairs(edge_nodes, edges, size, leaf) -> np.ndarray:
    pairs = [np.zeros((0, 3), dtype=np.int64)]
    for r, ((na, nb), typ) in enumerate(zip(edge_nodes, edges[:, 3], strict=True)):
        a_nodes = np.arange(na, na + size[na])
        b_nodes = np.arange(nb, nb + size[nb])
        if EDGE_TYPES[typ] == "ADJ":
            a_nodes, b_nodes = a_nodes[leaf[a_nodes]], b_nodes[leaf[b_nodes]]
        ai, bi = np.meshgrid(a_nodes, b_nodes, indexing="ij")
        pairs.append(np.stack([np.full(ai.size, r), ai.ravel(), bi.ravel()], axis=1))
    return np.concatenate(pairs).astype(np.int64)


def shape_arrays(shape: Shape, semantics: Semantics) -> ShapeArrays:
    parts = shape.parts()
    n = len(parts)
    parent = np.full(n, -1, dtype=np.int64)
    slot = np.zeros(n, dtype=np.int64)
    depth = np.zeros(n, dtype=np.int64)
    edges, edge_nodes = [], []
    for part in parts:
        for k, child in enumerate(part.children):
            parent[child.id], slot[child.id] = part.id, k
            depth[child.id] = depth[part.id] + 1
        for e in part.edges:
            edges.append((part.id, e.part_a, e.part_b, EDGE_TYPES.index(e.type)))
            edge_nodes.append((part.children[e.part_a].id, part.children[e.part_b].id))
    size = np.ones(n, dtype=np.int64)
    for i in range(n - 1, 0, -1):
        size[parent[i]] += size[i]
    edges_np = np.array(edges, dtype=np.int64).reshape(-1, 4)
    edge_nodes_np = np.array(edge_nodes, dtype=np.int64).reshape(-1, 2)
    leaf = np.array([p.is_leaf for p in parts])
    return ShapeArrays(
        name=shape.name,
        geometry=np.stack([p.box.to_quat10() for p in parts]).astype(np.float32),
        labels=np.array([semantics.index(p.full_label) for p in parts], dtype=np.int64),
        parent=parent,
        slot=slot,
        size=size,
        depth=depth,
        leaf=leaf,
        edges=edges_np,
        edge_nodes=edge_nodes_np,
        edge_pairs=_edge_pairs(edge_nodes_np, edges_np, size, leaf),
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
    child_geometry: Tensor  # (M, D) part geometry rows (see ShapeArrays.geometry)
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
    geometry: Tensor  # (N, D) part geometry rows (see ShapeArrays.geometry)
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


def _relations(
    edge_shape: np.ndarray,
    edges: np.ndarray,
    nodes: np.ndarray,
    pairs: np.ndarray,
    keep: np.ndarray,
) -> Relations:
    """The relations selected by ``keep`` (E,) bool, renumbered 0..R-1, with their pairs."""
    new_index = np.cumsum(keep) - 1
    pairs = pairs[keep[pairs[:, 0]]]
    return Relations(
        edge_shape=_long(edge_shape[keep]),
        edge_type=_long(edges[keep, 3]),
        edge_from=_long(nodes[keep, 0]),
        edge_to=_long(nodes[keep, 1]),
        pairs=torch.as_tensor(
            np.stack([new_index[pairs[:, 0]], pairs[:, 1], pairs[:, 2]], axis=1).reshape(-1, 3)
        ),
    )


def collate(trees: Sequence[ShapeArrays]) -> TreeBatch:
    """Flatten per-shape arrays into one :class:`TreeBatch` (pure bookkeeping, numpy)."""
    sizes = [len(t.labels) for t in trees]
    offsets = np.cumsum([0] + sizes)
    geometry = np.concatenate([t.geometry for t in trees])
    labels = np.concatenate([t.labels for t in trees])
    leaf = np.concatenate([t.leaf for t in trees])
    node_shape = np.repeat(np.arange(len(trees)), sizes)
    depth = np.concatenate([t.depth for t in trees])
    parent = np.concatenate(
        [np.where(t.parent >= 0, t.parent + o, -1) for t, o in zip(trees, offsets, strict=False)]
    )
    slot = np.concatenate([t.slot for t in trees])
    # Edges of the whole batch in batch node ids; edge e of shape s is row e + edge offset.
    edge_counts = [len(t.edges) for t in trees]
    edge_offsets = np.cumsum([0] + edge_counts)
    edge_shape = np.repeat(np.arange(len(trees)), edge_counts)
    edges = np.concatenate([t.edges for t in trees]).reshape(-1, 4)
    node_off = offsets[:-1][edge_shape]
    edge_parent = edges[:, 0] + node_off
    edge_nodes = np.concatenate([t.edge_nodes for t in trees]).reshape(-1, 2) + node_off[:, None]
    pairs = np.concatenate(
        [t.edge_pairs + [eo, o, o] for t, eo, o in zip(trees, edge_offsets, offsets, strict=False)]
    ).reshape(-1, 3)

    levels: list[Level] = []
    graph_of = np.full(len(labels), -1, dtype=np.int64)
    pos = np.full(len(labels), -1, dtype=np.int64)
    prev_pos = pos.copy()
    max_depth = int(depth.max()) if len(depth) else 0
    for d in range(max_depth):
        parents = np.flatnonzero((depth == d) & ~leaf)
        graph_of[parents] = np.arange(len(parents))
        children = np.flatnonzero(depth == d + 1)
        child_graph = graph_of[parent[children]]
        # Graph-major order: sort children by (graph, slot); preorder alone interleaves.
        order = np.lexsort((slot[children], child_graph))
        children, child_graph = children[order], child_graph[order]
        pos[children] = np.arange(len(children))
        here = np.flatnonzero(depth[edge_parent] == d)
        levels.append(
            Level(
                parent_node=_long(parents),
                parent_shape=_long(node_shape[parents]),
                parent_label=_long(labels[parents]),
                parent_pos=_long(prev_pos[parents] if d else np.full(len(parents), -1)),
                child_node=_long(children),
                child_graph=_long(child_graph),
                child_slot=_long(slot[children]),
                child_label=_long(labels[children]),
                child_geometry=torch.as_tensor(geometry[children]),
                child_leaf=torch.as_tensor(leaf[children]),
                edge_graph=_long(graph_of[edge_parent[here]]),
                edge_a=_long(pos[edge_nodes[here, 0]]),
                edge_b=_long(pos[edge_nodes[here, 1]]),
                edge_type=_long(edges[here, 3]),
            )
        )
        prev_pos = pos.copy()

    is_adj = edges[:, 3] == EDGE_TYPES.index("ADJ")
    return TreeBatch(
        names=[t.name for t in trees],
        node_shape=_long(node_shape),
        geometry=torch.as_tensor(geometry),
        labels=_long(labels),
        leaf=torch.as_tensor(leaf),
        root_node=_long(offsets[:-1]),
        levels=levels,
        sym=_relations(edge_shape, edges, edge_nodes, pairs, ~is_adj),
        adj=_relations(edge_shape, edges, edge_nodes, pairs, is_adj),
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
