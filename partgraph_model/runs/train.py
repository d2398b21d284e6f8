"""The training loop: epochs over a StructureNet-format dataset, validation every epoch,
checkpoints (``last.pt`` every epoch, ``best.pt`` on the best validation loss), a metrics
CSV, TensorBoard logs when tensorboard is installed, and exact resumption.

The run folder is :mod:`partgraph_model.runs.folder`'s (:data:`VAE_RUN`), plus
``tensorboard/`` event files when tensorboard is installed. ``config.json`` holds
``train`` (this module's :class:`TrainConfig`, without its model part), ``model`` (the
resolved :class:`ModelConfig`, vocabulary included) and ``data`` (what was read).

Determinism: the shuffling of epoch e is drawn from a generator seeded by (seed, e); the
reparameterisation noise comes from the torch RNG, whose state every checkpoint keeps;
validation uses z = mu. So ``--resume`` after epoch k gives the same weights as a run
that was never interrupted.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from partgraph.io.semantics import Semantics
from partgraph_model.data import ShapeDataset, find_semantics
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.model import LOSS_NAMES, ModelConfig, StructureNetVAE
from partgraph_model.parts.registry import geometry_named
from partgraph_model.runs.checkpoint import (
    load_checkpoint,
    model_from_checkpoint,
    restore_rng,
    save_checkpoint,
)
from partgraph_model.runs.device import deterministic_algorithms
from partgraph_model.runs.distributed import (
    SINGLE_PROCESS,
    Ranks,
    cuda_rng_states,
    process_group,
    rank_device,
    silent,
)
from partgraph_model.runs.folder import (
    VAE_RUN,
    RunError,
    numeric_rows,
    read_config,
    read_metrics,
    write_config,
    write_metrics,
)

_OLD_MODEL_KEYS = ("feature", "hidden", "latent", "variational", "max_depth")
_OLD_PC_KEYS = {
    "part_encoder": "part_encoder",
    "pc_match_points": "match_points",
    "pc_loss_points": "loss_points",
    "freeze_part_decoder": "freeze_decoder",
}
"""``config.json`` keys of runs written before ``TrainConfig`` nested the model's sizes
and the geometry's options (such runs still resume)."""


@dataclass
class TrainConfig:
    """Options of ``partgraph train`` (the resolved copy is RUN/config.json).

    ``model``: the model's sizes and options (its vocabulary comes from the dataset);
    ``geometry``: a part geometry of :mod:`partgraph_model.parts` with its
    ``geometry_options`` (for ``pc``: ``part_encoder``, the pretrain-parts run, and
    optionally ``match_points``, ``loss_points``, ``freeze_decoder``).
    """

    dataset: str
    category: str
    out: str
    epochs: int = 200
    batch_size: int = 32
    lr: float = 1e-3
    lr_decay_every: int = 100
    lr_decay_factor: float = 0.9
    model: ModelConfig = field(default_factory=ModelConfig)
    clean_subset: bool = True
    seed: int = 0
    device: str = "auto"
    weights: dict = field(default_factory=lambda: LossWeights().to_dict())
    geometry: str = "box"
    geometry_options: dict = field(default_factory=dict)

    def loss_weights(self) -> LossWeights:
        unknown = set(self.weights) - set(LossWeights.names())
        if unknown:
            raise ValueError(f"unknown loss weights {sorted(unknown)}; known: {LOSS_NAMES}")
        return LossWeights(**{**LossWeights().to_dict(), **self.weights})

    def model_config(self, semantics: Semantics) -> ModelConfig:
        """The model's configuration with the dataset's vocabulary."""
        return self.model.with_semantics(semantics)

    def to_dict(self) -> dict[str, Any]:
        """``config.json``'s ``train`` part (the model is written beside it, resolved)."""
        raw = asdict(self)
        del raw["model"]
        return raw

    @classmethod
    def from_dict(cls, raw: dict, model: dict | None = None) -> TrainConfig:
        """From ``config.json``'s ``train`` and ``model`` parts (older flat layouts too)."""
        raw = dict(raw)
        model = dict(model if model is not None else raw.get("model") or {})
        for key in _OLD_MODEL_KEYS:
            if key in raw:
                model.setdefault(key, raw.pop(key))
        options = dict(raw.get("geometry_options") or {})
        for old, new in _OLD_PC_KEYS.items():
            value = raw.pop(old, None)
            if raw.get("geometry", "box") != "box" and value is not None:
                options.setdefault(new, value)
        names = {f.name for f in fields(cls)}
        values = {k: v for k, v in raw.items() if k in names}
        values.update(model=ModelConfig.from_dict(model), geometry_options=options)
        return cls(**values)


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
    ranks: Ranks = SINGLE_PROCESS,
) -> dict[str, float]:
    """Train (with ``optimizer``) or evaluate (without: z = mu, no gradients) over
    ``data`` in global batches of ``batch_size`` (each rank takes its slice,
    :mod:`~partgraph_model.runs.distributed`); returns the shape-weighted mean of every
    term and ``total`` over all of ``data``."""
    order = list(range(len(data))) if order is None else order
    sums = {name: 0.0 for name in ("total", *LOSS_NAMES)}
    train = optimizer is not None
    model.train(train)
    for start in range(0, len(order), batch_size):
        chunk = order[start : start + batch_size]
        lo, hi = ranks.bounds(len(chunk))
        eps = _latent_noise(model, len(chunk), train, device)
        if train:
            optimizer.zero_grad(set_to_none=True)
        if hi > lo:
            batch = data.batch(chunk[lo:hi]).to(device)
            with torch.set_grad_enabled(train):
                losses = model.losses(batch, None if eps is None else eps[lo:hi])
                total = weights.total(losses)
                if train:
                    total.backward()
            n = batch.num_shapes
            sums["total"] += float(total.detach()) * n
            for name in LOSS_NAMES:
                sums[name] += float(losses[name].detach().mean()) * n
            if progress is not None:
                terms = {k: float(v.detach().mean()) for k, v in losses.items()}
                progress(len(chunk), float(total.detach()), terms)  # shapes of all ranks
        if train:
            ranks.step(optimizer, (hi - lo) / len(chunk))
    return _mean_terms(dict(zip(sums, ranks.sum(list(sums.values())), strict=True)), len(order))


