"""Generation metrics: a generated set of shapes against a reference split.

All metrics are computed on the same point samples (leaf box surfaces,
:mod:`partgraph_model.metrics.sampling`) and the chamfer matrices of
:mod:`partgraph_model.metrics.chamfer`:

* ``quality`` (StructureNet): mean over generated shapes of the (non-squared, averaged)
  chamfer distance to the closest reference shape; lower is better;
* ``coverage`` (StructureNet): mean over reference shapes of the distance to the closest
  generated shape (same distance); lower is better;
* ``mmd_cd`` (Achlioptas et al. 2018): mean over reference shapes of the squared chamfer
  (sum of the two means) to the closest generated shape; lower is better;
* ``cov_cd`` (Achlioptas et al. 2018): fraction of reference shapes that are the nearest
  reference of at least one generated shape (squared chamfer); higher is better;
* ``nna_cd`` (Yang et al. 2019, 1-NNA): leave-one-out accuracy of the 1-nearest-neighbour
  classifier that tells generated from reference shapes in their union (squared
  chamfer); 0.5 is ideal, 1.0 means the sets are fully separable.

Ties in a nearest-neighbour search go to the lowest index, generated before reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from partgraph_model.metrics.chamfer import DEFAULT_MAX_ELEMENTS, chamfer_matrices


@dataclass(frozen=True)
class GenerationProtocol:
    """Every parameter the generation numbers depend on; printed and saved with them."""

    num_generated: int
    num_reference: int
    points_per_shape: int = 2048
    sample_seed: int = 0
    sampled_surface: str = "leaf box surfaces, area-weighted uniform"
    normalisation: str = "none (shapes as given; datasets are unit-sphere normalised)"
    quality_coverage_distance: str = "non-squared chamfer, (mean_a min_b |a-b| + reverse) / 2"
    mmd_cov_1nna_distance: str = "squared chamfer, mean_a min_b |a-b|^2 + reverse"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class GenerationMatrices:
    """Distances (float64 numpy) between generated (G) and reference (R) shapes under both
    reductions: ``gr_*`` (G, R), ``gg_*`` (G, G), ``rr_*`` (R, R)."""

    gr_squared: np.ndarray
    gr_euclidean: np.ndarray
    gg_squared: np.ndarray
    rr_squared: np.ndarray


def quality(d_gr: np.ndarray) -> float:
    """Mean over generated shapes (rows) of the distance to the closest reference."""
    return float(np.mean(d_gr.min(axis=1)))


def coverage_distance(d_gr: np.ndarray) -> float:
    """Mean over reference shapes (columns) of the distance to the closest generated."""
    return float(np.mean(d_gr.min(axis=0)))


def mmd(d_gr: np.ndarray) -> float:
    """Minimum matching distance: the same reduction as :func:`coverage_distance`, used with
    the squared chamfer as in the literature."""
    return coverage_distance(d_gr)


def cov(d_gr: np.ndarray) -> float:
    """Fraction of reference shapes matched as the nearest reference of a generated one."""
    return float(len(np.unique(d_gr.argmin(axis=1))) / d_gr.shape[1])


def one_nna(d_gr: np.ndarray, d_gg: np.ndarray, d_rr: np.ndarray) -> float:
    """1-NNA accuracy over the union of G generated and R reference shapes.

    d_gr (G, R), d_gg (G, G), d_rr (R, R); a shape's own distance is left out.
    """
    n_g, n_r = d_gr.shape
    if n_g + n_r < 2:
        raise ValueError("1-NNA needs at least two shapes")
    full = np.block([[d_gg, d_gr], [d_gr.T, d_rr]]).astype(np.float64)
    np.fill_diagonal(full, np.inf)
    labels = np.r_[np.zeros(n_g, dtype=bool), np.ones(n_r, dtype=bool)]
    nearest = full.argmin(axis=1)
    return float(np.mean(labels[nearest] == labels))


def metrics_from_matrices(m: GenerationMatrices) -> dict[str, float]:
    """All five numbers (module docstring) from precomputed distance matrices."""
    return {
        "quality": quality(m.gr_euclidean),
        "coverage": coverage_distance(m.gr_euclidean),
        "mmd_cd": mmd(m.gr_squared),
        "cov_cd": cov(m.gr_squared),
        "nna_cd": one_nna(m.gr_squared, m.gg_squared, m.rr_squared),
    }


def generation_matrices(
    generated: np.ndarray,
    reference: np.ndarray,
    device: str | torch.device | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
    progress: Callable[[int], None] | None = None,
    backend: str = "auto",
) -> GenerationMatrices:
    """Chamfer matrices of generated (G, P, 3) and reference (R, P, 3) point samples.

    G x R + G(G+1)/2 + R(R+1)/2 pairs of clouds; ``progress`` gets pairs done per block;
    ``backend`` as in :func:`~partgraph_model.metrics.chamfer.chamfer_matrices`.
    """
    options = dict(device=device, max_elements=max_elements, progress=progress, backend=backend)
    gr = chamfer_matrices(generated, reference, **options)
    gg = chamfer_matrices(generated, None, **options)
    rr = chamfer_matrices(reference, None, **options)
    return GenerationMatrices(gr.squared, gr.euclidean, gg.squared, rr.squared)


def num_pairs(num_generated: int, num_reference: int) -> int:
    """Cloud pairs :func:`generation_matrices` evaluates (for progress bars)."""
    g, r = num_generated, num_reference
    return g * r + g * (g + 1) // 2 + r * (r + 1) // 2


def generation_metrics(
    generated: np.ndarray,
    reference: np.ndarray,
    device: str | torch.device | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
    progress: Callable[[int], None] | None = None,
    backend: str = "auto",
) -> dict[str, float]:
    """quality, coverage, mmd_cd, cov_cd, nna_cd of generated (G, P, 3) against reference
    (R, P, 3) point samples (see the module docstring)."""
    if len(generated) == 0 or len(reference) == 0:
        raise ValueError(
            f"generation metrics need shapes on both sides, got {len(generated)} generated"
            f" and {len(reference)} reference"
        )
    matrices = generation_matrices(generated, reference, device, max_elements, progress, backend)
    return metrics_from_matrices(matrices)
