"""What ``partgraph edit RUN INPUT`` loads: a box VAE run or an abstraction run (whose
frozen VAE edits), and the input, a hierarchy file (``.json``) or a point cloud / mesh
(any input ``partgraph abstract`` reads; needs an abstraction run)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from partgraph.hierarchy import Shape
from partgraph.io.structurenet import read_shape_json
from partgraph_model.applications.abstract import abstract_cloud, read_cloud
from partgraph_model.applications.edit.cloud import CloudEdit, edit_cloud
from partgraph_model.applications.edit.edits import EditError, PartEdit
from partgraph_model.applications.edit.optimise import (
    EditResult,
    EditSettings,
    check_box_model,
    edit_shape,
)
from partgraph_model.applications.sample import reconstruct_shapes
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.parts.registry import geometry_of
from partgraph_model.runs.checkpoint import load_run_model
from partgraph_model.runs.folder import ABSTRACTION_RUN, CheckpointError
from partgraph_model.runs.train_abstraction import AbstractionModel, load_abstraction

SHAPE_SUFFIX = ".json"


def is_abstraction_run(run: str | os.PathLike) -> bool:
    """Whether ``run`` is an abstraction run folder or checkpoint file."""
    run = Path(run)
    if run.is_dir():
        return any((run / name).is_file() for name in (ABSTRACTION_RUN.best, ABSTRACTION_RUN.last))
    try:
        load_abstraction(run)
    except CheckpointError:
        return False
    return True


@dataclass
class Editor:
    """The VAE that edits, the abstraction run around it (None for a VAE run), and
    whether the input is a point cloud."""

    vae: StructureNetVAE
    abstraction: AbstractionModel | None
    cloud: bool

    def read_shape(self, path: str | os.PathLike) -> Shape:
        shape = read_shape_json(path, category=self.vae.config.category)
        (shape,) = geometry_of(self.vae).with_dataset_geometry(self.vae, [shape], [Path(path)])
        return shape

    def edit_shape(
        self, path: str | os.PathLike, edits: Sequence[PartEdit], settings: EditSettings
    ) -> EditResult:
        return edit_shape(self.vae, self.read_shape(path), edits, settings)

    def edit_cloud(
        self,
        path: str | os.PathLike,
        edits: Sequence[PartEdit],
        settings: EditSettings,
        normalize: bool = True,
        move: str = "edited",
    ) -> CloudEdit:
        points = read_cloud(path, seed=settings.seed)
        return edit_cloud(
            self.abstraction, points, list(edits), settings, Path(path).stem, normalize, move
        )

    def reconstruction(self, path: str | os.PathLike, seed: int = 0, normalize: bool = True):
        """The shape the edits apply to (whose node ids and labels selectors name)."""
        if self.cloud:
            points = read_cloud(path, seed=seed)
            return abstract_cloud(self.abstraction, points, Path(path).stem, normalize, seed).shape
        return reconstruct_shapes(self.vae, [self.read_shape(path)], "_recon")[0]


def load_editor(
    run: str | os.PathLike, input_path: str | os.PathLike, device: torch.device | str = "cpu"
) -> Editor:
    """The models for editing ``input_path`` with ``run``; EditError when a point cloud
    is given with a plain VAE run or the run's parts are not boxes."""
    cloud = Path(input_path).suffix.lower() != SHAPE_SUFFIX
    if is_abstraction_run(run):
        abstraction = load_abstraction(run, device)
        vae = abstraction.vae
    else:
        if cloud:
            raise EditError(
                f"{input_path}: editing a point cloud needs an abstraction run (partgraph"
                f" train-abstraction); {run} is a VAE run: give a hierarchy .json instead"
            )
        abstraction, vae = None, load_run_model(run, device)
    check_box_model(vae)
    return Editor(vae, abstraction, cloud)
