"""Top-down decoder modules: latent -> root feature, parent feature -> child graph,
feature -> box and leaf probability.

Like the encoder, each module works on G graphs at once (G = 1 in the per-shape path).
Sizes: F feature, H hidden, L labels, T edge types, n = max_children.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from partgraph_model.network.encoder import NUM_EDGE_TYPES, EdgeMessage, mean_incoming

QUAT_IDENTITY = (1.0, 0.0, 0.0, 0.0)


class LatentDecoder(nn.Module):
    """(B, Z) code -> (B, F) root feature (one hidden layer, ReLU)."""

    def __init__(self, latent: int, hidden: int, feature: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(latent, hidden)
        self.out = nn.Linear(hidden, feature)

    def forward(self, z: Tensor) -> Tensor:
        return torch.relu(self.out(torch.relu(self.hidden(z))))


class BoxDecoder(nn.Module):
    """(..., F) feature -> (..., 10) box: centre in (-1, 1), size in (0, 2), unit quaternion
    (biased towards the identity so an untrained model outputs axis-aligned boxes)."""

    def __init__(self, feature: int, hidden: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(feature, hidden)
        self.center = nn.Linear(hidden, 3)
        self.size = nn.Linear(hidden, 3)
        self.quat = nn.Linear(hidden, 4)
        self.register_buffer("quat_bias", torch.tensor(QUAT_IDENTITY), persistent=False)

    def forward(self, feats: Tensor) -> Tensor:
        h = torch.relu(self.hidden(feats))
        quat = self.quat(h) + self.quat_bias
        quat = quat / (quat.norm(dim=-1, keepdim=True) + 1e-12)
        return torch.cat([torch.tanh(self.center(h)), torch.sigmoid(self.size(h)) * 2, quat], -1)


class LeafClassifier(nn.Module):
    """(..., F) feature -> (...,) leaf logit (two layers)."""

    def __init__(self, feature: int, hidden: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(feature, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, feats: Tensor) -> Tensor:
        return self.out(torch.relu(self.hidden(feats)))[..., 0]


@dataclass
class ChildGraphs:
    """Decoded child graphs of G parents: ``feats`` (G, n, F), ``label_logits`` (G, n, L)
    (unrestricted; see ``restrict_labels``), ``exists_logits`` (G, n), ``edge_logits``
    (G, n, n, T) for the directed pair (j, k) and type t."""

    feats: Tensor
    label_logits: Tensor
    exists_logits: Tensor
    edge_logits: Tensor


class ChildGraphDecoder(nn.Module):
    """Parent feature -> up to n children: one layer to n child features, existence per
    child, edge existence per pair and type (two-layer MLP on the pair), ``iterations``
    rounds of message passing over the edges predicted to exist (between children
    predicted to exist; a pair related by several types passes one message conditioned on
    all of them), then per child a label and an output feature."""

    def __init__(
        self, feature: int, hidden: int, num_labels: int, max_children: int, iterations: int = 2
    ) -> None:
        super().__init__()
        self.n, self.hidden = max_children, hidden
        self.parent = nn.Linear(feature, hidden * max_children)
        self.exists = nn.Linear(hidden, 1)
        self.edge_latent = nn.Linear(2 * hidden, hidden)
        self.edge_exists = nn.Linear(hidden, NUM_EDGE_TYPES)
        self.messages = nn.ModuleList(EdgeMessage(hidden) for _ in range(iterations))
        self.child = nn.Linear(hidden * (iterations + 1), hidden)
        self.label = nn.Linear(hidden, num_labels)
        self.out = nn.Linear(hidden, feature)

    def forward(self, parent: Tensor) -> ChildGraphs:
        g, n, hdim = parent.shape[0], self.n, self.hidden
        h = torch.relu(self.parent(parent)).view(g, n, hdim)
        exists = self.exists(h)[..., 0]
        # Pair MLP: the first layer on cat(h_j, h_k) split into per-node products.
        w = self.edge_latent.weight
        pair = (h @ w[:, :hdim].T)[:, :, None] + (h @ w[:, hdim:].T)[:, None, :]
        edge_logits = self.edge_exists(torch.relu(pair + self.edge_latent.bias))  # (G,n,n,T)

        with torch.no_grad():
            on = (edge_logits > 0) & (exists[:, :, None, None] > 0) & (exists[:, None, :, None] > 0)
            on &= ~torch.eye(n, dtype=torch.bool, device=parent.device)[None, :, :, None]
            gi, j, k = on.any(-1).nonzero(as_tuple=True)
            src, dst = gi * n + j, gi * n + k
            types = on[gi, j, k].to(parent.dtype)  # (E, T) multi-hot
        flat = h.reshape(g * n, hdim)
        rounds = [flat]
        for message in self.messages:
            if src.numel():
                flat = mean_incoming(flat, message(flat, src, dst, types), src)
            rounds.append(flat)
        h = torch.relu(self.child(torch.cat(rounds, dim=1)))
        return ChildGraphs(
            feats=torch.relu(self.out(h)).view(g, n, -1),
            label_logits=self.label(h).view(g, n, -1),
            exists_logits=exists,
            edge_logits=edge_logits,
        )
