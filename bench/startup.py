"""Benchmark how fast ``partgraph`` starts (not a test).

Runs each command in a fresh interpreter ``--runs`` times (default 5) and prints
the median CPU time (user + system of the child, from ``resource.getrusage``)
against ``python -c "import click"`` measured in the same run. CPU time rather than
wall time, so other jobs on a shared machine disturb it less.

Target: ``partgraph --help`` within 3x of ``import click``.

    .venv/bin/python bench/startup.py [--runs 5]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHAPE = "fixtures/partnet/data_v0/910000"
TARGET_RATIO = 3.0
PARTGRAPH = [sys.executable, "-m", "cli.main"]

CASES: list[tuple[str, list[str]]] = [
    ('python -c "import click"', [sys.executable, "-c", "import click"]),
    ("partgraph --help", [*PARTGRAPH, "--help"]),
    ("partgraph --version", [*PARTGRAPH, "--version"]),
    ("partgraph build-dataset --help", [*PARTGRAPH, "build-dataset", "--help"]),
    (f"partgraph detect-relations {SHAPE}", [*PARTGRAPH, "detect-relations", SHAPE]),
]


def child_cpu_seconds(argv: list[str]) -> float:
    """User + system CPU seconds of one run of ``argv`` (output discarded)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(argv, cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def median_cpu(argv: list[str], runs: int) -> float:
    """Median CPU seconds over ``runs`` runs, after one untimed warm-up run (page cache)."""
    child_cpu_seconds(argv)
    return statistics.median(child_cpu_seconds(argv) for _ in range(runs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="Runs per command (median).")
    args = parser.parse_args()
    times = {name: median_cpu(argv, args.runs) for name, argv in CASES}
    base = times[CASES[0][0]]
    width = max(len(name) for name, _ in CASES)
    print(f"CPU time (user + sys), median of {args.runs} runs; python {sys.version.split()[0]}")
    print(f"{'command':<{width}}  {'cpu s':>7}  {'x click':>7}")
    for name, _ in CASES:
        print(f"{name:<{width}}  {times[name]:7.3f}  {times[name] / base:7.1f}")
    ratio = times["partgraph --help"] / base
    verdict = "met" if ratio <= TARGET_RATIO else "NOT met"
    print(f"\ntarget: partgraph --help within {TARGET_RATIO:g}x of import click: {verdict}")


if __name__ == "__main__":
    main()
