"""Structure-preserving editing of a box shape (StructureNet, section 6.5).

The shape is reconstructed first (encoded to its mean code z*, decoded): edits apply to
what the model can represent. The user's edits turn some boxes of that reconstruction
into target boxes B^t; editing then finds the code

    argmin_z  w_latent ||z - z*||^2 + w_edit sum_e q(B_e(z), B_e^t) + w_sc L_sc(d(z))

by Adam from z = z*, the decoder frozen and differentiated through at every step.
``B_e(z)`` is the edited node's box decoded from z along the reconstruction's slot
paths (:mod:`.tree`), ``q`` the squared chamfer between the boxes' unit-cube surface
samples (the training box loss, :func:`~partgraph_model.ops.boxes.box_distance`), and
``L_sc`` the training structure-consistency terms (symmetry and adjacency,
:mod:`partgraph_model.network.losses`) over the reconstruction's relation edges. The
other parts move only as the decoder moves them: symmetric partners follow, attached
parts stay attached, as far as the learned latent space ties them together.

``L_sc`` counts only what each term rises *above the reconstruction's own value*
(``relu(L_sym(z) - L_sym(z*)) + relu(L_adj(z) - L_adj(z*))``): the edit must not break
relations, but it is not asked to repair the model's imperfect reconstruction (which
would move parts nobody edited). So a zero edit has a zero objective with zero gradient
at z*, and returns the reconstruction exactly.

The result is the iterate with the lowest objective (Adam may overshoot) among those
whose decoded hierarchy keeps the reconstruction's structure, its tree and labels (the
decoder's existence, label and leaf choices along the slot paths are those at z*, the
signature of :func:`.tree.decode_layout`, checked at no extra cost every step), so the
edited box is the same node of the same tree; ``keep_structure=False`` takes the best
iterate whatever it decodes to. The decoder's relation edges may change (the report
lists those added and removed): the reconstruction's relations are held by ``L_sc``
instead, which measures how far they still hold rather than whether a classifier
still fires.

Deterministic: z starts at z* and Adam draws nothing; ``seed`` seeds torch anyway, and
the run is made with torch's deterministic kernels.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from partgraph.hierarchy import Box, Shape
from partgraph_model.applications.edit.edits import (
    EditError,
    PartEdit,
    edited_box,
    part_where,
    select_part,
)
from partgraph_model.applications.edit.tree import (
    Signature,
    TreeLayout,
    decode_layout,
    same_signature,
    trace_layout,
)
from partgraph_model.applications.sample import reconstruct_shapes
from partgraph_model.data import Relations, collate
from partgraph_model.network.losses import adjacency_loss, symmetry_loss
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.ops.boxes import box_distance
from partgraph_model.parts.registry import geometry_of
from partgraph_model.runs.device import deterministic_algorithms


@dataclass(frozen=True)
class EditSettings:
    """Optimisation settings: Adam ``steps`` at learning rate ``lr`` on the code, the
    weights of the three terms (module docstring), and the torch ``seed``;
    ``keep_structure``: the result is the best iterate whose decoded hierarchy has the
    reconstruction's tree and labels (else the best iterate, whatever it decodes).
    Relation edges are not required to stay: on the fixtures model of ``bench/edit.py``
    some edge logits sit so near the threshold that an edge flips within 1-3 steps of z*
    in most edits (symmetry and adjacency edges alike), which rejected every later
    iterate and left the result near the start; the reconstruction's relations are
    kept by the ``L_sc`` term instead.

    Why these defaults: Adam moves every code coordinate by about ``lr`` a step, so a
    256-d code moves about 0.16 a step at 0.01 (0.05 overshot on the fixtures model and
    on random decoders); a box chamfer of 1e-3 (an RMS surface gap of 0.03) then weighs
    0.1 against the latent term's 0.01 for |z - z*| = 3. On the fixtures model the
    objective gains most of its drop in the first 20-30 steps (the best iterate is
    kept), hence 50.
    """

    steps: int = 50
    lr: float = 0.01
    latent_weight: float = 0.01
    edit_weight: float = 100.0
    consistency_weight: float = 10.0
    seed: int = 0
    keep_structure: bool = True

    def check(self) -> None:
        if self.steps < 0:
            raise EditError(f"steps must be >= 0, got {self.steps}")
        for name in ("lr", "latent_weight", "edit_weight", "consistency_weight"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise EditError(f"{name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class EditTarget:
    """One resolved edit: the reconstruction's ``node`` and its ``before`` and
    ``target`` boxes."""

    edit: PartEdit
    node: int
    label: str
    before: Box
    target: Box


@dataclass(frozen=True)
class StructureRelations:
    """The reconstruction's symmetry and adjacency relations, by preorder node id."""

    sym: Relations
    adj: Relations


