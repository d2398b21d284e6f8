"""The part point-cloud autoencoder: chamfer, normalisation, pre-training, checkpoints."""

import json
import pickle

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from cli.main import cli
from partgraph.io.structurenet import geo_dir, split_list_path, write_points_npz
from partgraph_model.network.part_autoencoder import (
    PartAEConfig,
    PartAutoencoder,
    freeze,
    normalize_clouds,
    reconstruction_losses,
)
from partgraph_model.ops.nearest import chamfer as squared_chamfer
from partgraph_model.parts.cloud_data import PointCloudDataError
from partgraph_model.runs.folder import PART_RUN, CheckpointError, load_checkpoint_file
from partgraph_model.runs.pretrain_parts import (
    PretrainConfig,
    collect_part_clouds,
    load_part_autoencoder,
    pretrain,
)
from partgraph_model.testing.toy_clouds import make_toy_dataset

POINTS = 256  # fewer than the real 1000 so training tests stay fast
TINY = PartAEConfig(
    feat_size=16, num_points=POINTS, pointnet_widths=(16, 32), decoder_hidden=32
).to_dict()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_toy_dataset(
        tmp_path_factory.mktemp("toy"), num_train=4, num_val=2, seed=3, num_points=POINTS
    )


@pytest.fixture(scope="module")
def fixture_dataset(tmp_path_factory):
    """Part clouds of procedural fixture chairs (partgraph.fixtures meshes, sampled with
    partgraph.geometry.sampling), written in the StructureNet layout; no boxes needed."""
    from partgraph.fixtures.generate import generate
    from partgraph.geometry.sampling import sample_shape
    from partgraph.io.partnet import read_partnet_shape
    from partgraph.io.structurenet import write_shape, write_split_list

    tmp = tmp_path_factory.mktemp("fixtures")
    root = tmp / "dataset"
    names = []
    for folder in generate(tmp / "partnet", 3, seed=0, categories=["Chair"]):
        shape = read_partnet_shape(folder)
        for part, points in zip(shape.parts(), sample_shape(shape, POINTS, 0), strict=True):
            part.points = points
        write_shape(root, "Chair", shape)
        names.append(shape.anno_id)
    for clean in (True, False):
        write_split_list(split_list_path(root, "Chair", "train", clean), names[:2])
        write_split_list(split_list_path(root, "Chair", "val", clean), names[2:])
    return root


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return float(d.min(1).mean() + d.min(0).mean())


def config(dataset, out, **kw) -> PretrainConfig:
    args = dict(
        dataset=str(dataset),
        category="Chair",
        out=str(out),
        epochs=4,
        batch_size=16,
        lr=3e-3,
        device="cpu",
        model=TINY,
    )
    args.update(kw)
    return PretrainConfig(**args)


# ---------------------------------------------------------------------------
# chamfer and normalisation


def test_chamfer_matches_brute_force_and_its_gradient():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 50, 3)), rng.normal(size=(3, 70, 3))
    got = squared_chamfer(torch.tensor(a), torch.tensor(b))
    assert got.shape == (3,)
    want = [brute_chamfer(x, y) for x, y in zip(a, b, strict=True)]
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-10)
    # The gradient equals that of the straightforward (B, N, M) formula.
    ta = torch.tensor(a, requires_grad=True)
    squared_chamfer(ta, torch.tensor(b)).sum().backward()
    tb = torch.tensor(a, requires_grad=True)
    d = (tb[:, :, None] - torch.tensor(b)[:, None]).square().sum(-1)
    (d.min(2).values.mean(1) + d.min(1).values.mean(1)).sum().backward()
    np.testing.assert_allclose(ta.grad.numpy(), tb.grad.numpy(), rtol=1e-10, atol=1e-12)
    assert float(squared_chamfer(ta[:1].detach(), ta[:1].detach())) == 0.0


def test_pairwise_chamfer_is_the_cost_matrix():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 30, 3)), rng.normal(size=(4, 20, 3))
    got = squared_chamfer(torch.tensor(a)[:, None], torch.tensor(b)[None]).numpy()
    want = [[brute_chamfer(x, y) for y in b] for x in a]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    with pytest.raises(ValueError, match="batch sizes differ"):
        squared_chamfer(torch.zeros(2, 5, 3), torch.zeros(3, 5, 3))


