"""``fite body info`` and ``fite pose``."""

import numpy as np
import pytest

from fite_core.body.files import open_body_path
from fite_core.body.lbs import canonical_pose, pose_body
from fite_core.geometry.ply import read_ply
from fite_core.motion.files import load_motion, save_amass_npz
from fite_core.motion.sequence import SMPL_REST_PELVIS, PoseSequence
from tests.helpers import cli_json, toy_body


@pytest.fixture
def body_path(tmp_path):
    path = tmp_path / "toy_body.npz"
    toy_body(60).save_npz(path)
    return path


def test_body_info_toy(capsys, body_path):
    info = cli_json(capsys, ["body", "info", "--body", str(body_path), "--json"])
    body = toy_body(60)
    assert info["joints"] == 24 and info["vertices"] == 60 and info["faces"] == 58
    assert info["height"] == pytest.approx(body.height(), abs=1e-5)
    assert info["max_weight_row_error"] < 1e-5
    assert info["fingerprint"] == body.fingerprint()


def test_body_info_open(capsys):
    assert open_body_path().exists()
    info = cli_json(capsys, ["body", "info", "--json"])
    assert info["joints"] == 24 and info["vertices"] > 1000
    assert 1.4 < info["height"] < 2.1 and info["max_weight_row_error"] < 1e-4


def test_pose_writes_ply_frames(capsys, tmp_path, body_path):
    out = tmp_path / "posed"
    summary = cli_json(capsys, ["pose", "--body", str(body_path), "--motion", "walk",
                                "--frames", "7", "--batch", "3", "--out", str(out),
                                "--json", "--quiet"])
    files = sorted(out.glob("*.ply"))
    assert summary["frames"] == 7 and len(files) == 7
    body = toy_body(60)
    first, last = read_ply(files[0]), read_ply(files[-1])
    np.testing.assert_array_equal(first.faces, body.faces)
    want = pose_body(body, canonical_pose()).vertices[0].numpy()
    np.testing.assert_allclose(first.vertices, want, atol=1e-5)
    seq = load_motion("walk:7")
    want_last = pose_body(body, seq.poses[6], seq.transl[6]).vertices[0].numpy()
    np.testing.assert_allclose(last.vertices, want_last, atol=1e-5)


def test_pose_amass_is_turned_y_up(capsys, tmp_path, body_path):
    seq = PoseSequence(np.zeros((4, 72)), np.zeros((4, 3)), 60.0, "z", "t")
    motion = tmp_path / "lying.npz"
    save_amass_npz(motion, seq)
    out = tmp_path / "posed"
    summary = cli_json(capsys, ["pose", "--body", str(body_path), "--motion", str(motion),
                                "--fps", "30", "--out", str(out), "--json", "--quiet"])
    assert summary["frames"] == 2 and summary["fps"] == 30.0
    v = read_ply(out / "frame_0000.ply").vertices
    body = toy_body(60)
    rot = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # Z-up world seen from Y-up
    # the pelvis lands where AMASS's trans (here 0) puts SMPL's rest pelvis, turned Y-up
    np.testing.assert_allclose(v, (body.vertices - body.joints[0]) @ rot.T
                               + SMPL_REST_PELVIS @ rot.T, atol=1e-5)
