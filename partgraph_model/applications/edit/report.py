"""What an edit achieved, as a JSON-ready report, and the files ``partgraph edit`` writes.

The report (:func:`edit_report`) says, for each edit, how far the edited box ended from
its target (box chamfer and per parameter) and whether its symmetric partners followed;
the latent distance ||z - z*||; whether the structure was kept (leaf count, labels,
edges added or removed); and the structure-consistency residuals (the symmetry and
adjacency terms of ``L_sc``) of the reconstruction, of the naive edit (only the edited
boxes changed) and of the edited shape, all over the reconstruction's relations.

Boxes "after" are the reconstruction's nodes decoded from the optimised code along their
slot paths (:mod:`.tree`): when the structure is kept they are the boxes of the decoded
hierarchy, node for node.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from partgraph.export import render_preview
from partgraph.geometry.rotation import proper_signed_permutations, right_handed
from partgraph.hierarchy import EDGE_TYPES, Box, Shape
from partgraph.io.atomic import write_text_atomic
from partgraph_model.applications.edit.optimise import (
    EditResult,
    EditTarget,
    consistency_terms,
)
from partgraph_model.applications.edit.structure import structure_change
from partgraph_model.applications.sample import write_shapes
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.ops.boxes import ADJ, box_distance, sym_transform
from partgraph_model.parts.registry import geometry_of

REACHED_TOLERANCE = 1e-3
"""An edited box counts as having reached its target when its box chamfer (squared,
shape units^2; shapes lie in the unit sphere) is below this: an RMS surface gap of about
0.03."""

FOLLOW_FRACTION = 0.5
"""A symmetric partner follows an edit when it ends at most this fraction of its
starting box chamfer away from the edited target mapped by the symmetry."""

RECONSTRUCTION_NOTE = (
    "edits apply to the model's reconstruction of the input (what it can represent), not"
    " to the input's own boxes; node ids are the reconstruction's"
)


def _box_dict(box: np.ndarray) -> dict[str, list[float]]:
    return {"center": box[0:3].tolist(), "size": box[3:6].tolist(), "quat": box[6:10].tolist()}


def _t(boxes: np.ndarray | list) -> torch.Tensor:
    return torch.as_tensor(np.asarray(boxes, dtype=np.float64))


def box_chamfer(a: np.ndarray, b: np.ndarray, model: StructureNetVAE) -> np.ndarray:
    """Box chamfers (...,) between quaternion boxes (..., 10) (the training box loss)."""
    return box_distance(_t(a), _t(b), model.cube.to("cpu", torch.float64)).numpy()


def rotation_error_degrees(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between the frames of boxes a and b (10,), the smallest over the 24
    rotations that map a box onto itself (a box's frame is defined only up to them)."""
    ra, rb = Box.from_quat10(a).rotation, Box.from_quat10(b).rotation
    traces = np.einsum("ji,jl,kli->k", ra, rb, proper_signed_permutations())  # tr(ra^T rb S)
    cos = np.clip((traces.max() - 1) / 2, -1.0, 1.0)
    return math.degrees(math.acos(cos))


