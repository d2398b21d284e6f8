"""``partgraph detect-relations``: adjacency and symmetry edges of one shape.

The table and the JSON name every part by its node id (its preorder index in the
shape, root = 0) and label, and give for every edge the measured value, what it
measures, the threshold it was compared with and the ratio value / threshold.
docs/detect-relations.md describes both outputs field by field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import click

from partgraph.geometry.distance import bounding_sphere
from partgraph.geometry.mesh import clean_mesh
from partgraph.hierarchy import Edge, Part, Shape
from partgraph.io.atomic import write_text_atomic
from partgraph.relations.detect import RelationConfig, RelationError, annotate_relations
from partgraph.relations.meshfile import SPLIT_MODES, MeshFileError, read_mesh_parts

JSON_SCHEMA = 1
"""Version of the ``--json`` layout; bumped when a key changes meaning or goes away."""

INDEX_NOTE = (
    "part_a and part_b are positions (0-based) in the parent's children list, as in"
    " StructureNet files; id_a and id_b are the node ids of those two children (the"
    " ids used as parents keys and in children lists: preorder index, root = 0)."
)

MEASURES = {"ADJ": "distance"}
"""What an edge's ``dist`` measures: ``distance`` for ADJ, ``fit_error`` otherwise."""


# ---------------------------------------------------------------------------
# Loading


def _not_a_shape_folder(path: Path) -> str:
    """Why ``path`` (a folder without result_after_merging.json) is not one shape,
    with a hint of what to pass instead."""
    from partgraph.io.partnet import HIERARCHY_FILE, find_shape_folders

    message = f"{path}: no {HIERARCHY_FILE} here, so this is not a PartNet shape folder."
    built = sorted(p.name for p in path.glob("*_hier") if p.is_dir())
    if built:
        return (
            f"{message} It looks like a built dataset ({', '.join(built)}/), whose"
            " <cat>_hier/<id>.json files already hold every node's edges. detect-relations"
            " takes one raw PartNet shape folder (from the PartNet root the dataset was"
            " built from) or one mesh file."
        )
    shapes = find_shape_folders(path)
    if shapes:
        return (
            f"{message} It holds {_plural(len(shapes), 'PartNet shape folder')};"
            f" detect-relations takes one of them, e.g.: partgraph detect-relations {shapes[0]}"
        )
    return (
        f"{message} Expected one PartNet shape folder (holding {HIERARCHY_FILE}, meta.json"
        " and objs/) or one mesh file."
    )


def _load(path: Path, split: str) -> Shape:
    if path.is_dir():
        from partgraph.io.partnet import HIERARCHY_FILE, PartNetError, read_partnet_shape

        if not (path / HIERARCHY_FILE).is_file():
            raise click.ClickException(_not_a_shape_folder(path))
        try:
            return read_partnet_shape(path)
        except PartNetError as exc:
            raise click.ClickException(f"cannot read PartNet folder: {exc}") from exc
    try:
        shape = read_mesh_parts(path, split)
    except MeshFileError as exc:
        raise click.ClickException(str(exc)) from exc
    if len(shape.root.children) < 2:
        hint = " (try --split components)" if split == "objects" else ""
        raise click.ClickException(
            f"{path}: {len(shape.root.children)} part(s) found with --split {split};"
            f" relations need at least two{hint}"
        )
    return shape


# ---------------------------------------------------------------------------
# What each edge measured, against which threshold


def part_radius(part: Part) -> float:
    """A part's radius as the relation tests see it: the minimal enclosing sphere of
    its cleaned subtree mesh (the same clean-up as
    :func:`partgraph.relations.features.prepare_part`)."""
    return float(bounding_sphere(clean_mesh(part.subtree_mesh()).vertices)[1])


@dataclass(frozen=True)
class EdgeRow:
    """One detected edge with its parts and the threshold it passed."""

    edge: Edge
    a: Part
    b: Part
    measure: str
    threshold: float

    @property
    def ratio(self) -> float:
        """value / threshold (below 1 for every detected edge)."""
        return self.edge.dist / self.threshold if self.threshold > 0 else math.inf


