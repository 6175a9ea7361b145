"""Pose sequences: AMASS / frame-folder IO, resampling, up axes, procedural motions, bad input."""

import math

import numpy as np
import pytest
import torch

from fite_core.body.lbs import canonical_pose, pose_body
from fite_core.body.model import SMPL_PARENTS, BodyModel
from fite_core.errors import FiteError
from fite_core.geometry.rotations import axis_angle_to_quat, quat_to_axis_angle, slerp
from fite_core.motion.builtin import BUILTIN_MOTIONS, joint_limits, procedural_motion
from fite_core.motion.files import load_motion, read_amass_npz, save_amass_npz
from fite_core.motion.sequence import PoseSequence, warmup


def toy_body(n: int = 120, seed: int = 0) -> BodyModel:
    rng = np.random.default_rng(seed)
    joints = rng.normal(size=(24, 3)).astype(np.float32) * 0.3
    joints[0] = [0.05, 0.9, -0.02]  # pelvis well away from the origin
    verts = rng.normal(size=(n, 3)).astype(np.float32) * 0.5 + joints[0]
    w = rng.random((n, 24)).astype(np.float32) ** 4
    w /= w.sum(1, keepdims=True)
    faces = np.stack([np.arange(n - 2), np.arange(1, n - 1), np.arange(2, n)], 1)
    return BodyModel(verts, faces, w, joints, np.array(SMPL_PARENTS))


def random_sequence(t: int = 12, seed: int = 0, up: str = "z", fps: float = 60.0
                    ) -> PoseSequence:
    rng = np.random.default_rng(seed)
    poses = rng.normal(size=(t, 72)) * 0.3
    poses[:, 66:] = 0.0  # SMPL-H/X carry no SMPL hand joints
    transl = rng.normal(size=(t, 3))
    return PoseSequence(poses, transl, fps, up, "test", rng.normal(size=10), "female", "amass")


def rotation_angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    qa, qb = axis_angle_to_quat(a), axis_angle_to_quat(b)
    return 2 * np.arccos(np.clip(np.abs((qa * qb).sum(-1)), 0, 1))


def test_amass_smplh_round_trip(tmp_path):
    seq = random_sequence()
    path = tmp_path / "walk_poses.npz"
    save_amass_npz(path, seq)
    with np.load(path) as raw:
        assert raw["poses"].shape == (12, 156)
        assert float(raw["mocap_framerate"]) == 60.0
    back = load_motion(path)
    assert (back.up_axis, back.source_format, back.gender, back.fps) == ("z", "amass", "female",
                                                                         60.0)
    np.testing.assert_allclose(back.poses, seq.poses, atol=1e-6)
    np.testing.assert_allclose(back.transl, seq.transl, atol=1e-6)
    np.testing.assert_allclose(back.betas, seq.betas, atol=1e-6)


def test_amass_variants(tmp_path):
    rng = np.random.default_rng(1)
    poses = rng.normal(size=(5, 165)).astype(np.float32)
    np.savez(tmp_path / "x.npz", poses=poses, trans=np.zeros((5, 3)),
             mocap_frame_rate=np.array(120.0), gender=np.array(b"male"))
    seq = read_amass_npz(tmp_path / "x.npz")
    np.testing.assert_allclose(seq.poses[:, :66], poses[:, :66])
    assert np.all(seq.poses[:, 66:] == 0) and seq.fps == 120.0 and seq.gender == "male"
    np.savez(tmp_path / "split.npz", root_orient=poses[:, :3], pose_body=poses[:, 3:66],
             trans=np.ones((5, 3)), mocap_frame_rate=np.array(30))
    split = load_motion(tmp_path / "split.npz")
    np.testing.assert_allclose(split.poses, seq.poses)
    np.savez(tmp_path / "smpl.npz", poses=poses[:, :72], trans=np.zeros((5, 3)),
             mocap_framerate=np.array(50.0))
    np.testing.assert_allclose(load_motion(tmp_path / "smpl.npz").poses, poses[:, :72])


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
    for pelvis in ([0.0, 0.91, 0.0], [0.02, -0.2, 0.05]):
        joints = toy_body().joints.copy()
        joints[1:] += np.asarray(pelvis) - joints[0]
        joints[0] = pelvis
        body = BodyModel(toy_body().vertices, toy_body().faces, toy_body().weights, joints,
                         np.array(SMPL_PARENTS))
        y = amass.retarget(body.joints[0])
        posed_pelvis = pose_body(body, y.poses, y.transl).joints[:, 0].numpy()
        want = (np.asarray(SMPL_REST_PELVIS) + amass.transl) @ Z_UP_TO_Y_UP.T
        np.testing.assert_allclose(posed_pelvis, want, atol=1e-5)
        # written back as AMASS (trans for SMPL's pelvis) and read again: the same motion
        back = y.to_amass()
        np.testing.assert_allclose(back.transl, amass.transl, atol=1e-5)
        assert np.all(rotation_angle_between(back.poses.reshape(-1, 3),
                                             amass.poses.reshape(-1, 3)) < 1e-5)


def test_subject_frames_carry_their_body_pelvis(tmp_path):
    from fite_core.body.files import load_body
    from fite_core.data.subject import SubjectInfo, write_subject_info
    from fite_core.motion.sequence import SMPL_REST_PELVIS

    frames = tmp_path / "s" / "train"
    frames.mkdir(parents=True)
    for i in range(2):
        np.savez(frames / f"{i:03d}.npz", pose=np.zeros(72), transl=np.zeros(3))
    external = load_motion(frames)  # no subject.toml: FITE/POP/CAPE frames, fitted to SMPL
    np.testing.assert_allclose(external.pelvis, SMPL_REST_PELVIS)
    write_subject_info(tmp_path / "s", SubjectInfo(name="s", body="open"))
    own = load_motion(frames)
    np.testing.assert_allclose(own.pelvis, load_body("open").joints[0])
    np.testing.assert_allclose(own.retarget(load_body("open").joints[0]).transl, own.transl)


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


