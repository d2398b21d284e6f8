"""Training the point or image encoder of shape abstraction (StructureNet section 6.4).

A trained VAE run (its encoder e and decoder d) is frozen. An encoder learns to map raw
input made from a shape S into the VAE's latent space: the loss is
``|e(S) - e_O(input(S))|^2`` (summed over the latent axes, averaged over shapes) on the
mean of e(S). ``d(e_O(input))`` then abstracts an input into a part hierarchy of boxes.
The input kind (``config.input``) picks the encoder and its inputs; the loop is one:

* ``points``: a PointNet++ e_O (:mod:`partgraph_model.network.pointnet2`). Inputs are
  drawn afresh every epoch from each shape's surface cloud
  (:func:`~partgraph_model.applications.abstraction_clouds.shape_cloud`: the npz leaf
  clouds, else leaf-box surface samples): a random subset of ``points`` points, with
  probability ``partial`` a partial view, and Gaussian noise of ``noise``. The dataset
  shapes are already normalised (centred, unit sphere), so training inputs are used as
  they are; ``partgraph abstract`` normalises raw clouds the same way.
* ``image``: a ResNet-18 e_I (:mod:`partgraph_model.network.image_encoder`, from
  scratch or ``init_weights``). Every shape is rendered once from ``views`` cameras of
  the paper's protocol (:mod:`partgraph_model.applications.abstraction_images`; its
  PartNet mesh under ``meshes``, else its leaf boxes), cached in ``<out>/renders``;
  every epoch each shape shows one of its views, drawn at random. Validation uses one
  fixed view a shape.

The run folder is :mod:`partgraph_model.runs.folder`'s (:data:`ABSTRACTION_RUN`):
config.json, metrics.csv, ``abstraction_last.pt`` every epoch and ``abstraction_best.pt``
on the lowest validation loss. A checkpoint holds the encoder and a copy of the frozen
VAE, so the abstraction run does not depend on the VAE run folder afterwards.

Determinism: the shuffle, the augmentation and the views of epoch e come from a
generator seeded by (seed, e); the encoder's initial weights from ``seed``; validation
inputs are fixed (seeded by the shape's index); renders by (seed, shape name). So
``resume`` after epoch k ends with the same weights as a run never interrupted.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from partgraph.hierarchy import Shape
from partgraph_model.applications.abstraction_clouds import ShapeCloud, sample_input, shape_cloud
from partgraph_model.applications.abstraction_images import (
    RenderCache,
    RenderSettings,
    view_batch,
)
from partgraph_model.data import load_shapes
from partgraph_model.network.image_encoder import MIN_IMAGE_SIZE, ImageEncoder, load_init_weights
from partgraph_model.network.model import StructureNetVAE
from partgraph_model.network.part_autoencoder import freeze
from partgraph_model.network.pointnet2 import PointNet2Config, PointNet2Encoder
from partgraph_model.runs.checkpoint import load_run_model, model_from_checkpoint
from partgraph_model.runs.distributed import (
    SINGLE_PROCESS,
    Ranks,
    process_group,
    rank_device,
    silent,
)
from partgraph_model.runs.folder import (
    ABSTRACTION_RUN,
    CheckpointError,
    RunError,
    find_checkpoint,
    load_checkpoint_file,
    metrics_rows,
    metrics_text,
    numeric_rows,
    read_config,
    save_checkpoint_file,
    write_config,
    write_metrics,
)

INPUT_KINDS = ("points", "image")
"""What the encoder reads: point clouds (PointNet++) or greyscale images (ResNet-18)."""

VALIDATION_COLUMNS = {"points": ("val_full", "val_partial"), "image": ("val_view",)}
"""The validation losses of each input kind (their mean is ``val_loss``): full and
partial-view clouds; one fixed view a shape."""

RENDERS_DIR = "renders"
"""The render cache's folder in an abstraction run folder."""


def metrics_columns(kind: str) -> tuple[str, ...]:
    """The columns of metrics.csv of a run of input ``kind``."""
    return ("epoch", "lr", "seconds", "train_loss", *VALIDATION_COLUMNS[kind], "val_loss")


