"""The point-cloud hierarchical VAE: frozen part encoder, chamfer geometry, cloud boxes,
sampled clouds."""

import json

import numpy as np
import pytest
import torch

from partgraph.geometry.rotation import quaternion_to_matrix as quaternion_to_rotation
from partgraph.hierarchy import MAX_CHILDREN
from partgraph.io.structurenet import geo_dir, write_points_npz
from partgraph_model.applications.sample import write_shapes
from partgraph_model.data import ShapeDataset, collate, find_semantics
from partgraph_model.network.losses import LossWeights
from partgraph_model.network.model import ModelConfig
from partgraph_model.network.part_autoencoder import PartAEConfig, PartAutoencoder
from partgraph_model.ops.rotation import matrix_to_quaternion as rotations_to_quaternions
from partgraph_model.parts.cloud import cloud_dataset, cloud_model_config, new_cloud_model
from partgraph_model.parts.cloud_data import PointCloudDataError
from partgraph_model.parts.cloud_model import cloud_boxes, with_features
from partgraph_model.parts.registry import GEOMETRIES
from partgraph_model.testing.toy_clouds import make_toy_dataset, sample_box_surfaces

POINTS = 128


def tiny_model(semantics, num_points=POINTS, **kw):
    torch.manual_seed(0)
    ae = PartAutoencoder(
        PartAEConfig(
            feat_size=32, num_points=num_points, pointnet_widths=(16, 32), decoder_hidden=64
        )
    )
    sizes = ModelConfig.from_semantics(semantics, feature=32, hidden=32, latent=16)
    config = cloud_model_config(sizes, ae, match_points=64, **kw)
    return new_cloud_model(config, ae), ae


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = make_toy_dataset(
        tmp_path_factory.mktemp("toy"), num_train=3, num_val=1, seed=5, num_points=POINTS
    )
    semantics = find_semantics(root, "Chair")
    data = ShapeDataset.from_split(root, "Chair", "train", semantics)
    return root, semantics, cloud_dataset(data, root, POINTS)


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


def test_cloud_boxes_recover_a_box_and_pass_gradients():
    rng = np.random.default_rng(0)
    size = np.array([0.9, 0.4, 0.1])
    rot, center = random_rotation(rng), np.array([0.3, -0.2, 0.5])
    local = sample_box_surfaces([(np.zeros(3), size)], 2000, rng)
    pts = torch.tensor(local @ rot.T + center, requires_grad=True)
    box = cloud_boxes(pts[None])[0]
    np.testing.assert_allclose(box[3:6].detach().numpy(), size, atol=0.02)
    np.testing.assert_allclose(box[:3].detach().numpy(), center, atol=0.01)
    got = quaternion_to_rotation(box[6:].detach().numpy())
    # Axes agree up to sign with the true ones (ordered by decreasing extent).
    np.testing.assert_allclose(np.abs(got.T @ rot), np.eye(3), atol=0.02)
    box[3:6].sum().backward()
    assert pts.grad is not None and pts.grad.abs().sum() > 0
    # A decoder's few stray points (0.5% here) do not change the box.
    stray = np.concatenate([local, rng.uniform(-3, 3, size=(10, 3))]) @ rot.T + center
    robust = cloud_boxes(torch.tensor(stray)[None])[0].numpy()
    np.testing.assert_allclose(robust[3:6], size, atol=0.03)


def test_rotations_to_quaternions_round_trip():
    rng = np.random.default_rng(1)
    rots = np.stack([random_rotation(rng) for _ in range(50)] + [np.diag([1.0, -1, -1])])
    quats = rotations_to_quaternions(torch.tensor(rots)).numpy()
    assert np.all(quats[:, 0] >= 0)
    back = np.stack([quaternion_to_rotation(q) for q in quats])
    np.testing.assert_allclose(back, rots, atol=1e-10)


def test_frozen_part_encoder_stays_frozen_and_losses_fall(toy):
    _, semantics, data = toy
    model, ae = tiny_model(semantics)
    assert not any(p.requires_grad for p in model.geometry_encoder.parameters())
    torch.testing.assert_close(model.geometry_encoder.encoder.state_dict(), ae.encoder.state_dict())
    before = {k: v.clone() for k, v in model.geometry_encoder.state_dict().items()}
    decoder_before = {k: v.clone() for k, v in model.geometry_decoder.state_dict().items()}
    model.train()
    assert not model.geometry_encoder.encoder.training
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=4e-3)
    weights, batch, history = LossWeights(), data.batch(range(len(data))), []
    for _ in range(12):
        losses = model.losses(batch, eps=torch.zeros(len(data), 16))
        loss = weights.total(losses)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        history.append((float(loss.detach()), float(losses["box"].detach().mean())))
    assert history[-1][0] < 0.6 * history[0][0], history
    assert history[-1][1] < history[0][1], history  # the chamfer geometry term itself
    assert all(torch.equal(v, before[k]) for k, v in model.geometry_encoder.state_dict().items())
    assert any(
        not torch.equal(v, decoder_before[k])
        for k, v in model.geometry_decoder.state_dict().items()
    )