def _latent_noise(
    model: StructureNetVAE, count: int, train: bool, device: torch.device
) -> Tensor | None:
    """The reparameterisation noise (count, Z) of a global batch: drawn from the torch RNG
    when training a VAE (every rank draws all of it, so the RNG state and each shape's
    noise do not depend on the rank count), zeros when evaluating, None for an
    autoencoder (z = mu)."""
    if not train:
        return torch.zeros(count, model.config.latent).to(device)
    if not model.config.variational:
        return None
    return torch.randn(count, model.config.latent, device=device)


# ---------------------------------------------------------------------------
# Metrics


def metrics_columns() -> list[str]:
    terms = ["total", *LOSS_NAMES]
    return ["epoch", "lr", "seconds"] + [f"train_{t}" for t in terms] + [f"val_{t}" for t in terms]


def _formatted(row: dict) -> dict:
    return {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}


def read_epoch_metrics(path: str | Path) -> list[dict]:
    """The rows of a run's ``metrics.csv``, as numbers (none when there is no file)."""
    return numeric_rows(read_metrics(path))


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))


# ---------------------------------------------------------------------------
# The loop


@dataclass
class _RunState:
    """What an epoch updates: the model, its optimiser and scheduler, the epochs done,
    the best validation loss and the metrics rows so far."""

    model: StructureNetVAE
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.StepLR
    epoch: int = 0
    best: float = math.inf
    rows: list[dict] = field(default_factory=list)
    improved: bool = False  # the latest epoch lowered the best validation loss


def _optimizer(cfg: TrainConfig, model: StructureNetVAE):
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(
        optimizer, step_size=max(1, cfg.lr_decay_every), gamma=cfg.lr_decay_factor
    )
    return optimizer, scheduler


def _new_run(cfg: TrainConfig, semantics: Semantics, device: torch.device) -> _RunState:
    torch.manual_seed(cfg.seed)
    model = geometry_named(cfg.geometry).new_model(cfg, semantics).to(device)
    return _RunState(model, *_optimizer(cfg, model))


def _resumed_run(cfg: TrainConfig, device: torch.device) -> _RunState:
    out = Path(cfg.out)
    payload = load_checkpoint(out / VAE_RUN.last)
    model = model_from_checkpoint(payload, device, out / VAE_RUN.last)
    optimizer, scheduler = _optimizer(cfg, model)
    optimizer.load_state_dict(payload["optimizer"])
    scheduler.load_state_dict(payload["scheduler"])
    restore_rng(payload)
    epoch = payload["epoch"]
    best = json.loads(payload["state"]).get("best_val", math.inf)
    rows = read_epoch_metrics(out / VAE_RUN.metrics)
    return _RunState(
        model, optimizer, scheduler, epoch, best, [r for r in rows if r["epoch"] <= epoch]
    )


def _write_config(cfg: TrainConfig, model: StructureNetVAE, info: dict) -> None:
    resolved = {"train": cfg.to_dict(), "model": asdict(model.config), "data": info}
    write_config(cfg.out, VAE_RUN, resolved)


def load_run_config(out: str | Path) -> TrainConfig:
    raw = read_config(out, VAE_RUN)
    return TrainConfig.from_dict(raw["train"], raw.get("model"))


def _resolved(cfg: TrainConfig, resume: bool) -> TrainConfig:
    """The configuration to run: a resumed run's own (with this call's ``epochs``)."""
    if resume:
        saved = load_run_config(cfg.out)
        return TrainConfig.from_dict({**asdict(saved), "epochs": cfg.epochs, "out": cfg.out})
    if (Path(cfg.out) / VAE_RUN.last).exists():
        raise RunError(
            f"{cfg.out} already holds a run ({VAE_RUN.last}); pass --resume or another --out"
        )
    options = geometry_named(cfg.geometry).check_options(cfg.geometry_options)
    return replace(cfg, geometry_options=options)