@dataclass
class AbstractionConfig:
    """Everything a ``train-abstraction`` run depends on (saved as config.json)."""

    run: str
    out: str
    dataset: str = ""
    clean: bool = True
    input: str = "points"
    points: int = 10_000
    epochs: int = 100
    batch_size: int = 16
    lr: float = 1e-3
    lr_step: int = 40
    lr_gamma: float = 0.5
    noise: float = 0.005
    partial: float = 0.3
    seed: int = 0
    device: str = "auto"
    encoder: dict[str, Any] = field(default_factory=lambda: PointNet2Config().to_dict())
    """PointNet++ sizes (``points`` input)."""
    image_size: int = 128
    views: int = 24
    meshes: str = ""
    """PartNet root whose meshes are rendered (``image`` input); "": the leaf boxes."""
    init_weights: str = ""
    """A ResNet-18 state dict to start from (``image`` input); "": from scratch."""

    def __post_init__(self) -> None:
        if self.input not in INPUT_KINDS:
            raise RunError(f"input must be one of {INPUT_KINDS}, got {self.input!r}")
        if self.image_size < MIN_IMAGE_SIZE or self.views < 1:
            raise RunError(
                f"image_size must be >= {MIN_IMAGE_SIZE} and views >= 1:"
                f" {self.image_size}, {self.views}"
            )
        if self.input != "image" and (self.init_weights or self.meshes):
            raise RunError("init_weights and meshes are options of image input")
        if min(self.points, self.epochs, self.batch_size, self.lr_step) < 1 or self.lr <= 0:
            raise RunError("points, epochs, batch_size, lr and lr_step must be positive")
        if not 0 <= self.partial <= 1 or self.noise < 0:
            raise RunError(
                f"partial must be in [0, 1] and noise >= 0: {self.partial}, {self.noise}"
            )

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> AbstractionConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in names})

    def render_settings(self) -> RenderSettings:
        """How this run renders shapes (``image`` input)."""
        return RenderSettings(
            self.image_size, self.views, seed=self.seed, meshes=self.meshes, dataset=self.dataset
        )


def build_encoder(cfg: AbstractionConfig, latent: int) -> tuple[nn.Module, dict[str, Any]]:
    """A fresh encoder of ``cfg.input`` with ``latent`` outputs and its saved config."""
    if cfg.input == "image":
        return ImageEncoder(latent), {"kind": "image", "out": latent}
    config = PointNet2Config.from_dict({**cfg.encoder, "out": latent})
    return PointNet2Encoder(config), config.to_dict()


def encoder_from_config(raw: dict[str, Any]) -> nn.Module:
    """The encoder a checkpoint's saved encoder config describes (weights not loaded)."""
    if raw.get("kind") == "image":
        return ImageEncoder(int(raw["out"]))
    return PointNet2Encoder(PointNet2Config.from_dict(raw))


# ---------------------------------------------------------------------------
# The model: a point encoder in front of a frozen VAE


@dataclass
class AbstractionModel:
    """The trained encoder e_O (points) or e_I (images) and the frozen VAE whose latent
    space it maps into."""

    encoder: nn.Module
    vae: StructureNetVAE
    config: AbstractionConfig

    @torch.no_grad()
    def encode(self, inputs: Tensor) -> Tensor:
        """Clouds (B, N, 3) in the dataset frame, or greyscale images (B, S, S) uint8 ->
        latent codes (B, Z)."""
        self.encoder.eval()
        return self.encoder(inputs.to(self.vae.device))

    @torch.no_grad()
    def abstract(self, inputs: Tensor, names: Sequence[str] | None = None) -> list[Shape]:
        """Inputs as :meth:`encode` -> B decoded part hierarchies (boxes), d(e_O(input))."""
        return self.vae.decode(self.encode(inputs), names)


def load_abstraction(
    path: str | os.PathLike, device: str | torch.device = "cpu", which: str = "best"
) -> AbstractionModel:
    """The model of an abstraction run folder (its ``which`` checkpoint, best falling back
    to last) or checkpoint file, in eval mode."""
    path = find_checkpoint(path, ABSTRACTION_RUN, which)
    payload = load_checkpoint_file(path, ABSTRACTION_RUN)
    try:
        config = AbstractionConfig.from_dict(json.loads(payload["config"]))
        with torch.device("meta"):  # no initialisation of weights about to be replaced
            encoder = encoder_from_config(json.loads(payload["encoder_config"]))
        encoder.load_state_dict(payload["encoder"], assign=True)
        vae_payload = {"config": payload["vae_config"], "model": payload["vae_model"]}
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: bad abstraction checkpoint: {exc}") from None
    vae = freeze(model_from_checkpoint(vae_payload, device, path))
    return AbstractionModel(freeze(encoder.to(device)), vae, config)


