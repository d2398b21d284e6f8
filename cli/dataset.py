"""``partgraph build-dataset``: PartNet shape folders -> a StructureNet-format dataset."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from partgraph.dataset import (
    BuildConfig,
    BuildConfigError,
    build_dataset,
    merge_dataset,
    parse_shard,
)
from partgraph.dataset.config import DEFAULT_SHAPE_TIMEOUT_S
from partgraph.dataset.fingerprint import BuildRefusedError
from partgraph.dataset.splits import SplitFileError
from partgraph.dataset.stats import REPORT_FILE, STATS_FILE


def _shard(ctx: click.Context, param: click.Parameter, value: str | None):
    if value is None:
        return None
    try:
        return parse_shard(value)
    except BuildConfigError as exc:
        raise click.BadParameter(str(exc)) from None


def _print_totals(stats: dict, out: Path) -> None:
    total = stats["total"]
    click.echo(
        f"dataset {out}: {total['found']} found, {total['written']} written"
        f" ({total['clean']} clean, {total['flagged']} flagged), {total['failed']} failed,"
        f" {total['pending']} pending; see {out / STATS_FILE} and {out / REPORT_FILE}"
    )


@click.command("build-dataset")
@click.argument("partnet_root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option(
    "--category",
    default="all",
    show_default=True,
    help="meta.json model_cat to build (case-insensitive), or 'all'.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Dataset root: <cat>_hier/, <cat>_geo/, stats.json, report.jsonl.",
)
@click.option(
    "--splits",
    default=None,
    help="Folder of PartNet <Cat>.{train,val,test}.json split files, or 'bundled'"
    " for the copies shipped with partgraph; default: hashed 7:1:2 split."
    " Shapes an official split does not list get the hashed split.",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes (default: all cores).",
)
@click.option(
    "--max-children",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="Most children per parent in the *_no_other_less_than_10_parts subset.",
)
@click.option(
    "--points",
    type=click.IntRange(min=1),
    default=1000,
    show_default=True,
    help="Surface samples per node.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Run seed; each shape samples with a seed from (seed, anno_id).",
)
@click.option(
    "--adj-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Adjacency: smallest surface distance below this x the pair's mean"
    " bounding-sphere radius.",
)
@click.option(
    "--sym-ratio",
    type=float,
    default=0.05,
    show_default=True,
    help="Symmetry: fitting error (largest point-to-surface distance between the mapped"
    " part and its partner, both ways) below this x the pair's mean bounding-sphere radius.",
)
@click.option(
    "--shape-timeout",
    type=click.FloatRange(min=0),
    default=DEFAULT_SHAPE_TIMEOUT_S,
    show_default=True,
    metavar="SECONDS",
    help="A shape taking longer is recorded as failed ('timeout after N s'), its worker"
    " replaced; a rerun retries it. 0: no limit (with --workers 1 the shapes then run"
    " in this process).",
)
@click.option(
    "--shard",
    callback=_shard,
    default=None,
    metavar="K/N",
    help="Build only shard K (0-based) of N, e.g. a Slurm array task; run --merge"
    " once every shard is done.",
)
@click.option(
    "--merge",
    is_flag=True,
    help="Build nothing: write split lists, semantics, stats.json and report.jsonl"
    " from what the shards left in --out.",
)
@click.option(
    "--dask-scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run the shapes on this Dask cluster (workers must see PARTNET_ROOT and"
    " --out at the same paths).",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="Rebuild every shape, also those already written (needed to change the"
    " settings of an existing --out).",
)
@click.option("--quiet", "-q", is_flag=True, help="No progress output.")
def build_dataset_command(
    partnet_root: Path,
    category: str,
    out: Path,
    splits: str | None,
    workers: int | None,
    max_children: int,
    points: int,
    seed: int,
    adj_ratio: float,
    sym_ratio: float,
    shape_timeout: float,
    shard: tuple[int, int] | None,
    merge: bool,
    dask_scheduler: str | None,
    overwrite: bool,
    quiet: bool,
) -> None:
    """Build a StructureNet-format dataset from the PartNet shape folders in PARTNET_ROOT
    (PARTNET_ROOT/data_v0/<anno_id>/ or PARTNET_ROOT/<anno_id>/).

    Every shape gets minimum-volume boxes and surface samples for every node and
    relation edges between siblings. Already written shapes are skipped (resume);
    bad shapes are listed in report.jsonl and never stop the run. A folder records
    the settings it was built with: a run with other settings is refused (use
    --overwrite or a new --out), and so is a second run on the same --out at once.
    """
    if merge and shard is not None:
        raise click.UsageError("--merge combines every shard; leave out --shard")
    try:
        config = BuildConfig(
            partnet_root=partnet_root,
            out=out,
            category=category,
            splits=splits,
            workers=workers,
            max_children=max_children,
            points=points,
            seed=seed,
            adj_ratio=adj_ratio,
            sym_ratio=sym_ratio,
            shape_timeout=shape_timeout or None,
            shard=shard,
            dask_scheduler=dask_scheduler,
            overwrite=overwrite,
            quiet=quiet,
        )
        if merge:
            _print_totals(merge_dataset(config), out)
            return
        summary = build_dataset(config)
    except BuildRefusedError as exc:  # a refusal (exit 1), not a usage error
        raise click.ClickException(str(exc)) from None
    except (BuildConfigError, SplitFileError) as exc:
        raise click.UsageError(str(exc)) from None
    except KeyboardInterrupt:
        # Shapes on disk are complete; only the dataset-wide files may be stale.
        click.echo(
            "interrupted while writing split lists and stats.json; run the same"
            " command again (or with --merge) to write them",
            err=True,
        )
        sys.exit(130)
    done = summary.written + summary.failed
    if summary.interrupted:
        click.echo(
            f"interrupted: {done} of {summary.to_process} shapes done this run"
            f" ({summary.written} written, {summary.failed} failed, {summary.skipped} already"
            f" written before); run the same command again to resume",
            err=True,
        )
        sys.exit(130)
    if not quiet:
        click.echo(
            f"built {done} shapes in {summary.wall_s:.1f} s ({summary.written} written,"
            f" {summary.failed} failed), {summary.skipped} already written",
            err=True,
        )
    if summary.stats is not None:
        _print_totals(summary.stats, out)
    else:
        click.echo(
            f"shard {shard[0]}/{shard[1]} done; after the last shard run the same"
            " command with --merge instead of --shard"
        )
