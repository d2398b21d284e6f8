"""The evaluation protocol behind ``partgraph eval-abstraction``: a trained point or
image encoder over a held-out split.

For every shape S of the split, the abstractions of a point encoder scored against S:

* ``full``: d(e_O(x)), x a fixed subset of S's surface cloud (seeded by the shape's
  index, no noise);
* ``partial``: d(e_O(x_v)), x_v a partial view of that cloud (the half facing away from
  a seeded viewpoint removed);
* ``retrieval`` (baseline): the training shape whose code e(S_train) is nearest e_O(x)
  (Euclidean distance in the latent space), used as it is;
* ``upper_bound``: d(e(S)), the auto-encoder's own reconstruction from the true
  hierarchy, which the point encoder is trained to match.

An image encoder's (:data:`IMAGE_METHODS`): ``image``, d(e_I(r)) with r the fixed view
of S (the render cache's view drawn from (seed, shape index), as in validation), then
``retrieval`` (by e_I(r)) and ``upper_bound`` as above.

Scores of each (all per shape, then the mean over shapes):

* ``chamfer``: non-squared chamfer ((forward + backward) / 2) between S's full input
  cloud x and ``chamfer_points`` samples of the abstraction's leaf-box surfaces (for
  ``partial`` too: the completed shape is compared with the whole cloud);
* ``E_P``, ``E_H``, ``E_R`` (and E_rc, E_gc) of the abstraction as a reconstruction of
  S (:func:`partgraph_model.metrics.reconstruction.reconstruction_errors`, the training
  Hungarian matcher, as ``partgraph eval``);
* ``seg_depth_d``: segmentation accuracy at label depth d: the fraction of the input's
  points whose predicted leaf (nearest abstraction leaf-box surface) and true leaf (the
  leaf the point was sampled from) have the same label path cut to its first d names.
  Point input only: an image has no points to segment.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from partgraph.hierarchy import Shape
from partgraph_model.applications.abstraction_clouds import nearest_leaf
from partgraph_model.data import load_shapes
from partgraph_model.metrics.chamfer import chamfer_pair
from partgraph_model.metrics.reconstruction import (
    hungarian_box_matcher,
    reconstruction_errors,
    summarize,
)
from partgraph_model.metrics.sampling import sample_box_surface
from partgraph_model.ops.boxes import unit_cube_samples
from partgraph_model.runs.device import resolve_device
from partgraph_model.runs.folder import ABSTRACTION_RUN, find_checkpoint, write_eval_metrics
from partgraph_model.runs.train_abstraction import (
    RENDERS_DIR,
    AbstractionModel,
    SplitData,
    fixed_image_batch,
    fixed_input,
    latent_means,
    load_abstraction,
    load_split,
)

METHODS = ("full", "partial", "retrieval", "upper_bound")
IMAGE_METHODS = ("image", "retrieval", "upper_bound")


@dataclass(frozen=True)
class AbstractionEvalSettings:
    """What an evaluation does; saved with the numbers. ``points`` None: the training
    input size."""

    split: str = "test"
    points: int | None = None
    chamfer_points: int = 2048
    seed: int = 0
    device: str = "cpu"
    limit: int | None = None


def label_depth(shapes: Sequence[Shape]) -> int:
    """The deepest label path (number of names) of any leaf of ``shapes``."""
    return max(len(leaf.full_label.split("/")) for s in shapes for leaf in s.leaves())


def segmentation_accuracy(
    true_labels: Sequence[str], predicted_labels: Sequence[str], depth: int
) -> float:
    """Fraction of points whose two label paths agree in their first ``depth`` names."""

    def cut(label: str) -> tuple[str, ...]:
        return tuple(label.split("/")[:depth])

    same = [cut(t) == cut(p) for t, p in zip(true_labels, predicted_labels, strict=True)]
    return float(np.mean(same)) if same else math.nan


Segmented = tuple[np.ndarray, list[str]]
"""Input points (M, 3) and the true leaf label of each (M,)."""


def score(
    truth: Shape,
    result: Shape,
    full_cloud: np.ndarray,
    segmented: Segmented | None,
    matcher,
    depths: Sequence[int],
    chamfer_points: int,
    seed: int,
) -> dict:
    """The scores (module docstring) of one abstraction ``result`` of ``truth``:
    ``full_cloud`` (N, 3) the chamfer reference, ``segmented`` the input points to
    segment with their true labels (None: an image input, no segmentation scores)."""
    samples = sample_box_surface(result, chamfer_points, seed, allow_degenerate=True)
    errors = _errors(truth, result, matcher)
    row = {"name": truth.name, "chamfer": chamfer_pair(full_cloud, samples)[1], **errors}
    if segmented is not None:
        seg_points, seg_truth = segmented
        parts = result.parts()
        predicted = [parts[int(i)].full_label for i in nearest_leaf(seg_points, result)]
        for d in depths:
            row[f"seg_depth_{d}"] = segmentation_accuracy(seg_truth, predicted, d)
    return row


def _errors(truth: Shape, result: Shape, matcher) -> dict:
    """E_P, E_H, E_R, E_rc, E_gc of ``result`` as a reconstruction of ``truth`` (and the
    errors record, for :func:`summarize`)."""
    e = reconstruction_errors(truth, result, matcher)
    return {"E_P": e.e_p, "E_H": e.e_h, "E_R": e.e_r, "E_rc": e.e_rc, "E_gc": e.e_gc, "_errors": e}


def _mean(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if r[key] is not None and not math.isnan(r[key])]
    return float(np.mean(values)) if values else None


def _summary(rows: list[dict], depths: Sequence[int]) -> dict:
    summary = summarize([r.pop("_errors") for r in rows])
    summary["chamfer"] = _mean(rows, "chamfer")
    for d in depths:
        summary[f"seg_depth_{d}"] = _mean(rows, f"seg_depth_{d}")
    return summary


def methods_of(kind: str) -> tuple[str, ...]:
    """The methods scored for a run of input ``kind``."""
    return IMAGE_METHODS if kind == "image" else METHODS


def encoder_inputs(
    model: AbstractionModel, data: SplitData, index: int, count: int, seed: int
) -> dict[str, tuple[torch.Tensor, Segmented | None]]:
    """The encoder's fixed inputs of shape number ``index`` by method, each with what it
    segments: the full and the partial cloud (count, 3) with their points' true labels,
    or the fixed view (S, S) uint8 and None. The first is what retrieval looks up."""
    if model.config.input == "image":
        return {"image": (fixed_image_batch(data, [index], model.config.views, seed)[0], None)}
    cloud = data.clouds[index]
    leaf_label = {p.id: p.full_label for p in data.shapes[index].parts()}
    inputs = {}
    for method, partial in (("full", False), ("partial", True)):
        points, rows = fixed_input(cloud, count, partial, seed, index)
        labels = [leaf_label[int(j)] for j in cloud.leaf[rows.numpy()]]
        inputs[method] = (points, (points.numpy(), labels))
    return inputs


def evaluate_abstraction(
    model: AbstractionModel,
    test: SplitData,
    train_shapes: Sequence[Shape],
    train_targets: torch.Tensor,
    settings: AbstractionEvalSettings,
) -> tuple[dict, list[int]]:
    """Every method's per-shape rows and summaries (module docstring), and the label
    depths the segmentation is scored at (none for images)."""
    count = settings.points or model.config.points
    matcher = hungarian_box_matcher(unit_cube_samples(model.vae.config.cube_per_side))
    depths = []
    if model.config.input != "image":
        depths = list(range(2, label_depth(list(test.shapes) + list(train_shapes)) + 1))
    names = methods_of(model.config.input)
    rows: dict[str, list[dict]] = {m: [] for m in names}
    upper = model.vae.decode(test.targets, [s.name for s in test.shapes])
    for i, (shape, cloud) in enumerate(zip(test.shapes, test.clouds, strict=True)):
        full_points = fixed_input(cloud, count, False, settings.seed, i)[0].numpy()
        inputs = encoder_inputs(model, test, i, count, settings.seed)
        codes = model.encode(torch.stack([x for x, _ in inputs.values()]))
        decoded = model.vae.decode(codes, [shape.name] * len(inputs))
        nearest = int((train_targets - codes[0]).norm(dim=1).argmin())
        first = next(iter(inputs.values()))[1]
        results = {m: (d, seg) for (m, (_, seg)), d in zip(inputs.items(), decoded, strict=True)}
        results["retrieval"] = (train_shapes[nearest], first)
        results["upper_bound"] = (upper[i], first)
        for method, (result, segmented) in results.items():
            row = score(
                shape, result, full_points, segmented, matcher, depths, settings.chamfer_points,
                settings.seed,
            )  # fmt: skip
            if method == "retrieval":
                row["retrieved"] = result.name
            rows[method].append(row)
    methods = {m: {"metrics": _summary(rows[m], depths), "per_shape": rows[m]} for m in names}
    return methods, depths


def protocol(
    settings: AbstractionEvalSettings, count: int, depths: Sequence[int], model: AbstractionModel
) -> dict:
    """The protocol written beside the numbers."""
    cloud = (
        f"{count} points a shape, a fixed subset of its surface cloud (npz leaf clouds, else"
        " leaf-box surface samples), seeded by (seed, shape index), no noise, dataset frame"
    )
    chamfer = f"non-squared, (forward + backward) / 2, full {{}} vs {settings.chamfer_points}"
    common = {
        "reconstruction": "E_P, E_H, E_R, E_rc, E_gc as partgraph eval"
        " (training Hungarian matcher)",
        "upper_bound": "d(e(S)): the auto-encoder's reconstruction of the true hierarchy",
        "averaging": "per shape, then mean over shapes",
    }
    cfg = model.config
    if cfg.input == "image":
        source = f"PartNet meshes of {cfg.meshes}" if cfg.meshes else "leaf boxes"
        return {
            "inputs": f"one {cfg.image_size}x{cfg.image_size} greyscale render a shape ({source}),"
            f" the view of {cfg.views} protocol cameras (azimuth uniform about +y, elevation"
            " 25-30 deg, distance 1.2-2.0 x bounding-sphere radius) drawn by (seed, shape index)",
            "chamfer": chamfer.format(f"surface cloud ({cloud})") + " leaf-box surface samples",
            "segmentation": "none: an image has no points to segment",
            "retrieval": "nearest training shape by |e_I(render) - e(S_train)|",
            **common,
        }
    return {
        "inputs": cloud,
        "partial": "the half of the cloud facing away from a seeded random viewpoint removed",
        "chamfer": chamfer.format("input cloud") + " leaf-box surface samples",
        "segmentation": "point's leaf = nearest leaf-box surface; accuracy = label paths equal"
        f" to depth d, d in {list(depths)}",
        "retrieval": "nearest training shape by |e_O(full input) - e(S_train)|",
        **common,
    }


def format_table(result: dict) -> str:
    """A plain-text table: one row a method, then the protocol."""
    depths = result["depths"]
    keys = ["chamfer", "E_P", "E_H", "E_R"] + [f"seg_depth_{d}" for d in depths]
    heads = ["chamfer", "E_P", "E_H", "E_R"] + [f"seg@{d}" for d in depths]
    lines = [f"abstraction {result['abstraction']}", f"dataset {result['dataset']}"]
    shapes = next(iter(result["methods"].values()))["metrics"]["shapes"]
    lines.append(f"split {result['settings']['split']}, {shapes} shapes")
    lines.append("  " + f"{'method':12s}" + "".join(f"{h:>9s}" for h in heads))
    for method in result["methods"]:
        m = result["methods"][method]["metrics"]
        cells = "".join(f"{'-' if m[k] is None else format(m[k], '.4f'):>9s}" for k in keys)
        lines.append(f"  {method:12s}{cells}")
    for key, text in result["protocol"].items():
        lines.append(f"  protocol.{key}: {text}")
    return "\n".join(lines)


def evaluate_abstraction_run(
    run: str | os.PathLike,
    settings: AbstractionEvalSettings,
    dataset: str | None = None,
    out: str | os.PathLike | None = None,
) -> tuple[dict, Path]:
    """Evaluate an abstraction run (folder or checkpoint) on a split of its dataset (or
    of ``dataset``); writes ``metrics.json`` (default: in the run folder)."""
    device = resolve_device(settings.device)
    model = load_abstraction(run, device)
    cfg = model.config
    if dataset is not None:
        cfg = type(cfg).from_dict({**asdict(cfg), "dataset": str(dataset)})
    renders = find_checkpoint(run, ABSTRACTION_RUN).parent / RENDERS_DIR
    test = load_split(cfg, model.vae, settings.split, renders, limit=settings.limit)
    vae = model.vae
    train_shapes = load_shapes(
        cfg.dataset, vae.config.category, "train", vae.semantics, cfg.clean, vae.config.max_children
    )
    train_targets = latent_means(vae, train_shapes)
    settings = AbstractionEvalSettings(**{**asdict(settings), "device": str(device)})
    model = AbstractionModel(model.encoder, vae, cfg)
    methods, depths = evaluate_abstraction(model, test, train_shapes, train_targets, settings)
    count = settings.points or cfg.points
    result = {
        "abstraction": str(find_checkpoint(run, ABSTRACTION_RUN)),
        "dataset": cfg.dataset,
        "settings": asdict(settings),
        "depths": depths,
        "protocol": protocol(settings, count, depths, model),
        "methods": methods,
    }
    return result, write_eval_metrics(run, result, out)
