"""The evaluation protocol behind ``partgraph eval``: a trained model over a dataset split.

* Reconstruction (section 6.1 of the paper): every shape of the split is encoded, its
  code's mean decoded, and the pair scored by
  :func:`partgraph_model.metrics.reconstruction.reconstruction_errors` (E_P, E_H, E_R,
  E_rc, E_gc, averaged over shapes).
* Generation (``generate`` > 0): that many codes z ~ N(0, I) (seeded) are decoded and
  compared with the split's shapes by
  :func:`partgraph_model.metrics.generation.generation_metrics` on point samples of the
  leaf boxes (quality, coverage, MMD-CD, COV, 1-NNA).

Every protocol parameter goes into the result next to the numbers, and the result is
printed as a table and written to ``metrics.json`` (atomically, sorted keys).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.hierarchy import Shape
from partgraph.io.structurenet import hier_dir
from partgraph_model.applications.sample import (
    ProgressCallback,
    generate_shapes,
    reconstruct_shapes,
)
from partgraph_model.metrics.generation import (
    GenerationProtocol,
    generation_metrics,
    num_pairs,
)
from partgraph_model.metrics.reconstruction import (
    ReconstructionErrors,
    ReconstructionProtocol,
    hungarian_box_matcher,
    summarize,
)
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.ops.boxes import unit_cube_samples
from partgraph_model.parts.registry import geometry_of
from partgraph_model.runs.device import resolve_device

PAPER_BOX_AE_CHAIR = {"E_P": 0.062, "E_H": 0.200, "E_R": 0.246, "E_rc": 0.018, "E_gc": 0.023}
"""StructureNet's box autoencoder on PartNet chairs (paper, table 1), for orientation only:
other data, other protocol details."""


@dataclass(frozen=True)
class EvalSettings:
    """What an evaluation run does; saved with the numbers."""

    split: str = "test"
    generate: int = 0
    points: int = 2048
    seed: int = 0
    batch_size: int = 32
    device: str = "cpu"
    backend: str = "auto"
    limit: int | None = None


def evaluate_reconstruction(
    model: StructureNetVAE,
    shapes: Sequence[Shape],
    batch_size: int = 32,
    progress: ProgressCallback | None = None,
) -> tuple[dict, list[ReconstructionErrors]]:
    """Summary (:func:`~partgraph_model.metrics.reconstruction.summarize`) and per-shape
    errors of the model's reconstructions of ``shapes``."""
    recons = reconstruct_shapes(model, shapes, batch_size=batch_size, progress=progress)
    # The training matching: the model's own unit-cube sample set.
    matcher = hungarian_box_matcher(unit_cube_samples(model.config.cube_per_side))
    geometry = geometry_of(model)  # E_P on this geometry (clouds for a pc model)
    errors = []
    for inp, rec in zip(shapes, recons, strict=True):
        errors.append(geometry.reconstruction_errors(inp, rec, matcher))
        if progress is not None:
            progress("score", 1, len(shapes))
    return summarize(errors), errors


def evaluate_generation(
    model: StructureNetVAE,
    reference: Sequence[Shape],
    settings: EvalSettings,
    progress: ProgressCallback | None = None,
) -> dict:
    """Generation metrics of ``settings.generate`` samples against ``reference``."""
    names = [f"generated_{k:05d}" for k in range(settings.generate)]
    generated = generate_shapes(
        model, settings.generate, settings.seed, names, settings.batch_size, progress
    )
    # A decoded shape may collapse its boxes; it gets points anyway and scores badly.
    geometry = geometry_of(model)  # points of the leaf boxes, or of the leaf clouds
    gen_pts = geometry.sample_points(generated, settings.points, settings.seed, True)
    ref_pts = geometry.sample_points(reference, settings.points, settings.seed)
    total = num_pairs(len(gen_pts), len(ref_pts))
    values = generation_metrics(
        gen_pts,
        ref_pts,
        device=settings.device,
        backend=settings.backend,
        progress=None if progress is None else lambda n: progress("chamfer pairs", n, total),
    )
    protocol = GenerationProtocol(
        num_generated=len(gen_pts),
        num_reference=len(ref_pts),
        points_per_shape=settings.points,
        sample_seed=settings.seed,
    )
    parts = [len(s.leaves()) for s in generated]
    return {
        "metrics": values,
        "protocol": protocol.to_dict(),
        "latent_seed": settings.seed,
        "generated_leaf_parts_mean": float(np.mean(parts)),
    }


