"""Benchmark data-parallel training (not a test): shapes/s of ``partgraph train`` (the box
VAE) and ``partgraph train-abstraction`` (the PointNet++ point encoder) on one process
and on ``--ranks`` ranks started by ``torchrun`` (Gloo on the CPU, NCCL with ``--device
cuda`` on a machine with that many GPUs), in the same run on the same data, and the
ratio.

Throughput is the training shapes over the median wall time of an epoch after the first
(the ``seconds`` column of each run's metrics.csv: training and validation, without the
start-up of the processes). Every process uses ``--threads`` torch threads (default 1),
so 2 ranks use 2 cores where 1 process uses one. The same global batch and seed give the
same weights on any rank count (tests/test_distributed.py), so only speed differs.

    .venv/bin/python bench/distributed.py [--shapes 64] [--batch 16] [--epochs 3]
    .venv/bin/python bench/distributed.py --device cuda --ranks 2   # 2 GPUs
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def partgraph(ranks: int, args: list[str], threads: int) -> float:
    """Run ``partgraph ARGS`` on one process or under torchrun on ``ranks`` ranks (one
    node, a free port on 127.0.0.1); returns the wall seconds, start-up included."""
    if ranks == 1:
        command = [sys.executable, "-m", "partgraph", *args]
    else:
        torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        command = [*torchrun, "--nproc_per_node", str(ranks), "-m", "partgraph", *args]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(REPO)}
    began = time.perf_counter()
    subprocess.run(command, check=True, env=env, cwd=REPO, stdout=subprocess.DEVNULL)
    return time.perf_counter() - began


def epoch_seconds(run: Path) -> float:
    """The median ``seconds`` of a run's epochs after the first."""
    with open(run / "metrics.csv") as f:
        seconds = [float(row["seconds"]) for row in csv.DictReader(f)]
    return statistics.median(seconds[1:] if len(seconds) > 1 else seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=64, help="Training shapes.")
    parser.add_argument("--batch", type=int, default=16, help="Global batch size.")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--feature", type=int, default=64, help="VAE feature size.")
    parser.add_argument("--points", type=int, default=1024, help="train-abstraction points.")
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="Torch threads a process.")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()

    from partgraph_model.testing.synthetic import write_random_dataset

    tmp = Path(tempfile.mkdtemp(prefix="partgraph-bench-ddp-"))
    dataset = tmp / "dataset"
    write_random_dataset(dataset, splits={"train": args.shapes, "val": 8, "test": 1}, seed=0)
    common = ["--epochs", str(args.epochs), "--batch-size", str(args.batch)]
    common += ["--device", args.device, "--no-progress"]
    vae = ["train", str(dataset), "--category", "Chair", "--feature-size", str(args.feature)]
    vae += ["--non-variational", *common]
    abstraction = ["--points", str(args.points), "--dataset", str(dataset), *common]

    rows = []
    for ranks in (1, args.ranks):
        out = tmp / f"vae_{ranks}"
        wall = partgraph(ranks, [*vae, "--out", str(out)], args.threads)
        rows.append(("train (box VAE)", ranks, epoch_seconds(out), wall))
    for ranks in (1, args.ranks):
        out = tmp / f"abs_{ranks}"
        run = ["train-abstraction", str(tmp / "vae_1"), *abstraction, "--out", str(out)]
        wall = partgraph(ranks, run, args.threads)
        rows.append(("train-abstraction (PointNet++)", ranks, epoch_seconds(out), wall))

    print(
        f"{args.shapes} synthetic training shapes (+8 val), global batch {args.batch},"
        f" {args.epochs} epochs, device {args.device}, {args.threads} torch thread(s) a"
        f" process, {os.cpu_count()} CPUs (a shared machine gives noisy numbers)"
    )
    print()
    print("| command | ranks | s/epoch (median after the 1st) | shapes/s | vs 1 rank | wall s |")
    print("|---|---|---|---|---|---|")
    base = {}
    for name, ranks, seconds, wall in rows:
        rate = args.shapes / seconds
        base.setdefault(name, rate)
        print(f"| {name} | {ranks} | {seconds:.2f} | {rate:.1f} | {rate / base[name]:.2f}x"
              f" | {wall:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