@dataclass
class EditResult:
    """An edit's outcome.

    ``before``: the reconstruction (the shape the edits apply to); ``after``: the shape
    decoded from the optimised code; ``naive``: the reconstruction with only the edited
    boxes replaced by their targets (the baseline); ``z_star`` / ``z`` (Z,) the codes;
    ``before_boxes`` / ``after_boxes`` (N, 10) the reconstruction's nodes decoded from
    z* and z along its slot paths; ``objective`` the total per step (steps + 1 values,
    the first at z*); ``z`` is the iterate with the lowest of them (that keeps the
    structure, see :class:`EditSettings`), ``best`` its objective, ``terms`` its
    unweighted terms.
    """

    name: str
    before: Shape
    after: Shape
    naive: Shape
    targets: list[EditTarget]
    z_star: Tensor
    z: Tensor
    before_boxes: np.ndarray
    after_boxes: np.ndarray
    layout: TreeLayout
    relations: StructureRelations
    settings: EditSettings
    objective: list[float] = field(default_factory=list)
    best: float = float("nan")
    terms: dict[str, float] = field(default_factory=dict)


def check_box_model(model: StructureNetVAE) -> None:
    """EditError unless ``model`` decodes boxes (point-cloud parts cannot be edited)."""
    kind = geometry_of(model).name
    if kind != "box":
        raise EditError(f"editing needs a box-geometry run; this run's parts are {kind!r}")


def resolve_edits(shape: Shape, edits: Sequence[PartEdit]) -> list[EditTarget]:
    """The target of every edit on ``shape``; EditError for an unknown selector, a part
    edited twice, or a bad edit (each naming the part)."""
    if not edits:
        raise EditError(f"shape {shape.name}: no edit given")
    out: list[EditTarget] = []
    for edit in edits:
        part = select_part(shape, edit.selector)
        where = part_where(shape, part)
        if any(t.node == part.id for t in out):
            raise EditError(f"{where}: edited twice; give one edit per part")
        target = edited_box(part.box, edit, where)
        out.append(EditTarget(edit, part.id, part.full_label, part.box, target))
    return out


def structure_relations(model: StructureNetVAE, shape: Shape) -> StructureRelations:
    """The relations of ``shape`` (its edges) as the consistency losses take them."""
    batch = collate(model.shape_arrays([shape])).to(model.device)
    return StructureRelations(batch.sym, batch.adj)


def consistency_terms(
    model: StructureNetVAE, boxes: Tensor, relations: StructureRelations
) -> dict[str, Tensor]:
    """The structure-consistency residuals of boxes (N, 10) on ``relations``: ``sym`` and
    ``adj``, scalars (sums over relations of mean squared distances, shape units^2)."""
    return {
        "sym": symmetry_loss(boxes, relations.sym, model.cube, 1)[0],
        "adj": adjacency_loss(boxes, relations.adj, model.cube, 1)[0],
    }


def replaced_boxes(shape: Shape, targets: Sequence[EditTarget], name: str) -> Shape:
    """A copy of ``shape`` named ``name`` with each target's node given its target box
    (the naive edit)."""
    out = copy.deepcopy(shape)
    out.anno_id = name
    parts = out.parts()
    for t in targets:
        parts[t.node].box = t.target
    return out


def _objective(
    model: StructureNetVAE,
    z: Tensor,
    z_star: Tensor,
    layout: TreeLayout,
    relations: StructureRelations,
    nodes: Tensor,
    targets: Tensor,
    baseline: dict[str, Tensor],
    settings: EditSettings,
) -> tuple[Tensor, dict[str, Tensor], Signature]:
    """The objective at z (module docstring), its unweighted terms (``sym`` and ``adj``
    as they are, not less their ``baseline`` values at z*) and the decoder's signature."""
    boxes, signature = decode_layout(model, z, layout)
    terms = {
        "latent": ((z - z_star) ** 2).sum(),
        "edit": box_distance(boxes[nodes], targets, model.cube).sum(),
        **consistency_terms(model, boxes, relations),
    }
    rise = sum(torch.relu(terms[k] - baseline[k]) for k in ("sym", "adj"))
    total = (
        settings.latent_weight * terms["latent"]
        + settings.edit_weight * terms["edit"]
        + settings.consistency_weight * rise
    )
    return total, terms, signature


