"""``box``: every part is an oriented box, 10 numbers (centre, size, unit quaternion).

The model is :class:`~partgraph_model.network.model.StructureNetVAE` itself; the dataset's
hierarchy files already hold the boxes, decoded shapes are written as plain StructureNet
JSON, and the metrics compare boxes (E_P as box chamfer, generation metrics on points of
the leaf boxes' surfaces).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from partgraph.hierarchy import Shape
from partgraph.io.semantics import Semantics
from partgraph.io.structurenet import write_shape_json
from partgraph_model.metrics.reconstruction import ReconstructionErrors, reconstruction_errors
from partgraph_model.metrics.sampling import sample_box_surfaces
from partgraph_model.network.model import ModelConfig, StructureNetVAE
from partgraph_model.parts.base import GeometryError, PartGeometry


class BoxGeometry(PartGeometry):
    name = "box"
    summary = "oriented boxes"

    def check_options(self, options: dict[str, Any]) -> dict[str, Any]:
        if options:
            raise GeometryError(f"--geometry box takes no options, got {sorted(options)}")
        return {}

    def new_model(self, cfg, semantics: Semantics) -> StructureNetVAE:
        return StructureNetVAE(cfg.model_config(semantics))

    def prepare_dataset(self, dataset, root: str | os.PathLike, model: StructureNetVAE):
        return dataset  # the hierarchy files hold the boxes

    def model_from_config(self, config: ModelConfig) -> StructureNetVAE:
        return StructureNetVAE(config)

    def with_dataset_geometry(
        self, model: StructureNetVAE, shapes: Sequence[Shape], json_paths: Sequence[Path]
    ) -> list[Shape]:
        return list(shapes)

    def write_shape(self, path: str | os.PathLike, shape: Shape) -> Path:
        return write_shape_json(path, shape)

    def reconstruction_errors(self, inp: Shape, rec: Shape, matcher) -> ReconstructionErrors:
        return reconstruction_errors(inp, rec, matcher)

    def sample_points(
        self, shapes: Sequence[Shape], count: int, seed: int, allow_degenerate: bool = False
    ) -> np.ndarray:
        return sample_box_surfaces(list(shapes), count, seed, allow_degenerate)

    def protocol_fields(self) -> dict[str, str]:
        return {}
