"""``build-dataset`` end to end: the committed fixtures (ground-truth relations, file
validity, splits, stats), the real PartNet sample, bad shapes, resume after Ctrl-C and
kill -9, shard + merge, Dask, worker counts.

One build of the 30 committed fixtures (2 workers) and one of a 6-shape subset
(1 worker) are shared by the tests; the other runs use the subset.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cli.main import cli
from partgraph.dataset import BuildConfig, DaskUnavailableError, build_dataset, merge_dataset
from partgraph.dataset.config import RECORDS_DIR
from partgraph.dataset.fingerprint import BuildRefusedError
from partgraph.dataset.splits import hashed_split
from partgraph.fixtures import BAD_KINDS, write_bad_shape
from partgraph.hierarchy import EDGE_TYPES
from partgraph.io.atomic import TEMP_PREFIX
from partgraph.io.partnet import read_partnet_shape
from partgraph.io.semantics import bundled_semantics
from partgraph.io.structurenet import SPLITS, read_shape, read_split_list, split_list_path

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "fixtures" / "partnet"
SHARED = REPO.parent / "shared" / "partnet"
SAMPLE = SHARED / "samples" / "3763"
OFFICIAL_SPLITS = SHARED / "stats" / "train_val_test_split"
CATEGORIES = ("Chair", "StorageFurniture", "Table")
SUBSET = ("910000", "910003", "920001", "920002", "930000", "930002")


def fixture_ids(category: str | None = None) -> list[str]:
    prefix = {"Chair": "91", "Table": "92", "StorageFurniture": "93"}.get(category, "")
    return sorted(p.name for p in (FIXTURES / "data_v0").iterdir() if p.name.startswith(prefix))


def config(root, out, **options) -> BuildConfig:
    return BuildConfig(partnet_root=root, out=out, quiet=True, **options)


def dataset_files(out: Path) -> dict[str, bytes]:
    """Every file of a dataset except build records and stats.json (they hold timings)."""
    files = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if path.is_file() and not rel.startswith(RECORDS_DIR) and rel != "stats.json":
            files[rel] = path.read_bytes()
    return files


def stats_without_timing(out: Path) -> dict:
    stats = json.loads((out / "stats.json").read_text())
    stats.pop("timing")
    return stats


def assert_same_dataset(a: Path, b: Path) -> None:
    files_a, files_b = dataset_files(a), dataset_files(b)
    assert sorted(files_a) == sorted(files_b)
    differing = [k for k in files_a if files_a[k] != files_b[k]]
    assert differing == []
    assert stats_without_timing(a) == stats_without_timing(b)


def link_shapes(root: Path, ids, source: Path = FIXTURES / "data_v0") -> Path:
    (root / "data_v0").mkdir(parents=True, exist_ok=True)
    for anno_id in ids:
        (root / "data_v0" / anno_id).symlink_to(source / anno_id)
    return root


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The 30 committed fixtures built with 2 workers."""
    out = tmp_path_factory.mktemp("full") / "out"
    summary = build_dataset(config(FIXTURES, out, workers=2))
    return out, summary


@pytest.fixture(scope="module")
def subset(tmp_path_factory):
    """Six fixtures (two a category) and their uninterrupted 1-worker build."""
    base = tmp_path_factory.mktemp("subset")
    root = link_shapes(base / "root", SUBSET)
    out = base / "reference"
    build_dataset(config(root, out, workers=1))
    return root, out


# ---------------------------------------------------------------------------
# The committed fixtures


