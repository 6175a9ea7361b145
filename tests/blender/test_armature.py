"""fite_blender.addon.armature against fite_core.body.lbs: Blender's Armature modifier is
LBS."""

import bpy  # the 'blender' extra: make test installs it, so a missing bpy is a failure
import numpy as np
import pytest
import torch

from fite_blender.addon.armature import apply_pose, build_body_rig, keyframe_sequence, read_pose
from fite_core.body.lbs import pose_body
from fite_core.body.model import SMPL_JOINT_NAMES, SMPL_PARENTS
from fite_core.errors import FiteError
from fite_core.geometry.axes import Y_UP_TO_Z_UP, y_up_to_z_up
from fite_core.geometry.rotations import axis_angle_to_matrix
from tests.helpers import evaluated_vertices

pytestmark = pytest.mark.bpy


@pytest.fixture
def body(open_body):
    return open_body


@pytest.fixture
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context.scene
    bpy.ops.wm.read_factory_settings(use_empty=True)


def random_poses(n: int, seed: int, scale: float = 0.35) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.clip(rng.normal(size=(n, 72)) * scale, -1.0, 1.0).astype(np.float32)
    transl = (rng.normal(size=(n, 3)) * 0.3).astype(np.float32)
    return poses, transl


def lbs(body, pose, transl) -> np.ndarray:
    out = pose_body(body, torch.as_tensor(pose)[None], torch.as_tensor(transl)[None],
                    pose_correctives=False)
    return out.vertices[0].double().numpy()


def test_rig_structure_and_frames(body, scene):
    arm, mesh = build_body_rig(body)
    assert sorted(b.name for b in arm.data.bones) == sorted(SMPL_JOINT_NAMES)
    bones = [arm.data.bones[n] for n in SMPL_JOINT_NAMES]  # Blender keeps hierarchy order
    parents = [-1 if b.parent is None else SMPL_JOINT_NAMES.index(b.parent.name) for b in bones]
    assert parents == list(SMPL_PARENTS)
    heads = np.array([b.head_local for b in bones])
    assert np.abs(heads - body.joints).max() < 1e-6  # armature space = body frame
    assert all(b.use_deform and not b.use_connect for b in bones)
    # body +Y (up) is Blender +Z, body +Z (front) is Blender -Y
    world = np.array(arm.matrix_world)[:3, :3]
    assert np.allclose(world @ [0, 1, 0], [0, 0, 1], atol=1e-6)
    assert np.allclose(world @ [0, 0, 1], [0, -1, 0], atol=1e-6)
    assert np.allclose(world, Y_UP_TO_Z_UP, atol=1e-6)
    # the mesh: body vertices, 24 groups, an LBS-exact Armature modifier
    assert mesh.parent == arm
    assert [g.name for g in mesh.vertex_groups] == list(SMPL_JOINT_NAMES)
    assert len(mesh.data.vertices) == body.num_vertices
    assert len(mesh.data.polygons) == body.faces.shape[0]
    loops = np.zeros(body.faces.size, dtype=np.int32)
    mesh.data.loops.foreach_get("vertex_index", loops)
    assert np.array_equal(loops.reshape(-1, 3), body.faces)
    mods = [m for m in mesh.modifiers if m.type == "ARMATURE"]
    assert len(mods) == 1 and mods[0].object == arm
    assert mods[0].use_vertex_groups and not mods[0].use_bone_envelopes
    assert not mods[0].use_deform_preserve_volume
    # rest: stands on the Blender ground, unchanged shape
    rest = evaluated_vertices(mesh)
    assert np.abs(rest - body.vertices).max() < 1e-6
    z_world = y_up_to_z_up(rest)[:, 2]
    assert abs(z_world.min()) < 0.01


def test_blender_armature_deform_equals_lbs(body, scene):
    arm, mesh = build_body_rig(body)
    poses, transl = random_poses(3, seed=1)
    for pose, tr in zip(poses, transl, strict=True):
        apply_pose(arm, pose, tr)
        got = evaluated_vertices(mesh)
        want = lbs(body, pose, tr)
        err = np.abs(got - want).max()
        assert err < 1e-4, err
        # the pose really moved the body (not a vacuous comparison)
        assert np.abs(want - body.vertices).max() > 0.1


def test_read_pose_inverts_apply_pose(body, scene):
    arm, _ = build_body_rig(body, with_mesh=False)
    poses, transl = random_poses(4, seed=2, scale=0.6)
    for pose, tr in zip(poses, transl, strict=True):
        apply_pose(arm, pose, tr)
        got_pose, got_transl = read_pose(arm)
        assert got_pose.shape == (72,) and got_transl.shape == (3,)
        r_got = axis_angle_to_matrix(torch.as_tensor(got_pose, dtype=torch.float64).view(24, 3))
        r_want = axis_angle_to_matrix(torch.as_tensor(pose, dtype=torch.float64).view(24, 3))
        assert (r_got - r_want).abs().max() < 1e-5
        assert np.abs(got_pose - pose).max() < 1e-5  # angles < pi: axis-angle is unique
        assert np.abs(got_transl - tr).max() < 1e-5
    apply_pose(arm, np.zeros(72), np.zeros(3))
    p0, t0 = read_pose(arm)
    assert np.abs(p0).max() < 1e-6 and np.abs(t0).max() < 1e-6


def test_keyframe_sequence_plays_back_the_poses(body, scene):
    arm, mesh = build_body_rig(body)
    poses, transl = random_poses(4, seed=3)
    keyframe_sequence(arm, poses * 0.5, transl * 0.5, frame_start=10)
    action = keyframe_sequence(arm, poses, transl, frame_start=10)  # replaces the keys
    assert arm.animation_data.action == action
    for t in range(poses.shape[0]):
        scene.frame_set(10 + t)
        got_pose, got_transl = read_pose(arm)
        assert np.abs(got_pose - poses[t]).max() < 1e-5, t
        assert np.abs(got_transl - transl[t]).max() < 1e-5, t
    scene.frame_set(12)
    err = np.abs(evaluated_vertices(mesh) - lbs(body, poses[2], transl[2])).max()
    assert err < 1e-4, err
    # before the first key the first pose holds (constant extrapolation)
    scene.frame_set(1)
    assert np.abs(read_pose(arm)[0] - poses[0]).max() < 1e-5


def test_bad_input_is_a_fite_error(body, scene):
    arm, _ = build_body_rig(body, with_mesh=False)
    with pytest.raises(FiteError, match="pose"):
        apply_pose(arm, np.zeros(69), np.zeros(3))
    with pytest.raises(FiteError, match="non-finite"):
        apply_pose(arm, np.full(72, np.nan), np.zeros(3))
    with pytest.raises(FiteError, match="disagree"):
        keyframe_sequence(arm, np.zeros((3, 72)), np.zeros((2, 3)))
    arm.data.bones  # noqa: B018 - still valid after the refusals
    other = bpy.data.objects.new("empty_rig", bpy.data.armatures.new("empty_rig"))
    with pytest.raises(FiteError, match="pelvis"):
        read_pose(other)
