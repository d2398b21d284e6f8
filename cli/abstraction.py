"""``partgraph train-abstraction``, ``abstract`` and ``eval-abstraction``: shape
abstraction of point clouds and images with a trained box VAE (StructureNet section 6.4)."""

from __future__ import annotations

from pathlib import Path

import click

from partgraph_model.runs.train_abstraction import INPUT_KINDS, AbstractionConfig

_DEFAULTS = AbstractionConfig(run="", out="")


@click.command("train-abstraction")
@click.argument("run", type=click.Path(exists=True))
@click.option("--input", "input_kind", type=click.Choice(INPUT_KINDS), default="points",
              show_default=True,
              help="What the encoder reads: point clouds (PointNet++) or images (ResNet-18,"
              " needs torchvision: pip install 'partgraph[image]').")  # fmt: skip
@click.option("--dataset", type=click.Path(exists=True, file_okay=False), default=None,
              help="Dataset root (default: the one RUN was trained on).")  # fmt: skip
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder.")
@click.option("--points", default=_DEFAULTS.points, show_default=True,
              help="Points in every input cloud (image input: in the surface cloud that"
              " eval-abstraction compares with).")  # fmt: skip
@click.option("--epochs", default=_DEFAULTS.epochs, show_default=True)
@click.option("--batch-size", default=_DEFAULTS.batch_size, show_default=True)
@click.option("--lr", default=_DEFAULTS.lr, show_default=True, help="Adam learning rate.")
@click.option("--noise", default=_DEFAULTS.noise, show_default=True,
              help="Point input: std of the Gaussian noise added to training inputs (shape"
              " units).")  # fmt: skip
@click.option("--partial", default=_DEFAULTS.partial, show_default=True,
              help="Point input: probability that a training input is a partial view.")  # fmt: skip
@click.option("--image-size", default=_DEFAULTS.image_size, show_default=True,
              help="Image input: side of the square greyscale renders (pixels).")  # fmt: skip
@click.option("--views", default=_DEFAULTS.views, show_default=True,
              help="Image input: renders a shape (random protocol cameras).")  # fmt: skip
@click.option("--meshes", type=click.Path(exists=True, file_okay=False), default=None,
              help="Image input: PartNet root whose shape meshes are rendered"
              " (default: the leaf boxes).")  # fmt: skip
@click.option("--init-weights", type=click.Path(dir_okay=False), default=None,
              help="Image input: a ResNet-18 state dict to start from (fc skipped);"
              " default from scratch. Nothing is downloaded.")  # fmt: skip
@click.option("--all-shapes", is_flag=True, help="Full split lists, not the clean subset.")
@click.option("--seed", default=_DEFAULTS.seed, show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1...")
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train_abstraction_command(run, input_kind, dataset, out, points, epochs, batch_size, lr,
                              noise, partial, image_size, views, meshes, init_weights,
                              all_shapes, seed, device, resume, no_progress) -> None:  # fmt: skip
    """Train a point-cloud or image encoder into the latent space of the trained box VAE
    RUN (kept frozen), so that its decoder abstracts clouds or images into part
    hierarchies."""
    from partgraph_model.runs.distributed import is_main_process
    from partgraph_model.runs.train_abstraction import train_abstraction

    cfg = AbstractionConfig(
        run=str(Path(run).resolve()),
        out=str(out),
        dataset="" if dataset is None else str(dataset),
        clean=not all_shapes,
        input=input_kind,
        points=points,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        noise=noise,
        partial=partial,
        seed=seed,
        device=device,
        image_size=image_size,
        views=views,
        meshes="" if meshes is None else str(Path(meshes).resolve()),
        init_weights="" if init_weights is None else str(Path(init_weights).resolve()),
    )
    bar = None
    if not no_progress:
        from tqdm import tqdm

        # disable=None: no bar when stderr is not a terminal (logs, CI)
        bar = tqdm(unit="shape", leave=False, disable=None)

    def on_step(n: int, loss: float) -> None:
        bar.update(n)
        bar.set_postfix({"loss": f"{loss:.4f}"}, refresh=False)

    rows = train_abstraction(cfg, resume, None if bar is None else on_step, click.echo)
    if bar is not None:
        bar.close()
    if rows and is_main_process():  # under torchrun: once, not once a rank
        best = min(r["val_loss"] for r in rows)
        click.echo(f"done: {rows[-1]['epoch']} epochs, best validation loss {best:.4f}")


@click.command("abstract")
@click.argument("abstraction", type=click.Path(exists=True))
@click.argument("input_path", metavar="INPUT", type=click.Path(dir_okay=False))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--no-normalize", is_flag=True,
              help="A cloud INPUT is already in the dataset frame (centred, unit"
              " sphere).")  # fmt: skip
