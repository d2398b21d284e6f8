"""A dataset folder is never a mix of settings, never built by two runs at once, and a
shape that hangs does not hang the build: the fingerprint, the run lock and the
per-shape time limit of ``build-dataset``."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from fixture_files import build_fixtures

from cli.main import cli
from partgraph.dataset import BuildConfig, build_dataset, merge_dataset
from partgraph.dataset import fingerprint as fingerprint_module
from partgraph.dataset.fingerprint import BuildRefusedError, fingerprint_path
from partgraph.dataset.lock import BuildLock

REPO = Path(__file__).resolve().parents[1]
SHAPES = ("910000", "910001", "920000", "930001")


def _config(root: Path, out: Path, **options) -> BuildConfig:
    return BuildConfig(partnet_root=root, out=out, quiet=True, **{"workers": 1, **options})


def _files(out: Path) -> dict[str, bytes]:
    return {
        p.relative_to(out).as_posix(): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and "locks" not in p.parts
    }


def _dataset(out: Path) -> dict[str, bytes]:
    """The dataset files proper: no build bookkeeping, no stats.json (it holds timings)."""
    return {k: v for k, v in _files(out).items() if not k.startswith(".") and k != "stats.json"}


# Four fixture shapes and their build with the default settings; `folder`: a copy per test.
built, folder = build_fixtures(SHAPES, lambda root, out: build_dataset(_config(root, out)))


def _cli(*args: str):
    return CliRunner().invoke(cli, ["build-dataset", *args], catch_exceptions=False)


def test_a_rerun_with_other_points_is_refused_and_touches_nothing(folder):
    root, out = folder
    before = _files(out)
    result = _cli(str(root), "--out", str(out), "--points", "200", "--workers", "1", "-q")
    assert result.exit_code != 0
    assert "points: 1000 (folder) -> 200 (this run)" in result.output
    assert "--overwrite" in result.output and "new --out" in result.output
    assert _files(out) == before


@pytest.mark.parametrize(
    ("option", "named"),
    [
        ({"seed": 3}, "seed: 0 (folder) -> 3"),
        ({"adj_ratio": 0.1}, "adj_ratio: 0.05 (folder) -> 0.1"),
        ({"sym_ratio": 0.02}, "sym_ratio: 0.05 (folder) -> 0.02"),
        ({"max_children": 4}, "max_children: 10 (folder) -> 4"),
        ({"splits": "bundled"}, "splits: hashed (folder) -> bundled"),
    ],
)
def test_every_setting_that_changes_bytes_is_checked(folder, option, named):
    root, out = folder
    with pytest.raises(BuildRefusedError) as info:
        build_dataset(_config(root, out, **option))
    assert named in str(info.value)


def test_a_newer_build_format_is_refused(folder, monkeypatch):
    root, out = folder
    monkeypatch.setattr(fingerprint_module, "BUILD_FORMAT", fingerprint_module.BUILD_FORMAT + 1)
    with pytest.raises(BuildRefusedError, match="build_format"):
        build_dataset(_config(root, out))


def test_a_folder_without_fingerprint_is_refused(folder):
    root, out = folder
    fingerprint_path(out).unlink()
    with pytest.raises(BuildRefusedError, match="older partgraph"):
        build_dataset(_config(root, out))


def test_overwrite_rebuilds_every_shape_under_the_new_settings(folder):
    root, out = folder
    summary = build_dataset(_config(root, out, points=200, overwrite=True))
    assert summary.written == len(SHAPES) and summary.skipped == 0
    for npz in out.glob("*_geo/*.npz"):
        with np.load(npz) as data:
            assert data["parts"].shape[1] == 200
    settings = json.loads(fingerprint_path(out).read_text())["settings"]
    assert settings["points"] == 200
    assert build_dataset(_config(root, out, points=200)).skipped == len(SHAPES)  # resumes


def test_merge_refuses_shards_built_with_different_settings(built, tmp_path):
    root, _ = built
    out = tmp_path / "out"
    build_dataset(_config(root, out, shard=(0, 2)))
    with pytest.raises(BuildRefusedError, match="points: 1000 \\(folder\\) -> 500"):
        build_dataset(_config(root, out, shard=(1, 2), points=500))
    build_dataset(_config(root, out, shard=(1, 2), points=500, overwrite=True))
    with pytest.raises(BuildRefusedError) as info:
        merge_dataset(_config(root, out, points=500))
    assert "shard-0-of-2" in str(info.value) and "shard-1-of-2" not in str(info.value)
    with pytest.raises(BuildRefusedError, match="shard-1-of-2"):
        merge_dataset(_config(root, out))


def test_shards_run_side_by_side_but_not_beside_a_whole_build(built, tmp_path):
    root, _ = built
    out = tmp_path / "out"
    with BuildLock(out, (0, 2)), BuildLock(out, (1, 2)):
        with pytest.raises(BuildRefusedError, match="another build-dataset run"):
            build_dataset(_config(root, out))
    with BuildLock(out):
        with pytest.raises(BuildRefusedError, match=f"pid {os.getpid()}"):
            build_dataset(_config(root, out, shard=(0, 2)))


def test_a_second_run_on_the_same_out_is_refused(built, tmp_path):
    root, _ = built
    out = tmp_path / "out"
    with BuildLock(out):
        result = _cli(str(root), "--out", str(out), "-q")
    assert result.exit_code != 0 and "another build-dataset run is using" in result.output
    assert not list(out.glob("*_hier"))


def _start(root: Path, out: Path, *options: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "partgraph", "build-dataset", str(root), "--out", str(out)]
    return subprocess.Popen(
        [*args, "--workers", "1", *options],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )


def test_kill_9_then_a_rerun_with_other_settings_is_refused_and_the_same_resumes(built, tmp_path):
    root, reference = built
    out = tmp_path / "out"
    run = _start(root, out)
    deadline = time.monotonic() + 60
    while not list(out.glob("*_hier/*[0-9].json")):
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, "no shape was written in time"
        time.sleep(0.02)
    os.kill(run.pid, signal.SIGKILL)
    run.communicate(timeout=30)
    # The dead run's lock is free; its fingerprint is not.
    with pytest.raises(BuildRefusedError, match="points: 1000 \\(folder\\) -> 200"):
        build_dataset(_config(root, out, points=200))
    summary = build_dataset(_config(root, out))
    assert summary.skipped >= 1 and summary.skipped + summary.written == len(SHAPES)
    assert _dataset(out) == _dataset(reference)


def test_a_shape_past_its_time_limit_is_recorded_and_retried(built, tmp_path):
    root, _ = built
    out = tmp_path / "out"
    summary = build_dataset(_config(root, out, shape_timeout=0.01))
    assert summary.failed == len(SHAPES) and not summary.interrupted
    report = [json.loads(line) for line in (out / "report.jsonl").open()]
    assert len(report) == len(SHAPES)
    assert all("timeout after 0.01 s" in r["reasons"][0] for r in report)
    assert not list(out.glob("*_hier/*[0-9].json"))
    summary = build_dataset(_config(root, out, workers=2))  # a rerun retries them
    assert summary.written == len(SHAPES) and summary.failed == 0


def test_overwrite_with_new_settings_must_cover_every_category_in_the_folder(folder):
    root, out = folder
    with pytest.raises(BuildRefusedError, match="would leave StorageFurniture, Table"):
        build_dataset(_config(root, out, category="Chair", points=200, overwrite=True))
    summary = build_dataset(_config(root, out, category="Chair", overwrite=True))  # same settings
    assert summary.written == 2
