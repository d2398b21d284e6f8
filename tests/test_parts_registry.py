"""The part-geometry registry: kinds by name and by checkpoint config, their options, and
what older run folders and checkpoints still give."""

from __future__ import annotations

import json

import pytest
import torch

from partgraph.errors import PartgraphError
from partgraph.io.semantics import bundled_semantics
from partgraph_model.network.model import ModelConfig, StructureNetVAE
from partgraph_model.parts.base import GeometryError
from partgraph_model.parts.registry import GEOMETRIES, geometry_named, geometry_of
from partgraph_model.runs.checkpoint import load_model, save_checkpoint
from partgraph_model.runs.train import TrainConfig

SEM = bundled_semantics("Chair")


def test_kinds_by_name_and_by_config():
    assert list(GEOMETRIES) == ["box", "pc"]
    box = ModelConfig.from_semantics(SEM, feature=8, hidden=8, latent=4)
    assert geometry_of(box) is GEOMETRIES["box"]  # no "geometry" key: a box model
    assert geometry_of(StructureNetVAE(box)) is GEOMETRIES["box"]
    pc = ModelConfig.from_semantics(SEM, extra={"geometry": "pc"})
    assert geometry_of(pc) is GEOMETRIES["pc"]
    with pytest.raises(GeometryError, match=r"'mesh'.*\('box', 'pc'\)"):
        geometry_named("mesh")
    assert issubclass(GeometryError, PartgraphError)


def test_options_are_checked_by_their_geometry():
    assert geometry_named("box").check_options({}) == {}
    with pytest.raises(GeometryError, match="takes no options"):
        geometry_named("box").check_options({"match_points": 64})
    pc = geometry_named("pc")
    with pytest.raises(GeometryError, match="needs --part-encoder"):
        pc.check_options({"match_points": 64})
    with pytest.raises(GeometryError, match="unknown options"):
        pc.check_options({"part_encoder": "ae", "colour": 1})
    full = pc.check_options({"part_encoder": "ae", "match_points": 64})
    assert full == {
        "part_encoder": "ae",
        "match_points": 64,
        "loss_points": None,
        "freeze_decoder": False,
    }


def test_a_flat_config_of_an_older_run_still_reads():
    old = {
        "dataset": "d", "category": "Chair", "out": "o", "epochs": 3, "feature": 32,
        "hidden": 16, "latent": 8, "variational": False, "max_depth": 5, "geometry": "pc",
        "part_encoder": "/runs/ae", "pc_match_points": 64, "pc_loss_points": None,
        "freeze_part_decoder": True,
    }  # fmt: skip
    cfg = TrainConfig.from_dict(old)
    assert (cfg.model.feature, cfg.model.hidden, cfg.model.latent) == (32, 16, 8)
    assert cfg.model.variational is False and cfg.model.max_depth == 5
    assert cfg.geometry_options == {
        "part_encoder": "/runs/ae",
        "match_points": 64,
        "freeze_decoder": True,
    }
    again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())), {"feature": 32})
    assert again.geometry_options == cfg.geometry_options and again.model.feature == 32


def test_a_checkpoint_with_the_old_module_names_loads(tmp_path):
    torch.manual_seed(0)
    model = StructureNetVAE(ModelConfig.from_semantics(SEM, feature=8, hidden=8, latent=4))
    save_checkpoint(tmp_path / "new.pt", model)
    payload = torch.load(tmp_path / "new.pt", weights_only=True)
    payload["model"] = {
        k.replace("geometry_encoder.", "box_encoder.").replace(
            "geometry_decoder.", "box_decoder."
        ): v
        for k, v in payload["model"].items()
    }
    assert any(k.startswith("box_encoder.") for k in payload["model"])
    torch.save(payload, tmp_path / "old.pt")
    loaded = load_model(tmp_path / "old.pt")
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
