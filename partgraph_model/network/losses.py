"""The training losses and their weights (StructureNet's box model).

Each function returns one value per graph, node or relation; the model sums them into
one value per shape, and the total is the weighted sum averaged over the batch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import torch
import torch.nn.functional as F
from torch import Tensor

from partgraph_model.data import Relations
from partgraph_model.ops.boxes import (
    CubeSamples,
    apply_transform,
    box_points,
    sym_transform,
)
from partgraph_model.ops.nearest import squared_distances

UNUSED_BOX_WEIGHT = 0.01
"""Weight of the pull of unmatched slots' box sizes to zero (added to the box loss)."""


@dataclass
class LossWeights:
    """Weights of the loss terms (StructureNet's defaults)."""

    box: float = 20.0
    orient: float = 10.0
    exists: float = 1.0
    edge: float = 1.0
    semantic: float = 0.1
    leaf: float = 1.0
    sym: float = 1.0
    adj: float = 1.0
    kl: float = 0.05

    @classmethod
    def names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def total(self, losses: dict[str, Tensor]) -> Tensor:
        """Weighted sum of per-shape losses (B,) averaged over the batch -> scalar."""
        return sum(getattr(self, name) * losses[name] for name in self.names()).mean()


def exists_loss(logits: Tensor, target: Tensor) -> Tensor:
    """(G, n) logits and 0/1 targets -> (G,) summed BCE."""
    return F.binary_cross_entropy_with_logits(logits, target, reduction="none").sum(-1)


def edge_loss(logits: Tensor, target: Tensor) -> Tensor:
    """(G, n, n, T) -> (G,) BCE summed, divided by n * T (so it compares with the
    per-child terms, as StructureNet rescales it)."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return bce.sum((1, 2, 3)) / (logits.shape[2] * logits.shape[3])


def semantic_loss(logits: Tensor, labels: Tensor, valid: Tensor) -> Tensor:
    """(M, L) logits, (M,) labels, (M, L) bool valid labels (children of the parent's
    label) -> (M,) cross-entropy over the valid labels only."""
    return F.cross_entropy(logits.masked_fill(~valid, float("-inf")), labels, reduction="none")


def leaf_loss(logits: Tensor, is_leaf: Tensor) -> Tensor:
    """(M,) logits, (M,) bool -> (M,) BCE."""
    return F.binary_cross_entropy_with_logits(logits, is_leaf.to(logits.dtype), reduction="none")


def unused_box_loss(boxes: Tensor, used: Tensor) -> Tensor:
    """(G, n, 10) slot boxes, (G, n) 0/1 matched -> (G,): squared sizes of unmatched slots,
    times :data:`UNUSED_BOX_WEIGHT`."""
    return ((boxes[..., 3:6] ** 2).sum(-1) * (1 - used)).sum(-1) * UNUSED_BOX_WEIGHT


def kl_loss(mu: Tensor, logvar: Tensor) -> Tensor:
    """(B, Z) -> (B,) KL divergence of N(mu, exp(logvar)) from N(0, I)."""
    return -0.5 * (1 + logvar - mu * mu - logvar.exp()).sum(-1)


def _argmin_by_key(values: Tensor, key: Tensor) -> tuple[Tensor, Tensor]:
    """For rows (P, ...) grouped by ``key`` (P,): the unique keys (K,), and for every key
    and trailing position the lowest row index holding the group's minimum (K, ...)."""
    uniq, inverse = torch.unique(key, return_inverse=True)
    shape = (uniq.shape[0], *values.shape[1:])
    index = inverse.view(-1, *([1] * (values.dim() - 1))).expand_as(values)
    best = values.new_full(shape, float("inf"))
    best = best.scatter_reduce(0, index, values, reduce="amin", include_self=False)
    rows = torch.arange(values.shape[0], device=values.device)
    rows = rows.view(-1, *([1] * (values.dim() - 1))).expand_as(values)
    candidate = torch.where(values <= best.gather(0, index), rows, values.shape[0])
    winner = torch.full(shape, values.shape[0], dtype=torch.long, device=values.device)
    winner = winner.scatter_reduce(0, index, candidate, reduce="amin", include_self=False)
    return uniq, winner


