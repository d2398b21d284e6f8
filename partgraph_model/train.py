"""The training loop: epochs over a StructureNet-format dataset, validation every epoch,
checkpoints (``last.pt`` every epoch, ``best.pt`` on the best validation loss), a metrics
CSV, TensorBoard logs when tensorboard is installed, and exact resumption.

A run folder RUN holds::

    config.json     the resolved configuration (model, training, data), readable JSON
    metrics.csv     one row per epoch: learning rate, train and validation losses
    last.pt         state after the latest epoch (weights, optimiser, scheduler, RNG)
    best.pt         the epoch with the lowest validation loss
    tensorboard/    event files (only when tensorboard is installed)

Determinism: the shuffling of epoch e is drawn from a generator seeded by (seed, e); the
reparameterisation noise comes from the torch RNG, whose state every checkpoint keeps;
validation uses z = mu. So ``--resume`` after epoch k gives the same weights as a run
that was never interrupted.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch

from partgraph.errors import PartgraphError
from partgraph.io.atomic import write_text_atomic
from partgraph_model.checkpoint import (
    load_checkpoint,
    model_from_checkpoint,
    restore_rng,
    save_checkpoint,
)
from partgraph_model.data import ShapeDataset, find_semantics
from partgraph_model.device import resolve_device
from partgraph_model.losses import LossWeights
from partgraph_model.model import LOSS_NAMES, ModelConfig, StructureNetVAE

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.csv"
LAST, BEST = "last.pt", "best.pt"


class RunError(PartgraphError, ValueError):
    """A run folder cannot be started or resumed (exists already, config mismatch...)."""


@dataclass
class TrainConfig:
    """Options of ``partgraph train`` (the resolved copy is RUN/config.json)."""

    dataset: str
    category: str
    out: str
    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    lr_decay_every: int = 100
    lr_decay_factor: float = 0.9
    feature: int = 256
    hidden: int = 256
    latent: int = 256
    variational: bool = True
    max_depth: int = 10
    clean_subset: bool = True
    seed: int = 0
    device: str = "auto"
    weights: dict = field(default_factory=lambda: LossWeights().to_dict())
    # Part geometry: "box", or "pc" (point clouds, partgraph_model.pointcloud) with the
    # pretrain-parts run whose frozen encoder encodes the part clouds.
    geometry: str = "box"
    part_encoder: str | None = None
    pc_match_points: int = 128
    pc_loss_points: int | None = None
    freeze_part_decoder: bool = False

    def loss_weights(self) -> LossWeights:
        unknown = set(self.weights) - set(LossWeights.names())
        if unknown:
            raise ValueError(f"unknown loss weights {sorted(unknown)}; known: {LOSS_NAMES}")
        return LossWeights(**{**LossWeights().to_dict(), **self.weights})

    @classmethod
    def from_dict(cls, raw: dict) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in raw.items() if k in names})


# ---------------------------------------------------------------------------
# One epoch


def _mean_terms(sums: dict[str, float], count: int) -> dict[str, float]:
    return {k: v / max(count, 1) for k, v in sums.items()}


def run_epoch(
    model: StructureNetVAE,
    data: ShapeDataset,
    weights: LossWeights,
    batch_size: int,
    device: torch.device,
    optimizer: torch.optim.Optimizer | None = None,
    order: list[int] | None = None,
    progress: Callable | None = None,
) -> dict[str, float]:
    """Train (with ``optimizer``) or evaluate (without: z = mu, no gradients) over
    ``data`` in batches; returns the shape-weighted mean of every term and ``total``."""
    order = list(range(len(data))) if order is None else order
    sums = {name: 0.0 for name in ("total", *LOSS_NAMES)}
    train = optimizer is not None
    model.train(train)
    for start in range(0, len(order), batch_size):
        batch = data.batch(order[start : start + batch_size]).to(device)
        with torch.set_grad_enabled(train):
            eps = None if train else torch.zeros(batch.num_shapes, model.config.latent)
            losses = model.losses(batch, None if eps is None else eps.to(device))
            total = weights.total(losses)
            if train:
                optimizer.zero_grad(set_to_none=True)
                total.backward()
                optimizer.step()
        n = batch.num_shapes
        sums["total"] += float(total.detach()) * n
        for name in LOSS_NAMES:
            sums[name] += float(losses[name].detach().mean()) * n
        if progress is not None:
            terms = {k: float(v.detach().mean()) for k, v in losses.items()}
            progress(n, float(total.detach()), terms)
    return _mean_terms(sums, len(order))


# ---------------------------------------------------------------------------
# Metrics


def metrics_columns() -> list[str]:
    terms = ["total", *LOSS_NAMES]
    return ["epoch", "lr", "seconds"] + [f"train_{t}" for t in terms] + [f"val_{t}" for t in terms]


def write_metrics(path: Path, rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=metrics_columns(), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    write_text_atomic(path, buffer.getvalue())


def read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [
            {k: (int(v) if k == "epoch" else float(v)) for k, v in row.items()}
            for row in csv.DictReader(f)
        ]


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))


# ---------------------------------------------------------------------------
# The loop


def _build(cfg: TrainConfig, semantics, device: torch.device):
    torch.manual_seed(cfg.seed)
    model_cfg = ModelConfig.from_semantics(
        semantics,
        feature=cfg.feature,
        hidden=cfg.hidden,
        latent=cfg.latent,
        variational=cfg.variational,
        max_depth=cfg.max_depth,
    )
    if cfg.geometry != "box":
        from partgraph_model.pointcloud.geometry import build_train_model

        model = build_train_model(cfg, semantics).to(device)
    else:
        model = StructureNetVAE(model_cfg).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(
        optimizer, step_size=max(1, cfg.lr_decay_every), gamma=cfg.lr_decay_factor
    )
    return model, optimizer, scheduler


def _write_config(out: Path, cfg: TrainConfig, model: StructureNetVAE, info: dict) -> None:
    resolved = {
        "train": asdict(cfg),
        "model": json.loads(model.config.to_json()),
        "data": info,
    }
    write_text_atomic(out / CONFIG_FILE, json.dumps(resolved, indent=2, sort_keys=True) + "\n")


def load_run_config(out: str | Path) -> TrainConfig:
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise RunError(f"{out} is not a training run: {path} is missing")
    return TrainConfig.from_dict(json.loads(path.read_text())["train"])


def train(
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    """Train (or resume) a run; returns {"epochs": completed, "best_val": ..., "rows": ...}.

    The dataset is read and checked before anything is written (DatasetError on unknown
    labels, too many children, missing boxes or an empty split)."""
    out = Path(cfg.out)
    if resume:
        saved = load_run_config(out)
        cfg = TrainConfig.from_dict({**asdict(saved), "epochs": cfg.epochs, "out": cfg.out})
    elif (out / LAST).exists():
        raise RunError(f"{out} already holds a run ({LAST}); pass --resume or another --out")
    weights = cfg.loss_weights()
    device = resolve_device(cfg.device)
    semantics = find_semantics(cfg.dataset, cfg.category)
    train_data = ShapeDataset.from_split(
        cfg.dataset, cfg.category, "train", semantics, cfg.clean_subset
    )
    val_data = ShapeDataset.from_split(
        cfg.dataset, cfg.category, "val", semantics, cfg.clean_subset
    )

    model, optimizer, scheduler = _build(cfg, semantics, device)
    start, best, rows = 0, math.inf, []
    if resume:
        payload = load_checkpoint(out / LAST)
        model = model_from_checkpoint(payload, device, out / LAST)
        optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        optimizer.load_state_dict(payload["optimizer"])
        scheduler = torch.optim.lr_scheduler.StepLR(
            optimizer, step_size=max(1, cfg.lr_decay_every), gamma=cfg.lr_decay_factor
        )
        scheduler.load_state_dict(payload["scheduler"])
        restore_rng(payload)
        start = payload["epoch"]
        best = json.loads(payload["state"]).get("best_val", math.inf)
        rows = [r for r in read_metrics(out / METRICS_FILE) if r["epoch"] <= start]
        log(f"resuming {out} after epoch {start}")
    if cfg.geometry != "box":  # the parts are the npz clouds (+ their frozen features)
        from partgraph_model.pointcloud.geometry import prepare_dataset

        train_data = prepare_dataset(train_data, cfg.dataset, cfg.category, model)
        val_data = prepare_dataset(val_data, cfg.dataset, cfg.category, model)
    info = {
        "semantics": semantics.category,
        "num_labels": len(semantics),
        "train_shapes": len(train_data),
        "val_shapes": len(val_data),
        "device": str(device),
    }
    _write_config(out, cfg, model, info)
    writer = _tensorboard(out)
    if writer is None and start == 0:
        log("tensorboard is not installed: metrics go to metrics.csv only")

    for epoch in range(start, cfg.epochs):
        began = time.perf_counter()
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
        order = torch.randperm(len(train_data), generator=generator).tolist()
        bar = _progress_bar(progress, len(order), f"epoch {epoch + 1}/{cfg.epochs}")
        lr = optimizer.param_groups[0]["lr"]
        train_terms = run_epoch(
            model, train_data, weights, cfg.batch_size, device, optimizer, order, bar
        )
        if bar is not None:
            bar.close()
        scheduler.step()
        val_terms = run_epoch(model, val_data, weights, cfg.batch_size, device)
        row = {"epoch": epoch + 1, "lr": lr, "seconds": time.perf_counter() - began}
        row.update({f"train_{k}": v for k, v in train_terms.items()})
        row.update({f"val_{k}": v for k, v in val_terms.items()})
        rows.append(row)
        write_metrics(out / METRICS_FILE, rows)
        if writer is not None:
            for key, value in row.items():
                if key != "epoch":
                    writer.add_scalar(key.replace("_", "/", 1), value, epoch + 1)
            writer.flush()
        improved = val_terms["total"] < best
        best = min(best, val_terms["total"])
        state = {"best_val": best, "train": train_terms, "val": val_terms}
        save_checkpoint(
            out / LAST, model, optimizer=optimizer, scheduler=scheduler, epoch=epoch + 1,
            state=state,
        )  # fmt: skip
        if improved:
            save_checkpoint(out / BEST, model, epoch=epoch + 1, state=state)
        log(
            f"epoch {epoch + 1}: train {train_terms['total']:.4f}  val {val_terms['total']:.4f}"
            + ("  (best)" if improved else "")
        )
    if writer is not None:
        writer.close()
    return {"epochs": max(start, cfg.epochs), "best_val": best, "rows": rows}


def _progress_bar(enabled: bool, total: int, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal (logs, CI)
    bar = tqdm(total=total, desc=desc, unit="shape", leave=False, disable=None)

    def update(n: int, total_loss: float, terms: dict[str, float]) -> None:
        bar.update(n)
        shown = {"loss": total_loss, **{k: terms[k] for k in ("box", "exists", "edge", "kl")}}
        bar.set_postfix({k: f"{v:.3f}" for k, v in shown.items()}, refresh=False)

    update.close = bar.close
    return update