def test_normalize_clouds_unit_sphere_and_degenerate_cloud():
    rng = np.random.default_rng(2)
    pts = torch.tensor(rng.normal(size=(2, 100, 3)) * [[[0.1]], [[5.0]]] + 3.0)
    normed, center, scale = normalize_clouds(pts)
    np.testing.assert_allclose(normed.mean(1).numpy(), 0, atol=1e-12)
    np.testing.assert_allclose(normed.norm(dim=-1).max(1).values.numpy(), 1, rtol=1e-12)
    np.testing.assert_allclose((normed * scale[:, None] + center[:, None]).numpy(), pts.numpy())
    point = torch.ones(1, 10, 3)
    assert torch.isfinite(normalize_clouds(point)[0]).all()


# ---------------------------------------------------------------------------
# the autoencoder


def test_autoencoder_shapes_and_batch_independence():
    torch.manual_seed(0)
    model = PartAutoencoder(PartAEConfig.from_dict(TINY)).double()
    clouds = torch.randn(5, POINTS, 3, dtype=torch.float64)
    feat = model.encoder(clouds)
    assert feat.shape == (5, 16)
    out = model.decoder(feat)
    assert out.normalised.shape == (5, POINTS, 3) and out.points.shape == (5, POINTS, 3)
    assert out.center.shape == (5, 3) and out.scale.shape == (5, 1)
    # No batch statistics: one part alone gives the same feature as inside a batch.
    torch.testing.assert_close(model.encoder(clouds[2:3]), feat[2:3])
    losses = reconstruction_losses(out, clouds)
    assert set(losses) == {"total", "chamfer", "center", "scale", "world_chamfer"}
    assert set(reconstruction_losses(out, clouds, world=False)) == {
        "total",
        "chamfer",
        "center",
        "scale",
    }
    assert all(v.shape == (5,) for v in losses.values())


def test_frozen_encoder_stays_frozen_while_the_rest_trains():
    torch.manual_seed(0)
    model = PartAutoencoder(PartAEConfig.from_dict(TINY))
    freeze(model.encoder)
    before_enc = {k: v.clone() for k, v in model.encoder.state_dict().items()}
    before_dec = {k: v.clone() for k, v in model.decoder.state_dict().items()}
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    clouds = torch.randn(8, POINTS, 3)
    for _ in range(3):
        loss = reconstruction_losses(model(clouds), clouds)["total"].mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    for k, v in model.encoder.state_dict().items():
        assert torch.equal(v, before_enc[k]), k
    assert any(not torch.equal(v, before_dec[k]) for k, v in model.decoder.state_dict().items())
    assert all(p.grad is None for p in model.encoder.parameters())


# ---------------------------------------------------------------------------
# data


def test_collect_part_clouds(dataset):
    clouds = collect_part_clouds(dataset, "Chair", "train", parts="all")
    assert clouds.points.shape == (4 * 13, POINTS, 3) and clouds.points.dtype == np.float32
    assert clouds.sources[:2] == [("1000", 0), ("1000", 1)]
    leaves = collect_part_clouds(dataset, "Chair", "train", parts="leaves")
    assert len(leaves) == 4 * 6  # back, seat, four legs


