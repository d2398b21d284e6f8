"""The registry of part geometries (see the package docstring)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from partgraph_model.parts.base import GEOMETRY_KEY, GeometryError, PartGeometry
from partgraph_model.parts.box import BoxGeometry
from partgraph_model.parts.cloud import CloudGeometry

if TYPE_CHECKING:
    from partgraph_model.network.model import ModelConfig, StructureNetVAE

GEOMETRIES: dict[str, PartGeometry] = {kind.name: kind for kind in (BoxGeometry(), CloudGeometry())}
"""Every registered kind by name, in ``--geometry`` order."""


def geometry_named(name: str) -> PartGeometry:
    """The kind called ``name``; GeometryError naming the known ones otherwise."""
    if name not in GEOMETRIES:
        raise GeometryError(f"unknown part geometry {name!r}; expected one of {tuple(GEOMETRIES)}")
    return GEOMETRIES[name]


def geometry_of(model_or_config: StructureNetVAE | ModelConfig) -> PartGeometry:
    """The kind of a model or of a (checkpoint's) ``ModelConfig``."""
    config = getattr(model_or_config, "config", model_or_config)
    return geometry_named(config.extra.get(GEOMETRY_KEY, "box"))
