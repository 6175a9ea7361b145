"""Linear blend skinning: posing, joint transforms, the canonical pose, bad input."""

import math

import pytest
import torch

from fite_core.body.lbs import (
    canonical_pose,
    joint_transforms,
    pose_body,
    relative_transforms,
    skin_points,
)
from fite_core.errors import FiteError
from fite_core.geometry.rotations import axis_angle_to_matrix
from tests.helpers import toy_body


def test_zero_pose_is_identity_and_inverse_roundtrip():
    body = toy_body(200)
    out = pose_body(body, torch.zeros(72), torch.zeros(3))
    assert torch.allclose(out.vertices[0], torch.as_tensor(body.vertices), atol=1e-6)
    pose = torch.randn(3, 72) * 0.4
    transl = torch.randn(3, 3)
    posed = pose_body(body, pose, transl).vertices
    t, _ = joint_transforms(pose, torch.as_tensor(body.joints), body.parents)
    back = skin_points(posed, torch.as_tensor(body.weights), t, transl, inverse=True)
    assert torch.allclose(back, torch.as_tensor(body.vertices)[None].expand(3, -1, -1), atol=1e-4)


def test_rigid_single_joint_moves_child_about_parent():
    body = toy_body(200)
    pose = torch.zeros(72)
    pose[18 * 3 + 2] = 1.0  # L_elbow about z
    t, pj = joint_transforms(pose, torch.as_tensor(body.joints), body.parents)
    j = torch.as_tensor(body.joints)
    # elbow itself does not move, its child (wrist) rotates about it
    assert torch.allclose(pj[0, 18], j[18], atol=1e-6)
    r = axis_angle_to_matrix(pose[54:57])
    assert torch.allclose(pj[0, 20], j[18] + r @ (j[20] - j[18]), atol=1e-6)


def test_canonical_pose_and_relative_transforms():
    c = canonical_pose()
    assert c[5] == pytest.approx(math.radians(15)) and c[8] == pytest.approx(-math.radians(15))
    assert int((c != 0).sum()) == 2
    body = toy_body(200)
    pose = torch.randn(2, 72) * 0.3
    rel = relative_transforms(pose, c, torch.as_tensor(body.joints), body.parents)
    w = torch.as_tensor(body.weights)
    t_c, _ = joint_transforms(c, torch.as_tensor(body.joints), body.parents)
    canon_pts = skin_points(torch.as_tensor(body.vertices), w, t_c)[0]
    # rigid case: one-hot weights make relative posing exact
    onehot = torch.nn.functional.one_hot(w.argmax(1), 24).float()
    t_p, _ = joint_transforms(pose, torch.as_tensor(body.joints), body.parents)
    a = skin_points(torch.as_tensor(body.vertices), onehot, t_p)
    canon_rigid = skin_points(torch.as_tensor(body.vertices), onehot, t_c)[0]
    b = skin_points(canon_rigid, onehot, rel)
    assert torch.allclose(a, b, atol=1e-5)
    assert canon_pts.shape == (body.num_vertices, 3)


def test_bad_pose_shape_and_nan():
    body = toy_body(200)
    with pytest.raises(FiteError, match="pose"):
        pose_body(body, torch.zeros(2, 69))
    bad = torch.zeros(72)
    bad[3] = float("nan")
    with pytest.raises(FiteError, match="non-finite"):
        pose_body(body, bad)
