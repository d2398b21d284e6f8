"""The part autoencoder of StructureNet's point-cloud model (paper, section 5).

A part's cloud (P, 3) is centred at its mean and scaled to the unit sphere. The
encoder runs a PointNet on the normalised cloud, a single linear layer on
(centre, scale), and one more layer merging the two into the part feature. The
decoder is a three-layer MLP from the feature to the normalised cloud, plus one
linear layer to (centre, log scale); the world cloud is ``normalised * scale +
centre``.

There is no batch normalisation anywhere: a part's feature must not depend on the
other parts it is batched with (the hierarchical VAE checks that batched and
per-shape results agree), and a frozen encoder must be a fixed function.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import nn

from partgraph_model.ops.nearest import chamfer

NUM_POINTS = 1000
"""Points a part cloud has in StructureNet's data (and what the decoder emits)."""

LOG_SCALE_MIN, LOG_SCALE_MAX = -10.0, 2.0
"""Bounds of a decoded part's log scale (radius of its cloud, units of the shape)."""

MIN_SCALE = 1e-6
"""Smallest scale used to normalise a cloud, so a cloud collapsed to a point stays finite."""


@dataclass(frozen=True)
class PartAEConfig:
    """Sizes of the part autoencoder."""

    feat_size: int = 256
    num_points: int = NUM_POINTS
    pointnet_widths: tuple[int, ...] = (64, 128, 256)
    decoder_hidden: int = 1024

    def __post_init__(self) -> None:
        object.__setattr__(self, "pointnet_widths", tuple(int(w) for w in self.pointnet_widths))
        if self.feat_size < 1 or self.num_points < 1 or self.decoder_hidden < 1:
            raise ValueError(f"part autoencoder sizes must be positive: {self}")
        if not self.pointnet_widths or min(self.pointnet_widths) < 1:
            raise ValueError(f"pointnet_widths must be positive, got {self.pointnet_widths}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["pointnet_widths"] = list(self.pointnet_widths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PartAEConfig:
        known = {
            k: d[k]
            for k in ("feat_size", "num_points", "pointnet_widths", "decoder_hidden")
            if k in d
        }
        return cls(**known)


def normalize_clouds(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre each cloud at its mean and scale it into the unit sphere.

    points: (B, P, 3) -> normalised (B, P, 3), centre (B, 3), scale (B, 1) (the
    largest distance of a point from the centre; units of the input).
    """
    center = points.mean(dim=1)
    centred = points - center.unsqueeze(1)
    scale = centred.norm(dim=-1).max(dim=1).values.clamp_min(MIN_SCALE).unsqueeze(-1)
    return centred / scale.unsqueeze(1), center, scale


class PointNet(nn.Module):
    """Shared per-point MLP (widths), max-pool over points, one linear layer to feat_size."""

    def __init__(self, feat_size: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        sizes = (3, *widths)
        self.point_layers = nn.ModuleList(
            nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:], strict=True)
        )
        self.out = nn.Linear(sizes[-1], feat_size)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, P, 3) -> (B, feat_size)."""
        x = points
        for layer in self.point_layers:
            x = torch.relu(layer(x))
        return self.out(x.max(dim=1).values)


class PartEncoder(nn.Module):
    """World-space part cloud (B, P, 3) -> part feature (B, feat_size)."""

    def __init__(self, config: PartAEConfig) -> None:
        super().__init__()
        self.config = config
        self.pointnet = PointNet(config.feat_size, config.pointnet_widths)
        self.center_scale = nn.Linear(4, config.feat_size)
        self.merge = nn.Linear(2 * config.feat_size, config.feat_size)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        normalised, center, scale = normalize_clouds(points)
        shape_feat = torch.relu(self.pointnet(normalised))
        place_feat = torch.relu(self.center_scale(torch.cat([center, scale], dim=-1)))
        return torch.relu(self.merge(torch.cat([shape_feat, place_feat], dim=-1)))


@dataclass
class DecodedParts:
    """Decoder output for B parts: ``normalised`` (B, P, 3) in the unit sphere,
    ``center`` (B, 3), ``log_scale`` (B, 1); ``points`` is the world cloud."""

    normalised: torch.Tensor
    center: torch.Tensor
    log_scale: torch.Tensor
    extra: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def scale(self) -> torch.Tensor:
        # Bounded (parts are 1e-4 to ~7 units across) so a bad step cannot make exp()
        # overflow the clouds; the log-scale loss of pre-training sees the raw value.
        return self.log_scale.clamp(LOG_SCALE_MIN, LOG_SCALE_MAX).exp()

    @property
    def points(self) -> torch.Tensor:
        """(B, P, 3) world-space clouds."""
        return self.normalised * self.scale.unsqueeze(1) + self.center.unsqueeze(1)


class PartDecoder(nn.Module):
    """Part feature (B, feat_size) -> :class:`DecodedParts`."""

    def __init__(self, config: PartAEConfig) -> None:
        super().__init__()
        self.config = config
        h = config.decoder_hidden
        self.mlp1 = nn.Linear(config.feat_size, h)
        self.mlp2 = nn.Linear(h, h)
        self.mlp3 = nn.Linear(h, 3 * config.num_points)
        self.center_scale = nn.Linear(config.feat_size, 4)

    def forward(self, feat: torch.Tensor) -> DecodedParts:
        x = torch.relu(self.mlp1(feat))
        x = torch.relu(self.mlp2(x))
        normalised = self.mlp3(x).reshape(feat.shape[0], self.config.num_points, 3)
        cs = self.center_scale(feat)
        return DecodedParts(normalised, cs[:, :3], cs[:, 3:4])


class PartAutoencoder(nn.Module):
    """Encoder and decoder together; what ``pretrain-parts`` trains and checkpoints."""

    def __init__(self, config: PartAEConfig | None = None) -> None:
        super().__init__()
        self.config = config or PartAEConfig()
        self.encoder = PartEncoder(self.config)
        self.decoder = PartDecoder(self.config)

    def forward(self, points: torch.Tensor) -> DecodedParts:
        return self.decoder(self.encoder(points))


@dataclass(frozen=True)
class ReconstructionWeights:
    """Weights of the part autoencoder's loss terms."""

    chamfer: float = 1.0
    center: float = 1.0
    scale: float = 1.0


def reconstruction_losses(
    decoded: DecodedParts,
    target: torch.Tensor,
    weights: ReconstructionWeights | None = None,
    world: bool = True,
) -> dict[str, torch.Tensor]:
    """Per-part losses (each (B,)) of a decoded batch against world clouds ``target`` (B, P, 3).

    ``chamfer``: squared chamfer between the normalised clouds (so small parts get as
    much shape detail as large ones); ``center``: squared error of the centre;
    ``scale``: squared error of the log scale; ``total``: their weighted sum;
    ``world_chamfer`` (when ``world``): squared chamfer of the world clouds (reported,
    not weighted, not differentiated).
    """
    w = weights or ReconstructionWeights()
    normalised, center, scale = normalize_clouds(target)
    cloud_chamfer = chamfer(decoded.normalised, normalised)
    center_err = (decoded.center - center).square().sum(-1)
    scale_err = (decoded.log_scale - scale.log()).square().sum(-1)
    total = w.chamfer * cloud_chamfer + w.center * center_err + w.scale * scale_err
    losses = {"total": total, "chamfer": cloud_chamfer, "center": center_err, "scale": scale_err}
    if world:
        with torch.no_grad():
            losses["world_chamfer"] = chamfer(decoded.points.detach(), target)
    return losses


def freeze(module: nn.Module) -> nn.Module:
    """Make ``module`` a fixed function: no gradients, eval mode. Returns it."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module
