"""``pc``: every part is a point cloud (P points), encoded by the frozen part encoder of a
``partgraph pretrain-parts`` run and decoded by its part decoder.

The model is :class:`~.cloud_model.PointCloudVAE`; its settings (the part autoencoder's
configuration, the matching and loss point counts) live in ``ModelConfig.extra`` and so
in every checkpoint. Training batches carry each node's cloud from the dataset's npz
with its cached part feature (:func:`cloud_dataset`); decoded shapes are written with
each node's cloud as ``geo``; E_P and the generation metrics compare clouds
(:mod:`partgraph_model.metrics.clouds`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from partgraph.hierarchy import Shape
from partgraph.io.semantics import Semantics
from partgraph.io.structurenet import hier_dir
from partgraph_model.data import ShapeDataset
from partgraph_model.metrics import clouds as cloud_metrics
from partgraph_model.metrics.reconstruction import ReconstructionErrors
from partgraph_model.network.model import ModelConfig
from partgraph_model.network.part_autoencoder import PartAutoencoder
from partgraph_model.parts.base import GeometryError, PartGeometry
from partgraph_model.parts.cloud_data import (
    attach_part_clouds,
    cloud_file,
    read_part_clouds,
    write_cloud_shape_json,
)
from partgraph_model.parts.cloud_model import (
    CloudPartEncoder,
    PCSettings,
    PointCloudVAE,
    with_features,
)
from partgraph_model.runs.pretrain_parts import load_part_autoencoder


def cloud_model_config(base: ModelConfig, part_ae: PartAutoencoder, **settings: Any) -> ModelConfig:
    """``base`` (sizes and vocabulary) as a point-cloud model of ``part_ae``'s clouds;
    ``settings``: :class:`~.cloud_model.PCSettings` fields (``match_points``,
    ``loss_points``, ``freeze_decoder``)."""
    pc = PCSettings(part_ae.config.to_dict(), **settings)
    return dataclasses.replace(base, extra={**base.extra, **pc.to_extra()})


def new_cloud_model(config: ModelConfig, part_ae: PartAutoencoder) -> PointCloudVAE:
    """A :class:`PointCloudVAE` of ``config`` whose part encoder (frozen) and decoder start
    from ``part_ae``'s weights."""
    model = PointCloudVAE(config)
    model.load_part_autoencoder(part_ae)
    return model


def cloud_dataset(
    dataset: ShapeDataset,
    root: str | os.PathLike,
    num_points: int,
    encoder: CloudPartEncoder | None = None,
) -> ShapeDataset:
    """``dataset`` (a split of the dataset at ``root``) with the npz clouds as its rows
    (N, 3P), and with ``encoder`` their cached features too (N, 3P + F); in place."""
    folder = hier_dir(root, dataset.semantics.category)
    rows = []
    for shape, arrays in zip(dataset.shapes, dataset.arrays, strict=True):
        # Rows only, not Part.points too: a PartNet category's clouds are gigabytes.
        npz = cloud_file(folder / f"{shape.name}.json")
        clouds = read_part_clouds(npz, shape, num_points)
        rows.append(dataclasses.replace(arrays, geometry=clouds.reshape(len(clouds), -1)))
    dataset.arrays = rows if encoder is None else [with_features(a, encoder) for a in rows]
    return dataset


class CloudGeometry(PartGeometry):
    name = "pc"
    summary = "point clouds (needs --part-encoder, a pretrain-parts run)"
    option_names = ("part_encoder", "match_points", "loss_points", "freeze_decoder")

    def check_options(self, options: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(options) - set(self.option_names))
        if unknown:
            raise GeometryError(f"--geometry pc: unknown options {unknown}")
        if not options.get("part_encoder"):
            raise GeometryError("--geometry pc needs --part-encoder RUN (a pretrain-parts run)")
        defaults = {
            f.name: f.default for f in dataclasses.fields(PCSettings) if f.name != "part_ae"
        }
        return {**defaults, **options, "part_encoder": str(options["part_encoder"])}

    def new_model(self, cfg, semantics: Semantics) -> PointCloudVAE:
        options = self.check_options(cfg.geometry_options)
        part_ae = load_part_autoencoder(options.pop("part_encoder"))
        return new_cloud_model(
            cloud_model_config(cfg.model_config(semantics), part_ae, **options), part_ae
        )

    def prepare_dataset(self, dataset, root: str | os.PathLike, model: PointCloudVAE):
        return cloud_dataset(dataset, root, model.num_points, model.geometry_encoder)

    def model_from_config(self, config: ModelConfig) -> PointCloudVAE:
        return PointCloudVAE(config)

    def with_dataset_geometry(
        self, model: PointCloudVAE, shapes: Sequence[Shape], json_paths: Sequence[Path]
    ) -> list[Shape]:
        return attach_part_clouds(shapes, json_paths, model.num_points)

    def write_shape(self, path: str | os.PathLike, shape: Shape) -> Path:
        return write_cloud_shape_json(path, shape)

    def reconstruction_errors(self, inp: Shape, rec: Shape, matcher) -> ReconstructionErrors:
        return cloud_metrics.cloud_reconstruction_errors(inp, rec, matcher)

    def sample_points(
        self, shapes: Sequence[Shape], count: int, seed: int, allow_degenerate: bool = False
    ) -> np.ndarray:
        return cloud_metrics.sample_leaf_cloud_shapes(list(shapes), count, seed)

    def protocol_fields(self) -> dict[str, str]:
        return {"geometry": cloud_metrics.PROTOCOL}
