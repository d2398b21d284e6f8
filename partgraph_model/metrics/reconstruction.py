"""Reconstruction metrics (StructureNet, section 6.1): an input shape against its
reconstruction, both partgraph :class:`~partgraph.hierarchy.Shape` trees with boxes.

The two trees are first put in correspondence top-down (:func:`top_down_matching`): the
roots match, then the children of every matched pair of parents are matched by a
:data:`ChildMatcher`, by default the training matching (Hungarian assignment on the box
distance of :mod:`partgraph_model.ops.boxes`). Then, per shape:

* ``E_P`` geometry error: mean over matched node pairs (every level, root included) of
  the non-squared chamfer between their area-weighted box surface samples,
  ``(sum_a w_a min_b |a - b| + sum_b w_b min_a |a - b|) / 2``;
* ``E_H`` hierarchy error: (unmatched input nodes + unmatched reconstructed nodes) /
  input nodes, every node counted, root included;
* ``E_R`` relation error: 1 - F1 of the reconstructed relation edges. An edge is a
  sibling pair and a type, unordered (a -> b and b -> a are one relation); a
  reconstructed edge is correct when its parent and both endpoints are matched and the
  input parent holds an edge of the same type between the matched children. No edges on
  either side is a perfect score;
* ``E_rc`` / ``E_gc`` structure consistency of the reconstructed geometry against the
  reconstructed edges / the input edges (carried over through the matching, edges whose
  endpoints are unmatched skipped), mean over the edges: for a symmetry, the transform
  computed from the two reconstructed boxes (:func:`partgraph_model.ops.boxes.sym_transform`)
  maps the leaf boxes of one subtree and the non-squared chamfer to the other subtree's
  leaf boxes is the error; for adjacency, the exact smallest distance between a leaf box
  of one subtree and a leaf box of the other (solid boxes, FCL; 0 when they touch or
  overlap). A shape without such edges has no value (None) and is left out of the mean.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import fcl
import numpy as np
import torch

from partgraph.errors import PartgraphError
from partgraph.hierarchy import EDGE_TYPES, Box, Part, Shape
from partgraph_model.network.matching import hungarian
from partgraph_model.ops.boxes import (
    CubeSamples,
    apply_transform,
    box_distance,
    box_point_weights,
    box_points,
    sym_transform,
    unit_cube_samples,
)
from partgraph_model.ops.nearest import chamfer

ChildMatcher = Callable[[Sequence[Box], Sequence[Box]], list[tuple[int, int]]]
"""Matches the children of one input parent (boxes, in child order) to the children of
the reconstructed parent; returns (input child index, reconstructed child index) pairs,
each index at most once."""

Matching = dict[int, int]
"""Input node id -> reconstructed node id (ids are preorder indices, Shape.parts())."""

EVAL_CUBE_PER_SIDE = 6
"""Samples per face side of the unit-cube sample set used by E_P, E_rc, E_gc (216 a box)."""


class ReconstructionMetricError(PartgraphError, ValueError):
    """A shape pair cannot be scored; the message names the shape, the part and the reason."""


def _quat_boxes(boxes: Sequence[Box], dtype=torch.float64) -> torch.Tensor:
    return torch.as_tensor(np.array([b.to_quat10() for b in boxes]).reshape(-1, 10), dtype=dtype)


def hungarian_box_matcher(cube: CubeSamples | None = None) -> ChildMatcher:
    """The training matching: minimum total box distance (squared, area-weighted chamfer of
    the unit-cube samples, :func:`partgraph_model.ops.boxes.box_distance`) by Hungarian
    assignment; with unequal counts the surplus children stay unmatched."""
    cube64 = (cube or unit_cube_samples()).to("cpu", torch.float64)

    def match(inputs: Sequence[Box], recons: Sequence[Box]) -> list[tuple[int, int]]:
        if not inputs or not recons:
            return []
        a, b = _quat_boxes(inputs), _quat_boxes(recons)
        cost = box_distance(a[:, None, :], b[None, :, :], cube64).numpy()
        if len(inputs) <= len(recons):
            rows, cols = hungarian(cost)
            return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True)]
        rows, cols = hungarian(cost.T)
        return sorted((int(c), int(r)) for r, c in zip(rows, cols, strict=True))

    return match


def _require_box(shape: Shape, part: Part) -> Box:
    if part.box is None:
        raise ReconstructionMetricError(
            f"shape {shape.name}, part {part.id} ({part.full_label}): no box"
        )
    return part.box


def top_down_matching(inp: Shape, rec: Shape, matcher: ChildMatcher | None = None) -> Matching:
    """Node correspondence from the roots down (module docstring)."""
    matcher = matcher or hungarian_box_matcher()
    matching: Matching = {inp.root.id: rec.root.id}
    stack = [(inp.root, rec.root)]
    while stack:
        p, q = stack.pop()
        if not p.children or not q.children:
            continue
        pairs = matcher(
            [_require_box(inp, c) for c in p.children], [_require_box(rec, c) for c in q.children]
        )
        used_a, used_b = set(), set()
        for i, j in pairs:
            if not (0 <= i < len(p.children) and 0 <= j < len(q.children)):
                raise ReconstructionMetricError(
                    f"shape {inp.name}, part {p.id} ({p.full_label}): matcher returned pair"
                    f" ({i}, {j}) for {len(p.children)} and {len(q.children)} children"
                )
            if i in used_a or j in used_b:
                raise ReconstructionMetricError(
                    f"shape {inp.name}, part {p.id} ({p.full_label}): matcher used a child twice"
                )
            used_a.add(i)
            used_b.add(j)
            matching[p.children[i].id] = q.children[j].id
            stack.append((p.children[i], q.children[j]))
    return matching


# ---------------------------------------------------------------------------
# E_H, E_P


def hierarchy_error(inp: Shape, rec: Shape, matching: Matching) -> float:
    """(unmatched input nodes + unmatched reconstructed nodes) / input nodes."""
    n_in, n_rec = len(inp.parts()), len(rec.parts())
    return (n_in - len(matching) + n_rec - len(matching)) / n_in


def _box_samples(boxes: Sequence[Box], cube: CubeSamples) -> tuple[torch.Tensor, torch.Tensor]:
    """Samples (K S, 3) of several boxes with weights (K S,) summing to 1, proportional
    to the surface area each sample stands for (the boxes' union surface, overlaps
    counted twice)."""
    q = _quat_boxes(boxes)
    points = box_points(q, cube)  # (K, S, 3)
    weights = box_point_weights(q, cube)  # (K, S), rows sum to 1
    size = q[:, 3:6].abs()
    area = 2 * (size[:, 0] * size[:, 1] + size[:, 1] * size[:, 2] + size[:, 0] * size[:, 2])
    weights = weights * area[:, None]
    total = weights.sum()
    if total <= 0:
        weights = torch.full_like(weights, 1.0)
        total = weights.sum()
    return points.reshape(-1, 3), (weights / total).reshape(-1)


def geometry_error(
    inp: Shape, rec: Shape, matching: Matching, cube: CubeSamples | None = None
) -> float:
    """Mean non-squared chamfer between the boxes of matched node pairs."""
    cube = (cube or unit_cube_samples(EVAL_CUBE_PER_SIDE)).to("cpu", torch.float64)
    in_parts, rec_parts = inp.parts(), rec.parts()
    a = _quat_boxes([_require_box(inp, in_parts[i]) for i in matching])
    b = _quat_boxes([_require_box(rec, rec_parts[j]) for j in matching.values()])
    pa, wa = box_points(a, cube), box_point_weights(a, cube)
    pb, wb = box_points(b, cube), box_point_weights(b, cube)
    return float(chamfer(pa, pb, weights=(wa, wb), squared=False, reduction="mean").mean())


# ---------------------------------------------------------------------------
# E_R


def _edge_set(parent: Part) -> set[tuple[int, int, str]]:
    return {(min(e.part_a, e.part_b), max(e.part_a, e.part_b), e.type) for e in parent.edges}


def relation_counts(inp: Shape, rec: Shape, matching: Matching) -> tuple[int, int, int]:
    """(correct reconstructed edges, reconstructed edges, input edges), edges unordered."""
    rec_parts = rec.parts()
    index_in_parent = {c.id: k for p in rec_parts for k, c in enumerate(p.children)}
    correct = 0
    n_rec = sum(len(_edge_set(p)) for p in rec_parts)
    n_in = 0
    for p in inp.parts():
        edges = _edge_set(p)
        n_in += len(edges)
        if p.id not in matching or not edges:
            continue
        q = rec_parts[matching[p.id]]
        carried = set()
        for i, j, typ in edges:
            ci, cj = p.children[i].id, p.children[j].id
            if ci in matching and cj in matching:
                a, b = index_in_parent[matching[ci]], index_in_parent[matching[cj]]
                carried.add((min(a, b), max(a, b), typ))
        correct += len(carried & _edge_set(q))
    return correct, n_rec, n_in


def relation_error(inp: Shape, rec: Shape, matching: Matching) -> float:
    """1 - F1 of the reconstructed edges (module docstring)."""
    correct, n_rec, n_in = relation_counts(inp, rec, matching)
    if n_rec == 0 and n_in == 0:
        return 0.0
    return 1.0 - 2.0 * correct / (n_rec + n_in)  # F1 = 2 TP / (|pred| + |true|)


# ---------------------------------------------------------------------------
# E_rc, E_gc


def _fcl_box(box: Box) -> fcl.CollisionObject:
    return fcl.CollisionObject(
        fcl.Box(*np.maximum(box.size, 1e-9)), fcl.Transform(box.rotation, box.center)
    )


def box_gap(a: Sequence[Box], b: Sequence[Box]) -> float:
    """Smallest distance between a solid box of ``a`` and one of ``b`` (0 if any touch)."""
    best = np.inf
    objects_b = [_fcl_box(x) for x in b]
    for x in a:
        ox = _fcl_box(x)
        for oy in objects_b:
            d = fcl.distance(ox, oy, fcl.DistanceRequest(), fcl.DistanceResult())
            best = min(best, max(0.0, float(d)))
            if best == 0.0:
                return 0.0
    return float(best)


def _leaf_boxes(shape: Shape, part: Part) -> list[Box]:
    return [_require_box(shape, leaf) for leaf in part.leaves()]


def edge_consistency(
    shape: Shape, parent: Part, a: int, b: int, typ: str, cube: CubeSamples
) -> float:
    """Structure-consistency error of one relation between children ``a`` and ``b`` of
    ``parent`` in ``shape`` (module docstring), in shape units (non-squared)."""
    child_a, child_b = parent.children[a], parent.children[b]
    leaves_a, leaves_b = _leaf_boxes(shape, child_a), _leaf_boxes(shape, child_b)
    if typ == "ADJ":
        return box_gap(leaves_a, leaves_b)
    boxes = _quat_boxes([_require_box(shape, child_a), _require_box(shape, child_b)])
    kind = torch.tensor([EDGE_TYPES.index(typ)])
    rotation, translation = sym_transform(boxes[:1], boxes[1:], kind)
    pa, wa = _box_samples(leaves_a, cube)
    pb, wb = _box_samples(leaves_b, cube)
    mapped = apply_transform(pa[None], rotation, translation)[0]
    return float(chamfer(mapped, pb, weights=(wa, wb), squared=False, reduction="mean"))


def consistency_error(
    shape: Shape, edges: Sequence[tuple[Part, int, int, str]], cube: CubeSamples | None = None
) -> float | None:
    """Mean :func:`edge_consistency` over (parent, a, b, type) relations of ``shape``;
    None without relations."""
    if not edges:
        return None
    cube = (cube or unit_cube_samples(EVAL_CUBE_PER_SIDE)).to("cpu", torch.float64)
    return float(np.mean([edge_consistency(shape, p, a, b, t, cube) for p, a, b, t in edges]))


def reconstructed_edges(rec: Shape) -> list[tuple[Part, int, int, str]]:
    """Every relation of ``rec`` once, as (parent, a, b, type)."""
    return [(p, a, b, t) for p in rec.parts() for a, b, t in sorted(_edge_set(p))]


def carried_input_edges(inp: Shape, rec: Shape, matching: Matching) -> list[tuple]:
    """The input relations whose endpoints are matched, as relations of ``rec``."""
    rec_parts = rec.parts()
    index_in_parent = {c.id: k for p in rec_parts for k, c in enumerate(p.children)}
    out = []
    for p in inp.parts():
        for i, j, typ in sorted(_edge_set(p)):
            ci, cj = p.children[i].id, p.children[j].id
            if ci in matching and cj in matching:
                q = rec_parts[matching[p.id]]
                out.append((q, index_in_parent[matching[ci]], index_in_parent[matching[cj]], typ))
    return out


# ---------------------------------------------------------------------------
# Everything for a pair, and the split summary


@dataclass(frozen=True)
class ReconstructionErrors:
    """The five errors of one input / reconstruction pair (E_rc, E_gc None without edges)."""

    name: str
    e_p: float
    e_h: float
    e_r: float
    e_rc: float | None
    e_gc: float | None
    matched: int
    input_parts: int
    reconstructed_parts: int
    rc_edges: int = 0
    gc_edges: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ReconstructionProtocol:
    """What the reconstruction numbers depend on; printed and saved with them."""

    matching: str = "top-down Hungarian on the training box distance (squared, area-weighted)"
    geometry: str = (
        f"non-squared chamfer of area-weighted unit-cube box samples ({EVAL_CUBE_PER_SIDE}^2"
        " a face), (forward + backward) / 2, over matched nodes incl. root"
    )
    hierarchy: str = "(unmatched input + unmatched reconstructed nodes) / input nodes"
    relations: str = "1 - F1, unordered edges, endpoints matched and type equal"
    consistency: str = (
        "symmetry: chamfer as geometry between mapped and target subtree leaf boxes,"
        " transform from the two reconstructed boxes; adjacency: exact solid box gap (FCL)"
    )
    averaging: str = "per shape, then mean over shapes (E_rc/E_gc over shapes with edges)"
    latent: str = "mean of z"
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def reconstruction_errors(
    inp: Shape, rec: Shape, matcher: ChildMatcher | None = None
) -> ReconstructionErrors:
    """All five errors of ``rec`` as a reconstruction of ``inp`` (module docstring)."""
    matching = top_down_matching(inp, rec, matcher)
    rc_edges = reconstructed_edges(rec)
    gc_edges = carried_input_edges(inp, rec, matching)
    return ReconstructionErrors(
        name=inp.name,
        e_p=geometry_error(inp, rec, matching),
        e_h=hierarchy_error(inp, rec, matching),
        e_r=relation_error(inp, rec, matching),
        e_rc=consistency_error(rec, rc_edges),
        e_gc=consistency_error(rec, gc_edges),
        matched=len(matching),
        input_parts=len(inp.parts()),
        reconstructed_parts=len(rec.parts()),
        rc_edges=len(rc_edges),
        gc_edges=len(gc_edges),
    )


def summarize(errors: Sequence[ReconstructionErrors]) -> dict[str, float | int | None]:
    """Mean of every error over shapes (module docstring), the shape counts and the
    number of edges E_rc / E_gc were measured on (E_gc: input edges with both endpoints
    matched)."""

    def mean(values: list[float | None]) -> float | None:
        kept = [v for v in values if v is not None]
        return float(np.mean(kept)) if kept else None

    return {
        "E_P": mean([e.e_p for e in errors]),
        "E_H": mean([e.e_h for e in errors]),
        "E_R": mean([e.e_r for e in errors]),
        "E_rc": mean([e.e_rc for e in errors]),
        "E_gc": mean([e.e_gc for e in errors]),
        "shapes": len(errors),
        "shapes_with_reconstructed_edges": sum(e.e_rc is not None for e in errors),
        "shapes_with_input_edges": sum(e.e_gc is not None for e in errors),
        "reconstructed_edges_scored": sum(e.rc_edges for e in errors),
        "input_edges_scored": sum(e.gc_edges for e in errors),
    }
