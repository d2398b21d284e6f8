"""``partgraph eval`` and ``partgraph interpolate`` end to end on a tiny trained run."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner
from metrics_toy_shapes import random_chairs

from cli.main import cli
from partgraph.io.structurenet import (
    hier_dir,
    split_list_path,
    write_shape_json,
    write_split_list,
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    splits = {"train": random_chairs(4, 1), "val": random_chairs(1, 2), "test": random_chairs(3, 3)}
    for split, shapes in splits.items():
        for shape in shapes:
            write_shape_json(hier_dir(root, "Chair") / f"{shape.anno_id}.json", shape)
        for clean in (False, True):
            write_split_list(split_list_path(root, "Chair", split, clean),
                             [s.anno_id for s in shapes])  # fmt: skip
    out = tmp_path_factory.mktemp("run") / "run"
    result = CliRunner().invoke(cli, [
        "train", str(root), "--category", "Chair", "--out", str(out), "--epochs", "2",
        "--batch-size", "4", "--lr", "0.01", "--feature-size", "16", "--max-depth", "4",
        "--non-variational", "--no-progress", "--device", "cpu",
    ])  # fmt: skip
    assert result.exit_code == 0, result.output
    return root, out


def test_eval_prints_table_and_writes_metrics(run):
    root, out = run
    result = CliRunner().invoke(
        cli, ["eval", str(out), "--split", "test", "--generate", "3", "--points", "128",
              "--no-progress"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    for key in ("E_P", "E_H", "E_R", "E_rc", "E_gc", "quality", "nna_cd", "protocol."):
        assert key in result.output
    metrics = json.loads((out / "metrics.json").read_text())
    rec = metrics["reconstruction"]
    assert rec["metrics"]["shapes"] == 3 and len(rec["per_shape"]) == 3
    assert 0.0 <= rec["metrics"]["E_H"] and 0.0 <= rec["metrics"]["E_R"] <= 1.0
    gen = metrics["generation"]
    assert gen["protocol"]["num_generated"] == 3 and gen["protocol"]["points_per_shape"] == 128
    assert 0.0 <= gen["metrics"]["nna_cd"] <= 1.0
    assert metrics["dataset"] == str(root)
    # Same run, same seed: the same bytes.
    first = (out / "metrics.json").read_bytes()
    again = CliRunner().invoke(cli, ["eval", str(out), "--generate", "3", "--points", "128",
                                     "--no-progress"])  # fmt: skip
    assert again.exit_code == 0 and (out / "metrics.json").read_bytes() == first


def test_eval_errors_are_clear(run, tmp_path):
    root, out = run
    result = CliRunner().invoke(cli, ["eval", str(out), "--split", "nosuch", "--no-progress"])
    assert result.exit_code != 0 and "nosuch" in result.output
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    result = CliRunner().invoke(cli, ["eval", str(tmp_path / "bad.pt"), "--dataset", str(root)])
    assert result.exit_code != 0 and "bad.pt" in result.output


def test_interpolate_writes_steps(run, tmp_path):
    root, out = run
    a, b = sorted(hier_dir(root, "Chair").glob("3_*.json"))[:2]
    result = CliRunner().invoke(
        cli, ["interpolate", str(out), str(a), str(b), "--steps", "3", "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "interpolation.png").is_file()
    assert sorted(p.name for p in tmp_path.glob("step_*.json")) == [
        "step_00.json", "step_01.json", "step_02.json",
    ]  # fmt: skip
    part = CliRunner().invoke(
        cli, ["interpolate", str(out), str(a), str(b), "--steps", "2", "--out",
              str(tmp_path / "p"), "--part", "chair_back"],
    )  # fmt: skip
    assert part.exit_code == 0, part.output
    missing = CliRunner().invoke(
        cli, ["interpolate", str(out), str(a), str(b), "--out", str(tmp_path / "q"),
              "--part", "chair_head"],
    )  # fmt: skip
    assert missing.exit_code != 0 and "no part labelled 'chair_head'" in missing.output
