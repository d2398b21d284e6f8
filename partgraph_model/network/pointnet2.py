"""PointNet++ (Qi et al. 2017) in plain PyTorch: the point-cloud encoder of shape
abstraction (StructureNet section 6.4).

Every function takes batched clouds ``(B, N, 3)`` and works on the CPU and CUDA alike
(no compiled extensions). The pieces, in the order the encoder uses them:

* :func:`farthest_point_sample` picks S well-spread centres of each cloud;
* :func:`ball_query` finds up to K neighbours of each centre within a radius;
* :func:`group_points` gathers their coordinates (relative to the centre) and features;
* :class:`SharedMLP` maps every grouped point with the same layers, then a max over the
  group gives one feature a centre (:class:`SetAbstraction`);
* :class:`GlobalSetAbstraction` does the same over the whole cloud, one feature a cloud.

Determinism: farthest-point sampling starts at point 0 unless a torch generator is
given (then at a random point drawn from it); ball query keeps the K lowest point indices
inside the ball. So the same cloud and generator state give the same output.

There is no batch normalisation: a shape's code must not depend on the other shapes
batched with it (the same choice as :mod:`partgraph_model.network.part_autoencoder`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

BALL_QUERY_MAX_ELEMENTS = 1 << 24
"""Centre-to-point distances computed at once by :func:`ball_query` (memory bound)."""


def farthest_point_sample(
    xyz: Tensor, count: int, generator: torch.Generator | None = None
) -> Tensor:
    """Indices (B, count) long of ``count`` points of each cloud ``xyz`` (B, N, 3), each
    the point farthest (Euclidean) from those already chosen; the first is point 0, or a
    point drawn from ``generator``. ``count`` <= N."""
    b, n, _ = xyz.shape
    if not 1 <= count <= n:
        raise ValueError(f"cannot sample {count} of {n} points")
    device = xyz.device
    # Coordinates first and contiguous: each step is a few passes over (3, B, N),
    # several times faster than reducing the short last axis of (B, N, 3).
    coords = xyz.permute(2, 0, 1).contiguous()
    chosen = torch.zeros(b, count, dtype=torch.long, device=device)
    if generator is not None:
        current = torch.randint(n, (b,), generator=generator).to(device)
    else:
        current = torch.zeros(b, dtype=torch.long, device=device)
    nearest = torch.full((b, n), float("inf"), dtype=xyz.dtype, device=device)
    squared = torch.empty(b, n, dtype=xyz.dtype, device=device)
    for k in range(count):
        chosen[:, k] = current
        centre = coords.gather(2, current.view(1, b, 1).expand(3, b, 1))  # (3, B, 1)
        diff = coords - centre
        torch.sum(diff * diff, dim=0, out=squared)
        torch.minimum(nearest, squared, out=nearest)
        current = nearest.argmax(dim=1)
    return chosen


def ball_query(xyz: Tensor, centres: Tensor, radius: float, k: int) -> Tensor:
    """Indices (B, S, k) long into ``xyz`` (B, N, 3) of up to ``k`` points within
    ``radius`` of each centre (B, S, 3): the lowest indices inside the ball, the list
    padded with its first entry when the ball holds fewer. A ball holding no point gets
    the point nearest its centre (k times)."""
    b, n, _ = xyz.shape
    s = centres.shape[1]
    k_eff = min(k, n)
    out = torch.empty(b, s, k_eff, dtype=torch.long, device=xyz.device)
    step = max(1, BALL_QUERY_MAX_ELEMENTS // max(1, s * n))
    index = torch.arange(n, device=xyz.device)
    for start in range(0, b, step):
        part = slice(start, start + step)
        d2 = torch.cdist(centres[part], xyz[part]) ** 2  # (b', S, N)
        inside = d2 <= radius * radius
        # The k smallest indices inside: the k largest of -index, with outside at -n.
        key = torch.where(inside, -index.to(d2.dtype), -float(n))
        values, picked = key.topk(k_eff, dim=-1, sorted=True)
        found = values > -n
        first = torch.where(found[..., :1], picked[..., :1], d2.argmin(-1, keepdim=True))
        out[part] = torch.where(found, picked, first)
    if k_eff < k:  # fewer points than k: repeat the first neighbour
        out = torch.cat([out, out[..., :1].expand(b, s, k - k_eff)], dim=-1)
    return out


def gather_points(values: Tensor, index: Tensor) -> Tensor:
    """``values`` (B, N, C) at ``index`` (B, ...) -> (B, ..., C)."""
    b, _, c = values.shape
    flat = index.reshape(b, -1)
    picked = values.gather(1, flat.unsqueeze(-1).expand(-1, -1, c))
    return picked.reshape(*index.shape, c)


def group_points(xyz: Tensor, features: Tensor | None, centres: Tensor, index: Tensor) -> Tensor:
    """The groups of a set-abstraction layer: (B, S, K, 3 + C) = each neighbour's
    coordinates relative to its centre, then its features. ``xyz`` (B, N, 3), ``features``
    (B, N, C) or None (C = 0), ``centres`` (B, S, 3), ``index`` (B, S, K)."""
    local = gather_points(xyz, index) - centres.unsqueeze(2)
    if features is None:
        return local
    return torch.cat([local, gather_points(features, index)], dim=-1)


class SharedMLP(nn.Module):
    """Linear + ReLU layers on the last axis, the same for every point: (..., C_in) ->
    (..., widths[-1])."""

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for width in widths:
            layers += [nn.Linear(in_channels, width), nn.ReLU()]
            in_channels = width
        self.layers = nn.Sequential(*layers)
        self.out_channels = in_channels

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(x)


class SetAbstraction(nn.Module):
    """One PointNet++ set-abstraction layer: ``centres`` farthest-point centres, the
    ``neighbours`` points within ``radius`` of each, a shared MLP and a max over each
    group."""

    def __init__(
        self, centres: int, radius: float, neighbours: int, in_channels: int, widths: Sequence[int]
    ) -> None:
        super().__init__()
        self.centres, self.radius, self.neighbours = centres, radius, neighbours
        self.mlp = SharedMLP(3 + in_channels, widths)
        self.out_channels = self.mlp.out_channels

    def forward(
        self, xyz: Tensor, features: Tensor | None, generator: torch.Generator | None = None
    ) -> tuple[Tensor, Tensor]:
        """``xyz`` (B, N, 3), ``features`` (B, N, C) or None -> centres (B, S, 3) and their
        features (B, S, widths[-1]), S = min(centres, N)."""
        count = min(self.centres, xyz.shape[1])
        centres = gather_points(xyz, farthest_point_sample(xyz, count, generator))
        index = ball_query(xyz, centres, self.radius, self.neighbours)
        grouped = group_points(xyz, features, centres, index)  # (B, S, K, 3 + C)
        return centres, self.mlp(grouped).amax(dim=2)


class GlobalSetAbstraction(nn.Module):
    """The last PointNet++ layer: every point (absolute coordinates and features) through
    a shared MLP, then a max over the cloud."""

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP(3 + in_channels, widths)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz: Tensor, features: Tensor | None) -> Tensor:
        """``xyz`` (B, N, 3), ``features`` (B, N, C) or None -> (B, widths[-1])."""
        x = xyz if features is None else torch.cat([xyz, features], dim=-1)
        return self.mlp(x).amax(dim=1)


@dataclass(frozen=True)
class LayerSpec:
    """One set-abstraction layer: centres, ball radius (shape units), neighbours, widths."""

    centres: int
    radius: float
    neighbours: int
    widths: tuple[int, ...]


@dataclass
class PointNet2Config:
    """Sizes of :class:`PointNet2Encoder`. The radii suit shapes in the unit sphere (the
    dataset's normalisation). ``out``: the output size (the VAE's latent size)."""

    out: int = 256
    layers: list[dict[str, Any]] = field(
        default_factory=lambda: [
            {"centres": 256, "radius": 0.2, "neighbours": 32, "widths": [32, 32, 64]},
            {"centres": 64, "radius": 0.4, "neighbours": 32, "widths": [64, 64, 128]},
        ]
    )
    global_widths: list[int] = field(default_factory=lambda: [128, 256])
    head_hidden: int = 256

    def specs(self) -> list[LayerSpec]:
        return [
            LayerSpec(int(d["centres"]), float(d["radius"]), int(d["neighbours"]),
                      tuple(int(w) for w in d["widths"]))
            for d in self.layers
        ]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> PointNet2Config:
        return cls(**{k: raw[k] for k in ("out", "layers", "global_widths", "head_hidden")
                      if k in raw})  # fmt: skip


class PointNet2Encoder(nn.Module):
    """Clouds (B, N, 3) -> codes (B, out): set-abstraction layers, a global layer, and a
    two-layer MLP head."""

    def __init__(self, config: PointNet2Config) -> None:
        super().__init__()
        self.config = config
        channels = 0
        layers = []
        for spec in config.specs():
            layer = SetAbstraction(
                spec.centres, spec.radius, spec.neighbours, channels, spec.widths
            )
            layers.append(layer)
            channels = layer.out_channels
        self.layers = nn.ModuleList(layers)
        self.global_layer = GlobalSetAbstraction(channels, config.global_widths)
        self.head = nn.Sequential(
            nn.Linear(self.global_layer.out_channels, config.head_hidden),
            nn.ReLU(),
            nn.Linear(config.head_hidden, config.out),
        )

    def forward(self, xyz: Tensor) -> Tensor:
        """``xyz`` (B, N, 3) -> (B, out)."""
        features = None
        for layer in self.layers:
            xyz, features = layer(xyz, features)
        return self.head(self.global_layer(xyz, features))
