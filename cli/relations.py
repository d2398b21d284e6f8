"""``partgraph detect-relations``: adjacency and symmetry edges of one shape."""

from __future__ import annotations

import json
import math
from pathlib import Path

import click

from partgraph.hierarchy import Edge, Part, Shape
from partgraph.io.atomic import write_text_atomic
from partgraph.relations.detect import RelationConfig, RelationError, annotate_relations
from partgraph.relations.meshfile import SPLIT_MODES, MeshFileError, read_mesh_parts


def _load(path: Path, split: str) -> Shape:
    if path.is_dir():
        from partgraph.io.partnet import PartNetError, read_partnet_shape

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


def _name(part: Part, index: int) -> str:
    return f"{index}:{part.label}"


def format_table(shape: Shape) -> str:
    """One block per parent with children: its edges, or '(no relations)'."""
    blocks = []
    for parent in shape.parts():
        if len(parent.children) < 2:
            continue
        lines = [
            f"parent {parent.id} {parent.full_label or parent.label}"
            f" ({len(parent.children)} children, {len(parent.edges)} edges)"
        ]
        if not parent.edges:
            lines.append("  (no relations)")
        else:
            width = max(
                len(_name(parent.children[i], i))
                for e in parent.edges
                for i in (e.part_a, e.part_b)
            )
            lines.append(f"  {'a':<{width}}  {'b':<{width}}  {'type':<9}  {'dist':>9}  params")
            for e in parent.edges:
                a = _name(parent.children[e.part_a], e.part_a)
                b = _name(parent.children[e.part_b], e.part_b)
                row = f"  {a:<{width}}  {b:<{width}}  {e.type:<9}  {e.dist:9.2e}"
                lines.append(f"{row}  {describe_params(e)}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def edges_json(shape: Shape) -> str:
    """Edges in StructureNet's layout, keyed by parent id (deterministic text)."""
    out = {}
    for parent in shape.parts():
        if not parent.children:
            continue
        out[str(parent.id)] = {
            "label": parent.full_label or parent.label,
            "children": [c.id for c in parent.children],
            "edges": [
                {
                    "part_a": e.part_a,
                    "part_b": e.part_b,
                    "type": e.type,
                    "params": [float(v) for v in e.params],
                    "dist": float(e.dist),
                }
                for e in parent.edges
            ],
        }
    return json.dumps({"shape": shape.name, "parents": out}, indent=1, allow_nan=False) + "\n"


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
    help="Also write the edges (StructureNet layout, keyed by parent id) to this file.",
)
@click.option(
    "--adj-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Adjacency threshold, as a fraction of the pair's mean bounding-sphere radius.",
)
@click.option(
    "--sym-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Symmetry fitting-error threshold, same scale.",
)
@click.option(
    "--all-pairs",
    is_flag=True,
    help="Test symmetry between all siblings, not only those with the same label.",
)
def detect_relations_command(path, split, json_path, adj_ratio, sym_ratio, all_pairs) -> None:
    """Detect adjacency and reflective / rotational / translational symmetry between
    sibling parts of PATH: a PartNet shape folder, or one mesh file (.obj, .ply,
    .glb, .stl, ...) whose objects, groups or scene nodes (or, with --split
    components, connected components) are the parts. Prints a table per parent."""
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
    click.echo(format_table(shape))
    if json_path is not None:
        write_text_atomic(json_path, edges_json(shape))
        click.echo(f"\nwrote {shape.num_edges()} edges to {json_path}")
