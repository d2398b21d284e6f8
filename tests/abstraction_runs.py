"""The box auto-encoder run the abstraction tests train encoders against (a fixture)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from partgraph_model.data import load_shapes
from partgraph_model.network.model import ModelConfig
from partgraph_model.runs.checkpoint import load_run_model, save_checkpoint
from partgraph_model.runs.train import TrainConfig, train
from partgraph_model.runs.train_abstraction import latent_means
from partgraph_model.testing.synthetic import write_random_dataset

QUIET = {"log": lambda _: None}


@pytest.fixture(scope="session")
def vae_run(tmp_path_factory) -> Path:
    """A tiny box auto-encoder with its latent axes widened (:func:`widen_latent`)."""
    root = tmp_path_factory.mktemp("abs")
    write_random_dataset(root / "ds", splits={"train": 5, "val": 2, "test": 2}, seed=1)
    cfg = TrainConfig(
        dataset=str(root / "ds"), category="Chair", out=str(root / "trained"), epochs=2,
        batch_size=3, model=ModelConfig(feature=16, hidden=16, latent=8, variational=False),
        seed=3,
    )  # fmt: skip
    train(cfg, progress=False, **QUIET)
    run = root / "vae"
    run.mkdir()
    shutil.copy(root / "trained" / "config.json", run / "config.json")
    model = load_run_model(root / "trained")
    shapes = load_shapes(root / "ds", "Chair", "train", model.semantics)
    save_checkpoint(run / "best.pt", widen_latent(model, latent_means(model, shapes), 100.0))
    return run


@torch.no_grad()
def widen_latent(model, codes: torch.Tensor, factor: float):
    """A VAE trained for seconds codes every shape nearly alike (spread ~1e-4), too alike
    for a test to tell fitting from predicting the mean. This maps its codes to
    ``factor * (mu - mean)`` and its decoder's input back, so d(e(S)) is unchanged while
    the targets differ by O(1)."""
    mean = codes.mean(0)
    mu, hidden = model.latent_encoder.mu, model.latent_decoder.hidden
    hidden.bias += hidden.weight @ mean
    hidden.weight /= factor
    mu.bias.copy_(factor * (mu.bias - mean))
    mu.weight *= factor
    return model
