"""The ``partgraph`` command group.

Each topic's commands live in their own module, and those modules import heavy
libraries (numpy, trimesh, open3d, torch). So that ``partgraph --help`` and
``partgraph COMMAND --help`` start instantly, this file imports none of them: it only
lists the commands, in pipeline order, with where each one lives and its short help
(:data:`COMMANDS`). A command's module is imported when that command is run or asked
for its own help (the "lazily loading subcommands" pattern of the click docs).
"""

from __future__ import annotations

import importlib
from typing import NamedTuple

import click

from partgraph import __version__
from partgraph.errors import PartgraphError


class LazyCommand(NamedTuple):
    """Where a command lives (``"module:attribute"``) and its one-line help for the
    group's listing (the full first sentence; click shortens it to the terminal)."""

    target: str
    short_help: str


# Pipeline order. ``tests/test_cli_startup.py`` checks each short help against the real
# command's ``get_short_help_str()``, so edit the command's docstring and this together.
COMMANDS: dict[str, LazyCommand] = {
    "make-fixtures": LazyCommand(
        "cli.fixtures:make_fixtures_command",
        "Write procedural Chair/Table/StorageFurniture (and Bed) shapes in PartNet's folder"
        " format, each with a ground_truth.json of its built-in relations.",
    ),
    "build-dataset": LazyCommand(
        "cli.dataset:build_dataset_command",
        "Build a StructureNet-format dataset from the PartNet shape folders in PARTNET_ROOT "
        "(PARTNET_ROOT/data_v0/<anno_id>/ or PARTNET_ROOT/<anno_id>/).",
    ),
    "detect-relations": LazyCommand(
        "cli.relations:detect_relations_command",
        "Sibling adjacency and symmetry edges of one shape.",
    ),
    "export": LazyCommand(
        "cli.export:export_command",
        "Write the boxes (and points) of StructureNet hierarchy files as meshes coloured by "
        "semantic label, plus a PNG preview with several views and a legend.",
    ),
    "pretrain-parts": LazyCommand(
        "cli.pointcloud:pretrain_parts_command",
        "Pre-train the part autoencoder (PointNet encoder, MLP decoder) on every part cloud "
        "of DATASET's split; its encoder is then used frozen by `partgraph train "
        "--geometry pc`.",
    ),
    "train": LazyCommand(
        "cli.train:train_command",
        "Train the hierarchical graph VAE on DATASET: part boxes, or part point clouds with "
        "--geometry pc --part-encoder RUN (a pretrain-parts run).",
    ),
    "sample": LazyCommand(
        "cli.train:sample_command",
        "Sample COUNT shapes from the trained RUN (folder or checkpoint file).",
    ),
    "reconstruct": LazyCommand(
        "cli.train:reconstruct_command",
        "Encode SHAPE_JSON with RUN and decode it: writes <name>_recon.json, its box mesh and"
        " <name>_recon.png (input beside reconstruction).",
    ),
    "eval": LazyCommand(
        "cli.eval:eval_command",
        "Reconstruction errors (E_P, E_H, E_R, E_rc, E_gc) of RUN on a split, and with "
        "--generate the generation metrics (quality, coverage, MMD-CD, COV, 1-NNA); prints a "
        "table with the protocol and writes metrics.json.",
    ),
    "interpolate": LazyCommand(
        "cli.eval:interpolate_command",
        "Decode STEPS codes on the line between SHAPE_A's and SHAPE_B's codes (or, with "
        "--part, between their part subtrees' features inside SHAPE_A): step_XX.json, box "
        "meshes and interpolation.png in OUT.",
    ),
    "train-abstraction": LazyCommand(
        "cli.abstraction:train_abstraction_command",
        "Train a point-cloud or image encoder into the latent space of the trained box VAE "
        "RUN (kept frozen), so that its decoder abstracts clouds or images into part "
        "hierarchies.",
    ),
    "abstract": LazyCommand(
        "cli.abstraction:abstract_command",
        "Abstract the point cloud, mesh or image INPUT into a part hierarchy of boxes with the"
        " trained ABSTRACTION run: writes the hierarchy JSON, its boxes, a PNG and, for clouds"
        " and meshes, a per-point segmentation (PLY and labels).",
    ),
    "eval-abstraction": LazyCommand(
        "cli.abstraction:eval_abstraction_command",
        "Score the ABSTRACTION run on a held-out split: full and partial point inputs (or "
        "one render a shape), a retrieval baseline and the auto-encoder's own reconstruction "
        "(chamfer, E_P/E_H/E_R, segmentation accuracy of point inputs); prints a table and "
        "writes metrics.json.",
    ),
    "edit": LazyCommand(
        "cli.edit:edit_command",
        "Edit parts of the shape SHAPE.json (or point cloud) INPUT with the trained RUN, "
        "keeping its structure: writes the edited hierarchy, box meshes, a before / target / "
        "after PNG and a JSON report.",
    ),
}


def _shorten(text: str, limit: int) -> str:
    """Shorten ``text`` to ``limit`` characters the way click shortens a command's help
    in a group listing (whole words, ``...`` appended)."""
    if len(text) <= limit:
        return text
    if limit < len("..."):
        return "..."
    import textwrap

    return textwrap.shorten(text, limit, placeholder="...", break_on_hyphens=False)


class LazyGroup(click.Group):
    """A group whose commands are imported on first use, listed in pipeline order.

    ``lazy`` maps a command name to its :class:`LazyCommand`. The group's own help
    lists the commands from the stored short help, so it imports no command module.
    """

    def __init__(self, *args, lazy: dict[str, LazyCommand] | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy: dict[str, LazyCommand] = dict(lazy or {})

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Lazy commands in table order, then any added eagerly."""
        return list(self.lazy) + [name for name in self.commands if name not in self.lazy]

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """The command named ``cmd_name``, importing its module the first time."""
        if cmd_name not in self.commands and cmd_name in self.lazy:
            self.add_command(load_command(self.lazy[cmd_name].target), cmd_name)
        return self.commands.get(cmd_name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """The "Commands" section, as click writes it, without importing the modules."""
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(name) for name in names)
        rows = []
        for name in names:
            if name in self.lazy and name not in self.commands:
                rows.append((name, _shorten(self.lazy[name].short_help, limit)))
                continue
            command = self.get_command(ctx, name)
            if command is not None and not command.hidden:
                rows.append((name, command.get_short_help_str(limit)))
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def invoke(self, ctx: click.Context):
        """Run the command; a :class:`PartgraphError` (bad input or settings) is printed
        as one ``Error: ...`` line with exit status 1, without a traceback."""
        try:
            return super().invoke(ctx)
        except PartgraphError as exc:
            raise click.ClickException(str(exc)) from None


def load_command(target: str) -> click.Command:
    """Import ``"package.module:attribute"`` and return that click command."""
    module_name, _, attribute = target.partition(":")
    command = getattr(importlib.import_module(module_name), attribute)
    if not isinstance(command, click.Command):
        raise TypeError(f"{target} is not a click command")
    return command


@click.group(
    cls=LazyGroup,
    lazy=COMMANDS,
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.version_option(__version__, prog_name="partgraph")
def cli() -> None:
    """partgraph: part-annotated 3D shapes -> hierarchy-of-graphs datasets, and the
    hierarchical graph VAE (StructureNet) that learns from them."""


if __name__ == "__main__":
    cli(prog_name="partgraph")