def train(
    cfg: TrainConfig,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    """Train (or resume) a run; returns {"epochs": completed, "best_val": ..., "rows": ...}.

    The dataset is read and checked before anything is written (DatasetError on unknown
    labels, too many children, missing boxes or an empty split). Torch runs with its
    deterministic kernels (:func:`~partgraph_model.runs.device.deterministic_algorithms`),
    so the same seed gives the same weights.

    Under torchrun the ranks train one model on slices of each global batch
    (:mod:`~partgraph_model.runs.distributed`); only rank 0 logs and writes."""
    with deterministic_algorithms():
        cfg = _resolved(cfg, resume)
        device = rank_device(cfg.device)
        with process_group(device) as ranks:
            log = ranks.quiet(log) or silent
            return _train(cfg, resume, progress and ranks.main, log, device, ranks)


def _train(
    cfg: TrainConfig,
    resume: bool,
    progress: bool,
    log: Callable[[str], None],
    device: torch.device,
    ranks: Ranks,
) -> dict:
    out = Path(cfg.out)
    weights = cfg.loss_weights()
    semantics = find_semantics(cfg.dataset, cfg.category)
    train_data = ShapeDataset.from_split(
        cfg.dataset, cfg.category, "train", semantics, cfg.clean_subset
    )
    val_data = ShapeDataset.from_split(
        cfg.dataset, cfg.category, "val", semantics, cfg.clean_subset
    )
    run = _resumed_run(cfg, device) if resume else _new_run(cfg, semantics, device)
    if resume:
        log(f"resuming {out} after epoch {run.epoch}")
    geometry = geometry_named(cfg.geometry)
    train_data = geometry.prepare_dataset(train_data, cfg.dataset, run.model)
    val_data = geometry.prepare_dataset(val_data, cfg.dataset, run.model)
    info = {
        "semantics": semantics.category,
        "num_labels": len(semantics),
        "train_shapes": len(train_data),
        "val_shapes": len(val_data),
        "device": str(device),
    }
    writer = None
    if ranks.main:
        _write_config(cfg, run.model, info)
        writer = _tensorboard(out)
    if writer is None and run.epoch == 0:
        log("tensorboard is not installed: metrics go to metrics.csv only")
    for epoch in range(run.epoch, cfg.epochs):
        _train_one_epoch(cfg, run, (train_data, val_data), weights, device, ranks, progress, writer)
        log(
            f"epoch {epoch + 1}: train {run.rows[-1]['train_total']:.4f}"
            f"  val {run.rows[-1]['val_total']:.4f}" + ("  (best)" if run.improved else "")
        )
    if writer is not None:
        writer.close()
    return {"epochs": max(run.epoch, cfg.epochs), "best_val": run.best, "rows": run.rows}


def _train_one_epoch(cfg, run, data, weights, device, ranks, progress, writer) -> None:
    """Epoch ``run.epoch + 1`` over ``data`` (train, val): train, step the scheduler,
    validate, then (rank 0) write the metrics row and the checkpoints (``best`` when
    validation improved)."""
    epoch, model, optimizer = run.epoch, run.model, run.optimizer
    train_data, val_data = data
    began = time.perf_counter()
    generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    order = torch.randperm(len(train_data), generator=generator).tolist()
    bar = _progress_bar(progress, len(order), f"epoch {epoch + 1}/{cfg.epochs}")
    lr = optimizer.param_groups[0]["lr"]
    train_terms = run_epoch(
        model, train_data, weights, cfg.batch_size, device, optimizer, order, bar, ranks
    )
    if bar is not None:
        bar.close()
    run.scheduler.step()
    val_terms = run_epoch(model, val_data, weights, cfg.batch_size, device, ranks=ranks)
    row = {"epoch": epoch + 1, "lr": lr, "seconds": time.perf_counter() - began}
    row.update({f"train_{k}": v for k, v in train_terms.items()})
    row.update({f"val_{k}": v for k, v in val_terms.items()})
    run.rows.append(row)
    run.improved = val_terms["total"] < run.best
    run.best = min(run.best, val_terms["total"])
    run.epoch = epoch + 1
    if ranks.main:
        state = {"best_val": run.best, "train": train_terms, "val": val_terms}
        _write_epoch(cfg, run, state, writer, cuda_rng_states(device))


def _write_epoch(cfg, run, state: dict, writer, rng_cuda: list) -> None:
    """The metrics row of the epoch just done, and its checkpoints."""
    out, row = Path(cfg.out), run.rows[-1]
    write_metrics(out / VAE_RUN.metrics, metrics_columns(), [_formatted(r) for r in run.rows])
    if writer is not None:
        for key, value in row.items():
            if key != "epoch":
                writer.add_scalar(key.replace("_", "/", 1), value, run.epoch)
        writer.flush()
    save_checkpoint(
        out / VAE_RUN.last, run.model, optimizer=run.optimizer, scheduler=run.scheduler,
        epoch=run.epoch, state=state, rng_cuda=rng_cuda,
    )  # fmt: skip
    if run.improved:
        save_checkpoint(
            out / VAE_RUN.best, run.model, epoch=run.epoch, state=state, rng_cuda=rng_cuda
        )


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
