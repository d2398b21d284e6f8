"""Shape abstraction of images: shape renders and their cache, the ResNet-18 encoder's
initial weights, and the image path of train-abstraction / abstract / eval-abstraction on
tiny renders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from abstraction_runs import QUIET
from click.testing import CliRunner
from PIL import Image

from cli.main import cli
from partgraph.io.partnet import read_partnet_shape
from partgraph_model.applications.abstract import (
    ImageAbstraction,
    abstract_file,
    check_input_kind,
)
from partgraph_model.applications.abstraction_clouds import CloudError
from partgraph_model.applications.abstraction_images import (
    ImageError,
    RenderCache,
    RenderSettings,
    read_image,
    render_views,
    shape_triangles,
)
from partgraph_model.applications.evaluate_abstraction import (
    IMAGE_METHODS,
    AbstractionEvalSettings,
    evaluate_abstraction_run,
)
from partgraph_model.network.image_encoder import (
    ImageEncoder,
    ImageEncoderError,
    load_init_weights,
    torchvision_available,
)
from partgraph_model.runs.folder import ABSTRACTION_RUN, RunError
from partgraph_model.runs.train_abstraction import (
    RENDERS_DIR,
    AbstractionConfig,
    AbstractionModel,
    load_abstraction,
    train_abstraction,
)
from partgraph_model.testing.synthetic import random_shape

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "partnet"
needs_torchvision = pytest.mark.skipif(
    not torchvision_available(), reason="torchvision missing: pip install 'partgraph[image]'"
)
SMALL = RenderSettings(size=32, views=3, seed=2)


def image_config(vae_run: Path, out: Path, **kwargs) -> AbstractionConfig:
    base = dict(
        input="image",
        image_size=64,
        views=3,
        epochs=2,
        batch_size=2,
        device="cpu",
        seed=4,
        points=256,
    )  # the CLI's image_run
    return AbstractionConfig(run=str(vae_run), out=str(out), **{**base, **kwargs})


@pytest.fixture(scope="module")
def image_run(vae_run, tmp_path_factory) -> Path:
    """An image run trained through the CLI (2 epochs of 64 x 64 renders, 3 views)."""
    out = tmp_path_factory.mktemp("imgrun") / "abs"
    done = CliRunner().invoke(cli, [
        "train-abstraction", str(vae_run), "--input", "image", "--out", str(out),
        "--image-size", "64", "--views", "3", "--epochs", "2", "--batch-size", "2",
        "--seed", "4", "--points", "256", "--no-progress", "--device", "cpu",
    ])  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "rendered 5 shapes x 3 views" in done.output and "5 leaf boxes" in done.output
    assert "done: 2 epochs" in done.output
    return out


# -- renders and their cache ------------------------------------------------------


def test_shape_triangles_are_the_partnet_mesh_else_the_leaf_boxes(tmp_path):
    folder = FIXTURES / "data_v0" / "910000"
    shape = read_partnet_shape(folder)
    triangles, source = shape_triangles(shape, FIXTURES)
    mesh = shape.root.subtree_mesh()
    assert source == "mesh" and np.array_equal(triangles, mesh.vertices[mesh.faces])
    cache = RenderCache(tmp_path, RenderSettings(size=32, views=2, meshes=str(FIXTURES)))
    images, source = cache.renders(shape)
    assert source == "mesh" and images.shape == (2, 32, 32) and (images < 255).sum() > 20
    boxes = random_shape(2)
    triangles, source = shape_triangles(boxes, FIXTURES)  # not a PartNet shape there
    assert source == "boxes" and triangles.shape == (12 * len(boxes.leaves()), 3, 3)


def test_renders_are_deterministic_per_seed():
    triangles, _ = shape_triangles(random_shape(3))
    a = render_views(triangles, SMALL, "s3")
    assert a.shape == (3, 32, 32) and a.dtype == np.uint8
    assert np.array_equal(a, render_views(triangles, SMALL, "s3"))
    assert not np.array_equal(a[0], a[1])  # another camera
    other = RenderSettings(size=32, views=3, seed=3)
    assert not np.array_equal(a, render_views(triangles, other, "s3"))


def test_render_cache_reuses_and_invalidates(tmp_path):
    shape = random_shape(4)
    cache = RenderCache(tmp_path, SMALL)
    first, source = cache.renders(shape)
    assert source == "boxes" and (cache.folder / f"{shape.name}.npy").is_file()
    again, source = cache.renders(shape)
    assert source == "cache" and np.array_equal(first, again)
    bigger = RenderCache(tmp_path, RenderSettings(size=40, views=3, seed=2))
    images, source = bigger.renders(shape)
    assert source == "boxes" and images.shape == (3, 40, 40) and bigger.folder != cache.folder
    (cache.folder / f"{shape.name}.npy").write_bytes(b"half-written")
    repaired, source = cache.renders(shape)
    assert source == "boxes" and np.array_equal(repaired, first)
    assert json.loads((cache.folder / "settings.json").read_text())["size"] == 32


def test_read_image_pads_greys_and_resizes(tmp_path):
    rgb = np.zeros((20, 40, 3), dtype=np.uint8)
    rgb[..., 0] = 255  # a wide red image
    Image.fromarray(rgb).save(tmp_path / "wide.png")
    image = read_image(tmp_path / "wide.png", 16)
    assert image.shape == (16, 16) and image.dtype == np.uint8
    assert image[0, 8] == 255 and image[8, 8] == round(0.299 * 255)  # white pad, grey red


@pytest.mark.parametrize(
    "name,content,reason",
    [
        ("bad.png", b"not an image", "cannot read the image"),
        ("missing.png", None, "no such file"),
        ("cloud.bmp", b"BM", "unsupported image format '.bmp'"),
    ],
)
def test_bad_images_are_refused_naming_the_file(tmp_path, name, content, reason):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ImageError) as info:
        read_image(path, 32)
    assert str(path) in str(info.value) and reason in str(info.value)


def test_inputs_of_the_other_kind_are_refused(tmp_path):
    def model(kind):
        return AbstractionModel(None, None, AbstractionConfig(run="", out="", input=kind))

    with pytest.raises(ImageError, match="reads images"):
        check_input_kind(model("image"), tmp_path / "cloud.ply")
    with pytest.raises(CloudError, match="--input image"):
        check_input_kind(model("points"), tmp_path / "photo.jpg")
    with pytest.raises(RunError, match="image input"):
        AbstractionConfig(run="", out="", input="points", init_weights="w.pt")
    with pytest.raises(RunError, match="image_size"):
        AbstractionConfig(run="", out="", input="image", image_size=32)


# -- the encoder ------------------------------------------------------------------


@needs_torchvision
def test_init_weights_load_all_but_fc_and_mismatches_are_refused(tmp_path):
    torch.manual_seed(0)
    imagenet_like = ImageEncoder(1000).resnet.state_dict()  # fc has 1000 classes
    torch.save(imagenet_like, tmp_path / "ok.pt")
    encoder = ImageEncoder(8)
    load_init_weights(encoder, tmp_path / "ok.pt")
    mine = encoder.resnet.state_dict()
    assert torch.equal(mine["layer4.1.conv2.weight"], imagenet_like["layer4.1.conv2.weight"])
    assert mine["fc.weight"].shape == (8, 512)
    wrong = dict(imagenet_like, **{"conv1.weight": torch.zeros(64, 1, 7, 7)})
    wrong.pop("layer1.0.bn1.bias")
    wrong["head.weight"] = torch.zeros(3)
    torch.save(wrong, tmp_path / "wrong.pt")
    with pytest.raises(ImageEncoderError) as info:
        load_init_weights(encoder, tmp_path / "wrong.pt")
    message = str(info.value)
    assert str(tmp_path / "wrong.pt") in message
    assert "missing layer1.0.bn1.bias" in message and "unexpected head.weight" in message
    assert "shape of conv1.weight" in message
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ImageEncoderError, match="cannot read the weights"):
        load_init_weights(encoder, tmp_path / "junk.pt")


# -- the image path end to end ----------------------------------------------------


@needs_torchvision
def test_image_run_trains_on_cached_renders_and_resumes_exactly(image_run, vae_run, tmp_path):
    rows = (image_run / ABSTRACTION_RUN.metrics).read_text().splitlines()
    assert rows[0].split(",")[-2:] == ["val_view", "val_loss"] and len(rows) == 3
    cached = sorted((image_run / RENDERS_DIR).glob("*/*.npy"))
    assert len(cached) == 5 + 2  # train and val shapes, rendered once each
    split = tmp_path / "split"
    train_abstraction(image_config(vae_run, split, epochs=1), **QUIET)
    train_abstraction(image_config(vae_run, split, epochs=2), resume=True, **QUIET)
    a = load_abstraction(image_run, which="last").encoder.state_dict()
    b = load_abstraction(split, which="last").encoder.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@needs_torchvision
def test_init_weights_of_another_architecture_fail_clearly(vae_run, tmp_path):
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "small.pt")
    cfg = image_config(vae_run, tmp_path / "run", init_weights=str(tmp_path / "small.pt"))
    with pytest.raises(ImageEncoderError, match="not ResNet-18 weights: missing"):
        train_abstraction(cfg, **QUIET)


@needs_torchvision
def test_abstract_an_image_and_evaluate(image_run, tmp_path):
    model = load_abstraction(image_run)
    triangles, _ = shape_triangles(random_shape(9))
    Image.fromarray(render_views(triangles, RenderSettings(size=80, views=1), "x")[0]).save(
        tmp_path / "photo.png"
    )
    result, written = abstract_file(model, tmp_path / "photo.png", tmp_path / "a")
    assert isinstance(result, ImageAbstraction) and result.image.shape == (64, 64)
    assert {p.name for p in written} == {"photo.json", "photo.obj", "photo.png"}
    abstract_file(model, tmp_path / "photo.png", tmp_path / "b")
    for name in ("photo.json", "photo.obj"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    result, path = evaluate_abstraction_run(
        image_run, AbstractionEvalSettings(chamfer_points=128), out=tmp_path / "m.json"
    )
    assert list(result["methods"]) == list(IMAGE_METHODS) and result["depths"] == []
    for method in IMAGE_METHODS:
        m = result["methods"][method]["metrics"]
        assert m["shapes"] == 2 and 0 <= m["chamfer"] < 2 and m["E_H"] >= 0
        assert not any(k.startswith("seg_") for k in m)
    assert "segmentation" in result["protocol"] and (image_run / RENDERS_DIR).is_dir()
    assert len(list((image_run / RENDERS_DIR).glob("*/*.npy"))) == 5 + 2 + 2  # + test


@needs_torchvision
def test_cli_abstracts_images_and_refuses_bad_ones(image_run, tmp_path):
    runner = CliRunner()
    Image.fromarray(np.full((30, 50), 200, dtype=np.uint8)).save(tmp_path / "chair.jpg")
    done = runner.invoke(cli, ["abstract", str(image_run), str(tmp_path / "chair.jpg"),
                               "--out", str(tmp_path / "o")])  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "no per-point segmentation" in done.output
    assert (tmp_path / "o" / "chair.json").is_file() and (tmp_path / "o" / "chair.png").is_file()
    done = runner.invoke(cli, [
        "eval-abstraction", str(image_run), "--limit", "1", "--chamfer-points", "128",
        "--out", str(tmp_path / "m.json"),
    ])  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "image" in done.output and "retrieval" in done.output
    (tmp_path / "bad.png").write_bytes(b"\x89PNG broken")
    done = runner.invoke(cli, ["abstract", str(image_run), str(tmp_path / "bad.png"),
                               "--out", str(tmp_path / "x")])  # fmt: skip
    assert done.exit_code == 1 and done.output.count("\n") == 1
    assert "bad.png" in done.output and "cannot read the image" in done.output
