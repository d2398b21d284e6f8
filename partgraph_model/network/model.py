"""The hierarchical graph VAE on box geometry (StructureNet, SIGGRAPH Asia 2019).

:class:`StructureNetVAE` encodes part trees bottom-up and decodes them top-down. Training
(:meth:`StructureNetVAE.losses`) is *batched across shapes*: the child graphs at one depth
of every shape in a :class:`~partgraph_model.data.TreeBatch` go through each layer, the
matching and the losses together. :mod:`partgraph_model.testing.reference` computes the same
losses one shape and one node at a time; the two agree to float tolerance.

Public API (used by eval and interpolation):

* ``encode(shapes) -> (mu, logvar)`` and ``encode_batch(batch)``;
* ``decode(z) -> list[Shape]``;
* ``losses(batch) -> dict[str, Tensor]`` (per-shape terms, see :class:`LossWeights`);
* part geometry is pluggable: ``geometry_encoder`` ((..., D) part geometry -> (..., F)) and
  ``geometry_decoder`` ((..., F) -> (..., D)) plus the geometry hooks ``shape_arrays``,
  ``geometry_loss``, ``match_cost``, ``unused_geometry_loss``, ``relation_boxes`` and
  ``set_part_geometry``. For boxes D = 10; a subclass (point clouds, D = 3P) overrides
  the modules and hooks and everything else (batching, matching, losses, decoding) is
  shared.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from partgraph.hierarchy import EDGE_TYPES, MAX_CHILDREN, Box, Edge, Part, Shape
from partgraph.io.semantics import Semantics
from partgraph_model.data import ShapeArrays, TreeBatch, collate, shape_arrays
from partgraph_model.network.decoder import (
    BoxDecoder,
    ChildGraphDecoder,
    LatentDecoder,
    LeafClassifier,
)
from partgraph_model.network.encoder import BoxEncoder, ChildGraphEncoder, LatentEncoder
from partgraph_model.network.losses import (
    LossWeights,
    adjacency_loss,
    edge_loss,
    exists_loss,
    kl_loss,
    leaf_loss,
    semantic_loss,
    symmetry_loss,
    unused_box_loss,
)
from partgraph_model.network.matching import assign_rows
from partgraph_model.ops.boxes import (
    CubeSamples,
    box_distance,
    box_distance_matrix,
    orientation_loss,
    relation_params,
    unit_cube_samples,
)

FeatureHook = Callable[[Tensor, Tensor], Tensor]
"""``(features (K, F), batch node indices (K,)) -> (K, F)``: see ``encode_batch``."""

LOSS_NAMES = tuple(LossWeights.names())


@dataclass
class ModelConfig:
    """Everything needed to rebuild a model (saved as JSON beside its weights).

    The sizes and options have their only defaults here; a training run's
    ``TrainConfig.model`` holds them before the vocabulary (``category``, ``labels``,
    ``label_types``) is known from the dataset."""

    category: str = ""
    labels: list[str] = field(default_factory=list)
    label_types: list[str] = field(default_factory=list)
    feature: int = 256
    hidden: int = 256
    latent: int = 256
    max_children: int = MAX_CHILDREN
    iterations: int = 2
    variational: bool = True
    max_depth: int = 10
    cube_per_side: int = 2
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_semantics(cls, semantics: Semantics, **kwargs) -> ModelConfig:
        return cls(semantics.category, list(semantics.paths), list(semantics.types), **kwargs)

    def with_semantics(self, semantics: Semantics) -> ModelConfig:
        """This configuration with ``semantics``' vocabulary."""
        return replace(
            self,
            category=semantics.category,
            labels=list(semantics.paths),
            label_types=list(semantics.types),
        )

    def semantics(self) -> Semantics:
        return Semantics(self.category, tuple(self.labels), tuple(self.label_types))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, raw: dict) -> ModelConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(raw) - known
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}")
        return cls(**raw)


def valid_children_matrix(semantics: Semantics) -> Tensor:
    """(L, L) bool: [p, c] when label c is a child of label p in the vocabulary."""
    out = torch.zeros(len(semantics), len(semantics), dtype=torch.bool)
    for p, path in enumerate(semantics.paths):
        for child in semantics.children_of(path):
            out[p, semantics.index(child)] = True
    return out


