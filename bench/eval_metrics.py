"""Benchmark: generation metrics (quality, coverage, MMD-CD, COV, 1-NNA) on G x R shapes.

The target workload is 1000 generated x 1000 reference shapes of 2048 points: the metrics
need the G x R, G x G and R x R chamfer matrices, 2,001,000 pairs of clouds (diagonal
included),
each 2048 x 2048 nearest-neighbour distances both ways. This script times, on the same
random box shapes in the same run:

* ``auto``: :func:`partgraph_model.metrics.generation.generation_metrics` as ``partgraph
  eval`` runs it;
* ``gemm``: the same with the dense backend (blocks of pairs, each made in cache-sized
  tiles of one GEMM, :func:`partgraph_model.ops.nearest.block_minima`);
* ``kdtree``: the same with exact KD-tree search, each query spread over all cores;
* ``per-pair``: the straightforward loop, one ``torch.cdist`` and two minima a pair (the
  way most released evaluation scripts compute it);
* ``KD-tree, 1 thread``: the ``kdtree`` search without threads (one scipy ``cKDTree``
  a cloud, two nearest-neighbour queries a pair).

Each is run on a subset (``--subset`` shapes a side) whose pair count is exact, and
extrapolated linearly in pairs to the full size (the cost per pair does not depend on
the number of shapes). ``--full`` runs the ``auto`` path on the full size instead.
The machine load (1-minute load average) is printed before and after, as the machine
may be shared.

The GEMM rate is that of the GEMM the ``gemm`` path makes, alone: tiles of
``(rows, 5) x (5, columns)`` (5-vectors with the norms folded in) into one buffer; the
``gemm`` path's squared distances a second are reported against it (1.0 would be all of
the time in the GEMM).

    .venv/bin/python bench/eval_metrics.py [--subset 24] [--points 2048] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from partgraph.hierarchy import Box
from partgraph_model.metrics.chamfer import CPU_TILE_ELEMENTS, chamfer_pair
from partgraph_model.metrics.generation import (
    GenerationMatrices,
    generation_metrics,
    metrics_from_matrices,
    num_pairs,
)
from partgraph_model.metrics.sampling import sample_boxes
from partgraph_model.runs.device import resolve_device


def random_box_shapes(count: int, points: int, seed: int) -> np.ndarray:
    """(count, points, 3) float32 samples of random unions of 3..12 boxes in the unit ball."""
    rng = np.random.default_rng(seed)
    clouds = []
    for k in range(count):
        boxes = []
        for _ in range(int(rng.integers(3, 13))):
            q = rng.normal(size=4)
            box = Box.from_quat10(np.r_[rng.uniform(-0.4, 0.4, 3), rng.uniform(0.05, 0.5, 3), q])
            boxes.append(box)
        pts = sample_boxes(boxes, points, seed=k)
        pts /= np.linalg.norm(pts, axis=1).max()  # unit-sphere normalisation like the data
        clouds.append(pts)
    return np.stack(clouds).astype(np.float32)


def per_pair_matrices(gen: np.ndarray, ref: np.ndarray) -> GenerationMatrices:
    """The straightforward baseline: a Python loop over pairs, cdist per pair."""

    def matrix(a: np.ndarray, b: np.ndarray, symmetric: bool):
        sq, eu = np.zeros((len(a), len(b))), np.zeros((len(a), len(b)))
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)
        for i in range(len(a)):
            for j in range(i + 1 if symmetric else 0, len(b)):
                d = torch.cdist(ta[i], tb[j]) ** 2
                m1, m2 = d.min(1).values, d.min(0).values
                sq[i, j] = float(m1.mean() + m2.mean())
                eu[i, j] = float((m1.sqrt().mean() + m2.sqrt().mean()) / 2)
        if symmetric:
            sq, eu = sq + sq.T, eu + eu.T
        return sq, eu

    gr_sq, gr_eu = matrix(gen, ref, False)
    gg_sq, _ = matrix(gen, gen, True)
    rr_sq, _ = matrix(ref, ref, True)
    return GenerationMatrices(gr_sq, gr_eu, gg_sq, rr_sq)


def kdtree_matrices(gen: np.ndarray, ref: np.ndarray) -> GenerationMatrices:
    """Baseline: exact nearest neighbours with one scipy KD-tree a cloud, one thread."""
    trees_g = [cKDTree(x) for x in gen.astype(np.float64)]
    trees_r = [cKDTree(x) for x in ref.astype(np.float64)]

    def matrix(a, ta, b, tb, symmetric: bool):
        sq, eu = np.zeros((len(a), len(b))), np.zeros((len(a), len(b)))
        for i in range(len(a)):
            for j in range(i + 1 if symmetric else 0, len(b)):
                d1, _ = tb[j].query(a[i], workers=1)
                d2, _ = ta[i].query(b[j], workers=1)
                sq[i, j] = np.mean(d1**2) + np.mean(d2**2)
                eu[i, j] = (np.mean(d1) + np.mean(d2)) / 2
        if symmetric:
            sq, eu = sq + sq.T, eu + eu.T
        return sq, eu

    gr_sq, gr_eu = matrix(gen, trees_g, ref, trees_r, False)
    gg_sq, _ = matrix(gen, trees_g, gen, trees_g, True)
    rr_sq, _ = matrix(ref, trees_r, ref, trees_r, True)
    return GenerationMatrices(gr_sq, gr_eu, gg_sq, rr_sq)


def gemm_rate(points: int, seconds: float = 2.0) -> float:
    """Outputs a second of the GEMM alone, on tiles shaped as the gemm path makes them."""
    columns = 4 * points
    rows = max(1, CPU_TILE_ELEMENTS // columns)
    g = torch.Generator().manual_seed(0)
    lhs, rhs = torch.rand(rows, 5, generator=g), torch.rand(columns, 5, generator=g)
    out = torch.empty(rows, columns)
    torch.mm(lhs, rhs.T, out=out)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(16):
            torch.mm(lhs, rhs.T, out=out)
        count += 16
    return count * rows * columns / (time.perf_counter() - start)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--generated", type=int, default=1000)
    parser.add_argument("--reference", type=int, default=1000)
    parser.add_argument("--points", type=int, default=2048)
    parser.add_argument("--subset", type=int, default=24, help="shapes a side actually timed")
    parser.add_argument("--baseline-subset", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default=None)
    parser.add_argument("--full", action="store_true", help="run the batched path at full size")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    full_pairs = num_pairs(args.generated, args.reference)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores,"
          f" torch threads {args.threads}, device {device}")  # fmt: skip
    print(f"load average before: {os.getloadavg()}")
    print(f"protocol: {args.generated} generated x {args.reference} reference shapes,"
          f" {args.points} points each (leaf box surfaces, area-weighted), no normalisation"
          " beyond the unit sphere; squared CD (sum of means) for MMD/COV/1-NNA,"
          " non-squared CD ((sum of means) / 2) for quality/coverage")  # fmt: skip
    queries = 2 * args.points * full_pairs
    print(f"pairs at full size: {full_pairs:,} ({queries:.2e} nearest-neighbour queries,"
          f" {queries * args.points:.2e} point distances by brute force)")  # fmt: skip

    n = args.subset if not args.full else max(args.generated, args.reference)
    ng = args.generated if args.full else n
    nr = args.reference if args.full else n
    shapes = random_box_shapes(ng + nr, args.points, seed=0)
    gen, ref = shapes[:ng], shapes[ng:]
    # Warm-up (allocator, threads) on a tiny problem so the first timing is fair.
    generation_metrics(gen[:2, :256], ref[:2, :256], device)

    rows = []
    chosen, t_chosen = timed(lambda: generation_metrics(gen, ref, device))
    pairs = num_pairs(ng, nr)
    rows.append(("auto", ng, nr, pairs, t_chosen))
    if not args.full:
        _, t_gemm_main = timed(lambda: generation_metrics(gen, ref, device, backend="gemm"))
        _, t_tree_main = timed(lambda: generation_metrics(gen, ref, device, backend="kdtree"))
        rows.append(("gemm", ng, nr, pairs, t_gemm_main))
        rows.append(("kdtree (all threads)", ng, nr, pairs, t_tree_main))

    nb = min(args.baseline_subset, n)
    bg, br = gen[:nb], ref[:nb]
    small, t_small = timed(lambda: generation_metrics(bg, br, device))
    gemm, t_gemm = timed(lambda: generation_metrics(bg, br, device, backend="gemm"))
    loop, t_loop = timed(lambda: metrics_from_matrices(per_pair_matrices(bg, br)))
    tree, t_tree = timed(lambda: metrics_from_matrices(kdtree_matrices(bg, br)))
    bpairs = num_pairs(nb, nb)
    rows.append(("auto, baseline subset", nb, nb, bpairs, t_small))
    rows.append(("gemm (chunked, batched)", nb, nb, bpairs, t_gemm))
    rows.append(("per-pair cdist loop", nb, nb, bpairs, t_loop))
    rows.append(("KD-tree, 1 thread", nb, nb, bpairs, t_tree))

    ref_per_pair = t_small / bpairs
    print()
    header = (f"{'method':28s} {'G':>5s} {'R':>5s} {'pairs':>9s} {'time s':>9s} {'ms/pair':>8s}"
              f" {'vs auto':>10s} {'1000x1000 est.':>15s}")  # fmt: skip
    print(header)
    print("-" * len(header))
    for name, g, r, p, t in rows:
        per = t / p
        est = per * full_pairs
        print(f"{name:28s} {g:5d} {r:5d} {p:9,d} {t:9.2f} {per * 1e3:8.3f}"
              f" {per / ref_per_pair:9.2f}x {est / 60:11.1f} min")  # fmt: skip
    print()
    print("metric values (auto, subset):", {k: round(v, 6) for k, v in chosen.items()})
    for name, other in (("gemm", gemm), ("cdist loop", loop), ("KD-tree loop", tree)):
        diff = max(abs(small[k] - other[k]) for k in small)
        print(f"max |auto - {name}| over the five metrics (baseline subset): {diff:.2e}")
    # One pair in float64 by direct differences, the reference for accuracy.
    exact = chamfer_pair(gen[0], ref[0])
    print(f"pair (0, 0) in float64: squared {exact[0]:.6e}, non-squared {exact[1]:.6e}")
    if not args.full and device.type == "cpu":
        rate = gemm_rate(args.points)
        achieved = pairs * args.points**2 / t_gemm_main
        print(f"GEMM alone ((rows, 5) x (5, {4 * args.points}) tiles): {rate:.3e} outputs/s"
              f" ({rate * 10 / 1e9:.1f} GFLOP/s); gemm path: {achieved:.3e} squared"
              f" distances/s = {achieved / rate:.2f} of the GEMM rate")  # fmt: skip
    estimate = t_chosen / pairs * full_pairs / 60
    print(f"target: full size under 2 min; auto estimate {estimate:.1f} min on this machine")
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
