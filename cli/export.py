"""``partgraph export``: box meshes and a PNG preview of hierarchy files."""

from __future__ import annotations

from pathlib import Path

import click

from partgraph.export import export_shape, render_preview
from partgraph.io.semantics import canonical_category
from partgraph.io.structurenet import (
    attach_points,
    read_points_npz,
    read_shape_json,
)


def _category_of(json_path: Path) -> str:
    """``chair_hier/12.json`` -> ``Chair`` (the StructureNet folder naming)."""
    folder = json_path.parent.name
    return canonical_category(folder[: -len("_hier")]) if folder.endswith("_hier") else ""


def _load(json_path: Path, category: str | None, with_points: bool):
    shape = read_shape_json(json_path, category=category or _category_of(json_path))
    npz = json_path.parent.parent / f"{json_path.parent.name[:-5]}_geo" / f"{json_path.stem}.npz"
    if with_points and json_path.parent.name.endswith("_hier") and npz.is_file():
        attach_points(shape, read_points_npz(npz))
    return shape


@click.command("export")
@click.argument("shapes", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Output folder (default: beside each JSON file).",
)
@click.option(
    "--format",
    "mesh_format",
    type=click.Choice(["obj", "ply", "glb"]),
    default="glb",
    show_default=True,
)
@click.option("--category", default=None, help="Category for colours (default: from the folder).")
@click.option(
    "--points/--no-points",
    default=True,
    show_default=True,
    help="Also export the npz point samples found beside a dataset's hierarchy file.",
)
@click.option("--png/--no-png", default=True, show_default=True, help="Write a PNG preview.")
def export_command(shapes, out_dir, mesh_format, category, points, png) -> None:
    """Write the boxes (and points) of StructureNet hierarchy files as meshes coloured by
    semantic label, plus a PNG preview with several views and a legend."""
    for name in shapes:
        json_path = Path(name)
        shape = _load(json_path, category, points)
        target = Path(out_dir) if out_dir else json_path.parent
        written = export_shape(shape, target / f"{json_path.stem}.{mesh_format}")
        if png:
            written.append(render_preview([shape], target / f"{json_path.stem}.png"))
        for path in written:
            click.echo(str(path))
