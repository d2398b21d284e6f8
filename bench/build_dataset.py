"""Benchmark ``build-dataset`` on procedural fixture shapes (not a test).

Generates N shapes of a fixture preset into a temporary folder (or ``--root``, kept
between runs), builds the dataset with 1 and with 2 workers (or ``--workers``), and
prints shapes per second, the speed-up against the 1-worker run measured in the
same process, wall and CPU time per stage (read, box, sample, relations, write),
the largest peak memory of a worker, and whether the outputs are byte-identical
between the worker counts.

    .venv/bin/python bench/build_dataset.py [--preset standard|partnet-like|heavy]
        [--count N] [--categories Chair] [--workers 1,2] [--root DIR]
        [--baseline REV [--rounds K]]

Targets (2 workers, this project's 2-core reference machine): standard fixtures 10
shapes/s, partnet-like 4, heavy 2; peak memory per worker under 1.5 GB on heavy.

Those rates were set against the rates of the code at the time (issue 11: 7.07
shapes/s on the standard fixtures, about 2 on PartNet-like shapes), measured on
another day's machine; this machine's speed moves by 15% within minutes. So
``--baseline REV`` also builds the same shapes with revision REV (a temporary git
worktree of this repository) in the same run, both through ``partgraph
build-dataset`` in a fresh process (start-up included), alternating for ``--rounds``
rounds and keeping each side's best wall time, and prints the speed-up beside the
ratio the target asks for (:data:`TARGET_SPEEDUPS`, against :data:`TARGET_BASELINE`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from partgraph.dataset import STAGES, BuildConfig, build_dataset
from partgraph.dataset.config import RECORDS_DIR
from partgraph.fixtures.generate import generate

TARGETS = {"standard": 10.0, "partnet-like": 4.0, "heavy": 2.0}
"""Shapes per second on 2 workers."""
DEFAULT_COUNTS = {"standard": 200, "partnet-like": 60, "heavy": 16}
TARGET_BASELINE = "f2227ba"
"""The revision issue 11 was filed on: its "now" rates (7.07 and about 2 shapes/s)."""
TARGET_SPEEDUPS = {"standard": (10.0, 7.07), "partnet-like": (4.0, 2.0)}
"""Each target rate and the rate issue 11 measured then (no heavy set existed)."""
REPO = Path(__file__).resolve().parents[1]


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
    records = summary.records
    return {
        "workers": workers,
        "wall": wall,
        "shapes": len(records),
        "failed": summary.failed,
        "stage": {s: sum(r["timing"].get(s, 0.0) for r in records) for s in STAGES},
        "cpu": {s: sum(r.get("cpu", {}).get(s, 0.0) for r in records) for s in STAGES},
        "peak_mb": max((r.get("peak_rss_mb", 0.0) for r in records), default=0.0),
    }


def make_shapes(root: Path, preset: str, count: int, seed: int, categories: str | None) -> None:
    cats = categories.split(",") if categories else None
    if preset == "standard":
        generate(root, count, seed=seed, categories=cats or ["Chair"])
    else:
        from partgraph.fixtures.presets import generate_preset

        generate_preset(root, count, seed=seed, preset=preset, categories=cats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(TARGETS), default="standard")
    parser.add_argument("--count", type=int, default=None, help="default: per preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--categories", default=None, help="comma-separated (standard default: Chair)"
    )
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    parser.add_argument("--root", type=Path, default=None, help="keep the shapes here")
    parser.add_argument(
        "--baseline", default=None, help=f"also time this git revision (e.g. {TARGET_BASELINE})"
    )
    parser.add_argument("--rounds", type=int, default=1, help="alternating baseline rounds")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    count = args.count or DEFAULT_COUNTS[args.preset]
    target = TARGETS[args.preset]

    with tempfile.TemporaryDirectory(prefix="pg-bench-") as tmp:
        root = args.root or Path(tmp) / "partnet"
        start = time.perf_counter()
        if not (root / "data_v0").is_dir():
            make_shapes(root, args.preset, count, args.seed, args.categories)
        print(
            f"{args.preset} fixtures: {count} shapes (seed {args.seed}) ready in"
            f" {time.perf_counter() - start:.1f} s; {os.cpu_count()} cores"
        )
        results = [run(root, Path(tmp) / f"out-{w}", w) for w in counts]
        outputs = [dataset_bytes(Path(tmp) / f"out-{w}") for w in counts]
        if args.baseline:
            walls = baseline_walls(args.baseline, root, Path(tmp), counts[-1], args.rounds)

    base = results[0]
    print()
    print(
        f"| workers | wall s | shapes/s | vs {base['workers']} worker | vs target"
        f" {target:g}/s | failed | peak MB a worker |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in results:
        rate = r["shapes"] / r["wall"]
        print(
            f"| {r['workers']} | {r['wall']:.2f} | {rate:.2f} |"
            f" {base['wall'] / r['wall']:.2f}x | {rate / target:.2f}x |"
            f" {r['failed']} | {r['peak_mb']:.0f} |"
        )
    print()
    header = " | ".join(f"wall / CPU ms a shape ({r['workers']}w)" for r in results)
    print(f"| stage | {header} | CPU share ({base['workers']}w) |")
    print("|---|" + "---|" * (len(results) + 1))
    busy = sum(base["cpu"].values()) or 1.0
    for stage in [*STAGES, "total"]:
        cells = []
        for r in results:
            n = max(r["shapes"], 1)
            wall = sum(r["stage"].values()) if stage == "total" else r["stage"][stage]
            cpu = sum(r["cpu"].values()) if stage == "total" else r["cpu"][stage]
            cells.append(f"{1000 * wall / n:.1f} / {1000 * cpu / n:.1f}")
        share = 1.0 if stage == "total" else base["cpu"][stage] / busy
        print(f"| {stage} | {' | '.join(cells)} | {100 * share:.1f}% |")
    print()
    same = all(o == outputs[0] for o in outputs[1:])
    differing = sorted(
        k for o in outputs[1:] for k in set(o) | set(outputs[0]) if o.get(k) != outputs[0].get(k)
    )
    print(
        f"output identical across worker counts {counts}: {'yes' if same else 'NO'}"
        + ("" if same else f" ({len(differing)} files differ, e.g. {differing[:3]})")
    )
    if args.baseline:
        print()
        print_baseline(args, count, counts[-1], walls)


def cli_build_wall(checkout: Path, root: Path, out: Path, workers: int) -> float:
    """Wall seconds of ``partgraph build-dataset`` run from ``checkout``'s code in a
    fresh process; raises, with the end of the build's stderr, when it fails."""
    shutil.rmtree(out, ignore_errors=True)
    command = [sys.executable, "-c", "from cli.main import cli; cli()", "build-dataset"]
    command += [str(root), "--out", str(out), "--workers", str(workers)]
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    start = time.perf_counter()
    done = subprocess.run(command, cwd=checkout, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(
            f"build-dataset from {checkout} exited {done.returncode}:\n{done.stderr[-2000:]}"
        )
    return wall


def baseline_walls(
    revision: str, root: Path, tmp: Path, workers: int, rounds: int
) -> dict[str, float]:
    """Best wall seconds of ``revision`` (a temporary git worktree) and of this checkout
    building ``root``, alternating for ``rounds`` rounds (module docstring)."""
    checkout = tmp / "baseline"
    git = ["git", "-C", str(REPO), "worktree"]
    subprocess.run(
        [*git, "add", "--detach", str(checkout), revision], check=True, capture_output=True
    )
    best = {"baseline": float("inf"), "this checkout": float("inf")}
    try:
        for _ in range(rounds):
            for side, code in (("baseline", checkout), ("this checkout", REPO)):
                best[side] = min(best[side], cli_build_wall(code, root, tmp / "out-cli", workers))
    finally:
        subprocess.run([*git, "remove", "--force", str(checkout)], capture_output=True)
    return best


def print_baseline(args: argparse.Namespace, count: int, workers: int, walls: dict) -> None:
    print(
        f"same run, {workers} workers, best of {args.rounds} alternating rounds,"
        " `partgraph build-dataset` in a fresh process:"
    )
    print("| code | wall s | shapes/s |")
    print("|---|---|---|")
    for side, wall in walls.items():
        label = f"{side} ({args.baseline})" if side == "baseline" else side
        print(f"| {label} | {wall:.2f} | {count / wall:.2f} |")
    speedup = walls["baseline"] / walls["this checkout"]
    wanted = ""
    if args.preset in TARGET_SPEEDUPS:
        rate, then = TARGET_SPEEDUPS[args.preset]
        wanted = (
            f"; the target asks {rate / then:.2f}x over {TARGET_BASELINE} ({rate:g} / {then:g})"
        )
    print(f"speed-up over {args.baseline}: {speedup:.2f}x{wanted}")


if __name__ == "__main__":
    main()
