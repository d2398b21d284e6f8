"""Running a training job on several local CPU ranks (Gloo on 127.0.0.1), as torchrun
would, for tests: each rank is a process with torchrun's environment variables, and
reports back whether its job raised.

Ranks are forked where the platform can (a fresh ``spawn`` process spends seconds
importing torch again); a forked rank uses one torch thread, so it never enters an
OpenMP region its parent's thread pool would have to serve."""

from __future__ import annotations

import multiprocessing
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from partgraph_model.runs.distributed import TIMEOUT_ENV, Ranks, process_group, silent


@dataclass(frozen=True)
class RankOutcome:
    """How one rank ended: its exit code (None: still running when it was killed), the
    error its job raised ("Type: message", None when it returned) and when it ended
    (seconds after the ranks were started)."""

    rank: int
    exitcode: int | None
    error: str | None
    seconds: float


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_ranks(
    world: int,
    job: Callable[..., Any],
    args: Sequence[Any] = (),
    timeout_s: float = 120.0,
    collective_timeout_s: float | None = None,
) -> list[RankOutcome]:
    """Run ``job(*args)`` in ``world`` processes that form one Gloo process group on
    127.0.0.1 (``job`` must be importable: a module-level function). A rank still
    running after ``timeout_s`` is killed. ``collective_timeout_s`` sets
    :data:`~partgraph_model.runs.distributed.TIMEOUT_ENV` for the ranks."""
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    queue = context.SimpleQueue()
    env = {
        "WORLD_SIZE": str(world),
        "LOCAL_WORLD_SIZE": str(world),
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(free_port()),
        "OMP_NUM_THREADS": "1",
    }
    if collective_timeout_s is not None:
        env[TIMEOUT_ENV] = str(collective_timeout_s)
    began = time.perf_counter()
    processes = [
        context.Process(target=_rank_main, args=(rank, env, job, tuple(args), queue))
        for rank in range(world)
    ]
    for process in processes:
        process.start()
    ended: dict[int, float] = {}
    deadline = began + timeout_s
    while len(ended) < world and time.perf_counter() < deadline:
        for rank, process in enumerate(processes):
            if rank not in ended and not process.is_alive():
                ended[rank] = time.perf_counter() - began
        time.sleep(0.05)
    for process in processes:
        if process.is_alive():
            process.kill()
        process.join()
    errors: dict[int, str | None] = {}
    while not queue.empty():
        rank, error = queue.get()
        errors[rank] = error
    return [
        RankOutcome(
            rank, p.exitcode if rank in ended else None, errors.get(rank), ended.get(rank, -1.0)
        )
        for rank, p in enumerate(processes)
    ]


def _rank_main(rank: int, env: dict, job: Callable, args: tuple, queue) -> None:
    os.environ.update(env, RANK=str(rank), LOCAL_RANK=str(rank))
    import torch

    torch.set_num_threads(1)
    try:
        job(*args)
    except Exception as exc:  # reported to the parent, which asserts on it
        queue.put((rank, f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from None
    queue.put((rank, None))


# ---------------------------------------------------------------------------
# Jobs


def train_all(runs: Sequence[tuple[str, Any, bool]]) -> None:
    """Run each (kind, config, resume) in turn, quietly, in one process group (joined
    here, as a script running several trainings would: the loops use a group that
    exists): kind ``train`` (a TrainConfig), ``pretrain-parts`` (PretrainConfig) or
    ``train-abstraction`` (AbstractionConfig)."""
    import torch

    from partgraph_model.runs.pretrain_parts import pretrain
    from partgraph_model.runs.train import train
    from partgraph_model.runs.train_abstraction import train_abstraction

    with process_group(torch.device("cpu")):
        for kind, cfg, resume in runs:
            if kind == "train":
                train(cfg, resume, progress=False, log=silent)
            elif kind == "pretrain-parts":
                pretrain(cfg, resume)
            elif kind == "train-abstraction":
                train_abstraction(cfg, resume, log=silent)
            else:
                raise ValueError(f"unknown kind of run {kind!r}")


def fail_in_first_step(cfg: Any, failing_rank: int, how: str) -> None:
    """``train(cfg)``, except that rank ``failing_rank`` at its first optimiser step
    dies (``how="die"``: exits with status 3 at once) or hangs (``how="hang"``: sleeps
    for two collective timeouts and a second, then exits with status 4)."""
    from partgraph_model.runs.train import train

    if int(os.environ["RANK"]) == failing_rank:
        Ranks.step = _dies if how == "die" else _hangs  # this process only
    train(cfg, progress=False, log=silent)


def _dies(self, optimizer, share) -> None:
    os._exit(3)


def _hangs(self, optimizer, share) -> None:
    time.sleep(2 * self.timeout_s + 1)
    os._exit(4)