class StructureNetVAE(nn.Module):
    """Box-geometry hierarchical graph VAE (or autoencoder with ``variational=False``)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.semantics = c.semantics()
        n_labels = len(c.labels)
        roots = [i for i, p in enumerate(c.labels) if "/" not in p]
        if not roots:
            raise ValueError(f"{c.category}: the vocabulary has no root label")
        self.root_label = roots[0]
        self.geometry_encoder = BoxEncoder(c.feature)
        self.child_encoder = ChildGraphEncoder(
            c.feature, c.hidden, n_labels, c.max_children, c.iterations
        )
        self.latent_encoder = LatentEncoder(c.feature, c.hidden, c.latent)
        self.latent_decoder = LatentDecoder(c.latent, c.hidden, c.feature)
        self.child_decoder = ChildGraphDecoder(
            c.feature, c.hidden, n_labels, c.max_children, c.iterations
        )
        self.geometry_decoder = BoxDecoder(c.feature, c.hidden)
        self.leaf_classifier = LeafClassifier(c.feature, c.hidden)
        self.register_buffer("valid_child", valid_children_matrix(self.semantics), False)
        cube = unit_cube_samples(c.cube_per_side)
        self.register_buffer("cube_points", cube.points, False)
        self.register_buffer("cube_axis", cube.axis, False)

    # -- helpers -------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        return self.cube_points.device

    @property
    def cube(self) -> CubeSamples:
        return CubeSamples(self.cube_points, self.cube_axis)

    @property
    def num_labels(self) -> int:
        return len(self.config.labels)

    def shape_arrays(self, shapes: Sequence[Shape]) -> list[ShapeArrays]:
        return [shape_arrays(s, self.semantics) for s in shapes]

    # -- geometry hooks (overridden by other part geometries) ------------------

    def geometry_loss(self, pred: Tensor, gt: Tensor) -> dict[str, Tensor]:
        """Per-part geometry losses: box distance and orientation, (M, 10) -> (M,) each."""
        return {"box": box_distance(pred, gt, self.cube), "orient": orientation_loss(pred, gt)}

    def match_cost(self, gt: Tensor, pred: Tensor) -> Tensor:
        """Matching cost of (M, D) ground-truth children against the (M, n, D) slots of
        their graphs -> (M, n), without gradients: the box distance."""
        return box_distance_matrix(gt, pred, self.cube)

    def unused_geometry_loss(self, slot_out: Tensor, used: Tensor) -> Tensor:
        """(G, n, D) slot outputs, (G, n) matched -> (G,): unmatched boxes shrink to 0."""
        return unused_box_loss(slot_out, used)

    def relation_boxes(self, out: Tensor) -> Tensor:
        """(..., D) decoded part geometry -> (..., 10) boxes for structure consistency and
        edge params (the boxes themselves here)."""
        return out

    def set_part_geometry(self, part: Part, out: np.ndarray) -> None:
        """Store a decoded part's geometry (D,) on ``part`` (its box here)."""
        part.box = Box.from_quat10(out)

    # -- encoder -------------------------------------------------------------

    def encode_batch(
        self, batch: TreeBatch, feature_hook: FeatureHook | None = None
    ) -> tuple[Tensor, Tensor]:
        """Bottom-up over the levels of a batch -> (mu, logvar), each (B, Z).

        ``feature_hook(features (K, F), node_ids (K,)) -> (K, F)``, when given, sees (and
        may replace) every node's subtree feature before it is used; nodes are indexed in the
        batch (for a batch of one shape: its preorder ids). Partial interpolation uses it
        to swap one part's feature.
        """
        below = None  # parent features of the level below
        for depth in reversed(range(len(batch.levels))):
            lv = batch.levels[depth]
            feats = self.geometry_encoder(lv.child_geometry)
            if below is not None:
                feats = feats.index_copy(0, batch.levels[depth + 1].parent_pos, below)
            if feature_hook is not None:
                feats = feature_hook(feats, lv.child_node)
            onehot = F.one_hot(lv.child_label, self.num_labels).to(feats.dtype)
            src = torch.cat([lv.edge_a, lv.edge_b])
            dst = torch.cat([lv.edge_b, lv.edge_a])
            types = torch.cat([lv.edge_type, lv.edge_type])
            below = self.child_encoder(
                feats, onehot, lv.child_graph, lv.child_slot, lv.num_graphs, src, dst, types
            )
        root = self.geometry_encoder(batch.geometry[batch.root_node])
        if below is not None:
            root = root.index_copy(0, batch.levels[0].parent_shape, below)
        if feature_hook is not None:
            root = feature_hook(root, batch.root_node)
        return self.latent_encoder(root)

    def encode(self, shapes: Sequence[Shape]) -> tuple[Tensor, Tensor]:
        """Shapes (labels in the model's vocabulary, boxes on every part) -> (mu, logvar)."""
        batch = collate(self.shape_arrays(shapes)).to(self.device)
        return self.encode_batch(batch)

    def sample_latent(self, mu: Tensor, logvar: Tensor, eps: Tensor | None = None) -> Tensor:
        """Reparameterised z (mu itself for an autoencoder)."""
        if not self.config.variational:
            return mu
        if eps is None:
            eps = torch.randn_like(mu)
        return mu + torch.exp(0.5 * logvar) * eps

    # -- training losses -----------------------------------------------------

    def losses(self, batch: TreeBatch, eps: Tensor | None = None) -> dict[str, Tensor]:
        """Per-shape unweighted loss terms (B,) named as :class:`LossWeights` fields.
        ``eps`` (B, Z): the reparameterisation noise (drawn when None)."""
        b = batch.num_shapes
        mu, logvar = self.encode_batch(batch)
        z = self.sample_latent(mu, logvar, eps)
        out = {name: mu.new_zeros(b) for name in LOSS_NAMES}
        if self.config.variational:
            out["kl"] = kl_loss(mu, logvar)
        root_feat = self.latent_decoder(z)
        root_box = self.geometry_decoder(root_feat)
        root_gt = batch.geometry[batch.root_node]
        for name, value in self.geometry_loss(root_box, root_gt).items():
            out[name] = out[name] + value
        out["leaf"] = out["leaf"] + leaf_loss(
            self.leaf_classifier(root_feat), batch.leaf[batch.root_node]
        )
        nodes, boxes = [batch.root_node], [root_box]
        matched_feats = root_feat
        for depth, lv in enumerate(batch.levels):
            parent = matched_feats[lv.parent_shape if depth == 0 else lv.parent_pos]
            terms, matched_feats, matched_boxes = self._level_losses(lv, parent)
            for name, value, per_child in terms:
                index = lv.parent_shape[lv.child_graph] if per_child else lv.parent_shape
                out[name] = out[name].index_add(0, index, value)
            nodes.append(lv.child_node)
            boxes.append(matched_boxes)
        pred = torch.cat(boxes)[torch.argsort(torch.cat(nodes))]  # (N, 10) by batch node
        pred = self.relation_boxes(pred)
        out["sym"] = symmetry_loss(pred, batch.sym, self.cube, b)
        out["adj"] = adjacency_loss(pred, batch.adj, self.cube, b)
        return out

    def _level_losses(self, lv, parent: Tensor):
        """Decode, match and score the child graphs of one level. Returns the loss terms
        [(name, values, per child (else per graph))] and the matched children's features
        and boxes."""
        graphs = self.child_decoder(parent)
        slot_boxes = self.geometry_decoder(graphs.feats)  # (G, n, 10)
        g = lv.child_graph
        slot = assign_rows(self.match_cost(lv.child_geometry, slot_boxes[g].detach()), g)
        feats, boxes = graphs.feats[g, slot], slot_boxes[g, slot]
        used = torch.zeros_like(graphs.exists_logits).index_put((g, slot), boxes.new_ones(()))
        edges = torch.zeros_like(graphs.edge_logits)
        if lv.edge_graph.numel():
            sa, sb = slot[lv.edge_a], slot[lv.edge_b]
            one = boxes.new_ones(())
            edges = edges.index_put((lv.edge_graph, sa, sb, lv.edge_type), one)
            edges = edges.index_put((lv.edge_graph, sb, sa, lv.edge_type), one)
        geometry = self.geometry_loss(boxes, lv.child_geometry)
        valid = self.valid_child[lv.parent_label[g]]
        terms = [
            ("box", geometry["box"], True),
            ("box", self.unused_geometry_loss(slot_boxes, used), False),
            ("orient", geometry["orient"], True),
            ("exists", exists_loss(graphs.exists_logits, used), False),
            ("edge", edge_loss(graphs.edge_logits, edges), False),
            ("semantic", semantic_loss(graphs.label_logits[g, slot], lv.child_label, valid), True),
            ("leaf", leaf_loss(self.leaf_classifier(feats), lv.child_leaf), True),
        ]
        return terms, feats, boxes

    def total_loss(self, losses: dict[str, Tensor], weights: LossWeights) -> Tensor:
        return weights.total(losses)

    # -- decoding ------------------------------------------------------------

    @torch.no_grad()
    def decode(self, z: Tensor, names: Sequence[str] | None = None) -> list[Shape]:
        """Codes (B, Z) -> B decoded shapes (boxes on every part, labels in the vocabulary,
        relation edges with their params computed from the decoded boxes)."""
        z = z.to(self.device)
        b = z.shape[0]
        feats = self.latent_decoder(z)
        root_boxes = self.geometry_decoder(feats).cpu().double().numpy()
        root_leaf = (self.leaf_classifier(feats) > 0).cpu().numpy()
        labels = self.config.labels
        has_children = self.valid_child.any(dim=1).cpu().numpy()
        roots = [Part(label=labels[self.root_label]) for _ in range(b)]
        for root, geometry in zip(roots, root_boxes, strict=True):
            self.set_part_geometry(root, geometry)
        frontier = [
            (roots[i], i, self.root_label)
            for i in range(b)
            if not root_leaf[i] and has_children[self.root_label]
        ]
        rows = feats
        for depth in range(1, self.config.max_depth):
            if not frontier:
                break
            frontier, rows = self._decode_level(frontier, rows, depth, has_children)
        names = list(names) if names is not None else [f"sample_{i:04d}" for i in range(b)]
        return [
            Shape(root, anno_id=name, category=self.config.category)
            for root, name in zip(roots, names, strict=True)
        ]

    def _decode_level(self, frontier, rows: Tensor, depth: int, has_children: np.ndarray):
        parent_rows = torch.tensor([f[1] for f in frontier], device=self.device)
        parent_labels = torch.tensor([f[2] for f in frontier], device=self.device)
        graphs = self.child_decoder(rows[parent_rows])
        boxes = self.geometry_decoder(graphs.feats)  # (G, n, 10)
        leaf = self.leaf_classifier(graphs.feats) > 0
        valid = self.valid_child[parent_labels][:, None, :]
        label = graphs.label_logits.masked_fill(~valid, float("-inf")).argmax(-1)
        exists = graphs.exists_logits > 0
        sym_logits = (graphs.edge_logits + graphs.edge_logits.transpose(1, 2)) / 2
        n = self.config.max_children
        child_feats = graphs.feats.reshape(-1, graphs.feats.shape[-1])
        exists_np, label_np, leaf_np = exists.cpu().numpy(), label.cpu().numpy(), leaf.cpu().numpy()
        boxes_np = boxes.cpu().double().numpy()
        edge_on = sym_logits.cpu().numpy() > 0
        pending = []  # (part, g, a_slot, b_slot, type)
        next_frontier = []
        for g, (part, _, _) in enumerate(frontier):
            slots = np.flatnonzero(exists_np[g])
            for k in slots:
                lab = int(label_np[g, k])
                child = Part(label=self.config.labels[lab].rsplit("/", 1)[-1])
                self.set_part_geometry(child, boxes_np[g, k])
                part.children.append(child)
                if not leaf_np[g, k] and has_children[lab] and depth + 1 < self.config.max_depth:
                    next_frontier.append((child, g * n + int(k), lab))
            for ia, a in enumerate(slots):
                for ib in range(ia + 1, len(slots)):
                    for t in np.flatnonzero(edge_on[g, a, slots[ib]]):
                        pending.append((part, g, int(a), int(slots[ib]), ia, ib, int(t)))
        if pending:
            idx_a = torch.tensor([p[1] * n + p[2] for p in pending], device=self.device)
            idx_b = torch.tensor([p[1] * n + p[3] for p in pending], device=self.device)
            types = torch.tensor([p[6] for p in pending], device=self.device)
            flat = self.relation_boxes(boxes.reshape(-1, boxes.shape[-1]))
            params = relation_params(flat[idx_a], flat[idx_b], types, self.cube)
            for (part, _, _, _, ia, ib, t), (prm, dist) in zip(pending, params, strict=True):
                part.edges.append(Edge(ia, ib, EDGE_TYPES[t], prm, dist))
        return next_frontier, child_feats