def test_every_fixture_is_written_in_the_format(full):
    out, summary = full
    assert summary.failed == 0 and not summary.interrupted
    for category in CATEGORIES:
        for anno_id in fixture_ids(category):
            shape = read_shape(out, category, anno_id, with_points=True)
            source = read_partnet_shape(FIXTURES / "data_v0" / anno_id)
            parts, raw = shape.parts(), source.parts()
            assert [p.label for p in parts] == [p.label for p in raw]
            # node ids are the preorder rows of the npz; partnet_id maps back to PartNet
            assert [p.partnet_id for p in parts] == [p.partnet_id for p in raw]
            for part, raw_part in zip(parts, raw, strict=True):
                assert part.points.shape == (1000, 3) and part.points.dtype == np.float32
                assert part.box is not None and np.all(part.box.size > 0)
                # samples lie on the part, so inside its box (float32 rounding aside)
                local = (part.points - part.box.center) @ part.box.rotation
                assert np.all(np.abs(local) <= part.box.size / 2 + 1e-4)
                verts = raw_part.subtree_mesh().vertices
                local = (verts - part.box.center) @ part.box.rotation
                assert np.all(np.abs(local) <= part.box.size / 2 + 1e-6)
            raw_json = json.loads(
                (out / f"{category.lower()}_hier" / f"{anno_id}.json").read_text()
            )
            assert "children" in raw_json and "edges" in raw_json and "box" in raw_json
            assert len(raw_json["box"]) == 12


def _ground_truth_pairs(anno_id: str, shape):
    """(detected, expected) sets of (parent id, i, j, type), scoring only clear cases."""
    truth = json.loads((FIXTURES / "data_v0" / anno_id / "ground_truth.json").read_text())
    by_partnet = {p.partnet_id: p for p in shape.parts()}
    expected, excluded, detected = set(), set(), set()
    for entry in truth["parents"]:
        parent = by_partnet[entry["id"]]
        index = {c.partnet_id: k for k, c in enumerate(parent.children)}
        for rel in entry["relations"]:
            a, b = sorted((index[rel["a"]], index[rel["b"]]))
            key = (parent.id, a, b, rel["type"])
            if rel["type"] == "ADJ":
                if abs(rel["dist"] - rel["threshold"]) <= 0.2 * rel["threshold"]:
                    excluded.add(key)  # too close to the threshold to score
                elif rel["adjacent"]:
                    expected.add(key)
            elif parent.children[a].label == parent.children[b].label:
                expected.add(key)  # symmetry is tested between same-label siblings
            else:
                excluded.add(key)
        for edge in parent.edges:
            a, b = sorted((edge.part_a, edge.part_b))
            detected.add((parent.id, a, b, edge.type))
    return detected - excluded, expected


def test_ground_truth_relations_are_recovered(full):
    out, _ = full
    found, missed, extra = Counter(), Counter(), Counter()
    for category in CATEGORIES:
        for anno_id in fixture_ids(category):
            detected, expected = _ground_truth_pairs(anno_id, read_shape(out, category, anno_id))
            for key in expected:
                (found if key in detected else missed)[key[3]] += 1
            for key in detected - expected:
                extra[key[3]] += 1
    for kind in EDGE_TYPES:
        total = found[kind] + missed[kind]
        if total:
            assert found[kind] / total >= 0.98, (kind, found, missed)
    assert found["ADJ"] > 100 and found["REF_SYM"] > 20 and found["TRANS_SYM"] > 10
    # a detected adjacency the ground truth calls far apart is wrong
    assert extra["ADJ"] <= 0.02 * found["ADJ"], extra


def test_split_lists_are_consistent(full):
    out, _ = full
    stats = json.loads((out / "stats.json").read_text())
    for category in CATEGORIES:
        written = set(fixture_ids(category))
        lists = {s: read_split_list(split_list_path(out, category, s, False)) for s in SPLITS}
        clean = {s: read_split_list(split_list_path(out, category, s, True)) for s in SPLITS}
        assert sorted(sum(lists.values(), [])) == sorted(written)  # each shape exactly once
        for split in SPLITS:
            assert all(hashed_split(a) == split for a in lists[split])
            assert set(clean[split]) <= set(lists[split])
        flagged = {
            json.loads(line)["anno_id"]
            for line in (out / "report.jsonl").open()
            if json.loads(line)["status"] == "flagged"
        }
        assert set(sum(clean.values(), [])) == written - flagged
        cat = stats["categories"][category]
        assert cat["splits"]["source"] == "hashed 7:1:2"
        assert sum(cat["splits"][s] for s in SPLITS) == len(written)
        assert sum(cat["splits"][f"{s}_clean"] for s in SPLITS) == cat["clean"]
        semantics = (out / f"{category.lower()}_hier" / "semantics.txt").read_text()
        assert semantics == bundled_semantics(category).to_text()


