"""Benchmark shape abstraction of point clouds and images (not a test).

On random synthetic hierarchies (``partgraph_model.testing.synthetic``; no npz, so the
inputs are leaf-box surface samples) it trains a box auto-encoder for a few epochs,
then the point encoder (default PointNet++ sizes, ``--points`` points an input), and
prints:

* the time to abstract one 10k-point cloud (read from memory, normalise, encode, decode,
  segment every point; median of ``--repeats`` after one warm-up; target < 0.5 s on a CPU);
* the point encoder's training throughput, shapes per second of training steps (data
  augmentation, forward, backward, Adam), timed between the first and the last step;
* the ``eval-abstraction`` table on the test split (full vs partial vs retrieval vs the
  auto-encoder's upper bound). With seconds of training these numbers only show that the
  protocol runs; they are not the quality of a trained model.

With ``--input image`` the encoder is the ResNet-18 on renders (``--image-size``,
``--views``), and the lines are instead: the renderer's speed (one view of a box shape
and of a 20k-triangle mesh, median of ``--repeats``), the renders' time, the image
encoder's training throughput (shapes/s), the time to abstract one image file (read,
resize, encode, decode; median of ``--repeats``) and the ``eval-abstraction`` table.

    .venv/bin/python bench/abstraction.py [--train 16] [--epochs 2] [--points 10000]
    .venv/bin/python bench/abstraction.py --input image [--image-size 128] [--views 24]

About 1.5 minutes on 2 CPU cores (points).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=int, default=16, help="training shapes")
    parser.add_argument("--test", type=int, default=4, help="test (and val) shapes")
    parser.add_argument(
        "--vae-epochs", type=int, default=40, help="enough for decodes of several parts"
    )
    parser.add_argument("--epochs", type=int, default=2, help="point-encoder epochs")
    parser.add_argument("--points", type=int, default=10_000)
    parser.add_argument("--feature", type=int, default=256, help="box AE feature/latent size")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--input", choices=("points", "image"), default="points")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--views", type=int, default=24)
    args = parser.parse_args()

    import numpy as np
    import torch

    from partgraph_model.applications.abstract import abstract_cloud
    from partgraph_model.applications.abstraction_clouds import box_cloud
    from partgraph_model.applications.evaluate_abstraction import (
        AbstractionEvalSettings,
        evaluate_abstraction_run,
        format_table,
    )
    from partgraph_model.network.model import ModelConfig
    from partgraph_model.runs.train import TrainConfig, train
    from partgraph_model.runs.train_abstraction import (
        AbstractionConfig,
        load_abstraction,
        train_abstraction,
    )
    from partgraph_model.testing.synthetic import random_shape, write_random_dataset

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="abs_bench_") as tmp:
        tmp = Path(tmp)
        splits = {"train": args.train, "val": args.test, "test": args.test}
        write_random_dataset(tmp / "ds", splits=splits, seed=7)
        size = args.feature
        model = ModelConfig(feature=size, hidden=size, latent=size, variational=False)
        vae = TrainConfig(
            dataset=str(tmp / "ds"), category="Chair", out=str(tmp / "vae"),
            epochs=args.vae_epochs, batch_size=8, model=model, device=args.device,
        )  # fmt: skip
        began = time.perf_counter()
        train(vae, progress=False, log=lambda _: None)
        print(f"box auto-encoder: {args.vae_epochs} epochs in {time.perf_counter() - began:.1f} s")

        if args.input == "image":
            renderer_speed(args.image_size, args.repeats)
        steps: list[tuple[float, int]] = []
        cfg = AbstractionConfig(
            run=str(tmp / "vae"), out=str(tmp / "abs"), points=args.points, epochs=args.epochs,
            batch_size=8, device=args.device, input=args.input, image_size=args.image_size,
            views=args.views,
        )  # fmt: skip
        train_abstraction(cfg, on_step=lambda n, _: steps.append((time.perf_counter(), n)),
                          log=print)  # fmt: skip
        if len(steps) > 1:
            shapes = sum(n for _, n in steps[1:])
            rate = shapes / (steps[-1][0] - steps[0][0])
            what = (
                f"{args.image_size}x{args.image_size} images" if args.input == "image"
                else f"{args.points} points"
            )  # fmt: skip
            print(f"{args.input} encoder training: {rate:.2f} shapes/s ({what}, batch 8)")
        if args.input == "image":
            abstract_image_speed(tmp, args)
            settings = AbstractionEvalSettings(device=args.device)
            result, _ = evaluate_abstraction_run(tmp / "abs", settings, out=tmp / "metrics.json")
            print(format_table(result))
            return

        abstraction = load_abstraction(tmp / "abs", args.device)
        cloud = box_cloud(random_shape(12345), 10_000, seed=0).points * 1.7 + 0.3
        abstract_cloud(abstraction, cloud)  # warm-up
        times = []
        for _ in range(args.repeats):
            began = time.perf_counter()
            result = abstract_cloud(abstraction, cloud)
            times.append(time.perf_counter() - began)
        median = statistics.median(times)
        print(
            f"abstract one 10k-point cloud: {median:.3f} s median of {args.repeats}"
            f" (min {min(times):.3f}; target < 0.5 s): {len(result.shape.parts())} parts,"
            f" {len(np.unique(result.leaf))} leaves used"
        )
        settings = AbstractionEvalSettings(device=args.device)
        result, _ = evaluate_abstraction_run(tmp / "abs", settings, out=tmp / "metrics.json")
        print(format_table(result))


def renderer_speed(size: int, repeats: int) -> None:
    """Seconds a view: a 10-box shape's leaf boxes and a 20k-triangle mesh."""
    import numpy as np
    import trimesh

    from partgraph.geometry.render import random_cameras, render
    from partgraph_model.applications.abstraction_images import shape_triangles
    from partgraph_model.testing.synthetic import random_shape

    boxes, _ = shape_triangles(random_shape(3))
    sphere = trimesh.creation.icosphere(subdivisions=5)
    mesh = np.asarray(sphere.vertices)[np.asarray(sphere.faces)]
    for name, triangles in (("leaf boxes", boxes), ("icosphere mesh", mesh)):
        cameras = random_cameras(np.zeros(3), 1.0, count=repeats + 1, seed=0)
        times = []
        for camera in cameras:
            began = time.perf_counter()
            render(triangles, camera, size)
            times.append(time.perf_counter() - began)
        median = statistics.median(times[1:])
        print(f"render one {size}x{size} view of {len(triangles)} triangles ({name}):"
              f" {median * 1000:.1f} ms median of {repeats}")  # fmt: skip


def abstract_image_speed(tmp: Path, args) -> None:
    """Seconds to abstract one PNG (read, resize, encode, decode), files not written."""
    from PIL import Image

    from partgraph_model.applications.abstract import abstract_image
    from partgraph_model.applications.abstraction_images import (
        RenderSettings,
        read_image,
        render_views,
        shape_triangles,
    )
    from partgraph_model.runs.train_abstraction import load_abstraction
    from partgraph_model.testing.synthetic import random_shape

    model = load_abstraction(tmp / "abs", args.device)
    triangles, _ = shape_triangles(random_shape(12345))
    view = render_views(triangles, RenderSettings(size=256, views=1), "photo")[0]
    Image.fromarray(view).save(tmp / "photo.png")
    times = []
    for _ in range(args.repeats + 1):
        began = time.perf_counter()
        result = abstract_image(model, read_image(tmp / "photo.png", args.image_size), "photo")
        times.append(time.perf_counter() - began)
    median = statistics.median(times[1:])
    print(f"abstract one 256x256 PNG: {median:.3f} s median of {args.repeats}"
          f" (min {min(times[1:]):.3f}): {len(result.shape.parts())} parts")  # fmt: skip


if __name__ == "__main__":
    main()
