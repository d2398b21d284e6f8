"""The ``partgraph`` command group. Each topic's commands live in their own module;
this file only lists them, in pipeline order."""

from __future__ import annotations

import click

from cli.dataset import build_dataset_command
from cli.eval import eval_command, interpolate_command
from cli.export import export_command
from cli.fixtures import make_fixtures_command
from cli.pointcloud import pretrain_parts_command
from cli.relations import detect_relations_command
from cli.train import reconstruct_command, sample_command, train_command
from partgraph import __version__


class _PipelineOrderGroup(click.Group):
    """Lists commands in the order they were added (pipeline order), not alphabetically."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(self.commands)


@click.group(cls=_PipelineOrderGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="partgraph")
def cli() -> None:
    """partgraph: part-annotated 3D shapes -> hierarchy-of-graphs datasets, and the
    hierarchical graph VAE (StructureNet) that learns from them."""


for command in (
    make_fixtures_command,
    build_dataset_command,
    detect_relations_command,
    export_command,
    pretrain_parts_command,
    train_command,
    sample_command,
    reconstruct_command,
    eval_command,
    interpolate_command,
):
    cli.add_command(command)
