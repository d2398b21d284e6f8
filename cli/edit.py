"""``partgraph edit``: structure-preserving editing of a box shape or a point cloud."""

from __future__ import annotations

import click

from partgraph_model.applications.edit.optimise import EditSettings

_DEFAULTS = EditSettings()
_EDIT_OPTIONS = ("--translate", "--scale", "--rotate")


class EditCommand(click.Command):
    """A command that also records the order of ``--part`` and the edit options, so
    that each ``--translate`` / ``--scale`` / ``--rotate`` applies to the ``--part``
    before it (click itself groups a repeated option's values, losing the order)."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.meta["edit_tokens"] = _option_tokens(args)
        return super().parse_args(ctx, args)


def _option_tokens(args: list[str]) -> list[tuple[str, str]]:
    """(option, value) of every ``--part`` and edit option, in command-line order."""
    names = ("--part", *_EDIT_OPTIONS)
    out, k = [], 0
    while k < len(args):
        arg = args[k]
        name, sep, value = arg.partition("=")
        if arg == "--":
            break
        if name in names and sep:
            out.append((name, value))
        elif arg in names and k + 1 < len(args):
            out.append((arg, args[k + 1]))
            k += 1
        k += 1
    return out


def group_edits(tokens: list[tuple[str, str]]):
    """The PartEdits of (option, value) tokens: each edit option applies to the
    ``--part`` before it; UsageError for an edit option before any ``--part`` or given
    twice for one part."""
    from partgraph_model.edit import PartEdit, parse_rotation, parse_vector

    groups: list[dict] = []
    for name, value in tokens:
        if name == "--part":
            groups.append({"selector": value})
            continue
        if not groups:
            raise click.UsageError(f"{name} {value}: give --part SELECTOR before its edits")
        key = name.lstrip("-")
        if key in groups[-1]:
            raise click.UsageError(f"--part {groups[-1]['selector']}: {name} given twice")
        if key == "rotate":
            groups[-1][key] = parse_rotation(value)
        else:
            groups[-1][key] = parse_vector(value, f"--part {groups[-1]['selector']}: {name}")
    return [PartEdit(**g) for g in groups]


@click.command("edit", cls=EditCommand)
@click.argument("run", type=click.Path(exists=True))
@click.argument("input_path", metavar="INPUT", type=click.Path(exists=True, dir_okay=False))
@click.option("--part", "parts", multiple=True, metavar="SELECTOR",
              help="Part to edit: a node id of the reconstruction or a label path (leg,"
                   " chair_base/.../leg; [K] picks one of several). Repeat per part.")  # fmt: skip
@click.option("--translate", multiple=True, metavar="DX,DY,DZ",
              help="Move the part's box (shape units).")  # fmt: skip
@click.option("--scale", multiple=True, metavar="SX,SY,SZ",
              help="Scale the box about its centre along world x, y, z (factors > 0).")  # fmt: skip
@click.option("--rotate", multiple=True, metavar="AXIS,DEGREES",
              help="Rotate the box about its centre around world axis x, y or z.")  # fmt: skip
@click.option("--out", default=".", show_default=True, type=click.Path(file_okay=False))
@click.option("--steps", default=_DEFAULTS.steps, show_default=True, help="Adam steps on z.")
@click.option("--lr", default=_DEFAULTS.lr, show_default=True, help="Adam learning rate.")
@click.option("--latent-weight", default=_DEFAULTS.latent_weight, show_default=True,
              help="Weight of ||z - z*||^2.")  # fmt: skip
@click.option("--edit-weight", default=_DEFAULTS.edit_weight, show_default=True,
              help="Weight of the edited boxes' chamfer to their targets.")  # fmt: skip
@click.option("--consistency-weight", default=_DEFAULTS.consistency_weight, show_default=True,
              help="Weight of the symmetry and adjacency consistency terms.")  # fmt: skip
@click.option("--seed", default=_DEFAULTS.seed, show_default=True)
@click.option("--allow-structure-change", is_flag=True,
              help="Take the best code even if its hierarchy differs from the reconstruction's"
                   " (default: the best that keeps the tree and labels; relation edges may"
                   " change).")  # fmt: skip
@click.option("--move", type=click.Choice(["edited", "all"]), default="edited", show_default=True,
              help="Point clouds: move only the edited parts' and their partners' segments,"
                   " or every segment by its box's change.")  # fmt: skip
@click.option("--no-normalize", is_flag=True,
              help="Point clouds: INPUT is already in the dataset frame.")  # fmt: skip
@click.option("--list-parts", is_flag=True,
              help="Print the reconstruction's parts (id, label, box) and exit.")  # fmt: skip
@click.option(
    "--format", "mesh_format", type=click.Choice(["obj", "ply", "glb"]), default="obj",
    show_default=True, help="Box mesh format.",
)  # fmt: skip
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1...")
def edit_command(run, input_path, parts, translate, scale, rotate, out, steps, lr,
                 latent_weight, edit_weight, consistency_weight, seed, allow_structure_change,
                 move, no_normalize, list_parts, mesh_format, device) -> None:  # fmt: skip
    """Edit parts of the shape SHAPE.json (or point cloud) INPUT with the trained RUN,
    keeping its structure: writes the edited hierarchy, box meshes, a before / target /
    after PNG and a JSON report."""
    from partgraph_model.applications.edit.runs import load_editor
    from partgraph_model.edit import edit_report, write_cloud_edit, write_edit
    from partgraph_model.runs.device import resolve_device

    editor = load_editor(run, input_path, resolve_device(device))
    if list_parts:
        for part in editor.reconstruction(input_path, seed, not no_normalize).parts():
            box = part.box
            click.echo(
                f"{part.id:>4}  {part.full_label:<60} centre {_fmt(box.center)}"
                f" size {_fmt(box.size)}"
            )
        return
    edits = group_edits(click.get_current_context().meta["edit_tokens"])
    if not edits:
        raise click.UsageError("give at least one --part SELECTOR with its edits")
    settings = EditSettings(
        steps, lr, latent_weight, edit_weight, consistency_weight, seed, not allow_structure_change
    )
    if editor.cloud:
        edited = editor.edit_cloud(input_path, edits, settings, not no_normalize, move)
        result = edited.edit
        report = edit_report(editor.vae, result)
        write_cloud_edit(editor.abstraction, edited, out, mesh_format, report)
        click.echo(f"{edited.moved.sum()} of {len(edited.points)} points moved")
    else:
        result = editor.edit_shape(input_path, edits, settings)
        report = edit_report(editor.vae, result)
        write_edit(editor.vae, result, out, mesh_format, report)
    click.echo(f"{result.name}: {report['note']}")
    for e in report["edits"]:
        partners = e["partners"]
        followed = sum(p["followed"] for p in partners)
        click.echo(
            f"  part {e['node']} ({e['label']}): chamfer to target {e['chamfer_before']:.2e}"
            f" -> {e['chamfer_after']:.2e} ({'reached' if e['reached'] else 'not reached'}),"
            f" {followed}/{len(partners)} symmetric partners followed"
        )
    sc, structure = report["consistency"], report["structure"]
    edges = len(structure["edges_added"]), len(structure["edges_removed"])
    click.echo(
        f"  structure {'kept' if structure['kept'] else 'changed'}"
        f" (edges +{edges[0]} -{edges[1]});"
        f" ||z - z*|| = {report['latent_distance']:.3f}; L_sc (sym + adj): naive edit"
        f" {_sc(sc['naive_edit']):.2e}, edited {_sc(sc['edited']):.2e} -> {out}"
    )


def _fmt(values) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in values) + ")"


def _sc(terms: dict) -> float:
    return terms["sym"] + terms["adj"]
