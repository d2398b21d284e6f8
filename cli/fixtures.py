"""``partgraph make-fixtures``: procedural PartNet-format shapes with ground truth."""

from __future__ import annotations

import click

from partgraph.fixtures import CATEGORIES, FixtureError, generate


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
    default=",".join(CATEGORIES),
    show_default=True,
    help="Comma-separated categories to generate.",
)
def make_fixtures_command(out_dir: str, count: int, seed: int, categories: str) -> None:
    """Write procedural Chair/Table/StorageFurniture shapes in PartNet's folder format,
    each with a ground_truth.json of its built-in relations."""
    cats = [c.strip() for c in categories.split(",") if c.strip()]
    try:
        with click.progressbar(length=count, label="shapes") as bar:
            folders = generate(out_dir, count, seed, cats, progress=lambda _f: bar.update(1))
    except FixtureError as e:
        raise click.UsageError(str(e)) from e
    click.echo(f"wrote {len(folders)} shapes to {out_dir}/data_v0")
