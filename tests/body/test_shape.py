"""The shape spaces: the open body's phenotype and SMPL's betas."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fite_core.body.files import load_body, load_body_npz
from fite_core.body.shape import ShapeSpace, phenotype_feature_count, shape_features
from fite_core.errors import FiteError
from tests.helpers import cli_error, cli_json, toy_body


@pytest.fixture(scope="module")
def body():
    return load_body("open")


def test_open_body_has_named_bounded_parameters(body):
    space = body.shape_space
    assert space.basis == "phenotype"
    assert {"gender", "age", "muscle", "weight", "height"} <= set(space.names)
    assert space.num_blend_shapes == phenotype_feature_count(space.size) >= 8
    lo, hi = space.bounds.T
    assert (lo < space.default).all() and (space.default < hi).all()


def test_default_shape_is_the_shipped_body(body):
    """The shipped demo avatar was made for the body before it had a shape space."""
    template = np.load("fite_core/assets/demo_avatar/templates/0_dress.npz")
    assert str(template["body_id"]) == body.fingerprint()
    same = body.shaped(body.shape_space.default)
    assert same.fingerprint() == body.fingerprint()
    np.testing.assert_array_equal(same.vertices, body.vertices)


def test_joints_follow_height_and_weights_stay(body):
    names = {n: i for i, n in enumerate(body.joint_names)}
    lengths, heights = [], []
    for h in (0.2, 0.5, 0.7):
        b = body.shaped({"height": h})
        np.testing.assert_array_equal(b.weights, body.weights)
        np.testing.assert_array_equal(b.faces, body.faces)
        lengths.append(np.linalg.norm(b.joints[names["L_knee"]] - b.joints[names["L_hip"]]))
        heights.append(b.height())
        # joints stay inside the body: the head joint below the crown, above the neck
        assert b.joints[names["neck"], 1] < b.joints[names["head"], 1] < b.vertices[:, 1].max()
    assert lengths[0] < lengths[1] < lengths[2]
    assert heights[0] + 0.15 < heights[1] < heights[2] - 0.15


def test_shaping_twice_equals_shaping_once(body):
    a = body.shaped({"weight": 0.9}).shaped({"height": 0.7, "weight": 0.2})
    b = body.shaped({"height": 0.7, "weight": 0.2})
    np.testing.assert_allclose(a.vertices, b.vertices, atol=2e-6)
    np.testing.assert_allclose(a.joints, b.joints, atol=2e-6)
    back = b.shaped(body.shape_space.default)
    np.testing.assert_allclose(back.vertices, body.vertices, atol=2e-6)


def test_values_by_name_or_in_order_with_errors_naming_the_parameter(body):
    space = body.shape_space
    named = space.parse("height = 0.7, weight=0.6")
    assert named[space.names.index("height")] == pytest.approx(0.7)
    assert space.parse(",".join(str(x) for x in named)) == pytest.approx(named)
    with pytest.raises(FiteError, match=r"--shape.height.*outside its range.*0.1..0.75"):
        space.parse("height=3")
    with pytest.raises(FiteError, match="unknown shape parameter"):
        space.parse("tallness=1")
    with pytest.raises(FiteError, match="wrong number of shape values.*gender"):
        space.parse("0.5,0.5")
    with pytest.raises(FiteError, match="not numbers"):
        space.parse("a,b")


def test_torch_offsets_match_numpy_and_differentiate(body):
    space = body.shape_space
    theta = space.default + np.linspace(-0.2, 0.2, space.size)
    t = torch.tensor(theta, requires_grad=True)
    off = space.offsets(t)
    np.testing.assert_allclose(off.detach().numpy(), space.offsets(theta), atol=1e-6)
    off[:, 1].sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().max() > 0


def test_phenotype_features_bend_at_the_default():
    x = np.array([[-0.2, 0.3]])
    phi = shape_features(x, "phenotype")
    np.testing.assert_allclose(phi, [[0.0, 0.3, -0.2, 0.0, -0.06]])


def test_shaped_body_file_round_trip(tmp_path, body):
    tall = body.shaped({"height": 0.7})
    tall.save_npz(tmp_path / "tall.npz")
    back = load_body_npz(tmp_path / "tall.npz")
    assert back.fingerprint() == tall.fingerprint()
    assert back.shape_dict() == tall.shape_dict()
    np.testing.assert_allclose(back.shaped(body.shape_space.default).vertices, body.vertices,
                               atol=2e-6)


def test_smpl_betas_space_and_motion_betas():
    base = toy_body(60)
    rng = np.random.default_rng(0)
    reg = np.full((24, 60), 1.0 / 60, np.float32)
    space = ShapeSpace.smpl(rng.normal(size=(60, 3, 10)).astype(np.float32) * 0.01, reg)
    smpl = type(base)(base.vertices, base.faces, base.weights, reg @ base.vertices,
                      base.parents, shape_space=space)
    assert space.names[0] == "beta0" and space.bounds[0].tolist() == [-5.0, 5.0]
    shaped = smpl.with_smpl_betas(np.ones(16, np.float32) * np.r_[np.ones(10), np.zeros(6)])
    assert shaped.shape_values.tolist() == [1.0] * 10
    np.testing.assert_allclose(shaped.joints, reg @ shaped.vertices, atol=1e-6)
    open_body = load_body("open")
    assert open_body.with_smpl_betas(np.ones(10)) is open_body  # AMASS betas are SMPL's


def test_body_info_reports_the_shape_space(capsys):
    info = cli_json(capsys, ["body", "info", "--json"])
    assert info["shape_blend_shapes"] >= 8
    assert len(info["shape_names"]) == len(info["shape_default"]) == len(info["shape_range"])
    assert all(lo <= d <= hi for d, (lo, hi) in zip(info["shape_default"],
                                                      info["shape_range"], strict=True))
    tall = cli_json(capsys, ["body", "info", "--shape", "height=0.7", "--json"])
    assert tall["height"] > info["height"] + 0.1 and tall["shape"]["height"] == 0.7


def test_pose_a_shaped_body(capsys, tmp_path):
    out = tmp_path / "posed"
    info = cli_json(capsys, ["pose", "--shape", "height=0.25,weight=0.9", "--motion", "walk",
                             "--frames", "2", "--out", str(out), "--json", "--quiet"])
    assert info["shape"]["weight"] == 0.9 and info["height"] < 1.6
    assert len(list(out.glob("frame_*.ply"))) == 2
    assert "outside its range" in cli_error(capsys, ["pose", "--shape", "age=0.1", "--motion",
                                                     "walk", "--out", str(out)])
