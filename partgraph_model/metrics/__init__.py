"""Evaluation metrics: chamfer matrices, generation metrics (quality, coverage, MMD-CD,
COV, 1-NNA) and the StructureNet reconstruction errors (E_P, E_H, E_R, E_rc, E_gc)."""

from partgraph_model.metrics.chamfer import ChamferMatrices, chamfer_matrices, chamfer_pair
from partgraph_model.metrics.generation import GenerationProtocol, generation_metrics
from partgraph_model.metrics.reconstruction import (
    ReconstructionErrors,
    ReconstructionProtocol,
    reconstruction_errors,
    summarize,
    top_down_matching,
)
from partgraph_model.metrics.sampling import sample_box_surface, sample_box_surfaces

__all__ = [
    "ChamferMatrices",
    "GenerationProtocol",
    "ReconstructionErrors",
    "ReconstructionProtocol",
    "chamfer_matrices",
    "chamfer_pair",
    "generation_metrics",
    "reconstruction_errors",
    "sample_box_surface",
    "sample_box_surfaces",
    "summarize",
    "top_down_matching",
]
