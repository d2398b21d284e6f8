"""Decoding the boxes of one fixed part tree from a code, with gradients.

:meth:`StructureNetVAE.decode` makes discrete choices (which child slots exist, leaf or
not, labels, edges) and runs without gradients. Editing optimises the code z, so it
needs the boxes as a differentiable function of z *for a fixed tree*: the tree decoded
from the original code z*. Each node of that tree is identified by its path of child
*slots* (the decoder's output positions), recorded once by :func:`trace_layout`;
:func:`decode_layout` then runs the same decoder modules top-down along those slots for
any z. While z stays near z* the decoder's discrete choices do not change, so the boxes
are exactly those :meth:`StructureNetVAE.decode` gives; the edit report says when the
final decoded tree differs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from partgraph.hierarchy import Shape
from partgraph_model.network.model import StructureNetVAE


class LayoutError(RuntimeError):
    """A decoded tree does not match the decoder's own slot choices (a bug, not bad input)."""


@dataclass(frozen=True)
class LayoutLevel:
    """The children at one depth: ``parent_pos`` (G,) each parent's position in the
    previous level's children (0 for the root at the first level), ``child_index``
    (M,) ``graph * max_children + slot`` into the level's decoded slots, ``child_node``
    (M,) preorder node ids, ``valid`` (G, L) bool the labels a child of each parent may
    have."""

    parent_pos: Tensor
    child_index: Tensor
    child_node: Tensor
    valid: Tensor


@dataclass(frozen=True)
class TreeLayout:
    """A decoded tree as slot paths: its levels top-down and ``slots`` (N,) each node's
    slot under its parent (0 at the root), in preorder."""

    levels: list[LayoutLevel]
    slots: np.ndarray

    @property
    def num_nodes(self) -> int:
        return len(self.slots)


def _long(values, device) -> Tensor:
    return torch.as_tensor(np.asarray(values, dtype=np.int64).reshape(-1), device=device)


@torch.no_grad()
def trace_layout(model: StructureNetVAE, z: Tensor, shape: Shape) -> TreeLayout:
    """The slot layout of ``shape``, the tree ``model.decode(z)`` returned for one code
    ``z`` (1, Z): the existing slots of every decoded child graph, in order, are its
    children (as the decoder assigns them). LayoutError when the counts disagree."""
    n, device = model.config.max_children, model.device
    parts = shape.parts()
    slots = np.zeros(len(parts), dtype=np.int64)
    levels: list[LayoutLevel] = []
    feats = model.latent_decoder(z.to(device))  # the previous level's children: the root
    parent_pos = [0] if parts[0].children else []
    nodes = [0]  # the previous level's children, as node ids
    while parent_pos:
        graphs = model.child_decoder(feats[_long(parent_pos, device)])
        exists = (graphs.exists_logits > 0).cpu().numpy()
        parents = [parts[nodes[p]] for p in parent_pos]
        index, nodes = [], []
        for g, parent in enumerate(parents):
            found = np.flatnonzero(exists[g])
            if len(found) != len(parent.children):
                raise LayoutError(
                    f"shape {shape.name}, part {parent.id}: {len(parent.children)} children but"
                    f" {len(found)} decoded slots exist"
                )
            for child, slot in zip(parent.children, found, strict=True):
                slots[child.id] = slot
                index.append(g * n + int(slot))
                nodes.append(child.id)
        labels = _long([model.semantics.index(p.full_label) for p in parents], device)
        levels.append(
            LayoutLevel(
                _long(parent_pos, device),
                _long(index, device),
                _long(nodes, device),
                model.valid_child[labels],
            )
        )
        feats = graphs.feats.reshape(-1, graphs.feats.shape[-1])[_long(index, device)]
        parent_pos = [pos for pos, node in enumerate(nodes) if parts[node].children]
    return TreeLayout(levels, slots)


Signature = list[Tensor]
"""The decoder's discrete outputs along a layout (see :func:`decode_layout`)."""


def decode_layout(
    model: StructureNetVAE, z: Tensor, layout: TreeLayout
) -> tuple[Tensor, Signature]:
    """Boxes (N, 10) of every node of ``layout`` (preorder) decoded from one code ``z``
    (1, Z), differentiable in ``z`` (and in the model's weights), and the *signature* of
    the decoder's discrete choices that make the tree: leaf or not for every node, and
    for every child graph which slots exist and their labels. Two codes with equal
    signatures decode (:meth:`StructureNetVAE.decode`) to the same tree and labels,
    since the decoder branches on nothing else. Relation edges are not in it: they do
    not change the tree, and edges near the classifier's threshold flip within a step
    of z* (see :class:`~partgraph_model.applications.edit.optimise.EditSettings`)."""
    feats = model.latent_decoder(z)
    boxes, nodes = [model.geometry_decoder(feats)], [feats.new_zeros(1, dtype=torch.long)]
    signature = [model.leaf_classifier(feats) > 0]
    for level in layout.levels:
        graphs = model.child_decoder(feats[level.parent_pos])
        feats = graphs.feats.reshape(-1, graphs.feats.shape[-1])[level.child_index]
        boxes.append(model.geometry_decoder(feats))
        nodes.append(level.child_node)
        signature += _choices(model, graphs, level, feats)
    return torch.cat(boxes)[torch.argsort(torch.cat(nodes))], signature


@torch.no_grad()
def _choices(model: StructureNetVAE, graphs, level: LayoutLevel, feats: Tensor) -> Signature:
    """The tree-making outputs of one level's child graphs, as the decoder takes them:
    which slots exist, their labels, and which of the children are leaves."""
    exists = graphs.exists_logits > 0
    label = graphs.label_logits.masked_fill(~level.valid[:, None, :], float("-inf")).argmax(-1)
    return [exists, label.masked_fill(~exists, -1), model.leaf_classifier(feats) > 0]


def same_signature(a: Signature, b: Signature) -> bool:
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