def test_bad_data_fails_naming_the_shape(dataset, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(dataset, bad)
    write_points_npz(geo_dir(bad, "Chair") / "1001.npz", np.zeros((3, POINTS, 3)))
    with pytest.raises(PointCloudDataError, match="shape 1001: npz has 3 rows for 13 nodes"):
        collect_part_clouds(bad, "Chair", "train")
    nan = np.zeros((13, POINTS, 3))
    nan[5, 7] = np.nan
    write_points_npz(geo_dir(bad, "Chair") / "1001.npz", nan)
    with pytest.raises(PointCloudDataError, match="shape 1001, part 5 .*non-finite"):
        collect_part_clouds(bad, "Chair", "train")
    with pytest.raises(PointCloudDataError, match="lists no shapes"):
        collect_part_clouds(dataset, "Chair", "test")
    (geo_dir(bad, "Chair") / "1001.npz").unlink()
    with pytest.raises(PointCloudDataError, match="shape 1001"):
        pretrain(config(bad, tmp_path / "run"))


# ---------------------------------------------------------------------------
# pre-training


def test_pretraining_reconstructs_fixture_parts_and_checkpoints_load(fixture_dataset, tmp_path):
    dataset, run = fixture_dataset, tmp_path / "run"
    results = pretrain(config(dataset, run, epochs=6))
    first, last = results[0].train["chamfer"], results[-1].train["chamfer"]
    assert last < 0.5 * first, (first, last)
    assert results[-1].val["chamfer"] < results[0].val["chamfer"]
    assert results[-1].val["world_chamfer"] < results[0].val["world_chamfer"]
    assert {p.name for p in run.iterdir()} == {
        "config.json",
        "metrics.csv",
        "checkpoint_last.pt",
        "checkpoint_best.pt",
    }
    assert json.loads((run / "config.json").read_text())["model"]["feat_size"] == 16
    assert len((run / "metrics.csv").read_text().splitlines()) == 7

    model = load_part_autoencoder(run, which="last")
    clouds = torch.from_numpy(collect_part_clouds(dataset, "Chair", "val").points)
    with torch.no_grad():
        val = reconstruction_losses(model(clouds), clouds)["total"].mean()
    assert float(val) == pytest.approx(results[-1].val["total"], rel=1e-5)


def test_resume_equals_an_uninterrupted_run_and_is_deterministic(dataset, tmp_path):
    pretrain(config(dataset, tmp_path / "full", epochs=3))
    pretrain(config(dataset, tmp_path / "split", epochs=1))
    resumed = pretrain(config(dataset, tmp_path / "split", epochs=3), resume=True)
    assert [r.epoch for r in resumed] == [1, 2]
    full = load_checkpoint_file(tmp_path / "full" / "checkpoint_last.pt", PART_RUN)["model"]
    split = load_checkpoint_file(tmp_path / "split" / "checkpoint_last.pt", PART_RUN)["model"]
    assert all(torch.equal(full[k], split[k]) for k in full)
    rows = [(tmp_path / r / "metrics.csv").read_text().splitlines() for r in ("full", "split")]
    assert len(rows[0]) == len(rows[1]) == 4
    assert [r.split(",")[3:] for r in rows[0]] == [r.split(",")[3:] for r in rows[1]]
    with pytest.raises(CheckpointError, match="different configuration.*lr"):
        pretrain(config(dataset, tmp_path / "split", epochs=4, lr=1e-2), resume=True)


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_bad_checkpoints_fail_clearly(tmp_path):
    with pytest.raises(CheckpointError, match="no part autoencoder checkpoint"):
        load_part_autoencoder(tmp_path)
    (tmp_path / "checkpoint_best.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot load"):
        load_part_autoencoder(tmp_path)
    with open(tmp_path / "checkpoint_best.pt", "wb") as f:
        torch.save({"x": _Evil()}, f, pickle_module=pickle)
    with pytest.raises(CheckpointError, match="cannot load"):
        load_part_autoencoder(tmp_path)
    torch.save({"format": "something else"}, tmp_path / "checkpoint_best.pt")
    with pytest.raises(CheckpointError, match="not a part autoencoder"):
        load_part_autoencoder(tmp_path)


def test_cli_pretrain_parts(dataset, tmp_path):
    run = tmp_path / "run"
    args = [
        "pretrain-parts",
        str(dataset),
        "--category",
        "Chair",
        "--out",
        str(run),
        "--epochs",
        "1",
        "--feat-size",
        "16",
        "--decoder-hidden",
        "32",
        "--num-points",
        "256",
        "--pointnet-widths",
        "16,32",
        "--batch-size",
        "32",
        "--device",
        "cpu",
        "--no-progress",
    ]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.splitlines()[-1])["epoch"] == 0
    assert (run / "checkpoint_best.pt").is_file()
    bad = CliRunner().invoke(cli, [*args[:2], "--category", "Table", "--out", str(run)])
    assert bad.exit_code != 0 and "table_hier" in bad.output
    assert split_list_path(dataset, "Chair", "train", True).is_file()
