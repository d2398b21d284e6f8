"""build-dataset's pure pieces: seeds, shards, hashed splits, official splits, clean rule,
progress output, option checks."""

import io
import json
import os
import select
from collections import Counter

import pytest

from partgraph.dataset.config import (
    BuildConfig,
    BuildConfigError,
    parse_shard,
    shape_seed,
    shard_of,
)
from partgraph.dataset.progress import Progress
from partgraph.dataset.splits import assign_splits, hashed_split, load_official_splits
from partgraph.dataset.stats import clean_reasons
from partgraph.dataset.summary import ShapeSummary, summarize
from partgraph.hierarchy import Part, Shape
from partgraph.io.semantics import bundled_semantics


def test_shape_seed_depends_on_seed_and_id_only():
    assert shape_seed(0, "910000") == shape_seed(0, "910000")
    assert shape_seed(0, "910000") != shape_seed(1, "910000")
    assert shape_seed(0, "910000") != shape_seed(0, "910001")
    assert 0 <= shape_seed(7, "x") < 2**63


def test_shards_partition_the_shapes():
    ids = [str(i) for i in range(3000)]
    owners = [shard_of(a, 4) for a in ids]
    counts = Counter(owners)
    assert set(counts) == {0, 1, 2, 3}
    assert all(600 < c < 900 for c in counts.values())  # balanced, each id in one shard
    assert parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "-1/3", "1", "a/b", "1/0"):
        with pytest.raises(BuildConfigError):
            parse_shard(bad)


def test_hashed_split_is_7_1_2_and_stable():
    ids = [str(100000 + i) for i in range(20000)]
    counts = Counter(hashed_split(a) for a in ids)
    assert abs(counts["train"] / 20000 - 0.7) < 0.015
    assert abs(counts["val"] / 20000 - 0.1) < 0.01
    assert abs(counts["test"] / 20000 - 0.2) < 0.015
    lists, unlisted = assign_splits(ids[:50], None)
    assert unlisted == 0
    assert sorted(sum(lists.values(), []), key=int) == ids[:50]
    assert all(lists[s] == sorted(lists[s], key=int) for s in lists)


def test_official_split_wins_and_unlisted_ids_fall_back(tmp_path):
    rows = {"train": ["1", "2"], "val": ["3"], "test": ["4"]}
    for split, ids in rows.items():
        (tmp_path / f"Chair.{split}.json").write_text(
            json.dumps([{"model_id": "m", "anno_id": a} for a in ids])
        )
    official = load_official_splits(str(tmp_path), "chair")  # case-insensitive category
    assert official == {"1": "train", "2": "train", "3": "val", "4": "test"}
    lists, unlisted = assign_splits(["4", "3", "1", "999"], official)
    assert lists["val"] == ["3"] and "4" in lists["test"] and "1" in lists["train"]
    assert unlisted == 1 and "999" in lists[hashed_split("999")]
    assert load_official_splits(str(tmp_path), "Table") is None
    bundled = load_official_splits("bundled", "Chair")
    assert len(bundled) == 4489 + 617 + 1217


def _chair(children_labels: list[str]) -> ShapeSummary:
    base = Part(
        "chair_base",
        children=[Part("regular_leg_base", children=[Part(lbl) for lbl in children_labels])],
    )
    return summarize(Shape(Part("chair", children=[base]), anno_id="1", category="Chair"), "")


def test_clean_rule_flags_other_unknown_labels_and_too_many_children():
    vocab = bundled_semantics("Chair")
    assert clean_reasons(_chair(["leg", "leg", "bar_stretcher"]), vocab, 10) == []
    crowded = clean_reasons(_chair(["leg"] * 11), vocab, 10)
    assert len(crowded) == 1 and "11 children, more than 10" in crowded[0]
    assert clean_reasons(_chair(["leg"] * 3), vocab, 2)  # --max-children is honoured
    other = clean_reasons(_chair(["leg", "other_leaf"]), vocab, 10)
    assert len(other) == 1 and "unlabelled" in other[0] and "other_leaf" in other[0]
    unknown = clean_reasons(_chair(["leg", "tentacle"]), vocab, 10)
    assert len(unknown) == 1 and "not in the Chair vocabulary" in unknown[0]


def test_progress_prints_plain_lines_when_not_a_terminal():
    stream = io.StringIO()
    progress = Progress(3, stream=stream, interval_s=0.0)
    for status in ("written", "failed", "written"):
        progress.update({"status": status})
    progress.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3
    assert lines[-1].startswith("build-dataset: 3/3 shapes (100%)")
    assert "shapes/s" in lines[-1] and "1 failed" in lines[-1]
    quiet = io.StringIO()
    Progress(3, quiet=True, stream=quiet).update({"status": "written"})
    assert quiet.getvalue() == ""


def test_config_rejects_bad_options(tmp_path):
    with pytest.raises(BuildConfigError, match="does not exist"):
        BuildConfig(tmp_path / "nope", tmp_path / "out")
    with pytest.raises(BuildConfigError, match="--points"):
        BuildConfig(tmp_path, tmp_path / "out", points=0)
    with pytest.raises(BuildConfigError, match="--splits"):
        BuildConfig(tmp_path, tmp_path / "out", splits=str(tmp_path / "missing"))


def test_progress_draws_a_bar_with_rate_on_a_terminal():
    pty = pytest.importorskip("pty")
    master, slave = pty.openpty()  # a terminal of width 0, as some CI runners give
    with open(slave, "w", closefd=True) as terminal:
        progress = Progress(2, stream=terminal)
        for _ in range(2):
            progress.update({"status": "written"})
        progress.close()
        terminal.flush()
        chunks = []
        while select.select([master], [], [], 0.5)[0]:  # drain: reads can come in pieces
            chunk = os.read(master, 65536)
            if not chunk:
                break
            chunks.append(chunk)
        drawn = b"".join(chunks).decode("utf-8", "replace")
    os.close(master)
    assert "build-dataset: 100%" in drawn and "2/2" in drawn
    assert "shape/s" in drawn or "s/shape" in drawn  # tqdm inverts slow rates