def _freeze(model: StructureNetVAE) -> dict[str, bool]:
    flags = {name: p.requires_grad for name, p in model.named_parameters()}
    for p in model.parameters():
        p.requires_grad_(False)
    return flags


def _unfreeze(model: StructureNetVAE, flags: dict[str, bool]) -> None:
    for name, p in model.named_parameters():
        p.requires_grad_(flags[name])


def _best_iterate(history: list[float], kept: list[bool], name: str) -> int:
    """The step with the lowest finite objective among those marked ``kept`` (z*, the
    first, always is); EditError when the objective is not finite at z*."""
    if not np.isfinite(history[0]):
        raise EditError(f"shape {name}: the objective is not finite ({history[0]}) at the start")
    return min(
        (k for k in range(len(history)) if kept[k] and np.isfinite(history[k])),
        key=lambda k: (history[k], k),
    )


def edit_code(
    model: StructureNetVAE,
    z_star: Tensor,
    before: Shape,
    edits: Sequence[PartEdit],
    settings: EditSettings | None = None,
    name: str | None = None,
) -> EditResult:
    """Edit ``before``, the shape ``model.decode(z_star)`` gave for the code ``z_star``
    (Z,), by ``edits`` (selectors resolved on ``before``); see the module docstring."""
    settings = settings or EditSettings()
    settings.check()
    check_box_model(model)
    model.eval()
    name = name or before.name
    targets = resolve_edits(before, edits)
    z_star = z_star.detach().reshape(1, -1).to(model.device)
    layout = trace_layout(model, z_star, before)
    relations = structure_relations(model, before)
    nodes = torch.tensor([t.node for t in targets], device=model.device)
    goal = torch.tensor(
        np.stack([t.target.to_quat10() for t in targets]), dtype=z_star.dtype, device=model.device
    )
    torch.manual_seed(settings.seed)
    flags = _freeze(model)
    try:
        with deterministic_algorithms():
            with torch.no_grad():
                start, signature = decode_layout(model, z_star, layout)
                baseline = consistency_terms(model, start, relations)
            args = (z_star, layout, relations, nodes, goal, baseline, settings)
            z = z_star.clone().requires_grad_(True)
            optimiser = torch.optim.Adam([z], lr=settings.lr)
            history, iterates, kept = [], [], []
            for step in range(settings.steps + 1):  # the last pass only scores
                total, _, choices = _objective(model, z, *args)
                history.append(total.item())
                iterates.append(z.detach().clone())
                kept.append(not settings.keep_structure or same_signature(choices, signature))
                if step < settings.steps:
                    optimiser.zero_grad()
                    total.backward()
                    optimiser.step()
            best = _best_iterate(history, kept, name)
            z = iterates[best]
            with torch.no_grad():
                _, terms, _ = _objective(model, z, *args)
                before_boxes = start.cpu().double().numpy()
                after_boxes = decode_layout(model, z, layout)[0].cpu().double().numpy()
                (after,) = model.decode(z, [f"{name}_edited"])
    finally:
        _unfreeze(model, flags)
    return EditResult(
        name=name,
        before=before,
        after=after,
        naive=replaced_boxes(before, targets, f"{name}_naive"),
        targets=targets,
        z_star=z_star[0].detach().cpu(),
        z=z[0].detach().cpu(),
        before_boxes=before_boxes,
        after_boxes=after_boxes,
        layout=layout,
        relations=relations,
        settings=settings,
        objective=history,
        best=history[best],
        terms={k: float(v) for k, v in terms.items()},
    )


def edit_shape(
    model: StructureNetVAE,
    shape: Shape,
    edits: Sequence[PartEdit],
    settings: EditSettings | None = None,
) -> EditResult:
    """Reconstruct ``shape`` (its mean code z*) and edit the reconstruction by
    ``edits``; selectors name parts of the reconstruction (module docstring)."""
    check_box_model(model)  # NaN boxes are refused when the shape is read (Box)
    (before,) = reconstruct_shapes(model, [shape], name_suffix="_recon")
    with torch.no_grad():
        mu, _ = model.encode([shape])
    return edit_code(model, mu[0], before, edits, settings, shape.name)
