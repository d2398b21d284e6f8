"""Scoring detected relation edges against a fixture's ``ground_truth.json``.

Per relation type, over the sibling pairs of every parent listed in the ground
truth (pairs are unordered; a pair has one verdict per type):

* symmetries: a pair is scored when both parts have geometry and, with
  ``same_label_only``, the same label (the pairs a detector tests). A detected
  symmetry the ground truth does not list counts as correct when it holds
  geometrically (:func:`partgraph.relations.symmetry.symmetry_holds` with the
  detection's own params, tolerance ``sym_ratio`` x mean radius), else as a
  false positive;
* ``ADJ``: every pair, except those whose exact distance is within
  ``adj_margin`` (20%) of the threshold, where the verdict is too close to call.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from partgraph.geometry.distance import bounding_sphere
from partgraph.geometry.mesh import clean_mesh
from partgraph.hierarchy import EDGE_TYPES, Shape
from partgraph.relations.symmetry import symmetry_holds


@dataclass
class TypeCounts:
    """Confusion counts of one relation type. ``extra`` are detections missing from
    the ground truth that hold geometrically (counted as correct)."""

    tp: int = 0
    extra: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0
    excluded: int = 0

    def add(self, other: TypeCounts) -> None:
        for name in ("tp", "extra", "fp", "fn", "tn", "excluded"):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    @property
    def recall(self) -> float:
        positives = self.tp + self.fn
        return self.tp / positives if positives else 1.0

    @property
    def precision(self) -> float:
        detected = self.tp + self.extra + self.fp
        return (self.tp + self.extra) / detected if detected else 1.0


def empty_counts() -> dict[str, TypeCounts]:
    return {t: TypeCounts() for t in EDGE_TYPES}


def score_shape(
    shape: Shape,
    truth: dict,
    same_label_only: bool = True,
    sym_ratio: float = 0.05,
    adj_margin: float = 0.2,
) -> dict[str, TypeCounts]:
    """Confusion counts per type of the edges on ``shape``'s parents against the
    ground-truth dict ``truth`` (parsed ``ground_truth.json``); parts are matched by
    ``partnet_id``."""
    by_id = {p.partnet_id: p for p in shape.parts()}
    counts = empty_counts()
    for parent_truth in truth["parents"]:
        parent = by_id[parent_truth["id"]]
        index = {c.partnet_id: i for i, c in enumerate(parent.children)}
        listed: set[tuple[frozenset, str]] = set()
        adjacency: dict[frozenset, dict] = {}
        for rel in parent_truth["relations"]:
            pair = frozenset((index[rel["a"]], index[rel["b"]]))
            if rel["type"] == "ADJ":
                adjacency[pair] = rel
            else:
                listed.add((pair, rel["type"]))
        found = {}
        for edge in parent.edges:
            found.setdefault((frozenset((edge.part_a, edge.part_b)), edge.type), edge)
        meshes = [clean_mesh(c.subtree_mesh()) for c in parent.children]
        radii = [bounding_sphere(m.vertices)[1] if not m.is_empty else 0.0 for m in meshes]
        for i, j in itertools.combinations(range(len(parent.children)), 2):
            pair = frozenset((i, j))
            rel = adjacency.get(pair)
            if rel is not None:
                c = counts["ADJ"]
                if abs(rel["dist"] - rel["threshold"]) < adj_margin * rel["threshold"]:
                    c.excluded += 1
                else:
                    _tally(c, rel["adjacent"], (pair, "ADJ") in found, holds=False)
            if meshes[i].is_empty or meshes[j].is_empty:
                continue
            if same_label_only and parent.children[i].label != parent.children[j].label:
                continue
            for kind in ("REF_SYM", "ROT_SYM", "TRANS_SYM"):
                edge = found.get((pair, kind))
                truth_has = (pair, kind) in listed
                holds = False
                if edge is not None and not truth_has:
                    tol = sym_ratio * (radii[i] + radii[j]) / 2
                    holds = symmetry_holds(
                        kind, edge.params, meshes[edge.part_a], meshes[edge.part_b], tol
                    )
                _tally(counts[kind], truth_has, edge is not None, holds)
    return counts


def _tally(c: TypeCounts, truth: bool, detected: bool, holds: bool) -> None:
    if truth and detected:
        c.tp += 1
    elif truth:
        c.fn += 1
    elif detected:
        if holds:
            c.extra += 1
        else:
            c.fp += 1
    else:
        c.tn += 1
