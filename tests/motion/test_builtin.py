"""The built-in procedural motions: smooth, natural, seeded, inside the joint limits."""

import numpy as np
import pytest

from fite_core.body.lbs import canonical_pose
from fite_core.motion.builtin import BUILTIN_MOTIONS, joint_limits, procedural_motion
from fite_core.motion.files import load_motion
from tests.helpers import rotation_angle_between


@pytest.mark.parametrize("name", BUILTIN_MOTIONS)
def test_procedural_motions(name):
    seq = procedural_motion(name, 90, fps=30.0, seed=0)
    assert seq.num_frames == 90 and seq.fps == 30.0 and seq.up_axis == "y"
    np.testing.assert_allclose(seq.poses[0], canonical_pose().numpy(), atol=1e-6)
    np.testing.assert_allclose(seq.transl[0], 0.0, atol=1e-7)
    assert np.isfinite(seq.poses).all()
    assert np.all(seq.poses[:, 66:] == 0.0) or name == "random"
    step = rotation_angle_between(seq.poses[1:].reshape(-1, 3), seq.poses[:-1].reshape(-1, 3))
    assert step.max() < 0.4, step.max()  # < 12 rad/s at 30 fps: smooth
    assert step.reshape(89, 24)[:, 1:].sum() > 1.0  # it does move
    angles = np.linalg.norm(seq.poses.reshape(90, 24, 3), axis=-1)
    assert angles.max() < 2.3  # natural amplitudes (the deepest squat knee is 2 rad)
    speed = np.linalg.norm(np.diff(seq.transl, axis=0), axis=1).max() * seq.fps
    assert speed < 4.0
    assert load_motion(f"{name}:30").num_frames == 30


def test_random_motion_seeded_and_inside_limits():
    a = procedural_motion("random", 120, seed=7)
    b = procedural_motion("random", 120, seed=7)
    c = procedural_motion("random", 120, seed=8)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert np.abs(a.poses - c.poses).max() > 0.1
    lo, hi = joint_limits()
    aa = a.poses.reshape(-1, 24, 3)
    assert np.all(aa >= lo - 1e-6) and np.all(aa <= hi + 1e-6)


def test_walk_gait_alternates_legs():
    seq = procedural_motion("walk", 120, fps=30.0)
    late = seq.poses[60:]
    left, right = late[:, 3], late[:, 6]  # hip flexion about X
    assert np.corrcoef(left, right)[0, 1] < -0.9
    assert seq.transl[-1, 2] > 2.0  # walks forward (+Z)


HELD_MOTIONS = ("lunge", "kick", "arms_down")


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    c = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _held_joints(body, name: str, frames: int = 120) -> np.ndarray:
    """The open body's posed joints ``[24,3]`` at the last frame of ``name``."""
    from fite_core.body.lbs import pose_body

    seq = procedural_motion(name, frames, fps=30.0)
    return pose_body(body, seq.poses[-1:], seq.transl[-1:]).joints[0].numpy()


@pytest.mark.parametrize("name", HELD_MOTIONS)
@pytest.mark.parametrize("frames", [10, 120])
def test_held_motions_ease_in_hold_and_stay_inside_limits(name, frames):
    seq = procedural_motion(name, frames, fps=30.0)
    assert np.array_equal(seq.poses[0], canonical_pose().numpy())
    assert np.array_equal(seq.transl[0], np.zeros(3, np.float32))
    lo, hi = joint_limits()
    aa = seq.poses.reshape(frames, 24, 3)
    assert np.all(aa >= lo - 1e-6) and np.all(aa <= hi + 1e-6)
    if frames < 120:
        return
    held = aa[60:]  # the ease-in (a second) and the kick's extension are over by frame 45
    step = np.abs(np.diff(held, axis=0)).max(axis=(1, 2))
    assert step.min() > 1e-4  # a small sway: no two frames alike
    sway = rotation_angle_between(held.reshape(-1, 3), np.broadcast_to(
        held.mean(0), held.shape).reshape(-1, 3))
    assert sway.max() < 0.15  # ...but the pose is held
    assert np.abs(np.diff(seq.transl[60:], axis=0)).max() < 1e-3


def test_lunge_front_knee_forward_at_hip_height(open_body):
    j0 = open_body.joints
    j = _held_joints(open_body, "lunge")
    thigh = float(np.linalg.norm(j0[4] - j0[1]))
    # front (left) knee: in front of the hip, about as high as the rest knee (rest hip minus
    # the thigh), i.e. level with the lowered hip; the knee bent about 90 degrees, foot down
    assert j[4, 2] - j[1, 2] > 0.8 * thigh
    assert abs(j[4, 1] - (j0[1, 1] - thigh)) < 0.05
    assert abs(j[4, 1] - j[1, 1]) < 0.1
    assert 80 < _angle_deg(j[4] - j[1], j[7] - j[4]) < 100
    assert abs(j[7, 1] - j0[7, 1]) < 0.03
    # back (right) leg behind the body, its knee low; torso upright
    assert j[8, 2] < j[0, 2] - 0.4 and j[5, 2] < j[0, 2] - 0.1
    assert j[5, 1] < j[4, 1] - 0.2
    assert _angle_deg(j[12] - j[0], np.array([0.0, 1.0, 0.0])) < 10


def test_kick_raises_one_ankle_with_the_knee_extending(open_body):
    j0 = open_body.joints
    j = _held_joints(open_body, "kick")
    assert j[8, 1] - j[7, 1] > 0.45  # the kicking (right) ankle well above the other
    assert abs(j[7, 1] - j0[7, 1]) < 0.03  # the standing foot on the ground
    down = np.array([0.0, -1.0, 0.0])
    assert 70 < _angle_deg(j[5] - j[2], down) < 90  # hip flexed 70-90 degrees, forward
    assert j[8, 2] > j[2, 2] + 0.5
    assert _angle_deg(j[5] - j[2], j[8] - j[5]) < 25  # knee nearly straight
    # the knee was bent (chamber) when the ease-in ended, and extends afterwards
    from fite_core.body.lbs import pose_body

    seq = procedural_motion("kick", 120, fps=30.0)
    bent = pose_body(open_body, seq.poses[30:31], seq.transl[30:31]).joints[0].numpy()
    assert _angle_deg(bent[5] - bent[2], bent[8] - bent[5]) > 80
    # arms out for balance: wrists far out to the sides, not hanging
    for sh, wr in ((16, 20), (17, 21)):
        assert abs(j[wr, 0] - j[sh, 0]) > 0.25 and j[sh, 1] - j[wr, 1] < 0.25


def test_arms_down_hang_at_the_sides(open_body):
    j = _held_joints(open_body, "arms_down")
    for sh, el, wr in ((16, 18, 20), (17, 19, 21)):
        arm = j[wr] - j[sh]
        assert j[sh, 1] - j[wr, 1] > 0.35  # wrists well below the shoulders
        below = np.degrees(np.arctan2(-arm[1], np.linalg.norm(arm[[0, 2]])))
        assert 70 < below < 85, below
        assert 10 < _angle_deg(j[el] - j[sh], j[wr] - j[el]) < 30  # elbows slightly bent
        assert abs(j[wr, 0]) > abs(j[sh, 0])  # at the sides, clear of the hips
    assert abs(j[7, 1] - open_body.joints[7, 1]) < 0.03
