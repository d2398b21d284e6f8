"""partgraph_model training, sampling, checkpoints and the train / sample / reconstruct CLI."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from cli.main import cli
from partgraph.hierarchy import EDGE_PARAM_COUNT, MAX_CHILDREN, Box, Part
from partgraph.io.semantics import bundled_semantics
from partgraph.io.structurenet import (
    hier_dir,
    read_shape_json,
    split_list_path,
    write_shape_json,
    write_split_list,
)
from partgraph_model.applications.sample import generate_shapes, reconstruct_shapes, write_shapes
from partgraph_model.data import DatasetError, ShapeDataset, find_semantics, load_shapes
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.model import ModelConfig, StructureNetVAE
from partgraph_model.parts.registry import GEOMETRIES
from partgraph_model.runs.checkpoint import CheckpointError, load_model, save_checkpoint
from partgraph_model.runs.train import TrainConfig, read_epoch_metrics, train
from partgraph_model.testing.synthetic import random_shape, write_random_dataset

SEM = bundled_semantics("Chair")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_config(root: Path, out: Path, epochs: int, **kwargs) -> TrainConfig:
    base = dict(
        epochs=epochs, batch_size=3, model=ModelConfig(feature=16, hidden=16, latent=8), seed=3
    )
    return TrainConfig(dataset=str(root), category="Chair", out=str(out), **{**base, **kwargs})


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ds")
    write_random_dataset(root, splits={"train": 6, "val": 2, "test": 2}, seed=1)
    return root


@pytest.fixture(scope="module")
def trained_run(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "run"
    train(tiny_config(dataset, out, epochs=2), progress=False, log=lambda _: None)
    return out


# -- learning -----------------------------------------------------------------


def test_loss_decreases_in_a_few_dozen_steps():
    torch.manual_seed(0)
    shapes = [random_shape(i) for i in range(8)]
    batch = ShapeDataset(shapes, SEM).batch(range(8))
    model = StructureNetVAE(ModelConfig.from_semantics(SEM, feature=32, hidden=32, latent=16))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    weights, history = LossWeights(), []
    for _ in range(40):
        total = weights.total(model.losses(batch))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append(total.item())
    assert sum(history[-5:]) / 5 < 0.8 * sum(history[:5]) / 5


def test_autoencoder_overfits_a_handful_of_shapes():
    torch.manual_seed(0)
    shapes = [random_shape(i, max_depth=2) for i in range(4)]
    batch = ShapeDataset(shapes, SEM).batch(range(4))
    config = ModelConfig.from_semantics(SEM, feature=64, hidden=64, latent=32, variational=False)
    model = StructureNetVAE(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=2e-3)
    weights = LossWeights()

    def labels(shape):
        return Counter(p.full_label for p in shape.parts())

    for step in range(1, 801):
        total = weights.total(model.losses(batch))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        if step % 50 == 0:
            recon = reconstruct_shapes(model.eval(), shapes, name_suffix="_recon")
            model.train()
            if all(labels(r) == labels(s) for r, s in zip(recon, shapes, strict=True)):
                break
    assert [len(r.parts()) for r in recon] == [len(s.parts()) for s in shapes]
    assert all(labels(r) == labels(s) for r, s in zip(recon, shapes, strict=True))
    for r, s in zip(recon, shapes, strict=True):  # boxes come back close too
        assert abs(r.root.box.volume - s.root.box.volume) < 0.3 * s.root.box.volume


# -- sampling -------------------------------------------------------------------


def test_sampled_trees_are_valid_even_when_the_decoder_says_yes_to_everything():
    torch.manual_seed(0)
    model = StructureNetVAE(
        ModelConfig.from_semantics(SEM, feature=16, hidden=16, latent=8, max_depth=4)
    ).eval()
    with torch.no_grad():  # every slot exists, no part is a leaf, every edge is on
        model.child_decoder.exists.bias.fill_(10.0)
        model.leaf_classifier.out.bias.fill_(-10.0)
        model.child_decoder.edge_exists.bias.fill_(10.0)
    shapes = generate_shapes(model, 3, seed=5)
    assert max(s.depth() for s in shapes) >= 3
    assert max(s.max_children() for s in shapes) == MAX_CHILDREN
    for shape in shapes:
        shape.validate(max_children=MAX_CHILDREN, require_boxes=True)
        for part in shape.parts():
            assert part.full_label in SEM
            n = len(part.children)
            for e in part.edges:
                assert 0 <= e.part_a < e.part_b < n
                assert len(e.params) == EDGE_PARAM_COUNT[e.type]


def test_sample_cli_is_deterministic_and_writes_json_meshes_and_png(trained_run, tmp_path):
    runner = CliRunner()
    for name in ("a", "b"):
        result = runner.invoke(
            cli, ["sample", str(trained_run), "-n", "3", "--out", str(tmp_path / name),
                  "--seed", "7", "--device", "cpu"],
        )  # fmt: skip
        assert result.exit_code == 0, result.output
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert files == [
        "preview.png", "sample_0000.json", "sample_0000.obj", "sample_0001.json",
        "sample_0001.obj", "sample_0002.json", "sample_0002.obj",
    ]  # fmt: skip
    for name in files:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    shape = read_shape_json(tmp_path / "a" / "sample_0000.json", category="Chair")
    shape.validate(max_children=MAX_CHILDREN, require_boxes=True)
    other = runner.invoke(
        cli, ["sample", str(trained_run), "-n", "3", "--out", str(tmp_path / "c"), "--seed", "8"]
    )
    assert other.exit_code == 0
    assert any(
        (tmp_path / "a" / n).read_bytes() != (tmp_path / "c" / n).read_bytes()
        for n in files
        if n.endswith(".json")
    )


def test_reconstruct_cli(trained_run, dataset, tmp_path):
    shape_path = next(iter(sorted(hier_dir(dataset, "Chair").glob("*.json"))))
    result = CliRunner().invoke(
        cli, ["reconstruct", str(trained_run), str(shape_path), "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    name = f"{shape_path.stem}_recon"
    for suffix in (".json", ".obj", ".png"):
        assert (tmp_path / f"{name}{suffix}").is_file()


# -- training loop ---------------------------------------------------------------


def test_run_folder_contents(trained_run):
    config = json.loads((trained_run / "config.json").read_text())
    assert config["train"]["epochs"] == 2 and config["model"]["feature"] == 16
    assert config["data"]["train_shapes"] == 6 and config["data"]["semantics"] == "Chair"
    rows = read_epoch_metrics(trained_run / "metrics.csv")
    assert [r["epoch"] for r in rows] == [1, 2]
    assert all(r["val_total"] > 0 and r["train_box"] > 0 for r in rows)
    model = load_model(trained_run / "best.pt")
    assert model.config.feature == 16 and not model.training
    assert not list(trained_run.glob(".tmp-*"))


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(dataset, tmp_path):
    quiet = dict(progress=False, log=lambda _: None)
    train(tiny_config(dataset, tmp_path / "full", epochs=3), **quiet)
    train(tiny_config(dataset, tmp_path / "part", epochs=1), **quiet)
    train(tiny_config(dataset, tmp_path / "part", epochs=3), resume=True, **quiet)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "part" / "last.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 3
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), key
    assert torch.equal(a["rng_cpu"], b["rng_cpu"])
    assert a["scheduler"] == b["scheduler"]
    rows_a = read_epoch_metrics(tmp_path / "full" / "metrics.csv")
    rows_b = read_epoch_metrics(tmp_path / "part" / "metrics.csv")
    assert [r["train_total"] for r in rows_a] == [r["train_total"] for r in rows_b]


def test_a_second_train_into_the_same_run_is_refused(trained_run, dataset):
    result = CliRunner().invoke(
        cli, ["train", str(dataset), "--category", "Chair", "--out", str(trained_run),
              "--epochs", "1", "--feature-size", "16", "--no-progress"],
    )  # fmt: skip
    assert result.exit_code != 0 and "--resume" in result.output


# -- bad inputs -----------------------------------------------------------------


def test_bad_checkpoints_fail_clearly(tmp_path, trained_run):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_model(junk)

    class Payload:  # arbitrary objects must not be unpickled
        def __reduce__(self):
            return (print, ("pwned",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "partgraph.structurenet-box", "x": Payload()}, evil)
    with pytest.raises(CheckpointError, match="cannot be loaded safely"):
        load_model(evil)
    plain = tmp_path / "plain.pt"
    with plain.open("wb") as f:
        pickle.dump({"a": 1}, f, protocol=2)
    with pytest.raises(CheckpointError):
        load_model(plain)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a partgraph"):
        load_model(other)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((trained_run / "best.pt").read_bytes()[:2000])
    with pytest.raises(CheckpointError):
        load_model(truncated)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    mismatched = tmp_path / "mismatch.pt"
    model = load_model(trained_run / "best.pt")
    model.config.feature = 32  # the config no longer describes the weights
    save_checkpoint(mismatched, model)
    with pytest.raises(CheckpointError, match="do not match"):
        load_model(mismatched)
    result = CliRunner().invoke(cli, ["sample", str(junk), "--out", str(tmp_path / "s")])
    assert result.exit_code != 0 and "junk.pt" in result.output


def _dataset_with(tmp_path: Path, shape) -> Path:
    root = tmp_path / "bad"
    write_random_dataset(root, splits={"train": 2, "val": 1}, seed=4)
    write_shape_json(hier_dir(root, "Chair") / f"{shape.anno_id}.json", shape)
    names = [shape.anno_id] + [p.stem for p in hier_dir(root, "Chair").glob("rand*.json")][:1]
    write_split_list(split_list_path(root, "Chair", "train", True), names)
    return root


def test_unknown_label_is_reported_with_shape_and_part(tmp_path):
    shape = random_shape(0, name="badlabel")
    shape.root.children[0].label = "chair_wing"
    shape.reindex()
    root = _dataset_with(tmp_path, shape)
    with pytest.raises(DatasetError, match=r"shape badlabel, part 1 \(chair/chair_wing\)"):
        load_shapes(root, "Chair", "train", SEM)
    result = CliRunner().invoke(
        cli, ["train", str(root), "--category", "Chair", "--out", str(tmp_path / "r")]
    )
    assert result.exit_code != 0 and "chair_wing" in result.output
    assert not (tmp_path / "r" / "last.pt").exists()


def test_too_many_children_and_empty_split_are_refused(tmp_path):
    shape = random_shape(1, name="crowded")
    back = Part(label="chair_back", box=shape.root.box)
    back.children = [
        Part(label="back_support", box=Box.from_quat10([0, 0, 0, 0.1, 0.1, 0.1, 1, 0, 0, 0]))
        for _ in range(MAX_CHILDREN + 1)
    ]
    shape.root.children.append(back)
    shape.reindex()
    root = _dataset_with(tmp_path, shape)
    with pytest.raises(DatasetError, match="crowded.*11 children"):
        load_shapes(root, "Chair", "train", SEM)
    good = [p.stem for p in hier_dir(root, "Chair").glob("rand*.json")]
    write_split_list(split_list_path(root, "Chair", "train", True), good)
    write_split_list(split_list_path(root, "Chair", "val", True), [])
    with pytest.raises(DatasetError, match="split 'val' of Chair is empty"):
        train(tiny_config(root, tmp_path / "r2", epochs=1, clean_subset=True), progress=False)
    with pytest.raises(DatasetError, match="no semantics"):
        find_semantics(root, "Spaceship")


def test_semantics_file_in_the_dataset_is_preferred(tmp_path):
    root = tmp_path / "ds"
    write_random_dataset(root, splits={"train": 1, "val": 1}, seed=2)
    (hier_dir(root, "Chair") / "semantics.txt").write_text("1 chair subcomponents\n")
    assert len(find_semantics(root, "Chair")) == 1
    with pytest.raises(DatasetError, match="not in the Chair vocabulary"):
        load_shapes(root, "Chair", "train", find_semantics(root, "Chair"))


def test_write_shapes_round_trips_through_the_structurenet_reader(tmp_path):
    shapes = [random_shape(3)]
    write_shapes(GEOMETRIES["box"], shapes, tmp_path, "ply", preview=False)
    back = read_shape_json(tmp_path / f"{shapes[0].name}.json")
    assert [p.full_label for p in back.parts()] == [p.full_label for p in shapes[0].parts()]
    assert (tmp_path / f"{shapes[0].name}.ply").is_file()


def test_train_cli_options_reach_the_saved_config(dataset, tmp_path):
    out = tmp_path / "ae"
    result = CliRunner().invoke(
        cli, ["train", str(dataset), "--category", "Chair", "--out", str(out), "--epochs", "1",
              "--feature-size", "16", "--latent-size", "8", "--non-variational", "--weight",
              "box=5", "--batch-size", "4", "--lr", "0.002", "--no-progress", "--device", "cpu"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["model"]["variational"] is False and config["model"]["latent"] == 8
    assert config["train"]["weights"]["box"] == 5.0 and config["train"]["lr"] == 0.002
    assert read_epoch_metrics(out / "metrics.csv")[0]["train_kl"] == 0.0
    bad = CliRunner().invoke(
        cli, ["train", str(dataset), "--category", "Chair", "--out", str(tmp_path / "x"),
              "--weight", "colour=1"],
    )  # fmt: skip
    assert bad.exit_code != 0 and "colour=1" in bad.output


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA error")
def test_asking_for_cuda_without_it_is_a_clear_error():
    from partgraph_model.runs.device import DeviceError, resolve_device

    assert resolve_device("auto").type == "cpu"
    with pytest.raises(DeviceError, match="CUDA is not available"):
        resolve_device("cuda")


def test_training_uses_deterministic_kernels_and_restores_the_callers_setting(dataset, tmp_path):
    from partgraph_model.runs.device import deterministic_algorithms

    assert not torch.are_deterministic_algorithms_enabled()
    with deterministic_algorithms():
        assert torch.are_deterministic_algorithms_enabled()
    assert not torch.are_deterministic_algorithms_enabled()
    seen = []
    train(tiny_config(dataset, tmp_path / "run", epochs=1), progress=False,
          log=lambda _: seen.append(torch.are_deterministic_algorithms_enabled()))  # fmt: skip
    assert seen and all(seen) and not torch.are_deterministic_algorithms_enabled()
