"""Shape abstraction: point clouds, the point-encoder training, ``abstract`` and
``eval-abstraction``, on a tiny box VAE trained on random shapes."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from abstraction_runs import QUIET
from click.testing import CliRunner

from cli.main import cli
from partgraph.hierarchy import Box
from partgraph.io.structurenet import geo_dir, write_points_npz
from partgraph_model.applications.abstract import (
    MIN_POINTS,
    abstract_cloud,
    abstract_file,
    check_cloud,
    read_cloud,
)
from partgraph_model.applications.abstraction_clouds import (
    CloudError,
    box_cloud,
    box_surface_distances,
    normalize_cloud,
    sample_input,
    shape_cloud,
    visible_indices,
)
from partgraph_model.applications.evaluate_abstraction import (
    METHODS,
    AbstractionEvalSettings,
    evaluate_abstraction_run,
    format_table,
    segmentation_accuracy,
)
from partgraph_model.runs.folder import ABSTRACTION_RUN, RunError
from partgraph_model.runs.train_abstraction import (
    AbstractionConfig,
    fixed_input_batch,
    latent_loss,
    load_abstraction,
    load_split,
    train_abstraction,
)
from partgraph_model.testing.synthetic import random_shape

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ENCODER = {
    "layers": [{"centres": 32, "radius": 0.3, "neighbours": 8, "widths": [16, 32]}],
    "global_widths": [64],
    "head_hidden": 64,
}


def abs_config(vae_run: Path, out: Path, **kwargs) -> AbstractionConfig:
    base = dict(points=192, epochs=2, batch_size=2, encoder=ENCODER, device="cpu", seed=4)
    return AbstractionConfig(run=str(vae_run), out=str(out), **{**base, **kwargs})


@pytest.fixture(scope="module")
def abs_run(vae_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("absrun") / "abs"
    train_abstraction(abs_config(vae_run, out, epochs=3), **QUIET)
    return out


# -- clouds -------------------------------------------------------------------


def test_box_surface_distances_on_faces_inside_and_outside():
    box = Box(np.array([1.0, 0, 0]), np.array([2.0, 1.0, 0.5]), np.eye(3))
    points = torch.tensor(
        [[2.0, 0, 0], [1.0, 0, 0], [4.0, 0, 0], [3.0, 1.5, 0], [1.0, 0.3, 0.2]], dtype=torch.float64
    )
    d = box_surface_distances(points, [box])[:, 0].numpy()
    assert np.allclose(d, [0.0, 0.25, 2.0, np.hypot(1.0, 1.0), 0.05])


def test_box_cloud_points_lie_on_their_leaf_boxes():
    shape = random_shape(3)
    cloud = box_cloud(shape, 500, seed=2)
    parts = shape.parts()
    assert cloud.points.shape == (500, 3) and set(cloud.leaf) <= {p.id for p in shape.leaves()}
    for i in range(0, 500, 37):
        d = box_surface_distances(
            torch.as_tensor(cloud.points[i : i + 1]), [parts[cloud.leaf[i]].box]
        )
        assert float(d) < 1e-5


def test_shape_cloud_reads_the_leaves_rows_of_the_npz(tmp_path):
    shape = random_shape(4)
    rows = np.random.default_rng(0).random((len(shape.parts()), 7, 3)).astype(np.float32)
    write_points_npz(geo_dir(tmp_path, "Chair") / f"{shape.name}.npz", rows)
    cloud = shape_cloud(shape, tmp_path)
    leaves = [p.id for p in shape.leaves()]
    assert np.array_equal(cloud.points, rows[leaves].reshape(-1, 3))
    assert np.array_equal(cloud.leaf, np.repeat(leaves, 7))
    fallback = shape_cloud(shape, tmp_path / "elsewhere", pool=300)  # no npz: the boxes
    assert fallback.points.shape == (300, 3)


def test_sample_input_subsets_partial_views_and_noise():
    points = torch.randn(300, 3, generator=torch.Generator().manual_seed(0))
    a, ia = sample_input(points, 100, torch.Generator().manual_seed(1))
    b, ib = sample_input(points, 100, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and len(set(ia.tolist())) == 100  # distinct when enough
    assert torch.equal(points[ia], a)
    more, index = sample_input(points[:50], 120, torch.Generator().manual_seed(2))
    assert more.shape == (120, 3) and int(index.max()) < 50  # with replacement
    view = torch.tensor([0.0, 0.0, 1.0])
    visible = visible_indices(points, view)
    assert ((points[visible] - points.mean(0)) @ view >= 0).all()
    assert 0 < len(visible) < 300
    noisy, index = sample_input(points, 100, torch.Generator().manual_seed(3), noise=0.1)
    assert 0.05 < float((noisy - points[index]).std()) < 0.15


def test_normalize_cloud_centres_and_scales():
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(400, 3)) * 7 + 3
    out, centre, scale = normalize_cloud(raw)
    assert np.allclose(out.mean(0), 0, atol=1e-5)
    assert np.isclose(np.linalg.norm(out, axis=1).max(), 1, atol=1e-5)
    assert np.allclose((raw - centre) * scale, out, atol=1e-5)
    with pytest.raises(CloudError):
        normalize_cloud(np.ones((20, 3)))


def test_segmentation_accuracy_by_depth():
    true = ["chair/back/back_surface", "chair/base/leg", "chair/seat"]
    pred = ["chair/back/back_frame", "chair/base/leg", "chair/base"]
    assert segmentation_accuracy(true, pred, 1) == 1.0
    assert segmentation_accuracy(true, pred, 2) == pytest.approx(2 / 3)
    assert segmentation_accuracy(true, pred, 3) == pytest.approx(1 / 3)


# -- reading inputs -------------------------------------------------------------


def test_read_cloud_formats(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.random((40, 3))
    np.save(tmp_path / "a.npy", pts)
    np.savetxt(tmp_path / "b.xyz", np.hstack([pts, rng.random((40, 3))]))  # with normals
    (tmp_path / "c.pts").write_text("40\n" + "\n".join(" ".join(map(str, p)) for p in pts))
    (tmp_path / "d.ply").write_bytes(trimesh.PointCloud(pts).export(file_type="ply"))
    for name in ("a.npy", "b.xyz", "c.pts", "d.ply"):
        assert np.allclose(read_cloud(tmp_path / name), pts, atol=1e-6), name
    trimesh.creation.box((1, 2, 3)).export(tmp_path / "m.obj")
    mesh_points = read_cloud(tmp_path / "m.obj", mesh_samples=500, seed=3)
    assert mesh_points.shape == (500, 3) and np.allclose(np.abs(mesh_points).max(0), [0.5, 1, 1.5])
    assert np.array_equal(mesh_points, read_cloud(tmp_path / "m.obj", mesh_samples=500, seed=3))


@pytest.mark.parametrize(
    "name,content,reason",
    [
        ("nan.npy", np.array([[np.nan, 0, 0]] + [[0.0, 0, i] for i in range(30)]), "NaN"),
        ("few.npy", np.zeros((MIN_POINTS - 1, 3)), f"at least {MIN_POINTS}"),
        ("flat.npy", np.zeros((40, 2)), "(N, 3)"),
        ("bad.ply", b"this is not a ply file", "cannot read"),
        ("bad.xyz", "1 2\n3 4\n", "expected x y z"),
        ("cloud.abc", "1 2 3", "unknown input format"),
    ],
)
def test_bad_inputs_are_refused_naming_the_file(tmp_path, name, content, reason):
    path = tmp_path / name
    if isinstance(content, np.ndarray):
        np.save(path.with_suffix(""), content)  # np.save appends .npy
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    with pytest.raises(CloudError) as info:
        read_cloud(path)
    assert str(path) in str(info.value) and reason in str(info.value)


def test_missing_file_and_bad_arrays():
    with pytest.raises(CloudError, match="no such file"):
        read_cloud("/nonexistent/cloud.npy")
    with pytest.raises(CloudError, match="mine"):
        check_cloud(np.zeros((5, 3, 1)), "mine")


# -- training -------------------------------------------------------------------


def test_point_encoder_overfits_a_handful_of_shapes(vae_run, tmp_path):
    cfg = abs_config(
        vae_run, tmp_path / "fit", epochs=60, batch_size=5, lr=3e-3, noise=0.0, partial=0.0,
        lr_step=100,
    )  # fmt: skip
    rows = train_abstraction(cfg, **QUIET)
    model = load_abstraction(tmp_path / "fit", which="last")
    data = load_split(replace(model.config), model.vae, "train")
    clouds = fixed_input_batch(data, range(len(data.shapes)), cfg.points, False, 0)
    fitted = float(latent_loss(model.encode(clouds), data.targets).mean())
    spread = float(latent_loss(data.targets.mean(0, keepdim=True), data.targets).mean())
    assert rows[-1]["train_loss"] < 0.2 * rows[0]["train_loss"]
    assert fitted < 0.2 * spread  # far better than predicting the mean code


def test_run_folder_and_resume_is_exact(vae_run, tmp_path):
    whole = tmp_path / "whole"
    train_abstraction(abs_config(vae_run, whole, epochs=3, partial=0.5), **QUIET)
    split = tmp_path / "split"
    train_abstraction(abs_config(vae_run, split, epochs=1, partial=0.5), **QUIET)
    with pytest.raises(RunError, match="--resume"):
        train_abstraction(abs_config(vae_run, split, epochs=3, partial=0.5), **QUIET)
    with pytest.raises(RunError, match="points"):
        train_abstraction(abs_config(vae_run, split, epochs=3, points=100), resume=True, **QUIET)
    train_abstraction(abs_config(vae_run, split, epochs=3, partial=0.5), resume=True, **QUIET)
    a = load_abstraction(whole, which="last").encoder.state_dict()
    b = load_abstraction(split, which="last").encoder.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    for name in ("config.json", ABSTRACTION_RUN.best, ABSTRACTION_RUN.last):
        assert (split / name).is_file()
    lines = [(whole / "metrics.csv").read_text(), (split / "metrics.csv").read_text()]
    without_seconds = [
        [line.split(",")[:2] + line.split(",")[3:] for line in t.splitlines()] for t in lines
    ]
    assert without_seconds[0] == without_seconds[1] and len(lines[0].splitlines()) == 4


# -- abstracting ----------------------------------------------------------------


def test_abstraction_labels_are_decoded_leaves_and_outputs_are_repeatable(abs_run, tmp_path):
    model = load_abstraction(abs_run)
    points = box_cloud(random_shape(11), 600, seed=0).points * 2.5 + 1.0  # a raw frame
    np.save(tmp_path / "in.npy", points)
    result, written = abstract_file(model, tmp_path / "in.npy", tmp_path / "a")
    leaves = {p.id for p in result.shape.leaves()}
    assert result.leaf.shape == (600,) and set(result.leaf.tolist()) <= leaves
    lines = (tmp_path / "a" / "in_labels.txt").read_text().splitlines()
    parts = result.shape.parts()
    assert [line.split()[0] for line in lines] == [str(i) for i in result.leaf]
    assert all(parts[int(i)].full_label == lab for i, lab in (ln.split() for ln in lines))
    ply = trimesh.load(tmp_path / "a" / "in_segmentation.ply")
    assert np.allclose(ply.vertices, points, atol=1e-5)
    names = {p.name for p in written}
    assert {"in.json", "in.obj", "in.png", "in_frame.json", "in_labels.txt"} <= names
    again, _ = abstract_file(model, tmp_path / "in.npy", tmp_path / "b")
    for name in ("in.json", "in_labels.txt", "in_segmentation.ply", "in_frame.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    # normalisation: the raw frame abstracts like the dataset frame
    same = abstract_cloud(model, (points - 1.0) / 2.5, "in", seed=0)
    assert np.array_equal(same.leaf, result.leaf)


def test_eval_abstraction_scores_every_method(abs_run, tmp_path):
    result, path = evaluate_abstraction_run(
        abs_run, AbstractionEvalSettings(chamfer_points=256), out=tmp_path / "m.json"
    )
    assert json.loads(path.read_text())["methods"].keys() == set(METHODS)
    for method in METHODS:
        m = result["methods"][method]["metrics"]
        assert m["shapes"] == 2 and 0 <= m["chamfer"] < 2 and 0 <= m["E_H"]
        for d in result["depths"]:
            assert 0 <= m[f"seg_depth_{d}"] <= 1
    assert all("retrieved" in row for row in result["methods"]["retrieval"]["per_shape"])
    table = format_table(result)
    assert "upper_bound" in table and "protocol.retrieval" in table


def test_cli_round_trip(vae_run, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli_abs"
    args = ["train-abstraction", str(vae_run), "--input", "points", "--out", str(out)]
    done = runner.invoke(cli, [*args, "--points", "128", "--epochs", "1", "--no-progress",
                                "--device", "cpu"])  # fmt: skip
    assert done.exit_code == 0, done.output
    assert "done: 1 epochs" in done.output
    cloud = tmp_path / "chair.xyz"
    np.savetxt(cloud, box_cloud(random_shape(5), 300, seed=1).points)
    done = runner.invoke(cli, ["abstract", str(out), str(cloud), "--out", str(tmp_path / "o")])
    assert done.exit_code == 0, done.output
    assert (tmp_path / "o" / "chair.json").is_file()
    done = runner.invoke(cli, ["eval-abstraction", str(out), "--split", "test", "--limit", "1"])
    assert done.exit_code == 0, done.output
    assert "retrieval" in done.output and (out / "metrics.json").is_file()
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((40, 3), np.nan))
    done = runner.invoke(cli, ["abstract", str(out), str(bad), "--out", str(tmp_path / "x")])
    assert done.exit_code == 1
    assert done.output.count("\n") == 1 and str(bad) in done.output and "NaN" in done.output


def test_upper_bound_is_the_autoencoders_own_reconstruction(abs_run, tmp_path):
    from partgraph_model.applications.evaluate import evaluate_reconstruction

    result, _ = evaluate_abstraction_run(
        abs_run, AbstractionEvalSettings(chamfer_points=64), out=tmp_path / "m.json"
    )
    model = load_abstraction(abs_run)
    shapes = load_split(model.config, model.vae, "test").shapes
    summary, _ = evaluate_reconstruction(model.vae, shapes)
    upper = result["methods"]["upper_bound"]["metrics"]
    for key in ("E_P", "E_H", "E_R"):
        assert upper[key] == pytest.approx(summary[key])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_pointnet2_on_cuda_matches_cpu():
    from partgraph_model.network.pointnet2 import PointNet2Config, PointNet2Encoder

    torch.manual_seed(0)
    encoder = PointNet2Encoder(PointNet2Config.from_dict({**ENCODER, "out": 8}))
    clouds = torch.rand(3, 500, 3) * 2 - 1
    on_cpu = encoder(clouds)
    on_gpu = encoder.cuda()(clouds.cuda()).cpu()
    assert torch.allclose(on_cpu, on_gpu, atol=1e-4)
