"""Structure-preserving editing (``partgraph edit``): selectors, box edits, the latent
optimisation, the report, point-cloud editing and the command (tiny models)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from edit_toy_model import fixed_tree_model, two_arm_chair
from metrics_toy_shapes import toy_chair

from cli.edit import _option_tokens, group_edits
from cli.main import cli
from partgraph.io.structurenet import shape_to_json, write_shape_json
from partgraph_model.applications.abstraction_clouds import box_cloud
from partgraph_model.applications.edit.cloud import moving_leaves
from partgraph_model.applications.edit.structure import structure_change
from partgraph_model.applications.edit.tree import decode_layout, same_signature, trace_layout
from partgraph_model.edit import (
    EditError,
    EditSettings,
    PartEdit,
    edit_cloud,
    edit_report,
    edit_shape,
    select_part,
    write_edit,
)
from partgraph_model.network.pointnet2 import PointNet2Config, PointNet2Encoder
from partgraph_model.runs.checkpoint import save_checkpoint
from partgraph_model.runs.train_abstraction import AbstractionConfig, AbstractionModel

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FEW = EditSettings(steps=30)
GROW = PartEdit("chair_arm[0]", scale=(1.0, 1.15, 1.0))


@pytest.fixture(scope="module")
def model():
    return fixed_tree_model()


@pytest.fixture(scope="module")
def grown(model):
    return edit_shape(model, two_arm_chair(), [GROW], FEW)


# -- selectors and box edits ---------------------------------------------------


def test_selectors_by_id_label_path_and_index():
    shape = toy_chair("sel")
    legs = [p for p in shape.parts() if p.label == "leg"]
    assert select_part(shape, str(legs[1].id)) is legs[1]
    assert select_part(shape, "chair_seat").label == "chair_seat"
    assert select_part(shape, "chair/chair_back").label == "chair_back"
    assert select_part(shape, "chair_base/.../leg[2]") is legs[2]
    assert select_part(shape, "leg[-1]") is legs[-1]


@pytest.mark.parametrize(
    ("selector", "reason"),
    [
        ("armrest", "no part matches 'armrest'"),
        ("leg", "matches 4 parts"),
        ("leg[7]", "index 7 out of range"),
        ("99", "no part 99"),
    ],
)
def test_bad_selectors_name_the_shape_and_the_candidates(selector, reason):
    with pytest.raises(EditError, match=reason) as info:
        select_part(toy_chair("sel"), selector)
    assert "shape sel" in str(info.value)


def test_translate_scale_rotate_the_target_box(model):
    from partgraph_model.applications.edit.edits import edited_box

    shape = toy_chair("box")
    seat = select_part(shape, "chair_seat")
    moved = edited_box(seat.box, PartEdit("s", translate=(0.1, 0, 0)), "w")
    np.testing.assert_allclose(moved.center, seat.box.center + [0.1, 0, 0])
    scaled = edited_box(seat.box, PartEdit("s", scale=(2, 1, 1)), "w")
    np.testing.assert_allclose(scaled.size, seat.box.size * [2, 1, 1])
    turned = edited_box(seat.box, PartEdit("s", rotate=(1, 90.0)), "w")
    swapped = [[0, 0, 1], [0, 1, 0], [1, 0, 0]]
    np.testing.assert_allclose(np.abs(turned.rotation), swapped, atol=1e-12)
    # A box turned 90 degrees: world y is its x axis, so a y scale grows its x size.
    again = edited_box(
        edited_box(seat.box, PartEdit("s", rotate=(2, 90.0)), "w"),
        PartEdit("s", scale=(1, 3, 1)),
        "w",
    )
    np.testing.assert_allclose(again.size, seat.box.size * [3, 1, 1])


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (PartEdit("chair_arm[1]", scale=(1, 0, 1)), "scale y=0 would make the box degenerate"),
        (PartEdit("chair_arm[1]", scale=(-1, 1, 1)), "x=-1 would make the box degenerate"),
        (PartEdit("chair_arm[1]", translate=(float("nan"), 0, 0)), "NaN or infinite"),
    ],
)
def test_bad_edits_name_the_part(model, edit, reason):
    with pytest.raises(EditError, match=reason) as info:
        edit_shape(model, two_arm_chair(), [edit], FEW)
    assert "part 2 (chair/chair_arm)" in str(info.value)


def test_a_part_edited_twice_or_no_edit_is_refused(model):
    with pytest.raises(EditError, match="edited twice"):
        edit_shape(model, two_arm_chair(), [GROW, GROW], FEW)
    with pytest.raises(EditError, match="no edit given"):
        edit_shape(model, two_arm_chair(), [], FEW)


# -- the optimisation ----------------------------------------------------------


def test_decoding_along_the_layout_gives_the_decoded_boxes(model):
    z = torch.randn(1, model.config.latent, generator=torch.Generator().manual_seed(3))
    (shape,) = model.decode(z)
    with torch.no_grad():
        boxes, _ = decode_layout(model, z, trace_layout(model, z, shape))
    expected = np.stack([p.box.to_quat10() for p in shape.parts()])
    np.testing.assert_allclose(boxes.numpy(), expected, atol=1e-5)


def test_the_optimisation_lowers_the_objective_and_moves_the_box(model, grown):
    assert grown.best < grown.objective[0]
    report = edit_report(model, grown)
    (edit,) = report["edits"]
    assert edit["node"] == 1 and edit["label"] == "chair/chair_arm"
    assert edit["chamfer_after"] < 0.97 * edit["chamfer_before"]
    assert report["latent_distance"] > 0
    assert report["structure"]["kept"]


def test_structure_kept_means_the_tree_and_labels_not_the_relation_edges(model):
    """An iterate is kept when the decoder gives the reconstruction's tree and labels;
    a relation edge that flips (near the classifier's threshold) does not reject it."""
    z = torch.randn(1, model.config.latent, generator=torch.Generator().manual_seed(5))
    (before,) = model.decode(z)
    layout = trace_layout(model, z, before)

    def signature_and_shape(change):
        changed = copy.deepcopy(model)
        with torch.no_grad():
            change(changed.child_decoder)
        (shape,) = changed.decode(z)
        return decode_layout(changed, z, layout)[1], shape

    no_edge, unrelated = signature_and_shape(lambda g: g.edge_exists.bias.fill_(-5.0))
    assert same_signature(no_edge, decode_layout(model, z, layout)[1])
    change = structure_change(before, unrelated)
    assert change["kept"] and not change["edges_kept"]
    assert [e[0] for e in change["edges_removed"]] == ["REF_SYM"]

    back = model.semantics.index("chair/chair_back")
    relabelled, shape = signature_and_shape(lambda g: g.label.bias.__setitem__(back, 10.0))
    assert not same_signature(relabelled, decode_layout(model, z, layout)[1])
    assert not structure_change(before, shape)["kept"]


def test_zero_edit_returns_the_reconstruction(model):
    result = edit_shape(model, two_arm_chair(), [PartEdit("chair_arm[0]")], FEW)
    assert torch.equal(result.z, result.z_star)
    assert shape_to_json(result.after) == shape_to_json(result.before).replace(
        "arms_recon", "arms_edited"
    )
    assert result.objective[0] == 0.0


def test_a_symmetric_pair_stays_symmetric_when_one_member_is_edited(model, grown):
    report = edit_report(model, grown)
    (partner,) = report["edits"][0]["partners"]
    assert partner["node"] == 2
    # The partner moves towards the edited box's target mirrored by the symmetry ...
    assert partner["chamfer_to_expected_after"] < 0.95 * partner["chamfer_to_expected_before"]
    # ... so the pair's symmetry holds as well as in the reconstruction, where the naive
    # edit (the one box changed) breaks it.
    sc = report["consistency"]
    assert sc["edited"]["sym"] <= sc["reconstruction"]["sym"] + 1e-6
    assert sc["naive_edit"]["sym"] > 1.1 * sc["reconstruction"]["sym"]


def test_same_seed_same_result_and_files(model, grown, tmp_path):
    again = edit_shape(model, two_arm_chair(), [GROW], FEW)
    assert torch.equal(again.z, grown.z)
    first = write_edit(model, grown, tmp_path / "a")
    second = write_edit(model, again, tmp_path / "b")
    assert [p.name for p in first] == [p.name for p in second]
    for a, b in zip(first, second, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    names = {p.name for p in first}
    assert {"arms_recon.json", "arms_edited.json", "arms_edit.png", "arms_edit.json"} <= names


# -- point clouds --------------------------------------------------------------


@pytest.fixture(scope="module")
def abstraction(model):
    encoder = {
        "out": model.config.latent,
        "layers": [{"centres": 16, "radius": 0.4, "neighbours": 8, "widths": [16]}],
        "global_widths": [16],
        "head_hidden": 16,
    }
    torch.manual_seed(0)
    net = PointNet2Encoder(PointNet2Config.from_dict(encoder)).eval()
    config = AbstractionConfig(run="", out="", points=128, encoder=encoder)
    return AbstractionModel(net, model, config)


def test_cloud_editing_moves_only_the_edited_segment_and_its_partner(abstraction):
    points = box_cloud(two_arm_chair(), 400, seed=0).points.astype(np.float64)
    before = edit_cloud(abstraction, points, [PartEdit("0")], FEW, "cloud", normalize=False)
    np.testing.assert_array_equal(before.points, points)  # a zero edit moves nothing
    loose = EditSettings(steps=30, consistency_weight=1.0)  # room for the boxes to move
    edited = edit_cloud(abstraction, points, [GROW], loose, "cloud", normalize=False)
    assert edited.points.shape == points.shape
    leaf = edited.abstraction.leaf
    assert set(moving_leaves(edited.edit, "edited")) == {1, 2}  # the arm and its partner
    np.testing.assert_array_equal(edited.moved, np.isin(leaf, [1, 2]))
    still = ~edited.moved
    np.testing.assert_array_equal(edited.points[still], points[still])
    shift = np.linalg.norm(edited.points - points, axis=1)
    assert shift[leaf == 1].mean() > 1e-3


# -- the command ----------------------------------------------------------------


def test_edit_options_apply_to_the_part_before_them():
    args = ["RUN", "X.json", "--part", "leg[0]", "--scale", "1,1.2,1", "--part=chair_seat",
            "--translate", "-0.1,0,0", "--rotate", "y,15"]  # fmt: skip
    edits = group_edits(_option_tokens(args))
    assert edits == [
        PartEdit("leg[0]", scale=(1.0, 1.2, 1.0)),
        PartEdit("chair_seat", translate=(-0.1, 0.0, 0.0), rotate=(1, 15.0)),
    ]
    with pytest.raises(Exception, match="give --part SELECTOR before"):
        group_edits(_option_tokens(["--scale", "1,1,1", "--part", "leg"]))
    with pytest.raises(EditError, match="expected three numbers"):
        group_edits(_option_tokens(["--part", "leg", "--scale", "1,1"]))


def test_cli_edits_a_shape_and_reports(model, tmp_path):
    save_checkpoint(tmp_path / "run" / "best.pt", model)
    shape_path = write_shape_json(tmp_path / "arms.json", two_arm_chair())
    out = tmp_path / "out"
    args = ["edit", str(tmp_path / "run"), str(shape_path), "--part", "chair_arm[0]",
            "--scale", "1,1.15,1", "--steps", "10", "--out", str(out)]  # fmt: skip
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "reconstruction" in result.output and "/1 symmetric partners followed" in result.output
    report = json.loads((out / "arms_edit.json").read_text())
    assert report["edits"][0]["node"] == 1 and report["settings"]["steps"] == 10
    assert (out / "arms_edited.json").is_file() and (out / "arms_edit.png").is_file()

    bad = CliRunner().invoke(cli, [*args[:4], "armrest", "--out", str(out)])
    assert bad.exit_code == 1
    assert bad.output.startswith("Error: shape arms_recon: no part matches 'armrest'")
    listed = CliRunner().invoke(cli, [*args[:3], "--list-parts"])
    assert listed.exit_code == 0 and "chair/chair_arm" in listed.output

    raw = json.loads(shape_path.read_text())
    raw["children"][1]["box"][4] = float("nan")
    shape_path.write_text(json.dumps(raw))
    nan = CliRunner().invoke(cli, args)
    assert nan.exit_code == 1
    assert nan.output.startswith("Error: shape arms: /chair(id 0)/chair_arm(id 2): bad box")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_editing_on_cuda_matches_cpu(grown):
    model = fixed_tree_model().cuda()
    on_gpu = edit_shape(model, two_arm_chair(), [GROW], FEW)
    np.testing.assert_allclose(on_gpu.after_boxes, grown.after_boxes, atol=1e-3)
    assert edit_report(model, on_gpu)["structure"]["kept"]


def test_cli_edits_a_point_cloud_with_an_abstraction_run(abstraction, tmp_path):
    import trimesh

    from partgraph_model.runs.folder import ABSTRACTION_RUN, save_checkpoint_file

    net, vae = abstraction.encoder, abstraction.vae
    payload = {
        "config": abstraction.config.to_json(),
        "encoder_config": json.dumps(abstraction.config.encoder, sort_keys=True),
        "encoder": net.state_dict(),
        "vae_config": vae.config.to_json(),
        "vae_model": vae.state_dict(),
    }
    run = tmp_path / "abs"
    save_checkpoint_file(run / ABSTRACTION_RUN.best, ABSTRACTION_RUN, payload)
    cloud = tmp_path / "scan.npy"
    np.save(cloud, box_cloud(two_arm_chair(), 300, seed=1).points)
    args = ["edit", str(run), str(cloud), "--part", "1", "--translate", "0,0.1,0",
            "--steps", "5", "--no-normalize", "--out", str(tmp_path / "out")]  # fmt: skip
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "of 300 points moved" in result.output
    edited = trimesh.load(tmp_path / "out" / "scan_edited.ply", process=False)
    assert len(edited.vertices) == 300
    assert json.loads((tmp_path / "out" / "scan_edit.json").read_text())["cloud"]["points"] == 300

    save_checkpoint(tmp_path / "vae" / "best.pt", vae)
    refused = CliRunner().invoke(cli, ["edit", str(tmp_path / "vae"), *args[2:]])
    assert refused.exit_code == 1
    assert "needs an abstraction run" in refused.output