def evaluate(
    model: StructureNetVAE,
    shapes: Sequence[Shape],
    settings: EvalSettings,
    run: str = "",
    dataset: str = "",
    progress: ProgressCallback | None = None,
) -> dict:
    """The full result written to ``metrics.json`` (module docstring)."""
    if not shapes:
        raise ValueError(f"split {settings.split!r} of {dataset or 'the dataset'} has no shapes")
    summary, errors = evaluate_reconstruction(model, shapes, settings.batch_size, progress)
    result = {
        "run": run,
        "dataset": dataset,
        "settings": asdict(settings),
        "model": {
            "variational": model.config.variational,
            "feature": model.config.feature,
            "latent": model.config.latent,
            "category": model.config.category,
        },
        "reconstruction": {
            "metrics": summary,
            "protocol": ReconstructionProtocol(
                extra={"matching_cube_per_side": model.config.cube_per_side},
                **geometry_of(model).protocol_fields(),  # E_P on clouds for a pc model
            ).to_dict(),
            "paper_box_ae_chair": PAPER_BOX_AE_CHAIR,
            "per_shape": [e.to_dict() for e in errors],
        },
    }
    if settings.generate > 0:
        result["generation"] = evaluate_generation(model, shapes, settings, progress)
    return result


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def format_table(result: dict) -> str:
    """A plain-text table of the numbers with the protocol below them."""
    lines = []
    rec = result["reconstruction"]
    m = rec["metrics"]
    kind = "VAE" if result["model"]["variational"] else "autoencoder"
    lines.append(f"run {result['run'] or '-'} ({kind}, latent {result['model']['latent']})")
    lines.append(f"dataset {result['dataset'] or '-'}")
    lines.append("")
    lines.append(f"reconstruction ({m['shapes']} shapes, split {result['settings']['split']})")
    lines.append(f"  {'metric':8s} {'value':>8s} {'paper (box AE, PartNet chairs)':>32s}")
    for key in ("E_P", "E_H", "E_R", "E_rc", "E_gc"):
        lines.append(f"  {key:8s} {_fmt(m[key]):>8s} {_fmt(PAPER_BOX_AE_CHAIR[key]):>32s}")
    lines.append(
        f"  E_rc over {m['reconstructed_edges_scored']} reconstructed edges"
        f" ({m['shapes_with_reconstructed_edges']} shapes), E_gc over"
        f" {m['input_edges_scored']} matched input edges ({m['shapes_with_input_edges']} shapes)"
    )
    for key, text in rec["protocol"].items():
        if text:
            lines.append(f"  protocol.{key}: {text}")
    gen = result.get("generation")
    if gen:
        p = gen["protocol"]
        lines.append("")
        lines.append(
            f"generation ({p['num_generated']} generated vs {p['num_reference']} reference,"
            f" {p['points_per_shape']} points a shape)"
        )
        descriptions = {
            "quality": "lower is better",
            "coverage": "lower is better",
            "mmd_cd": "lower is better",
            "cov_cd": "higher is better",
            "nna_cd": "0.5 is ideal",
        }
        for key, note in descriptions.items():
            lines.append(f"  {key:8s} {_fmt(gen['metrics'][key]):>8s}   {note}")
        for key, value in p.items():
            lines.append(f"  protocol.{key}: {value}")
    return "\n".join(lines)


class EvalError(PartgraphError, ValueError):
    """An evaluation cannot start (no dataset known for the run, empty split...)."""


def resolve_dataset(run: str | os.PathLike, dataset: str | None) -> tuple[str, bool]:
    """The dataset root and whether to use the clean subset lists: ``dataset`` when given,
    else what the run was trained on (its config.json)."""
    from partgraph_model.runs.folder import RunError
    from partgraph_model.runs.train import load_run_config

    try:
        cfg = load_run_config(run) if Path(run).is_dir() else None
    except RunError:
        cfg = None
    if dataset is not None:
        return str(dataset), cfg.clean_subset if cfg else True
    if cfg is None:
        raise EvalError(f"{run}: no config.json to find the training dataset; pass --dataset")
    return cfg.dataset, cfg.clean_subset


def evaluate_run(
    run: str | os.PathLike,
    settings: EvalSettings,
    dataset: str | None = None,
    clean: bool | None = None,
    out: str | os.PathLike | None = None,
    progress: ProgressCallback | None = None,
) -> tuple[dict, Path]:
    """Evaluate a trained run (folder or checkpoint) on a split of its dataset (or of
    ``dataset``), write ``metrics.json`` (default: in the run folder) and return the result
    and the path written."""
    from partgraph_model.data import load_shapes
    from partgraph_model.runs.checkpoint import load_run_model
    from partgraph_model.runs.folder import VAE_RUN, find_checkpoint, write_eval_metrics

    root, clean_default = resolve_dataset(run, dataset)
    clean = clean_default if clean is None else clean
    device = resolve_device(settings.device)
    model = load_run_model(run, device)
    shapes = load_shapes(root, model.config.category, settings.split, model.semantics, clean)
    folder = hier_dir(root, model.config.category)
    paths = [folder / f"{shape.name}.json" for shape in shapes]
    shapes = geometry_of(model).with_dataset_geometry(model, shapes, paths)  # pc: clouds
    if settings.limit is not None:
        shapes = shapes[: settings.limit]
    settings = EvalSettings(**{**asdict(settings), "device": str(device)})
    result = evaluate(model, shapes, settings, str(find_checkpoint(run, VAE_RUN)), root, progress)
    result["dataset_clean_subset"] = clean
    return result, write_eval_metrics(run, result, out)