def test_max_children_flags_shapes_and_keeps_them_out_of_the_clean_lists(full, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(full[0], out)
    # max_children is part of the fingerprint: a merge under another value is refused ...
    with pytest.raises(BuildRefusedError, match=r"max_children: 10 \(folder\) -> 3"):
        merge_dataset(config(FIXTURES, out, max_children=3))
    # ... and --overwrite rebuilds the folder under it.
    stats = build_dataset(config(FIXTURES, out, max_children=3, overwrite=True, workers=2)).stats
    report = [json.loads(line) for line in (out / "report.jsonl").open()]
    flagged = {r["anno_id"] for r in report if r["status"] == "flagged"}
    assert flagged and stats["total"]["flagged"] == len(flagged)
    assert stats["total"]["written"] == 30 and stats["total"]["clean"] == 30 - len(flagged)
    for category in CATEGORIES:
        clean = sum((read_split_list(split_list_path(out, category, s, True)) for s in SPLITS), [])
        every = sum((read_split_list(split_list_path(out, category, s, False)) for s in SPLITS), [])
        assert len(every) == len(fixture_ids(category))  # flagged shapes are still listed
        assert not flagged & set(clean)
    for line in report:
        if line["status"] == "flagged":
            shape = read_shape(out, _category(line["anno_id"]), line["anno_id"])
            assert shape.max_children() > 3
            assert any("more than 3" in r for r in line["reasons"])


def _category(anno_id: str) -> str:
    return {"91": "Chair", "92": "Table", "93": "StorageFurniture"}[anno_id[:2]]


def test_stats_match_the_files(full):
    out, summary = full
    stats = json.loads((out / "stats.json").read_text())
    assert stats == summary.stats
    assert stats["total"]["found"] == stats["total"]["written"] == 30
    assert stats["total"]["failed"] == stats["total"]["pending"] == 0
    for category in CATEGORIES:
        shapes = [read_shape(out, category, a) for a in fixture_ids(category)]
        cat = stats["categories"][category]
        assert cat["found"] == cat["written"] == len(shapes)
        assert cat["all"]["avg_parts"] == pytest.approx(
            np.mean([len(s.parts()) for s in shapes]), abs=1e-4
        )
        assert cat["all"]["avg_depth"] == pytest.approx(
            np.mean([s.depth() for s in shapes]), abs=1e-4
        )
        assert cat["all"]["avg_edges"] == pytest.approx(
            np.mean([s.num_edges() for s in shapes]), abs=1e-4
        )
        types = Counter(e.type for s in shapes for p in s.parts() for e in p.edges)
        assert cat["all"]["edges_per_type"] == {t: types.get(t, 0) for t in EDGE_TYPES}
        labels = Counter(p.full_label for s in shapes for p in s.parts())
        assert cat["label_histogram"] == dict(labels)
    timing = stats["timing"]
    assert timing["shapes_timed"] == 30
    assert set(timing["stage_s_total"]) == {"read", "box", "sample", "relations", "write"}
    assert all(v > 0 for v in timing["stage_s_total"].values())


def test_output_is_identical_for_one_and_two_workers(full, subset):
    out, _ = full
    _, reference = subset
    for rel, data in dataset_files(reference).items():
        if rel.endswith((".json", ".npz")) and Path(rel).stem in SUBSET:
            assert (out / rel).read_bytes() == data, rel


def test_resume_skips_written_shapes_and_overwrite_rebuilds(subset, tmp_path):
    root, reference = subset
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    again = build_dataset(config(root, out))
    assert (again.skipped, again.to_process) == (6, 0)
    victim = out / "chair_hier" / "910000.json"
    victim.write_text("{}")  # a resumed run trusts what is written ...
    build_dataset(config(root, out, workers=1))
    assert victim.read_text() == "{}"
    rebuilt = build_dataset(config(root, out, workers=1, overwrite=True))  # ... --overwrite not
    assert rebuilt.written == 6
    assert_same_dataset(out, reference)


# ---------------------------------------------------------------------------
# Other inputs


@pytest.mark.skipif(
    not (SAMPLE.is_dir() and OFFICIAL_SPLITS.is_dir()),
    reason="real PartNet sample or official splits not present",
)
def test_real_sample_with_official_split(tmp_path):
    root = link_shapes(tmp_path / "root", ["3763"], SAMPLE.parent)
    out = tmp_path / "out"
    args = [
        "build-dataset",
        str(root),
        "--category",
        "BOTTLE",
        "--out",
        str(out),
        "--splits",
        str(OFFICIAL_SPLITS),
        "--quiet",
    ]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "1 written" in result.output
    shape = read_shape(out, "Bottle", "3763", with_points=True)
    assert [p.label for p in shape.leaves()] == ["body", "neck", "lid"]
    assert shape.root.points.shape == (1000, 3)
    assert read_split_list(split_list_path(out, "Bottle", "train", False)) == ["3763"]
    stats = json.loads((out / "stats.json").read_text())["categories"]["Bottle"]
    assert stats["splits"]["not_in_official_split"] == 0
    assert stats["splits"]["source"].startswith("official")
    # Bottle ships no vocabulary: it is derived from the data
    assert "bottle/normal_bottle/neck" in (out / "bottle_hier" / "semantics.txt").read_text()


def test_bad_shapes_are_reported_and_the_rest_written(tmp_path):
    root = link_shapes(tmp_path / "root", SUBSET[:2])
    folders = {kind: write_bad_shape(root, kind) for kind in BAD_KINDS}
    out = tmp_path / "out"
    summary = build_dataset(config(root, out, workers=1, category="table"))
    assert summary.failed == len(BAD_KINDS)  # every bad shape is a Table
    assert summary.stats["categories"]["Table"]["written"] == 0
    summary = build_dataset(config(root, out, workers=1, category="Chair"))
    assert summary.skipped == 0 and summary.written == 2
    # stats.json covers every category built into this folder, not only the last one
    assert sorted(summary.stats["categories"]) == ["Chair", "Table"]
    assert summary.stats["total"]["written"] == 2
    assert summary.stats["total"]["failed"] == len(BAD_KINDS)
    report = {line["anno_id"]: line for line in map(json.loads, (out / "report.jsonl").open())}
    for kind, folder in folders.items():
        line = report[folder.name]
        assert line["status"] == "failed" and line["category"] == "Table"
        assert line["reasons"][0].startswith("read: ")
        bad = json.loads((folder / "bad_input.json").read_text())
        if kind in ("missing_obj", "empty_mesh", "nan_coords", "unreadable_obj"):
            assert f"node {bad['node_id']} (" in line["reasons"][0], line
        assert not (out / "table_hier" / f"{folder.name}.json").exists()
    failed = summary.stats["categories"]["Table"]["failed_by_reason"]
    assert sum(failed.values()) == len(BAD_KINDS) and "MissingObjError" in failed
    table_ids = read_split_list(split_list_path(out, "Table", "train", False))
    assert not any(a.startswith("99") for a in table_ids)


def test_a_shape_of_unknown_category_is_reported(tmp_path):
    root = link_shapes(tmp_path / "root", SUBSET[4:5])
    broken = root / "data_v0" / "777"
    broken.mkdir()
    (broken / "result_after_merging.json").write_text("[{not json")  # and no meta.json
    summary = build_dataset(config(root, tmp_path / "out", workers=1))
    assert summary.written == 1
    assert summary.stats["total"]["unknown_category"] == 1
    lines = [json.loads(line) for line in (tmp_path / "out" / "report.jsonl").open()]
    line = next(x for x in lines if x["anno_id"] == "777")
    assert line["status"] == "failed" and line["category"] is None
    assert line["reasons"][0].startswith("scan: category unknown")


def test_cli_errors_are_clear(tmp_path):
    runner = CliRunner()
    result = runner.invoke(
        cli, ["build-dataset", str(FIXTURES), "--category", "Lamp", "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2 and "no shape of category 'Lamp'" in result.output
    result = runner.invoke(
        cli, ["build-dataset", str(FIXTURES), "--out", str(tmp_path / "o"), "--shard", "3/3"]
    )
    assert result.exit_code == 2 and "0 <= K < N" in result.output


# ---------------------------------------------------------------------------
# Interruption, shards, Dask


def _start(root: Path, out: Path, workers: int) -> subprocess.Popen:
    code = "from cli.main import cli; cli()"
    args = [
        sys.executable,
        "-c",
        code,
        "build-dataset",
        str(root),
        "--out",
        str(out),
        "--workers",
        str(workers),
    ]
    return subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        preexec_fn=_default_sigint,
    )


def _default_sigint() -> None:
    # A job started in the background of a non-interactive shell (as CI may run us)
    # inherits SIGINT ignored, and Python then keeps it ignored: give the child the
    # terminal's default, as a user pressing Ctrl-C has.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for_written(out: Path, count: int, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + 60
    while len(list(out.glob("*_hier/*[0-9].json"))) < count:
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, "no shape was written in time"
        time.sleep(0.02)


def _assert_no_partial_files(out: Path) -> None:
    for path in out.glob("*_hier/*[0-9].json"):
        json.loads(path.read_text())
    for path in out.glob("*_geo/*.npz"):
        with np.load(path) as data:
            assert data["parts"].shape[1:] == (1000, 3)


def test_ctrl_c_and_kill_then_resume_gives_the_same_bytes(subset, tmp_path):
    root, reference = subset
    out = tmp_path / "out"
    run = _start(root, out, workers=2)
    _wait_for_written(out, 1, run)
    run.send_signal(signal.SIGINT)
    started = time.monotonic()
    _, err = run.communicate(timeout=30)
    assert run.returncode == 130 and time.monotonic() - started < 10
    assert "interrupted:" in err and "run the same command again to resume" in err
    assert not (out / "stats.json").exists()
    _assert_no_partial_files(out)

    run = _start(root, out, workers=1)
    _wait_for_written(out, len(list(out.glob("*_hier/*[0-9].json"))) + 1, run)
    os.kill(run.pid, signal.SIGKILL)
    run.communicate(timeout=30)
    _assert_no_partial_files(out)

    summary = build_dataset(config(root, out, workers=1))
    assert summary.skipped >= 2 and summary.skipped + summary.written == 6
    assert not list(out.rglob(f"{TEMP_PREFIX}*"))
    assert_same_dataset(out, reference)


def test_shards_then_merge_equal_a_single_run(subset, tmp_path):
    root, reference = subset
    out = tmp_path / "out"
    done = 0
    for k in range(3):
        summary = build_dataset(config(root, out, workers=1, shard=(k, 3)))
        assert summary.stats is None
        done += summary.written
    assert done == 6 and not (out / "stats.json").exists()
    merge_dataset(config(root, out))
    assert_same_dataset(out, reference)
    merge_dataset(config(root, out))  # idempotent
    assert_same_dataset(out, reference)


def test_dask_cluster_run_equals_a_local_run(subset, tmp_path):
    distributed = pytest.importorskip("distributed")
    root, reference = subset
    out = tmp_path / "out"
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None
    ) as cluster:
        summary = build_dataset(config(root, out, dask_scheduler=cluster.scheduler_address))
    assert summary.written == 6
    assert_same_dataset(out, reference)


def test_missing_dask_gives_a_clear_error(subset, tmp_path, monkeypatch):
    root, _ = subset
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails as if absent
    with pytest.raises(DaskUnavailableError, match="pip install"):
        build_dataset(config(root, tmp_path / "out", dask_scheduler="tcp://127.0.0.1:1"))