def test_slerp_takes_shortest_arc_and_is_unit():
    q0 = axis_angle_to_quat(np.array([0.0, 0.0, 0.1]))
    q1 = -axis_angle_to_quat(np.array([0.0, 0.0, 0.5]))  # same rotation, other hemisphere
    mid = quat_to_axis_angle(slerp(q0, q1, 0.5))
    np.testing.assert_allclose(mid, [0.0, 0.0, 0.3], atol=1e-9)


def test_frame_folder(tmp_path):
    rng = np.random.default_rng(5)
    poses = rng.normal(size=(4, 72)).astype(np.float32)
    for i in (2, 0, 3, 1):
        np.savez(tmp_path / f"frame_{i:03d}.npz", pose=poses[i], transl=np.full(3, i),
                 scan_pc=np.zeros((10, 3)))
    seq = load_motion(tmp_path)
    assert (seq.num_frames, seq.fps, seq.up_axis, seq.source_format) == (4, 30.0, "y", "frames")
    np.testing.assert_allclose(seq.poses, poses)
    np.testing.assert_allclose(seq.transl[:, 0], [0, 1, 2, 3])
    assert load_motion(tmp_path, fps=50).fps == 50.0
    (tmp_path / "subject.toml").write_text('name = "s"\nfps = 25.0\n')
    assert load_motion(tmp_path).fps == 25.0
    one = load_motion(tmp_path / "frame_001.npz")
    assert one.num_frames == 1 and one.source_format == "fite-frame"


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


def amass(tmp_path, **over):
    arrays = {"poses": np.zeros((8, 156), np.float32), "trans": np.zeros((8, 3), np.float32),
              "mocap_framerate": np.array(60.0), "gender": np.array("male")}
    arrays.update(over)
    path = tmp_path / "motion.npz"
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})
    return path


BAD_MOTIONS = {
    "missing_trans": (dict(trans=None), "missing key", "trans", "keys ["),
    "poses_69": (dict(poses=np.zeros((8, 69))), "wrong shape", "poses", "[8, 69]"),
    "nan": (dict(poses=np.full((8, 156), np.nan)), "non-finite", "poses", "NaN/inf"),
    "inf_trans": (dict(trans=np.full((8, 3), np.inf)), "non-finite", "trans", "24 NaN/inf"),
    "empty": (dict(poses=np.zeros((0, 156)), trans=np.zeros((0, 3))), "empty sequence",
              "poses", "[0, 156]"),
    "frames_differ": (dict(trans=np.zeros((7, 3))), "frame counts differ", "trans", "[7, 3]"),
    "no_fps": (dict(mocap_framerate=None), "missing key", "mocap_framerate", "keys ["),
    "zero_fps": (dict(mocap_framerate=np.array(0.0)), "bad frame rate", "mocap_framerate",
                 "0.0"),
    "pickled": (dict(gender=np.array([{"x": 1}], dtype=object)), "unreadable array", "gender",
                "pickle"),
}


@pytest.mark.parametrize("case", sorted(BAD_MOTIONS))
def test_bad_amass(tmp_path, case):
    over, message, field, found = BAD_MOTIONS[case]
    path = amass(tmp_path, **over)
    with pytest.raises(FiteError) as info:
        load_motion(path)
    msg = str(info.value)
    assert str(path) in msg and message in msg and f"field '{field}'" in msg, msg
    assert "expected" in msg and found in msg, msg


@pytest.mark.parametrize("case", ["text", "truncated", "empty_file", "no_motion_keys",
                                  "folder_bad_frame", "empty_folder", "unknown_name",
                                  "bad_suffix"])
def test_bad_motion_files(tmp_path, case):
    path = tmp_path / "m.npz"
    field = None
    if case == "text":
        path.write_text("poses,trans\n1,2\n")
        message, found = "not an .npz archive", "bytes b'poses,tr'"
    elif case == "truncated":
        path = amass(tmp_path)
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) * 2 // 3])
        message, found = "not a readable .npz archive", "zip"
    elif case == "empty_file":
        path.write_bytes(b"")
        message, found = "not an .npz archive", "an empty file"
    elif case == "no_motion_keys":
        np.savez(path, scan_pc=np.zeros((3, 3)))
        message, field, found = "not a motion file", "poses", "['scan_pc']"
    elif case == "folder_bad_frame":
        np.savez(tmp_path / "a.npz", pose=np.zeros(72), transl=np.zeros(3))
        np.savez(tmp_path / "b.npz", pose=np.zeros(69), transl=np.zeros(3))
        path = tmp_path / "b.npz"
        with pytest.raises(FiteError) as info:
            load_motion(tmp_path)
        msg = str(info.value)
        assert str(path) in msg and "field 'pose'" in msg and "expected [72]" in msg
        assert "found [69]" in msg
        return
    elif case == "empty_folder":
        path = tmp_path / "frames"
        path.mkdir()
        message, field, found = "no frames in folder", "*.npz", "0 files"
    elif case == "unknown_name":
        path = tmp_path / "moonwalk"
        message, found = "motion not found", "no such file"
    elif case == "bad_suffix":
        path = tmp_path / "m.bvh"
        path.write_text("HIERARCHY\n")
        message, found = "unknown motion file type", ".bvh"
    with pytest.raises(FiteError) as info:
        load_motion(path)
    msg = str(info.value)
    assert str(path) in msg and message in msg and "expected" in msg and found in msg, msg
    if field is not None:
        assert f"field '{field}'" in msg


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
