"""A tiny box VAE whose decoded *tree* is fixed by construction, for the editing tests.

A model trained for seconds codes every shape nearly alike and its decoder hardly
depends on z, so an edit could not move anything. Here the weights stay random (boxes
depend on z through random layers, which gives an edit room to move), and only the
discrete heads are set by their biases: every code decodes to ``chair`` with two
``chair_arm`` children related by a REF_SYM edge (max_children = 2, max_depth = 2).
"""

from __future__ import annotations

import numpy as np
import torch

from partgraph.hierarchy import EDGE_TYPES, Box, Edge, Part, Shape
from partgraph.io.semantics import bundled_semantics
from partgraph_model.network.model import ModelConfig, StructureNetVAE

LABEL = "chair/chair_arm"
GAIN = 2.0


@torch.no_grad()
def fixed_tree_model(seed: int = 0, latent: int = 16) -> StructureNetVAE:
    """The model of the module docstring, in eval mode."""
    torch.manual_seed(seed)
    semantics = bundled_semantics("Chair")
    config = ModelConfig.from_semantics(
        semantics, feature=32, hidden=32, latent=latent, max_children=2, max_depth=2,
        variational=False,
    )  # fmt: skip
    model = StructureNetVAE(config)
    # Larger decoder weights (random init shrinks activations layer by layer): boxes
    # then vary over O(1) distances of z, and differ from slot to slot.
    for module in (model.latent_decoder, model.child_decoder, model.geometry_decoder):
        for layer in module.modules():
            if isinstance(layer, torch.nn.Linear):
                layer.weight.mul_(GAIN)
    graphs = model.child_decoder
    graphs.exists.weight.zero_()
    graphs.exists.bias.fill_(5.0)
    graphs.edge_exists.weight.zero_()
    graphs.edge_exists.bias.copy_(
        torch.tensor([5.0 if t == "REF_SYM" else -5.0 for t in EDGE_TYPES])
    )
    graphs.label.weight.zero_()
    graphs.label.bias.fill_(-5.0)
    graphs.label.bias[semantics.index(LABEL)] = 5.0
    model.leaf_classifier.out.weight.zero_()
    model.leaf_classifier.out.bias.fill_(-5.0)  # the root has children; depth 2 stops there
    return model.eval()


def two_arm_chair(name: str = "arms") -> Shape:
    """An input the model can encode: chair -> two mirror-image arms."""

    def box(x: float) -> Box:
        return Box(np.array([x, 0.2, 0.0]), np.array([0.08, 0.4, 0.6]), np.eye(3))

    arms = [Part("chair_arm", box=box(-0.4)), Part("chair_arm", box=box(0.4))]
    root = Part("chair", children=arms, box=Box(np.zeros(3), np.array([0.9, 0.8, 0.6]), np.eye(3)))
    root.edges.append(Edge(0, 1, "REF_SYM", (0.0, 0.2, 0.0, 1.0, 0.0, 0.0), 0.0))
    return Shape(root, anno_id=name, category="Chair")