class RelationReport:
    """The edges of an annotated shape, ready to print as a table or JSON.

    ``config`` must be the one the shape was annotated with: the thresholds shown
    are recomputed from its ratios and the parts' radii (cached per part).
    """

    def __init__(self, shape: Shape, config: RelationConfig | None = None) -> None:
        self.shape = shape
        self.config = config or RelationConfig()
        self._radii: dict[int, float] = {}
        self.rows: dict[int, list[EdgeRow]] = {
            parent.id: [self._row(parent, e) for e in parent.edges]
            for parent in shape.parts()
            if parent.children
        }

    def _radius(self, part: Part) -> float:
        if part.id not in self._radii:
            self._radii[part.id] = part_radius(part)
        return self._radii[part.id]

    def _row(self, parent: Part, edge: Edge) -> EdgeRow:
        a, b = parent.children[edge.part_a], parent.children[edge.part_b]
        ratio = self.config.adj_ratio if edge.type == "ADJ" else self.config.sym_ratio
        threshold = ratio * (self._radius(a) + self._radius(b)) / 2.0
        return EdgeRow(edge, a, b, MEASURES.get(edge.type, "fit_error"), threshold)

    def table(self) -> str:
        """One block per parent (single-child parents get one line), then a legend."""
        parents = [p for p in self.shape.parts() if p.children]
        blocks = [_parent_block(p, self.rows[p.id]) for p in parents]
        return "\n\n".join([*blocks, _legend(self.config)])

    def as_dict(self) -> dict:
        """The ``--json`` document (see docs/detect-relations.md)."""
        parents = {}
        for parent in self.shape.parts():
            if parent.children:
                parents[str(parent.id)] = {
                    "label": parent.full_label or parent.label,
                    "children": [c.id for c in parent.children],
                    "child_labels": [c.label for c in parent.children],
                    "edges": [_edge_dict(row) for row in self.rows[parent.id]],
                }
        return {
            "schema": JSON_SCHEMA,
            "shape": self.shape.name,
            "thresholds": {
                "adj_ratio": self.config.adj_ratio,
                "sym_ratio": self.config.sym_ratio,
                "same_label_only": self.config.same_label_only,
            },
            "index_note": INDEX_NOTE,
            "parents": parents,
        }

    def json(self) -> str:
        """:meth:`as_dict` as deterministic JSON text."""
        return json.dumps(self.as_dict(), indent=1, allow_nan=False) + "\n"


def _edge_dict(row: EdgeRow) -> dict:
    e = row.edge
    return {
        "part_a": e.part_a,
        "part_b": e.part_b,
        "id_a": row.a.id,
        "id_b": row.b.id,
        "label_a": row.a.label,
        "label_b": row.b.label,
        "type": e.type,
        "params": [float(v) for v in e.params],
        "dist": float(e.dist),
        "measure": row.measure,
        "threshold": float(row.threshold),
        "ratio": float(row.ratio),
    }


# ---------------------------------------------------------------------------
# Table


def _plural(count: int, word: str) -> str:
    if count == 1:
        return f"1 {word}"
    return f"{count} {word + 'ren' if word.endswith('child') else word + 's'}"


def _vec(values) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in values) + ")"


def describe_params(edge: Edge) -> str:
    """Short readable form of an edge's params."""
    p = edge.params
    if edge.type == "TRANS_SYM":
        return f"t={_vec(p[:3])}"
    if edge.type == "REF_SYM":
        return f"normal={_vec(p[3:6])} point={_vec(p[:3])}"
    if edge.type == "ROT_SYM":
        return f"axis={_vec(p[3:6])} angle={math.degrees(p[6]):.1f}deg pivot={_vec(p[:3])}"
    return ""


def _name(part: Part) -> str:
    return f"#{part.id} {part.label}"


def _parent_block(parent: Part, rows: list[EdgeRow]) -> str:
    head = f"parent {parent.id} {parent.full_label or parent.label}"
    if len(parent.children) == 1:
        return f"{head} (1 child: no sibling relations)"
    counts = f"({_plural(len(parent.children), 'child')}, {_plural(len(rows), 'edge')})"
    if not rows:
        return f"{head} {counts}\n  (no relations)"
    width = max(len(_name(p)) for row in rows for p in (row.a, row.b))
    lines = [
        f"{head} {counts}",
        f"  {'a':<{width}}  {'b':<{width}}  {'type':<9}  {'measure':<9}"
        f"  {'value':>8}  {'threshold':>9}  {'ratio':>5}  params",
    ]
    for row in rows:
        lines.append(
            f"  {_name(row.a):<{width}}  {_name(row.b):<{width}}  {row.edge.type:<9}"
            f"  {row.measure.replace('_', ' '):<9}  {row.edge.dist:8.2e}"
            f"  {row.threshold:9.2e}  {row.ratio:5.2f}  {describe_params(row.edge)}".rstrip()
        )
    return "\n".join(lines)


