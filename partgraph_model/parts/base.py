"""What every part geometry provides (:class:`PartGeometry`), and how a checkpoint names
its kind: ``ModelConfig.extra["geometry"]``; a config without it is a box model (every
checkpoint written before point clouds existed)."""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import Shape
from partgraph.io.semantics import Semantics

if TYPE_CHECKING:  # annotations only: importing these here would be circular
    from partgraph_model.data import ShapeDataset
    from partgraph_model.metrics.reconstruction import ReconstructionErrors
    from partgraph_model.network.model import ModelConfig, StructureNetVAE
    from partgraph_model.runs.train import TrainConfig

GEOMETRY_KEY = "geometry"
"""``ModelConfig.extra`` key naming the part geometry; absent for boxes."""


class GeometryError(PartgraphError, ValueError):
    """An unknown part geometry, or options it does not accept."""


class PartGeometry(ABC):
    """One kind of part geometry; a subclass implements every method.

    ``name`` is the ``--geometry`` value and what checkpoints record; ``summary`` is one
    line for help texts.
    """

    name: str = ""
    summary: str = ""

    # -- training runs --------------------------------------------------------

    @abstractmethod
    def check_options(self, options: dict[str, Any]) -> dict[str, Any]:
        """``TrainConfig.geometry_options`` validated and completed with defaults."""

    @abstractmethod
    def new_model(self, cfg: TrainConfig, semantics: Semantics) -> StructureNetVAE:
        """The untrained model of a new ``partgraph train`` run (torch's RNG seeded by
        the caller)."""

    @abstractmethod
    def prepare_dataset(
        self, dataset: ShapeDataset, root: str | os.PathLike, model: StructureNetVAE
    ) -> ShapeDataset:
        """``dataset`` (a split of the dataset at ``root``) ready for ``model``'s batches."""

    # -- checkpoints ------------------------------------------------------------

    @abstractmethod
    def model_from_config(self, config: ModelConfig) -> StructureNetVAE:
        """An untrained model of ``config`` (a checkpoint's), weights loaded by the caller."""

    # -- using a trained model ------------------------------------------------

    @abstractmethod
    def with_dataset_geometry(
        self, model: StructureNetVAE, shapes: Sequence[Shape], json_paths: Sequence[Path]
    ) -> list[Shape]:
        """Dataset shapes (read from their ``<cat>_hier/<id>.json``) with whatever else
        ``model`` needs to encode them attached."""

    @abstractmethod
    def write_shape(self, path: str | os.PathLike, shape: Shape) -> Path:
        """Write a decoded shape's hierarchy file at ``path``."""

    # -- metrics ----------------------------------------------------------------

    @abstractmethod
    def reconstruction_errors(self, inp: Shape, rec: Shape, matcher) -> ReconstructionErrors:
        """The reconstruction errors of one shape (E_P on this geometry)."""

    @abstractmethod
    def sample_points(
        self, shapes: Sequence[Shape], count: int, seed: int, allow_degenerate: bool = False
    ) -> np.ndarray:
        """(N, count, 3) float32 points of each shape for the generation metrics."""

    @abstractmethod
    def protocol_fields(self) -> dict[str, str]:
        """``ReconstructionProtocol`` fields this geometry changes (none for boxes)."""
