"""Hungarian matching of predicted child slots to ground-truth children (scipy).

The cost of pairing a ground-truth child with a predicted slot is the box distance
(:func:`partgraph_model.ops.boxes.box_distance`). Matching runs top-down: a ground-truth
child's subtree is decoded from the feature of the slot it was matched to.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from partgraph_model.ops.boxes import CubeSamples, box_distance_matrix


def hungarian(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost assignment between the rows and columns of ``cost`` (m, n): min(m, n)
    pairs, each row and column used at most once. Returns (rows, cols), rows ascending."""
    rows, cols = linear_sum_assignment(np.asarray(cost, dtype=np.float64))
    return rows, cols


def assign_rows(cost: Tensor, graph: Tensor) -> Tensor:
    """Per-graph assignment of packed cost rows.

    ``cost`` (M, n): row i is ground-truth child i against the n slots of its graph;
    ``graph`` (M,) the graph of each row, rows of a graph contiguous. Returns the slot
    matched to every row, (M,) long on ``cost``'s device.
    """
    cost_np = cost.detach().cpu().double().numpy()
    graph_np = graph.cpu().numpy()
    slots = np.zeros(len(graph_np), dtype=np.int64)
    if len(graph_np):
        starts = np.flatnonzero(np.r_[True, graph_np[1:] != graph_np[:-1]])
        ends = np.r_[starts[1:], len(graph_np)]
        for start, end in zip(starts, ends, strict=True):
            rows, cols = hungarian(cost_np[start:end])
            slots[start + rows] = cols
    return torch.from_numpy(slots).to(cost.device)


def match_children(
    gt_boxes: Tensor, pred_boxes: Tensor, graph: Tensor, cube: CubeSamples
) -> tuple[Tensor, Tensor]:
    """Match ground-truth children to predicted slots, all graphs of a level at once.

    ``gt_boxes`` (M, 10) packed children, ``pred_boxes`` (G, n, 10) every slot's box,
    ``graph`` (M,). Returns (slot (M,) long, cost (M, n)); no gradients flow.
    """
    with torch.no_grad():
        cost = box_distance_matrix(gt_boxes, pred_boxes[graph], cube)
    return assign_rows(cost, graph), cost
