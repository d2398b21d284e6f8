"""``partgraph make-fixtures``: procedural PartNet-format shapes with ground truth."""

from __future__ import annotations

import click

from partgraph.fixtures import PRESETS, FixtureError, generate, preset_categories


@click.command("make-fixtures")
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Output root; shapes are written to OUT/data_v0/<anno_id>/.",
)
@click.option(
    "--count",
    default=30,
    show_default=True,
    type=click.IntRange(min=0),
    help="Total number of shapes, split over the categories.",
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    type=int,
    help="Random seed: the same seed writes the same bytes.",
)
@click.option(
    "--categories",
    default=None,
    help="Comma-separated categories to generate [default: all of the preset's: "
    + ",".join(preset_categories("standard"))
    + ", and Bed for partnet-like/heavy].",
)
@click.option(
    "--preset",
    default="standard",
    show_default=True,
    type=click.Choice(PRESETS),
    help="standard: small clean boxes-and-cylinders shapes with exact ground truth;"
    " partnet-like: curved finely tessellated parts (5k-40k triangles a shape);"
    " heavy: 20k-200k triangles, up to 120 siblings, slivers, tiny screws,"
    " non-manifold fins; both with near-symmetric and alike-but-not-symmetric pairs.",
)
def make_fixtures_command(
    out_dir: str, count: int, seed: int, categories: str | None, preset: str
) -> None:
    """Write procedural Chair/Table/StorageFurniture (and Bed) shapes in PartNet's folder
    format, each with a ground_truth.json of its built-in relations."""
    cats = [c.strip() for c in (categories or "").split(",") if c.strip()] or None
    try:
        with click.progressbar(length=count, label="shapes") as bar:
            folders = generate(
                out_dir, count, seed, cats, progress=lambda _f: bar.update(1), preset=preset
            )
    except FixtureError as e:
        raise click.UsageError(str(e)) from e
    click.echo(f"wrote {len(folders)} shapes to {out_dir}/data_v0")
