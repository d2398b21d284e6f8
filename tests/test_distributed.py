"""Data-parallel training (partgraph_model.runs.distributed): 2 CPU ranks (Gloo on
127.0.0.1, spawned as torchrun would) train the weights one process trains, resume on
another rank count, write only from rank 0, and stop with a clear error when a rank dies
or hangs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from partgraph_model.network.model import ModelConfig
from partgraph_model.network.part_autoencoder import PartAEConfig
from partgraph_model.runs.distributed import Ranks
from partgraph_model.runs.pretrain_parts import PretrainConfig
from partgraph_model.runs.train import TrainConfig
from partgraph_model.runs.train_abstraction import AbstractionConfig
from partgraph_model.testing.distributed import fail_in_first_step, run_ranks, train_all
from partgraph_model.testing.synthetic import write_random_dataset
from partgraph_model.testing.toy_clouds import make_toy_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

KINDS = {  # kind: (folder suffix, last checkpoint, its weights' key)
    "train": ("train", "last.pt", "model"),
    "pretrain-parts": ("parts", "checkpoint_last.pt", "model"),
    "train-abstraction": ("abs", "abstraction_last.pt", "encoder"),
}
ENCODER = {
    "layers": [{"centres": 16, "radius": 0.3, "neighbours": 8, "widths": [16, 32]}],
    "global_widths": [32],
    "head_hidden": 32,
}
PARTS = PartAEConfig(feat_size=16, num_points=128, pointnet_widths=(16, 32), decoder_hidden=32)


def configs(root: Path, tag: str, epochs: int, vae_run: Path) -> dict:
    """The three runs of folder prefix ``tag``. Batch sizes leave unequal and empty
    slices on 2 ranks (7 train shapes in batches of 3: the last batch has one shape)."""
    return {
        "train": TrainConfig(
            dataset=str(root / "ds"), category="Chair", out=str(root / f"{tag}_train"),
            epochs=epochs, batch_size=3, model=ModelConfig(feature=16, hidden=16, latent=8),
            seed=3, device="cpu",
        ),
        "pretrain-parts": PretrainConfig(
            dataset=str(root / "toy"), category="Chair", out=str(root / f"{tag}_parts"),
            epochs=epochs, batch_size=7, lr=3e-3, device="cpu", model=PARTS.to_dict(),
        ),
        "train-abstraction": AbstractionConfig(
            run=str(vae_run), out=str(root / f"{tag}_abs"), points=96, epochs=epochs,
            batch_size=3, encoder=ENCODER, device="cpu", seed=4,
        ),
    }  # fmt: skip


def jobs(cfgs: dict, resume: bool = False) -> list:
    return [(kind, cfg, resume) for kind, cfg in cfgs.items()]


def weights(root: Path, tag: str, kind: str) -> dict[str, torch.Tensor]:
    suffix, name, key = KINDS[kind]
    return torch.load(root / f"{tag}_{suffix}" / name, weights_only=True)[key]


def assert_close(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=1e-4, atol=1e-6, msg=name)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """Weights by (tag, kind) of the runs: ``ref`` 2 epochs on one process; ``one1`` and
    ``two1`` the first epoch on one process and on 2 ranks; ``one`` and ``two`` the same
    runs resumed to 2 epochs on 2 ranks and on one process. The abstraction runs map
    into the latent space of one more (1-epoch) VAE run."""
    root = tmp_path_factory.mktemp("ddp")
    write_random_dataset(root / "ds", splits={"train": 7, "val": 3, "test": 1}, seed=1)
    make_toy_dataset(root / "toy", num_train=3, num_val=1, seed=3, num_points=128)
    vae = root / "vae_train"
    train_all([("train", configs(root, "vae", 1, vae)["train"], False)])
    train_all(jobs(configs(root, "ref", 2, vae)) + jobs(configs(root, "one", 1, vae)))
    out = {("one1", kind): weights(root, "one", kind) for kind in KINDS}
    work = jobs(configs(root, "two", 1, vae)) + jobs(configs(root, "one", 2, vae), resume=True)
    outcomes = run_ranks(2, train_all, (work,))
    assert [(o.exitcode, o.error) for o in outcomes] == [(0, None), (0, None)]
    out.update({("two1", kind): weights(root, "two", kind) for kind in KINDS})
    train_all(jobs(configs(root, "two", 2, vae), resume=True))
    for tag in ("ref", "one", "two"):
        out.update({(tag, kind): weights(root, tag, kind) for kind in KINDS})
    out["root"] = root
    return out


@pytest.mark.parametrize("kind", list(KINDS))
def test_two_ranks_train_the_weights_of_one_process(runs, kind):
    """The same seed and global batch: the same weights after an epoch, to float
    rounding (train: its batches leave one rank an empty slice)."""
    assert_close(runs["two1", kind], runs["one1", kind])


@pytest.mark.parametrize("kind", list(KINDS))
def test_a_run_resumes_on_another_rank_count(runs, kind):
    """1 -> 2 ranks and 2 -> 1 ranks end where one process ends (and the second epoch
    moved the weights)."""
    ref, one1 = runs["ref", kind], runs["one1", kind]
    assert not all(torch.equal(ref[name], one1[name]) for name in ref)
    assert_close(runs["one", kind], ref)
    assert_close(runs["two", kind], ref)


def test_only_rank_0_writes(runs):
    root = runs["root"]
    names = sorted(p.name for p in (root / "two_train").iterdir())
    assert names == sorted(p.name for p in (root / "ref_train").iterdir())
    assert not any(p.name.startswith(".tmp") for p in root.rglob("*"))


@pytest.mark.parametrize("how, timeout", [("die", 20), ("hang", 2)])
def test_a_rank_that_stops_makes_the_other_fail_clearly(tmp_path, how, timeout):
    """Rank 1 dies (rank 0 learns at once, long before the timeout) or hangs (rank 0
    gives up after the timeout, before rank 1 wakes); rank 0 exits 1 with a message naming
    itself, the collective and the timeout, and writes no checkpoint."""
    write_random_dataset(tmp_path / "ds", splits={"train": 4, "val": 1, "test": 1}, seed=1)
    cfg = TrainConfig(
        dataset=str(tmp_path / "ds"), category="Chair", out=str(tmp_path / "run"), epochs=1,
        batch_size=4, model=ModelConfig(feature=8, hidden=8, latent=4), device="cpu",
    )  # fmt: skip
    outcomes = run_ranks(2, fail_in_first_step, (cfg, 1, how), collective_timeout_s=timeout)
    first, second = outcomes
    assert second.error is None and second.exitcode == (3 if how == "die" else 4)
    assert first.exitcode == 1
    assert first.error.startswith("DistributedError: rank 0 of 2: summing gradients failed")
    assert f"did not answer within {timeout} s" in first.error
    if how == "die":
        assert first.seconds < second.seconds + timeout / 2
    else:
        assert first.seconds < second.seconds  # the timeout, not rank 1's end
    assert not (tmp_path / "run" / "last.pt").exists()


def test_global_batches_are_split_into_disjoint_slices():
    for count in range(0, 9):
        for world in (1, 2, 3, 5):
            parts = [Ranks(rank, world).part(list(range(count))) for rank in range(world)]
            assert [i for part in parts for i in part] == list(range(count))
            assert max(map(len, parts)) - min(map(len, parts)) <= 1
