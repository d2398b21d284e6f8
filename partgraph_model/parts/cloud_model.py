"""The hierarchical VAE with point-cloud parts (``partgraph train --geometry pc``).

The box model's part-geometry modules map a part's box (..., 10) to a feature and a
feature back to a box. Here a part is its cloud, flattened to (..., 3P) so it travels
through the same batch layout (``TreeBatch.geometry``, ``Level.child_geometry``):

* :class:`CloudPartEncoder`: the pre-trained part encoder
  (:mod:`partgraph_model.network.part_autoencoder`), frozen;
* :class:`CloudPartDecoder`: the pre-trained part decoder (fine-tuned by default), feature
  -> world-space cloud;
* :class:`PointCloudVAE`: :class:`~partgraph_model.network.model.StructureNetVAE` with those
  modules and the point-cloud versions of its geometry hooks: the geometry loss and the
  matching cost are the squared chamfer distance between part clouds; structure
  consistency runs on the oriented boxes of the decoded clouds (:func:`cloud_boxes`);
  decoded parts carry their cloud (``Part.points``) and that box.

Every node's cloud is supervised, internal nodes and the root included (the paper's
supervision of decoded intermediate geometry): the npz holds a cloud for every node,
and every matched node's decoded feature goes through the part decoder.

Oriented boxes of decoded clouds (:func:`cloud_boxes`) are a differentiable stand-in
for :func:`partgraph.geometry.obb.fit_obb`: the axes are the principal axes of the
cloud (computed without gradients, ordered by decreasing variance, right-handed), and
the centre and size are the cloud's trimmed extent along them, so gradients reach the
points through the extremes. Both the axes and the extents ignore a few stray points (a
decoder's outliers). A minimum-volume box search has no useful gradient, and PCA boxes of
a box-like cloud are its box.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from partgraph.hierarchy import Box, Part, Shape
from partgraph_model.network.model import ModelConfig, StructureNetVAE
from partgraph_model.network.part_autoencoder import PartAEConfig, PartAutoencoder, freeze
from partgraph_model.ops.nearest import chamfer
from partgraph_model.ops.rotation import matrix_to_quaternion
from partgraph_model.parts.base import GEOMETRY_KEY
from partgraph_model.parts.cloud_data import PointCloudDataError

DEFAULT_MATCH_POINTS = 128
"""Points per cloud in the matching cost (a fixed stride subset; see ``PCSettings``)."""

BOX_TRIM = 0.01
"""Fraction of a cloud's points allowed outside its box at each end of each axis."""


@dataclasses.dataclass(frozen=True)
class PCSettings:
    """Point-cloud options of a model, stored in ``ModelConfig.extra``.

    ``match_points``: points of each cloud used for the Hungarian matching cost (a fixed
    stride subset, so matching costs M x n chamfers of that size instead of 1000 x
    1000); ``loss_points``: points used by the geometry loss (all by default);
    ``freeze_decoder``: keep the pre-trained part decoder fixed too.
    """

    part_ae: dict[str, Any]
    match_points: int = DEFAULT_MATCH_POINTS
    loss_points: int | None = None
    freeze_decoder: bool = False

    @property
    def num_points(self) -> int:
        return int(self.part_ae["num_points"])

    def to_extra(self) -> dict[str, Any]:
        return {GEOMETRY_KEY: "pc", "pc": dataclasses.asdict(self)}

    @classmethod
    def from_extra(cls, extra: dict[str, Any]) -> PCSettings:
        if extra.get(GEOMETRY_KEY) != "pc" or "pc" not in extra:
            raise ValueError("model config is not a point-cloud model (extra.geometry != 'pc')")
        raw = dict(extra["pc"])
        raw["part_ae"] = PartAEConfig.from_dict(raw["part_ae"]).to_dict()
        return cls(**raw)


# ---------------------------------------------------------------------------
# Part modules


class CloudPartEncoder(nn.Module):
    """Flattened world clouds (..., 3P) -> part features (..., F); frozen.

    Input rows may also be a cloud with its feature appended, (..., 3P + F) (see
    :func:`with_features`): the encoder is a fixed function of data, so the features of a
    dataset's clouds are computed once and read back here instead of re-running the
    PointNet on every node at every step.
    """

    def __init__(self, config: PartAEConfig) -> None:
        super().__init__()
        self.num_points = config.num_points
        self.feat_size = config.feat_size
        self.encoder = PartAutoencoder(config).encoder
        freeze(self.encoder)

    def train(self, mode: bool = True) -> CloudPartEncoder:
        # Stays in eval mode whatever the enclosing model does: it is a fixed function.
        super().train(mode)
        self.encoder.eval()
        return self

    def forward(self, flat: Tensor) -> Tensor:
        width = 3 * self.num_points
        if flat.shape[-1] == width + self.feat_size:
            return flat[..., width:]
        if flat.shape[-1] != width:
            raise ValueError(
                f"part rows must have {width} (cloud) or {width + self.feat_size}"
                f" (cloud + feature) values, got {flat.shape[-1]}"
            )
        lead = flat.shape[:-1]
        clouds = flat.reshape(-1, self.num_points, 3)
        # Frozen weights and data inputs: nothing upstream needs a gradient, so no graph.
        with torch.no_grad():
            return self.encoder(clouds).reshape(*lead, -1)

    @torch.no_grad()
    def features(self, clouds: np.ndarray, chunk: int = 256) -> np.ndarray:
        """(N, P, 3) clouds -> (N, F) float32 features, on the encoder's device."""
        device = next(self.encoder.parameters()).device
        out = [
            self.encoder(torch.as_tensor(clouds[i : i + chunk], dtype=torch.float32, device=device))
            .cpu()
            .numpy()
            for i in range(0, len(clouds), chunk)
        ]
        return np.concatenate(out) if out else np.zeros((0, self.feat_size), np.float32)