# ---------------------------------------------------------------------------
# Data


@dataclass
class SplitData:
    """A split's shapes, their surface clouds, their target codes e(S) (N, Z) and, for
    image input, their renders (views, S, S) uint8."""

    shapes: list[Shape]
    clouds: list[ShapeCloud]
    targets: Tensor
    renders: list[np.ndarray] | None = None


@torch.no_grad()
def latent_means(vae: StructureNetVAE, shapes: Sequence[Shape], batch_size: int = 32) -> Tensor:
    """The VAE encoder's mean code (N, Z) of each shape, on the VAE's device."""
    vae.eval()
    parts = [
        vae.encode(list(shapes[i : i + batch_size]))[0] for i in range(0, len(shapes), batch_size)
    ]
    return torch.cat(parts)


def load_split(
    cfg: AbstractionConfig,
    vae: StructureNetVAE,
    split: str,
    renders: str | os.PathLike | None = None,
    log: Callable[[str], None] = print,
    limit: int | None = None,
) -> SplitData:
    """The (first ``limit``) shapes of ``split`` of the run's dataset with their clouds
    and targets; for image input also their renders, cached under ``renders`` (default
    ``<cfg.out>/renders``)."""
    category = vae.config.category
    shapes = load_shapes(
        cfg.dataset, category, split, vae.semantics, cfg.clean, vae.config.max_children
    )[:limit]
    clouds = [shape_cloud(s, cfg.dataset, cfg.points, cfg.seed + i) for i, s in enumerate(shapes)]
    data = SplitData(shapes, clouds, latent_means(vae, shapes))
    if cfg.input == "image":
        cache = RenderCache(Path(renders or Path(cfg.out) / RENDERS_DIR), cfg.render_settings())
        began, sources = time.perf_counter(), []
        data.renders = []
        for shape in shapes:
            images, source = cache.renders(shape)
            data.renders.append(images)
            sources.append(source)
        made = len(sources) - sources.count("cache")
        if made:
            log(
                f"{split}: rendered {made} shapes x {cfg.views} views in"
                f" {time.perf_counter() - began:.1f} s ({sources.count('mesh')} meshes,"
                f" {sources.count('boxes')} leaf boxes; {sources.count('cache')} cached)"
            )
    return data


def input_batch(
    data: SplitData, indices: Sequence[int], cfg: AbstractionConfig, generator: torch.Generator
) -> Tensor:
    """Training inputs of the shapes at ``indices``, drawn in that order from
    ``generator``: clouds (B, points, 3), each a partial view with probability
    ``cfg.partial``; or images (B, S, S) uint8, one random view a shape."""
    if cfg.input == "image":
        views = [int(torch.randint(cfg.views, (), generator=generator)) for _ in indices]
        return view_batch([data.renders[i] for i in indices], views)
    out = []
    for i in indices:
        view = bool(torch.rand((), generator=generator) < cfg.partial)
        points = torch.from_numpy(data.clouds[i].points)
        out.append(sample_input(points, cfg.points, generator, cfg.noise, view)[0])
    return torch.stack(out)


def fixed_generator(seed: int, index: int) -> torch.Generator:
    """The generator of the fixed inputs (validation, evaluation) of shape number
    ``index``, seeded by (seed, index)."""
    return torch.Generator().manual_seed(seed * 7919 + index)


def fixed_input(
    cloud: ShapeCloud, count: int, partial: bool, seed: int, index: int
) -> tuple[Tensor, Tensor]:
    """The fixed input of shape number ``index``: drawn from :func:`fixed_generator`,
    without noise; the input (count, 3) and each input point's row in ``cloud``
    (count,)."""
    generator = fixed_generator(seed, index)
    return sample_input(torch.from_numpy(cloud.points), count, generator, 0.0, partial)


def fixed_input_batch(
    data: SplitData, indices: Sequence[int], count: int, partial: bool, seed: int
) -> Tensor:
    """:func:`fixed_input` of the shapes at ``indices``, stacked (B, count, 3)."""
    return torch.stack([fixed_input(data.clouds[i], count, partial, seed, i)[0] for i in indices])


