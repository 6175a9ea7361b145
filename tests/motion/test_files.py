"""Motion files: AMASS archives and their variants, frame folders, bad files."""

import numpy as np
import pytest

from fite_core.data.subject import SubjectInfo, write_subject_info
from fite_core.errors import FiteError
from fite_core.motion.files import load_motion, read_amass_npz, save_amass_npz
from fite_core.motion.sequence import SMPL_REST_PELVIS
from tests.helpers import random_sequence, write_amass_npz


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


def test_subject_frames_carry_their_body_pelvis(tmp_path, open_body):
    frames = tmp_path / "s" / "train"
    frames.mkdir(parents=True)
    for i in range(2):
        np.savez(frames / f"{i:03d}.npz", pose=np.zeros(72), transl=np.zeros(3))
    external = load_motion(frames)  # no subject.toml: FITE/POP/CAPE frames, fitted to SMPL
    np.testing.assert_allclose(external.pelvis, SMPL_REST_PELVIS)
    write_subject_info(tmp_path / "s", SubjectInfo(name="s", body="open"))
    own = load_motion(frames)
    np.testing.assert_allclose(own.pelvis, open_body.joints[0])
    np.testing.assert_allclose(own.retarget(open_body.joints[0]).transl, own.transl)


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
    path = write_amass_npz(tmp_path / "motion.npz", **over)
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
        path = write_amass_npz(tmp_path / "motion.npz")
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