def _legend(config: RelationConfig) -> str:
    pairs = (
        "siblings with the same label only (--all-pairs: every pair)"
        if config.same_label_only
        else "every pair of siblings (--all-pairs)"
    )
    return "\n".join(
        [
            "ids: 'parent N' and '#N' are node ids (preorder index in the shape, root = 0),",
            "  the ids of the JSON's parents keys and children lists.",
            "value: ADJ = distance, the smallest distance between the two parts' surfaces;",
            "  symmetries = fit error, the largest distance from one part, mapped by the",
            "  symmetry, to the other part's surface, both ways (shape units).",
            "threshold = k x (r_a + r_b) / 2, r = a part's minimal enclosing sphere radius,",
            f"  k = {config.adj_ratio:g} for ADJ (--adj-ratio), {config.sym_ratio:g} for"
            f" symmetries (--sym-ratio).",
            f"symmetry is tested between {pairs}.",
            "ratio = value / threshold: an edge is kept when it is below 1.",
        ]
    )


def format_table(shape: Shape, config: RelationConfig | None = None) -> str:
    """The printed table of an annotated shape (``config``: the one it was annotated
    with; default thresholds when None)."""
    return RelationReport(shape, config).table()


def edges_json(shape: Shape, config: RelationConfig | None = None) -> str:
    """The ``--json`` text of an annotated shape: StructureNet's edge layout keyed by
    parent id, plus node ids, labels, thresholds and ratios (deterministic text)."""
    return RelationReport(shape, config).json()


# ---------------------------------------------------------------------------
# Command


@click.command("detect-relations")
@click.argument("path", type=click.Path(exists=True, path_type=Path))
@click.option(
    "--split",
    type=click.Choice(list(SPLIT_MODES)),
    default="objects",
    show_default=True,
    help="Mesh files: parts are the file's objects/groups/scene nodes, or its"
    " connected components.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Also write the edges to this file: StructureNet's layout keyed by parent node"
    " id, plus node ids, labels, thresholds and ratios (docs/detect-relations.md).",
)
@click.option(
    "--adj-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Adjacency threshold: two parts are adjacent when their surfaces come closer"
    " than this fraction of the pair's mean bounding-sphere radius.",
)
@click.option(
    "--sym-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Symmetry threshold, the same fraction of the pair's mean bounding-sphere radius,"
    " for the fit error: the largest distance from one part, mapped by the symmetry, to"
    " the other part's surface, both ways.",
)
@click.option(
    "--all-pairs",
    is_flag=True,
    help="Test symmetry between all siblings, not only those with the same label.",
)
def detect_relations_command(path, split, json_path, adj_ratio, sym_ratio, all_pairs) -> None:
    """Sibling adjacency and symmetry edges of one shape.

    Detects adjacency and reflective / rotational / translational symmetry between
    the sibling parts of PATH: one PartNet shape folder (the one holding
    result_after_merging.json), or one mesh file (.obj, .ply, .glb, .stl, ...) whose
    objects, groups or scene nodes (or, with --split components, connected
    components) are the parts.

    Prints one block per parent: each edge with its two parts (node id and label),
    the measured value (distance for ADJ, fit error for symmetries), the threshold
    and the ratio value / threshold."""
    try:
        config = RelationConfig(
            adj_ratio=adj_ratio, sym_ratio=sym_ratio, same_label_only=not all_pairs
        )
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc
    shape = _load(path, split)
    if not any(len(p.children) >= 2 for p in shape.parts()):
        raise click.ClickException(f"{path}: no part has two or more children; nothing to relate")
    try:
        annotate_relations(shape, config)
    except (RelationError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    report = RelationReport(shape, config)
    click.echo(report.table())
    if json_path is not None:
        write_text_atomic(json_path, report.json())
        click.echo(f"\nwrote {_plural(shape.num_edges(), 'edge')} to {json_path}")