class CloudPartDecoder(nn.Module):
    """Part features (..., F) -> flattened world clouds (..., 3P)."""

    def __init__(self, config: PartAEConfig) -> None:
        super().__init__()
        self.decoder = PartAutoencoder(config).decoder

    def forward(self, feats: Tensor) -> Tensor:
        lead = feats.shape[:-1]
        points = self.decoder(feats.reshape(-1, feats.shape[-1])).points
        return points.reshape(*lead, -1)


# ---------------------------------------------------------------------------
# Boxes of clouds


def cloud_boxes(points: Tensor) -> Tensor:
    """Oriented boxes (..., 10) (centre, size, quaternion) of clouds (..., P, 3).

    Principal axes (no gradient; of the points nearest the median) by decreasing variance,
    made right-handed; centre and
    size from the extent of the points along them between the :data:`BOX_TRIM` and
    1 - :data:`BOX_TRIM` quantiles (differentiable). See the module
    docstring for why this stands in for :func:`partgraph.geometry.obb.fit_obb`.
    """
    lead = points.shape[:-2]
    pts = points.reshape(-1, points.shape[-2], 3)
    mean = pts.mean(dim=1, keepdim=True)
    with torch.no_grad():
        # Axes from the points nearest the median (all but 2 * BOX_TRIM of them), so stray
        # points do not tilt them; then the usual covariance.
        x = pts.double()
        dist = (x - x.median(dim=1, keepdim=True).values).norm(dim=-1)  # (K, P)
        keep = dist <= torch.quantile(dist, 1.0 - 2 * BOX_TRIM, dim=1, keepdim=True)
        keep = keep.to(x.dtype)[..., None]
        core_mean = (x * keep).sum(1, keepdim=True) / keep.sum(1, keepdim=True)
        centred = (x - core_mean) * keep
        cov = centred.transpose(1, 2) @ centred / keep.sum(1, keepdim=True)
        # A tiny isotropic term keeps eigh well defined for flat or collapsed clouds.
        cov = cov + 1e-12 * torch.eye(3, dtype=cov.dtype, device=cov.device)
        _, vecs = torch.linalg.eigh(cov)  # ascending eigenvalues
        axes = vecs.flip(-1)
        det = torch.linalg.det(axes)
        axes[..., 2] = axes[..., 2] * det.sign()[:, None]
        axes = axes.to(pts.dtype)
    local = (pts - mean) @ axes  # (K, P, 3)
    # Trimmed extents: a decoder's few stray points must not blow up the box. Along each
    # box axis the two faces normal to it put their whole mass at the extremes, so for a
    # box-like cloud these quantiles are the true extent unless a face holds < TRIM.
    lo = torch.quantile(local, BOX_TRIM, dim=1)
    hi = torch.quantile(local, 1.0 - BOX_TRIM, dim=1)
    size = hi - lo
    center = mean[:, 0] + ((lo + hi) / 2)[:, None, :].matmul(axes.transpose(1, 2))[:, 0]
    quat = matrix_to_quaternion(axes)
    return torch.cat([center, size, quat], dim=-1).reshape(*lead, 10)


def subsample(flat: Tensor, num_points: int, count: int | None) -> Tensor:
    """(..., 3P) flattened clouds -> (K, count, 3): a fixed stride subset of each cloud
    (the npz points are i.i.d. surface samples, so any fixed subset is a uniform one)."""
    clouds = flat.reshape(-1, num_points, 3)
    if count is None or count >= num_points:
        return clouds
    index = torch.linspace(0, num_points - 1, count, device=flat.device).round().long()
    return clouds[:, index]


def with_features(arrays: Any, encoder: CloudPartEncoder) -> Any:
    """``ShapeArrays`` whose cloud rows (N, 3P) get the frozen encoder's features appended,
    (N, 3P + F), so training reads them instead of recomputing them every step."""
    clouds = arrays.geometry.reshape(len(arrays.geometry), -1, 3)
    feats = encoder.features(clouds)
    rows = np.concatenate([arrays.geometry, feats], axis=1).astype(np.float32)
    return dataclasses.replace(arrays, geometry=rows)


