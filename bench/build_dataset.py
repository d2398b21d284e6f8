"""Benchmark ``build-dataset`` on procedural fixture shapes (not a test).

Generates N fixture shapes (default 200 chairs) into a temporary folder, builds the
dataset with 1 and with 2 workers (or ``--workers``), and prints shapes per second,
the speed-up against the 1-worker run measured in the same process, the time per
stage (read, box, sample, relations, write), and whether the outputs are
byte-identical between the worker counts.

    .venv/bin/python bench/build_dataset.py [--count 200] [--categories Chair] [--workers 1,2]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from partgraph.dataset import STAGES, BuildConfig, build_dataset
from partgraph.dataset.build import RECORDS_DIR
from partgraph.fixtures.generate import generate

TARGET_SHAPES_PER_S = 4.0


def dataset_bytes(out: Path) -> dict[str, bytes]:
    """Every output file except build records; stats.json without its timing section."""
    files = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if not path.is_file() or rel.startswith(RECORDS_DIR):
            continue
        if rel == "stats.json":
            stats = json.loads(path.read_text())
            stats.pop("timing")
            files[rel] = json.dumps(stats, sort_keys=True).encode()
        else:
            files[rel] = path.read_bytes()
    return files


def run(root: Path, out: Path, workers: int) -> dict:
    start = time.perf_counter()
    summary = build_dataset(BuildConfig(partnet_root=root, out=out, workers=workers, quiet=True))
    wall = time.perf_counter() - start
    stage = {s: sum(r["timing"].get(s, 0.0) for r in summary.records) for s in STAGES}
    return {
        "workers": workers,
        "wall": wall,
        "shapes": len(summary.records),
        "failed": summary.failed,
        "stage": stage,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--categories", default="Chair", help="comma-separated fixture categories")
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]

    with tempfile.TemporaryDirectory(prefix="pg-bench-") as tmp:
        root = Path(tmp) / "partnet"
        start = time.perf_counter()
        generate(root, args.count, seed=args.seed, categories=args.categories.split(","))
        print(
            f"generated {args.count} fixture shapes ({args.categories}, seed {args.seed})"
            f" in {time.perf_counter() - start:.1f} s; {os.cpu_count()} cores"
        )
        results = [run(root, Path(tmp) / f"out-{w}", w) for w in counts]
        outputs = [dataset_bytes(Path(tmp) / f"out-{w}") for w in counts]

    base = results[0]
    print()
    print(
        f"| workers | wall s | shapes/s | vs {base['workers']} worker | vs target"
        f" {TARGET_SHAPES_PER_S:g}/s | failed |"
    )
    print("|---|---|---|---|---|---|")
    for r in results:
        rate = r["shapes"] / r["wall"]
        print(
            f"| {r['workers']} | {r['wall']:.2f} | {rate:.2f} |"
            f" {base['wall'] / r['wall']:.2f}x | {rate / TARGET_SHAPES_PER_S:.2f}x |"
            f" {r['failed']} |"
        )
    print()
    header = " | ".join(f"ms/shape ({r['workers']}w)" for r in results)
    print(f"| stage | {header} | share ({base['workers']}w) |")
    print("|---|" + "---|" * (len(results) + 1))
    busy = sum(base["stage"].values())
    for stage in STAGES:
        cells = " | ".join(f"{1000 * r['stage'][stage] / max(r['shapes'], 1):.1f}" for r in results)
        print(f"| {stage} | {cells} | {100 * base['stage'][stage] / busy:.1f}% |")
    cells = " | ".join(
        f"{1000 * sum(r['stage'].values()) / max(r['shapes'], 1):.1f}" for r in results
    )
    print(f"| total | {cells} | 100% |")
    print()
    same = all(o == outputs[0] for o in outputs[1:])
    differing = sorted(
        k for o in outputs[1:] for k in set(o) | set(outputs[0]) if o.get(k) != outputs[0].get(k)
    )
    print(
        f"output identical across worker counts {counts}: {'yes' if same else 'NO'}"
        + ("" if same else f" ({len(differing)} files differ, e.g. {differing[:3]})")
    )


if __name__ == "__main__":
    main()
