"""Benchmark of the geometry stage: boxes and part distances (not a test).

Boxes, on every node of the committed fixtures and the real PartNet sample
(a node's geometry is the union of its subtree's meshes): this project's
``fit_obb``, ``trimesh.bounds.oriented_bounds``, Open3D's
``create_from_points_minimal`` and the PCA box. Volume ratio to the best known
box (the least of those four and a 32-start local search over rotations) and CPU
time per node (best of ``--repeat`` runs, methods interleaved node by node).
Every volume has the same minimum thickness (``MIN_THICKNESS_RATIO`` of the
longest edge) so flat parts compare; a method that raises on a node is counted as
failed there and left out of its statistics.

Distances, on every pair of siblings: exact ``surface_distance`` against the
minimum distance between two 1000-point samples (scipy cKDTree), as StructureNet's
detector did. Errors are in units of the pair's mean bounding-sphere radius; a
flip is a pair on the other side of the adjacency threshold (0.05 mean radius).
Point-surface distances: ours and trimesh's closest_point against brute force.

BLAS is pinned to one thread so per-node times are not dominated by thread
start-up on small matrices (the dataset builder runs one node per worker).

    .venv/bin/python bench/obb.py [--fixtures fixtures/partnet] [--sample PATH] [--repeat 3]

The real PartNet sample is ``--sample PATH``, else the environment variable
``PARTGRAPH_SAMPLE``, else ``../shared/partnet/samples/3763`` relative to the
repository root. When that folder is absent the bench says so and runs on the
fixtures alone.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import itertools  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import ConvexHull, cKDTree  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from partgraph.geometry import obb  # noqa: E402
from partgraph.geometry.distance import (  # noqa: E402
    bounding_sphere,
    pairwise_surface_distances,
    point_surface_distance,
    point_triangle_distance,
)
from partgraph.geometry.mesh import clean_mesh  # noqa: E402
from partgraph.geometry.sampling import sample_surface  # noqa: E402
from partgraph.io.partnet import find_shape_folders, read_partnet_shape  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_ENV = "PARTGRAPH_SAMPLE"
DEFAULT_SAMPLE = ROOT.parent / "shared" / "partnet" / "samples" / "3763"


def sample_path(option: Path | None) -> Path:
    """The real PartNet sample folder: ``--sample``, else ``$PARTGRAPH_SAMPLE``, else the
    default beside the repository."""
    if option is not None:
        return option
    env = os.environ.get(SAMPLE_ENV)
    return Path(env) if env else DEFAULT_SAMPLE


def _floor_volume(size: np.ndarray) -> float:
    size = np.asarray(size, dtype=np.float64)
    floor = max(obb.MIN_THICKNESS_RATIO * float(size.max()), obb.MIN_THICKNESS)
    return float(np.prod(np.maximum(size, floor)))


def ours(v: np.ndarray) -> float:
    return _floor_volume(obb.fit_obb(v).size)


def pca(v: np.ndarray) -> float:
    return _floor_volume(obb.pca_obb(v).size)


def with_trimesh(v: np.ndarray) -> float:
    return _floor_volume(trimesh.bounds.oriented_bounds(v)[1])


def with_open3d(v: np.ndarray) -> float:
    box = o3d.geometry.OrientedBoundingBox.create_from_points_minimal(
        o3d.utility.Vector3dVector(np.array(v))
    )
    return _floor_volume(np.asarray(box.extent))


def multi_start(v: np.ndarray, starts: int = 32) -> float:
    """Reference: local search from ``starts`` random rotations (fixed seed),
    descending to ~2e-7 rad."""
    x = v - v.mean(axis=0)
    try:
        hull = x[ConvexHull(x).vertices]
    except Exception:  # flat or collinear: the reference adds nothing there
        return np.inf
    rotations = Rotation.random(starts, random_state=0).as_matrix()
    rot, vols = obb._pattern_search_many(hull, rotations, 0, stop=19)
    size = np.ptp(hull @ rot[int(np.argmin(vols))], axis=0)
    return _floor_volume(size)


METHODS = {"partgraph": ours, "trimesh": with_trimesh, "open3d": with_open3d, "pca": pca}


def _timed(f, v, repeat):
    best, value = np.inf, None
    for _ in range(repeat):
        t0 = time.process_time()
        value = f(v)
        best = min(best, time.process_time() - t0)
    return value, best


def load_shapes(fixtures: Path, sample: Path | None):
    folders = find_shape_folders(fixtures) if fixtures.exists() else []
    if sample is not None:
        if (sample / "result_after_merging.json").is_file():
            folders.append(sample)
        else:
            print(
                f"real PartNet sample {sample} not found: left out of every table"
                f" (give --sample PATH or set {SAMPLE_ENV})"
            )
    return [read_partnet_shape(f) for f in folders]


def bench_boxes(shapes, repeat: int) -> None:
    nodes = []
    for shape in shapes:
        for part in shape.parts():
            v = clean_mesh(part.subtree_mesh()).vertices
            if len(v):
                nodes.append(np.array(v))
    vol = {m: np.full(len(nodes), np.nan) for m in METHODS}
    sec = {m: np.full(len(nodes), np.nan) for m in METHODS}
    best = np.full(len(nodes), np.inf)
    for i, v in enumerate(nodes):
        for name, f in METHODS.items():
            # Open3D takes up to seconds on big hulls: one run there is enough.
            reps = 1 if name == "open3d" and len(v) > 2000 else repeat
            try:
                vol[name][i], sec[name][i] = _timed(f, v, reps)
            except Exception:
                continue
        best[i] = min(np.nanmin([vol[m][i] for m in METHODS]), multi_start(v))
    print(
        f"\nBoxes: {len(nodes)} nodes, {len(shapes)} shapes; volume / best known, CPU ms per node"
    )
    head = f"{'method':<10} {'failed':>6} {'median':>9} {'p95':>9} {'max':>9} {'<=0.1%':>7}"
    print(head + f" {'>trimesh':>8} {'t med':>8} {'t p95':>8} {'t vs trimesh':>12}")
    tm_med = np.nanmedian(sec["trimesh"])
    for name in METHODS:
        ok = ~np.isnan(vol[name])
        ratio = vol[name][ok] / best[ok]
        both = ok & ~np.isnan(vol["trimesh"])
        above = int(np.sum(vol[name][both] > vol["trimesh"][both] * (1 + 1e-9)))
        t = sec[name][ok] * 1e3
        print(
            f"{name:<10} {int((~ok).sum()):>6} {np.median(ratio):>9.6f}"
            f" {np.percentile(ratio, 95):>9.6f} {ratio.max():>9.6f}"
            f" {np.mean(ratio <= 1.001):>7.2%} {above:>8d}"
            f" {np.median(t):>8.3f} {np.percentile(t, 95):>8.3f}"
            f" {np.median(t) / (tm_med * 1e3):>11.2f}x"
        )


def bench_distances(shapes, repeat: int) -> None:
    rows = []
    for shape in shapes:
        for parent in shape.parts():
            if len(parent.children) < 2:
                continue
            meshes = [clean_mesh(c.subtree_mesh()) for c in parent.children]
            if any(m.is_empty for m in meshes):
                continue
            n_pairs = len(meshes) * (len(meshes) - 1) // 2
            exact, t_exact = _timed(pairwise_surface_distances, meshes, repeat)

            def sampled(meshes=meshes, seed=parent.id):
                pts = [sample_surface(m, 1000, seed=seed * 100 + k) for k, m in enumerate(meshes)]
                trees = [cKDTree(p) for p in pts]
                out = np.zeros((len(meshes), len(meshes)))
                for i, j in itertools.combinations(range(len(meshes)), 2):
                    out[i, j] = out[j, i] = trees[j].query(pts[i], k=1)[0].min()
                return out

            approx, t_approx = _timed(lambda _: sampled(), None, repeat)
            radii = [bounding_sphere(m.vertices)[1] for m in meshes]
            for i, j in itertools.combinations(range(len(meshes)), 2):
                r = 0.5 * (radii[i] + radii[j])
                rows.append((exact[i, j], approx[i, j], r, t_exact / n_pairs, t_approx / n_pairs))
    a = np.array(rows)
    err = (a[:, 1] - a[:, 0]) / a[:, 2]
    thr = 0.05 * a[:, 2]
    flips = int(np.sum((a[:, 0] < thr) != (a[:, 1] < thr)))
    print(f"\nDistances: {len(a)} sibling pairs; error in mean bounding-sphere radii")
    print(
        f"{'method':<22} {'err med':>9} {'err p95':>9} {'err max':>9} {'flips':>6} {'ms/pair':>8}"
    )
    t_exact = np.median(a[:, 3]) * 1e3
    print(f"{'exact (FCL)':<22} {0:>9.5f} {0:>9.5f} {0:>9.5f} {0:>6d} {t_exact:>8.3f}")
    print(
        f"{'1000-sample KD-tree':<22} {np.median(err):>9.5f} {np.percentile(err, 95):>9.5f}"
        f" {err.max():>9.5f} {flips:>6d} {np.median(a[:, 4]) * 1e3:>8.3f}"
    )
    print(f"(min sampled - exact error {err.min():.2e}; flips at threshold 0.05 mean radius)")


def _brute_point_distance(points: np.ndarray, mesh) -> np.ndarray:
    """Exact reference: float64 distance to every triangle, minimum per point."""
    tris = mesh.vertices[mesh.faces]
    out = np.full(len(points), np.inf)
    chunk = max(1, 2_000_000 // len(tris))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk]
        pp = np.repeat(p, len(tris), axis=0)
        tt = np.tile(tris, (len(p), 1, 1))
        out[s : s + chunk] = point_triangle_distance(pp, tt).reshape(len(p), -1).min(axis=1)
    return out


def bench_point_distances(shapes, repeat: int) -> None:
    """point_surface_distance (Open3D closest triangle, float64 re-measure) and
    trimesh.proximity.closest_point against brute force, 1000 jittered samples
    near every leaf."""
    rows = []
    for shape in shapes:
        for k, leaf in enumerate(shape.leaves()):
            mesh = clean_mesh(leaf.subtree_mesh())
            if mesh.is_empty:
                continue
            rng = np.random.default_rng(k)
            pts = sample_surface(mesh, 1000, seed=rng) + rng.normal(scale=0.02, size=(1000, 3))
            exact = _brute_point_distance(pts, mesh)
            ours_d, t_ours = _timed(lambda p, m=mesh: point_surface_distance(p, m), pts, repeat)
            tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
            ref, t_ref = _timed(lambda p, t=tm: trimesh.proximity.closest_point(t, p)[1], pts, 1)
            rows.append((np.abs(ours_d - exact).max(), np.abs(ref - exact).max(), t_ours, t_ref))
    a = np.array(rows)
    print(f"\nPoint-surface distance: {len(a)} leaves x 1000 points, error vs brute force")
    print(f"{'method':<28} {'max |err|':>11} {'ms/leaf med':>12}")
    for name, col in (("partgraph (Open3D + fp64)", 0), ("trimesh closest_point", 1)):
        print(f"{name:<28} {a[:, col].max():>11.2e} {np.median(a[:, col + 2]) * 1e3:>12.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--fixtures", type=Path, default=ROOT / "fixtures" / "partnet")
    parser.add_argument(
        "--sample",
        type=Path,
        default=None,
        metavar="PATH",
        help=f"real PartNet shape folder (default: ${SAMPLE_ENV}, else {DEFAULT_SAMPLE})",
    )
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    shapes = load_shapes(args.fixtures, sample_path(args.sample))
    bench_boxes(shapes, args.repeat)
    bench_distances(shapes, args.repeat)
    bench_point_distances(shapes, args.repeat)


if __name__ == "__main__":
    main()
