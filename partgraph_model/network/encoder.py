"""Bottom-up encoder modules: leaf boxes -> features, child graphs -> parent features,
root feature -> the latent distribution.

Every module takes *packed* inputs (all nodes of many graphs stacked, with a graph index
per node), so one call serves one graph (the per-shape path) or every graph at one depth of
a batch (the batched path). Sizes: F feature, H hidden, L labels, T edge types, Z latent.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from partgraph.hierarchy import EDGE_TYPES

NUM_EDGE_TYPES = len(EDGE_TYPES)


class EdgeMessage(nn.Module):
    """An edge-conditioned single-layer MLP on (h_src, h_dst, type vector) -> (E, H).

    Equal to ``relu(Linear(2H + T, H)(cat(...)))``; evaluated as three smaller products
    (per node, not per edge) because many edges share their end nodes. The type vector
    (E, T) is one-hot, or multi-hot for a pair related in several ways at once.
    """

    def __init__(self, hidden: int, num_types: int = NUM_EDGE_TYPES) -> None:
        super().__init__()
        self.hidden = hidden
        self.linear = nn.Linear(2 * hidden + num_types, hidden)

    def forward(self, h: Tensor, src: Tensor, dst: Tensor, edge_types: Tensor) -> Tensor:
        """h (M, H), src / dst (E,) node positions, edge_types (E, T) -> (E, H)."""
        w = self.linear.weight
        hw = h.shape[1]
        from_src = h @ w[:, :hw].T  # (M, H)
        from_dst = h @ w[:, hw : 2 * hw].T
        from_type = torch.addmm(self.linear.bias, edge_types, w[:, 2 * hw :].T)  # (E, H)
        return torch.relu(from_src[src] + from_dst[dst] + from_type)


def mean_incoming(h: Tensor, messages: Tensor, target: Tensor) -> Tensor:
    """Average the messages (E, H) arriving at each node (M, H) -> (M, H); a node without
    messages keeps its feature (StructureNet leaves edgeless graphs unchanged)."""
    summed = torch.zeros_like(h).index_add(0, target, messages)
    count = h.new_zeros(h.shape[0]).index_add(0, target, h.new_ones(target.shape[0]))
    return torch.where(count[:, None] > 0, summed / count.clamp_min(1.0)[:, None], h)


def graph_max(h: Tensor, graph: Tensor, slot: Tensor, num_graphs: int, width: int) -> Tensor:
    """Max over the nodes of each graph: (M, H) -> (G, H); nodes sit at (graph, slot) of a
    (G, width) grid padded with -inf."""
    dense = h.new_full((num_graphs, width, h.shape[1]), float("-inf"))
    return dense.index_put((graph, slot), h).max(dim=1).values


class BoxEncoder(nn.Module):
    """(..., 10) box -> (..., F) feature: one linear layer + ReLU."""

    def __init__(self, feature: int) -> None:
        super().__init__()
        self.linear = nn.Linear(10, feature)

    def forward(self, boxes: Tensor) -> Tensor:
        return torch.relu(self.linear(boxes))


class ChildGraphEncoder(nn.Module):
    """Child graphs -> parent features.

    Each child is (feature, one-hot full label); ``iterations`` rounds of edge-conditioned
    message passing averaged over incoming edges; a max-pool over the children after each
    round; the pooled vectors of rounds 0..iterations concatenated and mapped by one layer.
    """

    def __init__(
        self, feature: int, hidden: int, num_labels: int, max_children: int, iterations: int = 2
    ) -> None:
        super().__init__()
        self.max_children = max_children
        self.child = nn.Linear(feature + num_labels, hidden)
        self.messages = nn.ModuleList(EdgeMessage(hidden) for _ in range(iterations))
        self.parent = nn.Linear(hidden * (iterations + 1), feature)

    def forward(
        self,
        feats: Tensor,
        labels_onehot: Tensor,
        graph: Tensor,
        slot: Tensor,
        num_graphs: int,
        src: Tensor,
        dst: Tensor,
        edge_type: Tensor,
    ) -> Tensor:
        """feats (M, F), labels_onehot (M, L), graph / slot (M,), edges (E,) given in both
        directions as packed node positions with type indices -> (G, F)."""
        h = torch.relu(self.child(torch.cat([feats, labels_onehot], dim=1)))
        pooled = [graph_max(h, graph, slot, num_graphs, self.max_children)]
        types = torch.nn.functional.one_hot(edge_type, NUM_EDGE_TYPES).to(h.dtype)
        for message in self.messages:
            if src.numel():
                h = mean_incoming(h, message(h, src, dst, types), src)
            pooled.append(graph_max(h, graph, slot, num_graphs, self.max_children))
        return torch.relu(self.parent(torch.cat(pooled, dim=1)))


class LatentEncoder(nn.Module):
    """Root feature (B, F) -> mean and log-variance (B, Z) (one hidden layer)."""

    def __init__(self, feature: int, hidden: int, latent: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(feature, hidden)
        self.mu = nn.Linear(hidden, latent)
        self.logvar = nn.Linear(hidden, latent)

    def forward(self, root: Tensor) -> tuple[Tensor, Tensor]:
        h = torch.relu(self.hidden(root))
        return self.mu(h), self.logvar(h)
