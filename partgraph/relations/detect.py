"""Relation edges between the children of every parent of a shape.

:func:`detect_sibling_relations` takes the meshes and labels of one parent's
children and returns :class:`partgraph.hierarchy.Edge` objects (a -> b once, a < b,
indices into the list); :func:`annotate_relations` does it for every parent of a
:class:`partgraph.hierarchy.Shape` from the children's subtree meshes.

Rules (StructureNet paper; docs/format.md section 2.4 for the params):

* ``ADJ``: exact smallest surface distance < ``adj_ratio`` x mean bounding-sphere
  radius of the two parts; ``dist`` = that distance;
* ``REF_SYM``, ``ROT_SYM``, ``TRANS_SYM``: a transform of that type maps a onto b
  with fitting error < ``sym_ratio`` x the same mean radius; ``dist`` = the error
  (shape units; :func:`partgraph.relations.symmetry.fitting_error`). By default
  only children with the same label are tested (``same_label_only``). Pairs are
  dropped before any fit only by necessary conditions of this rule
  (:func:`could_be_symmetric`, and :func:`could_be_translated` for translations).

Edges come sorted by (part_a, part_b, type in :data:`EDGE_TYPES` order), so the
output is deterministic. Children without geometry get no edges.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from partgraph.errors import PartgraphError
from partgraph.geometry import vec3
from partgraph.geometry.hull import may_be_translates
from partgraph.geometry.mesh import clean_mesh, clean_union
from partgraph.hierarchy import EDGE_TYPES, Box, Edge, Part, PartMesh, Shape
from partgraph.relations.adjacency import adjacency_distance, sibling_gaps
from partgraph.relations.features import (
    PartGeometry,
    SiblingError,
    join_copies,
    pair_threshold,
    prepare_siblings,
    relative_position,
)
from partgraph.relations.shared_params import shared_params
from partgraph.relations.symmetry import (
    SYMMETRY_TYPES,
    FitSettings,
    PendingParams,
    fit_copies,
    transform_from_params,
)


class RelationError(PartgraphError, ValueError):
    """Relations could not be computed; the message names the shape and the part."""


@dataclass(frozen=True)
class RelationConfig:
    """Thresholds and effort of relation detection.

    ``adj_ratio`` / ``sym_ratio``: thresholds as fractions of the mean
    bounding-sphere radius of the pair. ``same_label_only``: test symmetry only
    between siblings with the same label (StructureNet's rule). ``types``: which
    relation types to detect. ``samples`` and ``seed``: surface samples drawn per
    part for fitting. ``fit``: the transform search knobs.
    """

    adj_ratio: float = 0.05
    sym_ratio: float = 0.05
    same_label_only: bool = True
    types: tuple[str, ...] = EDGE_TYPES
    samples: int = 256
    seed: int = 0
    fit: FitSettings = field(default_factory=FitSettings)

    def __post_init__(self) -> None:
        for name in ("adj_ratio", "sym_ratio"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"RelationConfig.{name} must be a positive number, got {value!r}")
        unknown = [t for t in self.types if t not in EDGE_TYPES]
        if unknown:
            raise ValueError(f"RelationConfig.types: unknown {unknown}; expected {EDGE_TYPES}")
        if self.samples < 16:
            raise ValueError(f"RelationConfig.samples must be at least 16, got {self.samples}")


def could_be_symmetric(a: PartGeometry, b: PartGeometry, threshold: float) -> bool:
    """Sound pre-filter: False only when no rigid motion or mirror can map a within
    ``threshold`` of b both ways (two-way Hausdorff distance). The bounding-sphere
    radius moves by at most that distance, and the hulls' mean width, area and
    volume obey Steiner's bounds (:mod:`partgraph.geometry.hull`). Pairs that fail
    skip the transform search; every pair that passes is fitted."""
    if abs(a.radius - b.radius) > threshold:
        return False
    if a.copy[0] is b.copy[0]:  # copies of one part: equal measures pass any bound
        return True
    return a.hull.may_be_within(b.hull, threshold)


def could_be_translated(a: PartGeometry, b: PartGeometry, threshold: float) -> bool:
    """Sound pre-filter of translations: False only when no translation maps a within
    ``threshold`` of b both ways, because their widths along some fixed direction
    differ by more than twice that (:func:`~partgraph.geometry.hull.may_be_translates`):
    turned or mirrored copies (a ring of legs, left and right arms) skip the search."""
    return may_be_translates(a.widths, b.widths, threshold)


def pair_relations(
    a: PartGeometry,
    b: PartGeometry,
    test_symmetry: bool,
    config: RelationConfig,
    gap: float | None = None,
    axes: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    defer: Collection[str] = (),
) -> list[tuple[str, tuple[float, ...] | PendingParams, float]]:
    """(type, params, dist) of every relation that holds from part a to part b;
    ``gap``: a lower bound of their surface distance (:func:`sibling_gaps`), if known;
    ``axes``: rotation axes found between other siblings (:func:`fit_symmetry`);
    ``defer``: symmetry types whose params may come back pending, when shared from
    an earlier pair (:func:`~partgraph.relations.shared_params.shared_params`)."""
    found = []
    position = None  # the pair's relative position, found when first needed
    if "ADJ" in config.types:
        threshold = pair_threshold(a, b, config.adj_ratio)
        if gap is None or gap < threshold:
            position = relative_position(a, b)
        distance = adjacency_distance(a, b, threshold, gap, position)
        if distance is not None:
            found.append(("ADJ", (), distance))
    if not test_symmetry:
        return found
    threshold = pair_threshold(a, b, config.sym_ratio)
    if not could_be_symmetric(a, b, threshold):
        return found
    position = position or relative_position(a, b)
    for kind in ("TRANS_SYM", "REF_SYM", "ROT_SYM"):  # cheapest search first
        if kind not in config.types:
            continue
        if kind == "TRANS_SYM" and not could_be_translated(a, b, threshold):
            continue
        fit = fit_copies(kind, a, b, threshold, config.fit, position, axes, kind in defer)
        if fit is not None and fit.error < threshold:
            found.append((kind, fit.params, fit.error))
    return found


def _join_exact_copies(
    parts: list[PartGeometry | None],
    i: int,
    j: int,
    found: list[tuple[str, tuple[float, ...], float]],
    config: RelationConfig,
) -> None:
    """After the first pair of two copy classes, join them when a symmetry found has
    no error to speak of and carries one surface exactly onto the other
    (:func:`~partgraph.relations.features.join_copies`): the later pairs of the two
    classes then reuse each other's measurements."""
    a, b = parts[i], parts[j]
    if a.copy[0] is b.copy[0]:
        return
    limit = 1e-3 * pair_threshold(a, b, config.sym_ratio)
    for kind, params, dist in found:
        if kind != "ADJ" and dist <= limit:
            if join_copies(parts, a, b, *transform_from_params(kind, params)):
                return


MAX_KNOWN_AXES = 8
"""Rotation axes a parent's sibling pairs remember for later pairs (the first found)."""


def _remember_axes(
    axes: list[tuple[np.ndarray, np.ndarray]],
    found: list[tuple[str, tuple[float, ...], float]],
    scale: float,
) -> None:
    """Add the axis line of every rotation found that is not known yet (same direction
    up to sign and through the same points, to 1e-9 of ``scale``)."""
    for kind, params, _ in found:
        if kind != "ROT_SYM" or len(axes) >= MAX_KNOWN_AXES:
            continue
        pivot, axis = params[:3], params[3:6]
        # Plain floats: this runs for every rotation found.
        if not any(_same_line(pivot, axis, p.tolist(), u.tolist(), scale) for p, u in axes):
            axes.append((np.array(pivot), np.array(axis)))


def _same_line(
    pivot: vec3.Vec, axis: vec3.Vec, other_pivot: vec3.Vec, other_axis: vec3.Vec, scale: float
) -> bool:
    """Whether two axis lines (a point and a unit direction each) are one, to 1e-9."""
    if abs(abs(vec3.dot(axis, other_axis)) - 1.0) > 1e-9:
        return False
    return vec3.norm(vec3.cross(vec3.sub(pivot, other_pivot), other_axis)) <= 1e-9 * scale


def detect_from_geometry(
    parts: list[PartGeometry | None], labels: list[str], config: RelationConfig
) -> list[Edge]:
    """Edges between prepared parts (None: a part without geometry, no edges), sorted
    by (part_a, part_b, type in :data:`EDGE_TYPES` order): pairs are visited in that
    order and each pair's edges sorted by type."""
    rows = []
    axes: list[tuple[np.ndarray, np.ndarray]] = []
    # Plain floats: one lookup a pair.
    gaps = sibling_gaps(parts).tolist() if "ADJ" in config.types else None
    for i in range(len(parts)):
        for j in range(i + 1, len(parts)):
            if parts[i] is None or parts[j] is None:
                continue
            symmetric = not config.same_label_only or labels[i] == labels[j]
            gap = gaps[i][j] if gaps is not None else None
            defer = _deferrable(parts[i], parts[j], axes)
            found = pair_relations(parts[i], parts[j], symmetric, config, gap, axes, defer)
            if not found:
                continue
            _remember_axes(axes, found, max(parts[i].radius, parts[j].radius))
            found.sort(key=lambda relation: _TYPE_ORDER[relation[0]])
            rows.extend((i, j, kind, params, dist) for kind, params, dist in found)
            _join_exact_copies(parts, i, j, found, config)
    return _edges(rows)


def _deferrable(
    a: PartGeometry, b: PartGeometry, axes: Sequence[tuple[np.ndarray, np.ndarray]]
) -> tuple[str, ...]:
    """The symmetry types whose params no later step of the pair loop reads: none
    between two copy classes (a join may need them); a rotation's only once
    :data:`MAX_KNOWN_AXES` axes are remembered."""
    if a.copy[0] is not b.copy[0]:
        return ()
    if len(axes) < MAX_KNOWN_AXES:
        return _NO_ROTATION
    return SYMMETRY_TYPES


_NO_ROTATION = tuple(t for t in SYMMETRY_TYPES if t != "ROT_SYM")


def _edges(rows: list[tuple[int, int, str, Any, float]]) -> list[Edge]:
    """The edges of (part_a, part_b, type, params, dist) rows, pending params computed."""
    waiting = [k for k, row in enumerate(rows) if isinstance(row[3], PendingParams)]
    for k, params in zip(waiting, shared_params([rows[k][3] for k in waiting]), strict=True):
        rows[k] = (*rows[k][:3], params, rows[k][4])
    return [Edge(i, j, kind, params, dist) for i, j, kind, params, dist in rows]


_TYPE_ORDER = {t: k for k, t in enumerate(EDGE_TYPES)}


def detect_sibling_relations(
    meshes: list[PartMesh],
    labels: list[str],
    config: RelationConfig | None = None,
    boxes: list[Box | None] | None = None,
) -> list[Edge]:
    """Relation edges between sibling parts.

    ``meshes`` (one per sibling, the part's full geometry) and ``labels`` are
    parallel lists; ``boxes`` optionally gives already fitted boxes (else they are
    fitted here). Returns edges a -> b (a < b, indices into the lists) sorted by
    (a, b, type). Raises ValueError when the lists differ in length.
    """
    config = config or RelationConfig()
    if len(meshes) != len(labels):
        raise ValueError(f"{len(meshes)} meshes but {len(labels)} labels")
    if boxes is not None and len(boxes) != len(meshes):
        raise ValueError(f"{len(meshes)} meshes but {len(boxes)} boxes")
    parts = prepare_siblings(meshes, labels, config.samples, config.seed, boxes)
    return detect_from_geometry(parts, labels, config)


def _clean_subtree(part: Part) -> PartMesh:
    """The cleaned subtree mesh of ``part``: the :func:`clean_union` of its nodes' cleaned
    meshes (the same as cleaning the concatenation, without measuring again the
    triangles of meshes already clean)."""
    return clean_union([clean_mesh(p.mesh) for p in part.preorder() if p.mesh is not None])


def annotate_relations(
    shape: Shape,
    config: RelationConfig | None = None,
    meshes: Sequence[PartMesh] | None = None,
    hulls: Mapping[int, np.ndarray] | None = None,
) -> None:
    """Set ``part.edges`` on every part of ``shape`` (empty on leaves and on parents
    with fewer than two children with geometry), from the children's subtree
    meshes. Boxes already on the children are reused, and so are the cleaned
    subtree ``meshes`` (by part id, :func:`~partgraph.geometry.mesh.clean_subtree_meshes`)
    and the subtree ``hulls`` (part id -> hull vertices) when given. Deterministic."""
    config = config or RelationConfig()
    for parent in shape.parts():
        if len(parent.children) < 2:
            parent.edges = []
            continue
        children = parent.children
        labels = [c.label for c in children]
        try:
            parts = prepare_siblings(
                [meshes[c.id] if meshes is not None else _clean_subtree(c) for c in children],
                labels,
                config.samples,
                config.seed,
                [c.box for c in children],
                [hulls.get(c.id) for c in children] if hulls is not None else None,
            )
        except SiblingError as exc:
            child = children[exc.index]
            raise RelationError(
                f"shape {shape.name}, part {child.id} ({child.full_label}): {exc}"
            ) from exc
        parent.edges = detect_from_geometry(parts, labels, config)