def transform_box(box: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Box (10,) mapped by p' = R p + t (R may be a reflection: then one axis flips so
    the frame stays right-handed) -> (10,)."""
    b = Box.from_quat10(box)
    frame = right_handed(rotation @ b.rotation)
    return Box(rotation @ b.center + translation, b.size, frame).to_quat10()


def symmetric_partners(shape: Shape, node: int) -> list[tuple[int, int]]:
    """(partner node id, edge type index) of every symmetry edge at ``node``."""
    parts = shape.parts()
    out = []
    for parent in parts:
        ids = [c.id for c in parent.children]
        for e in parent.edges:
            typ = EDGE_TYPES.index(e.type)
            if typ == ADJ:
                continue
            a, b = ids[e.part_a], ids[e.part_b]
            if node in (a, b):
                out.append((b if a == node else a, typ))
    return out


def partner_report(
    result: EditResult, target: EditTarget, model: StructureNetVAE
) -> list[dict[str, object]]:
    """How each symmetric partner of an edited node moved: its expected box is the
    target mapped by the symmetry (from the reconstruction's boxes of the pair)."""
    edited = {t.node for t in result.targets}
    out = []
    for partner, typ in symmetric_partners(result.before, target.node):
        if partner in edited:
            continue
        pair = _t(result.before_boxes[[target.node, partner]])
        rot, trans = sym_transform(pair[:1], pair[1:], torch.tensor([typ]))
        expected = transform_box(target.target.to_quat10(), rot[0].numpy(), trans[0].numpy())
        start = float(box_chamfer(result.before_boxes[partner], expected, model))
        end = float(box_chamfer(result.after_boxes[partner], expected, model))
        out.append(
            {
                "node": partner,
                "label": result.before.parts()[partner].full_label,
                "expected": _box_dict(expected),
                "chamfer_to_expected_before": start,
                "chamfer_to_expected_after": end,
                "followed": end <= FOLLOW_FRACTION * start,
            }
        )
    return out


def decodable(box: np.ndarray) -> bool:
    """Whether the decoder can output box (10,) at all: its box head gives centres in
    (-1, 1) and sizes in (0, 2) (:class:`~partgraph_model.network.decoder.BoxDecoder`)."""
    return bool(np.all(np.abs(box[0:3]) < 1) and np.all((box[3:6] > 0) & (box[3:6] < 2)))


def target_report(result: EditResult, target: EditTarget, model: StructureNetVAE) -> dict:
    goal = target.target.to_quat10()
    before, after = result.before_boxes[target.node], result.after_boxes[target.node]
    end = float(box_chamfer(after, goal, model))
    return {
        **target.edit.describe(),
        "node": target.node,
        "label": target.label,
        "before": _box_dict(before),
        "target": _box_dict(goal),
        "after": _box_dict(after),
        "chamfer_before": float(box_chamfer(before, goal, model)),
        "chamfer_after": end,
        "reached": end < REACHED_TOLERANCE,
        "center_error": np.abs(after[0:3] - goal[0:3]).tolist(),
        "size_error": np.abs(after[3:6] - goal[3:6]).tolist(),
        "rotation_error_degrees": rotation_error_degrees(after, goal),
        "target_in_decoder_range": decodable(goal),
        "partners": partner_report(result, target, model),
    }


def naive_boxes(result: EditResult) -> np.ndarray:
    """The reconstruction's boxes (N, 10) with only the edited ones set to their targets."""
    boxes = result.before_boxes.copy()
    for t in result.targets:
        boxes[t.node] = t.target.to_quat10()
    return boxes


def residuals(model: StructureNetVAE, boxes: np.ndarray, result: EditResult) -> dict[str, float]:
    """Symmetry and adjacency residuals of boxes (N, 10) on the reconstruction's relations."""
    with torch.no_grad():
        terms = consistency_terms(
            model, torch.as_tensor(boxes, dtype=torch.float32, device=model.device),
            result.relations,
        )  # fmt: skip
    return {k: float(v) for k, v in terms.items()}


def edit_report(model: StructureNetVAE, result: EditResult) -> dict[str, object]:
    """The report of the module docstring, JSON-ready."""
    settings = result.settings
    return {
        "shape": result.name,
        "note": RECONSTRUCTION_NOTE,
        "edits": [target_report(result, t, model) for t in result.targets],
        "reached_tolerance": REACHED_TOLERANCE,
        "latent_distance": float((result.z - result.z_star).norm()),
        "objective": {"initial": result.objective[0], "final": result.best},
        "terms": result.terms,
        "structure": structure_change(result.before, result.after),
        "consistency": {
            "reconstruction": residuals(model, result.before_boxes, result),
            "naive_edit": residuals(model, naive_boxes(result), result),
            "edited": residuals(model, result.after_boxes, result),
        },
        "settings": {
            "steps": settings.steps,
            "lr": settings.lr,
            "latent_weight": settings.latent_weight,
            "edit_weight": settings.edit_weight,
            "consistency_weight": settings.consistency_weight,
            "seed": settings.seed,
            "keep_structure": settings.keep_structure,
        },
    }


def edited_leaves(shape: Shape, nodes: list[int]) -> frozenset[int]:
    """Ids of the leaves in the subtrees of ``nodes`` (the boxes to highlight)."""
    parts = shape.parts()
    return frozenset(leaf.id for node in nodes for leaf in parts[node].leaves())


def write_edit(
    model: StructureNetVAE,
    result: EditResult,
    out: str | os.PathLike,
    mesh_format: str = "obj",
    report: dict | None = None,
) -> list[Path]:
    """Write into ``out``: ``<name>_recon.json`` and ``<name>_edited.json`` (StructureNet
    format) with their box meshes, ``<name>_edit.png`` (before / target / after, the
    edited boxes outlined in red) and ``<name>_edit.json`` (the report). Returns the
    paths."""
    out = Path(out)
    report = edit_report(model, result) if report is None else report
    written = write_shapes(
        geometry_of(model), [result.before, result.after], out, mesh_format, preview=False
    )
    marked = edited_leaves(result.before, [t.node for t in result.targets])
    same = report["structure"]["same_tree"]
    written.append(
        render_preview(
            [result.before, result.naive, result.after],
            out / f"{result.name}_edit.png",
            titles=["before (reconstruction)", "target (naive edit)", "after (edited)"],
            views=("iso",),
            columns=3,
            highlight=[marked, marked, marked if same else frozenset()],
        )
    )
    text = json.dumps(report, indent=2, sort_keys=True) + "\n"
    written.append(write_text_atomic(out / f"{result.name}_edit.json", text))
    return written
