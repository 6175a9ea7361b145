"""Pose sequences: retargeting to a body and up axis, AMASS's pelvis, resampling, warm-up,
validation."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from fite_core.body.lbs import canonical_pose, pose_body
from fite_core.errors import FiteError
from fite_core.geometry.rotations import axis_angle_to_quat
from fite_core.motion.builtin import procedural_motion
from fite_core.motion.sequence import PoseSequence, warmup
from tests.helpers import random_sequence, rotation_angle_between, toy_body


def test_retarget_of_the_same_body_equals_rotating_vertices():
    body = toy_body()
    seq = random_sequence(6, seed=3)  # no source pelvis: the translation is this body's
    y = seq.retarget(body.joints[0])
    assert y.up_axis == "y"
    v_z = pose_body(body, seq.poses, seq.transl).vertices.double()
    v_y = pose_body(body, y.poses, y.transl).vertices.double()
    rot = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64)  # -90 about X
    assert torch.allclose(rot @ torch.tensor([0.0, 0, 1], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64))
    assert torch.allclose(v_y, v_z @ rot.T, atol=1e-4)
    again = y.retarget(body.joints[0])  # idempotent
    np.testing.assert_array_equal(again.transl, y.transl)
    np.testing.assert_array_equal(again.poses, y.poses)


def test_amass_pelvis_follows_trans_for_any_body():
    """AMASS ``trans`` moves SMPL's rest pelvis: posed with a body whose pelvis sits
    elsewhere (the open body's is 0.91 m above its feet), that body's pelvis must land on the
    same path, ``C (SMPL_REST_PELVIS + trans)``, not 0.91 m off it."""
    from fite_core.geometry.axes import Z_UP_TO_Y_UP
    from fite_core.motion.sequence import SMPL_REST_PELVIS

    amass = random_sequence(8, seed=5)
    amass = PoseSequence(amass.poses, amass.transl, 60.0, "z", "amass", source_format="amass",
                         pelvis=SMPL_REST_PELVIS)
    toy = toy_body()
    for pelvis in ([0.0, 0.91, 0.0], [0.02, -0.2, 0.05]):
        joints = toy.joints.copy()
        joints[1:] += np.asarray(pelvis) - joints[0]
        joints[0] = pelvis
        body = dataclasses.replace(toy, joints=joints)
        y = amass.retarget(body.joints[0])
        posed_pelvis = pose_body(body, y.poses, y.transl).joints[:, 0].numpy()
        want = (np.asarray(SMPL_REST_PELVIS) + amass.transl) @ Z_UP_TO_Y_UP.T
        np.testing.assert_allclose(posed_pelvis, want, atol=1e-5)
        # written back as AMASS (trans for SMPL's pelvis) and read again: the same motion
        back = y.to_amass()
        np.testing.assert_allclose(back.transl, amass.transl, atol=1e-5)
        assert np.all(rotation_angle_between(back.poses.reshape(-1, 3),
                                             amass.poses.reshape(-1, 3)) < 1e-5)


def test_resample_halves_frames_and_slerps():
    seq = random_sequence(60, seed=4, up="y", fps=60.0)
    half = seq.resample(30.0)
    assert half.num_frames == 30 and half.fps == 30.0
    np.testing.assert_allclose(half.poses, seq.poses[::2], atol=1e-5)  # keys land on frames
    np.testing.assert_allclose(half.transl, seq.transl[::2], atol=1e-6)
    double = half.resample(60.0)
    assert double.num_frames == 59
    # odd frames are geodesic midpoints of their neighbours, on the unit sphere
    a, m, b = (x.reshape(-1, 3) for x in (double.poses[0:-2:2], double.poses[1::2],
                                          double.poses[2::2]))
    full = rotation_angle_between(a, b)
    np.testing.assert_allclose(rotation_angle_between(a, m), full / 2, atol=1e-4)
    np.testing.assert_allclose(rotation_angle_between(m, b), full / 2, atol=1e-4)
    q = axis_angle_to_quat(double.poses.reshape(-1, 3))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-9)
    np.testing.assert_allclose(double.transl[1::2],
                               (half.transl[:-1] + half.transl[1:]) / 2, atol=1e-6)
    odd = seq.slice(0, 61 - 2).resample(24.0)
    assert odd.num_frames == math.floor(58 * 24 / 60) + 1


def test_warmup_blends_from_canonical():
    seq = procedural_motion("twist", 40).slice(20)
    w = warmup(seq, 10)
    assert w.num_frames == 30
    np.testing.assert_allclose(w.poses[0], canonical_pose().numpy(), atol=1e-6)
    np.testing.assert_allclose(w.poses[10:], seq.poses)
    gap = rotation_angle_between(w.poses[9].reshape(24, 3), seq.poses[0].reshape(24, 3))
    assert gap.max() < 0.1
    with pytest.raises(FiteError, match="up_axis"):
        warmup(random_sequence(up="z"), 5)


def test_sequence_validation():
    with pytest.raises(FiteError, match=r"empty sequence.*0 frames"):
        PoseSequence(np.zeros((0, 72)), np.zeros((0, 3)))
    with pytest.raises(FiteError, match=r"field 'transl'.*expected \[2,3\]"):
        PoseSequence(np.zeros((2, 72)), np.zeros((3, 3)))
    with pytest.raises(FiteError, match="field 'up_axis'"):
        PoseSequence(np.zeros((2, 72)), np.zeros((2, 3)), up_axis="x")
    with pytest.raises(FiteError, match="empty sequence"):
        random_sequence(5).slice(5, 5)
    with pytest.raises(FiteError, match="field 'fps'"):
        random_sequence(5).resample(0.0)
    with pytest.raises(FiteError, match="unknown built-in motion"):
        procedural_motion("moonwalk", 10)