@click.option("--seed", default=0, show_default=True,
              help="Seed of the point subset (and of mesh surface sampling).")  # fmt: skip
@click.option("--device", default="auto", show_default=True)
def abstract_command(abstraction, input_path, out, no_normalize, seed, device) -> None:
    """Abstract the point cloud, mesh or image INPUT into a part hierarchy of boxes with
    the trained ABSTRACTION run: writes the hierarchy JSON, its boxes, a PNG and, for
    clouds and meshes, a per-point segmentation (PLY and labels)."""
    from partgraph_model.applications.abstract import ImageAbstraction, abstract_file
    from partgraph_model.runs.device import resolve_device
    from partgraph_model.runs.train_abstraction import load_abstraction

    model = load_abstraction(abstraction, resolve_device(device))
    result, _ = abstract_file(model, input_path, out, not no_normalize, seed)
    leaves = len(result.shape.leaves())
    parts = f"{len(result.shape.parts())} parts ({leaves} leaves) -> {out}"
    if isinstance(result, ImageAbstraction):
        side = model.config.image_size
        click.echo(
            f"{Path(input_path).name}: image as {side}x{side} grey -> {parts}"
            " (no per-point segmentation for an image)"
        )
    else:
        click.echo(f"{Path(input_path).name}: {len(result.points)} points -> {parts}")


@click.command("eval-abstraction")
@click.argument("abstraction", type=click.Path(exists=True))
@click.option("--split", default="test", show_default=True, help="Split list to evaluate.")
@click.option("--dataset", type=click.Path(exists=True, file_okay=False), default=None,
              help="Dataset root (default: the one the run was trained on).")  # fmt: skip
@click.option("--points", type=int, default=None,
              help="Input points a shape, and the chamfer reference of images (default: the"
              " training input size).")  # fmt: skip
@click.option("--chamfer-points", default=2048, show_default=True,
              help="Box-surface samples of an abstraction for the chamfer.")  # fmt: skip
@click.option("--seed", default=0, show_default=True)
@click.option("--limit", type=int, default=None, help="Only the first N shapes of the split.")
@click.option("--device", default="auto", show_default=True)
@click.option("--out", type=click.Path(dir_okay=False), default=None,
              help="metrics.json path (default: ABSTRACTION/metrics.json).")  # fmt: skip
def eval_abstraction_command(abstraction, split, dataset, points, chamfer_points, seed, limit,
                             device, out) -> None:  # fmt: skip
    """Score the ABSTRACTION run on a held-out split: full and partial point inputs (or
    one render a shape), a retrieval baseline and the auto-encoder's own reconstruction
    (chamfer, E_P/E_H/E_R, segmentation accuracy of point inputs); prints a table and
    writes metrics.json."""
    from partgraph_model.applications.evaluate_abstraction import (
        AbstractionEvalSettings,
        evaluate_abstraction_run,
        format_table,
    )

    settings = AbstractionEvalSettings(
        split=split, points=points, chamfer_points=chamfer_points, seed=seed, device=device,
        limit=limit,
    )  # fmt: skip
    result, path = evaluate_abstraction_run(abstraction, settings, dataset, out)
    click.echo(format_table(result))
    click.echo(f"wrote {path}")
