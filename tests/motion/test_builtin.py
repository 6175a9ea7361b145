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
