"""Data-parallel training over several processes (``torchrun``), one layer for the three
training loops (``train``, ``pretrain-parts``, ``train-abstraction``).

A loop runs inside :func:`process_group`. Without torchrun's environment (``WORLD_SIZE``
unset or 1) it gets :data:`SINGLE_PROCESS`, whose every method is the identity, so a
single process computes exactly what it computed before this module existed. Under
``torchrun --nproc_per_node N`` it joins the process group (NCCL on CUDA, Gloo on the
CPU) and:

- every rank draws the same global order and the same global batches (``--batch-size``
  is the global batch); rank r takes the contiguous slice :meth:`Ranks.bounds` of each
  batch (sizes differ by at most one; a slice may be empty);
- each rank's gradient of its slice's mean loss is weighted by its share of the batch
  and summed over the ranks before the optimiser steps (:meth:`Ranks.step`): the
  gradient of the global batch's mean, as one process computes it, to float rounding;
- sums of per-item losses (training and validation metrics) are summed over the ranks
  (:meth:`Ranks.sum`);
- only rank 0 writes files and logs (:attr:`Ranks.main`).

Random draws that one process makes per batch (reparameterisation noise, input
augmentation) are made by every rank for the whole global batch, then sliced, so the
torch RNG state is the same on every rank and the same as one process's: a checkpoint
holds the global position (epoch, RNG states), and a run resumes with any rank count.

Gradients are summed by hand (one all-reduce of a flat buffer per step) rather than by
``DistributedDataParallel``: the tree VAE's loss is not its ``forward``, a rank's slice
may be empty or leave parameters unused, and Adam must see "no gradient" exactly where
one process would (a parameter unused by the whole global batch).

Every collective has a timeout (:data:`TIMEOUT_ENV`, default :data:`DEFAULT_TIMEOUT_S`):
a rank that dies or hangs makes the others raise :class:`DistributedError` instead of
waiting forever.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import TypeVar

import torch
import torch.distributed as dist

from partgraph.errors import PartgraphError, first_line
from partgraph_model.runs.device import resolve_device

TIMEOUT_ENV = "PARTGRAPH_DIST_TIMEOUT"
"""Seconds a rank waits in a collective (or at start-up) for the others."""
DEFAULT_TIMEOUT_S = 600.0

Item = TypeVar("Item")


class DistributedError(PartgraphError, RuntimeError):
    """The process group cannot start, or another rank stopped or stopped answering."""


def launched_world_size() -> int:
    """The number of ranks torchrun started (``WORLD_SIZE``; 1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_main_process() -> bool:
    """Whether this process is rank 0 (or the only one): the one that prints."""
    return os.environ.get("RANK", "0") == "0"


def rank_device(name: str | torch.device | None = "auto") -> torch.device:
    """:func:`~partgraph_model.runs.device.resolve_device`, except that under torchrun a
    CUDA device without an index is this rank's GPU (``cuda:LOCAL_RANK``)."""
    device = resolve_device(name)
    if launched_world_size() > 1 and device.type == "cuda" and device.index is None:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return device


def timeout_seconds() -> float:
    """:data:`TIMEOUT_ENV` as seconds (positive); DistributedError when it is not."""
    raw = os.environ.get(TIMEOUT_ENV, "")
    try:
        seconds = float(raw) if raw else DEFAULT_TIMEOUT_S
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise DistributedError(f"{TIMEOUT_ENV}={raw!r}: expected a positive number of seconds")
    return seconds


@dataclass(frozen=True)
class Ranks:
    """This process's place among the ranks of a data-parallel run."""

    rank: int = 0
    world: int = 1
    timeout_s: float = DEFAULT_TIMEOUT_S

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes files and logs."""
        return self.rank == 0

    def bounds(self, count: int) -> tuple[int, int]:
        """This rank's rows [lo, hi) of a global batch of ``count`` items."""
        return count * self.rank // self.world, count * (self.rank + 1) // self.world

    def part(self, items: Sequence[Item]) -> Sequence[Item]:
        """This rank's slice of a global batch ``items``."""
        lo, hi = self.bounds(len(items))
        return items[lo:hi]

    def quiet(self, callback: Callable[..., None] | None) -> Callable[..., None] | None:
        """``callback`` (a log, a progress bar) on rank 0; None (the caller's "no
        callback") on the others."""
        return callback if self.main else None

    def sum(self, values: Sequence[float]) -> list[float]:
        """Each of ``values`` summed over the ranks (float64)."""
        if not self.distributed:
            return list(values)
        total = torch.tensor(list(values), dtype=torch.float64, device=_collective_device())
        self._collective("summing metrics", lambda: dist.all_reduce(total))
        return total.tolist()

    def step(self, optimizer: torch.optim.Optimizer, share: float) -> None:
        """``optimizer.step()`` on the gradients of the global batch: each rank's gradient
        (of the mean loss over its slice) weighted by ``share`` (its slice's fraction of
        the global batch) and summed over the ranks (:meth:`sum_gradients`)."""
        self.sum_gradients((p for g in optimizer.param_groups for p in g["params"]), share)
        optimizer.step()

    def sum_gradients(self, parameters: Iterable[torch.nn.Parameter], weight: float) -> None:
        """Set each trainable parameter's ``grad`` to the sum over the ranks of ``weight``
        (this rank's share of the global batch) times its gradient; a parameter that no
        rank gave a gradient keeps none (so Adam skips it, as it would in one process)."""
        if not self.distributed:
            return
        params = [p for p in parameters if p.requires_grad]
        if not params:
            return
        has_grad = torch.tensor([float(p.grad is not None) for p in params])
        flat = torch.cat([_weighted_grad(p, weight) for p in params] + [has_grad.to(params[0])])
        self._collective("summing gradients", lambda: dist.all_reduce(flat))
        given = (flat[-len(params) :] > 0).tolist()  # by some rank
        start = 0
        for param, any_grad in zip(params, given, strict=True):
            size = param.numel()
            param.grad = flat[start : start + size].view_as(param) if any_grad else None
            start += size

    def barrier(self, what: str) -> None:
        """Wait until every rank got here."""
        if self.distributed:
            self._collective(what, dist.barrier)

    def _collective(self, what: str, call: Callable[[], object]) -> None:
        try:
            call()
        except RuntimeError as exc:  # DistBackendError and Gloo/NCCL errors are RuntimeErrors
            raise DistributedError(
                f"rank {self.rank} of {self.world}: {what} failed: another rank stopped or"
                f" did not answer within {self.timeout_s:g} s ({first_line(exc)})"
            ) from None


SINGLE_PROCESS = Ranks()


def silent(*_: object) -> None:
    """A log function that prints nothing (a log on ranks other than 0)."""


def _weighted_grad(param: torch.nn.Parameter, weight: float) -> torch.Tensor:
    """``weight`` times the parameter's gradient, flat (zeros when it has none)."""
    if param.grad is None:
        return param.new_zeros(param.numel())
    return (param.grad.detach() * weight).reshape(-1)


def _collective_device() -> torch.device:
    """Where the backend wants tensors: this rank's GPU under NCCL, else the CPU."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


@contextmanager
def process_group(device: torch.device) -> Iterator[Ranks]:
    """The ranks of this run: :data:`SINGLE_PROCESS` without torchrun; under torchrun the
    process group (NCCL when ``device`` is CUDA, else Gloo) joined from its environment
    (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``), left on exit. A group
    the caller already joined is used as it is and left to the caller."""
    if dist.is_available() and dist.is_initialized():
        yield Ranks(dist.get_rank(), dist.get_world_size(), timeout_seconds())
        return
    world = launched_world_size()
    if world <= 1:
        yield SINGLE_PROCESS
        return
    ranks = Ranks(int(os.environ.get("RANK", "0")), world, timeout_seconds())
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    try:
        dist.init_process_group(backend, timeout=timedelta(seconds=ranks.timeout_s))
    except (RuntimeError, ValueError) as exc:
        raise DistributedError(
            f"rank {ranks.rank} of {world}: cannot join the {backend} process group within"
            f" {ranks.timeout_s:g} s ({first_line(exc)})"
        ) from None
    try:
        yield ranks
        ranks.barrier("waiting for the other ranks to finish")
    finally:
        dist.destroy_process_group()


def cuda_rng_states(device: torch.device) -> list[torch.Tensor]:
    """The CUDA RNG states a checkpoint keeps: the training device's state, once for every
    device index. Every rank draws the same numbers on its own device, so that state is
    each rank's, and a run resumes from it on any device and any number of ranks (a
    single-process run on ``cuda:1`` resumed on two ranks continues its own stream on
    ``cuda:0`` too). Off CUDA: every device's state, as torch keeps them."""
    if not torch.cuda.is_available():
        return []
    if device.type != "cuda":
        return torch.cuda.get_rng_state_all()
    return [torch.cuda.get_rng_state(device)] * torch.cuda.device_count()
