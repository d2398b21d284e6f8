"""``partgraph train``, ``partgraph sample`` and ``partgraph reconstruct``: the VAE."""

from __future__ import annotations

from pathlib import Path

import click

from partgraph.io.structurenet import read_shape_json
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.model import ModelConfig
from partgraph_model.parts.cloud_model import DEFAULT_MATCH_POINTS
from partgraph_model.parts.registry import GEOMETRIES, geometry_of
from partgraph_model.runs.train import TrainConfig


def _parse_weights(items: tuple[str, ...]) -> dict[str, float]:
    weights = LossWeights().to_dict()
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in weights:
            raise click.BadParameter(
                f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(weights)}",
                param_hint="--weight",
            )
        try:
            weights[name] = float(value)
        except ValueError:
            raise click.BadParameter(f"{item!r}: {value!r} is not a number") from None
    return weights


def _threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


@click.command("train")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--category", required=True, help="Category, e.g. Chair (reads <cat>_hier).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder.")
@click.option("--epochs", default=TrainConfig.epochs, show_default=True)
@click.option("--batch-size", default=TrainConfig.batch_size, show_default=True)
@click.option("--lr", default=TrainConfig.lr, show_default=True, help="Adam learning rate.")
@click.option(
    "--lr-decay-every", default=TrainConfig.lr_decay_every, show_default=True,
    help="Epochs per decay.",
)  # fmt: skip
@click.option("--lr-decay-factor", default=TrainConfig.lr_decay_factor, show_default=True)
@click.option("--feature-size", default=ModelConfig.feature, show_default=True)
@click.option("--hidden-size", type=int, default=None, help="Default: the feature size.")
@click.option("--latent-size", type=int, default=None, help="Default: the feature size.")
@click.option("--non-variational", is_flag=True, help="Train an autoencoder (no KL, z = mu).")
@click.option(
    "--weight",
    "weights",
    multiple=True,
    metavar="NAME=VALUE",
    help=f"Loss weight override; names: {', '.join(LossWeights.names())}.",
)
@click.option(
    "--max-depth", default=ModelConfig.max_depth, show_default=True,
    help="Decoding depth limit.",
)  # fmt: skip
@click.option("--all-shapes", is_flag=True, help="Use the full split lists, not the clean subset.")
@click.option("--seed", default=TrainConfig.seed, show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1...")
@click.option("--threads", type=int, default=None, help="CPU threads for torch.")
@click.option("--resume", is_flag=True, help="Continue the run in --out exactly.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option(
    "--geometry", type=click.Choice(list(GEOMETRIES)), default="box", show_default=True,
    help="Part geometry: " + "; ".join(f"{k}: {v.summary}" for k, v in GEOMETRIES.items()) + ".",
)  # fmt: skip
@click.option(
    "--part-encoder", type=click.Path(exists=True), default=None,
    help="pretrain-parts run (folder or checkpoint): its encoder, frozen, encodes part clouds.",
)  # fmt: skip
@click.option(
    "--match-points", type=int, default=None,
    help=f"--geometry pc: points per cloud in the matching cost (default {DEFAULT_MATCH_POINTS}).",
)  # fmt: skip
@click.option("--freeze-part-decoder", is_flag=True, help="--geometry pc: keep it fixed too.")
def train_command(dataset, category, out, epochs, batch_size, lr, lr_decay_every,
                  lr_decay_factor, feature_size, hidden_size, latent_size, non_variational,
                  weights, max_depth, all_shapes, seed, device, threads, resume,
                  no_progress, geometry, part_encoder, match_points,
                  freeze_part_decoder) -> None:  # fmt: skip
    """Train the hierarchical graph VAE on DATASET: part boxes, or part point clouds with
    --geometry pc --part-encoder RUN (a pretrain-parts run)."""
    from partgraph_model.runs.distributed import is_main_process
    from partgraph_model.runs.train import train

    _threads(threads)
    options = {
        "part_encoder": None if part_encoder is None else str(Path(part_encoder).resolve()),
        "match_points": match_points,
        "freeze_decoder": freeze_part_decoder or None,
    }
    cfg = TrainConfig(
        dataset=str(dataset),
        category=category,
        out=str(out),
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        lr_decay_every=lr_decay_every,
        lr_decay_factor=lr_decay_factor,
        model=ModelConfig(
            feature=feature_size,
            hidden=hidden_size or feature_size,
            latent=latent_size or feature_size,
            variational=not non_variational,
            max_depth=max_depth,
        ),
        clean_subset=not all_shapes,
        seed=seed,
        device=device,
        weights=_parse_weights(weights),
        geometry=geometry,
        geometry_options={k: v for k, v in options.items() if v is not None},
    )
    result = train(cfg, resume=resume, progress=not no_progress, log=click.echo)
    if is_main_process():  # under torchrun: once, not once a rank
        click.echo(
            f"done: {result['epochs']} epochs, best validation loss {result['best_val']:.4f}"
        )


@click.command("sample")
@click.argument("run", type=click.Path(exists=True))
@click.option("-n", "--count", default=16, show_default=True, help="Number of shapes.")
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--seed", default=0, show_default=True)
@click.option(
    "--format", "mesh_format", type=click.Choice(["obj", "ply", "glb"]), default="obj",
    show_default=True, help="Box mesh format.",
)  # fmt: skip
@click.option("--device", default="auto", show_default=True)
def sample_command(run, count, out, seed, mesh_format, device) -> None:
    """Sample COUNT shapes from the trained RUN (folder or checkpoint file)."""
    from partgraph_model.applications.sample import generate_shapes, write_shapes
    from partgraph_model.runs.checkpoint import load_run_model
    from partgraph_model.runs.device import resolve_device

    model = load_run_model(run, resolve_device(device))
    shapes = generate_shapes(model, count, seed)
    write_shapes(geometry_of(model), shapes, out, mesh_format)
    parts = sum(len(s.parts()) for s in shapes)
    click.echo(f"wrote {count} shapes ({parts} parts) to {out}")


@click.command("reconstruct")
@click.argument("run", type=click.Path(exists=True))
@click.argument("shape_json", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", default=".", show_default=True, type=click.Path(file_okay=False))
@click.option(
    "--format", "mesh_format", type=click.Choice(["obj", "ply", "glb"]), default="obj",
    show_default=True,
)  # fmt: skip
@click.option("--device", default="auto", show_default=True)
def reconstruct_command(run, shape_json, out, mesh_format, device) -> None:
    """Encode SHAPE_JSON with RUN and decode it: writes <name>_recon.json, its box mesh and
    <name>_recon.png (input beside reconstruction)."""
    from partgraph.export import render_preview
    from partgraph_model.applications.sample import reconstruct_shapes, write_shapes
    from partgraph_model.runs.checkpoint import load_run_model
    from partgraph_model.runs.device import resolve_device

    model = load_run_model(run, resolve_device(device))
    shape = read_shape_json(shape_json, category=model.config.category)
    (shape,) = geometry_of(model).with_dataset_geometry(model, [shape], [Path(shape_json)])
    (recon,) = reconstruct_shapes(model, [shape], name_suffix="_recon")
    write_shapes(geometry_of(model), [recon], out, mesh_format, preview=False)
    render_preview(
        [shape, recon], Path(out) / f"{recon.name}.png", titles=["input", "reconstruction"]
    )
    click.echo(
        f"{shape.name}: {len(shape.parts())} parts in, {len(recon.parts())} parts out -> {out}"
    )
