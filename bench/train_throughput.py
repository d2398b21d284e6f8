"""Benchmark training throughput of the box VAE (not a test).

Shapes per second of full training steps (losses + backward + Adam step) at batch 32,
for the level-batched path (``StructureNetVAE.losses``) and the per-shape reference path
(``partgraph_model.testing.reference``: one shape, one node at a time, as StructureNet's released
code trains), both in the same run on the same shapes, with the peak memory of each
(each path runs in its own child process so peak RSS is its own).

Data: ``--source fixtures`` (default) generates procedural fixture chairs and builds a
StructureNet dataset from them with ``partgraph.dataset.build_dataset``; ``--source
synthetic`` uses ``partgraph_model.testing.synthetic`` random hierarchies (no mesh processing).

``--geometry pc`` times the point-cloud model (``partgraph_model.parts.cloud``: frozen
PointNet part encoder, 1000-point part decoder, chamfer losses) against the box model,
both batched, on the same shapes and their npz clouds.

    .venv/bin/python bench/train_throughput.py [--feature 256] [--batch 32] [--threads 2]
    .venv/bin/python bench/train_throughput.py --geometry pc [--loss-points N]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_RATIO = 10.0
TARGET_SHAPES_PER_S = 30.0


def build_source(kind: str, count: int, tmp: Path) -> tuple[Path, str]:
    """A StructureNet dataset root and a description of it."""
    from partgraph_model.testing.synthetic import random_shape

    root = tmp / "dataset"
    if kind == "fixtures":
        from partgraph.dataset import BuildConfig, build_dataset
        from partgraph.fixtures.generate import generate

        start = time.perf_counter()
        generate(tmp / "partnet", count, seed=0, categories=["Chair"])
        build_dataset(BuildConfig(partnet_root=tmp / "partnet", out=root, workers=2, quiet=True))
        took = time.perf_counter() - start
        return root, f"{count} fixture chairs via build_dataset ({took:.0f} s)"
    from partgraph.io.structurenet import hier_dir, write_shape_json

    for i in range(count):
        shape = random_shape(i)
        write_shape_json(hier_dir(root, "Chair") / f"{shape.anno_id}.json", shape)
    return root, f"{count} synthetic random chair hierarchies"


def load_trainable(root: Path, batch: int):
    """The first ``batch`` shapes of ``<root>/chair_hier`` the model can train on."""
    from partgraph.io.structurenet import hier_dir, read_shape_json
    from partgraph_model.data import DatasetError, check_shape, find_semantics

    semantics = find_semantics(root, "Chair")
    shapes, skipped = [], 0
    for path in sorted(hier_dir(root, "Chair").glob("*.json")):
        shape = read_shape_json(path, category="Chair")
        try:
            check_shape(shape, semantics)
        except DatasetError:
            skipped += 1
            continue
        shapes.append(shape)
    if not shapes:
        raise SystemExit(f"no trainable shapes in {root} ({skipped} skipped)")
    while len(shapes) < batch:  # small datasets: repeat shapes to fill the batch
        shapes = shapes + shapes
    return shapes[:batch], semantics, skipped


def child(args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    from partgraph_model.data import ShapeDataset
    from partgraph_model.network.losses import LossWeights
    from partgraph_model.network.model import ModelConfig, StructureNetVAE
    from partgraph_model.testing.reference import reference_losses

    shapes, semantics, _ = load_trainable(Path(args.root), args.batch)
    device = torch.device(args.device)
    torch.manual_seed(0)
    config = ModelConfig.from_semantics(
        semantics, feature=args.feature, hidden=args.feature, latent=args.feature
    )
    model = StructureNetVAE(config)
    data = ShapeDataset(shapes, semantics)
    if args.child == "pc-batched":
        model, data = pc_model_and_data(args, semantics, data)
    model = model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    weights = LossWeights()
    collate_s = []

    def step() -> float:
        if args.child in ("batched", "pc-batched"):
            t = time.perf_counter()
            batch = data.batch(range(len(shapes))).to(device)
            collate_s.append(time.perf_counter() - t)
            losses = model.losses(batch)
        else:
            losses = reference_losses(model, shapes)
        total = weights.total(losses)
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        return float(total.detach())

    step()  # warm-up (allocator, lazy init)
    collate_s.clear()
    if device.type == "cuda":
        torch.cuda.synchronize()
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(args.steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    seconds = (time.perf_counter() - start) / args.steps
    cpu_seconds = (time.process_time() - cpu_start) / args.steps
    load = os.getloadavg()[0]
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    gpu_mb = torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else None
    print(json.dumps({
        "mode": args.child, "step_s": seconds, "shapes_per_s": len(shapes) / seconds,
        "cpu_s": cpu_seconds, "load": load,
        "peak_rss_mb": peak_mb, "gpu_peak_mb": gpu_mb,
        "collate_s": sum(collate_s) / len(collate_s) if collate_s else None,
        "parts": sum(len(s.parts()) for s in shapes) / len(shapes),
        "edges": sum(s.num_edges() for s in shapes) / len(shapes),
        "depth": sum(s.depth() for s in shapes) / len(shapes),
    }))  # fmt: skip


def pc_model_and_data(args, semantics, data):
    """``--geometry pc``: the point-cloud VAE (part autoencoder of the same feature size,
    random weights: throughput does not depend on them) and the dataset with npz clouds."""
    from partgraph_model.network.model import ModelConfig
    from partgraph_model.network.part_autoencoder import NUM_POINTS, PartAEConfig, PartAutoencoder
    from partgraph_model.parts.cloud import cloud_dataset, cloud_model_config, new_cloud_model

    part_ae = PartAutoencoder(PartAEConfig(feat_size=args.feature, num_points=NUM_POINTS))
    sizes = ModelConfig.from_semantics(
        semantics, feature=args.feature, hidden=args.feature, latent=args.feature
    )
    config = cloud_model_config(
        sizes, part_ae, match_points=args.match_points, loss_points=args.loss_points
    )
    model = new_cloud_model(config, part_ae)
    return model, cloud_dataset(data, args.root, NUM_POINTS, model.geometry_encoder)


def report_pc(args, results: dict, description: str, skipped: int) -> None:
    """Table of the point-cloud model against the box model, both batched, same shapes."""
    pc, box = results["pc-batched"], results["batched"]
    print(
        f"data: {description}; {skipped} not trainable; batch {args.batch} "
        f"(mean {pc['parts']:.1f} parts, {pc['edges']:.1f} edges, depth {pc['depth']:.2f})"
    )
    loss_points = args.loss_points or 1000
    print(
        f"feature {args.feature}, device {args.device}, torch threads {args.threads}, "
        f"{os.cpu_count()} cores; {args.steps} timed steps each; point clouds: 1000 points a "
        f"part, chamfer loss on {loss_points}, matching cost on {args.match_points}"
    )
    print()
    gpu_head = " GPU peak MB |" if args.device != "cpu" else ""
    print(
        "| geometry | s / step | shapes / s | vs box | CPU s / step | load avg | peak RSS MB |"
        + gpu_head
    )
    print("|---|---|---|---|---|---|---|" + ("---|" if args.device != "cpu" else ""))
    for name, res in (("pc (batched)", pc), ("box (batched)", box)):
        gpu = f" {res['gpu_peak_mb']:.0f} |" if args.device != "cpu" else ""
        print(
            f"| {name} | {res['step_s']:.3f} | {res['shapes_per_s']:.2f} |"
            f" {res['shapes_per_s'] / box['shapes_per_s']:.2f}x | {res['cpu_s']:.3f} |"
            f" {res['load']:.1f} | {res['peak_rss_mb']:.0f} |{gpu}"
        )
    print()
    print(
        f"pc: {pc['shapes_per_s']:.2f} shapes/s; collate {1000 * pc['collate_s']:.0f} ms of "
        f"{1000 * pc['step_s']:.0f} ms a step"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", choices=["fixtures", "synthetic"], default="fixtures")
    parser.add_argument("--count", type=int, default=48, help="shapes to generate")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--feature", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5, help="timed batched steps")
    parser.add_argument("--reference-steps", type=int, default=1, help="timed per-shape steps")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--omp-wait-policy", default=os.environ.get("OMP_WAIT_POLICY", "ACTIVE"),
        help="OMP_WAIT_POLICY of the timed processes (default: the environment's, else"
        " ACTIVE): on an idle machine ACTIVE is faster (94 vs 52 shapes/s measured);"
        " PASSIVE keeps idle threads from spinning, several times faster when other jobs"
        " share the cores",
    )  # fmt: skip
    parser.add_argument("--root", help=argparse.SUPPRESS)
    parser.add_argument(
        "--geometry",
        choices=["box", "pc"],
        default="box",
        help="pc: the point-cloud model (against box, both batched)",
    )
    parser.add_argument(
        "--match-points", type=int, default=128, help="pc: points per cloud in the matching cost"
    )
    parser.add_argument(
        "--loss-points",
        type=int,
        default=None,
        help="pc: points per cloud in the chamfer loss (default all)",
    )
    parser.add_argument(
        "--child", choices=["batched", "per-shape", "pc-batched"], help=argparse.SUPPRESS
    )
    args = parser.parse_args()
    if args.child:
        child(args)
        return

    with tempfile.TemporaryDirectory(prefix="pg-train-bench-") as tmp:
        root, description = build_source(args.source, args.count, Path(tmp))
        shapes, _, skipped = load_trainable(root, args.batch)
        results = {}
        modes = (("batched", args.steps), ("per-shape", args.reference_steps))
        if args.geometry == "pc":
            if args.source != "fixtures":
                raise SystemExit("--geometry pc needs --source fixtures (npz part clouds)")
            modes = (("pc-batched", args.steps), ("batched", args.steps))
        for mode, steps in modes:
            cmd = [sys.executable, __file__, "--root", str(root), "--child", mode,
                   "--batch", str(args.batch), "--feature", str(args.feature),
                   "--threads", str(args.threads), "--steps", str(steps),
                   "--device", args.device, "--match-points", str(args.match_points)]  # fmt: skip
            if args.loss_points:
                cmd += ["--loss-points", str(args.loss_points)]
            env = {**os.environ, "OMP_WAIT_POLICY": args.omp_wait_policy}
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
            results[mode] = json.loads(out.strip().splitlines()[-1])

    if args.geometry == "pc":
        report_pc(args, results, description, skipped)
        return
    b, r = results["batched"], results["per-shape"]
    print(
        f"data: {description}; {skipped} not trainable; batch {args.batch} "
        f"(mean {b['parts']:.1f} parts, {b['edges']:.1f} edges, depth {b['depth']:.2f})"
    )
    print(
        f"feature {args.feature}, device {args.device}, torch threads {args.threads}, "
        f"{os.cpu_count()} cores, OMP_WAIT_POLICY={args.omp_wait_policy}; steps timed: "
        f"batched {args.steps}, per-shape {args.reference_steps}"
    )
    print()
    print(
        "| path | s / step | shapes / s | vs per-shape | vs target | CPU s / step |"
        " load avg | peak RSS MB |" + (" GPU peak MB |" if args.device != "cpu" else "")
    )
    print("|---|---|---|---|---|---|---|---|" + ("---|" if args.device != "cpu" else ""))
    for name, res, target in (("batched", b, TARGET_SHAPES_PER_S), ("per-shape", r, None)):
        ratio = res["shapes_per_s"] / r["shapes_per_s"]
        vs_target = f"{res['shapes_per_s'] / target:.2f}x of {target:g}/s" if target else "-"
        gpu = f" {res['gpu_peak_mb']:.0f} |" if args.device != "cpu" else ""
        print(
            f"| {name} | {res['step_s']:.3f} | {res['shapes_per_s']:.1f} | {ratio:.1f}x |"
            f" {vs_target} | {res['cpu_s']:.3f} | {res['load']:.1f} |"
            f" {res['peak_rss_mb']:.0f} |{gpu}"
        )
    print()
    speedup = b["shapes_per_s"] / r["shapes_per_s"]
    print(
        f"CPU-time ratio per-shape / batched: {r['cpu_s'] / b['cpu_s']:.1f}x (load-independent"
        " view: CPU seconds a step; 'load avg' is the machine's 1-minute load when measured)"
    )
    print(
        f"batched / per-shape: {speedup:.1f}x (target >= {TARGET_RATIO:g}x: "
        f"{'met' if speedup >= TARGET_RATIO else 'NOT met'}); batched "
        f"{b['shapes_per_s']:.1f} shapes/s (target >= {TARGET_SHAPES_PER_S:g}: "
        f"{'met' if b['shapes_per_s'] >= TARGET_SHAPES_PER_S else 'NOT met'}); "
        f"collate {1000 * b['collate_s']:.0f} ms of {1000 * b['step_s']:.0f} ms a step"
    )


if __name__ == "__main__":
    main()
