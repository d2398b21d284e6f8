"""Pre-training the part autoencoder on every part cloud of a StructureNet dataset.

``pretrain(config)`` reads the clouds of all nodes (or only leaves) of the shapes in
a split list, trains :class:`PartAutoencoder` in shuffled mini-batches, validates on
the validation split every epoch, and writes into the run folder:

    config.json          the resolved configuration (readable)
    metrics.csv          one row an epoch: losses, learning rate, seconds
    checkpoint_last.pt   after every epoch (model, optimizer, scheduler, RNG, epoch)
    checkpoint_best.pt   the epoch with the lowest validation loss (train loss if no val)

Checkpoints are written atomically and read with ``torch.load(weights_only=True)``,
so a checkpoint file cannot run code. ``resume=True`` continues from
``checkpoint_last.pt`` exactly where it stopped.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from partgraph.io.structurenet import (
    StructureNetFormatError,
    geo_dir,
    hier_dir,
    read_shape_json,
    read_split_list,
    split_list_path,
)
from partgraph_model.network.part_autoencoder import (
    PartAEConfig,
    PartAutoencoder,
    ReconstructionWeights,
    reconstruction_losses,
)
from partgraph_model.parts.cloud_data import PointCloudDataError, read_part_clouds
from partgraph_model.runs.distributed import SINGLE_PROCESS, Ranks, process_group, rank_device
from partgraph_model.runs.folder import (
    PART_RUN,
    CheckpointError,
    find_checkpoint,
    load_checkpoint_file,
    metrics_rows,
    metrics_text,
    save_checkpoint_file,
    write_config,
    write_metrics,
)

PART_SELECTIONS = ("all", "leaves")
LOSS_KEYS = ("total", "chamfer", "center", "scale", "world_chamfer")
TRAIN_KEYS = LOSS_KEYS[:-1]
"""Training epochs report these; the world-space chamfer costs a second chamfer, so it is
measured on the validation split only."""


# ---------------------------------------------------------------------------
# Data


@dataclass
class PartClouds:
    """``points`` (N, P, 3) float32 world-space clouds; ``sources[i]`` = (anno_id, node id)."""

    points: np.ndarray
    sources: list[tuple[str, int]]

    def __len__(self) -> int:
        return len(self.points)


def collect_part_clouds(
    root: str | os.PathLike,
    category: str,
    split: str = "train",
    clean: bool = True,
    parts: str = "all",
    num_points: int | None = None,
) -> PartClouds:
    """Clouds of the nodes of every shape listed in a split.

    ``parts`` is ``all`` (every node: leaves and internal nodes, whose clouds the
    decoder also produces) or ``leaves``. ``num_points``, when given, is the point
    count every cloud must have. Raises :class:`PointCloudDataError` naming the shape and
    part for a missing file, a row count that does not match the hierarchy, a wrong
    point count or non-finite points; and when the split holds no shapes.
    """
    if parts not in PART_SELECTIONS:
        raise PointCloudDataError(f"parts must be one of {PART_SELECTIONS}, got {parts!r}")
    list_path = split_list_path(root, category, split, clean)
    try:
        anno_ids = read_split_list(list_path)
    except StructureNetFormatError as exc:
        raise PointCloudDataError(str(exc)) from None
    if not anno_ids:
        raise PointCloudDataError(f"split list {list_path} lists no shapes")
    clouds: list[np.ndarray] = []
    sources: list[tuple[str, int]] = []
    for anno_id in anno_ids:
        rows, ids = _shape_part_clouds(root, category, anno_id, parts, num_points)
        clouds.append(rows)
        sources.extend((anno_id, i) for i in ids)
        if num_points is None:
            num_points = rows.shape[1]
    return PartClouds(np.concatenate(clouds).astype(np.float32, copy=False), sources)


def _shape_part_clouds(
    root: str | os.PathLike, category: str, anno_id: str, parts: str, num_points: int | None
) -> tuple[np.ndarray, list[int]]:
    try:
        shape = read_shape_json(hier_dir(root, category) / f"{anno_id}.json", category=category)
    except StructureNetFormatError as exc:
        raise PointCloudDataError(str(exc)) from None
    points = read_part_clouds(geo_dir(root, category) / f"{anno_id}.npz", shape, num_points)
    ids = [p.id for p in shape.parts() if parts == "all" or p.is_leaf]
    return points[ids], ids


# ---------------------------------------------------------------------------
# Configuration


@dataclass
class PretrainConfig:
    """Everything a pre-training run depends on; saved as ``config.json`` in the run."""

    dataset: str
    category: str
    out: str
    split: str = "train"
    val_split: str = "val"
    clean: bool = True
    parts: str = "all"
    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-3
    lr_step: int = 20
    lr_gamma: float = 0.5
    seed: int = 0
    device: str = "auto"
    model: dict[str, Any] = field(default_factory=lambda: PartAEConfig().to_dict())
    weights: dict[str, float] = field(default_factory=lambda: asdict(ReconstructionWeights()))

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.lr_step < 1:
            raise ValueError(f"epochs, batch_size, lr and lr_step must be positive: {self}")
        if self.parts not in PART_SELECTIONS:
            raise ValueError(f"parts must be one of {PART_SELECTIONS}, got {self.parts!r}")
        self.model = PartAEConfig.from_dict(self.model).to_dict()
        self.weights = asdict(ReconstructionWeights(**self.weights))

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PretrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


# ---------------------------------------------------------------------------
# Checkpoints


def load_part_autoencoder(
    run: str | os.PathLike, device: str | torch.device = "cpu", which: str = "best"
) -> PartAutoencoder:
    """The trained part autoencoder of a ``pretrain-parts`` run folder (its ``which``
    checkpoint, ``best`` falling back to ``last``) or checkpoint file."""
    path = find_checkpoint(run, PART_RUN, which)
    data = load_checkpoint_file(path, PART_RUN)
    try:
        model = PartAutoencoder(PartAEConfig.from_dict(json.loads(data["model_config"])))
        model.load_state_dict(data["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: bad model in checkpoint: {exc}") from None
    return model.to(device)


# ---------------------------------------------------------------------------
# Training


@dataclass
class EpochResult:
    epoch: int
    lr: float
    seconds: float
    train: dict[str, float]
    val: dict[str, float] | None


def evaluate(
    model: PartAutoencoder,
    clouds: torch.Tensor,
    batch_size: int,
    weights: ReconstructionWeights,
    ranks: Ranks = SINGLE_PROCESS,
) -> dict[str, float]:
    """Mean of every loss term over ``clouds`` (N, P, 3) on the model's device (each
    rank scores its slice of every batch)."""
    model.eval()
    sums = dict.fromkeys(LOSS_KEYS, 0.0)
    with torch.no_grad():
        for start in range(0, len(clouds), batch_size):
            batch = ranks.part(clouds[start : start + batch_size])
            if len(batch) == 0:
                continue
            losses = reconstruction_losses(model(batch), batch, weights)
            for k in LOSS_KEYS:
                sums[k] += float(losses[k].sum())
    return _means(sums, len(clouds), ranks)


def _means(sums: dict[str, float], count: int, ranks: Ranks) -> dict[str, float]:
    """``sums`` of per-cloud values (summed over the ranks) divided by ``count``."""
    return {k: v / count for k, v in zip(sums, ranks.sum(list(sums.values())), strict=True)}


def _train_epoch(
    model: PartAutoencoder,
    optimizer: torch.optim.Optimizer,
    clouds: torch.Tensor,
    config: PretrainConfig,
    weights: ReconstructionWeights,
    generator: torch.Generator,
    on_step: Callable[[dict[str, float]], None] | None,
    ranks: Ranks = SINGLE_PROCESS,
) -> dict[str, float]:
    """One epoch in shuffled global batches (each rank trains on its slice of each);
    returns the mean of every training term over ``clouds``."""
    model.train()
    order = torch.randperm(len(clouds), generator=generator).to(clouds.device)
    sums = dict.fromkeys(TRAIN_KEYS, 0.0)
    for start in range(0, len(clouds), config.batch_size):
        chunk = order[start : start + config.batch_size]
        batch = clouds[ranks.part(chunk)]
        optimizer.zero_grad(set_to_none=True)
        if len(batch):
            losses = reconstruction_losses(model(batch), batch, weights, world=False)
            loss = losses["total"].mean()
            if not torch.isfinite(loss):
                step_number = start // config.batch_size
                raise FloatingPointError(f"non-finite loss at epoch step {step_number}")
            loss.backward()
            step = {k: float(v.detach().mean()) for k, v in losses.items()}
            for k in TRAIN_KEYS:
                sums[k] += step[k] * len(batch)
            if on_step is not None:
                on_step(step)
        ranks.step(optimizer, len(batch) / len(chunk))
    return _means(sums, len(clouds), ranks)


def _metrics_columns() -> list[str]:
    return (
        ["epoch", "lr", "seconds"]
        + [f"train_{k}" for k in TRAIN_KEYS]
        + [f"val_{k}" for k in LOSS_KEYS]
    )


def _metrics_row(result: EpochResult) -> dict[str, Any]:
    row: dict[str, Any] = {
        "epoch": result.epoch,
        "lr": repr(result.lr),
        "seconds": f"{result.seconds:.3f}",
    }
    row.update({f"train_{k}": repr(v) for k, v in result.train.items()})
    if result.val is not None:
        row.update({f"val_{k}": repr(v) for k, v in result.val.items()})
    return row


def _load_val(config: PretrainConfig, num_points: int) -> PartClouds | None:
    """The validation clouds, or None when the dataset has no (or an empty) val list."""
    if not config.val_split:
        return None
    path = split_list_path(config.dataset, config.category, config.val_split, config.clean)
    if not path.is_file() or not read_split_list(path):
        return None
    return collect_part_clouds(
        config.dataset, config.category, config.val_split, config.clean, config.parts, num_points
    )


def pretrain(
    config: PretrainConfig,
    resume: bool = False,
    on_step: Callable[[dict[str, float]], None] | None = None,
    on_epoch: Callable[[EpochResult], None] | None = None,
) -> list[EpochResult]:
    """Train the part autoencoder as ``config`` says; returns the epochs run now.

    With ``resume`` the run folder's last checkpoint is loaded (its configuration
    must equal ``config`` apart from ``epochs`` and ``device``) and training
    continues from the next epoch with the same optimizer, scheduler and RNG state.

    Under torchrun the ranks train one model on slices of each global batch
    (:mod:`~partgraph_model.runs.distributed`); only rank 0 writes and calls back.
    """
    device = rank_device(config.device)
    with process_group(device) as ranks:
        on_step, on_epoch = ranks.quiet(on_step), ranks.quiet(on_epoch)
        return _pretrain(config, resume, on_step, on_epoch, device, ranks)


def _pretrain(config, resume, on_step, on_epoch, device, ranks) -> list[EpochResult]:
    model_config = PartAEConfig.from_dict(config.model)
    weights = ReconstructionWeights(**config.weights)
    run = Path(config.out)
    train_clouds = collect_part_clouds(
        config.dataset,
        config.category,
        config.split,
        config.clean,
        config.parts,
        model_config.num_points,
    )
    val_clouds = _load_val(config, model_config.num_points)

    torch.manual_seed(config.seed)
    model = PartAutoencoder(model_config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, config.lr_step, config.lr_gamma)
    generator = torch.Generator().manual_seed(config.seed)
    start_epoch, best, rows = 0, math.inf, []
    if resume:
        start_epoch, best, rows = _restore(run, config, model, optimizer, scheduler, generator)
    if ranks.main:
        write_config(run, PART_RUN, asdict(config))

    train_t = torch.from_numpy(train_clouds.points).to(device)
    val_t = None if val_clouds is None else torch.from_numpy(val_clouds.points).to(device)
    results = []
    for epoch in range(start_epoch, config.epochs):
        began = time.perf_counter()
        lr = optimizer.param_groups[0]["lr"]
        train = _train_epoch(model, optimizer, train_t, config, weights, generator, on_step, ranks)
        scheduler.step()
        val = None if val_t is None else evaluate(model, val_t, config.batch_size, weights, ranks)
        result = EpochResult(epoch, lr, time.perf_counter() - began, train, val)
        rows.append(_metrics_row(result))
        score = (val or train)["total"]
        payload = {
            "epoch": epoch,
            "config": config.to_json(),
            "model_config": json.dumps(model_config.to_dict()),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "best": min(best, score),
            "metrics": metrics_text(_metrics_columns(), rows),
        }
        if score < best and ranks.main:
            save_checkpoint_file(run / PART_RUN.best, PART_RUN, payload)
        best = min(best, score)
        if ranks.main:
            save_checkpoint_file(run / PART_RUN.last, PART_RUN, payload)
            write_metrics(run / PART_RUN.metrics, _metrics_columns(), rows)
        results.append(result)
        if on_epoch is not None:
            on_epoch(result)
    return results


_RESUME_IGNORED = ("epochs", "device")


def _restore(run, config, model, optimizer, scheduler, generator):
    data = load_checkpoint_file(run / PART_RUN.last, PART_RUN)
    saved = PretrainConfig.from_dict(json.loads(data["config"]))
    mine, theirs = asdict(config), asdict(saved)
    differ = [k for k in mine if k not in _RESUME_IGNORED and mine[k] != theirs[k]]
    if differ:
        raise CheckpointError(
            f"{run}: cannot resume with a different configuration ({', '.join(differ)})"
        )
    try:
        model.load_state_dict(data["model"])
        optimizer.load_state_dict(data["optimizer"])
        scheduler.load_state_dict(data["scheduler"])
        generator.set_state(data["rng"])
        torch.set_rng_state(data["torch_rng"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{run}: bad checkpoint state: {exc}") from None
    rows = metrics_rows(data["metrics"])
    return int(data["epoch"]) + 1, float(data["best"]), rows