# ---------------------------------------------------------------------------
# The model


class PointCloudVAE(StructureNetVAE):
    """The hierarchical graph VAE with point-cloud parts (see the module docstring).

    ``config.extra`` must hold :class:`PCSettings` (``PCSettings.to_extra()``) and the
    part autoencoder's feature size must equal ``config.feature``.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        self.pc = PCSettings.from_extra(config.extra)
        ae = PartAEConfig.from_dict(self.pc.part_ae)
        if ae.feat_size != config.feature:
            raise ValueError(
                f"part autoencoder feature size {ae.feat_size} != model feature size"
                f" {config.feature}"
            )
        self.geometry_encoder = CloudPartEncoder(ae)
        self.geometry_decoder = CloudPartDecoder(ae)
        if self.pc.freeze_decoder:
            freeze(self.geometry_decoder)

    def load_part_autoencoder(self, model: PartAutoencoder) -> None:
        """Copy pre-trained weights into the part encoder and decoder (keeps them frozen)."""
        self.geometry_encoder.encoder.load_state_dict(model.encoder.state_dict())
        self.geometry_decoder.decoder.load_state_dict(model.decoder.state_dict())

    @property
    def num_points(self) -> int:
        return self.pc.num_points

    def shape_arrays(self, shapes: Sequence[Shape]) -> list:
        """Arrays of shapes whose parts carry ``points`` (num_points, 3) on every node."""
        out = []
        for shape, arrays in zip(shapes, super().shape_arrays(shapes), strict=True):
            parts = shape.parts()
            missing = [p.id for p in parts if p.points is None]
            if missing:
                raise PointCloudDataError(f"shape {shape.name}: parts {missing} have no points")
            pts = np.stack([np.asarray(p.points, dtype=np.float32) for p in parts])
            if pts.shape[1:] != (self.num_points, 3):
                raise PointCloudDataError(
                    f"shape {shape.name}: clouds {pts.shape[1:]}, expected ({self.num_points}, 3)"
                )
            rows = dataclasses.replace(arrays, geometry=pts.reshape(len(parts), -1))
            out.append(with_features(rows, self.geometry_encoder))
        return out

    def _clouds(self, rows: Tensor) -> Tensor:
        """Ground-truth part rows (..., 3P [+ F]) -> their flattened clouds (..., 3P)."""
        return rows[..., : 3 * self.num_points]

    # -- geometry hooks ------------------------------------------------------

    def geometry_loss(self, pred: Tensor, gt: Tensor) -> dict[str, Tensor]:
        """Squared chamfer between decoded and ground-truth clouds (M, 3P) -> (M,); the
        box-normal term has no point-cloud counterpart and is 0."""
        lead = pred.shape[:-1]
        a = subsample(pred, self.num_points, self.pc.loss_points)
        b = subsample(self._clouds(gt), self.num_points, self.pc.loss_points)
        cloud_chamfer = chamfer(a, b).reshape(lead)
        return {"box": cloud_chamfer, "orient": cloud_chamfer.new_zeros(lead)}

    def match_cost(self, gt: Tensor, pred: Tensor) -> Tensor:
        """(M, 3P) ground-truth children against (M, n, 3P) slots -> (M, n) chamfer costs."""
        m, n = pred.shape[0], pred.shape[1]
        with torch.no_grad():
            a = subsample(self._clouds(gt), self.num_points, self.pc.match_points)  # (M, S, 3)
            b = subsample(pred, self.num_points, self.pc.match_points)  # (M n, S, 3)
            return chamfer(a[:, None], b.view(m, n, *b.shape[1:]))

    def unused_geometry_loss(self, slot_out: Tensor, used: Tensor) -> Tensor:
        """Unmatched slots: nothing to pull (a cloud has no size to shrink) -> zeros (G,)."""
        return used.new_zeros(used.shape[0])

    def relation_boxes(self, out: Tensor) -> Tensor:
        """(N, 3P) decoded clouds -> (N, 10) their oriented boxes (:func:`cloud_boxes`)."""
        return cloud_boxes(out.reshape(*out.shape[:-1], self.num_points, 3))

    def set_part_geometry(self, part: Part, out: np.ndarray) -> None:
        """A decoded part: its cloud (P, 3) float32 and the oriented box of that cloud."""
        points = np.asarray(out, dtype=np.float64).reshape(self.num_points, 3)
        part.points = points.astype(np.float32)
        box = cloud_boxes(torch.from_numpy(points)[None])[0].numpy()
        box[3:6] = np.maximum(box[3:6], 1e-9)  # a collapsed cloud still gives a valid box
        part.box = Box.from_quat10(box)