def test_batched_losses_equal_per_shape_losses(toy):
    _, semantics, data = toy
    model, _ = tiny_model(semantics)
    eps = torch.zeros(len(data), 16)
    with torch.no_grad():
        batched = model.losses(collate(data.arrays[:2]), eps=eps[:2])
        single = [model.losses(collate([a]), eps=eps[:1]) for a in data.arrays[:2]]
    for name, value in batched.items():
        want = torch.cat([s[name] for s in single])
        torch.testing.assert_close(value, want, rtol=1e-4, atol=1e-6, msg=name)


def test_cached_part_features_equal_the_encoder(toy):
    _, semantics, data = toy
    model, _ = tiny_model(semantics)
    cached = [with_features(a, model.geometry_encoder) for a in data.arrays]
    assert cached[0].geometry.shape == (len(cached[0].labels), 3 * POINTS + 32)
    eps = torch.zeros(len(data), 16)
    with torch.no_grad():
        mu_plain, _ = model.encode_batch(collate(data.arrays))
        mu_cached, _ = model.encode_batch(collate(cached))
        plain = model.losses(collate(data.arrays), eps=eps)
        fast = model.losses(collate(cached), eps=eps)
    torch.testing.assert_close(mu_cached, mu_plain, rtol=1e-5, atol=1e-6)
    for name in plain:
        torch.testing.assert_close(fast[name], plain[name], rtol=1e-4, atol=1e-6, msg=name)


def test_sampled_clouds_have_all_points_and_valid_labels(toy, tmp_path):
    _, semantics, _ = toy
    model, _ = tiny_model(semantics, num_points=1000)
    model.config.max_depth = 2
    with torch.no_grad():  # force deep, full trees out of an untrained decoder
        model.leaf_classifier.out.bias.fill_(-30.0)
        model.child_decoder.exists.bias.fill_(30.0)
    shapes = model.decode(torch.randn(2, 16, generator=torch.Generator().manual_seed(0)))
    assert sum(len(s.parts()) for s in shapes) > 10
    for shape in shapes:
        for part in shape.parts():
            assert part.points.shape == (1000, 3) and np.isfinite(part.points).all()
            assert part.full_label in semantics
            assert len(part.children) <= MAX_CHILDREN
            for child in part.children:
                assert child.full_label in semantics.children_of(part.full_label)
            for edge in part.edges:
                assert 0 <= edge.part_a < len(part.children) > edge.part_b >= 0
        shape.validate(max_children=MAX_CHILDREN, require_boxes=True)
    files = write_shapes(GEOMETRIES["pc"], shapes[:1], tmp_path, "ply", preview=False)
    assert [f.name for f in files] == [
        "sample_0000.json",
        "sample_0000.ply",
        "sample_0000_points.ply",
    ]
    tree = json.loads(files[0].read_text())
    assert len(tree["geo"]) == 1000 and len(tree["children"][0]["geo"]) == 1000
    header = files[2].read_bytes()[:400].decode("ascii", "replace")
    leaves = len(shapes[0].leaves())
    assert f"element vertex {1000 * leaves}" in header and "red" in header


def test_clouds_that_do_not_fit_fail_naming_the_shape(toy, tmp_path):
    import shutil

    root, semantics, _ = toy
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    write_points_npz(geo_dir(bad, "Chair") / "1001.npz", np.zeros((13, 64, 3)))
    data = ShapeDataset.from_split(bad, "Chair", "train", semantics)
    with pytest.raises(PointCloudDataError, match="shape 1001: clouds have 64 points"):
        cloud_dataset(data, bad, POINTS)
    with pytest.raises(ValueError, match="feature size"):
        ae = PartAutoencoder(PartAEConfig(feat_size=8, num_points=POINTS))
        sizes = ModelConfig.from_semantics(semantics, feature=16)
        new_cloud_model(cloud_model_config(sizes, ae), ae)


