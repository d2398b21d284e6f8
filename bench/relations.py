"""Relation detection on the fixtures: partgraph against StructureNet's released detector.

Usage:  .venv/bin/python bench/relations.py [--fixtures fixtures/partnet/data_v0]
                                            [--repeat 3] [--limit N]

Both detectors run in this process on every fixture shape, interleaved shape by
shape and run by run so they see the same machine load; each shape's time is the
best of ``--repeat`` runs (wall and CPU seconds, on one BLAS thread as in a build
worker). Boxes are fitted once beforehand, as the dataset pipeline has them
(partgraph reuses them; a second partgraph column fits them itself).

The baseline re-implements the released approach (StructureNet's
``partnet_edges`` scripts, written anew here): one 1000-point sample per part;
part centre = sample mean, scale = largest sample distance from it; adjacency =
smallest sample-to-sample distance / mean scale < 0.05; symmetry = chamfer
distance (mean nearest-neighbour distance both ways, summed) / (scale_a + scale_b)
< 0.05 after mapping a's sample by the candidate: the centroid-bisector
reflection, the centroid translation, and the rotation built from PCA axes
(three axis pairs x four sign choices). Nearest neighbours use a KD-tree (the
release used a dense distance matrix, which is slower: the baseline's time is a
lower bound). Symmetry is tested between same-label siblings for both.

Accuracy is scored against each fixture's ``ground_truth.json`` with
:func:`partgraph.relations.evaluate.score_shape` (detections missing from the
ground truth count as correct only if they hold geometrically; adjacency pairs
within +-20% of the threshold are not scored).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

# One BLAS thread, as each build worker has (partgraph.dataset.pool, whose list of
# variables cannot be imported here: it loads numpy first): times are CPU seconds, and
# a second thread on these small matrices only adds to them (box fits took 1.6x their
# wall time in CPU with two).
for _variable in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from partgraph.geometry.mesh import clean_mesh  # noqa: E402
from partgraph.geometry.obb import fit_obb  # noqa: E402
from partgraph.geometry.rotation import axis_angle_to_matrix  # noqa: E402
from partgraph.geometry.sampling import sample_surface  # noqa: E402
from partgraph.hierarchy import EDGE_TYPES, Edge, Shape  # noqa: E402
from partgraph.io.partnet import read_partnet_shape  # noqa: E402
from partgraph.relations.detect import RelationConfig, annotate_relations  # noqa: E402
from partgraph.relations.evaluate import empty_counts, score_shape  # noqa: E402

# ---------------------------------------------------------------------------
# The released approach


def _scale(pc: np.ndarray) -> float:
    return float(np.sqrt(((pc - pc.mean(axis=0)) ** 2).sum(axis=1).max()))


def _chamfer(pc1: np.ndarray, tree1, pc2: np.ndarray, tree2, scale_sum: float) -> float:
    d12 = tree2.query(pc1)[0].mean()
    d21 = cKDTree(pc1).query(pc2)[0].mean()
    return float((d12 + d21) / scale_sum)


def _pca_axes(pc: np.ndarray) -> np.ndarray:
    """(3, 3) rows: principal axes of a sample, largest variance first."""
    values, vectors = np.linalg.eigh(np.cov((pc - pc.mean(axis=0)).T))
    axes = vectors[:, np.argsort(values)[::-1]].T
    # Deterministic signs (largest component positive), like sklearn's flip.
    return axes * np.sign(axes[np.arange(3), np.argmax(np.abs(axes), axis=1)])[:, None]


def _rot_params(c1, c2, v1a, v1b, v2a, v2b):
    """Released rotation: axis from the two bisector planes of matching axis ends."""
    normals, mids = [], []
    for p, q in ((v1a, v2a), (v1b, v2b)):
        n = p - q
        if np.linalg.norm(n) < 1e-6:
            return None
        normals.append(n / np.linalg.norm(n))
        mids.append((p + q) / 2)
    axis = np.cross(normals[0], normals[1])
    if np.linalg.norm(axis) < 1e-6:
        return None
    axis /= np.linalg.norm(axis)
    a = np.stack([normals[0], normals[1], axis])
    b = np.array([normals[0] @ mids[0], normals[1] @ mids[1], axis @ mids[0]])
    pivot = np.linalg.solve(a, b)
    t1 = c1 - pivot - axis * ((c1 - pivot) @ axis)
    t2 = c2 - pivot - axis * ((c2 - pivot) @ axis)
    cos = np.clip(t1 @ t2 / (np.linalg.norm(t1) * np.linalg.norm(t2)), -1, 1)
    return pivot, axis, float(np.arccos(cos))


def released_pair(pc1, tree1, pc2, tree2, scale1, scale2, test_symmetry):
    """(type, params, dist) relations of the released detector for one pair."""
    out = []
    min_d = tree2.query(pc1)[0].min() / ((scale1 + scale2) / 2)
    if min_d < 0.05:
        out.append(("ADJ", (), float(min_d)))
    if not test_symmetry:
        return out
    c1, c2 = pc1.mean(axis=0), pc2.mean(axis=0)
    s = scale1 + scale2
    delta = c2 - c1
    if np.linalg.norm(delta) > 1e-12:
        n = delta / np.linalg.norm(delta)
        mid = (c1 + c2) / 2
        mirrored = pc1 + 2 * ((mid - pc1) @ n)[:, None] * n
        err = _chamfer(mirrored, None, pc2, tree2, s)
        if err < 0.05:
            out.append(("REF_SYM", tuple(mid) + tuple(n), err))
    err = _chamfer(pc1 + delta, None, pc2, tree2, s)
    if err < 0.05:
        out.append(("TRANS_SYM", tuple(delta), err))
    ax1, ax2 = _pca_axes(pc1), _pca_axes(pc2)
    best = None
    for k in range(3):
        i, j = k, (k + 1) % 3
        for si, sj in ((1, 1), (-1, 1), (1, -1), (-1, -1)):
            ends2 = (c2 + si * ax2[i], c2 + sj * ax2[j])
            params = _rot_params(c1, c2, c1 + ax1[i], c1 + ax1[j], *ends2)
            if params is None:
                continue
            pivot, axis, angle = params
            rot = axis_angle_to_matrix(axis, angle)
            err = _chamfer((pc1 - pivot) @ rot.T + pivot, None, pc2, tree2, s)
            if best is None or err < best[0]:
                best = (err, tuple(pivot) + tuple(axis) + (angle,))
    if best is not None and best[0] < 0.05:
        out.append(("ROT_SYM", best[1], best[0]))
    return out


def released_annotate(shape: Shape, seed: int = 0) -> None:
    """Set ``part.edges`` on every parent with the released detector."""
    order = {t: k for k, t in enumerate(EDGE_TYPES)}
    for parent in shape.parts():
        parent.edges = []
        if len(parent.children) < 2:
            continue
        data = []
        for child in parent.children:
            mesh = clean_mesh(child.subtree_mesh())
            if mesh.is_empty:
                data.append(None)
                continue
            pc = np.asarray(sample_surface(mesh, count=1000, seed=seed))
            data.append((pc, cKDTree(pc), _scale(pc)))
        edges = []
        for i in range(len(data)):
            for j in range(i + 1, len(data)):
                if data[i] is None or data[j] is None:
                    continue
                same = parent.children[i].label == parent.children[j].label
                (pc1, t1, s1), (pc2, t2, s2) = data[i], data[j]
                for kind, params, dist in released_pair(pc1, t1, pc2, t2, s1, s2, same):
                    edges.append(Edge(i, j, kind, params, dist))
        parent.edges = sorted(edges, key=lambda e: (e.part_a, e.part_b, order[e.type]))


# ---------------------------------------------------------------------------
# Runs


def _timed(fn, repeat: int) -> tuple[float, float]:
    """Best wall-clock and best CPU (this process) seconds over ``repeat`` runs."""
    wall = cpu = np.inf
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return wall, cpu


def _with_boxes(folder: Path) -> Shape:
    shape = read_partnet_shape(folder)
    for part in shape.parts():
        mesh = part.subtree_mesh()
        if not mesh.is_empty:
            part.box = fit_obb(clean_mesh(mesh).vertices)
    return shape


def _near_miss_demo() -> list[str]:
    """Error / threshold of both detectors on a leg and a translated copy, and on a
    leg and a 20%-shorter partner (the issue's example)."""
    import trimesh

    from partgraph.hierarchy import PartMesh
    from partgraph.relations.features import prepare_part
    from partgraph.relations.symmetry import fit_symmetry

    def leg(height, x):
        m = trimesh.creation.box([0.05, height, 0.05])
        m.apply_translation([x, 0, 0])
        return PartMesh(m.vertices, m.faces)

    rows = []
    for name, other in (("copy", leg(0.5, 0.4)), ("20% shorter", leg(0.4, 0.4))):
        a, b = leg(0.5, 0.0), other
        pa, pb = (np.asarray(sample_surface(m, count=1000, seed=s)) for m, s in ((a, 0), (b, 1)))
        ta, tb = cKDTree(pa), cKDTree(pb)
        s1, s2 = _scale(pa), _scale(pb)
        base = {k: p for k, p, _ in released_pair(pa, ta, pb, tb, s1, s2, True)}
        # Released error / its 0.05 threshold, for translation.
        delta = pb.mean(axis=0) - pa.mean(axis=0)
        rel = _chamfer(pa + delta, None, pb, tb, s1 + s2) / 0.05
        ga, gb = prepare_part(a), prepare_part(b)
        thr = 0.05 * (ga.radius + gb.radius) / 2
        fit = fit_symmetry("TRANS_SYM", ga, gb, thr)
        ours = (fit.error / thr) if fit is not None else float("inf")
        rows.append(
            f"  {name:<12} released TRANS error/threshold {rel:5.2f}"
            f" ({'accepted' if 'TRANS_SYM' in base else 'rejected'}),"
            f" partgraph {ours:5.2f} ({'accepted' if ours < 1 else 'rejected'})"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fixtures", type=Path, default=ROOT / "fixtures/partnet/data_v0")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--limit", type=int, default=0)
    args = parser.parse_args()
    folders = sorted(p for p in args.fixtures.iterdir() if (p / "ground_truth.json").is_file())
    if args.limit:
        folders = folders[: args.limit]

    config = RelationConfig()
    all_pairs = RelationConfig(same_label_only=False)
    methods = ("partgraph", "partgraph (fits boxes)", "released (re-impl.)", "partgraph all-pairs")
    counts = {m: empty_counts() for m in methods}
    times = {m: [] for m in methods}
    n_parents = n_pairs = 0
    sizes: list[tuple[int, int]] = []  # (triangles, most siblings) per shape
    annotate_relations(_with_boxes(folders[0]), config)  # warm caches and imports
    for folder in folders:
        truth = json.loads((folder / "ground_truth.json").read_text())
        shape = _with_boxes(folder)
        bare = read_partnet_shape(folder)
        n_parents += sum(1 for p in shape.parts() if len(p.children) >= 2)
        n_pairs += sum(len(p.children) * (len(p.children) - 1) // 2 for p in shape.parts())
        sizes.append(
            (len(shape.root.subtree_mesh().faces), max(len(p.children) for p in shape.parts()))
        )
        runs = (
            ("partgraph", shape, lambda s=shape: annotate_relations(s, config), True),
            ("partgraph (fits boxes)", bare, lambda s=bare: _annotate_fresh(s, config), True),
            ("released (re-impl.)", shape, lambda s=shape: released_annotate(s), True),
            ("partgraph all-pairs", shape, lambda s=shape: annotate_relations(s, all_pairs), False),
        )
        # The methods' runs alternate, so that each method's best run saw the same
        # machine load as the others' (this machine's speed drifts within seconds).
        best = {name: (np.inf, np.inf) for name, *_ in runs}
        for round_ in range(args.repeat):
            for name, target, fn, same_label in runs:
                wall, cpu = _timed(fn, 1)
                best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
                if round_ == args.repeat - 1:  # score what this method found (runs share shapes)
                    scored = score_shape(target, truth, same_label_only=same_label)
                    for kind, c in scored.items():
                        counts[name][kind].add(c)
        for name in best:
            times[name].append(best[name])

    print(
        f"relation detection, {len(folders)} fixture shapes ({n_parents} parents,"
        f" {n_pairs} sibling pairs); best of {args.repeat} runs per shape;"
        f" ratio = median against the released detector's\n"
    )
    ref = statistics.median(t for t, _ in times["released (re-impl.)"])
    ref_cpu = statistics.median(c for _, c in times["released (re-impl.)"])
    header = f"{'method':<24}" + "".join(f"{t:>15}" for t in EDGE_TYPES)
    header += f"{'wall ms med':>13}{'mean':>7}{'p95':>7}{'ratio':>7}"
    header += f"{'cpu ms med':>12}{'mean':>7}{'ratio':>7}"
    print(header)
    print(f"{'':<24}" + "".join(f"{'recall/prec':>15}" for _ in EDGE_TYPES))
    for name in methods:
        row = f"{name:<24}"
        for kind in EDGE_TYPES:
            c = counts[name][kind]
            row += f"{c.recall:>8.3f}/{c.precision:.3f}"
        t = np.array([w for w, _ in times[name]]) * 1e3
        c = np.array([c for _, c in times[name]]) * 1e3
        row += f"{np.median(t):>13.1f}{t.mean():>7.1f}{np.percentile(t, 95):>7.1f}"
        row += f"{np.median(t) / (ref * 1e3):>6.2f}x"
        row += f"{np.median(c):>12.1f}{c.mean():>7.1f}{np.median(c) / (ref_cpu * 1e3):>6.2f}x"
        print(row)
    print(
        "\n(symmetry scored on same-label pairs, the pairs both detectors test;"
        " 'all-pairs' tests and scores every sibling pair)"
    )
    print(
        "\nconfusion per type (tp = listed & found, extra = found, not listed, holds"
        " geometrically; fp = found, does not hold; excl = ADJ within 20% of threshold)"
    )
    print(f"{'method':<24}{'type':<11}{'tp':>6}{'extra':>7}{'fp':>6}{'fn':>6}{'tn':>7}{'excl':>6}")
    for name in methods:
        for kind in EDGE_TYPES:
            c = counts[name][kind]
            print(
                f"{name:<24}{kind:<11}{c.tp:>6}{c.extra:>7}{c.fp:>6}{c.fn:>6}{c.tn:>7}"
                f"{c.excluded:>6}"
            )
    print_size_classes(sizes, times)
    print("\nnear miss (issue example: a leg vs a translated copy / a 20%-shorter leg):")
    print("\n".join(_near_miss_demo()))


SIZE_CLASSES = (
    ("triangles < 5k", lambda t, s: t < 5_000),
    ("triangles 5k-50k", lambda t, s: 5_000 <= t < 50_000),
    ("triangles >= 50k", lambda t, s: t >= 50_000),
    ("siblings < 10", lambda t, s: s < 10),
    ("siblings 10-29", lambda t, s: 10 <= s < 30),
    ("siblings >= 30", lambda t, s: s >= 30),
)


def print_size_classes(sizes: list[tuple[int, int]], times: dict) -> None:
    """CPU time per size class (by triangles, by the most siblings under a parent):
    the released detector's total over partgraph's, same shapes, same run."""
    print("\nper size class (CPU s summed over the class; ratio = released / partgraph):")
    print(f"{'class':<20}{'shapes':>7}{'partgraph s':>13}{'released s':>12}{'ratio':>8}")
    for name, member in SIZE_CLASSES:
        chosen = [i for i, (t, s) in enumerate(sizes) if member(t, s)]
        if not chosen:
            continue
        ours = sum(times["partgraph"][i][1] for i in chosen)
        theirs = sum(times["released (re-impl.)"][i][1] for i in chosen)
        print(f"{name:<20}{len(chosen):>7}{ours:>13.2f}{theirs:>12.2f}{theirs / ours:>7.1f}x")


def _annotate_fresh(shape: Shape, config: RelationConfig) -> None:
    """annotate_relations without boxes on the parts (it fits them itself)."""
    for part in shape.parts():
        part.box = None
    annotate_relations(shape, config)


if __name__ == "__main__":
    main()
