"""The ``partgraph`` command group. Each topic's commands live in their own module."""

from __future__ import annotations

import click

from partgraph import __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="partgraph")
def cli() -> None:
    """partgraph: part-annotated 3D shapes -> hierarchy-of-graphs datasets, and the
    hierarchical graph VAE (StructureNet) that learns from them."""


# Commands register here, one line each, in pipeline order.
from cli.export import export_command  # noqa: E402

cli.add_command(export_command)
from cli.dataset import build_dataset_command  # noqa: E402

cli.add_command(build_dataset_command)
from cli.fixtures import make_fixtures_command  # noqa: E402

cli.add_command(make_fixtures_command)

from cli.relations import detect_relations_command  # noqa: E402

cli.add_command(detect_relations_command)
from cli.pointcloud import pretrain_parts_command  # noqa: E402

cli.add_command(pretrain_parts_command)
from cli.train import reconstruct_command, sample_command, train_command  # noqa: E402

cli.add_command(train_command)
cli.add_command(sample_command)
cli.add_command(reconstruct_command)
from cli.eval import eval_command, interpolate_command  # noqa: E402

cli.add_command(eval_command)
cli.add_command(interpolate_command)