def fixed_image_batch(data: SplitData, indices: Sequence[int], views: int, seed: int) -> Tensor:
    """The fixed view of each shape at ``indices`` (one of ``views``, drawn from
    :func:`fixed_generator`): (B, S, S) uint8."""
    chosen = [int(torch.randint(views, (), generator=fixed_generator(seed, i))) for i in indices]
    return view_batch([data.renders[i] for i in indices], chosen)


def validation_batch(
    data: SplitData, indices: Sequence[int], cfg: AbstractionConfig, column: str
) -> Tensor:
    """The fixed inputs of validation column ``column`` (:data:`VALIDATION_COLUMNS`)."""
    if cfg.input == "image":
        return fixed_image_batch(data, indices, cfg.views, cfg.seed)
    return fixed_input_batch(data, indices, cfg.points, column == "val_partial", cfg.seed)


def latent_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Per-shape squared distance (B,) between predicted and target codes (B, Z)."""
    return ((pred - target) ** 2).sum(dim=-1)


# ---------------------------------------------------------------------------
# The loop


def _validate(encoder, data: SplitData, cfg: AbstractionConfig, device, ranks) -> dict[str, float]:
    """The mean latent loss of the fixed full and partial inputs of ``data`` (each rank
    scores its slice of every batch)."""
    encoder.eval()
    columns = VALIDATION_COLUMNS[cfg.input]
    totals = []
    with torch.no_grad():
        for name in columns:
            total = 0.0
            for start in range(0, len(data.shapes), cfg.batch_size):
                idx = list(ranks.part(range(start, min(start + cfg.batch_size, len(data.shapes)))))
                if idx:
                    inputs = validation_batch(data, idx, cfg, name).to(device)
                    total += float(latent_loss(encoder(inputs), data.targets[idx]).sum())
            totals.append(total)
    result = {
        name: t / len(data.shapes) for name, t in zip(columns, ranks.sum(totals), strict=True)
    }
    result["val_loss"] = sum(result[name] for name in columns) / len(columns)
    return result


def _train_epoch(
    encoder, optimizer, data: SplitData, cfg: AbstractionConfig, epoch: int, device, on_step,
    ranks: Ranks = SINGLE_PROCESS,
) -> float:  # fmt: skip
    """One epoch in shuffled global batches; returns the mean training loss. Every rank
    draws the inputs of the whole global batch from the epoch's generator (so each shape's
    augmentation depends on (seed, epoch, its place in the order), not on the rank
    count), then trains on its slice."""
    encoder.train()
    generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    order = torch.randperm(len(data.shapes), generator=generator).tolist()
    total = 0.0
    for start in range(0, len(order), cfg.batch_size):
        chunk = order[start : start + cfg.batch_size]
        inputs = input_batch(data, chunk, cfg, generator)
        idx = ranks.part(chunk)
        optimizer.zero_grad(set_to_none=True)
        if idx:
            loss = latent_loss(encoder(ranks.part(inputs).to(device)), data.targets[idx])
            mean = loss.mean()
            if not torch.isfinite(mean):
                raise FloatingPointError(f"non-finite loss in epoch {epoch + 1}")
            mean.backward()
            total += float(loss.detach().sum())
            if on_step is not None:
                on_step(len(chunk), float(mean.detach()))  # shapes of all ranks
        ranks.step(optimizer, len(idx) / len(chunk))
    return ranks.sum([total])[0] / len(order)


def _resolved(cfg: AbstractionConfig, resume: bool) -> AbstractionConfig:
    """Fill in the dataset from the VAE run; on resume check the saved configuration."""
    if not cfg.dataset:
        from partgraph_model.applications.evaluate import resolve_dataset

        root, clean = resolve_dataset(cfg.run, None)
        cfg = AbstractionConfig.from_dict({**asdict(cfg), "dataset": root, "clean": clean})
    out = Path(cfg.out)
    if not resume and (out / ABSTRACTION_RUN.last).exists():
        raise RunError(
            f"{out} already holds a run ({ABSTRACTION_RUN.last}); pass --resume or another --out"
        )
    if resume:
        saved = AbstractionConfig.from_dict(read_config(out, ABSTRACTION_RUN))
        mine, theirs = asdict(cfg), asdict(saved)
        differ = [k for k in mine if k not in ("epochs", "device") and mine[k] != theirs[k]]
        if differ:
            raise RunError(
                f"{out}: cannot resume with a different configuration ({', '.join(differ)})"
            )
    return cfg


def train_abstraction(
    cfg: AbstractionConfig,
    resume: bool = False,
    on_step: Callable[[int, float], None] | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Train (or resume) the encoder as ``cfg`` says; returns every epoch's metrics row
    so far (numbers).

    Under torchrun the ranks train one encoder on slices of each global batch
    (:mod:`~partgraph_model.runs.distributed`); only rank 0 writes, logs and calls back."""
    cfg = _resolved(cfg, resume)
    device = rank_device(cfg.device)
    with process_group(device) as ranks:
        on_step, log = ranks.quiet(on_step), ranks.quiet(log) or silent
        return _train_abstraction(cfg, resume, on_step, log, device, ranks)


