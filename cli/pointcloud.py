"""``partgraph pretrain-parts``: pre-train the part point-cloud autoencoder."""

from __future__ import annotations

import json
from pathlib import Path

import click

from partgraph_model.network.part_autoencoder import PartAEConfig
from partgraph_model.runs.distributed import is_main_process
from partgraph_model.runs.folder import PART_RUN
from partgraph_model.runs.pretrain_parts import PretrainConfig, pretrain


@click.command("pretrain-parts")
@click.argument("dataset", type=click.Path(exists=True, file_okay=False))
@click.option("--category", required=True, help="Category, e.g. Chair (folder chair_hier).")
@click.option(
    "--out",
    "out",
    required=True,
    type=click.Path(file_okay=False),
    help="Run folder: config.json, metrics.csv, checkpoints.",
)
@click.option("--split", default="train", show_default=True)
@click.option(
    "--val-split", default="val", show_default=True, help="Validation split ('' for none)."
)
@click.option(
    "--all-shapes",
    is_flag=True,
    help="Use <split>.txt instead of the _no_other_less_than_10_parts list.",
)
@click.option(
    "--parts",
    type=click.Choice(["all", "leaves"]),
    default="all",
    show_default=True,
    help="Train on every node's cloud or only on leaves'.",
)
@click.option("--epochs", type=int, default=100, show_default=True)
@click.option("--batch-size", type=int, default=64, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--lr-step", type=int, default=20, show_default=True, help="Epochs per decay.")
@click.option("--lr-gamma", type=float, default=0.5, show_default=True)
@click.option("--feat-size", type=int, default=256, show_default=True)
@click.option("--decoder-hidden", type=int, default=1024, show_default=True)
@click.option(
    "--num-points",
    type=int,
    default=1000,
    show_default=True,
    help="Points per part cloud in the dataset (and decoded).",
)
@click.option(
    "--pointnet-widths",
    default="64,128,256",
    show_default=True,
    help="Widths of the PointNet's per-point layers, comma-separated.",
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda, cuda:1...")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last epoch.")
@click.option("--progress/--no-progress", default=True, show_default=True)
def pretrain_parts_command(
    dataset,
    category,
    out,
    split,
    val_split,
    all_shapes,
    parts,
    epochs,
    batch_size,
    lr,
    lr_step,
    lr_gamma,
    feat_size,
    decoder_hidden,
    num_points,
    pointnet_widths,
    seed,
    device,
    resume,
    progress,
) -> None:
    """Pre-train the part autoencoder (PointNet encoder, MLP decoder) on every part cloud
    of DATASET's split; its encoder is then used frozen by `partgraph train --geometry pc`."""
    try:
        widths = tuple(int(w) for w in pointnet_widths.split(",") if w.strip())
        model = PartAEConfig(
            feat_size=feat_size,
            decoder_hidden=decoder_hidden,
            num_points=num_points,
            pointnet_widths=widths,
        ).to_dict()
        config = PretrainConfig(
            dataset=str(dataset),
            category=category,
            out=str(out),
            split=split,
            val_split=val_split,
            clean=not all_shapes,
            parts=parts,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            lr_step=lr_step,
            lr_gamma=lr_gamma,
            seed=seed,
            device=device,
            model=model,
        )
        if resume and not (Path(out) / PART_RUN.config).is_file():
            raise click.UsageError(f"--resume: {out} holds no run")
        bar = _ProgressBar(progress)
        results = pretrain(config, resume=resume, on_step=bar.step, on_epoch=bar.epoch)
        bar.close()
    except ValueError as exc:  # PretrainConfig's checks; partgraph's errors are ValueErrors too
        raise click.ClickException(str(exc)) from None
    if not is_main_process():  # under torchrun: rank 0 prints
        return
    if results:
        last = results[-1]
        summary = {"epoch": last.epoch, "train": last.train, "val": last.val}
        click.echo(json.dumps(summary, sort_keys=True))
    else:
        click.echo(f"{out}: already trained for {epochs} epochs")


class _ProgressBar:
    """A tqdm bar over steps showing the running losses; silent when disabled."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._bar = None

    def step(self, losses: dict[str, float]) -> None:
        if not self.enabled:
            return
        if self._bar is None:
            from tqdm import tqdm

            # disable=None: no bar when stderr is not a terminal (logs, CI)
            self._bar = tqdm(unit="step", dynamic_ncols=True, disable=None)
        self._bar.update(1)
        self._bar.set_postfix(
            chamfer=f"{losses['chamfer']:.4g}", total=f"{losses['total']:.4g}", refresh=False
        )

    def epoch(self, result) -> None:
        if self.enabled and self._bar is not None:
            val = "" if result.val is None else f" val {result.val['total']:.4g}"
            self._bar.write(f"epoch {result.epoch}: train {result.train['total']:.4g}{val}")

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
