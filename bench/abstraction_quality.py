"""Benchmark the quality of shape abstraction on a fixtures-scale dataset (not a test).

Issue 13's quality targets: on the fixtures-scale dataset, abstraction from full clouds
beats retrieval on chamfer and segmentation accuracy, and partial-view inputs stay within
1.5x of full-cloud chamfer. In one run this script

1. writes ``--count`` procedural Chair shapes (``partgraph make-fixtures``'s generator,
   seed ``--seed``) and builds them with the dataset pipeline (``build-dataset``:
   hashed 7:1:2 train/val/test split, ``--node-points`` samples a node in the npz), so
   the point encoder reads the dataset's real npz leaf clouds;
2. trains a non-variational box auto-encoder (as README recommends for abstraction)
   for ``--vae-epochs`` epochs;
3. trains the PointNet++ point encoder (``train-abstraction --input points``, default
   sizes) for ``--epochs`` epochs on ``--points`` points an input (2048 by default, not
   the paper's 10k, so that it fits the time on 2 CPU cores);
4. runs ``eval-abstraction`` on the test split, prints its table (full / partial /
   retrieval / upper bound) and one PASS/FAIL line a target:
   full beats retrieval on chamfer (lower) AND on segmentation accuracy (higher, at
   every label depth), and partial chamfer <= 1.5 x full chamfer.

Every stage prints its wall time. With ``--out`` the stages resume: a second run into
the same folder reuses the built dataset and continues the auto-encoder and the encoder
to larger ``--vae-epochs`` / ``--epochs`` (an encoder trained against an auto-encoder
that has since trained further is discarded and trained again). Retrieval and the
upper bound are measured in the same run on the same test inputs
(``partgraph_model.applications.evaluate_abstraction``).

    .venv/bin/python bench/abstraction_quality.py [--count 160] [--vae-epochs 140]
        [--epochs 20] [--points 2048] [--out DIR]

About 20-25 minutes on 2 shared CPU cores with the defaults (stages measured in one
resumed run: fixtures 67 s, build 81 s, AE ~6 s an epoch, encoder 193 s, eval 144 s).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

PARTIAL_CHAMFER_RATIO = 1.5
"""Issue 13: partial-view chamfer at most this multiple of full-cloud chamfer."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=160, help="procedural Chair shapes")
    parser.add_argument("--seed", type=int, default=0, help="fixtures, build and training seed")
    parser.add_argument("--node-points", type=int, default=1000, help="npz samples a node")
    parser.add_argument("--vae-epochs", type=int, default=140)
    parser.add_argument("--vae-batch", type=int, default=16)
    parser.add_argument("--feature", type=int, default=256, help="box AE feature/latent size")
    parser.add_argument("--epochs", type=int, default=20, help="point-encoder epochs")
    parser.add_argument("--batch-size", type=int, default=16, help="point-encoder batch")
    parser.add_argument("--lr-step", type=int, default=8, help="point-encoder lr halving")
    parser.add_argument("--points", type=int, default=2048, help="points an input cloud")
    # 1: on a 2-core machine shared with other jobs, 2 torch threads made epochs up to
    # 10x slower (threads waiting on each other); 1 thread ran steadily
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--workers", type=int, default=2, help="build-dataset processes")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=None, help="keep everything here")
    parser.add_argument(
        "--dataset", type=Path, default=None,
        help="reuse a Chair dataset an earlier run built (OUT/dataset): no fixtures, no build",
    )  # fmt: skip
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    began = time.perf_counter()
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        run(args, args.out)
    else:
        with tempfile.TemporaryDirectory(prefix="abs_quality_") as tmp:
            run(args, Path(tmp))
    print(f"total wall time: {(time.perf_counter() - began) / 60:.1f} min")


def stage(name: str, began: float) -> float:
    """Print the wall time of a stage begun at ``began``; returns now."""
    now = time.perf_counter()
    print(f"{name}: {now - began:.1f} s", flush=True)
    return now


