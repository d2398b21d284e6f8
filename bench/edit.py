"""Benchmark structure-preserving editing (``partgraph edit``; not a test).

Generates ``--chairs`` procedural fixture chairs, builds a StructureNet dataset from
them (``partgraph.dataset.build_dataset``) and trains the box VAE on its train split
(or takes a trained run with ``--run RUN --dataset DATASET``). On the held-out shapes
(val and test splits) it applies a fixed set of edits to each shape whose
reconstruction has the part:

* lengthen the legs: the first ``leg`` scaled 1.25x along y;
* widen the seat: ``chair_seat`` scaled 1.2x along x;
* raise the back: ``chair_back`` moved up by 0.08;
* rotate an arm: the first part under ``chair_arm`` turned 10 degrees about z;

and prints, with the default settings of :class:`EditSettings`:

* the wall time of one edit (reconstruction, optimisation, final decode) of the
  held-out shape nearest 30 parts (median of ``--repeats``; target < 5 s on a CPU);
* the fraction of edits whose box reaches its target (box chamfer below
  ``REACHED_TOLERANCE``; target >= 90%);
* the fraction of edits whose symmetric partners follow (each partner ends within
  ``FOLLOW_FRACTION`` of its start distance from the target mapped by the symmetry;
  over edits of parts that have partners; target >= 90%);
* the structure-consistency residuals (symmetry + adjacency terms of L_sc, over the
  reconstruction's relations) of the naive edit (change the one box, touch nothing
  else) against the optimised edit, as the ratio of their means over all edits, and
  of their excess over the reconstruction's own residuals (target >= 5x);
* how often the edited hierarchy kept the reconstruction's tree and labels (what the
  optimisation requires by default) and its relation edges (reported, not required);
* ``covered``: how often some training shape has a box of the edited label within
  ``REACHED_TOLERANCE`` of the target. The code moves on the data's manifold, so an
  edit the data never shows (a rotated arm, a seat wider than any) cannot be reached
  whatever the optimisation does.

    .venv/bin/python bench/edit.py [--chairs 48] [--epochs 150] [--feature 256] [--kl 0.05]
        [--shapes 8] [--work DIR]

About 12 minutes on a shared 2-core machine: 1-2 to build, 8 to train, 2-4 to edit
(``--work DIR`` keeps the trained run for the next time; ``--splits train`` edits shapes
the model was trained on). A larger data set with a weaker KL term,
``--chairs 120 --feature 128 --kl 0.005 --epochs 250``, takes about 17 minutes (3 to
build, 13 to train); it closed 29% of the gap against the default model's 33% (seat
11% against 2%, back 68% against 75%). Neither reaches the fixed edits' targets: they
are mostly outside what the fixture chairs show (the ``covered`` column).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

EDITS = {
    "lengthen legs": dict(selector="leg[0]", scale=(1.0, 1.25, 1.0)),
    "widen seat": dict(selector="chair_seat", scale=(1.2, 1.0, 1.0)),
    "raise back": dict(selector="chair_back", translate=(0.0, 0.08, 0.0)),
    "rotate arm": dict(selector="chair_arm/...[0]", rotate=(2, 10.0)),
}


def build_run(args, tmp: Path) -> tuple[Path, Path]:
    """A trained run and its dataset root."""
    from partgraph.dataset import BuildConfig, build_dataset
    from partgraph.fixtures.generate import generate
    from partgraph_model.network.model import ModelConfig
    from partgraph_model.runs.train import TrainConfig, train

    began = time.perf_counter()
    generate(tmp / "partnet", args.chairs, seed=0, categories=["Chair"])
    root = tmp / "dataset"
    build_dataset(BuildConfig(partnet_root=tmp / "partnet", out=root, workers=2, quiet=True))
    print(f"dataset: {args.chairs} fixture chairs in {time.perf_counter() - began:.0f} s")
    size = args.feature
    cfg = TrainConfig(
        dataset=str(root), category="Chair", out=str(tmp / "run"), epochs=args.epochs,
        batch_size=16, lr=args.train_lr, lr_decay_every=max(1, args.epochs // 2), device="cpu",
        model=ModelConfig(feature=size, hidden=size, latent=size), clean_subset=False,
        weights={"kl": args.kl},
    )  # fmt: skip
    began = time.perf_counter()
    train(cfg, progress=False, log=lambda _: None)
    print(f"box VAE: {args.epochs} epochs in {time.perf_counter() - began:.0f} s")
    return tmp / "run", root


def split_shapes(root: Path, model, splits: tuple[str, ...]):
    from partgraph_model.data import load_shapes

    shapes = []
    for split in splits:
        shapes += load_shapes(root, "Chair", split, model.semantics, clean=False)
    return shapes


def label_boxes(shapes) -> dict[str, np.ndarray]:
    """The boxes (M, 10) of every part label over ``shapes``."""
    boxes: dict[str, list] = {}
    for shape in shapes:
        for part in shape.parts():
            boxes.setdefault(part.full_label, []).append(part.box.to_quat10())
    return {label: np.stack(b) for label, b in boxes.items()}


def covered(model, result, train_boxes: dict[str, np.ndarray]) -> list[bool]:
    """Per edit of ``result``: whether some training shape has a box of the edited
    label within ``REACHED_TOLERANCE`` of the target (the data shows such a part)."""
    from partgraph_model.applications.edit.report import REACHED_TOLERANCE, box_chamfer

    out = []
    for t in result.targets:
        boxes = train_boxes.get(t.label, np.zeros((0, 10)))
        goal = np.tile(t.target.to_quat10(), (len(boxes), 1))
        out.append(bool(len(boxes)) and box_chamfer(boxes, goal, model).min() < REACHED_TOLERANCE)
    return out


def mean(values) -> float:
    values = list(values)
    return statistics.fmean(values) if values else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chairs", type=int, default=48, help="fixture chairs generated")
    parser.add_argument("--epochs", type=int, default=150)
    parser.add_argument("--feature", type=int, default=256, help="VAE feature/latent size")
    parser.add_argument("--train-lr", type=float, default=2e-3)
    parser.add_argument("--kl", type=float, default=0.05, help="the VAE's KL weight")
    parser.add_argument("--run", default=None, help="a trained run instead of training one")
    parser.add_argument("--dataset", default=None, help="the --run's dataset root")
    parser.add_argument(
        "--work", default=None, help="build and train in this folder (kept; reused next time)"
    )
    parser.add_argument("--shapes", type=int, default=8, help="shapes edited")
    parser.add_argument(
        "--splits", default="val,test", help="splits edited (train: shapes the model saw)"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--threads", type=int, default=1, help="1 suits a shared CPU (small tensor operations)"
    )
    args = parser.parse_args()

    import torch

    from partgraph_model.applications.edit.report import FOLLOW_FRACTION, REACHED_TOLERANCE
    from partgraph_model.applications.sample import reconstruct_shapes
    from partgraph_model.edit import EditError, PartEdit, edit_report, edit_shape
    from partgraph_model.runs.checkpoint import load_run_model

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="edit_bench_") as tmp:
        work = Path(args.work or tmp)
        if args.run:
            run, root = Path(args.run), Path(args.dataset)
        elif (work / "run" / "last.pt").is_file():
            run, root = work / "run", work / "dataset"
        else:
            run, root = build_run(args, work)
        model = load_run_model(run)
        splits = tuple(args.splits.split(","))
        shapes = split_shapes(root, model, splits)[: args.shapes]
        recons = reconstruct_shapes(model, shapes)
        train_boxes = label_boxes(split_shapes(root, model, ("train",)))
        rows: dict[str, list[dict]] = {name: [] for name in EDITS}
        times = []
        for shape in shapes:
            for name, spec in EDITS.items():
                try:
                    began = time.perf_counter()
                    result = edit_shape(model, shape, [PartEdit(**spec)])
                    times.append(time.perf_counter() - began)
                except EditError:
                    continue  # the reconstruction has no such part
                rows[name].append(
                    {**edit_report(model, result), "covered": covered(model, result, train_boxes)}
                )

        sizes = [len(r.parts()) for r in recons]
        pick = min(range(len(shapes)), key=lambda i: abs(sizes[i] - 30))
        spec = next(s for s in EDITS.values() if s["selector"] == "chair_back")
        timing = []
        for _ in range(args.repeats):
            began = time.perf_counter()
            edit_shape(model, shapes[pick], [PartEdit(**spec)])
            timing.append(time.perf_counter() - began)

    print(
        f"\n{len(shapes)} shapes of {args.splits}; reconstructions of {min(sizes)}-{max(sizes)}"
        " parts; 'closed': mean of 1 - chamfer after / before, the share of the gap closed"
    )
    print(f"reached: box chamfer < {REACHED_TOLERANCE:g}; partners follow: end <="
          f" {FOLLOW_FRACTION:g} x start distance to the mapped target")  # fmt: skip
    header = (
        f"{'edit':<15}{'n':>4}{'reached':>9}{'closed':>8}{'partners':>10}{'followed':>10}"
        f"{'naive L_sc':>12}{'edited L_sc':>13}{'recon L_sc':>12}{'ratio':>8}{'excess x':>10}"
        f"{'tree kept':>11}{'edges kept':>12}{'covered':>9}"
    )
    print(header)
    print("-" * len(header))
    all_rows = [r for name in EDITS for r in rows[name]]
    for name, group in [*rows.items(), ("all", all_rows)]:
        print(table_row(name, group))
    median = statistics.median(timing) if timing else float("nan")
    print(
        f"\none edit of {shapes[pick].name} ({sizes[pick]}-part reconstruction), default"
        f" settings: median {median:.2f} s of {args.repeats}"
        f" (target < 5 s); mean over all edits {mean(times):.2f} s"
    )


def _sc(report: dict, which: str) -> float:
    c = report["consistency"][which]
    return c["sym"] + c["adj"]


def table_row(name: str, group: list[dict]) -> str:
    """One line of the table for the reports of one kind of edit."""
    reached = mean(e["reached"] for r in group for e in r["edits"])
    closed = mean(1 - e["chamfer_after"] / e["chamfer_before"] for r in group for e in r["edits"])
    partners = [e for r in group for e in r["edits"] if e["partners"]]
    followed = mean(all(p["followed"] for p in e["partners"]) for e in partners)
    naive, edited = mean(_sc(r, "naive_edit") for r in group), mean(_sc(r, "edited") for r in group)
    recon = mean(_sc(r, "reconstruction") for r in group)
    excess_naive = mean(max(_sc(r, "naive_edit") - _sc(r, "reconstruction"), 0) for r in group)
    excess_edit = mean(max(_sc(r, "edited") - _sc(r, "reconstruction"), 0) for r in group)
    ratio = naive / edited if edited > 0 else float("inf")
    excess = excess_naive / excess_edit if excess_edit > 0 else float("inf")
    tree, edges = (mean(r["structure"][k] for r in group) for k in ("kept", "edges_kept"))
    cover = mean(c for r in group for c in r["covered"])
    return (
        f"{name:<15}{len(group):>4}{reached:>9.0%}{closed:>8.0%}{len(partners):>10}{followed:>10.0%}"
        f"{naive:>12.2e}{edited:>13.2e}{recon:>12.2e}{ratio:>8.1f}{excess:>10.1f}"
        f"{tree:>11.0%}{edges:>12.0%}{cover:>9.0%}"
    )


if __name__ == "__main__":
    main()