def _train_abstraction(cfg, resume, on_step, log, device, ranks) -> list[dict]:
    out = Path(cfg.out)
    columns = metrics_columns(cfg.input)
    vae = freeze(load_run_model(cfg.run, device))
    torch.manual_seed(cfg.seed)
    encoder, encoder_config = build_encoder(cfg, vae.config.latent)
    if cfg.init_weights and not resume:
        load_init_weights(encoder, cfg.init_weights)
    encoder = encoder.to(device)
    train_data = load_split(cfg, vae, "train", log=log)
    val_data = load_split(cfg, vae, "val", log=log)
    optimizer = torch.optim.Adam(encoder.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, cfg.lr_step, cfg.lr_gamma)
    start, best, rows = 0, math.inf, []
    if resume:
        start, best, rows = _restore(out, encoder, optimizer, scheduler)
        log(f"resuming {out} after epoch {start}")
    if ranks.main:
        write_config(out, ABSTRACTION_RUN, asdict(cfg))
    vae_weights = {k: v.detach().cpu() for k, v in vae.state_dict().items()}
    for epoch in range(start, cfg.epochs):
        began = time.perf_counter()
        lr = optimizer.param_groups[0]["lr"]
        train_loss = _train_epoch(
            encoder, optimizer, train_data, cfg, epoch, device, on_step, ranks
        )
        scheduler.step()
        row = {"epoch": epoch + 1, "lr": lr, "train_loss": train_loss}
        row.update(_validate(encoder, val_data, cfg, device, ranks))
        row["seconds"] = time.perf_counter() - began
        rows.append({k: row[k] for k in columns})
        improved = row["val_loss"] < best
        best = min(best, row["val_loss"])
        text = metrics_text(columns, [_formatted(r) for r in rows])
        payload = {
            "epoch": epoch + 1,
            "config": cfg.to_json(),
            "encoder_config": json.dumps(encoder_config, sort_keys=True),
            "encoder": {k: v.detach().cpu() for k, v in encoder.state_dict().items()},
            "vae_config": vae.config.to_json(),
            "vae_model": vae_weights,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "best": best,
            "metrics": text,
        }
        if ranks.main:
            if improved:
                save_checkpoint_file(out / ABSTRACTION_RUN.best, ABSTRACTION_RUN, payload)
            save_checkpoint_file(out / ABSTRACTION_RUN.last, ABSTRACTION_RUN, payload)
            write_metrics(out / ABSTRACTION_RUN.metrics, columns, [_formatted(r) for r in rows])
        val = " ".join(f"{row[c]:.4f} ({c[4:]})" for c in VALIDATION_COLUMNS[cfg.input])
        best_note = "  (best)" if improved else ""
        log(f"epoch {epoch + 1}: train {train_loss:.4f}  val {val}{best_note}")
    return rows


def _formatted(row: dict) -> dict:
    return {k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()}


def _restore(out: Path, encoder, optimizer, scheduler) -> tuple[int, float, list[dict]]:
    payload = load_checkpoint_file(out / ABSTRACTION_RUN.last, ABSTRACTION_RUN)
    try:
        encoder.load_state_dict(payload["encoder"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        torch.set_rng_state(payload["torch_rng"])
        rows = numeric_rows(metrics_rows(payload["metrics"]))
        return int(payload["epoch"]), float(payload["best"]), rows
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{out}: bad abstraction checkpoint state: {exc}") from None