def run(args: argparse.Namespace, out: Path) -> None:
    from partgraph.dataset import BuildConfig, build_dataset
    from partgraph.fixtures.generate import generate
    from partgraph.io.structurenet import split_list_path
    from partgraph_model.applications.evaluate_abstraction import (
        AbstractionEvalSettings,
        evaluate_abstraction_run,
        format_table,
    )
    from partgraph_model.network.model import ModelConfig
    from partgraph_model.runs.folder import ABSTRACTION_RUN, VAE_RUN
    from partgraph_model.runs.train import TrainConfig, read_epoch_metrics, train
    from partgraph_model.runs.train_abstraction import AbstractionConfig, train_abstraction

    began = time.perf_counter()
    dataset = args.dataset
    if dataset is None and (out / "dataset" / "stats.json").is_file():
        dataset = out / "dataset"  # built by an earlier run into this --out
    if dataset is None:
        dataset = out / "dataset"
        generate(out / "fixtures", args.count, args.seed, categories=["Chair"])
        began = stage(f"fixtures: {args.count} Chair shapes", began)
        build = BuildConfig(
            partnet_root=out / "fixtures", out=dataset, category="Chair",
            workers=args.workers, points=args.node_points, seed=args.seed, quiet=True,
        )  # fmt: skip
        summary = build_dataset(build)
        began = stage(f"build-dataset: {summary.written} written, {summary.failed} failed", began)
    sizes = {
        s: len(split_list_path(dataset, "Chair", s, True).read_text().split())
        for s in ("train", "val", "test")
    }
    print(f"dataset {dataset}: split sizes {sizes}")

    size = args.feature
    model = ModelConfig(feature=size, hidden=size, latent=size, variational=False)
    vae = TrainConfig(
        dataset=str(dataset), category="Chair", out=str(out / "vae"),
        epochs=args.vae_epochs, batch_size=args.vae_batch, model=model, seed=args.seed,
        device=args.device,
    )  # fmt: skip
    resume_vae = (out / "vae" / VAE_RUN.last).is_file()
    epochs_before = len(read_epoch_metrics(out / "vae" / VAE_RUN.metrics)) if resume_vae else 0
    trained = train(vae, resume=resume_vae, progress=False, log=lambda _: None)
    done = "resumed to" if resume_vae else "trained for"
    began = stage(
        f"box auto-encoder {done} {args.vae_epochs} epochs,"
        f" best val loss {trained['best_val']:.4f}",
        began,
    )

    cfg = AbstractionConfig(
        run=str(out / "vae"), out=str(out / "abs"), points=args.points, epochs=args.epochs,
        batch_size=args.batch_size, lr_step=args.lr_step, seed=args.seed, device=args.device,
    )  # fmt: skip
    resume_abs = (out / "abs" / ABSTRACTION_RUN.last).is_file()
    if resume_abs and len(trained["rows"]) > epochs_before:
        # the auto-encoder just trained further: the old encoder's targets are stale
        shutil.rmtree(out / "abs")
        resume_abs = False
    rows = train_abstraction(cfg, resume_abs, log=lambda line: print(line, flush=True))
    best = min(r["val_loss"] for r in rows)
    began = stage(f"point encoder: {args.epochs} epochs, best val loss {best:.4f}", began)

    settings = AbstractionEvalSettings(split="test", seed=args.seed, device=args.device)
    result, path = evaluate_abstraction_run(out / "abs", settings, out=out / "metrics.json")
    stage(f"eval-abstraction (metrics in {path})", began)
    print(format_table(result))
    for line in verdicts(result):
        print(line)


def verdicts(result: dict) -> list[str]:
    """One PASS/FAIL line a target of issue 13, from ``eval-abstraction``'s result."""
    metrics = {m: result["methods"][m]["metrics"] for m in result["methods"]}
    full, retrieval, partial = metrics["full"], metrics["retrieval"], metrics["partial"]
    seg_keys = [f"seg_depth_{d}" for d in result["depths"]]
    chamfer_better = full["chamfer"] < retrieval["chamfer"]
    seg_better = all(full[k] > retrieval[k] for k in seg_keys)
    seg_text = ", ".join(f"seg@{k[10:]} {full[k]:.4f} vs {retrieval[k]:.4f}" for k in seg_keys)
    ratio = partial["chamfer"] / full["chamfer"]

    def verdict(ok: bool) -> str:
        return "PASS" if ok else "FAIL"

    return [
        f"{verdict(chamfer_better and seg_better)}: full beats retrieval on chamfer"
        f" ({full['chamfer']:.4f} vs {retrieval['chamfer']:.4f}: {verdict(chamfer_better)})"
        f" and segmentation accuracy ({seg_text}: {verdict(seg_better)})",
        f"{verdict(ratio <= PARTIAL_CHAMFER_RATIO)}: partial chamfer {partial['chamfer']:.4f}"
        f" = {ratio:.2f} x full {full['chamfer']:.4f} (target <= {PARTIAL_CHAMFER_RATIO})",
    ]


if __name__ == "__main__":
    main()
