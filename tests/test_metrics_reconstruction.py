"""Reconstruction metrics E_P, E_H, E_R, E_rc, E_gc on hand-built input / reconstruction pairs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from metrics_toy_shapes import aabb, clone, toy_chair

from partgraph.hierarchy import Edge, Part, Shape
from partgraph_model.metrics.reconstruction import (
    ReconstructionMetricError,
    box_gap,
    reconstruction_errors,
    summarize,
    top_down_matching,
)

ZERO = 1e-7
"""A chamfer between identical boxes: its squared distances come out of the expansion
|a|^2 + |b|^2 - 2 a.b in float64, whose rounding (about 1e-16 of the squared unit-scale
coordinates, more or less by the CPU's BLAS kernels) the square root lifts to ~1e-8."""


def _leg_base(shape: Shape) -> Part:
    return shape.root.children[2].children[0]


def test_identical_shapes_score_zero():
    shape = toy_chair()
    e = reconstruction_errors(shape, clone(shape))
    assert e.e_p == pytest.approx(0.0, abs=ZERO)
    assert e.e_h == 0.0 and e.e_r == 0.0
    assert e.e_rc == pytest.approx(0.0, abs=ZERO)
    assert e.e_gc == pytest.approx(0.0, abs=ZERO)
    assert e.matched == e.input_parts == e.reconstructed_parts == 9


def test_child_order_does_not_matter():
    shape = toy_chair()
    rec = clone(shape)
    legs = _leg_base(rec)
    order = [3, 1, 0, 2]  # new child k is old child order[k]
    legs.children = [legs.children[k] for k in order]
    where = {old: new for new, old in enumerate(order)}
    legs.edges = [dataclasses.replace(e, part_a=where[e.part_a], part_b=where[e.part_b])
                  for e in legs.edges]  # fmt: skip
    rec.reindex()
    e = reconstruction_errors(shape, rec)
    assert (e.e_h, e.e_r) == (0.0, 0.0)
    assert e.e_p == pytest.approx(0.0, abs=ZERO)


def test_missing_part_gives_exact_hierarchy_error():
    shape = toy_chair()  # 9 nodes, edges: 2 ADJ at the root, 2 REF_SYM between legs
    rec = clone(shape)
    legs = _leg_base(rec)
    del legs.children[3]
    legs.edges = [legs.edges[0]]  # the 2 <-> 3 symmetry goes with the leg
    rec.reindex()
    e = reconstruction_errors(shape, rec)
    assert e.e_h == pytest.approx(1 / 9)
    # 3 reconstructed edges, all correct; 4 input edges: F1 = 2 * 3 / (3 + 4).
    assert e.e_r == pytest.approx(1 - 6 / 7)
    assert e.e_p == pytest.approx(0.0, abs=ZERO)
    # An extra reconstructed part counts the same way.
    extra = clone(shape)
    extra.root.children.append(Part("chair_arm", box=aabb([0.6, 0.3, 0], [0.1, 0.1, 0.8])))
    extra.reindex()
    assert reconstruction_errors(shape, extra).e_h == pytest.approx(1 / 9)


def test_swapped_edge_type_changes_relation_and_consistency_errors():
    shape = toy_chair()
    rec = clone(shape)
    # The seat-base adjacency becomes a reflection: precision 3/4, recall 3/4.
    rec.root.edges[1] = Edge(0, 2, "REF_SYM", (0.0,) * 6)
    e = reconstruction_errors(shape, rec)
    assert e.e_r == pytest.approx(1 - 2 * 3 / 8)
    # Mirroring the seat slab through the plane between the centres gives a slab, not the
    # four thin legs: the reconstructed edges are inconsistent, the input ones still hold.
    assert e.e_rc > 0.1 / 4
    assert e.e_gc == pytest.approx(0.0, abs=ZERO)
    # Reversing an edge's direction is the same relation.
    flipped = clone(shape)
    flipped.root.edges[1] = Edge(2, 0, "ADJ")
    assert reconstruction_errors(shape, flipped).e_r == 0.0


def test_no_edges_anywhere_is_perfect_and_consistency_is_undefined():
    shape = toy_chair()
    for part in shape.parts():
        part.edges = []
    e = reconstruction_errors(shape, clone(shape))
    assert e.e_r == 0.0 and e.e_rc is None and e.e_gc is None
    s = summarize([e, reconstruction_errors(toy_chair(), clone(toy_chair()))])
    assert s["shapes"] == 2 and s["shapes_with_input_edges"] == 1
    assert s["E_gc"] == pytest.approx(0.0, abs=ZERO)


def test_adjacency_gap_is_exact():
    shape = toy_chair()
    rec = clone(shape)
    back = rec.root.children[1]
    back.box = aabb(back.box.center + [0, 0.25, 0], back.box.size)  # lift the back by 0.25
    e = reconstruction_errors(shape, rec)
    # Two ADJ edges (seat-back now 0.25 apart, seat-base touching), two exact symmetries.
    assert e.e_rc == pytest.approx(0.25 / 4, abs=1e-6)
    assert box_gap([aabb([0, 0, 0], [1, 1, 1])], [aabb([0.5, 0, 0], [1, 1, 1])]) == 0.0


def test_geometry_error_of_a_translated_box():
    a = Shape(Part("chair", box=aabb([0, 0, 0], [0.2, 0.2, 0.2])), anno_id="one")
    b = Shape(Part("chair", box=aabb([5, 0, 0], [0.2, 0.2, 0.2])))
    # Every sample is 5 +- the box size away from the other box.
    assert reconstruction_errors(a, b).e_p == pytest.approx(5.0, abs=0.2)
    near = Shape(Part("chair", box=aabb([0.01, 0, 0], [0.2, 0.2, 0.2])))
    # The sample grids stay in correspondence: every nearest sample is 0.01 away.
    assert reconstruction_errors(a, near).e_p == pytest.approx(0.01)


def test_custom_matcher_and_bad_matches():
    shape = toy_chair()
    in_order = lambda xs, ys: [(k, k) for k in range(min(len(xs), len(ys)))]  # noqa: E731
    assert len(top_down_matching(shape, clone(shape), in_order)) == 9
    with pytest.raises(ReconstructionMetricError, match=r"shape toy, part 0 \(chair\): matcher"):
        top_down_matching(shape, clone(shape), lambda xs, ys: [(0, 0), (1, 0)])
    with pytest.raises(ReconstructionMetricError, match="out|pair"):
        top_down_matching(shape, clone(shape), lambda xs, ys: [(7, 0)])
    rec = clone(shape)
    rec.root.children[0].box = None
    with pytest.raises(ReconstructionMetricError, match=r"part 1 \(chair/chair_seat\): no box"):
        reconstruction_errors(shape, rec)


def test_geometry_errors_grow_with_noise():
    shape = toy_chair()
    rng = np.random.default_rng(0)
    values = []
    for scale in (0.0, 0.02, 0.1):
        rec = clone(shape)
        for part in rec.parts():
            part.box = aabb(part.box.center + rng.normal(scale=scale, size=3), part.box.size)
        values.append(reconstruction_errors(shape, rec).e_p)
    assert values[0] < values[1] < values[2]


def test_default_matcher_is_the_training_matching():
    import torch

    from partgraph_model.metrics.reconstruction import hungarian_box_matcher
    from partgraph_model.network.matching import match_children
    from partgraph_model.ops.boxes import unit_cube_samples

    rng = np.random.default_rng(7)
    inputs = [aabb(rng.uniform(-0.5, 0.5, 3), rng.uniform(0.05, 0.4, 3)) for _ in range(4)]
    recons = [aabb(rng.uniform(-0.5, 0.5, 3), rng.uniform(0.05, 0.4, 3)) for _ in range(6)]
    cube = unit_cube_samples(3)
    pairs = hungarian_box_matcher(cube)(inputs, recons)
    gt = torch.tensor(np.array([b.to_quat10() for b in inputs]), dtype=torch.float32)
    pred = torch.tensor(np.array([b.to_quat10() for b in recons]), dtype=torch.float32)
    slot, _ = match_children(gt, pred[None], torch.zeros(4, dtype=torch.long), cube)
    assert pairs == [(i, int(s)) for i, s in enumerate(slot)]
    # More input children than reconstructed ones: the surplus stays unmatched.
    swapped = hungarian_box_matcher(cube)(recons, inputs)
    assert sorted(j for _, j in swapped) == [0, 1, 2, 3] and len(swapped) == 4
    assert sorted((j, i) for i, j in swapped) == pairs  # the same optimal assignment
