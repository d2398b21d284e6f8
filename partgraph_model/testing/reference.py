"""The per-shape reference computation of the training losses.

One shape at a time, one node at a time, in plain recursion (the way StructureNet's
released code trains): encode bottom-up, decode top-down matching each child graph with
the Hungarian method, and score every term directly on whole point sets. It shares the
model's layers but none of the batched bookkeeping (levels, packing, scatter), and
computes the chamfer terms on full distance matrices, so it checks
:meth:`StructureNetVAE.losses` and is the baseline of ``bench/train_throughput.py``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from partgraph.hierarchy import EDGE_TYPES, Part, Shape
from partgraph_model.network.losses import UNUSED_BOX_WEIGHT
from partgraph_model.network.matching import hungarian
from partgraph_model.network.model import LOSS_NAMES, StructureNetVAE
from partgraph_model.ops.boxes import (
    apply_transform,
    box_distance,
    box_point_weights,
    box_points,
    orientation_loss,
    sym_transform,
)
from partgraph_model.ops.nearest import exact_squared_distances, reduce_chamfer


def _box(part: Part, like: Tensor) -> Tensor:
    # Through float32, as the dataset stores boxes, so both paths see the same inputs.
    box = part.box.to_quat10().astype(np.float32)
    return torch.as_tensor(box).to(dtype=like.dtype, device=like.device)


def _exact_box_distance(model: StructureNetVAE, a: Tensor, b: Tensor) -> Tensor:
    """Weighted squared chamfer of two boxes (10,) on the full sample distance matrix."""
    cube = model.cube
    pa, pb = box_points(a, cube), box_points(b, cube)
    d = exact_squared_distances(pa, pb)
    weights = (box_point_weights(a, cube), box_point_weights(b, cube))
    return reduce_chamfer(d.min(dim=1).values, d.min(dim=0).values, weights=weights)


def encode_part(model: StructureNetVAE, part: Part) -> Tensor:
    """A part's feature (1, F), recursively from its leaves."""
    like = model.cube_points
    box = _box(part, like)[None]
    if part.is_leaf:
        return model.geometry_encoder(box)
    feats = torch.cat([encode_part(model, c) for c in part.children])
    labels = torch.tensor([model.semantics.index(c.full_label) for c in part.children])
    onehot = F.one_hot(labels.to(like.device), model.num_labels).to(like.dtype)
    a = [e.part_a for e in part.edges]
    b = [e.part_b for e in part.edges]
    t = [EDGE_TYPES.index(e.type) for e in part.edges]
    dev = like.device
    n = len(part.children)
    return model.child_encoder(
        feats,
        onehot,
        torch.zeros(n, dtype=torch.long, device=dev),
        torch.arange(n, device=dev),
        1,
        torch.tensor(a + b, dtype=torch.long, device=dev),
        torch.tensor(b + a, dtype=torch.long, device=dev),
        torch.tensor(t + t, dtype=torch.long, device=dev),
    )


def _decode_part(
    model: StructureNetVAE, feat: Tensor, part: Part, out: dict, pred: dict[int, Tensor]
) -> None:
    """Losses of decoding ``part``'s child graph from its feature (1, F), recursively."""
    graphs = model.child_decoder(feat)
    slot_boxes = model.geometry_decoder(graphs.feats)[0]  # (n, 10)
    gt = torch.stack([_box(c, feat) for c in part.children])
    with torch.no_grad():
        cost = box_distance(gt[:, None, :], slot_boxes[None, :, :], model.cube)
    rows, cols = hungarian(cost.cpu().numpy())
    slot_of = {int(r): int(c) for r, c in zip(rows, cols, strict=True)}
    parent_label = model.semantics.index(part.full_label)
    used = torch.zeros_like(graphs.exists_logits[0])
    for i, child in enumerate(part.children):
        k = slot_of[i]
        used[k] = 1.0
        box = slot_boxes[k]
        pred[child.id] = box
        out["box"] = out["box"] + _exact_box_distance(model, box, gt[i])
        out["orient"] = out["orient"] + orientation_loss(box, gt[i])
        logits = graphs.label_logits[0, k].masked_fill(
            ~model.valid_child[parent_label], float("-inf")
        )
        label = torch.tensor(model.semantics.index(child.full_label), device=feat.device)
        out["semantic"] = out["semantic"] + F.cross_entropy(logits[None], label[None])
        leaf_logit = model.leaf_classifier(graphs.feats[0, k])
        out["leaf"] = out["leaf"] + F.binary_cross_entropy_with_logits(
            leaf_logit, torch.tensor(float(child.is_leaf), dtype=feat.dtype, device=feat.device)
        )
        if not child.is_leaf:
            _decode_part(model, graphs.feats[0, k][None], child, out, pred)
    unused = slot_boxes[:, 3:6].pow(2).sum(-1) * (1 - used)
    out["box"] = out["box"] + unused.sum() * UNUSED_BOX_WEIGHT
    out["exists"] = out["exists"] + F.binary_cross_entropy_with_logits(
        graphs.exists_logits[0], used, reduction="sum"
    )
    target = torch.zeros_like(graphs.edge_logits[0])
    for e in part.edges:
        t = EDGE_TYPES.index(e.type)
        target[slot_of[e.part_a], slot_of[e.part_b], t] = 1.0
        target[slot_of[e.part_b], slot_of[e.part_a], t] = 1.0
    n, types = target.shape[1], target.shape[2]
    out["edge"] = out["edge"] + F.binary_cross_entropy_with_logits(
        graphs.edge_logits[0], target, reduction="sum"
    ) / (n * types)