def test_cli_pretrain_train_pc_sample_interpolate(toy, tmp_path):
    from click.testing import CliRunner

    from cli.main import cli

    root = toy[0]
    runner = CliRunner()

    def run(*args):
        result = runner.invoke(cli, [str(a) for a in args])
        assert result.exit_code == 0, result.output
        return result.output

    run(
        "pretrain-parts",
        root,
        "--category",
        "Chair",
        "--out",
        tmp_path / "ae",
        "--epochs",
        1,
        "--feat-size",
        32,
        "--decoder-hidden",
        64,
        "--pointnet-widths",
        "16,32",
        "--num-points",
        POINTS,
        "--device",
        "cpu",
        "--no-progress",
    )
    train = [
        "train",
        root,
        "--category",
        "Chair",
        "--out",
        tmp_path / "run",
        "--epochs",
        1,
        "--batch-size",
        4,
        "--feature-size",
        32,
        "--latent-size",
        16,
        "--device",
        "cpu",
        "--no-progress",
        "--geometry",
        "pc",
    ]
    missing = runner.invoke(cli, [str(a) for a in train])
    assert missing.exit_code != 0 and "--part-encoder" in missing.output
    run(*train, "--part-encoder", tmp_path / "ae")
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["train"]["geometry"] == "pc"
    assert config["model"]["extra"]["pc"]["part_ae"]["num_points"] == POINTS

    run("sample", tmp_path / "run", "-n", 2, "--out", tmp_path / "samples", "--device", "cpu")
    for name in ("sample_0000", "sample_0001"):
        tree = json.loads((tmp_path / "samples" / f"{name}.json").read_text())
        assert len(tree["geo"]) == POINTS
        assert (tmp_path / "samples" / f"{name}_points.ply").is_file()
    assert (tmp_path / "samples" / "preview.png").is_file()

    run(
        "eval",
        tmp_path / "run",
        "--split",
        "val",
        "--generate",
        2,
        "--points",
        64,
        "--device",
        "cpu",
        "--no-progress",
    )
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert np.isfinite(metrics["reconstruction"]["metrics"]["E_P"])
    assert "clouds" in metrics["reconstruction"]["protocol"]["geometry"]
    assert "mmd_cd" in metrics["generation"]["metrics"]

    hier = root / "chair_hier"
    run(
        "interpolate",
        tmp_path / "run",
        hier / "1000.json",
        hier / "1001.json",
        "--steps",
        2,
        "--out",
        tmp_path / "interp",
        "--device",
        "cpu",
    )
    assert len(json.loads((tmp_path / "interp" / "step_01.json").read_text())["geo"]) == POINTS
    outside = tmp_path / "lone.json"
    outside.write_text((hier / "1000.json").read_text())
    bad = runner.invoke(
        cli,
        [
            "reconstruct",
            str(tmp_path / "run"),
            str(outside),
            "--out",
            str(tmp_path / "recon"),
            "--device",
            "cpu",
        ],
    )
    assert bad.exit_code != 0 and "needs the part clouds" in bad.output


def test_pc_training_resumes_exactly(toy, tmp_path):
    from partgraph_model.runs.checkpoint import load_checkpoint
    from partgraph_model.runs.pretrain_parts import (
        PretrainConfig,
        load_part_autoencoder,
        pretrain,
    )
    from partgraph_model.runs.train import TrainConfig, train

    root = toy[0]
    ae = PartAEConfig(
        feat_size=32, num_points=POINTS, pointnet_widths=(16, 32), decoder_hidden=64
    ).to_dict()
    pretrain(
        PretrainConfig(
            dataset=str(root),
            category="Chair",
            out=str(tmp_path / "ae"),
            epochs=1,
            device="cpu",
            model=ae,
        )
    )

    def cfg(out, epochs):
        return TrainConfig(
            dataset=str(root),
            category="Chair",
            out=str(tmp_path / out),
            epochs=epochs,
            batch_size=2,
            model=ModelConfig(feature=32, hidden=32, latent=16),
            device="cpu",
            geometry="pc",
            geometry_options={"part_encoder": str(tmp_path / "ae")},
        )

    quiet = {"progress": False, "log": lambda _: None}
    train(cfg("full", 2), **quiet)
    train(cfg("split", 1), **quiet)
    train(cfg("split", 2), resume=True, **quiet)
    full = load_checkpoint(tmp_path / "full" / "last.pt")["model"]
    split = load_checkpoint(tmp_path / "split" / "last.pt")["model"]
    assert full.keys() == split.keys()
    assert all(torch.equal(full[k], split[k]) for k in full)
    # After two epochs the part encoder is still exactly the pre-trained one.
    pretrained = load_part_autoencoder(tmp_path / "ae").encoder.state_dict()
    assert pretrained and all(
        torch.equal(full[f"geometry_encoder.encoder.{k}"], v) for k, v in pretrained.items()
    )