def _subtree_chamfer_half(
    pa: Tensor, pb: Tensor, relation: Tensor, node: Tensor, num_nodes: int, num_relations: int
) -> Tensor:
    """One half of the chamfer between two subtrees' samples, over box pairs.

    ``pa`` (P, S, 3): samples of the pair's first box, ``pb`` (P, S, 3) of its second box;
    ``relation`` / ``node`` (P,): the pair's relation and first box. For every sample of
    every first box: the squared distance to the nearest sample of any second box of the
    relation; averaged over all first-side samples of the relation -> (R,).
    """
    samples = pa.shape[1]
    with torch.no_grad():
        value, nearest = squared_distances(pa.detach(), pb.detach()).min(dim=-1)  # (P, S)
        keys, winner = _argmin_by_key(value, relation * num_nodes + node)  # (K, S)
        cols = torch.arange(samples, device=pa.device).expand_as(winner)
        near = nearest[winner, cols]
    diff = pa[winner, cols] - pb[winner, near]  # (K, S, 3), differentiable
    dist = (diff * diff).sum(-1)
    rel = torch.div(keys, num_nodes, rounding_mode="floor")
    total = pa.new_zeros(num_relations).index_add(0, rel, dist.sum(-1))
    count = pa.new_zeros(num_relations).index_add(
        0, rel, pa.new_full((keys.shape[0],), float(samples))
    )
    return total / count.clamp_min(1.0)


def symmetry_loss(boxes: Tensor, rel: Relations, cube: CubeSamples, num_shapes: int) -> Tensor:
    """Structure consistency of symmetry relations, subtree-wise -> (B,).

    ``boxes`` (N, 10) predicted box of every batch node. For a relation a -> b the
    transform is computed from the predicted boxes of a and b (held fixed); the loss is the
    squared chamfer (mean over samples, both directions) between the transformed samples of
    all boxes of a's subtree and those of b's subtree. Summed per shape.
    """
    out = boxes.new_zeros(num_shapes)
    if rel.edge_shape.numel() == 0:
        return out
    rot, trans = sym_transform(boxes[rel.edge_from], boxes[rel.edge_to], rel.edge_type)
    r, i, j = rel.pairs.unbind(1)
    pa = apply_transform(box_points(boxes[i], cube), rot[r], trans[r])
    pb = box_points(boxes[j], cube)
    n, num = boxes.shape[0], rel.edge_shape.shape[0]
    loss = _subtree_chamfer_half(pa, pb, r, i, n, num) + _subtree_chamfer_half(pb, pa, r, j, n, num)
    return out.index_add(0, rel.edge_shape, loss)


def adjacency_loss(boxes: Tensor, rel: Relations, cube: CubeSamples, num_shapes: int) -> Tensor:
    """Structure consistency of adjacency relations -> (B,): the smallest squared distance
    between samples of the leaf boxes of the two subtrees, summed per shape."""
    out = boxes.new_zeros(num_shapes)
    if rel.edge_shape.numel() == 0:
        return out
    r, i, j = rel.pairs.unbind(1)
    pa, pb = box_points(boxes[i], cube), box_points(boxes[j], cube)
    samples = pa.shape[1]
    with torch.no_grad():
        flat = squared_distances(pa.detach(), pb.detach()).flatten(1)  # (P, S * S)
        value, where = flat.min(dim=-1)
        _, winner = _argmin_by_key(value, r)  # (R,): relations are 0..R-1, all present
        near = where[winner]
    rows = torch.div(near, samples, rounding_mode="floor")
    diff = pa[winner, rows] - pb[winner, near % samples]
    return out.index_add(0, rel.edge_shape, (diff * diff).sum(-1))
