"""The dataset-wide files take each shape's summary from its build record only while
the hierarchy file still has the bytes the record describes."""

import json
from pathlib import Path

from fixture_files import build_fixtures

import partgraph.dataset.summary as summary_module
from partgraph.dataset import BuildConfig, build_dataset, merge_dataset
from partgraph.dataset.records import record_path
from partgraph.dataset.summary import file_digest, read_summary, summarize
from partgraph.io.structurenet import read_shape_json

SHAPES = ("910000", "910001", "910002")


def _config(root: Path, out: Path) -> BuildConfig:
    return BuildConfig(partnet_root=root, out=out, quiet=True, workers=1)


def _stats(out: Path) -> dict:
    stats = json.loads((out / "stats.json").read_text())
    stats.pop("timing")
    return stats


# `folder`: a copy of the module's build per test.
built, folder = build_fixtures(SHAPES, lambda root, out: build_dataset(_config(root, out)))


def _hierarchy(out: Path, anno_id: str) -> Path:
    return next(out.glob(f"*_hier/{anno_id}.json"))


def test_the_record_summary_is_the_summary_of_the_written_file(built):
    _, out = built
    for anno_id in SHAPES:
        path = _hierarchy(out, anno_id)
        record = json.loads(record_path(out, "Chair", anno_id).read_text())
        from_file = summarize(read_shape_json(path), file_digest(path.read_bytes()))
        assert record["summary"] == from_file.to_record()
        assert read_summary(path, record, anno_id, "Chair") == from_file


def test_matching_records_spare_the_hierarchy_files_a_parse(folder, monkeypatch):
    root, out = folder
    reference = _stats(out)

    def no_parse(*args, **kwargs):
        raise AssertionError("a hierarchy file was parsed")

    monkeypatch.setattr(summary_module, "shape_from_json", no_parse)
    merge_dataset(_config(root, out))
    assert _stats(out) == reference


def test_a_hierarchy_file_changed_after_its_record_is_read_again(folder):
    """An edited file (here: one leaf relabelled ``other``) must count as what it now
    holds, not as what its record says."""
    root, out = folder
    path = _hierarchy(out, "910000")
    raw = json.loads(path.read_text())
    leaf = raw
    while leaf.get("children"):
        leaf = leaf["children"][-1]
    leaf["label"] = "other_leaf"
    path.write_text(json.dumps(raw) + "\n")
    merge_dataset(_config(root, out))
    stats = _stats(out)["categories"]["Chair"]
    assert stats["flagged_by_kind"].get("unlabelled_part") == 1
    assert stats["label_histogram"].get(f"chair/{'/'.join(_path_to_last_leaf(raw))}") == 1


def _path_to_last_leaf(raw: dict) -> list[str]:
    labels = []
    node = raw
    while node.get("children"):
        node = node["children"][-1]
        labels.append(node["label"])
    return labels


def test_records_missing_or_from_an_older_build_give_the_same_files(folder):
    root, out = folder
    reference = _stats(out)
    for anno_id in SHAPES[:2]:
        record_path(out, "Chair", anno_id).unlink()
    old = record_path(out, "Chair", SHAPES[2])
    record = json.loads(old.read_text())
    del record["summary"]
    old.write_text(json.dumps(record))
    merge_dataset(_config(root, out))
    stats = _stats(out)
    assert stats["categories"] == reference["categories"]


def test_an_unreadable_hierarchy_file_is_reported_not_trusted(folder):
    root, out = folder
    path = _hierarchy(out, "910001")
    path.write_text(path.read_text()[:100])  # truncated: the record's digest no longer holds
    merge_dataset(_config(root, out))
    stats = _stats(out)["categories"]["Chair"]
    assert stats["failed_by_reason"] == {"unreadable output": 1}
    report = [json.loads(line) for line in (out / "report.jsonl").open()]
    assert any(line["anno_id"] == "910001" and line["status"] == "failed" for line in report)