def _structure_losses(model: StructureNetVAE, shape: Shape, pred: dict, out: dict) -> None:
    cube = model.cube
    for part in shape.root.preorder():
        for e in part.edges:
            a, b = part.children[e.part_a], part.children[e.part_b]
            if e.type == "ADJ":
                la = torch.stack([pred[p.id] for p in a.leaves()])
                lb = torch.stack([pred[p.id] for p in b.leaves()])
                d = exact_squared_distances(
                    box_points(la, cube).reshape(-1, 3), box_points(lb, cube).reshape(-1, 3)
                )
                out["adj"] = out["adj"] + d.min()
                continue
            t = torch.tensor([EDGE_TYPES.index(e.type)], device=model.device)
            rot, trans = sym_transform(pred[a.id][None], pred[b.id][None], t)
            sa = torch.stack([pred[p.id] for p in a.preorder()])
            sb = torch.stack([pred[p.id] for p in b.preorder()])
            pa = box_points(sa, cube).reshape(1, -1, 3)
            pa = apply_transform(pa, rot, trans)[0]
            pb = box_points(sb, cube).reshape(-1, 3)
            d = exact_squared_distances(pa, pb)
            out["sym"] = out["sym"] + reduce_chamfer(d.min(dim=1).values, d.min(dim=0).values)


def shape_losses(
    model: StructureNetVAE, shape: Shape, eps: Tensor | None = None
) -> dict[str, Tensor]:
    """The unweighted loss terms of one shape (scalars); ``eps`` (Z,) reparameterisation
    noise."""
    root_feat = encode_part(model, shape.root)
    mu, logvar = model.latent_encoder(root_feat)
    zero = mu.new_zeros(())
    out = {name: zero for name in LOSS_NAMES}
    if model.config.variational:
        noise = torch.randn_like(mu) if eps is None else eps.reshape(mu.shape)
        z = mu + torch.exp(0.5 * logvar) * noise
        out["kl"] = -0.5 * torch.sum(1 + logvar - mu.pow(2) - logvar.exp())
    else:
        z = mu
    feat = model.latent_decoder(z)
    root_box = model.geometry_decoder(feat)[0]
    gt_root = _box(shape.root, feat)
    out["box"] = _exact_box_distance(model, root_box, gt_root)
    out["orient"] = orientation_loss(root_box, gt_root)
    out["leaf"] = F.binary_cross_entropy_with_logits(
        model.leaf_classifier(feat)[0],
        torch.tensor(float(shape.root.is_leaf), dtype=mu.dtype, device=mu.device),
    )
    pred = {shape.root.id: root_box}
    if not shape.root.is_leaf:
        _decode_part(model, feat, shape.root, out, pred)
    _structure_losses(model, shape, pred, out)
    return out


def reference_losses(
    model: StructureNetVAE, shapes: Sequence[Shape], eps: Tensor | None = None
) -> dict[str, Tensor]:
    """:func:`shape_losses` of each shape stacked into (B,) tensors (same layout as
    :meth:`StructureNetVAE.losses`); ``eps`` (B, Z)."""
    per = [shape_losses(model, s, None if eps is None else eps[i]) for i, s in enumerate(shapes)]
    return {name: torch.stack([p[name] for p in per]) for name in LOSS_NAMES}
